"""The host-stall probe: a process that only wakes every millisecond, and notes each time it could not.

Why. A daemon's control tick takes a fraction of a millisecond, so an overrun (a tick ending past the next
deadline, 10 ms later at 100 Hz) means the daemon was not running for most of a period. That has two kinds of
cause: ours (a thread of the daemon holding the GIL, a blocking call, the collector) and the host's (the
hypervisor not running the VM's vCPUs, a kernel stall), which no code of ours can prevent. The fleet runner
starts this probe next to the daemons, under SCHED_FIFO one step above them when they run real-time, so that
nothing of ours can delay it: a stall the probe saw at the same moment as a daemon's overrun is the host's;
an overrun without one is ours. It is the baseline measured in the same run, the way a benchmark compares
against a bare loop. The runner pins one probe to each CPU (``--cpu``): a hypervisor may hold off one vCPU
and not the other.

    python -m hil_mock.stallprobe [--period-ms 1] [--threshold-ms 4] [--cpu N]

prints one JSON line per stall, ``{"event": "stall", "start_unix_s", "end_unix_s", "gap_ms"}`` (the last
on-time wake-up and the late one, wall clock), one a second ``{"event": "interval", "start_unix_s",
"end_unix_s", "wakeups", "held_off_ms"}`` (so that a reader can take the figures of any time window), and at
SIGTERM/SIGINT a last line ``{"event": "summary", "wakeups", "stalls", "max_gap_ms", "stalled_ms", ...}``,
then exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any

from onboard.core.stats import LogHistogram

PERIOD_S = 0.001
INTERVAL_S = 1.0
THRESHOLD_S = 0.004
"""A gap between two wake-ups longer than this is a stall: 4 periods, well above the wake-up jitter of an idle
machine (p99 below 0.2 ms here) and well below the 10 ms a daemon must lose to overrun."""


@dataclass(frozen=True)
class Stall:
    """The probe did not run between ``start_unix_s`` (its last wake-up) and ``end_unix_s`` (the late one)."""

    start_unix_s: float
    end_unix_s: float

    @property
    def gap_s(self) -> float:
        return self.end_unix_s - self.start_unix_s

    def as_dict(self) -> dict[str, Any]:
        return {
            "event": "stall",
            "start_unix_s": round(self.start_unix_s, 6),
            "end_unix_s": round(self.end_unix_s, 6),
            "gap_ms": round(self.gap_s * 1e3, 3),
        }


class StallDetector:
    """Pure: fed every wake-up as (monotonic s, wall s); returns a :class:`Stall` when the monotonic gap since
    the previous wake-up exceeds ``threshold_s`` (the wall times only place it).

    It also keeps the distribution of all gaps and ``held_off_s``, the time lost beyond one period of
    lateness (Σ max(0, gap - 2·period)) by every wake-up, stalls or not: a host that takes the CPU away in
    slices shorter than the threshold shows there, and nowhere in /proc/stat of a VM without steal time."""

    def __init__(self, threshold_s: float = THRESHOLD_S, period_s: float = PERIOD_S) -> None:
        if not threshold_s > 0:
            raise ValueError(f"threshold_s must be > 0, got {threshold_s}")
        self.threshold_s = threshold_s
        self.period_s = period_s
        self.wakeups = 0
        self.stalls = 0
        self.max_gap_s = 0.0
        self.stalled_s = 0.0
        self.held_off_s = 0.0
        self.gaps = LogHistogram(lo=1e-5, hi=10.0, ratio=1.02)
        self._first_mono: float | None = None
        self._prev: tuple[float, float] | None = None
        self._iv_start: float | None = None  # the current interval: its start (wall), wake-ups, time held off
        self._iv_wakeups = 0
        self._iv_held_off_s = 0.0

    def wake(self, mono_s: float, unix_s: float) -> Stall | None:
        self.wakeups += 1
        prev, self._prev = self._prev, (mono_s, unix_s)
        if prev is None:
            self._first_mono = mono_s
            return None
        gap = mono_s - prev[0]
        self.max_gap_s = max(self.max_gap_s, gap)
        self.gaps.add(gap)
        held = max(0.0, gap - 2.0 * self.period_s)
        self.held_off_s += held
        self._iv_wakeups += 1
        self._iv_held_off_s += held
        if gap <= self.threshold_s:
            return None
        self.stalls += 1
        self.stalled_s += gap
        return Stall(unix_s - gap, unix_s)

    def take_interval(self, unix_s: float, every_s: float = INTERVAL_S) -> dict[str, Any] | None:
        """Once ``every_s`` has passed since the last one: the wake-ups and the time held off since then (the
        counters restart); else None."""
        if self._iv_start is None:
            self._iv_start = unix_s
            return None
        if unix_s - self._iv_start < every_s:
            return None
        out = {
            "event": "interval",
            "start_unix_s": round(self._iv_start, 6),
            "end_unix_s": round(unix_s, 6),
            "wakeups": self._iv_wakeups,
            "held_off_ms": round(self._iv_held_off_s * 1e3, 3),
        }
        self._iv_start, self._iv_wakeups, self._iv_held_off_s = unix_s, 0, 0.0
        return out

    def summary(self) -> dict[str, Any]:
        span = self._prev[0] - self._first_mono if self._prev and self._first_mono is not None else 0.0

        def ms(x: float | None) -> float | None:
            return None if x is None else round(x * 1e3, 3)

        return {
            "event": "summary",
            "wakeups": self.wakeups,
            "stalls": self.stalls,
            "max_gap_ms": round(self.max_gap_s * 1e3, 3),
            "stalled_ms": round(self.stalled_s * 1e3, 3),
            "threshold_ms": round(self.threshold_s * 1e3, 3),
            "period_ms": round(self.period_s * 1e3, 3),
            "gap_p50_ms": ms(self.gaps.quantile(0.5)),
            "gap_p99_ms": ms(self.gaps.quantile(0.99)),
            "gap_p999_ms": ms(self.gaps.quantile(0.999)),
            "held_off_ms": round(self.held_off_s * 1e3, 3),
            "held_off_percent": round(100.0 * self.held_off_s / span, 3) if span > 0 else None,
        }


def overlapping(start_unix_s: float, end_unix_s: float, stalls: Iterable[Stall]) -> Stall | None:
    """The longest stall overlapping the interval [start, end] (e.g. a tick's deadline to its end), if any."""
    hits = [s for s in stalls if s.start_unix_s < end_unix_s and s.end_unix_s > start_unix_s]
    return max(hits, key=lambda s: s.gap_s, default=None)


@dataclass(frozen=True)
class Interval:
    """One of the probe's per-second records: wake-ups and time held off in [start, end] (wall clock)."""

    start_unix_s: float
    end_unix_s: float
    wakeups: int
    held_off_ms: float


@dataclass(frozen=True)
class ProbeJournal:
    """What one probe printed: its stalls, its per-second intervals, its summary (None if it died)."""

    stalls: tuple[Stall, ...]
    intervals: tuple[Interval, ...]
    summary: dict[str, Any] | None

    def held_off_percent(self, start_unix_s: float, end_unix_s: float) -> float | None:
        """The share of [start, end] the probe was held off, from the intervals centred within it."""
        inside = [
            iv
            for iv in self.intervals
            if start_unix_s <= 0.5 * (iv.start_unix_s + iv.end_unix_s) <= end_unix_s
        ]
        span = sum(iv.end_unix_s - iv.start_unix_s for iv in inside)
        if span <= 0:
            return None
        return round(100.0 * sum(iv.held_off_ms for iv in inside) / 1e3 / span, 3)


def read_probe_journal(lines: Iterable[dict[str, Any]]) -> ProbeJournal:
    """A probe's JSON lines (as a journal reader hands them over); malformed ones are skipped."""
    stalls: list[Stall] = []
    intervals: list[Interval] = []
    summary: dict[str, Any] | None = None
    for obj in lines:
        event = obj.get("event")
        try:
            if event == "stall":
                stalls.append(Stall(float(obj["start_unix_s"]), float(obj["end_unix_s"])))
            elif event == "interval":
                intervals.append(
                    Interval(
                        float(obj["start_unix_s"]),
                        float(obj["end_unix_s"]),
                        int(obj["wakeups"]),
                        float(obj["held_off_ms"]),
                    )
                )
            elif event == "summary":
                summary = obj
        except (KeyError, TypeError, ValueError):
            continue
    return ProbeJournal(tuple(stalls), tuple(intervals), summary)


def run(
    period_s: float,
    detector: StallDetector,
    emit: Callable[[dict[str, Any]], None],
    stopping: Callable[[], bool],
    *,
    mono: Callable[[], float] = time.monotonic,
    wall: Callable[[], float] = time.time,
    sleep: Callable[[float], None] = time.sleep,
) -> None:
    """Wake on absolute deadlines every ``period_s`` until ``stopping()``; after a stall, resume on the
    grid (no catching up)."""
    t0 = mono()
    k = 0
    while not stopping():
        k += 1
        delay = t0 + k * period_s - mono()
        if delay > 0:
            sleep(delay)
        now = mono()
        unix = wall()
        stall = detector.wake(now, unix)
        if stall is not None:
            emit(stall.as_dict())
            k = max(k, int((now - t0) / period_s))
        interval = detector.take_interval(unix)
        if interval is not None:
            emit(interval)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hil-stallprobe", description=__doc__.split("\n\n")[0])
    p.add_argument("--period-ms", type=float, default=PERIOD_S * 1e3)
    p.add_argument("--threshold-ms", type=float, default=THRESHOLD_S * 1e3)
    p.add_argument("--cpu", type=int, help="run on this CPU only (sched_setaffinity)")
    args = p.parse_args(argv)
    if not (args.period_ms > 0 and args.threshold_ms > args.period_ms):
        p.error("expected 0 < --period-ms < --threshold-ms")
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError) as e:
            p.error(f"--cpu {args.cpu}: {e}")
    stop = False

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def emit(obj: dict[str, Any]) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    detector = StallDetector(args.threshold_ms / 1e3, args.period_ms / 1e3)
    run(args.period_ms / 1e3, detector, emit, lambda: stop)
    emit(detector.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
