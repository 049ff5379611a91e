import asyncio

import pytest

from onboard.loop import ArrivalGate, FixedRateLoop, LoopSnapshot, Overrun


class FakeClock:
    """A clock that moves only when the loop sleeps or a tick works; sleep adds a fixed wake-up lag."""

    def __init__(self, lag_s: float = 0.0) -> None:
        self.t = 1000.0
        self.lag_s = lag_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    async def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s + self.lag_s


def run(loop: FixedRateLoop, n: int) -> None:
    asyncio.run(loop.run(max_ticks=n))


def test_absolute_deadlines_dt_and_lateness() -> None:
    clk = FakeClock(lag_s=0.0002)
    starts: list[float] = []
    dts: list[float] = []

    def tick(now: float, dt: float, late: float) -> None:
        starts.append(now)
        dts.append(dt)
        clk.t += 0.003  # 3 ms of work

    lp = FixedRateLoop(100.0, tick, clock=clk, sleep=clk.sleep)
    run(lp, 50)
    # deadlines are t0 + k/100: the wake-up lag does not accumulate
    for k, s in enumerate(starts):
        assert s == pytest.approx(1000.0 + k * 0.01 + (0.0002 if k else 0.0), abs=1e-9)
    assert dts[0] == pytest.approx(0.01)
    assert all(d == pytest.approx(0.01) for d in dts[2:])
    snap = lp.stats.snapshot()
    assert snap.ticks == 50 and snap.overruns == 0 and snap.skipped == 0
    assert snap.lateness_p50_us == pytest.approx(200.0)
    assert snap.lateness_max_us == pytest.approx(200.0)
    assert snap.loop_hz == pytest.approx(100.0, rel=1e-3)


def test_overrun_skips_whole_periods_and_passes_measured_dt() -> None:
    clk = FakeClock()
    dts: list[float] = []
    starts: list[float] = []

    def tick(now: float, dt: float, late: float) -> None:
        starts.append(now)
        dts.append(dt)
        if len(starts) == 3:
            clk.t += 0.025  # 25 ms: the deadlines at +10 ms and +20 ms pass
        else:
            clk.t += 0.001

    seen: list[Overrun] = []
    lp = FixedRateLoop(100.0, tick, clock=clk, sleep=clk.sleep, on_overrun=seen.append)
    run(lp, 6)
    rel = [round((s - 1000.0) * 1000, 6) for s in starts]
    assert rel == [0.0, 10.0, 20.0, 50.0, 60.0, 70.0]  # 30 and 40 skipped, never back to back
    assert len(seen) == 1 and seen[0].skipped == 2
    assert seen[0].deadline_s == pytest.approx(1000.02) and seen[0].late_s == pytest.approx(0.0)
    assert seen[0].work_s == pytest.approx(0.025)
    assert dts[3] == pytest.approx(0.03)
    s = lp.stats.snapshot()
    assert s.overruns == 1 and s.skipped == 2
    assert s.dt_max_ms == pytest.approx(30.0)


def test_late_wakeup_counts_as_overrun_when_past_the_next_deadline() -> None:
    clk = FakeClock()
    n = 0

    async def sleep(s: float) -> None:
        nonlocal n
        n += 1
        clk.t += s + (0.015 if n == 2 else 0.0)  # one wake-up 15 ms late

    seen: list[Overrun] = []
    lp = FixedRateLoop(100.0, lambda now, dt, late: None, clock=clk, sleep=sleep, on_overrun=seen.append)
    run(lp, 5)
    s = lp.stats.snapshot()
    assert s.lateness_max_us == pytest.approx(15000.0)
    assert s.overruns == 1 and s.skipped == 1
    assert [(round(o.late_s, 6), o.skipped) for o in seen] == [(0.015, 1)]


