"""``onboard-ctl``: the operator's command on the ground station, over the fleet's Zenoh router.

    onboard-ctl [--config FLEET.yaml] [--zenoh-config FILE] [--connect ENDPOINT] [--timeout S]
                status [--wait S] [--json] [--watch [--interval S]]
    onboard-ctl ... foxglove [--port 8765] [--host 127.0.0.1] [--layout FILE]
    onboard-ctl ... record OUT.mcap [--duration S]
    onboard-ctl ... start [--at TIME | --in SECONDS]
    onboard-ctl ... stop [--reason TEXT]
    onboard-ctl ... estop [--reason TEXT]

``status`` lists every robot of the fleet: alive (its liveliness token), its state machine state, how old its
last status is, its neighbours' ages and its formation errors (from ``<prefix>/robot/<id>/status``, ~2 Hz);
exit code 0 when every robot is alive, 1 otherwise. ``start`` publishes ``{"at_unix_s": t}`` on
``<prefix>/cmd/start``: every robot's t = 0 is that wall time (``--at`` a Unix time or an ISO 8601 time,
``--in`` seconds from now; default ``failsafe.start_delay_s`` from now). ``stop`` and ``estop`` publish
``{"reason": ...}``. On the secured fleet, ``--zenoh-config`` is the operator's mutual-TLS client
configuration (``onboard-deploy`` renders it); only the operator's certificate may publish fleet commands.

Errors of the command line, the fleet file or the Zenoh configuration: one line, exit code 2. The router
cannot be reached: one line, exit code 1.

A robot's status is untrusted input (:func:`read_status`): at most :data:`MAX_STATUS_BYTES`, UTF-8, a JSON
object nested at most :data:`MAX_STATUS_DEPTH` deep with finite numbers of at most 20 digits; anything else
shows that robot as UNREADABLE (the others as usual), with one line on stderr and exit code 1. Every string
from the network is escaped before it reaches the terminal (:func:`printable`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NoReturn

from firmware_protocol.jsontext import depth_within
from onboard import __version__, ctl_record
from onboard.cli import OneLineParser, config_error, load_fleet_or_exit
from onboard.entry import run as run_entry

CONNECT_TIMEOUT_S = 5.0
MAX_STATUS_BYTES = 64 * 1024
"""A daemon's status is about 1 kB; a larger payload is not read."""
MAX_STATUS_DEPTH = 32
"""Nesting depth of a status (the daemon's is 3)."""
_MAX_NUMBER_DIGITS = 20  # a u64 counter; more overflows the float arithmetic of the table


class StatusError(ValueError):
    """A robot's status payload that is not a readable status; the message says why, in one line."""


@dataclass
class RobotView:
    """What the operator knows about one robot after listening for a while."""

    id: int
    role: str
    alive: bool = False
    status: dict[str, Any] | None = None
    received_mono: float | None = None
    raw: bytes | None = None  # the last status payload, decoded off the Zenoh thread
    unreadable: str | None = None  # why the last status could not be read (then status is None)


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > _MAX_NUMBER_DIGITS:
        raise StatusError(f"a number of {len(text.lstrip('-'))} digits (at most {_MAX_NUMBER_DIGITS})")
    return int(text)


def _parse_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x) or len(text) > 64:
        raise StatusError(f"a number out of range ({printable(text, 24)})")
    return x


def _parse_constant(text: str) -> float:
    raise StatusError(f"a number out of range ({text})")


def read_status(raw: bytes) -> dict[str, Any]:
    """A robot's status payload as a JSON object; anything else raises :class:`StatusError` (and nothing
    else does: no RecursionError, OverflowError or a ValueError from a 5000-digit number)."""
    if len(raw) > MAX_STATUS_BYTES:
        raise StatusError(f"status of more than {MAX_STATUS_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise StatusError(f"status is not UTF-8 ({e.reason} at byte {e.start})") from None
    if not depth_within(text, MAX_STATUS_DEPTH):
        raise StatusError(f"status nested deeper than {MAX_STATUS_DEPTH} levels")
    try:
        obj = json.loads(text, parse_int=_parse_int, parse_float=_parse_float, parse_constant=_parse_constant)
    except StatusError as e:
        raise StatusError(f"status with {e}") from None
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
        raise StatusError(f"status is not JSON ({printable(str(e), 60)})") from None
    if not isinstance(obj, dict):
        raise StatusError(f"status is not a JSON object (a {type(obj).__name__})")
    return obj


def printable(value: object, limit: int = 60) -> str:
    """``str(value)`` for a terminal: at most ``limit`` characters, every non-printable character (ANSI
    escapes, other C0/C1 controls, bidirectional overrides, line breaks) written as ``\\xNN``/``\\uNNNN``."""
    text = value if isinstance(value, str) else _short_str(value, limit)
    out: list[str] = []
    n = 0
    for c in text:
        if c.isprintable():
            piece = c
        else:
            o = ord(c)
            piece = f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}"
        if n + len(piece) > limit:
            out.append("…")
            break
        out.append(piece)
        n += len(piece)
    return "".join(out)


