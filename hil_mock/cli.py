"""``hil-mock``: the hardware-in-the-loop mock's command line.

Every subcommand lives in its own module with a ``register(subparsers)`` function that adds its parser and
sets ``func`` (called with the parsed arguments, returning the exit code). Adding a subcommand is two lines
here: the import and one entry in ``SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn, cast

from hil_mock import export_cli, faults, fleet_cli, matrix, netproxy_cli, plot_cli, sim_cli, stm32_cli
from onboard import __version__
from onboard.cli import OneLineParser, run_entry

Register = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]

SUBCOMMANDS: tuple[Register, ...] = (
    sim_cli.register,
    plot_cli.register,
    export_cli.register,
    stm32_cli.register,
    fleet_cli.register,
    matrix.register,
    faults.register,
    netproxy_cli.register,
)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(  # a usage error is one line and exit code 2
        prog="hil-mock",
        description="Hardware-in-the-loop mock of the formation fleet: simulator, mock STM32, fleet runner.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = cast(
        "argparse._SubParsersAction[argparse.ArgumentParser]",
        parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser),
    )
    sub.required = True
    for register in SUBCOMMANDS:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]  # e.g. to run the same command elsewhere
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. `hil-mock sim ... | head`: stop quietly (Python docs, "Note on SIGPIPE")
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1


def entry() -> NoReturn:
    """The console script: ``main()``, then exit without interpreter finalization (onboard/entry.py)."""
    run_entry(main)


if __name__ == "__main__":
    entry()
