"""``onboard-ctl record OUT.mcap``: the whole fleet's Zenoh traffic into one MCAP file (docs/recording.md).

Subscribes to everything under the fleet's key prefix and writes each sample on its channel (log time: the
ground station's wall time at reception):

- ``<prefix>/robot/<k>/state``     -> ``/bus/robot<k>/state`` (the binary state decoded, onboard/wire.py;
  schema ``formation.State``; an undecodable one is counted, not written)
- ``<prefix>/robot/<k>/status``    -> ``/bus/robot<k>/status`` (its JSON as is)
- ``<prefix>/robot/<k>/health``    -> ``/bus/robot<k>/health`` (its JSON as is)
- ``<prefix>/robot/<k>/halt``      -> ``/bus/robot<k>/halt``
- ``<prefix>/cmd/<name>``          -> ``/bus/cmd`` (``{"command": name, ...the JSON}``)

The heartbeat key repeats the state (every tenth one) and is not recorded; liveliness tokens neither.
Zenoh's callbacks only queue; the main thread writes (one writer) and flushes a chunk every second, so a
killed recorder leaves a file readable up to its last second. Ends on SIGINT/SIGTERM or after
``--duration``, closing the file properly (footer and summary).
"""

from __future__ import annotations

import json
import queue
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from onboard import __version__, wire
from onboard.bus.keys import Keys
from onboard.recording import McapSink

DRAIN_S = 0.1


def _state_obj(payload: bytes) -> dict[str, Any]:
    msg = wire.decode(payload)
    s = msg.state
    return {
        "robot_id": msg.robot_id,
        "seq": msg.seq,
        "stamp_unix_s": msg.sent_unix_ns / 1e9,
        "x_m": s.x_m,
        "y_m": s.y_m,
        "yaw_rad": s.yaw_rad,
        "v_mps": s.v_mps,
        "omega_radps": s.omega_radps,
        "frame_yaw_rad": s.frame_yaw_rad,
        "frame_omega_radps": s.frame_omega_radps,
        "status": msg.status,
        "boot_id": msg.boot_id,
    }


class GroundRecorder:
    """Samples (key, payload, wall time) in; MCAP messages out. :meth:`offer` is safe from any thread;
    :meth:`drain` (one thread) writes what was queued."""

    def __init__(self, path: str | Path, keys: Keys, meta: dict[str, Any]) -> None:
        self.keys = keys
        self.sink = McapSink(path, {**meta, "source": "onboard-ctl record"})
        self._q: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        self._channels: dict[str, int] = {}
        self.written = 0
        self.unreadable = 0
        self.ignored = 0

    def offer(self, key: str, payload: bytes, unix_s: float) -> None:
        self._q.put((key, payload, unix_s))

    def _channel(self, name: str, kind: str) -> int:
        ch = self._channels.get(name)
        if ch is None:
            ch = self._channels[name] = self.sink.channel(name, kind)
        return ch

    def _route(self, key: str, payload: bytes) -> tuple[str, str, dict[str, Any]] | None:
        head = f"{self.keys.prefix}/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) == 2 and parts[0] == "cmd":
            obj = json.loads(payload) if payload else {}
            body = obj if isinstance(obj, dict) else {"value": obj}
            return "/bus/cmd", "cmd", {"command": parts[1], **body}
        if len(parts) != 3 or parts[0] != "robot" or not parts[1].isdigit():
            return None
        rid, what = int(parts[1]), parts[2]
        if what == "state":
            return f"/bus/robot{rid}/state", "state", _state_obj(payload)
        if what in ("status", "health", "halt"):
            obj = json.loads(payload)
            kind = "status" if what == "health" else what
            return f"/bus/robot{rid}/{what}", kind, obj if isinstance(obj, dict) else {"value": obj}
        return None

    def drain(self) -> None:
        while True:
            try:
                key, payload, unix_s = self._q.get_nowait()
            except queue.Empty:
                break
            try:
                r = self._route(key, payload)
            except (ValueError, UnicodeDecodeError):  # wire.WireError and json's errors are ValueErrors
                self.unreadable += 1
                continue
            if r is None:
                self.ignored += 1
                continue
            name, kind, obj = r
            self.sink.write_obj(self._channel(name, kind), int(unix_s * 1e9), obj)
            self.written += 1
        self.sink.tick()

    def close(self) -> None:
        self.drain()
        self.sink.close()


def record(
    session: Any,
    fleet: Any,
    keys: Keys,
    out: Path,
    duration_s: float | None,
    say: Callable[[str], None] = print,
) -> int:
    """Record until SIGINT/SIGTERM or ``duration_s``; 0 once the file is closed."""
    rec = GroundRecorder(
        out,
        keys,
        {"fleet_name": fleet.name, "key_prefix": keys.prefix, "version": __version__},
    )
    stop = threading.Event()

    def on_sample(sample: Any) -> None:  # Zenoh's thread: queue and return
        rec.offer(str(sample.key_expr), bytes(sample.payload.to_bytes()), time.time())

    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    sub = session.declare_subscriber(f"{keys.prefix}/**", on_sample)
    say(f"recording {keys.prefix}/** into {out} (Ctrl-C to stop)")
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(DRAIN_S if end is None else max(0.0, min(DRAIN_S, end - time.monotonic())))
            rec.drain()
    finally:
        sub.undeclare()
        rec.close()
        for s, h in previous.items():
            signal.signal(s, h)
    say(f"{out}: {rec.written} messages ({rec.unreadable} unreadable)")
    return 0


def add_parser(sub: Any) -> None:
    """``record OUT.mcap [--duration S]`` on onboard-ctl's subcommands."""
    s = sub.add_parser("record", help="record the fleet's Zenoh traffic into one MCAP file")
    s.add_argument("out", type=Path, metavar="OUT.mcap", help="the MCAP file to write")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")


def args_error(args: Any) -> str | None:
    """The one-line problem of ``record``'s arguments, or None."""
    if args.duration is not None and not args.duration > 0:
        return f"--duration {args.duration:g}: expected seconds > 0"
    parent = Path(args.out).absolute().parent
    if not parent.is_dir():
        return f"OUT.mcap {args.out}: no such directory {parent}"
    return None