def test_stats_callback_periodic_and_stop() -> None:
    clk = FakeClock()
    snaps: list[LoopSnapshot] = []
    lp: FixedRateLoop

    def tick(now: float, dt: float, late: float) -> None:
        if lp.stats.ticks >= 250:
            lp.stop()

    lp = FixedRateLoop(100.0, tick, clock=clk, sleep=clk.sleep, on_stats=snaps.append, stats_every_s=1.0)
    asyncio.run(lp.run())
    assert lp.stats.ticks == 250
    assert len(snaps) == 2  # after 1 s and 2 s
    assert set(snaps[0].as_dict()) >= {
        "loop_hz",
        "lateness_p50_us",
        "lateness_p99_us",
        "lateness_max_us",
        "overruns",
        "skipped",
        "ticks",
    }


def test_real_clock_runs_at_rate() -> None:
    lp = FixedRateLoop(100.0, lambda now, dt, late: None)
    asyncio.run(lp.run(max_ticks=50))
    s = lp.stats.snapshot()
    assert s.ticks == 50
    assert 90 < s.loop_hz < 101  # whole periods only: never faster than the rate
    assert s.overruns <= 3  # the machine may be busy with other work


def test_bad_rate() -> None:
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, lambda now, dt, late: None)


def test_reset_starts_counting_afresh() -> None:
    clk = FakeClock()
    n = 0

    def tick(now: float, dt: float, late: float) -> None:
        nonlocal n
        n += 1
        clk.t += 0.025 if n == 2 else 0.001
        if n == 5:
            lp.stats.reset()

    lp = FixedRateLoop(100.0, tick, clock=clk, sleep=clk.sleep)
    run(lp, 8)
    s = lp.stats.snapshot()
    assert n == 13  # max_ticks counts the ticks since the reset
    assert s.ticks == 8 and s.overruns == 0 and s.skipped == 0 and s.lateness_max_us == 0.0


def test_phase_delays_the_first_deadline_and_all_after_it() -> None:
    clk = FakeClock()
    starts: list[float] = []
    lp = FixedRateLoop(100.0, lambda now, dt, late: starts.append(now), clock=clk, sleep=clk.sleep,
                       phase=lambda: 0.0234)  # fmt: skip
    run(lp, 3)
    assert [round((s - 1000.0) * 1e3, 6) for s in starts] == [3.4, 13.4, 23.4]  # 23.4 ms mod 10 ms


# ----------------------------------------------------------------------------- the neighbour gate


class GateSleeper:
    """A sleeper on the fake clock that delivers scheduled state arrivals to the gate while it sleeps."""

    def __init__(self, clk: FakeClock, arrivals: list[tuple[float, int]]) -> None:
        self.clk = clk
        self.arrivals = sorted(arrivals)
        self.gate: ArrivalGate | None = None
        self.woken = False

    async def sleep_until(self, deadline_s: float, *, wakeable: bool = False) -> None:
        while self.arrivals and self.arrivals[0][0] <= deadline_s:
            t, rid = self.arrivals.pop(0)
            self.clk.t = max(self.clk.t, t)
            assert self.gate is not None
            self.gate.arrived(rid, t)
            await asyncio.sleep(0)  # the wake-up posted with call_soon_threadsafe runs here
            if self.woken:
                self.woken = False
                if wakeable:
                    return
        self.clk.t = max(self.clk.t, deadline_s)

    def wake(self) -> None:
        self.woken = True

    def close(self) -> None:
        pass


def gated_run(
    arrivals: list[tuple[float, int]], n: int, max_wait_s: float = 0.004
) -> tuple[list[float], list[float], FixedRateLoop]:
    clk = FakeClock()
    sl = GateSleeper(clk, arrivals)
    gate = ArrivalGate((1, 2), max_wait_s)
    sl.gate = gate
    starts: list[float] = []
    lates: list[float] = []

    def tick(now: float, dt: float, late: float) -> None:
        starts.append(round((now - 1000.0) * 1e3, 6))
        lates.append(round(late * 1e6, 3))

    lp = FixedRateLoop(100.0, tick, clock=clk, sleeper=sl, gate=gate)
    run(lp, n)
    return starts, lates, lp


def on_time(k: int) -> list[tuple[float, int]]:
    """Both in-neighbours' states of period k, arrived before its release (0.5 and 0.2 ms before)."""
    return [(1000.0 + k * 0.01 - 0.0005, 1), (1000.0 + k * 0.01 - 0.0002, 2)]


