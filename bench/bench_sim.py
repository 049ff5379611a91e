"""Benchmark of the lockstep simulator: this checkout against a baseline commit, in the same run.

    .venv/bin/python bench/bench_sim.py [--scenario NAME] [--duration S] [--repeat N] [--baseline REV]
                                        [--robots N ...] [--no-baseline] [--native]

For every scenario (default: paper-experiment) and every generated fleet of ``--robots N`` robots
(hil_mock/fleetgen.py on the paper experiment), it runs the simulator of this checkout and of the baseline
(default 82c35c4, checked out with ``git worktree add`` into a temporary directory and removed at the end;
the main worktree and its branch are not touched) in fresh processes, alternately, ``--repeat`` times each,
and prints for each: the best wall time of the loop (``Simulator.run``'s loop, without the report) and its
real-time factor (simulated s per wall s), the least CPU time of the loop with its split between the control
tick and the physics, the ratios baseline / current, and the largest absolute difference between the two
JSON reports' numbers (same scenario, same seed; timing fields left out). ``--native`` adds this checkout
compiled with mypyc (``hil-mock sim --native``'s build, hil_mock/native.py; built first if it is not in the
cache) as a third contender, with its ratios against the pure-Python current code and the baseline.

Prints numbers; never part of the tests. The processes run one at a time, so the machine's load (shared
CPUs) shifts both alike within a repeat; the best of the repeats is the least disturbed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
TIMING_KEYS = {"wall_s", "speed_x"}
DEFAULT_BASELINE = "82c35c4"

# The worker: run one scenario with the code on its sys.path and print the figures as JSON. Simulator.run's
# loop written out (tick, advance_physics, the final tick), with the CPU time of both parts; only API that the
# baseline has too.
WORKER = r"""
import json, sys, time
try:
    from onboard.fleetfile import load_scenario
except ImportError:  # older checkouts
    from onboard.core.config import load_scenario
from hil_mock.report import build_report
from hil_mock.sim import SimOptions, Simulator
scenario, duration = sys.argv[1], (float(sys.argv[2]) if sys.argv[2] != "-" else None)
cfg = load_scenario(scenario)
sim = Simulator(cfg, SimOptions(duration_s=duration))
n_ticks = round(sim.cfg.duration_s / sim.dt_s)
cpu = time.thread_time
tick_s = phys_s = 0.0
wall0 = time.perf_counter()
for _ in range(n_ticks):
    a = cpu()
    sim.tick()
    b = cpu()
    sim.advance_physics()
    tick_s += b - a
    phys_s += cpu() - b
sim.tick(record=True)
wall = time.perf_counter() - wall0
sim_s = n_ticks * sim.dt_s
sim.trace.meta.update({"sim_s": sim_s, "wall_s": wall, "speed_x": sim_s / wall})
t1 = time.perf_counter()
rep = build_report(sim.cfg, sim.trace)
print(json.dumps({"sim_s": sim_s, "wall_s": wall, "total_s": time.perf_counter() - t1 + wall,
                  "cpu_s": tick_s + phys_s, "tick_cpu_s": tick_s, "physics_cpu_s": phys_s, "ticks": n_ticks,
                  "robots": len(sim.plants), "report": rep}, default=str))
