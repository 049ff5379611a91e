"""Fleet commands (``<prefix>/cmd/start|stop|estop``): their bodies, parsed so that no input raises, and
sending them from an operator's or a test's session.

Parsing (:func:`parse_command`, pure) is for untrusted input: a body is at most :data:`MAX_BODY_BYTES`;
whatever a stop or an estop carries, it is a stop (an unreadable body only loses the reason); a start
needs a finite ``at_unix_s`` within :data:`MAX_UNIX_S`; reasons are cut to :data:`MAX_REASON_CHARS` and
made printable. The same parser reads the robots' halt notices (``<prefix>/robot/<id>/halt``).

A session that has just opened does not know the subscribers yet, and a put it makes before the router has
told it about them is dropped silently (write-side filtering; seen under load). :func:`send_command`
therefore declares a publisher, waits until it matches a subscriber (or ``wait_s`` passes), then puts.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any

from onboard.bus.keys import COMMANDS, Keys

MAX_BODY_BYTES = 4096
MAX_REASON_CHARS = 200
MAX_UNIX_S = 1e11  # year 5138: beyond any clock; bounds the number before it becomes a float


@dataclass(frozen=True)
class ParsedCommand:
    """A fleet command as read. ``error``: what was wrong with the body (None when nothing); for stop and
    estop the command stands all the same, for start ``at_unix_s`` is then None and nothing may start."""

    name: str
    at_unix_s: float | None
    reason: str
    error: str | None


def printable(text: str, limit: int = MAX_REASON_CHARS) -> str:
    """``text`` cut to ``limit`` characters, every control or non-printable character escaped (``\\x1b``):
    nothing from the network reaches a terminal or a log raw."""
    out = []
    for ch in text[:limit]:
        out.append(ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii"))
    return "".join(out) + ("..." if len(text) > limit else "")


def _body(payload: bytes) -> tuple[dict[str, Any], str | None]:
    if len(payload) > MAX_BODY_BYTES:
        return {}, f"body of {len(payload)} bytes, more than {MAX_BODY_BYTES}"
    if not payload.strip():
        return {}, None
    try:
        body = json.loads(payload.decode("utf-8"))
    except RecursionError:
        return {}, "JSON nested too deep"
    except (ValueError, UnicodeDecodeError) as e:
        return {}, f"not JSON: {printable(str(e), 80)}"
    if not isinstance(body, dict):
        return {}, f"expected a JSON object, got {type(body).__name__}"
    return body, None


def parse_command(name: str, payload: bytes, default_reason: str = "operator") -> ParsedCommand:
    """Read a command (or halt) body. Never raises."""
    body, error = _body(payload)
    r = body.get("reason", body.get("cause", default_reason))
    reason = printable(r) if isinstance(r, str) else default_reason
    if error is not None and name != "start":
        reason = "command with an unreadable body"
    at: float | None = None
    if name == "start" and error is None:
        raw = body.get("at_unix_s")
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            error = "at_unix_s: expected a number"
        elif isinstance(raw, int) and not -MAX_UNIX_S <= raw <= MAX_UNIX_S:  # before float(): no overflow
            error = f"at_unix_s: out of range (|t| <= {MAX_UNIX_S:g} s)"
        elif not (math.isfinite(raw) and abs(raw) <= MAX_UNIX_S):
            error = f"at_unix_s: expected a finite time, |t| <= {MAX_UNIX_S:g} s"
        else:
            at = float(raw)
    return ParsedCommand(name, at, reason, error)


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