def test_gate_releases_at_the_deadline_when_the_states_are_there() -> None:
    starts, lates, lp = gated_run([a for k in range(5) for a in on_time(k)], 4)
    assert starts == [0.0, 10.0, 20.0, 30.0]
    assert lates == [0.0] * 4
    s = lp.stats.snapshot()
    assert s.gate_waits == 0 and s.gate_timeouts == 0


def test_gate_waits_for_the_last_state_and_measures_lateness_from_its_arrival() -> None:
    # period 2: robot 2's state comes 3 ms after the release; the tick runs at its arrival, not a period later
    arrivals = [*on_time(0), *on_time(1), (1000.0195, 1), (1000.023, 2), *on_time(3)]
    starts, lates, lp = gated_run(arrivals, 4)
    assert starts == [0.0, 10.0, 23.0, 30.0]  # the deadlines stay absolute: 30 ms, not 33 ms
    assert lates == [0.0] * 4
    s = lp.stats.snapshot()
    assert s.gate_waits == 1 and s.gate_timeouts == 0


def test_gate_window_ends_at_max_wait_without_the_state() -> None:
    starts, lates, lp = gated_run([*on_time(0), (1000.0095, 1), *on_time(2)], 3)
    assert starts == [0.0, 14.0, 20.0]  # nothing from robot 2 in period 1: released 4 ms after the deadline
    assert lates == [0.0] * 3  # lateness counts from the window's end
    s = lp.stats.snapshot()
    assert s.gate_waits == 1 and s.gate_timeouts == 1
    starts, lates, lp = gated_run(on_time(0), 3)
    assert starts == [0.0, 14.0, 24.0]
    assert lp.stats.snapshot().gate_timeouts == 2


def test_gate_window_must_be_shorter_than_the_period() -> None:
    with pytest.raises(ValueError, match="max_wait_s"):
        FixedRateLoop(100.0, lambda now, dt, late: None, gate=ArrivalGate((1,), 0.01))
    with pytest.raises(ValueError, match="max_wait_s"):
        ArrivalGate((1,), -0.001)


def test_arrival_gate_wakes_only_when_armed_and_complete() -> None:
    woken: list[int] = []
    g = ArrivalGate((1, 2), 0.004)
    g.bind(lambda: woken.append(1))
    g.arrived(1, 5.0)
    g.arrived(1, 5.1)  # a second state of the same robot does not complete the set
    g.arrived(7, 5.2)  # not an in-neighbour
    assert g.ready_at() is None
    g.arrived(2, 5.3)
    assert g.ready_at() == 5.3 and woken == []  # complete before the loop waited: no wake-up posted
    g.reset()
    assert g.ready_at() is None
    g.arm()
    g.arrived(2, 6.0)
    g.arrived(1, 6.1)
    assert g.ready_at() == 6.1 and woken == [1]
    g.arrived(1, 6.2)  # already complete: nothing more
    assert woken == [1]
    assert ArrivalGate((), 0.0).ready_at() == float("-inf")  # a robot without in-neighbours never waits


# ----------------------------------------------------------------------------- the prepare pass


class StepSleeper:
    """A sleeper on the fake clock: jumps to each deadline (a fixed wake-up lag after it), and notes each
    sleep as (deadline - 1000 s in ms, wakeable)."""

    def __init__(self, clk: FakeClock) -> None:
        self.clk = clk
        self.sleeps: list[tuple[float, bool]] = []

    async def sleep_until(self, deadline_s: float, *, wakeable: bool = False) -> None:
        self.sleeps.append((round((deadline_s - 1000.0) * 1e3, 6), wakeable))
        if deadline_s > self.clk.t:
            self.clk.t = deadline_s + self.clk.lag_s

    def wake(self) -> None:
        pass

    def close(self) -> None:
        pass


