"""Zenoh session configurations built from the fleet file's ``zenoh`` section (or a Zenoh config file).

Robots are clients of a router by default (5G carrier NAT: DESIGN.md §1); ``mode: peer`` works on a flat
LAN. Multicast scouting is always off (endpoints are explicit), and the transport lease comes from
``zenoh.lease_ms`` (default 1000 ms: a frozen neighbour is noticed within about 0.75 s, FACTS.md).

With ``--zenoh-config FILE`` the file is the whole Zenoh configuration (mode, endpoints, TLS, lease): it is
used as it is, so that provisioning can render it once per robot (the router only forces router mode).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

import zenoh

from onboard.core.config import ZenohConfig


def _insert(cfg: Any, key: str, value: object) -> None:
    cfg.insert_json5(key, json.dumps(value))


def _tls(cfg: Any, z: ZenohConfig, *, side: str) -> None:
    if z.tls_root_ca:
        _insert(cfg, "transport/link/tls/root_ca_certificate", z.tls_root_ca)
    if z.tls_certificate and z.tls_private_key:
        _insert(cfg, f"transport/link/tls/{side}_certificate", z.tls_certificate)
        _insert(cfg, f"transport/link/tls/{side}_private_key", z.tls_private_key)
        if z.tls_root_ca:
            _insert(cfg, "transport/link/tls/enable_mtls", True)


def session_config(
    z: ZenohConfig,
    *,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    file: str | None = None,
) -> Any:
    """The configuration of a robot's (or the operator's) session: client (default) or peer."""
    if file is not None:
        return zenoh.Config.from_file(file)
    cfg = zenoh.Config()
    m = mode or z.mode
    _insert(cfg, "mode", m)
    _insert(cfg, "connect/endpoints", list(z.connect if connect is None else connect))
    lst = list(z.listen if listen is None else listen)
    if lst:
        _insert(cfg, "listen/endpoints", lst)
    elif m == "client":
        _insert(cfg, "listen/endpoints", [])
    if m == "client":
        # Keep trying until the router answers (it may come up after the robot); open() runs off the loop.
        _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "transport/link/tx/lease", int(z.lease_ms))
    _tls(cfg, z, side="connect")
    return cfg


def router_config(z: ZenohConfig, *, listen: Sequence[str] | None = None, file: str | None = None) -> Any:
    """The router's configuration: listens on ``listen`` (default: ``zenoh.router_listen``)."""
    if file is not None:
        cfg = zenoh.Config.from_file(file)
        _insert(cfg, "mode", "router")
        if listen:
            _insert(cfg, "listen/endpoints", list(listen))
        return cfg
    cfg = zenoh.Config()
    _insert(cfg, "mode", "router")
    _insert(cfg, "listen/endpoints", list(listen or z.router_listen))
    _insert(cfg, "connect/endpoints", [])
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "scouting/delay", 0)
    _insert(cfg, "transport/link/tx/lease", int(z.lease_ms))
    _tls(cfg, z, side="listen")
    return cfg


def describe_zenoh_error(e: BaseException) -> str:
    """A Zenoh error as one readable line (without the Rust source locations and debug wrappers)."""
    text = str(e)
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if m:
        text = m.group(1)
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).rstrip(".")
