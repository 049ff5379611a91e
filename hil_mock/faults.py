"""``hil-mock faults``: a matrix of faults on the paper's experiment, each run by the HIL fleet runner to its
end, and one table (docs/faults.md).

Every case is one ``hil-mock fleet`` run (real processes: router, mocks, daemons) of ``duration_s`` with one
fault at ``FAULT_AT_S`` on one robot (a follower in the middle of the graph, robot 2, unless it is the
router's), and, where the fleet stopped, the operator's new start command at ``recover_at_s`` (a clearable
stop runs again, docs/daemon.md). The row of a case (:func:`summarise`, pure: a fleet report and its
true-state trace in, figures out):

- detect: from the fault to the first robot leaving RUNNING (its daemon's journal);
- zero torque: from the fault to the moment every robot that stopped applies zero torque to all four wheels
  (the plants' true state, 100 Hz), and standstill (|v| < 5 mm/s);
- stopped: which robots stopped, and the first cause of each;
- recovery: the robots RUNNING again after the new start, and when the last of them was, from the new t = 0;
- where the run continued (no stop, or after the recovery): the largest true |η| of any follower over the
  run's last ``TAIL_S`` seconds and the largest final edge-distance error.

``--quick`` runs the subset CI runs (``QUICK``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from hil_mock.fleet.options import ROUTER, FleetOptions
from hil_mock.report import Trace
from onboard.cli import DocHelpFormatter
from onboard.core.config import FleetConfig, PlantConfig, fleet_to_data, parse_fleet
from onboard.fleetfile import load_scenario

FAULT_AT_S = 8.0
ROBOT = 2  # reads the leader, read by robot 3
TAIL_S = 4.0
END_MARGIN_S = 0.5  # stops this close to the run's end are the end's (duration reached, stop command)
STANDSTILL_MPS = 0.005
DURATION_S = 24.0
PLANT = {
    k: getattr(PlantConfig, k) for k in ("rolling_resistance", "drag_n_per_mps", "yaw_drag_nm_per_radps")
}
"""The faults run on a plant with the default friction: the shipped scenarios are frictionless (the paper's
eq. (3)), where a stopped robot would coast on and could not calibrate again at standstill."""


@dataclass(frozen=True)
class FaultCase:
    """One fault. ``options``: the FleetOptions fields of the fault; ``recover_at_s``: the operator's new
    start (None: the fleet is expected to run through)."""

    name: str
    description: str
    options: dict[str, Any]
    robot: int | None = ROBOT
    recover_at_s: float | None = None
    fleet_file: dict[str, dict[str, Any]] = field(default_factory=dict)  # fleet file sections' overrides

    def fleet_options(self, base: FleetOptions) -> FleetOptions:
        kw = dict(self.options)
        if self.recover_at_s is not None:
            kw["start_again"] = (self.recover_at_s,)
        return replace(base, **kw)


T = FAULT_AT_S
CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "outage-short",
        "robot cut off the network for 0.25 s (< neighbour_timeout_s - heartbeat period - latency)",
        {},
        fleet_file={"network": {"outages": [{"robot_id": ROBOT, "at_s": T, "duration_s": 0.25}]}},
    ),
    FaultCase(
        "outage-long",
        "robot cut off the network for 2 s (> zenoh.lease_ms)",
        {},
        fleet_file={"network": {"outages": [{"robot_id": ROBOT, "at_s": T, "duration_s": 2.0}]}},
        recover_at_s=T + 5,
    ),
    FaultCase("freeze-short", "daemon SIGSTOPped 0.3 s", {"freeze": ((ROBOT, T, 0.3),)}, recover_at_s=T + 5),
    FaultCase(
        "freeze-long",
        "daemon SIGSTOPped 4 s (systemd watchdog, Restart=on-failure)",
        {"freeze": ((ROBOT, T, 4.0),), "restart": True},
        recover_at_s=T + 10,
    ),
    FaultCase(
        "kill-restart",
        "daemon SIGKILLed, restarted by Restart=on-failure",
        {"kill": ((ROBOT, T),), "restart": True},
        recover_at_s=T + 7,
    ),
    FaultCase(
        "router-restart", "Zenoh router restarted", {"router_restart": (T,)}, robot=ROUTER, recover_at_s=T + 5
    ),
    FaultCase(
        "unplug",
        "serial device unplugged for 1 s",
        {"faults": ((ROBOT, T, {"unplug": 1.0}),)},
        recover_at_s=T + 5,
    ),
    FaultCase(
        "corrupt",
        "1 bit in 10^4 flipped both ways on the serial line, to the end",
        {"faults": ((ROBOT, T, {"rx_corrupt": 1e-4, "tx_corrupt": 1e-4}),)},
    ),
    FaultCase("mcu-reset", "MCU reset", {"faults": ((ROBOT, T, {"reset": True}),)}, recover_at_s=T + 5),
    FaultCase(
        "clock-ahead", "wall clock stepped +5 s", {"clock_step": ((ROBOT, T, 5.0),)}, recover_at_s=T + 5
    ),
    FaultCase(
        "clock-behind", "wall clock stepped -5 s", {"clock_step": ((ROBOT, T, -5.0),)}, recover_at_s=T + 5
    ),
)
QUICK = ("outage-short", "kill-restart", "router-restart")


@dataclass(frozen=True)
class FaultRow:
    name: str
    description: str
    detect_s: float | None
    zero_torque_s: float | None
    standstill_s: float | None
    stopped: dict[str, str]  # robot -> its first stop cause after the fault
    recovered: list[str]  # robots RUNNING again after the new start
    recovery_s: float | None  # from the new start's t = 0 to every robot RUNNING
    max_abs_eta_tail_m: float | None
    funnel_held: bool | None  # on the true states, where nothing stopped (a restart starts a new funnel)
    max_edge_error_m: float | None
    processes: dict[str, str]  # process -> how it ended, where not cleanly
    crc_errors: int  # serial frames the daemons rejected, all robots
    exit_code: int

    @property
    def fleet_recovered(self) -> bool:
        return bool(self.stopped) and len(self.recovered) == len(self.stopped)


def _first(xs: Sequence[float], pred: Callable[[int], bool], start: int) -> int | None:
    for k in range(start, len(xs)):
        if pred(k):
            return k
    return None


def summarise(
    case: FaultCase, cfg: FleetConfig, report: dict[str, Any], trace: Trace, exit_code: int = 0
) -> FaultRow:
    """The case's row from a fleet report and its true-state trace (t = 0 at the first start)."""
    t0 = float(report["start_at_unix_s"])
    fault_unix = t0 + FAULT_AT_S
    t_end = t0 + float(report.get("sim_s") or 0.0) - END_MARGIN_S  # the end of the run's own stops
    events = report.get("events", [])
    again = [e for e in events if e.get("event") == "start" and "t_s" in e]  # not the first start
    again_unix = float(again[0]["at_unix_s"]) if again else None  # the new t = 0
    # a robot's journal is in its own wall clock: undo a clock step of the case (entries after it)
    steps = {str(rid): (t0 + at, step) for rid, at, step in case.options.get("clock_step", ())}
    candidates: dict[str, list[tuple[float, str]]] = {}
    run_again: dict[str, float] = {}
    for rid, r in report["robots"].items():
        for tr in r.get("transitions") or []:
            at = float(tr.get("at_unix_s") or 0.0)
            if rid in steps and at >= steps[rid][0] + steps[rid][1]:
                at -= steps[rid][1]
            if tr.get("src") == "RUNNING":
                candidates.setdefault(rid, []).append((at, str(tr.get("cause") or "")))
            if tr.get("dst") == "RUNNING" and again_unix is not None and at >= again_unix - 0.5:
                run_again.setdefault(rid, at)
    for e in events:  # a daemon that died stops its robot through the MCU's watchdog
        rid = str(e.get("robot"))
        if e.get("event") == "exit" and rid in report["robots"]:
            candidates.setdefault(rid, []).append((float(e["unix_s"]), f"daemon {e.get('how')}"))
    stopped: dict[str, str] = {}
    stop_at: dict[str, float] = {}
    for rid, cs in candidates.items():
        after = sorted(c for c in cs if fault_unix <= c[0] < t_end)
        if after:
            stop_at[rid], stopped[rid] = after[0]
    recovered = sorted(run_again)
    t = trace["t_s"]
    k0 = _first(t, lambda k: t[k] >= FAULT_AT_S, 0) or 0
    zero: list[float] = []
    still: list[float] = []
    for rid in stopped:
        taus = [trace[f"{rid}.tau_{w}_nm"] for w in ("fl", "rl", "fr", "rr")]
        v = trace[f"{rid}.v_mps"]
        kz = _first(t, lambda k: all(x[k] == 0.0 for x in taus), k0)  # noqa: B023 (used at once)
        ks = _first(t, lambda k: abs(v[k]) < STANDSTILL_MPS, k0)  # noqa: B023
        if kz is not None:
            zero.append(t[kz] - FAULT_AT_S)
        if ks is not None:
            still.append(t[ks] - FAULT_AT_S)
    followers = [r.id for r in cfg.robots if r.role == "follower"]
    tail = [k for k in range(len(t)) if t[k] >= t[-1] - TAIL_S]
    continued = not stopped or len(recovered) == len(report["robots"])
    eta = None
    if continued and tail:
        eta = max(
            abs(trace[f"{i}.eta_{a}_m"][k])
            for i in followers
            for a in ("x", "y")
            for k in tail
            if math.isfinite(trace[f"{i}.eta_{a}_m"][k])
        )
    edges = report.get("edges") or {}
    edge = max((float(e["final_error_m"]) for e in edges.values()), default=None) if continued else None
    procs = {
        name: str(p.get("exit_code"))
        for name, p in (report.get("processes") or {}).items()
        if p.get("exit_code") not in (0, None)
    }
    return FaultRow(
        name=case.name,
        description=case.description,
        detect_s=round(min(stop_at.values()) - fault_unix, 3) if stop_at else None,
        zero_torque_s=round(max(zero), 3) if zero and len(zero) == len(stopped) else None,
        standstill_s=round(max(still), 3) if still and len(still) == len(stopped) else None,
        stopped=stopped,
        recovered=recovered,
        recovery_s=(
            round(max(run_again.values()) - again_unix, 3)
            if again_unix is not None and run_again and len(run_again) == len(report["robots"])
            else None
        ),
        max_abs_eta_tail_m=None if eta is None else round(eta, 4),
        funnel_held=bool(report.get("funnel_held")) if not stopped else None,
        max_edge_error_m=None if edge is None else round(edge, 4),
        processes=procs,
        crc_errors=sum(int(r.get("crc_errors") or 0) for r in report["robots"].values()),
        exit_code=exit_code,
    )


