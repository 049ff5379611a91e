"""The scenario matrix: scenario x controller mode x condition (x seed) in the lockstep simulator, one table.

``hil-mock matrix`` (and bench/bench_matrix.py) run every cell, in parallel worker processes, and print one
row per (scenario, mode, condition) with the worst over the seeds:

- funnel: held on every seed (the true η of every follower inside its funnel at every physics step);
- edge err turning: the worst distance error of any robot pair while the leader turns, after the shape first
  formed (hil_mock.report), in mm and in % of that pair's desired distance;
- max torque: the largest wheel torque applied; settle: the latest settling time of any axis (1 % band);
- front: the leader stayed in front; shaped: ticks on which the leader's reference shaping acted (robust);
  stale: follower ticks with an in-neighbour older than the extrapolation horizon (robust).

Conditions (``CONDITIONS``): ``ideal`` (true states, ideal network), ``noise`` (every robot controls on its
estimate from the encoder + MPU6050 models), ``delay+loss`` (the same sensing plus 30 ms ± 10 ms delay,
i.e. 20-40 ms uniform, and 2 % independent loss per message and link: the CI condition of the robust
controller), ``net`` (the network impairment with true states; not in the default set).

:func:`measure_residual` measures the disturbance δ_i of eq. (7) that g_i leaves out, with and without the
feed-forward (docs/robustness.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, get_type_hints

from hil_mock import native
from hil_mock import options as o
from hil_mock.progress import Progress
from hil_mock.sim import SimOptions, Simulator
from onboard.core.config import ControllerConfig, FleetConfig, fleet_to_data, parse_fleet
from onboard.core.formation import formation_error, residual
from onboard.core.model import RobotState
from onboard.fleetfile import load_scenario

__all__ = [
    "CONDITIONS",
    "DEFAULT_SCENARIOS",
    "Case",
    "CellResult",
    "format_matrix",
    "measure_residual",
    "run_case",
    "run_matrix",
]

DELAY_S = 0.02  # + jitter uniform in [0, 20 ms): 30 ms ± 10 ms
JITTER_S = 0.02
LOSS = 0.02
CONDITIONS: dict[str, dict[str, Any]] = {
    "ideal": {},
    "noise": {"sensors": True},
    "delay+loss": {"sensors": True, "delay_s": DELAY_S, "jitter_s": JITTER_S, "loss": LOSS},
    "net": {"delay_s": DELAY_S, "jitter_s": JITTER_S, "loss": LOSS},
}
DEFAULT_CONDITIONS = ("ideal", "noise", "delay+loss")
DEFAULT_SCENARIOS = ("wedge-5", "chain-4", "rhombus-steps", "paper-experiment")
MODES = ("paper", "robust")


@dataclass(frozen=True)
class Case:
    """One cell of the matrix on one seed. overrides: ControllerConfig fields (e.g. dead_zone_xi=0)."""

    scenario: str
    mode: str
    condition: str
    seed: int = 0
    rate_hz: float = 100.0
    duration_s: float | None = None
    overrides: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class CellResult:
    case: Case
    funnel_held: bool
    min_margin: float
    edge_err_m: float | None
    edge_err_rel: float | None
    max_torque_nm: float
    settled_s: float
    leader_in_front: bool
    shaped_ticks: int
    stale_ticks: int
    wall_s: float


def case_config(case: Case) -> FleetConfig:
    cfg = load_scenario(case.scenario)
    ctl = replace(cfg.controller, mode=case.mode, **dict(case.overrides))  # type: ignore[arg-type]
    return replace(cfg, controller=ctl)


def case_options(case: Case) -> SimOptions:
    return SimOptions(
        rate_hz=case.rate_hz, duration_s=case.duration_s, seed=case.seed, **CONDITIONS[case.condition]
    )


def run_case(case: Case) -> CellResult:
    """Run one cell (picklable in and out: the worker processes' entry point)."""
    t0 = time.perf_counter()
    sim = Simulator(case_config(case), case_options(case))
    rep = sim.run().report
    shaper = getattr(sim.leader_ctl, "shaper", None)
    settled = rep["settled_s"]
    return CellResult(
        case=case,
        funnel_held=bool(rep["funnel_held"]),
        min_margin=float(rep["min_funnel_margin"]) if rep["min_funnel_margin"] is not None else -math.inf,
        edge_err_m=rep["max_edge_error_rotation_m"],
        edge_err_rel=rep["max_edge_error_rotation_rel"],
        max_torque_nm=float(rep["max_wheel_torque_nm"]),
        settled_s=float(settled) if settled is not None else math.inf,
        leader_in_front=bool(rep["leader_in_front"]),
        shaped_ticks=shaper.limited_ticks if shaper is not None else 0,
        stale_ticks=sum(getattr(c, "stale_ticks", 0) for c in sim.follower_ctl.values()),
        wall_s=time.perf_counter() - t0,
    )


def cases(
    scenarios: Iterable[str],
    modes: Iterable[str] = MODES,
    conditions: Iterable[str] = DEFAULT_CONDITIONS,
    seeds: Iterable[int] = (0,),
    **kw: Any,
) -> list[Case]:
    conds = list(conditions)
    for c in conds:
        if c not in CONDITIONS:
            raise ValueError(f"unknown condition {c!r} (known: {', '.join(CONDITIONS)})")
    return [Case(s, m, c, seed, **kw) for s in scenarios for m in modes for c in conds for seed in seeds]


def run_matrix(
    all_cases: Sequence[Case], workers: int = 2, progress: Callable[[int, int], None] | None = None
) -> list[CellResult]:
    """Every case, in ``workers`` processes (1: in this process), in the order given.

    ``progress(done, total)``: called with the number of cases done, at the start and after each one."""
    total = len(all_cases)
    if progress is not None:
        progress(0, total)
    if workers <= 1 or total <= 1:
        results = []
        for c in all_cases:
            results.append(run_case(c))
            if progress is not None:
                progress(len(results), total)
        return results
    # the longest first keeps the pool busy to the end
    order = sorted(range(total), key=lambda k: -_cost(all_cases[k]))
    out: list[CellResult | None] = [None] * total
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_case, all_cases[k]): k for k in order}
        for n_done, fut in enumerate(as_completed(futures), start=1):
            out[futures[fut]] = fut.result()
            if progress is not None:
                progress(n_done, total)
    return [r for r in out if r is not None]