def _short_str(value: object, limit: int) -> str:
    try:
        return str(value)[: limit + 1]
    except (ValueError, RecursionError):  # a 5000-digit int, a very deep list: not from read_status
        return "?"


def parse_at(text: str, now: float) -> float:
    """``--at``: a Unix time in seconds, or an ISO 8601 date-time (naive: local time; ``Z`` or an offset)."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        try:  # a time of day only: today (local), e.g. 14:30:00
            tod = dt.time.fromisoformat(text)
        except ValueError:
            raise ValueError(f"--at {text!r}: expected Unix seconds or an ISO 8601 time") from None
        t = dt.datetime.combine(dt.datetime.fromtimestamp(now).date(), tod)
    return t.timestamp() if t.tzinfo else t.astimezone().timestamp()


def _fmt_age(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds * 1e3:.0f} ms" if seconds < 10 else f"{seconds:.0f} s"


def _neighbour_ages(status: dict[str, Any]) -> str:
    """``j:age`` per in-neighbour, from the daemon's ``neighbours`` block (docs/daemon.md)."""
    nbs = status.get("neighbours")
    if not isinstance(nbs, dict) or not nbs:
        return "-"
    out = []
    for j, nb in nbs.items():
        age = nb.get("age_ms") if isinstance(nb, dict) else None
        ok = isinstance(age, (int, float)) and math.isfinite(age) and abs(age) < 1e15
        out.append(f"{printable(j, 12)}:{age:.0f}ms" if ok else f"{printable(j, 12)}:-")
    return " ".join(out)


def _formation_error(status: dict[str, Any]) -> str:
    """η (the follower's formation error, m), the funnel ρ and the margin, from the ``formation`` block."""
    f = status.get("formation")
    if not isinstance(f, dict):
        return "-"
    values: list[float] = []
    for key in ("eta_x_m", "eta_y_m", "rho_m", "margin"):
        x = f.get(key)
        if not isinstance(x, (int, float)) or isinstance(x, bool):
            return "?"
        values.append(float(x))  # (read_status: at most 20 digits, finite)
    ex, ey, rho, margin = values
    return f"eta ({ex:+.3f}, {ey:+.3f}) m, rho {rho:.3f} m, margin {margin:.2f}"


def status_age(view: RobotView, now_wall: float, now_mono: float) -> float | None:
    """Age of the robot's last status: from its own wall time ``unix_s`` (clocks are disciplined by chrony),
    else since it was received here."""
    if view.status is None:
        return None
    sent = view.status.get("unix_s")
    if isinstance(sent, (int, float)) and not isinstance(sent, bool):
        try:
            age = now_wall - float(sent)
        except OverflowError:  # an integer beyond the floats (read_status refuses those)
            return None
        return max(0.0, age) if math.isfinite(age) else None
    return None if view.received_mono is None else now_mono - view.received_mono