def prepared_run(
    lead_s: float, prepare_work_s: float, n: int, lag_s: float = 0.0
) -> tuple[list[tuple[str, float]], list[float], StepSleeper, FixedRateLoop]:
    clk = FakeClock(lag_s)
    sl = StepSleeper(clk)
    calls: list[tuple[str, float]] = []
    lates: list[float] = []

    def prepare(now: float) -> None:
        calls.append(("prepare", round((now - 1000.0) * 1e3, 6)))
        clk.t += prepare_work_s

    def tick(now: float, dt: float, late: float) -> None:
        calls.append(("tick", round((now - 1000.0) * 1e3, 6)))
        lates.append(round(late * 1e6, 3))
        clk.t += 0.001

    lp = FixedRateLoop(100.0, tick, clock=clk, sleeper=sl, prepare=prepare, prepare_lead_s=lead_s)
    run(lp, n)
    return calls, lates, sl, lp


def test_prepare_runs_its_lead_before_each_deadline_and_the_tick_stays_on_its_deadline() -> None:
    calls, lates, sl, lp = prepared_run(0.0005, 0.0002, 3)
    # the first deadline is the loop's start: no time to prepare before it
    assert calls == [("tick", 0.0), ("prepare", 9.5), ("tick", 10.0), ("prepare", 19.5), ("tick", 20.0)]
    assert lates == [0.0, 0.0, 0.0]
    # the sleep to the prepare pass is a wakeable one (no spin: only the deadline's sleep spins)
    assert sl.sleeps[2:4] == [(9.5, True), (10.0, False)]
    s = lp.stats.snapshot()
    assert (s.prepares, s.prepares_skipped, s.prepares_late) == (2, 0, 0)
    assert s.as_dict()["prepares"] == 2


def test_a_prepare_pass_longer_than_its_lead_makes_the_tick_late_by_the_excess() -> None:
    calls, lates, _, lp = prepared_run(0.0005, 0.0008, 3)
    assert calls == [("tick", 0.0), ("prepare", 9.5), ("tick", 10.3), ("prepare", 19.5), ("tick", 20.3)]
    assert lates == [0.0, 300.0, 300.0]  # counted from the deadline, as any late start
    s = lp.stats.snapshot()
    assert (s.prepares, s.prepares_skipped, s.prepares_late) == (2, 0, 2)


def test_no_prepare_pass_once_its_deadline_has_passed() -> None:
    # a 1 ms wake-up lag: the prepare pass wakes 0.5 ms after the deadline and leaves the work to the tick
    calls, lates, _, lp = prepared_run(0.0005, 0.0002, 3, lag_s=0.001)
    assert calls == [("tick", 0.0), ("tick", 10.5), ("tick", 20.5)]
    assert lates == [0.0, 500.0, 500.0]
    s = lp.stats.snapshot()
    assert (s.prepares, s.prepares_skipped, s.prepares_late) == (0, 2, 0)  # the first deadline is not counted


def test_no_prepare_pass_without_a_lead_and_a_lead_must_be_shorter_than_the_period() -> None:
    calls, _, sl, _ = prepared_run(0.0, 0.0002, 2)
    assert calls == [("tick", 0.0), ("tick", 10.0)]
    assert sl.sleeps == [(0.0, False), (10.0, False)]
    for bad in (0.01, -0.0001):
        with pytest.raises(ValueError, match="prepare_lead_s"):
            FixedRateLoop(100.0, lambda now, dt, late: None, prepare=lambda now: None, prepare_lead_s=bad)


def test_a_follower_prepares_before_the_release_and_ticks_when_its_gate_completes() -> None:
    clk = FakeClock()
    sl = GateSleeper(clk, [*on_time(0), (1000.0105, 1), (1000.012, 2)])
    gate = ArrivalGate((1, 2), 0.004)
    sl.gate = gate
    calls: list[tuple[str, float]] = []
    lp = FixedRateLoop(
        100.0,
        lambda now, dt, late: calls.append(("tick", round((now - 1000.0) * 1e3, 6))),
        clock=clk,
        sleeper=sl,
        gate=gate,
        prepare=lambda now: calls.append(("prepare", round((now - 1000.0) * 1e3, 6))),
        prepare_lead_s=0.0005,
    )
    run(lp, 2)
    assert calls == [("tick", 0.0), ("prepare", 9.5), ("tick", 12.0)]
