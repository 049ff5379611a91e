"""The fixed-rate loop: absolute deadlines on the monotonic clock.

Deadline k is ``t0 + k·period`` (never "now + period", so errors do not accumulate). Each tick gets the
measured time since the previous tick (``dt_s``), not the nominal period. When a tick's work runs past one or
more later deadlines, those periods are skipped whole (the loop never runs two ticks back to back to catch up)
and counted: ``overruns`` ticks, ``skipped`` periods. The lateness of each wake-up (actual start - deadline)
is kept in a window for percentiles, and a summary goes to ``on_stats`` every ``stats_every_s``.

The wait for a deadline is a :class:`onboard.timer.Sleeper` (the daemon's is a timerfd: wake-ups to the
kernel timer's precision instead of asyncio's whole milliseconds).

A :class:`TickGate` (a follower's :class:`ArrivalGate`) turns deadline k into a window: the tick is released
at ``t0 + k·period`` if its inputs (every in-neighbour's state of this period) are there, otherwise as soon
as the last one arrives, and at ``t0 + k·period + max_wait_s`` at the latest. The rate and the absolute
deadlines stay; what the controller uses is a state that arrived just before, not one that waited most of a
period (docs/daemon.md, "The tick's timing"). Lateness is then measured from the moment the tick was due:
the release, the arrival that completed the inputs, or the end of the window.

``prepare`` (optional) is called ``prepare_lead_s`` before each deadline that has not passed yet: the work
that needs only what has arrived so far (the daemon decodes the telemetry and the states received) is done
then, with the caches it warms, so that the tick itself, which picks up what arrives in between, gets to
its output sooner after its deadline. The tick's lateness and ``dt_s`` are measured as without it.

The clock and the sleep are parameters, so the tests drive the loop with a fake clock.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from onboard.core.stats import percentile
from onboard.timer import AsyncioSleeper, Sleeper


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
    gate_waits: int = 0  # ticks whose inputs were not all there at the release (waited for them)
    gate_timeouts: int = 0  # of those, ticks released at the end of the window without them
    prepares: int = 0  # prepare passes run
    prepares_skipped: int = 0  # none: its deadline had passed when the pass woke (its tick did the work)
    prepares_late: int = 0  # passes that ended after their deadline (the tick started late by the excess)

    def as_dict(self) -> dict[str, float | int]:
        return {
            "gate_waits": self.gate_waits,
            "gate_timeouts": self.gate_timeouts,
            "prepares": self.prepares,
            "prepares_skipped": self.prepares_skipped,
            "prepares_late": self.prepares_late,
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
        self.gate_waits = 0
        self.gate_timeouts = 0
        self.prepares = 0
        self.prepares_skipped = 0
        self.prepares_late = 0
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
            gate_waits=self.gate_waits,
            gate_timeouts=self.gate_timeouts,
            prepares=self.prepares,
            prepares_skipped=self.prepares_skipped,
            prepares_late=self.prepares_late,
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


class TickGate(Protocol):
    """What a tick waits for after its release, at most ``max_wait_s`` (see the module's docstring)."""

    max_wait_s: float

    def bind(self, wake: Callable[[], None]) -> None:
        """``wake``: thread-safe; ends the loop's wait for the inputs."""
        ...

    def arm(self) -> None:
        """The loop waits for the inputs from now on: call ``wake`` once they are complete."""
        ...

    def disarm(self) -> None: ...

    def ready_at(self) -> float | None:
        """The loop-clock time at which this period's inputs were complete, or None while they are not."""
        ...

    def reset(self) -> None:
        """A tick starts: the inputs it gets are used; wait for new ones for the next."""
        ...


class ArrivalGate:
    """A follower's :class:`TickGate`: this period's inputs are complete when a state of every expected
    in-neighbour has arrived since the last tick. :meth:`arrived` is called from the thread that receives
    the states (Zenoh's); a wake-up is posted only when the set completes while the loop waits for it (one
    per period at most, none while the states come before the release)."""

    def __init__(self, expected: Iterable[int], max_wait_s: float) -> None:
        if not max_wait_s >= 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        self.max_wait_s = max_wait_s
        self._expected = frozenset(expected)
        self._fresh: set[int] = set()
        self._ready_at: float | None = None if self._expected else float("-inf")
        self._armed = False
        self._wake: Callable[[], None] | None = None
        self._lock = threading.Lock()

    def bind(self, wake: Callable[[], None]) -> None:
        self._wake = wake

    def arrived(self, robot_id: int, at_s: float) -> None:
        """A state of ``robot_id`` arrived at ``at_s`` (the loop's clock). Any thread."""
        if robot_id not in self._expected:
            return
        with self._lock:
            if self._ready_at is not None:
                return
            self._fresh.add(robot_id)
            if len(self._fresh) < len(self._expected):
                return
            self._ready_at = at_s
            wake = self._wake if self._armed else None
        if wake is not None:
            wake()

    def arm(self) -> None:
        with self._lock:
            self._armed = True

    def disarm(self) -> None:
        with self._lock:
            self._armed = False

    def ready_at(self) -> float | None:
        return self._ready_at

    def reset(self) -> None:
        with self._lock:
            self._fresh.clear()
            self._ready_at = None if self._expected else float("-inf")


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
        sleeper: Sleeper | None = None,
        gate: TickGate | None = None,
        prepare: Callable[[float], None] | None = None,
        prepare_lead_s: float = 0.0,
    ) -> None:
        """``phase``: called once at the start, returns the delay (s, in [0, period)) of the first deadline,
        e.g. to put this loop's ticks at a chosen phase of the wall clock; None: at once. ``on_overrun``: told
        of each overrun as it happens (when, how late, how long the work took). ``sleeper``: how the loop
        waits (default: asyncio's timers through ``sleep``). ``gate``: see the module's docstring; its
        ``max_wait_s`` must be shorter than the period. ``prepare``: called ``prepare_lead_s`` before each
        deadline with the clock's time (see the module's docstring); ``prepare_lead_s`` must be in
        [0, period), 0 or no ``prepare``: none."""
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._tick = tick
        self._clock = clock
        self._on_stats = on_stats
        self._stats_every_s = stats_every_s
        self.stats = LoopStats(window)
        self._phase = phase
        self._on_overrun = on_overrun
        self._sleeper: Sleeper = sleeper if sleeper is not None else AsyncioSleeper(clock, sleep)
        if gate is not None and not gate.max_wait_s < self.period_s:
            raise ValueError(
                f"the gate's max_wait_s ({gate.max_wait_s}) must be < the period ({self.period_s})"
            )
        self._gate = gate
        if not 0.0 <= prepare_lead_s < self.period_s:
            raise ValueError(f"prepare_lead_s must be in [0, {self.period_s}), got {prepare_lead_s}")
        self._prepare = prepare if prepare_lead_s > 0 else None
        self._prepare_lead_s = prepare_lead_s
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
        sleeper, gate, prepare, lead = self._sleeper, self._gate, self._prepare, self._prepare_lead_s
        if gate is not None:
            loop = asyncio.get_running_loop()

            def wake() -> None:  # from the thread that completed the inputs
                loop.call_soon_threadsafe(sleeper.wake)

            gate.bind(wake)
        while not self._stopping and (max_ticks is None or self.stats.ticks < max_ticks):
            deadline = t0 + k * period
            if prepare is not None:
                await sleeper.sleep_until(deadline - lead, wakeable=True)  # no spin: the deadline's is later
                if self._stopping:
                    break
                now = self._clock()
                if now < deadline:  # none when the deadline has passed (the first, after an overrun)
                    prepare(now)
                    self.stats.prepares += 1
                    if self._clock() > deadline:
                        self.stats.prepares_late += 1
                elif k:
                    self.stats.prepares_skipped += 1
            await sleeper.sleep_until(deadline)
            if self._stopping:
                break
            due = deadline
            if gate is not None:
                due = await self._wait_for_inputs(gate, deadline)
                if self._stopping:
                    break
                gate.reset()
            now = self._clock()
            lateness = max(0.0, now - due)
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

    async def _wait_for_inputs(self, gate: TickGate, release_s: float) -> float:
        """After the release: wait until the gate's inputs are complete or its window ends; when the tick was
        due (the release, the completing arrival, or the window's end)."""
        if gate.ready_at() is None:
            self.stats.gate_waits += 1
            limit = release_s + gate.max_wait_s
            gate.arm()
            try:
                if gate.ready_at() is None:
                    await self._sleeper.sleep_until(limit, wakeable=True)
            finally:
                gate.disarm()
            ready = gate.ready_at()
            if ready is None:
                self.stats.gate_timeouts += 1
                return limit
            return max(release_s, ready)
        return release_s
