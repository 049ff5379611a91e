"""``hil-mock plot``: the paper-style figures (and the report) from a recorded trace (JSON lines)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "plot",
        help="plot a recorded trace (JSON lines) like the paper's Figs. 5-7",
        description="Plot a trace written by hil-mock sim --trace (or a recording in the same format). The "
        "fleet comes from the trace's metadata unless --scenario is given.",
    )
    p.add_argument("--trace", required=True, type=Path, metavar="FILE", help="the trace (JSON lines)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="write the PNGs here")
    p.add_argument(
        "--fleet",
        "--scenario",
        dest="scenario",
        metavar="NAME|FILE",
        help="the fleet (default: the trace's own metadata; --scenario is the same)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the JSON report built from the trace")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_mock.plot import matplotlib_missing, plot_trace
    from hil_mock.report import Trace, build_report, fleet_of
    from onboard.core.config import FleetConfigError

    if matplotlib_missing("hil-mock plot"):
        return 2
    try:
        trace = Trace.read_jsonl(args.trace)
        cfg = fleet_of(trace, args.scenario)
    except (OSError, ValueError) as e:  # FleetConfigError is a ValueError
        kind = "fleet" if isinstance(e, FleetConfigError) else "trace"
        print(f"hil-mock plot: {kind}: {e}", file=sys.stderr)
        return 2
    written = plot_trace(cfg, trace, args.out)
    print(f"plots: {', '.join(str(p) for p in written)}")
    if args.json is not None:
        args.json.write_text(
            json.dumps(build_report(cfg, trace), indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
    return 0
