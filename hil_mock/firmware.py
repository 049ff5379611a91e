"""Building the motor-board firmware (firmware_protocol/stm32) and reading its size report.

``build("qemu")`` runs ``make -C firmware_protocol/stm32 BOARD=qemu`` (make rebuilds only what is missing or
stale: every object depends on its sources and headers) and returns the ELF under
``build/firmware/<board>/``. The toolchain is Debian's ``gcc-arm-none-eabi`` + ``libnewlib-arm-none-eabi``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "BOARDS",
    "FLASH_BUDGET_BYTES",
    "RAM_BUDGET_BYTES",
    "SOURCE_DIR",
    "FirmwareError",
    "SizeReport",
    "build",
    "build_dir",
    "size_report",
    "toolchain_missing",
]

SOURCE_DIR = Path(__file__).resolve().parent.parent / "firmware_protocol" / "stm32"
BOARDS = ("f103rc", "qemu")
FLASH_BUDGET_BYTES = 64 * 1024
"""Budget of the emulated build (docs/firmware.md; tests/test_firmware_build.py): flash <= 64 KB ..."""
RAM_BUDGET_BYTES = 8 * 1024
"""... and RAM <= 8 KB (all of the stm32vldiscovery's RAM)."""
_CC = "arm-none-eabi-gcc"
_SIZE = "arm-none-eabi-size"
_FLASH_SECTIONS = (".isr_vector", ".text", ".ARM.exidx", ".data")
_RAM_SECTIONS = (".data", ".bss", "._stack")


class FirmwareError(RuntimeError):
    """The firmware could not be built (one line: what is missing or which command failed)."""


@dataclass(frozen=True)
class SizeReport:
    """Bytes per output section and the totals: flash = code + constants + initialised data; RAM = data +
    zeroed data + the reserved stack."""

    board: str
    sections: tuple[tuple[str, int], ...]
    flash_bytes: int
    ram_bytes: int

    def as_dict(self) -> dict[str, object]:
        return {
            "board": self.board,
            "flash_bytes": self.flash_bytes,
            "ram_bytes": self.ram_bytes,
            "sections": dict(self.sections),
        }


def toolchain_missing() -> str | None:
    """A one-line reason when the cross toolchain or make is not installed, else None."""
    for tool in ("make", _CC, _SIZE):
        if shutil.which(tool) is None:
            return (
                f"{tool} not found: apt-get install --no-install-recommends make gcc-arm-none-eabi "
                "libnewlib-arm-none-eabi"
            )
    return None


def build_dir(board: str) -> Path:
    return SOURCE_DIR.parent.parent / "build" / "firmware" / board


def build(board: str, out: Path | None = None) -> Path:
    """Build (or bring up to date) one board's firmware; returns its ELF. Raises :class:`FirmwareError`."""
    if board not in BOARDS:
        raise FirmwareError(f"unknown board {board!r} (known: {', '.join(BOARDS)})")
    missing = toolchain_missing()
    if missing is not None:
        raise FirmwareError(missing)
    out = out or build_dir(board)
    env = {**os.environ, "LC_ALL": "C"}
    proc = subprocess.run(
        ["make", "-s", "-C", str(SOURCE_DIR), f"BOARD={board}", f"OUT={out}"],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        detail = next((ln for ln in lines if "error" in ln.lower()), lines[-1] if lines else "")
        raise FirmwareError(f"make BOARD={board} failed (exit {proc.returncode}): {detail.strip()}")
    elf = out / "firmware.elf"
    if not elf.is_file():
        raise FirmwareError(f"make BOARD={board} produced no {elf}")
    return elf


def size_report(elf: Path, board: str = "") -> SizeReport:
    """Section sizes of an ELF (``arm-none-eabi-size -A``)."""
    proc = subprocess.run([_SIZE, "-A", "-d", str(elf)], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise FirmwareError(f"{_SIZE} {elf} failed: {proc.stderr.strip()}")
    sections: list[tuple[str, int]] = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith(".") and parts[1].isdigit():
            sections.append((parts[0], int(parts[1])))
    sizes = dict(sections)
    return SizeReport(
        board=board or elf.parent.name,
        sections=tuple(sections),
        flash_bytes=sum(sizes.get(s, 0) for s in _FLASH_SECTIONS),
        ram_bytes=sum(sizes.get(s, 0) for s in _RAM_SECTIONS),
    )
