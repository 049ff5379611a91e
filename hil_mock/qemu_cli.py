"""``hil-mock stm32 --firmware ELF``: the motor board as the real firmware under QEMU (qemu_stm32.py).

Same arguments, outputs and control socket as the Python mock (docs/hil.md); the first stdout line is the
device to open. ``--firmware build`` builds the ``qemu`` board first (make: only when missing or stale).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil_mock.board_shell import MockOptions
    from onboard.core.config import FleetConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--firmware",
        metavar="ELF",
        help="run this firmware (board qemu) under QEMU instead of the Python mock; 'build' builds it first",
    )
    p.add_argument("--qemu", default="qemu-system-arm", help="the QEMU binary (default qemu-system-arm)")
    p.add_argument(
        "--sensors-by",
        choices=("file", "uart"),
        default="file",
        help="--firmware: how Sensors reach the firmware: a file read by semihosting (default; a few per "
        "cent of a core) or USART2 like the rest of the bridge (QEMU then takes one byte per main-loop "
        "iteration: several times the CPU)",
    )
    p.add_argument(
        "--link-by",
        choices=("file", "uart"),
        default="file",
        help="--firmware: how the daemon's bytes reach the firmware: appended to a file read by semihosting "
        "(default) or on USART1 (one byte per QEMU main-loop iteration: about twice QEMU's CPU)",
    )
    p.add_argument(
        "--tx-by",
        choices=("fifo", "uart"),
        default="fifo",
        help="--firmware: how the firmware's bytes (to the host and to the plant) leave: a frame per "
        "semihosting write into a FIFO (default) or byte by byte on its USARTs",
    )


def firmware_path(spec: str) -> Path:
    """The ELF for ``--firmware`` (``build``: build the qemu board now). Raises FirmwareError."""
    if spec == "build":
        from hil_mock.firmware import build

        return build("qemu")
    return Path(spec)


def fleet_mock_args(robot_ids: list[int]) -> dict[int, list[str]]:
    """``hil-mock fleet --mcu qemu``: every robot's board on the firmware, built now if missing or stale.
    Raises RuntimeError (FirmwareError, QemuError) with a one-line reason."""
    from hil_mock.firmware import build
    from hil_mock.qemu_stm32 import QemuError, qemu_missing

    missing = qemu_missing()
    if missing is not None:
        raise QemuError(missing)
    elf = str(build("qemu"))
    return {rid: ["--firmware", elf] for rid in robot_ids}


def run(args: argparse.Namespace, cfg: FleetConfig, opts: MockOptions) -> int:
    """``hil-mock stm32 --firmware ELF``: the board ``opts`` (built and checked by hil_mock.stm32_cli) on the
    firmware under QEMU."""
    from hil_mock.board_shell import install_signal_handlers, json_logger
    from hil_mock.firmware import FirmwareError
    from hil_mock.qemu_stm32 import QemuError, QemuStm32, qemu_missing

    if opts.time_scale != 1.0:
        print("hil-mock stm32: --firmware runs on QEMU's clock: --time-scale must be 1", file=sys.stderr)
        return 2
    missing = qemu_missing(args.qemu)
    if missing is not None:
        print(f"hil-mock stm32: {missing}", file=sys.stderr)
        return 2
    try:
        elf = firmware_path(args.firmware)
    except FirmwareError as e:
        print(f"hil-mock stm32: {e}", file=sys.stderr)
        return 2
    if not elf.is_file():
        print(f"hil-mock stm32: --firmware {elf}: no such file", file=sys.stderr)
        return 2
    try:
        board = QemuStm32(
            cfg,
            opts,
            elf,
            qemu=args.qemu,
            log=json_logger(args.id),
            sensors_by_file=args.sensors_by == "file",
            link_by_file=args.link_by == "file",
            tx_by_fifo=args.tx_by == "fifo",
        )
    except (OSError, ValueError, QemuError) as e:
        print(f"hil-mock stm32: {e}", file=sys.stderr)
        return 2
    install_signal_handlers(board)
    print(board.pty.path, flush=True)
    board.run()
    return 0