def status_table(views: Sequence[RobotView], now_wall: float, now_mono: float) -> str:
    """The operator's table; every cell is :func:`printable` (the statuses come from the network)."""
    rows: list[tuple[str, ...]] = [
        ("robot", "role", "alive", "state", "status age", "neighbour ages", "formation error")
    ]
    for v in views:
        s = v.status or {}
        if v.unreadable is not None:
            state = f"UNREADABLE ({printable(v.unreadable)})"
        else:
            state = printable(s.get("state") or "-", 24)
        if s.get("stop_cause") and state in ("STOPPING", "STOPPED"):
            state += f" ({printable(s['stop_cause'])})"
        cells = (
            str(v.id),
            v.role,
            "yes" if v.alive else "NO",
            state,
            _fmt_age(status_age(v, now_wall, now_mono)),
            _neighbour_ages(s),
            _formation_error(s),
        )
        rows.append(tuple(printable(c, 200) for c in cells))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def status_document(
    fleet_name: str, views: Sequence[RobotView], now_wall: float, now_mono: float
) -> dict[str, Any]:
    """``status --json``: the statuses as received (json.dumps escapes their control characters)."""
    return {
        "fleet": fleet_name,
        "robots": [
            {
                "id": v.id,
                "role": v.role,
                "alive": v.alive,
                "status_age_s": status_age(v, now_wall, now_mono),
                "status": v.status,
                **({"unreadable": v.unreadable} if v.unreadable is not None else {}),
            }
            for v in views
        ],
    }


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="onboard-ctl", description="Operate the formation fleet over its Zenoh router.")
    p.add_argument(
        "--fleet",
        "--config",
        dest="config",
        metavar="NAME|FILE",
        help="fleet file or shipped scenario (default: the embedded paper-experiment); --config is the same",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="the operator's Zenoh client configuration (JSON5)")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="router endpoint, e.g. tls/edge.example.net:7447 (repeatable; default: the fleet file's)",
    )
    p.add_argument(
        "--timeout", type=float, default=CONNECT_TIMEOUT_S, metavar="S",
        help=f"give up reaching the router after S seconds (default {CONNECT_TIMEOUT_S:g})",
    )  # fmt: skip
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    s = sub.add_parser("status", help="robots alive, their state, ages, formation errors")
    s.add_argument("--wait", type=float, default=1.5, metavar="S", help="listen for S seconds (default 1.5)")
    s.add_argument("--json", action="store_true", help="one JSON document instead of the table")
    s.add_argument("--watch", action="store_true", help="redraw the table (with loop and link health)")
    s.add_argument("--interval", type=float, default=1.0, metavar="S", help="--watch: every S s (default 1)")
    s = sub.add_parser("foxglove", help="live view: a Foxglove WebSocket server fed from the fleet")
    s.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free port)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    s.add_argument("--layout", metavar="FILE", help="write the fleet's Foxglove layout to FILE and exit")
    ctl_record.add_parser(sub)
    s = sub.add_parser("start", help="start the formation at a given wall time")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--at", metavar="TIME", help="Unix seconds or ISO 8601 (e.g. 2026-05-01T14:30:00Z)")
    g.add_argument("--in", dest="in_s", type=float, metavar="SECONDS", help="seconds from now")
    for name, what in (
        ("stop", "controlled stop of every robot"),
        ("estop", "emergency stop of every robot"),
    ):
        s = sub.add_parser(name, help=what)
        s.add_argument("--reason", default="operator", help="logged by every robot (default: operator)")
    return p


def _open(fleet: Any, args: argparse.Namespace) -> Any:
    import zenoh

    from onboard.bus.config import session_config

    cfg = session_config(fleet.zenoh, mode="client", connect=args.connect, file=args.zenoh_config)
    if args.zenoh_config and args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    cfg.insert_json5("connect/timeout_ms", str(max(1, int(args.timeout * 1000))))
    return zenoh.open(cfg)


def _alive_ids(session: Any, keys: Any, timeout_s: float) -> set[int]:
    alive: set[int] = set()
    for reply in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        ok = getattr(reply, "ok", None)
        if ok is not None:
            rid = keys.robot_id_of(str(ok.key_expr))
            if rid is not None:
                alive.add(rid)
    return alive


def collect(session: Any, fleet: Any, keys: Any, wait_s: float) -> list[RobotView]:
    """Listen to the robots' status and liveliness for ``wait_s`` seconds."""
    import zenoh

    views = {r.id: RobotView(r.id, r.role) for r in fleet.robots}
    lock = threading.Lock()

    def on_status(sample: Any) -> None:  # Zenoh thread: store and return
        rid = keys.robot_id_of(str(sample.key_expr))
        if rid in views:
            raw = sample.payload.to_bytes()
            with lock:
                views[rid].raw = raw[: MAX_STATUS_BYTES + 1]  # (more is refused by read_status anyway)
                views[rid].received_mono = time.monotonic()

    def on_alive(sample: Any) -> None:
        rid = keys.robot_id_of(str(sample.key_expr))
        if rid in views:
            with lock:
                views[rid].alive = sample.kind == zenoh.SampleKind.PUT

    sub = session.declare_subscriber(keys.status_all, on_status)
    lsub = session.liveliness().declare_subscriber(keys.alive_all, on_alive)
    try:
        for rid in _alive_ids(session, keys, min(wait_s, 1.0)):
            if rid in views:
                with lock:
                    views[rid].alive = True
        time.sleep(max(0.0, wait_s))
    finally:
        sub.undeclare()
        lsub.undeclare()
    with lock:
        out = list(views.values())
    for v in out:
        if v.raw is not None:
            try:
                v.status = read_status(v.raw)
            except StatusError as e:
                v.status, v.unreadable = None, str(e)
    return out


