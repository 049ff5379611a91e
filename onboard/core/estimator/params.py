"""What the estimator knows and its own design constants: :class:`EstimatorParams`, derived once from the
validated fleet file (nominal geometry, sensor scales and noise, telemetry rate, the heading fusion's name),
and :class:`EstimatorTuning` (filter time constants, gates, calibration thresholds; not in the fleet file).

The fleet file's ``sensors`` schema (:class:`onboard.core.config.SensorsConfig`) has the defaults and the
ranges; nothing here has a default of its own or validates again (tests/test_config.py checks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from onboard.core.config import FleetConfig, Fusion, RatesConfig, SensorsConfig
from onboard.core.imu import GRAVITY_MPS2, ImuScale, dlpf_setting
from onboard.core.model import VehicleParams

__all__ = ["D2R", "EstimatorParams", "EstimatorTuning", "Fusion"]  # Fusion: the schema's, re-exported

D2R = math.pi / 180.0
"""Radians per degree (the fleet file gives rates in °/s)."""


@dataclass(frozen=True)
class EstimatorTuning:
    """The estimator's own design constants: not in the fleet file, and this class is the one place of their
    values (the measurements behind them: docs/sensing.md).

    use_accel: v̂ integrates the accelerometer (else the encoders' speed alone); v_time_constant_s: v̂'s
    pull to the encoders' speed; accel_bias_tau_s: the residual accelerometer offset's time constant.
    max_wheel_speed_radps: wheel speeds beyond it are implausible (rejected). max_gyro_gap_s: over a longer
    telemetry gap the heading increment comes from the encoders (slip-corrected), not the gyro's trapezoid.
    max_gap_s: a longer gap is not bridged (the daemon has stopped the robot long before): treated like a
    backwards clock, i.e. re-anchored after resync_after frames.
    slip_prior: prior standard deviation of the slip s; slip_random: random slip per radian turned;
    slip_change: how fast s may change (per √rad turned); turn_gate_radps: below this yaw rate the robot
    counts as not turning (no slip). kalman_update_s: the filter's update interval; update_gate_radps: no
    update in an interval that turned faster (predict only). slip_min, slip_max: the slip's projection
    range. complementary_*: the ``complementary`` fusion's window, time constant and no-turn gate.
    calib_*: calibration refusal thresholds.
    """

    use_accel: bool = True
    v_time_constant_s: float = 0.1
    accel_bias_tau_s: float = 2.0
    max_wheel_speed_radps: float = 60.0
    max_gyro_gap_s: float = 1.0
    max_gap_s: float = 5.0
    kalman_update_s: float = 1.0
    resync_after: int = 3
    slip_prior: float = 0.3
    slip_random: float = 0.01
    slip_change: float = 0.002
    turn_gate_radps: float = 0.001
    slip_min: float = -0.05
    slip_max: float = 1.0
    update_gate_radps: float = 0.005
    complementary_window_s: float = 1.0
    complementary_tau_s: float = 20.0
    complementary_gate_radps: float = 0.01
    calib_min_s: float = 0.5
    calib_max_count_change: int = 2
    calib_gyro_std_factor: float = 5.0
    calib_max_gyro_offset_dps: float = 25.0


@dataclass(frozen=True)
class EstimatorParams:
    """What the estimator knows: nominal geometry, sensor scales and noise, fusion settings, its tuning.

    Build with :meth:`from_config` (or :meth:`from_sections`): every field is the fleet file's, in SI units,
    or derived from it (gyro_bandwidth_hz, gyro_delay_s: of ``sensors.dlpf``; scale: of the full scales);
    :class:`onboard.core.config.SensorsConfig` has the defaults and the ranges, and there is no default here.
    tuning: the estimator's own constants (:class:`EstimatorTuning`).
    """

    wheel_radius_m: float
    half_track_m: float
    head_offset_m: float
    counts_per_rev: int
    gyro_full_scale_dps: int
    accel_full_scale_g: int
    gyro_noise_radps_per_sqrt_hz: float
    accel_noise_mps2_per_sqrt_hz: float
    gyro_bias_walk_radps_per_sqrt_s: float
    gyro_bandwidth_hz: float
    gyro_delay_s: float
    telemetry_hz: float
    fusion: Fusion
    calibration_s: float
    tuning: EstimatorTuning
    scale: ImuScale = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", ImuScale(self.gyro_full_scale_dps, self.accel_full_scale_g))

    @staticmethod
    def from_config(cfg: FleetConfig) -> EstimatorParams:
        """Nominal vehicle (never the plant's true parameters), sensors, telemetry rate, as
        :func:`onboard.core.config.parse_fleet` validated them (not checked again here)."""
        return EstimatorParams.from_sections(cfg.vehicle, cfg.sensors, cfg.rates)

    @staticmethod
    def from_sections(
        vehicle: VehicleParams,
        sensors: SensorsConfig,
        rates: RatesConfig,
        tuning: EstimatorTuning | None = None,
    ) -> EstimatorParams:
        """From the fleet file's sections (validated), for callers without a whole fleet (tests, benches);
        tuning: :class:`EstimatorTuning` ``()`` unless given."""
        s = sensors
        dl = dlpf_setting(s.dlpf)
        return EstimatorParams(
            wheel_radius_m=vehicle.wheel_radius_m,
            half_track_m=vehicle.half_track_m,
            head_offset_m=vehicle.head_offset_m,
            counts_per_rev=s.encoder_counts_per_rev,
            gyro_full_scale_dps=s.gyro_full_scale_dps,
            accel_full_scale_g=s.accel_full_scale_g,
            gyro_noise_radps_per_sqrt_hz=s.gyro_noise_dps_per_sqrt_hz * D2R,
            accel_noise_mps2_per_sqrt_hz=s.accel_noise_ug_per_sqrt_hz * 1e-6 * GRAVITY_MPS2,
            gyro_bias_walk_radps_per_sqrt_s=s.gyro_bias_walk_dps_per_sqrt_s * D2R,
            gyro_bandwidth_hz=dl.gyro_bandwidth_hz,
            gyro_delay_s=dl.gyro_delay_s,
            telemetry_hz=rates.telemetry_hz,
            fusion=s.fusion,
            calibration_s=s.calibration_s,
            tuning=EstimatorTuning() if tuning is None else tuning,
        )

    @property
    def gyro_output_std_radps(self) -> float:
        """Expected σ of one gyro reading at rest: noise through the DLPF plus quantisation."""
        nd = self.gyro_noise_radps_per_sqrt_hz
        lsb = self.scale.gyro_radps_per_lsb
        return math.sqrt(nd * nd * self.gyro_bandwidth_hz * math.pi / 2.0 + lsb * lsb / 12.0)
