"""The fleet runner's own Zenoh session, as the operator's ground station: statuses in, commands out."""

from __future__ import annotations

import contextlib
import json
import threading
from typing import Any

from onboard.core.config import FleetConfig

# ------------------------------------------------------------------------------------------------ Zenoh


class FleetBus:
    """The runner's Zenoh client session: latest status per robot, fleet commands."""

    def __init__(self, cfg: FleetConfig, endpoint: str) -> None:
        import zenoh

        self.prefix = f"{cfg.zenoh.key_prefix}/{cfg.name}"
        zc = zenoh.Config()
        zc.insert_json5("mode", '"client"')
        zc.insert_json5("connect/endpoints", json.dumps([endpoint]))
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("connect/timeout_ms", "10000")
        self._raw: dict[int, bytes] = {}
        self._lock = threading.Lock()
        self.session: Any = zenoh.open(zc)
        head = f"{self.prefix}/robot/"

        def on_status(sample: Any) -> None:  # zenoh's thread: keep it trivial
            key = str(sample.key_expr)
            rid = key[len(head) :].split("/", 1)[0]
            if rid.isdigit():
                with self._lock:
                    self._raw[int(rid)] = bytes(sample.payload.to_bytes())

        self._sub: Any = self.session.declare_subscriber(f"{self.prefix}/robot/*/status", on_status)

    def statuses(self) -> dict[int, dict[str, Any]]:
        with self._lock:
            raw = dict(self._raw)
        out: dict[int, dict[str, Any]] = {}
        for rid, payload in raw.items():
            with contextlib.suppress(ValueError):
                obj = json.loads(payload)
                if isinstance(obj, dict):
                    out[rid] = obj
        return out

    def command(self, name: str, body: dict[str, Any]) -> None:
        self.session.put(f"{self.prefix}/cmd/{name}", json.dumps(body).encode())

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()
