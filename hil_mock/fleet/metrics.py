"""Per-robot figures from the daemons' journals and recordings (loop, links, neighbour ages)."""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil_mock.recordings import read_trace
from hil_mock.stallprobe import Stall, overlapping
from onboard.core.statemachine import State
from onboard.core.stats import percentile


def read_journal(path: Path) -> list[dict[str, Any]]:
    """The JSON lines a daemon wrote to its journal (stdout/stderr), others skipped."""
    out: list[dict[str, Any]] = []
    with contextlib.suppress(OSError), open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    obj = json.loads(line)
                    if isinstance(obj, dict):
                        out.append(obj)
    return out


def _percentile(values: Sequence[float], q: float) -> float | None:
    """onboard.core.stats.percentile of unsorted values; None for none."""
    return percentile(sorted(values), q) if values else None


def recording_stats(
    path: Path, robot_id: int, period_s: float | None = None, stalls: Sequence[Stall] = ()
) -> dict[str, Any]:
    """Loop rate, lateness and neighbour ages of one daemon's recording, over its RUNNING ticks (t_s ≥ 0).

    With ``period_s``: ``late_wakeups``, the ticks that started half a period or more after their deadline,
    and ``late_wakeups_host_stall``, those of them during which the stall probe was held off too (``stalls``):
    the host's doing, not ours. A tick's own work takes a fraction of a millisecond, so an overrun (work
    ending past the next deadline) follows such a wake-up."""
    trace = read_trace(path)  # MCAP or JSON lines
    if not len(trace) or "t_s" not in trace:
        return {}
    t = trace["t_s"]
    k = robot_id
    state = trace.columns.get(f"{k}.state")
    lat_col = trace.columns.get(f"{k}.lateness_us")
    ages = [trace[c] for c in trace.names if c.startswith(f"{k}.age_") and c.endswith("_s")]
    idx = [q for q in range(len(trace)) if math.isfinite(t[q]) and t[q] >= 0.0]
    if state is not None:
        idx = [q for q in idx if state[q] == float(State.RUNNING)]
    if len(idx) < 2:
        return {}
    span = t[idx[-1]] - t[idx[0]]
    lat = [lat_col[q] for q in idx if math.isfinite(lat_col[q])] if lat_col is not None else []
    unix = trace.columns.get("unix_s")
    age_ms = [col[q] * 1e3 for col in ages for q in idx if math.isfinite(col[q])]
    out: dict[str, Any] = {}
    if period_s is not None:
        late = [q for q in idx if lat_col[q] >= 0.5 * period_s * 1e6] if lat_col is not None else []
        out["late_wakeups"] = len(late)
        if unix is not None and lat_col is not None:  # a wake-up's lateness ends at its tick's wall time
            shared = [
                q for q in late if overlapping(unix[q] - lat_col[q] * 1e-6, unix[q], stalls) is not None
            ]
            out["late_wakeups_host_stall"] = len(shared)
    return {
        **out,
        "ticks": len(idx),
        "loop_hz": (len(idx) - 1) / span if span > 0 else None,
        "lateness_p50_us": _percentile(lat, 0.5),
        "lateness_p99_us": _percentile(lat, 0.99),
        "lateness_max_us": max(lat) if lat else None,
        "neighbour_age_p50_ms": _percentile(age_ms, 0.5),
        "neighbour_age_p99_ms": _percentile(age_ms, 0.99),
    }


EARLY_STOP_S = 0.1
"""A robot that left RUNNING more than this before the run's end stopped early (the runner's own stop
command comes after the end; a signal's, after the runner saw the signal)."""


def stopped_early(
    robots: dict[str, dict[str, Any]], start_at_unix_s: float, duration_s: float
) -> dict[str, Any] | None:
    """The first robot of the report's ``robots`` to leave RUNNING before the run's end (``duration_s`` after
    ``start_at_unix_s``), or that never reached it: ``{"robot", "at_s"`` (from the start; None: never
    running) ``, "cause"}``; None when every robot ran to the end. A fleet that stopped early is at zero
    torque from then on, so the run's claims say little about the controller (on a frictionless plant the
    robots coast apart)."""
    first: tuple[float, int, Any] | None = None
    for rid, rb in robots.items():
        if rb.get("running_at_unix_s") is None:
            return {"robot": int(rid), "at_s": None, "cause": _why_not_running(rb, start_at_unix_s)}
        at = rb.get("stopped_at_unix_s")
        if at is None or at >= start_at_unix_s + duration_s - EARLY_STOP_S:
            continue
        if first is None or at < first[0]:
            first = (at, int(rid), rb.get("stop_cause"))
    if first is None:
        return None
    return {"robot": first[1], "at_s": round(first[0] - start_at_unix_s, 3), "cause": first[2]}


def _why_not_running(rb: dict[str, Any], start_at_unix_s: float) -> str:
    """The first transition of a robot that never ran, from the start on (e.g. ``READY -> READY: start
    missed: ...``), or ``never RUNNING``."""
    for e in rb.get("transitions") or []:
        if (e.get("at_unix_s") or 0.0) >= start_at_unix_s:
            return f"never RUNNING: {e.get('src')} -> {e.get('dst')}: {e.get('cause')}"
    return "never RUNNING"
