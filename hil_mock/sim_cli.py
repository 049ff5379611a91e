"""``hil-mock sim``: run a scenario in the fast lockstep simulator, print a table, write the JSON report,
optionally the trace (MCAP or JSON lines) and the plots."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil_mock import native
from hil_mock import options as o
from hil_mock.progress import Progress
from onboard.core.config import FleetConfigError
from onboard.fleetfile import load_scenario

if TYPE_CHECKING:
    from hil_mock.sim import SimOptions


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sim",
        help="run a scenario in the fast lockstep simulator",
        description="Run a scenario (every robot's controller at the control rate, the plants at the physics "
        "rate, the neighbour exchange with optional delay and loss, true states) and report the paper's "
        "claims: funnel held, shape converged, leader in front.",
    )
    p.add_argument(
        "--fleet",
        "--scenario",
        dest="scenario",
        required=True,
        metavar="NAME|FILE",
        help="a shipped scenario or a fleet file (--scenario is the same)",
    )
    p.add_argument(
        "--rate", type=o.CONTROL_HZ, metavar="HZ", help="control rate, 1..1000 (default: the fleet file's)"
    )
    p.add_argument(
        "--physics-hz", type=o.PHYSICS_HZ, metavar="HZ", help="physics rate, >= 1000 (default: the file's)"
    )
    p.add_argument(
        "--duration", type=o.DURATION_S, metavar="S", help="simulated seconds (default: the file's)"
    )
    p.add_argument("--controller", choices=("ftppc", "ft"), help="FT-PPC (paper) or the comparison law (47)")
    p.add_argument(
        "--mode", choices=("paper", "robust"), help="the law as printed, or robust (default: the file's)"
    )
    p.add_argument("--delay", type=o.DELAY_S, metavar="S", help="neighbour-exchange delay")
    p.add_argument("--jitter", type=o.DELAY_S, metavar="S", help="extra uniform random delay in [0, S)")
    p.add_argument("--loss", type=o.LOSS, metavar="P", help="neighbour-message loss probability in [0, 1)")
    p.add_argument(
        "--seed", type=o.SEED, metavar="N", help="seed of the network impairment and the disturbance"
    )
    p.add_argument(
        "--disturbance", type=o.DISTURBANCE_NM, metavar="NM", help="bounded disturbance per side, N·m"
    )
    p.add_argument(
        "--sensors", action="store_true", help="control on estimates from encoder + MPU6050 models (sensing)"
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the JSON report here")
    p.add_argument(
        "--trace",
        type=Path,
        metavar="OUT",
        help="write the per-tick trace here: MCAP, or JSON lines for a .jsonl OUT",
    )
    p.add_argument("--plot", type=Path, metavar="DIR", help="write PNG plots into DIR (needs matplotlib)")
    p.add_argument("--check", action="store_true", help="exit 1 if one of the report's claims is false")
    p.add_argument("--quiet", action="store_true", help="no table on stdout")
    p.add_argument(
        "--native",
        action="store_true",
        help="run the simulator compiled with mypyc (built once per source version; needs mypy and a C "
        "compiler; the same results, faster)",
    )
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> SimOptions:
    from hil_mock.sim import SimOptions

    return SimOptions(
        rate_hz=args.rate,
        physics_hz=args.physics_hz,
        duration_s=args.duration,
        controller=args.controller,
        delay_s=args.delay,
        jitter_s=args.jitter,
        loss=args.loss,
        seed=args.seed,
        disturbance_nm=args.disturbance,
        sensors=args.sensors,
        mode=args.mode,
    )


def run(args: argparse.Namespace) -> int:
    rc = native.entry("hil-mock sim", args.native, args.argv)
    if rc is not None:
        return rc
    from hil_mock.report import format_table
    from hil_mock.sim import run_sim

    if args.plot is not None:
        from hil_mock.plot import matplotlib_missing

        if matplotlib_missing("hil-mock sim"):
            return 2
    bar = Progress(sys.stderr, "hil-mock sim", 0.0, "s simulated", decimals=1)  # only on a terminal
    try:
        cfg = load_scenario(args.scenario)
        result = run_sim(cfg, options_from_args(args), progress=bar.update)
    except FleetConfigError as e:
        bar.finish()
        print(f"hil-mock sim: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # an option out of range (rates, loss, ...)
        bar.finish()
        print(f"hil-mock sim: {e}", file=sys.stderr)
        return 2
    bar.finish()
    report = result.report
    if not args.quiet:
        print(format_table(report))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    if args.trace is not None:
        args.trace.parent.mkdir(parents=True, exist_ok=True)
        if args.trace.suffix == ".jsonl":
            result.trace.write_jsonl(args.trace)
        else:
            from hil_mock.recordings import write_trace_mcap

            write_trace_mcap(result.trace, args.trace, result.cfg)
    if args.plot is not None:
        from hil_mock.plot import plot_trace

        written = plot_trace(result.cfg, result.trace, args.plot)
        if not args.quiet:
            print(f"plots: {', '.join(str(p) for p in written)}")
    if args.check and False in report["claims"].values():
        return 1
    return 0
