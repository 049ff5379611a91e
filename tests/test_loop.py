import asyncio

import pytest

from onboard.loop import FixedRateLoop, LoopSnapshot, Overrun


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