def _short(cause: str) -> str:
    for key, short in (
        ("fleet halt", "fleet halt"),
        ("out-neighbour", "out-nb lost"),
        ("in-neighbour", "in-nb lost"),
        ("link lost", "link lost"),
        ("disarmed itself", "MCU disarmed"),
        ("mcu", "MCU"),
        ("SIGTERM", "SIGTERM"),
        ("daemon ", "daemon died"),
    ):
        if key in cause:
            return short
    return cause[:24]


def format_faults(rows: Sequence[FaultRow]) -> str:
    """The table of docs/faults.md."""

    def s(x: float | None, spec: str = ".2f") -> str:
        return "-" if x is None else format(x, spec)

    head = (
        "| fault | detect (s) | zero torque (s) | standstill (s) | stopped (first cause) | recovery "
        "| max abs η last 4 s (m) | max edge err (m) | CRC errors |"
    )
    lines = [head, "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        stopped = ", ".join(f"{k}: {_short(v)}" for k, v in sorted(r.stopped.items())) or "none"
        if not r.stopped:
            rec = "ran through, funnel " + ("held" if r.funnel_held else "NOT held")
        elif r.recovery_s is not None:
            rec = f"all RUNNING at new t = 0 + {r.recovery_s:.2f} s"
        elif r.recovered:
            rec = f"{','.join(r.recovered)} RUNNING again"
        else:
            rec = "none"
        lines.append(
            f"| {r.name}: {r.description} | {s(r.detect_s)} | {s(r.zero_torque_s)} | {s(r.standstill_s)} "
            f"| {stopped} | {rec} | {s(r.max_abs_eta_tail_m, '.3f')} | {s(r.max_edge_error_m, '.3f')} "
            f"| {r.crc_errors} |"
        )
    return "\n".join(lines)


def fault_fleet(case: FaultCase, scenario: str = "paper-experiment") -> FleetConfig:
    """The scenario with the plant's default friction (:data:`PLANT`) and the case's overrides."""
    data = fleet_to_data(load_scenario(scenario))
    for section, values in {"plant": PLANT, **case.fleet_file}.items():
        data[section] = {**(data.get(section) or {}), **values}
    return parse_fleet(data, f"{scenario} ({case.name})")


def run_case(
    case: FaultCase, out_dir: Path, base: FleetOptions, scenario: str = "paper-experiment"
) -> FaultRow:
    """One case as a fleet run; its run directory (logs, recordings) is kept in ``out_dir / case.name``."""
    from hil_mock.fleet import run_fleet

    cfg = fault_fleet(case, scenario)
    run_dir = out_dir / case.name
    opts = case.fleet_options(base)
    opts.run_dir = run_dir
    opts.record_dir = run_dir / "rec"
    opts.keep = True
    result = run_fleet(cfg, opts)
    (run_dir / "fleet.json").write_text(json.dumps(result.report, indent=1) + "\n", encoding="utf-8")
    return summarise(case, cfg, result.report, result.trace, result.exit_code)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "faults",
        help="run a matrix of faults on the paper experiment (HIL fleet) and print one table",
        description=__doc__,
        formatter_class=DocHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help=f"only the CI subset: {', '.join(QUICK)}")
    p.add_argument(
        "--only", default="", metavar="A,B", help=f"only these cases: {', '.join(c.name for c in CASES)}"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/faults"),
        metavar="DIR",
        help="run directories (default out/faults)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the rows here")
    p.add_argument(
        "--duration",
        type=float,
        default=DURATION_S,
        metavar="S",
        help=f"seconds per run (default {DURATION_S:g})",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_mock.fleet import FleetError

    names = [n for n in args.only.split(",") if n] or (list(QUICK) if args.quick else [c.name for c in CASES])
    known = {c.name: c for c in CASES}
    unknown = [n for n in names if n not in known]
    if unknown:
        print(
            f"hil-mock faults: --only: unknown case {unknown[0]!r} (cases: {', '.join(known)})",
            file=sys.stderr,
        )
        return 2
    if not args.duration >= FAULT_AT_S + 10.0:
        print(f"hil-mock faults: --duration must be >= {FAULT_AT_S + 10.0:g} s", file=sys.stderr)
        return 2

    def progress(line: str) -> None:
        if not args.quiet and "cpu%" not in line:  # the events, not the once-a-second progress
            sys.stderr.write(line + "\n")

    base = FleetOptions(duration_s=args.duration, progress=progress)
    rows: list[FaultRow] = []
    code = 0
    for name in names:
        t_start = time.monotonic()
        if not args.quiet:
            print(f"== {name}: {known[name].description}", file=sys.stderr)
        try:
            rows.append(run_case(known[name], args.out, base))
        except FleetError as e:
            print(f"hil-mock faults: {name}: the fleet could not be brought up: {e}", file=sys.stderr)
            code = 3
            continue
        if not args.quiet:
            print(f"== {name}: {time.monotonic() - t_start:.0f} s", file=sys.stderr)
    print(format_faults(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        try:
            args.json.write_text(json.dumps([asdict(r) for r in rows], indent=1) + "\n", encoding="utf-8")
        except OSError as e:
            print(f"hil-mock faults: --json {args.json}: {e.strerror or e}", file=sys.stderr)
            return 1
    return code
