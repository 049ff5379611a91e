"""The firmware's application core (firmware_protocol/stm32/core/app.c) on the host with a fake board: encoder
wrap, IMU set-up and failure, the command watchdog, no torque before Arm, the motor model, undervoltage,
encoder edge rate, RX overrun, the Telemetry rate (firmware_protocol/stm32/test/test_app.c)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hil_mock.bridge import MotorModel
from hil_mock.firmware import SOURCE_DIR

CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")

TESTS = (
    "encoder_wrap",
    "imu_setup",
    "imu_failure",
    "watchdog",
    "no_torque_before_arm",
    "motor_model",
    "undervoltage",
    "encoder_rate",
    "rx_overrun",
    "telemetry_rate",
    "tickless",
    "held_counts",
)


@pytest.fixture(scope="module")
def test_app(tmp_path_factory: pytest.TempPathFactory) -> Path:
    assert CC is not None
    out = tmp_path_factory.mktemp("fw") / "test_app"
    c = SOURCE_DIR.parent / "c"
    r = subprocess.run(
        [
            CC,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            f"-I{SOURCE_DIR / 'boards' / 'f103rc'}",
            f"-I{SOURCE_DIR / 'core'}",
            f"-I{c}",
            "-o",
            str(out),
            str(SOURCE_DIR / "test" / "test_app.c"),
            str(SOURCE_DIR / "core" / "app.c"),
            str(SOURCE_DIR / "core" / "motor.c"),
            str(c / "fp_protocol.c"),
            str(c / "fp_mcu.c"),
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize("name", TESTS)
def test_app_core(test_app: Path, name: str) -> None:
    r = subprocess.run([str(test_app), name], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == f"ok {name}", r.stdout + r.stderr
    assert r.returncode == 0


def test_every_c_test_is_run(test_app: Path) -> None:
    r = subprocess.run([str(test_app)], capture_output=True, text=True, timeout=120)
    names = {line.split()[1].rstrip(":") for line in r.stdout.splitlines()}
    assert names == set(TESTS)


def test_plant_motor_model_inverts_the_firmware_one() -> None:
    """The plant bridge's torque from a duty is the inverse of the firmware's duty from a torque."""
    m = MotorModel(kt_nm_per_a=0.0125, resistance_ohm=1.8, gear_ratio=30.0)
    for tau, w in ((1.0, 0.0), (-0.7, 12.0), (0.3, -5.0)):
        d = m.duty(tau, 12.0, w)
        assert m.torque_nm(d, 12.0, w) == pytest.approx(tau)
    assert m.duty(1.0, 12.0, 0.0) == pytest.approx(0.4)  # the C test's figure: 2.67 A x 1.8 ohm / 12 V
    assert m.torque_nm(0.0, 12.0, 10.0) < 0  # a shorted, spinning motor brakes
