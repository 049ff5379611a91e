"""``hil-mock export``: a recording's channels as CSV files (one per channel, first column ``time``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "export",
        help="export an MCAP recording (file or folder) as CSV, one file per channel",
        description="Write one CSV per channel of an MCAP recording (a daemon's, with its rotated files; a "
        "simulator trace; a fleet recording folder; onboard-ctl record's): first column time (s), then the "
        "channel's fields; empty cells where a message lacks a field. PlotJuggler's CSV loader reads them.",
    )
    p.add_argument("recording", type=Path, metavar="IN.mcap|DIR", help="an MCAP file or a folder of them")
    p.add_argument("--csv", required=True, type=Path, metavar="OUTDIR", help="write the CSV files here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_mock.recordings import export_csv

    try:
        written = export_csv(args.recording, args.csv)
    except (OSError, ValueError) as e:  # RecordingError is a ValueError
        print(f"hil-mock export: {args.recording}: {e}", file=sys.stderr)
        return 2
    if not written:
        print(f"hil-mock export: {args.recording}: no messages to export", file=sys.stderr)
        return 1
    print(f"csv: {', '.join(str(p) for p in written)}")
    return 0
