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

    .venv/bin/python bench/bench_daemon.py --tick-cpu [--robot K ...] [--ticks N] [--repeat R] [--pace-ms MS]
                                           [--baseline REV] [--no-baseline]

6. ``--tick-cpu`` (only this): the CPU of one control tick of a RUNNING daemon, without the fleet, this
   checkout against a baseline commit (default f13928e, the code before the tick's CPU work; checked out with
   ``git worktree add`` into a temporary directory, removed at the end) in fresh processes, alternately,
   ``--repeat`` times each; the least of the repeats counts. Each worker runs robot K of paper-experiment
   (default 2, a follower; 0 is the leader) as a :class:`onboard.daemon.Daemon` on fake clocks advanced 10 ms
   a tick, its motor board a polled byte link with the firmware's session logic (onboard.link.SerialLink,
   the real decoder and encoder), the recorder writing MCAP, no Zenoh session: the tick's inputs (two
   Telemetry frames, the in-neighbours' states, the out-neighbours' heartbeats at 10 Hz) are encoded before
   the measurement and put where the serial link and Zenoh's callback put them. It prints per tick: the
   loop thread's CPU (``time.thread_time``), the process's (the recorder's writer thread included), and the
   pieces, each on its own CPU timer in a second pass (the timers cost a little: "the rest" absorbs it),
   with the ratios current / baseline; and whether both wrote the same torque frames (their bytes hashed)
   and ended with the same estimate. Private names of the daemon are used (``_tick``, ``bus._states``):
   a baseline must have them. ``--pace-ms MS``: every worker also runs with a sleep of MS before each tick
   (the fleet's rhythm: a tick, then the rest of the period idle while other processes run), and the ratio
   paced / back to back is printed: what a tick costs when its code and data are no longer in the caches.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from onboard import wire
from onboard.bus.config import router_config, session_config
from onboard.core.config import DEFAULT_PREPARE_LEAD_S, ZenohConfig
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


ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BASELINE = "f13928e"
PIECES = [
    ("d.board", "read", "telemetry in (poll, decode, board)"),
    ("d", "_on_frame", "estimator (both frames)"),
    ("d.bus", "deliver_states", "neighbour states (decode, cache)"),
    ("d.cache", "fresh_views", "neighbour views"),
    ("d", "_problem", "health checks"),
    ("d", "_control", "control step"),
    ("d.board", "write", "torque frame (encode, write)"),
    ("d", "_publish", "own state (encode)"),
    ("d", "_record", "recording (the row)"),
    ("d", "_publish_health", "health message (10 Hz)"),
]
"""(object, method, label) of the tick's pieces, each wrapped in a CPU timer by the worker."""

# The worker: one daemon driven tick by tick (see the module docstring, item 6); prints its figures as JSON.
TICK_WORKER = r"""
import asyncio, dataclasses, hashlib, json, math, os, shutil, sys, tempfile, time
from firmware_protocol import Decoder, Encoder
from firmware_protocol.mcu import McuStateMachine
from onboard import logging as olog
from onboard import wire
from onboard.core.formation import Formation, initial_states
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.core.statemachine import State
from onboard.daemon import Daemon, DaemonOptions
from onboard.fleetfile import load_scenario
from onboard.hardware.motor_board import _SerialLinkAdapter
from onboard.link import SerialLink
from onboard.link.bytelink import ByteLink
from onboard.recording import columns, open_recorder

RID, TICKS = int(sys.argv[1]), int(sys.argv[2])
PERIOD, V = 0.01, 0.2  # the control period; the robots' speed along their headings (m/s)
clock = {"mono": 1000.0, "wall": 1.8e9}
mono, wall = (lambda: clock["mono"]), (lambda: clock["wall"])
now_us = lambda: int((clock["mono"] - 1000.0) * 1e6) & 0xFFFFFFFF


class Board(ByteLink):
    # The MCU behind a polled byte link: its session logic answers during the bring-up; from RUNNING on,
    # its frames are encoded before the measurement and what the daemon writes is only hashed.

    def __init__(self):
        self.mcu, self.enc, self.dec = McuStateMachine(firmware_id=0xF00D), Encoder(), Decoder()
        self.rx, self.live, self.sha, self._open = bytearray(), True, hashlib.sha256(), False

    async def open(self):
        self._open, self._never = True, asyncio.Event()

    async def read(self):
        await self._never.wait()
        return b""

    def write(self, data):
        if self.live:
            for m in self.dec.feed(data):
                for r in self.mcu.on_message(m, now_us()):
                    self.rx += self.enc.encode(r)
        else:
            self.sha.update(data)

    async def close(self):
        self._open = False

    @property
    def is_open(self):
        return self._open

    def set_reading_paused(self, paused):
        pass

    def read_nowait(self):
        out = bytes(self.rx)
        self.rx.clear()
        return out


async def main():
    olog.configure("json", "error")
    cfg = load_scenario("paper-experiment")
    cfg = dataclasses.replace(
        cfg,
        sensors=dataclasses.replace(cfg.sensors, calibration_s=0.5),
        failsafe=dataclasses.replace(cfg.failsafe, funnel_margin=1e9),  # the fake plant does not follow
        duration_s=1e6,
    )
    cpr, r_m = cfg.sensors.encoder_counts_per_rev, cfg.vehicle.wheel_radius_m
    s0 = initial_states(cfg, Formation.from_config(cfg))
    board = Board()

    def factory(dev, baud, on_msg, on_conn):
        return _SerialLinkAdapter(
            SerialLink(dev, baud, on_msg, on_state=on_conn, polled=True, link_factory=lambda: board)
        )

    d = Daemon(DaemonOptions(cfg, RID, "fake", 1), link_factory=factory, wall=wall, mono=mono)
    tmp = tempfile.mkdtemp()
    d.recorder = open_recorder(
        os.path.join(tmp, "r.mcap"),
        columns(d.rid, d.role, d.in_neighbours),
        {"robot_id": d.rid, "role": d.role, "k_eta": cfg.funnel.k_eta, "scenario": cfg.name},
    )
    link_task = asyncio.ensure_future(d.board.run())
    for _ in range(3):
        await asyncio.sleep(0)
    d.sm.booted(wall(), "bench")
    k_frames, moving, seq = [0], [False], [0]

    def telemetry(ahead):  # the two 200 Hz frames of the tick `ahead` periods from now
        out = b""
        for j in range(2):
            k_frames[0] += moving[0]
            t = k_frames[0] * 0.005
            left = V * t / r_m * cpr / (2 * math.pi)
            right = left * (1.0 + 0.002 * math.sin(t))
            c = (int(left), int(left), int(right), int(right))
            g = (3, -2, 40 + k_frames[0] % 3 - 1 if moving[0] else 40)
            t_us = now_us() + ahead * 10_000 - 5000 + 5000 * j
            out += board.enc.encode(board.mcu.telemetry(t_us, c, g, (12, -4, 16390)))
        return out

    def states(ahead):  # the in-neighbours' states of that tick, the out-neighbours' heartbeats at 10 Hz
        seq[0] += 1
        t_ns = int((wall() + ahead * PERIOD - 0.002) * 1e9)
        dist = V * k_frames[0] * 0.005
        out = []
        for j in d.in_neighbours + (d.out_neighbours if seq[0] % 10 == 0 else ()):
            a = s0[j]
            x, y = a.x_m + dist * math.cos(a.yaw_rad), a.y_m + dist * math.sin(a.yaw_rad)
            s = RobotState(x, y, a.yaw_rad, V * moving[0], 0.0, a.yaw_rad, 0.0)
            out.append((j, wire.encode(NeighbourState(j, seq[0], t_ns, s, int(State.RUNNING), 7))))
        return out

    def step(tlm, sts):
        clock["mono"] += PERIOD
        clock["wall"] += PERIOD
        board.rx += tlm
        m, w = mono(), wall()
        for j, p in sts:
            d.bus._states.append((j, p, w - 0.001, m - 0.001))
        d._tick(m, PERIOD, 0.0)

    for i in range(3000):  # bring-up: handshake, Config, calibration, start, arming, RUNNING
        board.mcu.tick(now_us())
        step(telemetry(0), states(0))
        await asyncio.sleep(0)
        if d.sm.state is State.READY and d.sm.start_at_unix_s is None:
            d._on_command("start", json.dumps({"at_unix_s": wall() + 1.0}).encode())
        if d.sm.state is State.RUNNING:
            break
    if d.sm.state is not State.RUNNING:
        raise SystemExit(f"the bench daemon did not reach RUNNING: {d.sm.state.name}")
    moving[0], board.live = True, False
    inputs = iter([(telemetry(i + 1), states(i + 1)) for i in range(2 * TICKS + 100)])
    for _ in range(100):
        step(*next(inputs))
    tt, pt = time.thread_time, time.process_time
    res = {"robot": RID, "role": d.role, "ticks": TICKS}
    c0, p0 = tt(), pt()
    for _ in range(TICKS):  # the whole tick, unwrapped
        if PACE:
            time.sleep(PACE)  # the rest of the period, as in the fleet (a sleep costs no thread time)
        step(*next(inputs))
    res["tick_us"] = (tt() - c0) / TICKS * 1e6
    res["process_us"] = (pt() - p0) / TICKS * 1e6  # the recorder's writer thread included
    acc = {}

    def wrap(obj, name, key):
        fn = getattr(obj, name)

        def timed(*a, **kw):
            t0 = tt()
            try:
                return fn(*a, **kw)
            finally:
                acc[key] = acc.get(key, 0.0) + tt() - t0

        setattr(obj, name, timed)

    for obj, name, key in PIECES:
        wrap(eval(obj, {"d": d}), name, key)
    c0 = tt()
    for _ in range(TICKS):  # the same with each piece on its own CPU timer
        if PACE:
            time.sleep(PACE)
        step(*next(inputs))
    wrapped = tt() - c0
    res["pieces_us"] = {k: acc.get(k, 0.0) / TICKS * 1e6 for _, _, k in PIECES}
    res["pieces_us"]["the rest of the tick"] = (wrapped - sum(acc.values())) / TICKS * 1e6
    e = d.estimator.last
    res["state"] = d.sm.state.name
    res["estimate"] = [e.x_m, e.y_m, e.yaw_rad, e.v_mps, e.omega_radps, e.frames]
    res["written_sha256"] = board.sha.hexdigest()[:16]
    d.recorder.close()
    link_task.cancel()
    shutil.rmtree(tmp, ignore_errors=True)
    return res


PIECES = json.loads(sys.argv[3])
PACE = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0
print(json.dumps(asyncio.run(main())))
"""


def run_tick_worker(code_root: Path, robot: int, ticks: int, pace_s: float = 0.0) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(code_root), PYTHONHASHSEED="0")
    out = subprocess.run(
        [sys.executable, "-c", TICK_WORKER, str(robot), str(ticks), json.dumps(PIECES), repr(pace_s)],
        env=env,
        cwd=tempfile.gettempdir(),  # not the checkout: the code root's own package must win
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"tick worker on {code_root} failed:\n{out.stderr[-2000:]}")
    data: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return data


def tick_cpu(robots: list[int], ticks: int, repeat: int, baseline: str | None, pace_s: float = 0.0) -> None:
    """Section 6: the tick's CPU, current against baseline, per robot and per piece; with ``pace_s``, each
    also with that sleep before every tick (the fleet's rhythm), and the ratio paced / back to back."""
    load = os.getloadavg()[0]
    print(
        f"tick CPU without the fleet: {ticks} ticks x {repeat} repeats per robot, baseline {baseline}, "
        f"load average {load:.2f} at the start ({os.cpu_count()} CPUs)"
    )
    paces = [0.0, pace_s] if pace_s > 0 else [0.0]
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "baseline"
        roots = {"current": ROOT}
        if baseline is not None:
            git = ["git", "-C", str(ROOT), "worktree"]
            subprocess.run([*git, "add", "--detach", "--quiet", str(wt), baseline], check=True)
            roots = {"baseline": wt, "current": ROOT}
        try:
            for robot in robots:
                bests: list[dict[str, dict[str, Any]]] = [{} for _ in paces]
                for _ in range(repeat):
                    for best, pace in zip(bests, paces, strict=True):
                        for name, root in roots.items():
                            r = run_tick_worker(root, robot, ticks, pace)
                            b = best.setdefault(name, r)
                            for k in ("tick_us", "process_us"):
                                b[k] = min(b[k], r[k])
                            for k, v in r["pieces_us"].items():
                                b["pieces_us"][k] = min(b["pieces_us"][k], v)
                for best, pace in zip(bests, paces, strict=True):
                    print_tick_cpu(robot, best, pace)
                if len(bests) > 1:
                    for name in roots:
                        a, b = bests[0][name], bests[1][name]
                        thread, proc = b["tick_us"] / a["tick_us"], b["process_us"] / a["process_us"]
                        print(f"  {name}: paced / back to back, thread x{thread:.2f}, process x{proc:.2f}")
        finally:
            if baseline is not None:
                subprocess.run([*git, "remove", "--force", str(wt)], check=False)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


def print_tick_cpu(robot: int, best: dict[str, dict[str, Any]], pace_s: float = 0.0) -> None:
    cur, base = best["current"], best.get("baseline")
    how = f"a {pace_s * 1e3:g} ms sleep before each tick" if pace_s > 0 else "back to back"
    print(f"robot {robot} ({cur['role']}), ticks {how}, µs of CPU per tick (least of the repeats):")
    rows = [
        ("whole tick, loop thread", "tick_us"),
        ("whole tick, process (+ recorder's writer)", "process_us"),
    ]
    for label, key in rows:
        line = f"  {label:44s} {cur[key]:8.1f}"
        if base is not None:
            line += f"   baseline {base[key]:8.1f}   x{cur[key] / base[key]:.2f}"
        line += f"   = {cur[key] * 1e-2:.2f} % of a core at 100 Hz"
        print(line)
    for k, v in cur["pieces_us"].items():
        line = f"    {k:42s} {v:8.1f}"
        if base is not None:
            bv = base["pieces_us"][k]
            line += f"   baseline {bv:8.1f}   x{v / bv:.2f}" if bv > 0 else f"   baseline {bv:8.1f}"
        print(line)
    if base is not None:
        same_frames = cur["written_sha256"] == base["written_sha256"]
        same_est = cur["estimate"] == base["estimate"]
        print(f"  same torque frames written: {same_frames}; same estimate at the end: {same_est}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--tick-cpu", action="store_true", help="only section 6: the tick's CPU, with a baseline")
    ap.add_argument("--robot", type=int, action="append", help="section 6: robot id (default 2; repeatable)")
    ap.add_argument("--ticks", type=int, default=3000, help="section 6: measured ticks a pass (default 3000)")
    ap.add_argument("--repeat", type=int, default=3, help="section 6: runs of each code (default 3)")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"section 6: commit ({DEFAULT_BASELINE})")
    ap.add_argument("--no-baseline", action="store_true", help="section 6: this checkout only")
    ap.add_argument(
        "--pace-ms",
        type=float,
        default=0.0,
        help="section 6: also measure with this sleep before every tick (e.g. 9: the fleet's rhythm)",
    )
    args = ap.parse_args()
    if args.tick_cpu:
        baseline = None if args.no_baseline else args.baseline
        tick_cpu(args.robot or [2], args.ticks, args.repeat, baseline, args.pace_ms * 1e-3)
        return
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
    sleepers: list[tuple[str, Callable[[], Sleeper], float]] = [  # (name, sleeper, prepare pass's lead)
        ("asyncio timers (the loop before timerfd)", AsyncioSleeper, 0.0),
        ("timerfd", TimerFdSleeper, 0.0),
        (
            f"timerfd + {TICK_SPIN_S * 1e6:.0f} µs spin (rates.tick_spin_s)",
            lambda: TimerFdSleeper(spin_s=TICK_SPIN_S),
            0.0,
        ),
        (
            f"timerfd to {DEFAULT_PREPARE_LEAD_S * 1e3:g} ms before, an empty prepare pass, then a blocking "
            "sleep (rates.prepare_lead_s)",
            TimerFdSleeper,
            DEFAULT_PREPARE_LEAD_S,
        ),
    ]
    for name, make, lead in sleepers:
        sl = make()
        lp = FixedRateLoop(  # with a real follower step
            100.0, lambda now, dt, late: fstep(), sleeper=sl, prepare=lambda now: None, prepare_lead_s=lead
        )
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