def _publish(session: Any, key: str, payload: dict[str, Any]) -> None:
    import zenoh

    session.put(
        key,
        json.dumps(payload),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    fleet = load_fleet_or_exit(args.config, prog="onboard-ctl")
    from onboard.bus.keys import Keys

    keys = Keys.for_fleet(fleet.zenoh.key_prefix, fleet.name)
    at: float | None = None
    if args.command == "status" and args.watch and not args.interval > 0:
        return config_error("onboard-ctl", f"--interval {args.interval:g}: expected seconds > 0")
    if args.command == "foxglove" and not 0 <= args.port <= 65535:
        return config_error("onboard-ctl", f"--port {args.port}: expected 0-65535")
    if args.command == "foxglove" and args.layout:
        from onboard.ground.layout import write_layout

        return write_layout(fleet, args.layout)
    if args.command == "record" and (problem := ctl_record.args_error(args)) is not None:
        return config_error("onboard-ctl", problem)
    if args.command == "start":
        now = time.time()
        try:
            at = (
                parse_at(args.at, now)
                if args.at
                else now + (fleet.failsafe.start_delay_s if args.in_s is None else args.in_s)
            )
        except ValueError as e:
            return config_error("onboard-ctl", str(e))
        if at < now:
            return config_error("onboard-ctl", f"start time {at:.3f} is {now - at:.1f} s in the past")
    try:
        session = _open(fleet, args)
    except Exception as e:  # zenoh.ZError: a bad key/file, or no router within the timeout
        text = printable(" ".join(str(e).split()), 300)
        if "connect" in text.lower() or "timeout" in text.lower():
            print(f"onboard-ctl: error: cannot reach the router: {text}", file=sys.stderr)
            return 1
        return config_error("onboard-ctl", f"zenoh configuration: {text}")
    try:
        if args.command == "foxglove":  # the ground extra's foxglove-sdk: imported only there
            from onboard.ground.foxglove import serve

            return serve(session, fleet, args.host, args.port)
        if args.command == "status" and args.watch:
            from onboard.ctl_watch import watch

            return watch(session, fleet, keys, args.interval, sys.stdout, tty=sys.stdout.isatty())
        if args.command == "record":
            return ctl_record.record(session, fleet, keys, args.out, args.duration)
        if args.command == "status":
            views = collect(session, fleet, keys, args.wait)
            now_wall, now_mono = time.time(), time.monotonic()
            if args.json:
                doc = status_document(fleet.name, views, now_wall, now_mono)
                print(json.dumps(doc, sort_keys=True, allow_nan=False))
            else:
                print(status_table(views, now_wall, now_mono))
            bad = [v for v in views if v.unreadable is not None]
            if bad:
                which = ", ".join(str(v.id) for v in bad)
                print(
                    f"onboard-ctl: error: unreadable status from robot {which} "
                    f"({printable(bad[0].unreadable)})",
                    file=sys.stderr,
                )
            return 0 if all(v.alive for v in views) and not bad else 1
        alive = _alive_ids(session, keys, 1.0)
        missing = sorted({r.id for r in fleet.robots} - alive)
        if args.command == "start":
            assert at is not None
            _publish(session, keys.cmd("start"), {"at_unix_s": at})
            when = dt.datetime.fromtimestamp(at, dt.timezone.utc).isoformat(timespec="milliseconds")
            print(f"start sent: at {when} (in {at - time.time():.1f} s), {len(alive)} robot(s) alive")
        else:
            _publish(session, keys.cmd(args.command), {"reason": args.reason})
            print(f"{args.command} sent ({args.reason}), {len(alive)} robot(s) alive")
        if missing:
            print(f"onboard-ctl: warning: not alive: robot(s) {missing}", file=sys.stderr)
        time.sleep(0.2)  # let the put leave before the session closes
        return 0
    finally:
        session.close()


def entry() -> NoReturn:
    """The console script: ``main()``, then exit without interpreter finalization (onboard/entry.py)."""
    run_entry(main)


if __name__ == "__main__":
    entry()
