"""onboard/core/bringup.py: what the bring-up's recorded frames say about a robot's wiring.

The frames come from a small synthetic robot with wiring faults (a reversed motor, a reversed encoder, an IMU
mounted otherwise), seen through the fleet file's current wiring, as the hardware component would deliver
them. The fix the analysis proposes, applied as the next run's wiring, must make every check pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from onboard.core.bringup import (
    Analysis,
    BringupThresholds,
    Recording,
    Window,
    analyse,
    snippet,
    table,
)
from onboard.core.config import WiringConfig, parse_imu_axes
from onboard.core.imu import GRAVITY_MPS2, ImuScale
from onboard.core.model import RawSensorFrame

SCALE = ImuScale(500, 2)
CPR = 1440
R_M, L_M = 0.075, 0.1
TH = BringupThresholds.for_encoders(CPR, 200.0)
DT_US = 5000


@dataclass(frozen=True)
class Faults:
    """The robot's true wiring faults (what the mock's switches do)."""

    flip_motor: tuple[int, ...] = ()
    flip_encoder: tuple[int, ...] = ()
    imu_axes: str = "+x+y+z"  # what the IMU's registers read of the true axes


class Robot:
    """True wheel angles and yaw rate, seen through the faults and then through ``wiring``."""

    def __init__(self, faults: Faults, wiring: WiringConfig) -> None:
        self.f, self.w = faults, wiring
        self.t_us = 0
        self.counts = [0.0, 0.0, 0.0, 0.0]  # true, in counts
        self.yaw_radps = 0.0

    def frame(self) -> RawSensorFrame:
        f, w = self.f, self.w
        enc = [
            round(c) * (-1 if k in f.flip_encoder else 1) * w.encoder_sign[k]
            for k, c in enumerate(self.counts)
        ]
        true_g = (0.0, 0.0, self.yaw_radps)
        true_a = (0.0, 0.0, GRAVITY_MPS2)
        fa = parse_imu_axes(f.imu_axes)
        assert fa is not None
        reg_g = [s * true_g[a] for s, a in fa]
        reg_a = [s * true_a[a] for s, a in fa]
        (sx, ax), (sy, ay), (sz, az) = w.imu_map
        g = [SCALE.gyro_to_raw(s * reg_g[a]) for s, a in ((sx, ax), (sy, ay), (sz, az))]
        acc = [SCALE.accel_to_raw(s * reg_a[a]) for s, a in ((sx, ax), (sy, ay), (sz, az))]
        self.t_us += DT_US
        return RawSensorFrame(
            self.t_us, (enc[0], enc[1], enc[2], enc[3]), (g[0], g[1], g[2]), (acc[0], acc[1], acc[2])
        )

    def still(self, n: int) -> tuple[RawSensorFrame, ...]:
        return tuple(self.frame() for _ in range(n))

    def drive(self, cmd: tuple[float, ...], n: int, *, lifted: bool) -> tuple[RawSensorFrame, ...]:
        """``cmd``: the torques the host wants; the wheels get them through the wiring and the faults."""
        act = [c * self.w.motor_sign[k] * (-1 if k in self.f.flip_motor else 1) for k, c in enumerate(cmd)]
        out = []
        for _ in range(n):
            if lifted:
                for k in range(4):
                    self.counts[k] += 5.0 * act[k]  # a free wheel: 5 counts per frame per unit of torque
            else:
                left, right = act[0] + act[1], act[2] + act[3]
                self.yaw_radps += 0.01 * (right - left)  # eq. (3): ω̇ ∝ τ_R - τ_L
                v_l = 0.001 * (left + right) - L_M * self.yaw_radps
                v_r = 0.001 * (left + right) + L_M * self.yaw_radps
                per_frame = CPR / (2.0 * math.pi * R_M) * DT_US / 1e6
                for k, v in ((0, v_l), (1, v_l), (2, v_r), (3, v_r)):
                    self.counts[k] += v * per_frame
            out.append(self.frame())
        return tuple(out)


def _pulse(robot: Robot, cmd: tuple[float, ...], *, lifted: bool) -> Window:
    zero = (0.0, 0.0, 0.0, 0.0)
    before = robot.drive(zero, 20, lifted=lifted)
    during = robot.drive(cmd, 80, lifted=lifted)
    after = robot.drive(zero, 20, lifted=lifted)
    return Window(before, during, after)


def _one(k: int) -> tuple[float, ...]:
    return tuple(1.0 if j == k else 0.0 for j in range(4))


def record(faults: Faults, wiring: WiringConfig, *, floor: bool = True) -> Recording:
    r = Robot(faults, wiring)
    rest = r.still(100)
    lifted = tuple(_pulse(r, _one(k), lifted=True) for k in range(4))
    if not floor:
        return Recording(rest, lifted)  # type: ignore[arg-type]
    on_floor = tuple(_pulse(r, _one(k), lifted=False) for k in range(4))
    turn = _pulse(r, (-1.0, -1.0, 1.0, 1.0), lifted=False)
    return Recording(rest, lifted, on_floor, turn)  # type: ignore[arg-type]


def run(rec: Recording, wiring: WiringConfig) -> Analysis:
    return analyse(
        rec, wiring, scale=SCALE, counts_per_rev=CPR, wheel_radius_m=R_M, half_track_m=L_M, thresholds=TH
    )


def failed(a: Analysis) -> list[str]:
    return [c.check for c in a.checks if c.ok is False]


def test_a_correctly_wired_robot_passes_every_check() -> None:
    a = run(record(Faults(), WiringConfig()), WiringConfig())
    assert a.passed and failed(a) == [] and a.unresolved == ()
    assert a.wiring == WiringConfig()
    assert len(a.checks) == 4 * 2 + 1 + 4 + 2


@pytest.mark.parametrize(
    ("faults", "failing", "fix"),
    [
        (
            Faults(flip_motor=(0,)),
            {
                "FL forward pulse, lifted: its encoder",
                "FL forward pulse, on the floor: yaw",
            },
            WiringConfig(motor_sign=(-1, 1, 1, 1)),
        ),
        (
            Faults(flip_encoder=(2,)),
            {"FR forward pulse, lifted: its encoder"},
            WiringConfig(encoder_sign=(1, 1, -1, 1)),
        ),
        (
            Faults(flip_motor=(3,), flip_encoder=(3,)),  # the lifted product is right: only the floor sees it
            {
                "RR forward pulse, on the floor: yaw",
            },
            WiringConfig(motor_sign=(1, 1, 1, -1), encoder_sign=(1, 1, 1, -1)),
        ),
    ],
)
def test_a_reversed_wheel_is_found_and_the_fix_makes_the_next_run_pass(
    faults: Faults, failing: set[str], fix: WiringConfig
) -> None:
    a = run(record(faults, WiringConfig()), WiringConfig())
    assert not a.passed
    assert set(failed(a)) >= failing and "IMU at rest: gravity" not in failed(a), failed(a)
    assert a.wiring == fix
    again = run(record(faults, a.wiring), a.wiring)
    assert again.passed, failed(again)


def test_an_upside_down_imu_is_found_by_gravity_and_fixed() -> None:
    faults = Faults(imu_axes="+x-y-z")  # turned 180° about x
    a = run(record(faults, WiringConfig()), WiringConfig())
    assert "IMU at rest: gravity" in failed(a)
    assert "in-place turn (left back, right forward): gyro yaw rate" in failed(a)
    assert not any("lifted" in c for c in failed(a))  # the encoders are fine
    assert a.wiring == WiringConfig(imu_axes="+x-y-z")  # the motors were judged with the corrected gyro
    assert run(record(faults, a.wiring), a.wiring).passed


def test_an_imu_on_its_side_gets_a_right_handed_fix() -> None:
    faults = Faults(imu_axes="+z+y-x")  # the x register reads up (turned 90° about y)
    a = run(record(faults, WiringConfig()), WiringConfig())
    axes = parse_imu_axes(a.wiring.imu_axes)
    assert axes is not None and axes[2] == (1, 0)  # robot z = +raw x
    assert run(record(faults, a.wiring), a.wiring).passed


def test_the_fix_is_relative_to_the_current_wiring() -> None:
    current = WiringConfig(motor_sign=(1, -1, 1, 1))  # a fleet file that already reverses RL
    a = run(record(Faults(flip_motor=(1, 2)), current), current)  # RL really reversed, FR too
    assert a.wiring == WiringConfig(motor_sign=(1, -1, -1, 1))
    assert run(record(Faults(flip_motor=(1, 2)), a.wiring), a.wiring).passed


def test_without_the_floor_a_reversed_wheel_is_not_guessed() -> None:
    a = run(record(Faults(flip_encoder=(1,)), WiringConfig(), floor=False), WiringConfig())
    assert failed(a) == ["RL forward pulse, lifted: its encoder"]
    assert [c.ok for c in a.checks if "floor" in c.expected] == [None] * 6  # skipped rows
    assert a.wiring == WiringConfig()  # motor or encoder: not decided
    assert any("RL: its motor or its encoder is reversed" in u for u in a.unresolved)


def test_swapped_cables_are_reported_not_fixed() -> None:
    r = Robot(Faults(), WiringConfig())
    rec = record(Faults(), WiringConfig())
    lifted = list(rec.lifted)
    # FL's pulse turned RL instead (motor cables swapped): counts of RL move, FL's do not
    base = lifted[0].before[-1]
    moved = tuple(
        RawSensorFrame(
            f.mcu_time_us,
            (base.encoder_counts[0], f.encoder_counts[0], *f.encoder_counts[2:]),
            f.gyro_raw,
            f.accel_raw,
        )  # type: ignore[arg-type]
        for f in lifted[0].during
    )
    lifted[0] = Window(lifted[0].before, moved, ())
    del r
    a = run(Recording(rec.rest, tuple(lifted), rec.floor, rec.turn), WiringConfig())  # type: ignore[arg-type]
    assert {"FL forward pulse, lifted: its encoder", "FL forward pulse, lifted: other wheels"} <= set(
        failed(a)
    )
    assert any("cables of two wheels are swapped" in u for u in a.unresolved)


def test_a_robot_that_does_not_turn_on_the_floor_is_unresolved() -> None:
    rec = record(Faults(), WiringConfig())
    assert rec.floor is not None
    still = Window(rec.floor[0].before, tuple(rec.floor[0].before[-1:] * 80), ())
    a = run(Recording(rec.rest, rec.lifted, (still, *rec.floor[1:]), rec.turn), WiringConfig())  # type: ignore[arg-type]
    assert "FL forward pulse, on the floor: yaw" in failed(a)
    assert any("did not turn on its floor pulse" in u for u in a.unresolved)


def test_snippet_and_table() -> None:
    w = WiringConfig(motor_sign=(-1, 1, 1, 1), imu_axes="+x-y-z")
    text = snippet(3, w)
    assert text == (
        "robots:\n  - id: 3\n"
        '    wiring: {motor_sign: [-1, 1, 1, 1], encoder_sign: [1, 1, 1, 1], imu_axes: "+x-y-z"}\n'
    )
    a = run(record(Faults(flip_motor=(0,)), WiringConfig()), WiringConfig())
    lines = table(a.checks).splitlines()
    assert lines[0].split(" | ")[0].strip() == "check" and lines[0].endswith("result")
    assert len(lines) == 2 + len(a.checks)
    assert lines[2].endswith("FAIL") and "FL forward pulse, lifted: its encoder" in lines[2]
