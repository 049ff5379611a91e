"""``hil-mock plot``: the paper-style figures (and the report) from any recording: a simulator trace, a fleet
recording folder, or robots' MCAP files (hil_mock/recordings.py reads them)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "plot",
        help="plot a recording (sim trace, fleet recording folder, robots' MCAP files) like Figs. 5-7",
        description="Plot a trace written by hil-mock sim --trace (MCAP or JSON lines), a folder written by "
        "hil-mock fleet --record (the plants' true states with the daemons' controller quantities), or "
        "MCAP recordings copied from real robots (a folder or one file: no true state there, so the figures "
        "use the robots' estimates and say so). The fleet comes from the recording's metadata unless "
        "--fleet is given.",
    )
    p.add_argument(
        "recording",
        nargs="?",
        type=Path,
        metavar="FILE|DIR",
        help="the recording: a trace (.mcap or .jsonl), a fleet recording folder, or robots' .mcap files",
    )
    p.add_argument("--trace", type=Path, metavar="FILE", help="the same as the positional argument")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="write the PNGs here")
    p.add_argument(
        "--fleet",
        "--scenario",
        dest="scenario",
        metavar="NAME|FILE",
        help="the fleet (default: the recording's own metadata; --scenario is the same)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the JSON report built from the trace")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_mock.plot import matplotlib_missing, plot_trace
    from hil_mock.recordings import load
    from hil_mock.report import build_report
    from onboard.core.config import FleetConfigError

    source = args.recording if args.recording is not None else args.trace
    if source is None or (args.recording is not None and args.trace is not None):
        print("hil-mock plot: give the recording once: FILE|DIR or --trace FILE", file=sys.stderr)
        return 2
    if matplotlib_missing("hil-mock plot"):
        return 2
    try:
        loaded = load(source, args.scenario)
    except (OSError, ValueError) as e:  # FleetConfigError and RecordingError are ValueErrors
        kind = "fleet" if isinstance(e, FleetConfigError) else "recording"
        print(f"hil-mock plot: {kind}: {e}", file=sys.stderr)
        return 2
    if not len(loaded.trace):
        print(f"hil-mock plot: recording: {source}: no tick of the run (t >= 0) to plot", file=sys.stderr)
        return 2
    note = "estimates: no true state in these recordings" if loaded.estimated else None
    written = plot_trace(loaded.cfg, loaded.trace, args.out, note=note)
    print(f"plots: {', '.join(str(p) for p in written)}")
    if args.json is not None:
        args.json.write_text(
            json.dumps(build_report(loaded.cfg, loaded.trace), indent=2, allow_nan=False) + "\n",
            encoding="utf-8",
        )
    return 0