"""


def run_worker(code_root: Path, scenario: str, duration: float | None) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(code_root), PYTHONHASHSEED="0")
    out = subprocess.run(
        [sys.executable, "-c", WORKER, scenario, "-" if duration is None else repr(duration)],
        env=env,
        cwd=tempfile.gettempdir(),  # not the checkout: its own package must win
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"worker on {code_root} ({scenario}) failed:\n{out.stderr[-2000:]}")
    data: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return data


def numbers(x: Any, path: str = "") -> Iterator[tuple[str, float]]:
    """Every numeric leaf of a report (booleans and timing fields left out), by path."""
    if isinstance(x, dict):
        for k, v in x.items():
            if k not in TIMING_KEYS:
                yield from numbers(v, f"{path}.{k}")
    elif isinstance(x, list):
        for k, v in enumerate(x):
            yield from numbers(v, f"{path}[{k}]")
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, float(x)


def max_abs_difference(a: dict[str, Any], b: dict[str, Any]) -> tuple[float, str, int]:
    """(the largest |a - b| over the numbers both reports have, where, how many numbers one lacks)."""
    na, nb = dict(numbers(a)), dict(numbers(b))
    worst, where = 0.0, "-"
    for key in na.keys() & nb.keys():
        x, y = na[key], nb[key]
        if math.isnan(x) and math.isnan(y):
            continue
        d = abs(x - y)
        if math.isnan(d) or d > worst:
            worst, where = d, key
    return worst, where, len(na.keys() ^ nb.keys())


def grid_file(code_root: Path, n: int, out_dir: Path) -> Path:
    """The generated fleet of n robots on that checkout's own paper-experiment.yaml (its schema)."""
    sys.path.insert(0, str(ROOT))
    from hil_mock.fleetgen import grid_fleet_data

    base = yaml.safe_load((code_root / "onboard" / "scenarios" / "paper-experiment.yaml").read_text())
    path = out_dir / f"grid-{n}-{code_root.name}.yaml"
    path.write_text(yaml.safe_dump(grid_fleet_data(base, n), sort_keys=False), encoding="utf-8")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", action="append", help="default: paper-experiment (repeatable)")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--robots", type=int, action="append", default=[], help="a generated fleet (repeatable)")
    ap.add_argument("--robots-duration", type=float, default=10.0, help="their simulated s (default 10)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each (default 3; the best counts)")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"commit (default {DEFAULT_BASELINE})")
    ap.add_argument("--no-baseline", action="store_true", help="this checkout only")
    ap.add_argument(
        "--native", action="store_true", help="also this checkout compiled (hil-mock sim --native)"
    )
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.2f} on {os.cpu_count()} CPUs; best of {args.repeat} runs each")
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        tmpdir = Path(tmp)
        wt = tmpdir / f"wt-{args.baseline}"
        roots = {"current": ROOT}
        if not args.no_baseline:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(wt), args.baseline],
                check=True,
            )
            roots["baseline"] = wt
        if args.native:
            sys.path.insert(0, str(ROOT))
            from hil_mock.native import ensure_built

            roots["native"] = ensure_built(
                ROOT, announce=lambda d: print(f"building the compiled simulator: {d}")
            )
        try:
            jobs: list[tuple[str, dict[str, str], float | None]] = [
                (s, {k: s for k in roots}, args.duration) for s in (args.scenario or ["paper-experiment"])
            ]
            for n in args.robots:
                files = {k: str(grid_file(ROOT if k == "native" else r, n, tmpdir)) for k, r in roots.items()}
                jobs.append((f"grid-{n}", files, args.robots_duration))
            for label, scen, duration in jobs:
                bench_one(label, scen, duration, roots, args.repeat, args.baseline)
        finally:
            if not args.no_baseline:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=False
                )


def bench_one(
    label: str,
    scen: dict[str, str],
    duration: float | None,
    roots: dict[str, Path],
    repeat: int,
    baseline: str,
) -> None:
    best: dict[str, dict[str, Any]] = {}
    best_cpu: dict[str, dict[str, Any]] = {}  # the run with the least CPU time of the loop
    t0 = time.perf_counter()
    for _ in range(repeat):
        for k, root in roots.items():
            r = run_worker(root, scen[k], duration)
            if k not in best or r["wall_s"] < best[k]["wall_s"]:
                best[k] = r
            if r["cpu_s"] < best_cpu.get(k, {"cpu_s": math.inf})["cpu_s"]:
                best_cpu[k] = r
    cur = best["current"]
    n = cur["robots"]
    sim_s = cur["sim_s"]
    print(f"{label} ({n} robots, {sim_s:g} simulated s; {time.perf_counter() - t0:.0f} s for the bench):")
    for k, r in best.items():
        name = f"baseline {baseline}" if k == "baseline" else k
        per = r["wall_s"] / (r["robots"] * r["sim_s"]) * 1e3
        print(
            f"  {name:<17} loop {r['wall_s']:7.2f} s = {r['sim_s'] / r['wall_s']:6.1f}x real time "
            f"({per:.2f} ms wall per robot per simulated s; with the report {r['total_s']:.2f} s)"
        )
        c = best_cpu[k]
        print(
            f"  {'':<17} loop CPU {c['cpu_s']:5.2f} s = {c['sim_s'] / c['cpu_s']:6.1f}x real time; "
            f"per control tick {c['tick_cpu_s'] / c['ticks'] * 1e6:.0f} µs decisions + publish + record, "
            f"{c['physics_cpu_s'] / c['ticks'] * 1e6:.0f} µs physics + funnel check"
        )
    for slow, fast in (("baseline", "current"), ("baseline", "native"), ("current", "native")):
        if slow not in best or fast not in best:
            continue
        ratio = best[slow]["wall_s"] / best[fast]["wall_s"]
        diff, where, missing = max_abs_difference(best[slow]["report"], best[fast]["report"])
        extra = f"; {missing} numbers in only one of them" if missing else ""
        cpu_ratio = best_cpu[slow]["cpu_s"] / best_cpu[fast]["cpu_s"]
        print(f"  ratio {slow} / {fast}: {ratio:.2f}x faster (wall of the loop), {cpu_ratio:.2f}x (CPU)")
        print(f"  report figures: max abs difference {diff:.3g} (at {where}){extra}")


if __name__ == "__main__":
    main()
