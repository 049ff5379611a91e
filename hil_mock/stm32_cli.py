"""``hil-mock stm32``: run one mock STM32 on a pseudo-terminal; ``hil-mock stm32-ctl``: talk to a running one.

    hil-mock stm32 --scenario paper-experiment --id 1 [--link /tmp/robot1.tty] [--control /tmp/robot1.sock]
    hil-mock stm32-ctl /tmp/robot1.sock tx_drop=0.01 unplug=2     # prints the board's status as JSON
    hil-mock stm32 --id 1 --lifted --flip-motor 0 --flip-encoder 2 --imu-axes=+x-y-z   # wiring faults

Wiring faults (a motor or an encoder reversed, the IMU mounted otherwise) and --lifted (wheels off the
ground) are for onboard bringup (docs/bringup.md); the Python mock only, not --firmware.

The first line on stdout is the device path to open (the ``--link`` path if given, else /dev/pts/N); events
are JSON lines on stderr. See docs/hil.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from onboard.cli import DocHelpFormatter
from onboard.core.config import FleetConfigError
from onboard.fleetfile import load_scenario

_SWITCHES = ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt")


def _at(text: str) -> tuple[float, dict[str, Any]]:
    t, sep, cmd = text.partition(":")
    try:
        if not sep:
            raise ValueError("expected T:JSON")
        obj = json.loads(cmd)
        if not isinstance(obj, dict):
            raise ValueError("the command must be a JSON object")
        return float(t), obj
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e} (e.g. '12.5:{{\"unplug\": 2}}')") from None


def _probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        p = -1.0
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
    return p


def _wheel(text: str) -> int:
    if text not in ("0", "1", "2", "3"):
        raise argparse.ArgumentTypeError(
            f"expected a wheel index 0-3 (front-left, rear-left, front-right, rear-right), got {text!r}"
        )
    return int(text)


def _imu_axes(text: str) -> str:
    from onboard.core.config import parse_imu_axes

    if parse_imu_axes(text) is None:
        raise argparse.ArgumentTypeError(
            f"expected a signed permutation of x, y, z like -y+x+z, got {text!r}"
        )
    return text


def add_stm32_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--fleet",
        "--scenario",
        dest="scenario",
        metavar="NAME|FILE",
        help="shipped scenario name or fleet file (default paper-experiment; --scenario is the same)",
    )
    src.add_argument("--config", help="fleet file (same as --fleet FILE)")
    p.add_argument("--id", type=int, required=True, help="robot id in the fleet file")
    p.add_argument("--link", help="stable symbolic link to the pseudo-terminal (re-pointed after an unplug)")
    p.add_argument(
        "--baud", type=int, help="line rate to throttle to (default: the fleet file's serial.baud)"
    )
    p.add_argument(
        "--no-throttle", action="store_true", help="no baud-rate throttling (a bare pseudo-terminal)"
    )
    p.add_argument("--trace", help="write the plant's true state (JSON lines) to this file")
    p.add_argument("--trace-hz", type=float, default=100.0, help="true-state trace rate (default 100)")
    p.add_argument("--summary", help="write the board's final status and counters (JSON) here at exit")
    p.add_argument("--control", help="UNIX socket for run-time fault switches (see hil-mock stm32-ctl)")
    p.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and the fault switches")
    p.add_argument("--duration", type=float, help="exit after this many wall seconds")
    for name in _SWITCHES:
        p.add_argument(
            f"--{name.replace('_', '-')}",
            type=_probability,
            default=0.0,
            metavar="P",
            help=f"fault switch {name}: per-byte probability",
        )
    p.add_argument("--silent", action="store_true", help="start silent (not answering)")
    p.add_argument(
        "--flip-motor",
        type=_wheel,
        action="append",
        default=[],
        metavar="W",
        help="wiring fault: wheel W's motor reversed (0 front-left, 1 rear-left, 2 front-right, 3 rear-right;"
        " repeatable)",
    )
    p.add_argument(
        "--flip-encoder",
        type=_wheel,
        action="append",
        default=[],
        metavar="W",
        help="wiring fault: wheel W's encoder counts backwards (repeatable)",
    )
    p.add_argument(
        "--imu-axes",
        "--swap-imu-axes",
        type=_imu_axes,
        default="+x+y+z",
        metavar="AXES",
        help="wiring fault: what the IMU's x, y, z registers read of the true axes, e.g. +x-y-z (upside "
        "down) or -y+x+z (turned 90 degrees); write it as --imu-axes=-y+x+z",
    )
    p.add_argument(
        "--lifted", action="store_true", help="the wheels off the ground: they spin freely, the body is still"
    )
    from hil_mock import qemu_cli

    qemu_cli.add_arguments(p)
    p.add_argument(
        "--at",
        type=_at,
        action="append",
        default=[],
        metavar="T:JSON",
        help="run a control command T seconds after start, e.g. '10:{\"reset\": true}'",
    )


def run_stm32(args: argparse.Namespace) -> int:
    from hil_mock import options as o
    from hil_mock.stm32 import (
        BoardWiring,
        FaultSwitches,
        MockOptions,
        MockStm32,
        install_signal_handlers,
        json_logger,
    )

    try:
        cfg = load_scenario(args.config or args.scenario or "paper-experiment")
        cfg.robot(args.id)
    except FleetConfigError as e:
        print(f"hil-mock stm32: {e}", file=sys.stderr)
        return 2
    for problem in (
        o.BAUD.problem("--baud", args.baud),
        o.TRACE_HZ.problem("--trace-hz", args.trace_hz),
        o.TIME_SCALE.problem("--time-scale", args.time_scale),
        o.DURATION_S.problem("--duration", args.duration),
        o.SEED.problem("--seed", args.seed),
    ):
        if problem is not None:
            print(f"hil-mock stm32: {problem}", file=sys.stderr)
            return 2
    switches = FaultSwitches(**{n: getattr(args, n) for n in _SWITCHES}, silent=args.silent)
    wiring = BoardWiring(
        flip_motor=tuple(sorted(set(args.flip_motor))),
        flip_encoder=tuple(sorted(set(args.flip_encoder))),
        imu_axes=args.imu_axes,
        lifted=args.lifted,
    )
    if args.firmware and wiring != BoardWiring():
        print(
            "hil-mock stm32: --flip-motor, --flip-encoder, --imu-axes and --lifted need the Python mock "
            "(not --firmware)",
            file=sys.stderr,
        )
        return 2
    schedule = list(args.at)
    if args.duration is not None:
        schedule.append((args.duration, {"stop": True}))
    opts = MockOptions(
        robot_id=args.id,
        link=args.link,
        baud=args.baud,
        throttle=not args.no_throttle,
        trace=args.trace,
        trace_hz=args.trace_hz,
        summary=args.summary,
        control=args.control,
        time_scale=args.time_scale,
        seed=args.seed,
        faults=switches,
        wiring=wiring,
        schedule=tuple(schedule),
    )
    if args.firmware:  # the same board options, the firmware under QEMU instead of the Python MCU
        from hil_mock import qemu_cli

        return qemu_cli.run(args, cfg, opts)
    try:
        board = MockStm32(cfg, opts, log=json_logger(args.id))
    except (OSError, ValueError) as e:
        print(f"hil-mock stm32: {e}", file=sys.stderr)
        return 2
    install_signal_handlers(board)
    print(board.pty.path, flush=True)
    board.run()
    return 0


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def run_stm32_ctl(args: argparse.Namespace) -> int:
    from hil_mock.control_socket import send_control

    cmd: dict[str, Any] = {}
    for item in args.command:
        if item.lstrip().startswith("{"):
            obj = _value(item)
            if not isinstance(obj, dict):
                print(f"hil-mock stm32-ctl: not a JSON object: {item!r}", file=sys.stderr)
                return 2
            cmd.update(obj)
        else:
            k, sep, v = item.partition("=")
            cmd[k] = _value(v) if sep else True
    if not cmd:
        cmd = {"status": True}
    try:
        reply = send_control(args.socket, cmd)
    except (OSError, ValueError) as e:
        print(f"hil-mock stm32-ctl: {args.socket}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=1))
    return 0 if reply.get("ok") else 1


def register(subparsers: Any) -> None:
    """Add ``stm32`` and ``stm32-ctl`` to the ``hil-mock`` command (hil_mock/cli.py)."""
    p = subparsers.add_parser(
        "stm32",
        help="run a mock STM32 motor board on a pseudo-terminal",
        description=__doc__,
        formatter_class=DocHelpFormatter,
    )
    add_stm32_arguments(p)
    p.set_defaults(func=run_stm32)
    c = subparsers.add_parser(
        "stm32-ctl", help="set fault switches of a running mock STM32 / read its status"
    )
    c.add_argument("socket", help="the mock's --control socket")
    c.add_argument(
        "command",
        nargs="*",
        help="key=value (tx_drop=P, tx_corrupt=P, rx_drop=P, rx_corrupt=P, silent=true, unplug=S, "
        "plug, reset, status; the Python mock's wiring: flip_motor=[0], flip_encoder=[2], imu_axes=+x-y-z, "
        "lifted=true) or a JSON object",
    )
    c.set_defaults(func=run_stm32_ctl)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hil-mock")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