def _cost(case: Case) -> float:
    cfg = load_scenario(case.scenario)
    dur = case.duration_s if case.duration_s is not None else cfg.duration_s
    return dur * len(cfg.robots) * (2.0 if CONDITIONS[case.condition].get("sensors") else 1.0)


def _fmt(x: float | None, spec: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def format_matrix(results: Sequence[CellResult]) -> str:
    """One row per (scenario, mode, condition), the worst over its seeds."""
    groups: dict[tuple[str, str, str], list[CellResult]] = {}
    for r in results:
        groups.setdefault((r.case.scenario, r.case.mode, r.case.condition), []).append(r)
    head = (
        f"{'scenario':<17} {'mode':<7} {'condition':<11} {'seeds':>5} {'funnel':>7} {'margin':>7} "
        f"{'edge err turning':>18} {'max τ (N·m)':>11} {'settle (s)':>10} {'front':>6} {'shaped':>7} "
        f"{'stale':>6}"
    )
    lines = [head, "-" * len(head)]
    for (scen, mode, cond), rs in groups.items():
        held = all(r.funnel_held for r in rs)
        errs = [r for r in rs if r.edge_err_m is not None]
        if len(errs) == len(rs):
            worst = max(errs, key=lambda r: r.edge_err_rel or 0.0)
            err = f"{worst.edge_err_m * 1e3:7.2f} mm {worst.edge_err_rel * 100:5.2f}%"  # type: ignore[operator]
        else:
            err = "- (no formed turn)"
        lines.append(
            f"{scen:<17} {mode:<7} {cond:<11} {len(rs):>5} {('yes' if held else 'NO'):>7} "
            f"{min(r.min_margin for r in rs):>7.3f} {err:>18} {max(r.max_torque_nm for r in rs):>11.3f} "
            f"{_fmt(max(r.settled_s for r in rs), '.2f'):>10} "
            f"{('yes' if all(r.leader_in_front for r in rs) else 'NO'):>6} "
            f"{max(r.shaped_ticks for r in rs):>7} {max(r.stale_ticks for r in rs):>6}"
        )
    return "\n".join(lines)


def results_to_data(results: Sequence[CellResult]) -> list[dict[str, Any]]:
    return [{**asdict(r), "case": {**asdict(r.case), "overrides": dict(r.case.overrides)}} for r in results]


# ------------------------------------------------------------------------------------------ residual δ


def measure_residual(
    scenario: str, t0_s: float, t1_s: float, *, rate_hz: float = 100.0
) -> dict[int, dict[str, float]]:
    """The disturbance δ_i = η̈_i - g_i - J_i τ_i of eq. (7) that each follower's g leaves out, per follower:
    its peak over [t0_s, t1_s] without feed-forward (the printed g: the neighbours' accelerations and the
    frame's angular acceleration are in δ) and with it (their published values in g).

    Measured in the robust closed loop with ideal sensing and network, from the true states: η̇ at every tick
    from the plants, the neighbours' published accelerations, the formation frame of the leader's true
    heading, rate and commanded angular acceleration; η̈ by the difference of η̇ over one tick.
    """
    cfg = case_config(Case(scenario, "robust", "ideal"))
    sim = Simulator(cfg, SimOptions(rate_hz=rate_hz, duration_s=t1_s))
    lid = sim.leader_id
    out = {i: {"peak_without_ff": 0.0, "peak_with_ff": 0.0} for i in sim.followers}

    def true_states() -> dict[int, RobotState]:
        lead = sim.plants[lid].robot_state()
        pub = sim.published[lid]
        return {
            k: replace(
                p.robot_state(),
                frame_yaw_rad=lead.yaw_rad,
                frame_omega_radps=lead.omega_radps,
                frame_alpha_radps2=pub.frame_alpha_radps2,
                ax_mps2=sim.published[k].ax_mps2,
                ay_mps2=sim.published[k].ay_mps2,
            )
            for k, p in sim.plants.items()
        }

    n = round(t1_s / sim.dt_s)
    for _ in range(n):
        sim.tick()
        if sim.t_s < t0_s:
            sim.advance_physics()
            continue
        before = true_states()
        errs = {
            (i, ff): formation_error(sim.formation, i, before[i], before, feedforward=ff)
            for i in sim.followers
            for ff in (False, True)
        }
        torques = {i: sim.plants[i].applied_torques for i in sim.followers}
        sim.advance_physics()
        after = true_states()
        for (i, ff), e0 in errs.items():
            e1 = formation_error(sim.formation, i, after[i], after, feedforward=ff)
            tq = torques[i]
            dx, dy = residual(e0, e1, sim.dt_s, tq.left_nm, tq.right_nm)
            key = "peak_with_ff" if ff else "peak_without_ff"
            out[i][key] = max(out[i][key], math.hypot(dx, dy))
    return out


# ------------------------------------------------------------------------------------------ the command


def passes(r: CellResult, max_edge_rel: float = 0.01) -> bool:
    """The robust controller's acceptance: funnel held, leader in front, worst edge error while turning
    ≤ ``max_edge_rel`` of the edge (and a formed turn to measure it on)."""
    return (
        r.funnel_held and r.leader_in_front and r.edge_err_rel is not None and r.edge_err_rel <= max_edge_rel
    )


def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "matrix",
        help="run a scenario matrix (scenario x mode x condition x seed) and print one table",
        description="Run every scenario in mode paper and robust under each condition (ideal: true states; "
        "noise: encoder + MPU6050 estimates; delay+loss: estimates plus 30 ms ± 10 ms delay and 2% loss) on "
        "each seed, in parallel, and print the worst over the seeds per row (docs/robustness.md).",
    )
    p.add_argument(
        "--scenarios", default=",".join(DEFAULT_SCENARIOS), metavar="A,B", help="scenario names/files"
    )
    p.add_argument("--modes", default=",".join(MODES), metavar="M,N", help="paper, robust")
    p.add_argument(
        "--conditions", default=",".join(DEFAULT_CONDITIONS), metavar="C,D", help=", ".join(CONDITIONS)
    )
    p.add_argument("--seeds", default="0", metavar="0,1,2", help="seeds of the sensors and the network")
    p.add_argument(
        "--rate", type=o.CONTROL_HZ, default=100.0, metavar="HZ", help="control rate, 1..1000 (default 100)"
    )
    p.add_argument(
        "--duration", type=o.DURATION_S, metavar="S", help="simulated seconds (default: each file's)"
    )
    p.add_argument("--workers", type=o.WORKERS, default=2, metavar="N", help="worker processes (default 2)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a controller key in every cell, e.g. dead_zone_xi=0 (repeatable)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write every cell's result here")
    p.add_argument(
        "--native",
        action="store_true",
        help="run the cells on the simulator compiled with mypyc (hil-mock sim --native; same results)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="exit 1 unless every robust row passes (funnel, front, edge ≤ 1%%)",
    )
    p.set_defaults(func=run_cli)


