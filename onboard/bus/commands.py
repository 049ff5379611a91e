"""Sending fleet commands (``<prefix>/cmd/start|stop|estop``) from an operator's or a test's session.

A session that has just opened does not know the subscribers yet, and a put it makes before the router has
told it about them is dropped silently (write-side filtering; seen under load). :func:`send_command`
therefore declares a publisher, waits until it matches a subscriber (or ``wait_s`` passes), then puts.
"""

from __future__ import annotations

import json
import time
from typing import Any

from onboard.bus.keys import COMMANDS, Keys


def command_payload(name: str, *, at_unix_s: float | None = None, reason: str | None = None) -> bytes:
    """The JSON body of a fleet command: start needs ``at_unix_s``; stop and estop take an optional reason."""
    if name not in COMMANDS:
        raise ValueError(f"unknown fleet command {name!r} (known: {', '.join(COMMANDS)})")
    body: dict[str, Any] = {}
    if name == "start":
        if at_unix_s is None:
            raise ValueError("start needs at_unix_s")
        body["at_unix_s"] = float(at_unix_s)
    if reason is not None:
        body["reason"] = reason
    return json.dumps(body).encode()


def send_command(session: Any, keys: Keys, name: str, payload: bytes, *, wait_s: float = 2.0) -> bool:
    """Publish one fleet command; True if at least one robot's subscriber matched before it was sent."""
    import zenoh

    pub = session.declare_publisher(
        keys.cmd(name),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        encoding=zenoh.Encoding.APPLICATION_JSON,
    )
    try:
        t0 = time.monotonic()
        while not pub.matching_status.matching and time.monotonic() - t0 < wait_s:
            time.sleep(0.005)
        matched = bool(pub.matching_status.matching)
        pub.put(payload)
        return matched
    finally:
        pub.undeclare()
