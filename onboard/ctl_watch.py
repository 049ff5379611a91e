"""``onboard-ctl status --watch [--interval S]``: the status table, refreshed (docs/live-view.md).

On a terminal the screen is cleared and redrawn every ``S`` seconds (ANSI: cursor home, clear screen); with
stdout not a terminal (a pipe, a file, the journal) one table per interval is printed, each after a line
``-- <UTC time>``. Below the status table a second one shows each robot's loop and link health, which the
one-shot table leaves to ``--json``: the loop rate, lateness p50/p99/max, overruns; the serial link, the
telemetry's age, CRC errors; the bus's dropped states and publish errors. Ctrl-C (SIGINT) ends it with exit
code 0. The subscription stays declared between redraws, so every redraw has the latest status of each
robot (a status is ~2 Hz: an interval below 0.5 s redraws the same status more than once).
"""

from __future__ import annotations

import datetime as dt
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, TextIO

from onboard.ctl import (
    MAX_STATUS_BYTES,
    RobotView,
    StatusError,
    _alive_ids,
    printable,
    read_status,
    status_table,
)

CLEAR = "\x1b[H\x1b[2J"
MIN_INTERVAL_S = 0.1


def _n(block: object, key: str, fmt: str, scale: float = 1.0) -> str:
    x = block.get(key) if isinstance(block, dict) else None
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or abs(x) > 1e15:
        return "-"
    return format(x * scale, fmt)


def health_table(views: Sequence[RobotView]) -> str:
    """Loop and link health per robot, from the status's ``loop``, ``link`` and ``bus`` blocks."""
    rows: list[tuple[str, ...]] = [
        ("robot", "loop Hz", "lateness p50/p99/max", "overruns", "link", "telemetry age", "crc", "dropped",
         "publish errors"),
    ]  # fmt: skip
    for v in views:
        s = v.status or {}
        loop, link, bus = s.get("loop"), s.get("link"), s.get("bus")
        late = "/".join(
            _n(loop, k, ".1f", 1e-3) for k in ("lateness_p50_us", "lateness_p99_us", "lateness_max_us")
        )
        connected = link.get("connected") if isinstance(link, dict) else None
        age = _n(link, "telemetry_age_ms", ".0f")
        rows.append(
            (
                str(v.id),
                _n(loop, "loop_hz", ".1f"),
                "-" if late == "-/-/-" else late + " ms",
                _n(loop, "overruns", ".0f"),
                "-" if connected is None else "up" if connected is True else "DOWN",
                "-" if age == "-" else age + " ms",
                _n(link, "crc_errors", ".0f"),
                _n(bus, "dropped", ".0f"),
                _n(bus, "publish_errors", ".0f"),
            )
        )
    rows = [tuple(printable(c, 40) for c in r) for r in rows]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def frame(views: Sequence[RobotView], fleet_name: str, now_wall: float, now_mono: float) -> str:
    """One redraw: a title line, the status table, the health table."""
    when = dt.datetime.fromtimestamp(now_wall, dt.timezone.utc).isoformat(timespec="seconds")
    alive = sum(v.alive for v in views)
    return (
        f"-- {when}  fleet {printable(fleet_name)}: {alive}/{len(views)} alive\n"
        + status_table(views, now_wall, now_mono)
        + "\n\n"
        + health_table(views)
    )


class _Listener:
    """The statuses and liveliness of every robot, kept up to date on Zenoh's threads."""

    def __init__(self, session: Any, fleet: Any, keys: Any) -> None:
        import zenoh

        self._views = {r.id: RobotView(r.id, r.role) for r in fleet.robots}
        self._lock = threading.Lock()
        views, lock = self._views, self._lock

        def on_status(sample: Any) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            if rid in views:
                raw = sample.payload.to_bytes()[: MAX_STATUS_BYTES + 1]
                with lock:
                    views[rid].raw, views[rid].received_mono = raw, time.monotonic()

        def on_alive(sample: Any) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            if rid in views:
                with lock:
                    views[rid].alive = sample.kind == zenoh.SampleKind.PUT

        self._subs = [
            session.declare_subscriber(keys.status_all, on_status),
            session.liveliness().declare_subscriber(keys.alive_all, on_alive),
        ]
        for rid in _alive_ids(session, keys, 1.0):
            if rid in views:
                with lock:
                    views[rid].alive = True

    def snapshot(self) -> list[RobotView]:
        with self._lock:
            out = [
                RobotView(v.id, v.role, v.alive, None, v.received_mono, v.raw) for v in self._views.values()
            ]
        for v in out:
            if v.raw is not None:
                try:
                    v.status = read_status(v.raw)
                except StatusError as e:
                    v.status, v.unreadable = None, str(e)
        return out

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def watch(
    session: Any,
    fleet: Any,
    keys: Any,
    interval_s: float,
    out: TextIO,
    *,
    tty: bool,
    stop: threading.Event | None = None,
    wall: Callable[[], float] = time.time,
    mono: Callable[[], float] = time.monotonic,
) -> int:
    """Redraw every ``interval_s`` until Ctrl-C (or ``stop``); exit code 0."""
    interval_s = max(MIN_INTERVAL_S, interval_s)
    stop = stop or threading.Event()
    listener = _Listener(session, fleet, keys)
    try:
        next_t = mono()
        while not stop.is_set():
            text = frame(listener.snapshot(), fleet.name, wall(), mono())
            out.write((CLEAR + text + "\n") if tty else (text + "\n\n"))
            out.flush()
            next_t += interval_s
            stop.wait(max(0.0, next_t - mono()))
    except KeyboardInterrupt:
        pass
    finally:
        listener.close()
    return 0
