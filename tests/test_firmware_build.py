"""Both boards build with arm-none-eabi-gcc (-Wall -Wextra -Werror -Os), into build/firmware/<board>/ with
ELF, BIN, HEX, map and size report; the emulated build fits its budget (flash <= 64 KB, RAM <= 8 KB); nothing
allocates; the vector table is where the Cortex-M3 looks for it."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hil_mock.firmware import (
    BOARDS,
    FLASH_BUDGET_BYTES,
    RAM_BUDGET_BYTES,
    FirmwareError,
    build,
    size_report,
    toolchain_missing,
)

MISSING = toolchain_missing()
pytestmark = pytest.mark.skipif(
    MISSING is not None, reason=f"{MISSING} (.ci/run installs it; in CI this test runs)"
)


@pytest.fixture(scope="module")
def elves() -> dict[str, Path]:
    return {board: build(board) for board in BOARDS}


@pytest.mark.parametrize("board", BOARDS)
def test_products(elves: dict[str, Path], board: str) -> None:
    out = elves[board].parent
    for name in ("firmware.elf", "firmware.bin", "firmware.hex", "firmware.map", "size.txt"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert out.parts[-3:] == ("build", "firmware", board)


def test_emulated_build_within_budget(elves: dict[str, Path]) -> None:
    r = size_report(elves["qemu"], "qemu")
    assert 0 < r.flash_bytes <= FLASH_BUDGET_BYTES, r
    assert 0 < r.ram_bytes <= RAM_BUDGET_BYTES, r


def test_robot_build_fits_the_f103rc(elves: dict[str, Path]) -> None:
    r = size_report(elves["f103rc"], "f103rc")
    assert r.flash_bytes <= 256 * 1024 and r.ram_bytes <= 48 * 1024, r
    assert r.flash_bytes <= FLASH_BUDGET_BYTES  # the same budget holds for the robot's build


@pytest.mark.parametrize("board", BOARDS)
def test_no_heap_and_vector_table_at_flash_start(elves: dict[str, Path], board: str) -> None:
    nm = shutil.which("arm-none-eabi-nm")
    assert nm is not None
    syms = subprocess.run([nm, str(elves[board])], capture_output=True, text=True, check=True).stdout
    names = {line.split()[-1] for line in syms.splitlines() if line.strip()}
    assert not names & {"malloc", "_malloc_r", "free", "_sbrk", "calloc", "realloc"}
    addr = {line.split()[-1]: line.split()[0] for line in syms.splitlines() if len(line.split()) == 3}
    assert int(addr["vector_table"], 16) == 0x0800_0000
    bin_ = (elves[board].parent / "firmware.bin").read_bytes()
    sp, reset = int.from_bytes(bin_[0:4], "little"), int.from_bytes(bin_[4:8], "little")
    assert sp == 0x2000_0000 + (8 if board == "qemu" else 48) * 1024  # initial stack: the top of RAM
    assert reset & 1 and int(addr["reset_handler"], 16) == reset & ~1  # Thumb bit set


def test_rebuild_is_a_no_op_when_up_to_date(elves: dict[str, Path]) -> None:
    before = elves["qemu"].stat().st_mtime_ns
    assert build("qemu") == elves["qemu"]
    assert elves["qemu"].stat().st_mtime_ns == before


def test_unknown_board_is_a_one_line_error() -> None:
    with pytest.raises(FirmwareError, match="unknown board"):
        build("f407")