def _override(text: str) -> tuple[str, float]:
    """``--set KEY=VALUE``: a numeric ControllerConfig field and a finite number (an integer for an integer
    field); the resulting fleet is validated by run_cli."""
    key, sep, value = (part.strip() for part in text.partition("="))
    hints = get_type_hints(ControllerConfig)
    try:
        x = float(value) if sep else math.nan
    except ValueError:
        x = math.nan
    if hints.get(key) not in (int, float):
        numeric = ", ".join(k for k, h in hints.items() if h in (int, float))
        raise ValueError(f"--set {text!r}: expected KEY=VALUE with KEY one of {numeric}")
    if not math.isfinite(x):
        raise ValueError(f"--set {text!r}: expected a finite number for {key}")
    if hints[key] is int:
        if not x.is_integer():
            raise ValueError(f"--set {text!r}: expected an integer for {key}")
        return key, int(x)
    return key, x


def _seed(text: str) -> int:
    try:
        return int(o.SEED(text))
    except argparse.ArgumentTypeError as e:
        raise ValueError(f"--seeds: {e}") from None


def run_cli(args: argparse.Namespace) -> int:
    rc = native.entry("hil-mock matrix", args.native, args.argv)
    if rc is not None:
        return rc
    try:
        overrides = tuple(_override(kv) for kv in args.set)
        todo = cases(
            _csv(args.scenarios),
            _csv(args.modes),
            _csv(args.conditions),
            [_seed(x) for x in _csv(args.seeds)],
            rate_hz=args.rate,
            duration_s=args.duration,
            overrides=overrides,
        )
        for c in {c.scenario for c in todo}:
            load_scenario(c)
        for cell in {replace(c, condition="", seed=0) for c in todo}:  # the fleets the workers will run
            parse_fleet(fleet_to_data(case_config(cell)), f"{cell.scenario} ({cell.mode}, --set)")
    except ValueError as e:  # FleetConfigError is one
        print(f"hil-mock matrix: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    bar = Progress(sys.stderr, "hil-mock matrix", len(todo), "cases")  # only on a terminal
    results = run_matrix(todo, workers=args.workers, progress=lambda done, _total: bar.update(done))
    bar.finish()
    print(format_matrix(results))
    print(f"({len(results)} runs, {time.perf_counter() - t0:.0f} s wall on {args.workers} workers)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results_to_data(results), indent=1) + "\n", encoding="utf-8")
    if args.check and not all(passes(r) for r in results if r.case.mode == "robust"):
        return 1
    return 0
