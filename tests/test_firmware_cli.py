"""User mistakes around the firmware in the loop: one line on stderr, exit code 2, nothing left running."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hil_mock.firmware import FirmwareError, build


def _stm32(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil_mock.cli", "stm32", "--id", "1", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_missing_elf(tmp_path: Path) -> None:
    r = _stm32("--firmware", str(tmp_path / "nope.elf"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope.elf" in lines[0], r.stderr
    assert r.stdout == ""


def test_missing_qemu(tmp_path: Path) -> None:
    elf = tmp_path / "fw.elf"
    elf.write_bytes(b"\x7fELF")
    r = _stm32("--firmware", str(elf), "--qemu", str(tmp_path / "no-qemu"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not found" in lines[0] and "qemu-system-arm" in lines[0], r.stderr


def test_time_scale_is_refused_on_firmware(tmp_path: Path) -> None:
    r = _stm32("--firmware", str(tmp_path / "x.elf"), "--time-scale", "2")
    assert r.returncode == 2 and "time-scale" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_unknown_board() -> None:
    with pytest.raises(FirmwareError, match="unknown board 'stm32f4'"):
        build("stm32f4")
