"""The fixed-rate loop: absolute deadlines on the monotonic clock.

Deadline k is ``t0 + k·period`` (never "now + period", so errors do not accumulate). Each tick gets the
measured time since the previous tick (``dt_s``), not the nominal period. When a tick's work runs past one or
more later deadlines, those periods are skipped whole (the loop never runs two ticks back to back to catch up)
and counted: ``overruns`` ticks, ``skipped`` periods. The lateness of each wake-up (actual start - deadline)
is kept in a window for percentiles, and a summary goes to ``on_stats`` every ``stats_every_s``.

The clock and the sleep are parameters, so the tests drive the loop with a fake clock.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from onboard.core.stats import percentile


@dataclass(frozen=True)
class LoopSnapshot:
    ticks: int
    overruns: int  # ticks whose work ran past the next deadline
    skipped: int  # whole periods skipped because of overruns
    loop_hz: float  # measured tick rate over the window
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float  # since the start
    dt_max_ms: float  # since the start

    def as_dict(self) -> dict[str, float | int]:
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "loop_hz": round(self.loop_hz, 3),
            "lateness_p50_us": round(self.lateness_p50_us, 1),
            "lateness_p99_us": round(self.lateness_p99_us, 1),
            "lateness_max_us": round(self.lateness_max_us, 1),
            "dt_max_ms": round(self.dt_max_ms, 3),
        }


class LoopStats:
    def __init__(self, window: int = 2000) -> None:
        self._window = window
        self.reset()

    def reset(self) -> None:
        """Start counting afresh (e.g. at the start of a run, so that start-up hiccups are not counted)."""
        window = self._window
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.lateness_max_s = 0.0
        self.dt_max_s = 0.0
        self._lateness: deque[float] = deque(maxlen=window)
        self._starts: deque[float] = deque(maxlen=window)

    def record(self, start_s: float, lateness_s: float, dt_s: float) -> None:
        self.ticks += 1
        self._lateness.append(lateness_s)
        self._starts.append(start_s)
        self.lateness_max_s = max(self.lateness_max_s, lateness_s)
        self.dt_max_s = max(self.dt_max_s, dt_s)

    def snapshot(self) -> LoopSnapshot:
        lat = sorted(self._lateness)
        span = self._starts[-1] - self._starts[0] if len(self._starts) > 1 else 0.0
        hz = (len(self._starts) - 1) / span if span > 0 else 0.0
        return LoopSnapshot(
            ticks=self.ticks,
            overruns=self.overruns,
            skipped=self.skipped,
            loop_hz=hz,
            lateness_p50_us=percentile(lat, 0.5) * 1e6,
            lateness_p99_us=percentile(lat, 0.99) * 1e6,
            lateness_max_us=self.lateness_max_s * 1e6,
            dt_max_ms=self.dt_max_s * 1e3,
        )


Tick = Callable[[float, float, float], None]
"""tick(now_mono_s, dt_s, lateness_s): the control step; synchronous, it must not block."""


@dataclass(frozen=True)
class Overrun:
    """One overrun: the tick due at ``deadline_s`` started at ``start_s`` and finished at ``done_s`` (the
    loop's clock), past the next deadline; ``skipped`` whole periods were dropped."""

    deadline_s: float
    start_s: float
    done_s: float
    skipped: int

    @property
    def late_s(self) -> float:
        return self.start_s - self.deadline_s

    @property
    def work_s(self) -> float:
        return self.done_s - self.start_s


class FixedRateLoop:
    def __init__(
        self,
        rate_hz: float,
        tick: Tick,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
        on_stats: Callable[[LoopSnapshot], None] | None = None,
        stats_every_s: float = 10.0,
        window: int = 2000,
        phase: Callable[[], float] | None = None,
        on_overrun: Callable[[Overrun], None] | None = None,
    ) -> None:
        """``phase``: called once at the start, returns the delay (s, in [0, period)) of the first deadline,
        e.g. to put this loop's ticks at a chosen phase of the wall clock; None: at once. ``on_overrun``: told
        of each overrun as it happens (when, how late, how long the work took)."""
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._tick = tick
        self._clock = clock
        self._sleep = sleep
        self._on_stats = on_stats
        self._stats_every_s = stats_every_s
        self.stats = LoopStats(window)
        self._phase = phase
        self._on_overrun = on_overrun
        self._stopping = False

    def stop(self) -> None:
        """End :meth:`run` after the current tick."""
        self._stopping = True

    async def run(self, max_ticks: int | None = None) -> None:
        period = self.period_s
        t0 = self._clock() + (self._phase() % period if self._phase is not None else 0.0)
        k = 0  # index of the next deadline
        prev_start: float | None = None
        next_stats = t0 + self._stats_every_s
        while not self._stopping and (max_ticks is None or self.stats.ticks < max_ticks):
            deadline = t0 + k * period
            now = self._clock()
            if deadline > now:
                await self._sleep(deadline - now)
                if self._stopping:
                    break
                now = self._clock()
            lateness = max(0.0, now - deadline)
            dt = period if prev_start is None else now - prev_start
            prev_start = now
            self.stats.record(now, lateness, dt)
            self._tick(now, dt, lateness)
            # The next deadline after the work: skip any that already passed, whole.
            done = self._clock()
            k += 1
            if done > t0 + k * period:
                missed = int((done - t0) / period) - k + 1
                self.stats.overruns += 1
                self.stats.skipped += missed
                k += missed
                if self._on_overrun is not None:
                    self._on_overrun(Overrun(deadline, now, done, missed))
            if self._on_stats is not None and done >= next_stats:
                next_stats = done + self._stats_every_s
                self._on_stats(self.stats.snapshot())
