"""``onboard``: the robot daemon's command line.

    onboard --role leader|follower --id N [--config FLEET.yaml] [--serial DEV] [--baud B]
            [--zenoh-config FILE] [--record FILE] [--log-format auto|json|console]
    onboard --check-config FLEET.yaml
    onboard bringup --id N --i-have-lifted-the-wheels [--fleet NAME|FILE] [--port DEV]   (docs/bringup.md)
    onboard --list-ports
    onboard --version | --help

Without ``--config`` the embedded ``paper-experiment`` fleet is used; without ``--serial`` the fleet file's
``serial.device`` (default ``/dev/stm32``, the udev name of the motor board). Every command-line or fleet-file
error is one line on stderr naming what is wrong, and exit code 2 (no traceback).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, NoReturn

from onboard import __version__
from onboard.entry import run as run_entry

if TYPE_CHECKING:
    from onboard.core.config import FleetConfig

DEFAULT_SCENARIO = "paper-experiment"
EXIT_CONFIG = 2


__all__ = [
    "OneLineParser",
    "build_parser",
    "config_error",
    "entry",
    "load_fleet_or_exit",
    "main",
    "run_entry",
]
"""onboard.cli is also the shell's public API for the other command-line programs (hil_mock's): the
one-line argument parser and ``run_entry`` (onboard/entry.py: exit without the interpreter's finalization)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is a single line ``prog: error: ...`` and exit code 2 (no usage block)."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        sys.exit(EXIT_CONFIG)


class DocHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """A command's module docstring as its ``--help`` description: line breaks kept, the reStructuredText
    and Markdown backticks of the source (````name````, ```name```) dropped, and every help string too."""

    @staticmethod
    def _plain(text: str) -> str:
        return re.sub(r"`{1,2}([^`]*)`{1,2}", r"\1", text)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return super()._fill_text(self._plain(text), width, indent)

    def _expand_help(self, action: argparse.Action) -> str:
        return self._plain(super()._expand_help(action))


def config_error(prog: str, message: str) -> int:
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    return EXIT_CONFIG


def load_fleet_or_exit(path: str | None, *, prog: str = "onboard") -> FleetConfig:
    """The fleet file at ``path`` (or the embedded default); on any error one line and exit 2."""
    from onboard.core.config import FleetConfigError
    from onboard.fleetfile import load_fleet, load_scenario, scenario_names

    try:
        if path is None:
            return load_scenario(DEFAULT_SCENARIO)
        if not os.path.exists(path):
            if path in scenario_names():
                return load_scenario(path)
            raise FleetConfigError(
                f"{path}: no such file (nor a shipped scenario: {', '.join(scenario_names())})"
            )
        return load_fleet(path)
    except FleetConfigError as e:
        sys.exit(config_error(prog, str(e)))
    except OSError as e:
        sys.exit(config_error(prog, f"{path}: {e.strerror or e}"))


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="onboard",
        description="Onboard daemon of one robot of a leader-steered rigid formation (FT-PPC): serial link "
        "to the motor board, Zenoh neighbour bus, fixed-rate control loop, safety state machine.",
        epilog="Exit codes: 0 after a clean stop (SIGTERM/SIGINT), 2 for a command-line or fleet-file error, "
        "1 for a failure at run time.",
    )
    p.add_argument(
        "--role", choices=("leader", "follower"), help="this robot's role (must match the fleet file)"
    )
    p.add_argument("--id", type=int, metavar="N", help="this robot's id in the fleet file")
    p.add_argument(
        "--fleet",
        "--config",
        dest="config",
        metavar="NAME|FILE",
        help=f"fleet file or shipped scenario (default: the embedded {DEFAULT_SCENARIO} fleet, the paper's "
        "Section V experiment); --config is the same",
    )
    p.add_argument(
        "--serial", metavar="DEV", help="serial device of the motor board (default: serial.device)"
    )
    p.add_argument("--baud", type=int, metavar="B", help="baud rate (default: serial.baud)")
    p.add_argument(
        "--zenoh-config", metavar="FILE", help="a full Zenoh configuration file (JSON5) to use as is"
    )
    p.add_argument(
        "--record",
        metavar="FILE",
        help="record every control tick to FILE (MCAP; JSON lines if FILE ends in .jsonl; default: none, "
        "or a file in recording.directory when the fleet file's recording.enabled is true)",
    )
    p.add_argument(
        "--log-format",
        choices=("auto", "json", "console"),
        default="auto",
        help="auto (default): console on a terminal, JSON lines otherwise (journald)",
    )
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info")
    p.add_argument(
        "--check-config", metavar="FLEET.yaml", help="validate a fleet file, print a summary, exit"
    )
    p.add_argument(
        "--list-ports",
        action="store_true",
        help="list the serial ports (VID:PID, serial number, description), mark the STM32 bridges, exit",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def summary(cfg: FleetConfig, source: str) -> str:
    lines = [
        f"{source}: fleet {cfg.name!r} is valid",
        f"  robots: {len(cfg.robots)}, leader {cfg.leader_id}, duration {cfg.duration_s:g} s",
    ]
    for r in cfg.robots:
        nb = cfg.in_neighbours(r.id)
        lines.append(
            f"  robot {r.id}: {r.role}, in-neighbours {list(nb)}, initial pose "
            f"({r.initial_pose.x_m:g}, {r.initial_pose.y_m:g}, {r.initial_pose.yaw_rad:g})"
        )
    z = cfg.zenoh
    lines += [
        f"  edges (j -> i): {[list(e) for e in cfg.shape.edges]}",
        f"  controller: {cfg.controller.kind} ({cfg.controller.mode}), control {cfg.rates.control_hz:g} Hz, "
        f"telemetry {cfg.rates.telemetry_hz:g} Hz",
        f"  serial: {cfg.serial.device} at {cfg.serial.baud} baud, MCU watchdog {cfg.serial.watchdog_ms} ms",
        f"  zenoh: {z.mode}, connect {list(z.connect)}, router listens on {list(z.router_listen)}, "
        f"lease {z.lease_ms} ms, keys {z.key_prefix}/{cfg.name}/...",
        f"  failsafe: neighbour timeout {cfg.failsafe.neighbour_timeout_s:g} s, "
        f"link timeout {cfg.failsafe.link_timeout_s:g} s",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bringup"]:  # onboard bringup --id N ... (onboard/bringup.py, docs/bringup.md)
        from onboard.bringup import main as bringup

        return bringup(argv[1:])
    p = build_parser()
    args = p.parse_args(argv)
    if args.list_ports:
        from onboard.link.ports import list_ports, port_lines

        print("\n".join(port_lines(list_ports())))
        return 0
    if args.check_config is not None:
        others = [f"--{n.replace('_', '-')}" for n in ("role", "id", "config", "serial", "baud", "record")]
        used = [o for o in others if getattr(args, o[2:].replace("-", "_")) is not None]
        if used:
            return config_error("onboard", f"--check-config takes no other options (got {', '.join(used)})")
        cfg = load_fleet_or_exit(args.check_config)
        print(summary(cfg, args.check_config))
        return 0
    if args.role is None:
        p.error("the following arguments are required: --role")
    if args.id is None:
        p.error("the following arguments are required: --id")
    from onboard.core.config import SERIAL_BAUD_MAX, SERIAL_BAUD_MIN

    if args.baud is not None and not SERIAL_BAUD_MIN <= args.baud <= SERIAL_BAUD_MAX:
        p.error(
            f"argument --baud: expected an integer in [{SERIAL_BAUD_MIN}, {SERIAL_BAUD_MAX}], got {args.baud}"
        )
    cfg = load_fleet_or_exit(args.config)
    source = args.config or f"the embedded {DEFAULT_SCENARIO} fleet"
    ids = [r.id for r in cfg.robots]
    if args.id not in ids:
        return config_error("onboard", f"--id {args.id}: no such robot in {source} (ids: {ids})")
    role = cfg.robot(args.id).role
    if role != args.role:
        return config_error(
            "onboard", f"--role {args.role} does not match {source}: robot {args.id} is the {role}"
        )
    if args.zenoh_config is not None:
        try:
            import zenoh

            zenoh.Config.from_file(args.zenoh_config)
        except Exception as e:
            return config_error("onboard", f"--zenoh-config {args.zenoh_config}: {e}")
    if args.record is None and cfg.recording.enabled:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        args.record = os.path.join(cfg.recording.directory, f"{cfg.name}-robot{args.id}-{stamp}.mcap")
    if args.record is not None:
        parent = os.path.dirname(os.path.abspath(args.record))
        if not os.path.isdir(parent):
            return config_error("onboard", f"--record {args.record}: no such directory {parent}")
        if not os.access(parent, os.W_OK):
            return config_error("onboard", f"--record {args.record}: directory {parent} is not writable")

    from onboard.daemon import DaemonOptions, run

    opts = DaemonOptions(
        fleet=cfg,
        robot_id=args.id,
        serial_device=args.serial or cfg.serial.device,
        baud=args.baud or cfg.serial.baud,
        zenoh_config_file=args.zenoh_config,
        record_path=args.record,
        log_format=args.log_format,
        log_level=args.log_level,
    )
    return int(run(opts))


def entry() -> NoReturn:
    """The console script: ``main()``, then exit without interpreter finalization (onboard/entry.py)."""
    run_entry(main)


if __name__ == "__main__":
    entry()
