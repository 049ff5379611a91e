"""Zenoh session configurations built from the fleet file's ``zenoh`` section (or a Zenoh config file).

Robots are clients of a router by default (5G carrier NAT: docs/design.md §1); ``mode: peer`` works on a flat
LAN. Multicast scouting is always off (endpoints are explicit), and the transport lease comes from
``zenoh.lease_ms`` (default 1000 ms: a frozen neighbour is noticed within about 0.75 s, docs/facts.md §1).

With ``--zenoh-config FILE`` the file is the whole Zenoh configuration (mode, endpoints, TLS, lease): it is
used as it is, so that provisioning can render it once per robot (the router only forces router mode).
"""

from __future__ import annotations

import json
import re
from collections.abc import MutableMapping, Sequence
from typing import Any

import zenoh

from onboard.core.config import ZenohConfig

ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
"""Zenoh's environment variable for its Tokio runtimes (read once, when the process's first session opens)."""

DAEMON_ZENOH_RUNTIME = (
    "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app))"
)
"""The robot daemon's Zenoh runtimes: all five (``app``, ``acc``, ``tx``, ``net``, and ``rx`` with two workers
by default) handed over to ``app``'s one worker thread. A state's arrival and our own put then wake one Zenoh
thread instead of several: a follower in the HIL fleet used x0.90-0.97 of the CPU in four of five alternated
pairs (x0.96-1.02 in the fifth), with the arrival age and the age used no worse (docs/daemon.md, "Zenoh's
runtime on one thread"). Safe with one worker because our callbacks only hand over (they never put or block),
and zenoh-python releases the GIL while a put or an open waits, so a GIL-holding caller cannot starve the
transmit path."""


def zenoh_runtime_default(environ: MutableMapping[str, str]) -> str:
    """Set :data:`DAEMON_ZENOH_RUNTIME` in ``environ`` unless ``ZENOH_RUNTIME`` is already there (an
    operator's own, e.g. from a systemd drop-in, wins); the setting in effect."""
    return environ.setdefault(ZENOH_RUNTIME_ENV, DAEMON_ZENOH_RUNTIME)


def _insert(cfg: Any, key: str, value: object) -> None:
    cfg.insert_json5(key, json.dumps(value))


def tls_section(
    root_ca: str | None, certificate: str | None, private_key: str | None, *, side: str
) -> dict[str, Any]:
    """``transport/link/tls`` for one side (``connect`` or ``listen``): the CA to check the peer with, this
    end's certificate and key, and mutual TLS when there are both."""
    out: dict[str, Any] = {}
    if root_ca:
        out["root_ca_certificate"] = root_ca
    if certificate and private_key:
        out[f"{side}_certificate"] = certificate
        out[f"{side}_private_key"] = private_key
        if root_ca:
            out["enable_mtls"] = True
    return out


def client_config_data(
    z: ZenohConfig,
    *,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    root_ca: str | None = None,
    certificate: str | None = None,
    private_key: str | None = None,
    best_effort: str | None = None,
) -> dict[str, Any]:
    """The one Zenoh configuration of a robot's (or the operator's) session, as plain JSON5 data: what the
    daemon opens from the fleet file, what the HIL fleet runner writes for its daemons and what deploy
    renders for each robot; they differ only in the endpoints and the TLS files.

    Client (default) or peer; endpoints from ``zenoh.connect``/``zenoh.listen`` unless given; a client keeps
    trying until the router answers (``connect/timeout_ms`` -1: it may come up after the robot; ``open()``
    runs off the loop); multicast scouting off; the transport lease from ``zenoh.lease_ms``; TLS files from
    the arguments, else from ``zenoh.tls_*``. ``best_effort``: a second endpoint of the same router for the
    best-effort traffic (a ``udp/`` one): the session opens both links (``allOf``, Zenoh >= 1.10), the first
    for the reliable messages (``?rel=1``), this one for the best-effort states (docs/hil.md, "TCP or best
    effort for the states")."""
    m = mode or z.mode
    lst = list(z.listen if listen is None else listen)
    endpoints: list[Any] = list(z.connect if connect is None else connect)
    if best_effort is not None:
        if len(endpoints) != 1:
            raise ValueError(f"a best-effort link goes beside one reliable endpoint, got {endpoints}")
        endpoints = [{"strategy": "allOf", "locators": [f"{endpoints[0]}?rel=1", f"{best_effort}?rel=0"]}]
    connect_section: dict[str, Any] = {"endpoints": endpoints}
    if m == "client":
        connect_section["timeout_ms"] = -1
    data: dict[str, Any] = {"mode": m, "connect": connect_section}
    if lst or m == "client":
        data["listen"] = {"endpoints": lst}
    data["scouting"] = {"multicast": {"enabled": False}}
    link: dict[str, Any] = {"tx": {"lease": int(z.lease_ms)}}
    tls = tls_section(
        root_ca if root_ca is not None else z.tls_root_ca,
        certificate if certificate is not None else z.tls_certificate,
        private_key if private_key is not None else z.tls_private_key,
        side="connect",
    )
    if tls:
        link["tls"] = tls
    data["transport"] = {"link": link}
    if best_effort is not None:
        data["transport"]["unicast"] = {"max_links": 2}
    return data


def session_config(
    z: ZenohConfig,
    *,
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    file: str | None = None,
) -> Any:
    """The zenoh.Config of a robot's (or the operator's) session: :func:`client_config_data`, or ``file``
    as it is (a configuration rendered by deploy)."""
    if file is not None:
        return zenoh.Config.from_file(file)
    data = client_config_data(z, mode=mode, connect=connect, listen=listen)
    return zenoh.Config.from_json5(json.dumps(data))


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
    _insert(cfg, "transport/unicast/max_links", 2)  # a client may add a best-effort link to its reliable one
    tls = tls_section(z.tls_root_ca, z.tls_certificate, z.tls_private_key, side="listen")
    if tls:
        _insert(cfg, "transport/link/tls", tls)
    return cfg


def describe_zenoh_error(e: BaseException) -> str:
    """A Zenoh error as one readable line (without the Rust source locations and debug wrappers)."""
    text = str(e)
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if m:
        text = m.group(1)
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).rstrip(".")
