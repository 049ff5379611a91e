"""The daemon in the HIL fleet against its baselines, measured in one run (prints numbers; not a test).

    .venv/bin/python bench/bench_fleet.py [--duration S] [--raw-seconds S] [--baseline REV] [--fleet-args A]

1. raw Zenoh publish/subscribe between two processes through a router on 127.0.0.1 (a publisher process at
   100 Hz, the state message of onboard/wire.py; this process subscribes): one-way delay p50/p99;
2. ``hil-mock fleet --scenario paper-experiment --duration S`` and, for the same seconds and with the same
   scheduling as the daemons (SCHED_FIFO 50 when the host permits it), a bare asyncio loop process at 100 Hz
   (absolute deadlines, no work): the baseline of lateness under exactly the fleet's conditions;
3. per daemon, against its performance aims (docs/design.md §3.2): lateness p99 (aim ≤ 200 µs) and its
   ratio to the bare loop's; neighbour age on arrival / raw Zenoh p50 (aim ≤ 1.3x), and its parts: the
   senders' own put delay (from the tick's start, the state's stamp, to the put: the estimate and the control
   step come first; the mean of the in-neighbours' p50s) and the rest (Zenoh and our callback: the arrival
   p50 less that, / raw, which compares like with like: the raw publisher stamps just before its put); the
   age the controller used at p50 and p99 (aim ≤ 4 ms: the tick phases and the arrival gate of
   docs/daemon.md); CPU (aim ≤ 8 % of a core per follower) and RSS (aim ≤ 60 MB); the
   host's load.
4. ``--baseline REV``: items 2-3 first with the code of commit REV (a temporary git worktree put ahead on
   PYTHONPATH), then with this checkout's, in the same run; the ratios per robot (before/after figures of
   docs/daemon.md, "The tick's timing" and "CPU"). ``--baseline-fleet-args A``: the baseline's fleet with
   other arguments (without ``--baseline``: this checkout's, e.g. the router's scheduling).
   ``--baseline-env KEY=VALUE`` (repeatable): the baseline's fleet with these in its environment (without
   ``--baseline``: this checkout's), e.g. ``'ZENOH_RUNTIME=(rx: (worker_threads: 2))'``, Zenoh's own runtimes
   against the daemon's default (docs/daemon.md, "Zenoh's runtime on one thread").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import zenoh

from hil_mock.fleet import DAEMON_RT_PRIORITY, free_port, realtime_permitted
from onboard import wire
from onboard.bus.config import router_config, session_config
from onboard.core.config import ZenohConfig
from onboard.core.formation import Formation
from onboard.core.stats import percentile
from onboard.fleetfile import load_scenario

PUBLISHER = textwrap.dedent(
    """
    import sys, time, zenoh
    from onboard import wire
    from onboard.bus.config import session_config
    from onboard.core.config import ZenohConfig
    from onboard.fleetfile import load_scenario
    from onboard.core.formation import Formation, initial_states
    from onboard.core.neighbours import NeighbourState
    ep, n = sys.argv[1], int(sys.argv[2])
    cfg = load_scenario("paper-experiment")
    s0 = initial_states(cfg, Formation.from_config(cfg))[1]
    s = zenoh.open(session_config(ZenohConfig(connect=(ep,), router_listen=(ep,))))
    pub = s.declare_publisher("b/x/robot/1/state", priority=zenoh.Priority.REAL_TIME, express=True)
    time.sleep(0.5)
    t_next = time.monotonic()
    for i in range(n):
        pub.put(wire.encode(NeighbourState(1, i, time.time_ns(), s0, 4)))
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.2)
    pub.undeclare()
    s.close()
    """
)

BARE_LOOP = textwrap.dedent(
    """
    import asyncio, json, os, sys, time
    seconds, priority = float(sys.argv[1]), int(sys.argv[2])
    if priority:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    async def main():
        period, out = 0.01, []
        t0 = time.monotonic()
        for k in range(1, int(seconds * 100) + 1):
            deadline = t0 + k * period
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            out.append(max(0.0, time.monotonic() - deadline) * 1e6)
        return out
    print(json.dumps(asyncio.run(main())))
    """
)


def _in_neighbours() -> dict[int, tuple[int, ...]]:
    f = Formation.from_config(load_scenario("paper-experiment"))
    return {i: tuple(f.in_neighbours(i)) for i in f.topo_order}


IN_NEIGHBOURS = _in_neighbours()
"""The paper experiment's in-neighbours of each robot (whose put delays make part of its arrival age)."""


def pct(xs: list[float], q: float) -> float:
    return percentile(sorted(xs), q)


