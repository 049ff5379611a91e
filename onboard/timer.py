"""Sleeping until an absolute time on the monotonic clock, to the kernel's timer precision.

asyncio's timers wake late by up to a millisecond: the event loop turns the time to the next timer into an
``epoll_wait`` timeout in whole milliseconds, rounded up (``selectors.EpollSelector.select``). At 100 Hz that
put the tick lateness p99 at 1.0-2.1 ms whatever the load (docs/daemon.md, "The tick's timing").

:class:`TimerFdSleeper` arms a Linux ``timerfd`` on CLOCK_MONOTONIC (the clock of :func:`time.monotonic`)
at the absolute deadline (TFD_TIMER_ABSTIME: no drift from the time it takes to arm it) and lets the event
loop read its descriptor: the wake-up comes from the kernel's high-resolution timer. One ``timerfd_settime``
and one ``read`` per sleep; no spinning, so no CPU is spent waiting. A plain sleep shorter than
:data:`BLOCK_BELOW_S` blocks the thread instead. The calling thread's timer slack (50 µs
by default for SCHED_OTHER) is set to 1 µs where permitted (``prctl(PR_SET_TIMERSLACK)``).

:class:`AsyncioSleeper` is the portable fallback (and what the tests of the loop's logic use with a fake
clock: :class:`onboard.loop.FixedRateLoop` takes any :class:`Sleeper`).

Both have :meth:`wake`: end a *wakeable* sleep early, from the loop's thread (the neighbour gate of
:class:`onboard.loop.ArrivalGate` calls it through ``call_soon_threadsafe`` when the last in-neighbour's
state of the period has arrived). A wake while no wakeable sleep is pending is ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import os
import time
from collections.abc import Callable
from typing import Protocol

CLOCK_MONOTONIC = 1
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = 0o2000000
TFD_TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1000
BLOCK_BELOW_S = 0.001
"""A plain (not wakeable) sleep shorter than this blocks the loop's thread in ``clock_nanosleep`` (Python's
:func:`time.sleep`, the interpreter lock released) instead of a timerfd round trip through the event loop:
the sleep from the prepare pass to its deadline (``rates.prepare_lead_s``, 0.5 ms) wakes without the event
loop's two iterations (159-217 µs of a timerfd wake-up's median latency on this project's VM, a blocking
wait ~55 µs; see :data:`TICK_SPIN_S`), and costs a syscall instead of a second wake-up of the loop. The event
loop's other callbacks wait at most this long; a wakeable sleep (the neighbour gate's) never blocks."""
TICK_SPIN_S = 0.0002
"""The spin ``bench/bench_daemon.py`` compares (the daemon's is the fleet file's ``rates.tick_spin_s``,
default 0). When it was chosen, on this project's VM under SCHED_FIFO, a timerfd wake-up reached the Python
task 159-217 µs after the deadline at the median (a blocking read of the timerfd alone: ~55 µs; the event
loop's two iterations the rest), and waking 200 µs early and spinning the remainder put the median lateness
at 2-3 µs. Once the recorder's writer ran below the loop and the fleet's stand-ins below both, the timerfd
alone gave a lateness p99 of 12-160 µs in the fleet on a quiet host (208-383 µs on a slower one, where the
spin kept it at 26-122 µs), and the spin cost 1.0-2.5 points of a core per follower (docs/daemon.md, "The
tick's timing")."""


class TimerUnavailable(OSError):
    """No timerfd on this platform (not Linux, or the C library lacks it)."""


class Sleeper(Protocol):
    async def sleep_until(self, deadline_s: float, *, wakeable: bool = False) -> None:
        """Return at ``deadline_s`` on the monotonic clock (at once if it has passed), or earlier on
        :meth:`wake` when ``wakeable``."""
        ...

    def wake(self) -> None:
        """End the pending wakeable sleep now (loop thread only); nothing if none is pending."""
        ...

    def close(self) -> None: ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL:
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        lib = ctypes.CDLL(name, use_errno=True)
        lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.timerfd_settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.c_void_p,
        ]
    except (OSError, AttributeError) as e:
        raise TimerUnavailable(f"timerfd: {e}") from None
    return lib


class _Pending:
    """The one sleep in progress: its future and whether :meth:`wake` may end it."""

    def __init__(self) -> None:
        self.fut: asyncio.Future[None] | None = None
        self.wakeable = False

    def begin(self, loop: asyncio.AbstractEventLoop, wakeable: bool) -> asyncio.Future[None]:
        self.fut = loop.create_future()
        self.wakeable = wakeable
        return self.fut

    def end(self) -> None:
        self.fut = None
        self.wakeable = False

    def fire(self, only_wakeable: bool) -> None:
        fut = self.fut
        if fut is not None and not fut.done() and (self.wakeable or not only_wakeable):
            fut.set_result(None)


class TimerFdSleeper:
    """Absolute sleeps on CLOCK_MONOTONIC through a timerfd read by the running event loop."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, spin_s: float = 0.0) -> None:
        """``spin_s``: wake that much before a plain (not wakeable) deadline and spin on the clock up to it
        (costs up to ``spin_s`` of CPU per sleep; hides the wake-up latency up to ``spin_s``)."""
        if not 0.0 <= spin_s < 0.01:
            raise ValueError(f"spin_s must be in [0, 0.01) s, got {spin_s}")
        self._clock = clock
        self._spin_s = spin_s
        self._lib = _libc()
        fd = self._lib.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise TimerUnavailable(f"timerfd_create: {os.strerror(err)}")
        self._fd: int | None = fd
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending = _Pending()
        self._spec = _Itimerspec()
        self._deadline = 0.0
        with contextlib.suppress(OSError, AttributeError):  # best effort: a finer wake-up where permitted
            self._lib.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(TIMER_SLACK_NS), 0, 0, 0)

    def _attach(self) -> asyncio.AbstractEventLoop:
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            if self._fd is None:
                raise TimerUnavailable("timerfd closed")
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            loop.add_reader(self._fd, self._on_expired)
            self._loop = loop
        return loop

    def _arm(self, deadline_s: float) -> None:
        assert self._fd is not None
        sec = int(deadline_s)
        spec = self._spec
        spec.it_value.tv_sec = sec
        spec.it_value.tv_nsec = max(1, int((deadline_s - sec) * 1e9))  # 0 would disarm
        if self._lib.timerfd_settime(self._fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            raise TimerUnavailable(f"timerfd_settime: {os.strerror(ctypes.get_errno())}")

    def _on_expired(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(BlockingIOError, InterruptedError):
            os.read(self._fd, 8)
        if self._clock() >= self._deadline - 1e-6:  # not a stale expiry of an earlier, woken sleep
            self._pending.fire(only_wakeable=False)

    async def sleep_until(self, deadline_s: float, *, wakeable: bool = False) -> None:
        if deadline_s <= self._clock():
            return
        spin = 0.0 if wakeable else self._spin_s
        clock = self._clock
        wake_at = deadline_s - spin
        rest = wake_at - clock()
        if not wakeable and rest < BLOCK_BELOW_S:
            if rest > 0:
                time.sleep(rest)  # clock_nanosleep on CLOCK_MONOTONIC: never wakes before ``rest`` passed
        elif rest > 0:
            loop = self._attach()
            fut = self._pending.begin(loop, wakeable)
            self._deadline = wake_at
            self._arm(wake_at)
            try:
                await fut
            finally:
                self._pending.end()
        if spin:
            while clock() < deadline_s:
                pass

    def wake(self) -> None:
        self._pending.fire(only_wakeable=True)

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(Exception):
                self._loop.remove_reader(fd)
        with contextlib.suppress(OSError):
            os.close(fd)


class AsyncioSleeper:
    """The portable sleeper: asyncio's own timers (millisecond-rounded wake-ups), any clock and sleep."""

    def __init__(
        self,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] | None = None,
    ) -> None:
        self._clock = clock
        self._sleep = sleep
        self._pending = _Pending()

    async def sleep_until(self, deadline_s: float, *, wakeable: bool = False) -> None:
        delay = deadline_s - self._clock()
        if delay <= 0:
            return
        if self._sleep is not None and not wakeable:
            await self._sleep(delay)  # type: ignore[misc]
            return
        loop = asyncio.get_running_loop()
        fut = self._pending.begin(loop, wakeable)
        handle = loop.call_later(delay, self._pending.fire, False)
        try:
            await fut
        finally:
            handle.cancel()
            self._pending.end()

    def wake(self) -> None:
        self._pending.fire(only_wakeable=True)

    def close(self) -> None:
        return None


def best_sleeper(clock: Callable[[], float] = time.monotonic, spin_s: float = 0.0) -> Sleeper:
    """A :class:`TimerFdSleeper` (with ``spin_s``) where the platform has timerfd and ``clock`` is the
    monotonic clock it runs on; :class:`AsyncioSleeper` otherwise."""
    if clock is time.monotonic:
        with contextlib.suppress(TimerUnavailable):
            return TimerFdSleeper(clock, spin_s)
    return AsyncioSleeper(clock)
