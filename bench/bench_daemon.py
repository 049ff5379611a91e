"""Benchmarks of the daemon's pieces (prints numbers; not a test).

    .venv/bin/python bench/bench_daemon.py [--seconds S]

1. wire codec: encode and decode+validate rates of the 100-byte state message;
2. one follower control step (robot 3 of paper-experiment: frame, η, FT-PPC, allocation) and one leader step;
3. the fixed-rate loop at 100 Hz on the real clock running the follower step, with each sleeper (asyncio's
   timers, the timerfd, the timerfd with the daemon's short spin), against a bare asyncio loop (absolute
   deadlines, no work) measured in the same run: lateness p50/p99/max, overruns, CPU, p99 ratio. Run it as
   the daemons run (``chrt -f 50`` where permitted) to see their conditions;
4. the status message's neighbour-age quantiles: sorting every age seen (the old way) against LogHistogram;
5. neighbour state through a real router on 127.0.0.1 (client -> router -> client), 100 Hz for S seconds:
   one-way delay from the sender's wall time (same host, same clock) p50/p99/max and losses.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import socket
import statistics
import time
from collections.abc import Callable

import zenoh

from onboard import wire
from onboard.bus.config import router_config, session_config
from onboard.core.config import ZenohConfig
from onboard.core.formation import Formation, initial_states
from onboard.core.neighbours import NeighbourState
from onboard.core.robot import FollowerController, LeaderController
from onboard.fleetfile import load_scenario
from onboard.loop import FixedRateLoop
from onboard.timer import TICK_SPIN_S, AsyncioSleeper, Sleeper, TimerFdSleeper


def sched_name() -> str:
    return {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO"}.get(os.sched_getscheduler(0), "other")


def rate(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


async def bare_loop(rate_hz: float, ticks: int) -> list[float]:
    """The baseline: asyncio.sleep to absolute deadlines, no work; each wake-up's lateness in µs."""
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    out: list[float] = []
    for k in range(1, ticks + 1):
        deadline = t0 + k * period
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        out.append(max(0.0, time.monotonic() - deadline) * 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    cfg = load_scenario("paper-experiment")
    f = Formation.from_config(cfg)
    s0 = initial_states(cfg, f)
    msg = NeighbourState(1, 7, time.time_ns(), s0[1], 4)
    b = wire.encode(msg)
    print(
        f"wire: {len(b)} bytes; encode {rate(lambda: wire.encode(msg), 100_000):,.0f}/s; "
        f"decode+validate {rate(lambda: wire.decode(b, expected_id=1), 100_000):,.0f}/s"
    )

    fol = FollowerController(cfg, f, 3)
    nbs = {1: s0[1], 2: s0[2]}
    fol.start(0.0, s0[3], nbs)
    k = [0]

    def fstep() -> None:
        k[0] += 1
        fol.step(k[0] * 0.01, 0.01, s0[3], nbs)

    lead = LeaderController(cfg)
    n = 20_000
    print(
        f"control step: follower {1e6 / rate(fstep, n):.1f} µs, leader "
        f"{1e6 / rate(lambda: lead.step(1.0, s0[0]), n):.1f} µs"
    )

    # the status message's neighbour-age quantiles, 70 s into a run of a follower with two in-neighbours
    import random

    from onboard.core.stats import LogHistogram

    ages = [random.lognormvariate(-6.2, 0.6) for _ in range(14_000)]
    hist = LogHistogram()
    hist.extend(ages)
    n_q = 50
    t0 = time.perf_counter()
    for _ in range(n_q):
        s = sorted(ages)
        _ = (s[len(s) // 2], s[int(0.99 * (len(s) - 1))])
    sort_us = (time.perf_counter() - t0) / n_q * 1e6
    t0 = time.perf_counter()
    for _ in range(n_q):
        _ = (hist.quantile(0.5), hist.quantile(0.99))
    hist_us = (time.perf_counter() - t0) / n_q * 1e6
    print(
        f"neighbour-age p50+p99 over {len(ages)} ages (one kind; the status had two, every 0.5 s): sorting "
        f"{sort_us:.0f} µs (the old way, baseline), LogHistogram {hist_us:.0f} µs, "
        f"{sort_us / hist_us:.1f}x less"
    )

    ticks = int(args.seconds * 100)

    def cpu_s() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    c0, w0 = cpu_s(), time.monotonic()
    bare = asyncio.run(bare_loop(100.0, ticks))
    bare_cpu = (cpu_s() - c0) / (time.monotonic() - w0) * 100
    print(
        f"bare asyncio loop 100 Hz, {ticks} ticks (baseline): lateness p50 {pct(bare, 0.5):.0f} µs, "
        f"p99 {pct(bare, 0.99):.0f} µs, max {max(bare):.0f} µs; CPU {bare_cpu:.2f} % of a core "
        f"(scheduling: {sched_name()})"
    )
    sleepers: list[tuple[str, Callable[[], Sleeper]]] = [
        ("asyncio timers (the loop before timerfd)", AsyncioSleeper),
        ("timerfd", TimerFdSleeper),
        (
            f"timerfd + {TICK_SPIN_S * 1e6:.0f} µs spin (the daemon's)",
            lambda: TimerFdSleeper(spin_s=TICK_SPIN_S),
        ),
    ]
    for name, make in sleepers:
        sl = make()
        lp = FixedRateLoop(100.0, lambda now, dt, late: fstep(), sleeper=sl)  # with a real follower step
        c0, w0 = cpu_s(), time.monotonic()
        asyncio.run(lp.run(max_ticks=ticks))
        cpu = (cpu_s() - c0) / (time.monotonic() - w0) * 100
        sl.close()
        snap = lp.stats.snapshot()
        print(
            f"FixedRateLoop 100 Hz + follower step, {name}: {snap.loop_hz:.2f} Hz, "
            f"lateness p50 {snap.lateness_p50_us:.0f} µs, p99 {snap.lateness_p99_us:.0f} µs, "
            f"max {snap.lateness_max_us:.0f} µs, overruns {snap.overruns}; CPU {cpu:.2f} %; "
            f"p99 / bare loop {snap.lateness_p99_us / max(pct(bare, 0.99), 1.0):.2f}x"
        )

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    z = ZenohConfig(connect=(ep,), router_listen=(ep,))
    router = zenoh.open(router_config(z))
    a, c = zenoh.open(session_config(z)), zenoh.open(session_config(z))
    delays: list[float] = []
    seqs: set[int] = set()

    def on(sample: zenoh.Sample) -> None:
        m = wire.decode(sample.payload.to_bytes(), expected_id=1)
        delays.append(time.time_ns() - m.sent_unix_ns)
        seqs.add(m.seq)

    sub = c.declare_subscriber("b/x/robot/1/state", on)
    pub = a.declare_publisher("b/x/robot/1/state", priority=zenoh.Priority.REAL_TIME, express=True)
    time.sleep(0.3)
    total = int(args.seconds * 100)
    t_next = time.monotonic()
    for i in range(total):
        pub.put(wire.encode(NeighbourState(1, i, time.time_ns(), s0[1], 4)))
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.2)
    sub.undeclare()
    for s in (a, c, router):
        s.close()
    us = [d / 1e3 for d in delays]
    print(
        f"zenoh client->router->client, {total} states at 100 Hz: received {len(seqs)}, one-way p50 "
        f"{statistics.median(us):.0f} µs, p99 {pct(us, 0.99):.0f} µs, max {max(us):.0f} µs"
    )


if __name__ == "__main__":
    main()
