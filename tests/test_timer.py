"""The timerfd sleeper on the real monotonic clock: never early, ended early only when wakeable."""

import asyncio
import sys
import time

import pytest

from onboard.timer import AsyncioSleeper, TimerFdSleeper, best_sleeper

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux's")


async def _deadlines(sl: TimerFdSleeper | AsyncioSleeper, n: int, step_s: float) -> list[float]:
    t0 = time.monotonic() + 0.002
    late = []
    for k in range(n):
        deadline = t0 + k * step_s
        await sl.sleep_until(deadline)
        late.append(time.monotonic() - deadline)
    return late


@linux
def test_timerfd_sleeps_until_the_absolute_deadline_never_before() -> None:
    sl = TimerFdSleeper()
    try:
        late = asyncio.run(_deadlines(sl, 40, 0.0013))
    finally:
        sl.close()
    assert min(late) >= 0.0  # the kernel timer never fires before the deadline it was armed with


@linux
def test_a_short_plain_sleep_blocks_the_thread_instead_of_arming_the_timer() -> None:
    """Below BLOCK_BELOW_S a plain sleep is a clock_nanosleep in the loop's thread (never early, no event-loop
    iteration); a wakeable one still goes through the timerfd, so that a wake can end it."""
    from onboard.timer import BLOCK_BELOW_S

    sl = TimerFdSleeper()
    armed: list[float] = []
    arm = sl._arm
    sl._arm = lambda d: (armed.append(d), arm(d))[1]  # type: ignore[method-assign]

    async def main() -> list[float]:
        late = []
        for step in (0.0003, BLOCK_BELOW_S / 2):
            deadline = time.monotonic() + step
            await sl.sleep_until(deadline)
            late.append(time.monotonic() - deadline)
        assert armed == []  # neither armed the timerfd
        deadline = time.monotonic() + 0.0003
        await sl.sleep_until(deadline, wakeable=True)
        late.append(time.monotonic() - deadline)
        assert armed == [deadline]
        return late

    try:
        late = asyncio.run(main())
    finally:
        sl.close()
    assert min(late) >= 0.0


@linux
def test_timerfd_past_deadline_returns_at_once_and_wake_ends_only_wakeable_sleeps() -> None:
    sl = TimerFdSleeper()

    async def main() -> tuple[float, float, float]:
        loop = asyncio.get_running_loop()
        t = time.monotonic()
        await sl.sleep_until(t - 1.0)  # passed: no wait
        passed = time.monotonic() - t
        # a wakeable sleep of 5 s ended by a wake 20 ms in
        loop.call_later(0.02, sl.wake)
        t = time.monotonic()
        await sl.sleep_until(t + 5.0, wakeable=True)
        woken = time.monotonic() - t
        # a plain sleep ignores the wake and lasts to its deadline
        loop.call_later(0.005, sl.wake)
        t = time.monotonic()
        await sl.sleep_until(t + 0.05)
        plain = time.monotonic() - t
        return passed, woken, plain

    try:
        passed, woken, plain = asyncio.run(main())
    finally:
        sl.close()
    assert passed < 0.5
    assert 0.02 <= woken < 4.0
    assert plain >= 0.05


@linux
def test_a_stale_expiry_does_not_end_the_next_sleep() -> None:
    """A woken sleep leaves its timer armed; its expiry must not end a later, longer sleep."""
    sl = TimerFdSleeper()

    async def main() -> float:
        loop = asyncio.get_running_loop()
        t = time.monotonic()
        loop.call_later(0.001, sl.wake)
        await sl.sleep_until(t + 0.01, wakeable=True)  # woken at ~1 ms; the timer still fires at 10 ms
        await asyncio.sleep(0.02)  # the stale expiry happens here, unread
        t2 = time.monotonic()
        await sl.sleep_until(t2 + 0.05)
        return time.monotonic() - t2

    try:
        slept = asyncio.run(main())
    finally:
        sl.close()
    assert slept >= 0.05


def test_asyncio_sleeper_same_contract() -> None:
    sl = AsyncioSleeper()

    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        loop.call_later(0.02, sl.wake)
        t = time.monotonic()
        await sl.sleep_until(t + 5.0, wakeable=True)
        woken = time.monotonic() - t
        loop.call_later(0.005, sl.wake)
        t = time.monotonic()
        await sl.sleep_until(t + 0.05)
        return woken, time.monotonic() - t

    woken, plain = asyncio.run(main())
    assert 0.02 <= woken < 4.0
    assert plain >= 0.05 - 0.002  # asyncio's own timers may wake a hair early (its clock resolution)


def test_best_sleeper_uses_the_timerfd_only_on_the_monotonic_clock() -> None:
    fake = best_sleeper(lambda: 0.0)
    assert isinstance(fake, AsyncioSleeper)
    real = best_sleeper()
    try:
        if sys.platform.startswith("linux"):
            assert isinstance(real, TimerFdSleeper)
    finally:
        real.close()
