"""Value types shared by every part of the core: vehicle parameters and robot states.

Conventions (used everywhere in this project):
- SI units, carried in names: ``x_m``, ``yaw_rad``, ``v_mps``, ``omega_radps``, ``dt_s``, ``tau_nm``.
- World frame XOY, yaw counter-clockwise from +X. Leader frame: x forward, y left.
- ``p`` is the head point of the paper, p = p_c + h [cos θ, sin θ] (Section II-A); ``p_c`` the centroid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.core.values import fast_frozen


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one skid-steer vehicle (paper Section II-A, eq. 2-3).

    mass_kg: m; inertia_kgm2: I_z; half_track_m: l (2l between the driving wheels);
    head_offset_m: h (head point ahead of the centroid); wheel_radius_m: r.
    """

    mass_kg: float = 11.8
    inertia_kgm2: float = 0.153
    half_track_m: float = 0.1
    head_offset_m: float = 0.15
    wheel_radius_m: float = 0.075


@fast_frozen
@dataclass(frozen=True)
class Pose:
    """Centroid pose q_c = [x_c, y_c, θ] of eq. (1)."""

    x_m: float
    y_m: float
    yaw_rad: float


@fast_frozen
@dataclass(frozen=True)
class RobotState:
    """What a robot knows of itself and shares with its out-neighbours.

    Head point (x_m, y_m) = p_i; yaw_rad = θ_i; v_mps = v_ci (centroid speed, eq. 1); omega_radps = ω_i.
    frame_yaw_rad, frame_omega_radps: the formation frame θ_F, ω_F (docs/design.md §4.1).
    ax_mps2, ay_mps2: the head point's commanded acceleration; frame_alpha_radps2: the formation frame's
    angular acceleration (feed-forward, docs/design.md §4.10); zero where not known.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    frame_yaw_rad: float
    frame_omega_radps: float
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    frame_alpha_radps2: float = 0.0

    @staticmethod
    def from_centroid(
        pose: Pose,
        v_mps: float,
        omega_radps: float,
        head_offset_m: float,
        frame_yaw_rad: float | None = None,
        frame_omega_radps: float | None = None,
    ) -> RobotState:
        """Build a state from a centroid pose (p = p_c + h[cos θ, sin θ])."""
        return RobotState(
            x_m=pose.x_m + head_offset_m * math.cos(pose.yaw_rad),
            y_m=pose.y_m + head_offset_m * math.sin(pose.yaw_rad),
            yaw_rad=pose.yaw_rad,
            v_mps=v_mps,
            omega_radps=omega_radps,
            frame_yaw_rad=pose.yaw_rad if frame_yaw_rad is None else frame_yaw_rad,
            frame_omega_radps=omega_radps if frame_omega_radps is None else frame_omega_radps,
        )

    def centroid(self, head_offset_m: float) -> Pose:
        """The centroid pose behind this head point."""
        return Pose(
            x_m=self.x_m - head_offset_m * math.cos(self.yaw_rad),
            y_m=self.y_m - head_offset_m * math.sin(self.yaw_rad),
            yaw_rad=self.yaw_rad,
        )


@dataclass(frozen=True)
class RawSensorFrame:
    """One telemetry frame's sensor content as the motor board sends it (firmware_protocol's Telemetry):
    the MCU's µs clock (u32, wraps), the four wheels' cumulative quadrature counts (int32, wrap; front-left,
    rear-left, front-right, rear-right) and the MPU6050's raw gyro and accelerometer words (int16, x y z).
    What the hardware component reads, the estimator takes and the virtual sensors produce."""

    mcu_time_us: int
    encoder_counts: tuple[int, int, int, int]
    gyro_raw: tuple[int, int, int]
    accel_raw: tuple[int, int, int]


@fast_frozen
@dataclass(frozen=True)
class WheelTorques:
    """Torques of the four wheels, N·m (front-left, rear-left, front-right, rear-right)."""

    fl_nm: float
    rl_nm: float
    fr_nm: float
    rr_nm: float

    @property
    def left_nm(self) -> float:
        """τ_L of eq. (2): the left side's total."""
        return self.fl_nm + self.rl_nm

    @property
    def right_nm(self) -> float:
        """τ_R of eq. (2): the right side's total."""
        return self.fr_nm + self.rr_nm

    @staticmethod
    def zero() -> WheelTorques:
        return WheelTorques(0.0, 0.0, 0.0, 0.0)


WHEELS = ("fl", "rl", "fr", "rr")
"""The wheels in :class:`WheelTorques`' field order (``<w>_nm``): the names of a trace's torque columns."""