def raw_zenoh_one_way_us(seconds: float) -> tuple[list[float], int, int]:
    """One-way delays (µs) of states published by another process at 100 Hz, through a router."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    z = ZenohConfig(connect=(ep,), router_listen=(ep,))
    router = zenoh.open(router_config(z))
    sub_session = zenoh.open(session_config(z))
    delays: list[float] = []

    def on(sample: zenoh.Sample) -> None:
        m = wire.decode(sample.payload.to_bytes(), expected_id=1)
        delays.append((time.time_ns() - m.sent_unix_ns) / 1e3)

    sub = sub_session.declare_subscriber("b/x/robot/1/state", on)
    n = int(seconds * 100)
    subprocess.run([sys.executable, "-c", PUBLISHER, ep, str(n)], check=True, timeout=seconds + 60)
    sub.undeclare()
    sub_session.close()
    router.close()
    return delays, n, len(delays)


def run_fleet(
    duration_s: float,
    code: Path | None,
    extra: list[str] | None = None,
    env_extra: dict[str, str] | None = None,
) -> tuple[dict[str, Any], list[float]]:
    """``hil-mock fleet`` for ``duration_s`` with the code at ``code`` (a checkout; None: this one) and
    ``env_extra`` in its environment, and a bare asyncio loop process beside it for most of the run; (the
    fleet's report, the bare loop's lateness)."""
    rt = realtime_permitted()
    env = dict(os.environ, **(env_extra or {}))
    if code is not None:
        env["PYTHONPATH"] = str(code)  # ahead of the editable install: the daemons run that checkout's code
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        out = Path(tmp) / "fleet.json"
        fleet = subprocess.Popen(
            [
                *[sys.executable, "-m", "hil_mock.cli", "fleet", "--scenario", "paper-experiment"],
                *["--duration", str(duration_s), "--json", str(out), "--quiet"],
                *(extra or []),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=str(code) if code is not None else None,
        )
        time.sleep(12.0)  # bring-up (about 5 s) and the start delay: the bare loop then runs in the run
        bare_s = max(5.0, duration_s - 5.0)
        bare_out = subprocess.run(
            [sys.executable, "-c", BARE_LOOP, str(bare_s), str(DAEMON_RT_PRIORITY if rt else 0)],
            capture_output=True,
            text=True,
            check=True,
            timeout=bare_s + 60,
        ).stdout
        _, err = fleet.communicate(timeout=duration_s + 240)
        if fleet.returncode != 0 or not out.exists():
            sys.exit(f"bench_fleet: hil-mock fleet exited with {fleet.returncode}: {err[-2000:]}")
        report: dict[str, Any] = json.loads(out.read_text())
    return report, json.loads(bare_out)


def print_run(label: str, report: dict[str, Any], bare: list[float], raw_p50: float) -> None:
    bare_p99 = pct(bare, 0.99)
    print(
        f"[{label}] bare asyncio loop process, 100 Hz, {len(bare)} ticks during the fleet run (scheduled as "
        f"the daemons): lateness p50 {pct(bare, 0.5):.0f} µs, p99 {bare_p99:.0f} µs, max {max(bare):.0f} µs"
    )
    host = report["host"]
    print(
        f"[{label}] host: busy {host.get('busy_cpu_percent')} %, other processes "
        f"{host.get('other_cpu_percent')} %, load {host.get('loadavg')}"
    )
    print(
        f"{'robot':>5} {'late p99 µs':>11} {'/bare':>6} {'arrival p50 ms':>14} {'/raw':>5} "
        f"{'senders put':>11} {'rest /raw':>9} {'used p50 ms':>11} {'used p99 ms':>11} {'overruns':>8} "
        f"{'cpu %':>6} {'rss MB':>6}"
    )
    robots = report["robots"]
    for rid, r in sorted(robots.items(), key=lambda kv: int(kv[0])):
        arr, used, used99 = (r.get(k) for k in ("neighbour_arrival_age_p50_ms", "neighbour_age_p50_ms",
                                                 "neighbour_age_p99_ms"))  # fmt: skip
        puts = [robots.get(str(j), {}).get("state_put_delay_p50_ms") for j in IN_NEIGHBOURS.get(int(rid), ())]
        put = sum(puts) / len(puts) if puts and None not in puts else None
        rest = None if arr is None or put is None else arr - put

        def ratio(ms: float | None) -> str:
            return "-" if ms is None else f"{ms * 1e3 / raw_p50:.2f}x"

        def ms(x: float | None) -> str:
            return "-" if x is None else f"{x:.3f}"

        print(
            f"{rid:>5} {r['lateness_p99_us']:>11.0f} {r['lateness_p99_us'] / max(bare_p99, 1.0):>5.2f}x "
            f"{ms(arr):>14} {ratio(arr):>5} {ms(put):>11} {ratio(rest):>9} {ms(used):>11} {ms(used99):>11} "
            f"{r['overruns']:>8} {r['cpu_percent']:>6.1f} {r['rss_mb']:>6.1f}"
        )
    edge = report["max_edge_error_rotation_m"]  # None: the fleet never turned (it stopped before the turn)
    print(
        f"[{label}] fleet total {report['cpu_percent_total']} % of one core ({os.cpu_count()} cores); "
        f"funnel held {report['funnel_held']}, min margin {report['min_funnel_margin']:.3f}, largest edge "
        f"error while turning {'-' if edge is None else f'{edge * 1e3:.2f}'} mm"
    )
    if report.get("stopped_early"):
        print(f"[{label}] stopped early, so its figures are not the code's: {report['stopped_early']}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0, help="fleet seconds after the start")
    ap.add_argument("--raw-seconds", type=float, default=10.0)
    ap.add_argument(
        "--baseline",
        metavar="REV",
        help="also run the fleet at this commit (a temporary git worktree), before this checkout's, same run",
    )
    ap.add_argument(
        "--baseline-fleet-args",
        metavar="ARGS",
        help="the baseline's fleet run with these arguments instead of --fleet-args (without --baseline: "
        "this checkout twice, e.g. '--router-scheduling nice' against '--router-scheduling fifo')",
    )
    ap.add_argument(
        "--baseline-env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the baseline's fleet with this in its environment (repeatable; without --baseline: this "
        "checkout twice), e.g. 'ZENOH_RUNTIME=(rx: (worker_threads: 2))'",
    )
    ap.add_argument(
        "--fleet-args",
        default="",
        metavar="ARGS",
        help="more arguments for both fleet runs, e.g. '--delay 0.03 --jitter 0.01' (the 5G case)",
    )
    args = ap.parse_args()
    extra = args.fleet_args.split()
    base_env: dict[str, str] = {}
    for item in args.baseline_env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--baseline-env: expected KEY=VALUE, got {item!r}")
        base_env[key] = value

    raw, sent, got = raw_zenoh_one_way_us(args.raw_seconds)
    raw_p50, raw_p99 = pct(raw, 0.5), pct(raw, 0.99)
    print(
        f"raw zenoh, publisher process -> router -> this process, {sent} states at 100 Hz: received {got}, "
        f"one-way p50 {raw_p50:.0f} µs, p99 {raw_p99:.0f} µs"
    )
    rt = realtime_permitted()
    print(f"daemons scheduled {'SCHED_FIFO ' + str(DAEMON_RT_PRIORITY) if rt else 'SCHED_OTHER'}")
    runs: list[tuple[str, dict[str, Any], list[float]]] = []
    base_extra = extra if args.baseline_fleet_args is None else args.baseline_fleet_args.split()
    if (args.baseline_fleet_args is not None or base_env) and not args.baseline:
        report, bare = run_fleet(args.duration, None, base_extra, base_env)
        what = [f"fleet args {args.baseline_fleet_args!r}"] if args.baseline_fleet_args is not None else []
        runs.append((f"baseline: {', '.join([*what, *args.baseline_env])}", report, bare))
    if args.baseline:
        repo = Path(__file__).resolve().parent.parent
        wt = Path(tempfile.mkdtemp(prefix="bench-fleet-baseline-"))
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "-q", "--detach", str(wt), args.baseline],
                       check=True)  # fmt: skip
        try:
            report, bare = run_fleet(args.duration, wt, base_extra, base_env)
            runs.append((f"baseline {args.baseline}", report, bare))
        finally:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(wt)], check=False)
    report, bare = run_fleet(args.duration, None, extra)
    label = f"this checkout: fleet args {args.fleet_args!r}" if args.fleet_args else "this checkout"
    runs.append((label, report, bare))
    for label, report, bare in runs:
        print_run(label, report, bare, raw_p50)
    if len(runs) == 2:
        (_, before, _), (_, after, _) = runs
        print("this checkout / baseline, per robot:")
        for rid in sorted(after["robots"], key=int):
            b, a = before["robots"].get(rid), after["robots"][rid]
            if b is None:
                continue
            parts = []
            for key, name in (
                ("cpu_percent", "CPU"),
                ("lateness_p99_us", "lateness p99"),
                ("neighbour_age_p99_ms", "age used p99"),
                ("neighbour_arrival_age_p50_ms", "arrival age p50"),
                ("rss_mb", "RSS"),
            ):
                if b.get(key) and a.get(key) is not None:
                    parts.append(f"{name} {a[key] / b[key]:.2f}x")
            print(f"  robot {rid}: " + ", ".join(parts))
        e0, e1 = before["max_edge_error_rotation_m"], after["max_edge_error_rotation_m"]
        if e0 and e1 is not None:
            print(
                f"  largest edge error while turning: {e1 * 1e3:.2f} mm / {e0 * 1e3:.2f} mm = {e1 / e0:.2f}x"
            )
    print(
        "aims (docs/daemon.md, CPU): daemon CPU ≤ 8 % of a core per follower, RSS ≤ 60 MB, neighbour "
        "arrival age p50 ≤ 1.3x raw Zenoh, the age used p99 ≤ 4 ms, lateness p99 ≤ 200 µs"
    )


if __name__ == "__main__":
    main()
