"""Odometry of one robot from its telemetry: cumulative encoder counts and the MPU6050 (pure; no clocks).

Inputs are the raw Telemetry fields (firmware_protocol): the MCU's µs clock (uint32, wraps every 71.6 min),
cumulative counts of the four wheels fl, rl, fr, rr (int32, wrapping), raw gyro and accelerometer registers
(int16). Raw -> SI conversions live in onboard.core.imu. Design and measurements: docs/sensing.md.

- **Calibration** (:class:`Calibrator`): at standstill before the start, average the gyro (its zero-rate
  offset is up to ±20 °/s) and the accelerometer's x, y (level ground). A robot whose encoders move or whose
  gyro or accelerometer varies more than the sensor's noise explains is refused (:class:`CalibrationError`).
- **Odometry** (:class:`Estimator`): each frame's increments come from differences of cumulative counts and
  of MCU times (modular arithmetic), so a lost frame only makes the next increment longer: no odometry is
  lost. Distance travelled = r · mean of the four wheel angles; the encoders' yaw increment is the two sides'
  difference / 2l.
- **Heading fusion** (``fusion``; the choice is measured in docs/sensing.md): ``kalman`` (default) is a
  4-state linear Kalman filter on the two headings' errors, x = [B, β, S, s]: B = θ_gyro - θ (the gyro
  heading's accumulated bias error), β = the gyro's residual bias (random walk), S = θ_enc - θ (the encoder
  heading's slip error) and s = the skid-steer slip (S grows by s times the turn). The measurement, every
  ``kalman_update_s``, is z = θ_gyro - θ_enc = B - S; the true heading cancels. Straight driving and
  standstill observe β; turns observe s. Fused heading θ̂ = θ_gyro - B̂, fused yaw rate ω̂ = gyro - β̂.
  ``complementary`` re-estimates β from the drift of z over 1 s windows in which the gyro says the robot
  did not turn (a fixed-gain first-order filter). ``encoders`` and ``gyro`` are the single-sensor baselines.
- **Speed**: v̂ integrates the accelerometer's x (minus its calibrated offset and a tracked residual) and is
  pulled to the encoders' frame speed with time constant ``v_time_constant_s`` (complementary filter: the
  accelerometer removes the lag, the encoders the drift). The residual offset b̂_a (a slope's g·sin, tilt)
  is the filter's integral term, time constant ``accel_bias_tau_s``; without it 1° of slope would bias v̂ by
  g·sin 1°·τ = 17 mm/s.
- **Rejected inputs** (counted, never used; the estimate is held): a non-integer or non-finite value, a value
  outside its register's range, a duplicate or backwards MCU time, wheel speeds beyond
  ``max_wheel_speed_radps``. After ``resync_after`` backwards or implausible frames in a row (an MCU reset:
  its clock and counters restart) the references are re-anchored without moving the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

from onboard.core.config import FleetConfig, RatesConfig, SensorsConfig
from onboard.core.imu import GRAVITY_MPS2, INT16_MAX, INT16_MIN, ImuScale, dlpf_setting
from onboard.core.model import Pose, RawSensorFrame, RobotState, VehicleParams

__all__ = [
    "CalibrationError",
    "CalibrationResult",
    "Calibrator",
    "EstimateOut",
    "Estimator",
    "EstimatorCounters",
    "EstimatorParams",
    "EstimatorTuning",
    "Fusion",
]

Fusion = Literal["kalman", "complementary", "encoders", "gyro"]

_UINT32 = 1 << 32
_HALF32 = 1 << 31
_INT32_MIN = -(1 << 31)
_INT32_MAX = (1 << 31) - 1
_D2R = math.pi / 180.0


class CalibrationError(ValueError):
    """The standstill calibration is refused: the robot moved, the sensor is noisy, or too few samples."""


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
            gyro_noise_radps_per_sqrt_hz=s.gyro_noise_dps_per_sqrt_hz * _D2R,
            accel_noise_mps2_per_sqrt_hz=s.accel_noise_ug_per_sqrt_hz * 1e-6 * GRAVITY_MPS2,
            gyro_bias_walk_radps_per_sqrt_s=s.gyro_bias_walk_dps_per_sqrt_s * _D2R,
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


# ---------------------------------------------------------------------------------------------- inputs


def _as_ints(values: tuple[object, ...], lo: int, hi: int) -> tuple[int, ...] | str:
    """The values as ints within [lo, hi], or the rejection reason ("nonfinite" or "range")."""
    out = []
    for v in values:
        if type(v) is not int:
            if isinstance(v, float):
                if not math.isfinite(v):
                    return "nonfinite"
                if not v.is_integer():
                    return "range"
                v = int(v)
            elif isinstance(v, int) and not isinstance(v, bool):
                v = int(v)
            else:
                return "range"
        if v < lo or v > hi:
            return "range"
        out.append(v)
    return tuple(out)


def _check_frame(f: RawSensorFrame) -> tuple[int, tuple[int, ...], tuple[int, ...], tuple[int, ...]] | str:
    """The frame's fields range-checked (a frame from the wire always fits; one built by hand may not)."""
    mcu_time_us, encoder_counts, gyro_raw, accel_raw = (
        f.mcu_time_us,
        f.encoder_counts,
        f.gyro_raw,
        f.accel_raw,
    )
    if len(encoder_counts) != 4 or len(gyro_raw) != 3 or len(accel_raw) != 3:
        return "range"
    t = _as_ints((mcu_time_us,), 0, _UINT32 - 1)
    if isinstance(t, str):
        return t
    c = _as_ints(encoder_counts, _INT32_MIN, _INT32_MAX)
    if isinstance(c, str):
        return c
    g = _as_ints(gyro_raw, INT16_MIN, INT16_MAX)
    if isinstance(g, str):
        return g
    a = _as_ints(accel_raw, INT16_MIN, INT16_MAX)
    if isinstance(a, str):
        return a
    return (t[0], c, g, a)


# ---------------------------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class CalibrationResult:
    """Standstill averages: gyro bias (rad/s, x y z), accelerometer offsets (m/s², x y z; level ground)."""

    gyro_bias_radps: tuple[float, float, float]
    accel_bias_mps2: tuple[float, float, float]
    gyro_std_radps: tuple[float, float, float]
    n_samples: int
    duration_s: float


class Calibrator:
    """Accumulates standstill frames; :meth:`result` gives the biases or raises :class:`CalibrationError`."""

    def __init__(self, params: EstimatorParams) -> None:
        self.params = params
        self.rejected = 0
        self._n = 0
        self._t0: int | None = None
        self._t_last = 0
        self._elapsed_us = 0
        self._c_first: tuple[int, ...] = ()
        self._c_span = 0
        self._sum = [0.0] * 6
        self._sum2 = [0.0] * 6

    @property
    def n_samples(self) -> int:
        return self._n

    @property
    def duration_s(self) -> float:
        return self._elapsed_us * 1e-6

    def add(self, frame: RawSensorFrame) -> bool:
        """Add one frame; False (and counted in ``rejected``) if the frame itself is invalid."""
        chk = _check_frame(frame)
        if isinstance(chk, str):
            self.rejected += 1
            return False
        t, c, g, a = chk
        if self._t0 is None:
            self._t0 = t
            self._c_first = c
        else:
            dt = (t - self._t_last) % _UINT32
            if dt == 0 or dt >= _HALF32:
                self.rejected += 1
                return False
            self._elapsed_us += dt
            span = max(
                abs(((ci - c0 + _HALF32) % _UINT32) - _HALF32)
                for ci, c0 in zip(c, self._c_first, strict=True)
            )
            self._c_span = max(self._c_span, span)
        self._t_last = t
        self._n += 1
        for i, raw in enumerate(g + a):
            x = float(raw)
            self._sum[i] += x
            self._sum2[i] += x * x
        return True

    def result(self) -> CalibrationResult:
        p = self.params
        if self._n < 20 or self.duration_s < p.tuning.calib_min_s:
            raise CalibrationError(
                f"calibration needs >= 20 frames over >= {p.tuning.calib_min_s:g} s at standstill, "
                f"got {self._n} over {self.duration_s:.3f} s"
            )
        if self._c_span > p.tuning.calib_max_count_change:
            raise CalibrationError(
                f"robot moved during calibration: encoder counts changed by {self._c_span} "
                f"(> {p.tuning.calib_max_count_change})"
            )
        n = self._n
        mean = [s / n for s in self._sum]
        std = [math.sqrt(max(0.0, s2 / n - m * m)) for s2, m in zip(self._sum2, mean, strict=True)]
        sc = p.scale
        g_mean = [sc.gyro_from_raw(m) for m in mean[:3]]  # type: ignore[arg-type]
        g_std = [sc.gyro_from_raw(s) for s in std[:3]]  # type: ignore[arg-type]
        a_mean = [sc.accel_from_raw(m) for m in mean[3:]]  # type: ignore[arg-type]
        a_std = [sc.accel_from_raw(s) for s in std[3:]]  # type: ignore[arg-type]
        g_lim = p.tuning.calib_gyro_std_factor * p.gyro_output_std_radps + 2.0 * sc.gyro_radps_per_lsb
        for axis, s in zip("xyz", g_std, strict=True):
            if s > g_lim:
                raise CalibrationError(
                    f"robot moved during calibration: gyro {axis} std {s / _D2R:.4f} °/s "
                    f"> {g_lim / _D2R:.4f} °/s"
                )
        off_lim = p.tuning.calib_max_gyro_offset_dps * _D2R
        for axis, m in zip("xyz", g_mean, strict=True):
            if abs(m) > off_lim:
                raise CalibrationError(
                    f"gyro {axis} zero-rate offset {m / _D2R:.2f} °/s "
                    f"beyond ±{p.tuning.calib_max_gyro_offset_dps:g} °/s"
                )
        a_nd = p.accel_noise_mps2_per_sqrt_hz
        a_lim = (
            p.tuning.calib_gyro_std_factor * a_nd * math.sqrt(260.0 * math.pi / 2.0)
            + 2.0 * sc.accel_mps2_per_lsb
        )
        for axis, s in zip("xyz", a_std, strict=True):
            if s > a_lim:
                raise CalibrationError(
                    f"robot moved during calibration: accelerometer {axis} std {s:.4f} m/s² "
                    f"> {a_lim:.4f} m/s²"
                )
        g_norm = math.sqrt(sum(m * m for m in a_mean))
        if not 0.8 * GRAVITY_MPS2 < g_norm < 1.2 * GRAVITY_MPS2:
            raise CalibrationError(f"accelerometer reads {g_norm:.2f} m/s² at rest (expected about 1 g)")
        return CalibrationResult(
            gyro_bias_radps=(g_mean[0], g_mean[1], g_mean[2]),
            accel_bias_mps2=(a_mean[0], a_mean[1], a_mean[2] - GRAVITY_MPS2),
            gyro_std_radps=(g_std[0], g_std[1], g_std[2]),
            n_samples=n,
            duration_s=self.duration_s,
        )


# ---------------------------------------------------------------------------------------------- estimator


@dataclass(frozen=True)
class EstimatorCounters:
    """Anomalies seen so far. rejected_*: frames not used, by cause. gaps: accepted frames that came later
    than 1.5 telemetry periods; frames_lost: the frames those gaps imply. time_wraps, encoder_wraps:
    wrap-arounds handled. gyro_saturated: frames whose yaw rate was at full scale; gyro_gap_fallbacks:
    increments taken from the encoders because the gap was too long or the gyro saturated. resyncs: counters
    re-anchored."""

    rejected_nonfinite: int = 0
    rejected_range: int = 0
    rejected_time: int = 0
    rejected_implausible: int = 0
    gaps: int = 0
    frames_lost: int = 0
    time_wraps: int = 0
    encoder_wraps: int = 0
    gyro_saturated: int = 0
    gyro_gap_fallbacks: int = 0
    resyncs: int = 0

    @property
    def rejected(self) -> int:
        return self.rejected_nonfinite + self.rejected_range + self.rejected_time + self.rejected_implausible


@dataclass(frozen=True)
class EstimateOut:
    """The estimate after one frame. x_m, y_m: head point p; yaw_rad, v_mps, omega_radps as in RobotState.

    pose: the centroid pose. t_s: MCU time since the first frame (unwrapped). accepted: whether this frame was
    used; reject_reason: why not ("nonfinite", "range", "time", "implausible"). gyro_bias_radps: calibrated
    plus tracked yaw-rate bias; slip: the estimated skid-steer slip s (the encoders' differential turns 1 + s
    times the true turn; kalman only).
    """

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    pose: Pose
    accepted: bool
    reject_reason: str
    gyro_bias_radps: float
    slip: float
    counters: EstimatorCounters
    frames: int

    @property
    def state(self) -> RobotState:
        """Head-point RobotState (formation frame = own heading and yaw rate; the controller sets its own)."""
        return RobotState(
            self.x_m, self.y_m, self.yaw_rad, self.v_mps, self.omega_radps, self.yaw_rad, self.omega_radps
        )


class Estimator:
    """Dead reckoning with gyro/encoder fusion for one robot. Feed every telemetry frame to :meth:`update`."""

    def __init__(
        self,
        params: EstimatorParams,
        initial_pose: Pose,
        calibration: CalibrationResult,
        initial_v_mps: float = 0.0,
    ) -> None:
        self.params = params
        self.calibration = calibration
        p = params
        sc = p.scale
        self._g_scale = sc.gyro_radps_per_lsb
        self._a_scale = sc.accel_mps2_per_lsb
        self._b0 = calibration.gyro_bias_radps[2]
        self._ab0 = calibration.accel_bias_mps2[0]
        self._ab = 0.0  # tracked residual accelerometer x offset
        self._rad_per_count = 2.0 * math.pi / p.counts_per_rev
        self._dist_per_count = p.wheel_radius_m * self._rad_per_count / 4.0  # mean of 4 wheels
        # yaw = r ((fr + rr) - (fl + rl)) / (4 l)
        self._yaw_per_count = p.wheel_radius_m * self._rad_per_count / (4.0 * p.half_track_m)
        self._max_counts_per_s = p.tuning.max_wheel_speed_radps / self._rad_per_count
        self._gap_us = 1.5e6 / p.telemetry_hz
        self._max_gap_us = p.tuning.max_gap_s * 1e6
        self._h = p.head_offset_m
        # State.
        self._x = initial_pose.x_m
        self._y = initial_pose.y_m
        self._th = initial_pose.yaw_rad  # fused heading
        self._th_g = initial_pose.yaw_rad  # gyro heading (calibrated bias only)
        self._th_e = initial_pose.yaw_rad  # encoder heading (geometric track)
        self._v = initial_v_mps
        self._g_prev = 0.0
        self._t_us = 0  # unwrapped MCU time since the first frame
        self._t_last: int | None = None
        self._c_last: tuple[int, ...] = ()
        self._bad_run = 0
        self._frames = 0
        self._cnt: dict[str, int] = dict.fromkeys(EstimatorCounters.__dataclass_fields__, 0)
        self._counters = EstimatorCounters()
        # Kalman filter x = [B, β, S, s], P symmetric (10 entries).
        nd = p.gyro_noise_radps_per_sqrt_hz
        t_cal = max(calibration.duration_s, 1e-3)
        lsb = self._g_scale
        self._kx = [0.0, 0.0, 0.0, 0.0]
        self._P = {
            "BB": 0.0, "Bb": 0.0, "BS": 0.0, "Bs": 0.0,
            "bb": nd * nd / (2.0 * t_cal) + lsb * lsb / (12.0 * max(calibration.n_samples, 1)),
            "bS": 0.0, "bs": 0.0, "SS": 0.0, "Ss": 0.0, "ss": p.tuning.slip_prior ** 2,
        }  # fmt: skip
        self._q_arw = nd * nd / 2.0  # heading variance per second from white rate noise
        self._q_walk = p.gyro_bias_walk_radps_per_sqrt_s**2
        # θ_e's quantisation: within ±1 count of one side over 2l (each side is the mean of two floors).
        q_th = p.wheel_radius_m * self._rad_per_count / (2.0 * p.half_track_m)
        self._r_quant = q_th * q_th / 3.0
        self._k_dt = self._k_u = self._k_au = self._k_qB = 0.0  # accumulated since the last update
        # Complementary filter state.
        self._cb = 0.0  # β̂
        self._cB = 0.0  # ∫β̂ dt
        self._cw_t = 0
        self._cw_z0 = 0.0
        self._cw_maxg = 0.0
        self._out = EstimateOut(
            0.0,
            *self._head(),
            initial_pose.yaw_rad,
            initial_v_mps,
            0.0,
            initial_pose,
            True,
            "",
            self._b0,
            0.0,
            self._counters,
            0,
        )

    # ------------------------------------------------------------------ accessors

    @property
    def counters(self) -> EstimatorCounters:
        return self._counters

    @property
    def last(self) -> EstimateOut:
        return self._out

    def _head(self) -> tuple[float, float]:
        return (self._x + self._h * math.cos(self._th), self._y + self._h * math.sin(self._th))

    def _count(self, name: str, n: int = 1) -> None:
        self._cnt[name] += n
        self._counters = EstimatorCounters(**self._cnt)

    def _reject(self, reason: str) -> EstimateOut:
        self._count("rejected_" + reason)
        self._frames += 1
        self._out = replace(
            self._out, accepted=False, reject_reason=reason, counters=self._counters, frames=self._frames
        )
        return self._out

    # ------------------------------------------------------------------ the update

    def update(self, frame: RawSensorFrame) -> EstimateOut:
        """Use one telemetry frame (raw fields as received); returns the new estimate (or the held one)."""
        chk = _check_frame(frame)
        if isinstance(chk, str):
            return self._reject(chk)
        t, c, g, a = chk
        p = self.params
        gz_raw = g[2]
        g_rate = gz_raw * self._g_scale - self._b0
        if self._t_last is None:  # first frame: the reference
            self._t_last, self._c_last, self._g_prev = t, c, g_rate
            self._frames += 1
            self._out = replace(self._out, omega_radps=g_rate, frames=self._frames)
            return self._out
        dt_us = (t - self._t_last) % _UINT32
        if dt_us == 0:  # a duplicate
            return self._reject("time")
        dc = [((ci - cl + _HALF32) % _UINT32) - _HALF32 for ci, cl in zip(c, self._c_last, strict=True)]
        backwards = dt_us >= _HALF32 or dt_us > self._max_gap_us
        if backwards or max(abs(d) for d in dc) > self._max_counts_per_s * dt_us * 1e-6 + 2.0:
            # A clock that went back (or jumped by more than max_gap_s) or counts that jumped. One bad frame
            # is rejected; resync_after of them in a row are an MCU reset (clock and counters restart; after
            # 35 min of uptime a restarted clock looks like a jump forward): re-anchor there, keep the pose.
            self._bad_run += 1
            if self._bad_run >= p.tuning.resync_after:
                self._bad_run = 0
                self._t_last, self._c_last, self._g_prev = t, c, g_rate
                self._count("resyncs")
            return self._reject("time" if backwards else "implausible")
        self._bad_run = 0
        # Accepted: bookkeeping of wraps and gaps.
        cnt = self._cnt
        events = False
        if t < self._t_last:
            cnt["time_wraps"] += 1
            events = True
        if any(ci - cl != d for ci, cl, d in zip(c, self._c_last, dc, strict=True)):
            cnt["encoder_wraps"] += 1
            events = True
        if dt_us > self._gap_us:
            cnt["gaps"] += 1
            cnt["frames_lost"] += max(0, round(dt_us * 1e-6 * p.telemetry_hz) - 1)
            events = True
        dt = dt_us * 1e-6
        self._t_us += dt_us
        self._t_last, self._c_last = t, c
        d_s = (dc[0] + dc[1] + dc[2] + dc[3]) * self._dist_per_count
        d_th_e = ((dc[2] + dc[3]) - (dc[0] + dc[1])) * self._yaw_per_count
        self._th_e += d_th_e

        # Gyro heading increment (trapezoid), or the encoders' (slip-corrected) over long gaps / saturation.
        saturated = gz_raw >= INT16_MAX or gz_raw <= INT16_MIN
        fallback = saturated or dt > p.tuning.max_gyro_gap_s
        if fallback:
            cnt["gyro_saturated"] += saturated
            cnt["gyro_gap_fallbacks"] += 1
            events = True
            d_th_g = d_th_e / (1.0 + self._kx[3])
            if saturated:
                g_rate = d_th_g / dt
        else:
            d_th_g = 0.5 * (self._g_prev + g_rate) * dt
        self._g_prev = g_rate
        self._th_g += d_th_g
        if events:
            self._counters = EstimatorCounters(**cnt)

        th_prev = self._th
        fusion = p.fusion
        if fusion == "kalman":
            self._kalman(dt, d_th_g, abs(g_rate), fallback)
            beta = self._kx[1]
            self._th = self._th_g - (self._kx[0] + beta * self._k_dt)
            w = g_rate - beta
        elif fusion == "complementary":
            self._complementary(dt_us, g_rate)
            self._th = self._th_g - self._cB
            w = g_rate - self._cb
            beta = self._cb
        elif fusion == "gyro":
            self._th = self._th_g
            w, beta = g_rate, 0.0
        else:  # encoders
            self._th = self._th_e
            w, beta = d_th_e / dt, 0.0

        # Speed: accelerometer-propagated, pulled to the encoders' frame speed.
        v_enc = d_s / dt
        k = dt / (p.tuning.v_time_constant_s + dt)
        if p.tuning.use_accel:
            self._v += (a[0] * self._a_scale - self._ab0 - self._ab) * dt
            self._ab -= k / p.tuning.accel_bias_tau_s * (v_enc - self._v)
        self._v += k * (v_enc - self._v)

        th_mid = 0.5 * (th_prev + self._th)
        self._x += d_s * math.cos(th_mid)
        self._y += d_s * math.sin(th_mid)
        self._frames += 1
        th = self._th
        self._out = EstimateOut(
            self._t_us * 1e-6,
            self._x + self._h * math.cos(th),
            self._y + self._h * math.sin(th),
            th,
            self._v,
            w,
            Pose(self._x, self._y, th),
            True,
            "",
            self._b0 + beta,
            self._kx[3],
            self._counters,
            self._frames,
        )
        return self._out

    # ------------------------------------------------------------------ fusion filters

    def _kalman(self, dt: float, u: float, abs_w: float, fallback: bool) -> None:
        """Accumulate one frame (dt, the gyro's yaw increment u); every ``kalman_update_s`` predict
        x = [B, β, S, s] over the accumulated interval and update with z = θ_g - θ_e.

        S grows by s times the turn, the turn being the gyro's increment where the gyro says the robot turns
        (|ω| ≥ turn_gate_radps) and 0 elsewhere. Three traps met on the way (docs/sensing.md): the gyro's
        increment everywhere contains the bias drift itself, and s = -1 then explains any drift (on a 470 s
        simulation the filter did worse than the gyro alone); the encoders' increment carries their
        quantisation, a slow sawtooth of ±1 count (1.6 mrad of yaw here) that correlates with z and biased s;
        and a per-frame update takes that sawtooth for a yaw rate. Hence the gate and the decimated update.
        """
        p = self.params
        self._k_dt += dt
        if abs_w >= p.tuning.turn_gate_radps:
            self._k_u += u
            self._k_au += abs(u)
        if fallback:  # the increment came from the encoders: the gyro heading inherits their slip uncertainty
            self._k_qB += (p.tuning.slip_prior * u) ** 2
        if self._k_dt < p.tuning.kalman_update_s:
            return
        dt, u, au = self._k_dt, self._k_u, self._k_au
        P = self._P
        x = self._kx
        bb, Bb, Bs, bS, bs = P["bb"], P["Bb"], P["Bs"], P["bS"], P["bs"]
        Ss, ss = P["Ss"], P["ss"]
        # P' = F P Fᵀ + Q with F = [[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, u], [0, 0, 0, 1]] (frames compose
        # additively in dt and u; their Q add up).
        P["BB"] = P["BB"] + 2.0 * dt * Bb + dt * dt * bb + self._q_arw * dt + self._k_qB
        P["BS"] = P["BS"] + u * Bs + dt * (bS + u * bs)
        P["Bb"] = Bb + dt * bb
        P["Bs"] = Bs + dt * bs
        P["bS"] = bS + u * bs
        P["bb"] = bb + self._q_walk * dt
        P["SS"] = P["SS"] + 2.0 * u * Ss + u * u * ss + (p.tuning.slip_random * au) ** 2
        P["Ss"] = Ss + u * ss
        P["ss"] = ss + p.tuning.slip_change**2 * au
        x[0] += dt * x[1]
        x[2] += u * x[3]
        self._k_dt = self._k_u = self._k_au = self._k_qB = 0.0
        if au > p.tuning.update_gate_radps * dt:
            # Turning: z = B - S cannot tell the bias from the slip, and in a long turn the filter walked
            # off along that direction (1.3 rad in 470 s with a 10x bias walk, against 0.15-0.42 for the
            # gyro alone). Predict only; the turn's z is used when the robot drives straight again.
            return
        # Update with H = [1, 0, -1, 0].
        lag = abs_w * p.gyro_delay_s
        r = self._r_quant + lag * lag
        hB = P["BB"] - P["BS"]
        hb = P["Bb"] - P["bS"]
        hS = P["BS"] - P["SS"]
        hs = P["Bs"] - P["Ss"]
        s_inn = hB - hS + r
        y = (self._th_g - self._th_e) - (x[0] - x[2])
        kB, kb, kS, ks = hB / s_inn, hb / s_inn, hS / s_inn, hs / s_inn
        x[0] += kB * y
        x[1] += kb * y
        x[2] += kS * y
        x[3] += ks * y
        P["BB"] -= kB * hB
        P["Bb"] -= kB * hb
        P["BS"] -= kB * hS
        P["Bs"] -= kB * hs
        P["bb"] -= kb * hb
        P["bS"] -= kb * hS
        P["bs"] -= kb * hs
        P["SS"] -= kS * hS
        P["Ss"] -= kS * hs
        P["ss"] -= ks * hs
        # Projection onto the physical range: a skid-steer's encoders over-count turns (s >= 0, a little
        # below for a track slightly wider than nominal). Without it, in an endless turn s and β drift
        # together along the direction the turn cannot observe.
        if not p.tuning.slip_min <= x[3] <= p.tuning.slip_max:
            x[3] = min(max(x[3], p.tuning.slip_min), p.tuning.slip_max)

    def _complementary(self, dt_us: int, g_rate: float) -> None:
        """β̂ from the drift of θ_g - θ_e over windows without turning; ∫β̂ corrects the gyro heading."""
        p = self.params
        self._cB += self._cb * dt_us * 1e-6
        self._cw_t += dt_us
        self._cw_maxg = max(self._cw_maxg, abs(g_rate - self._cb))
        if self._cw_t >= p.tuning.complementary_window_s * 1e6:
            z = self._th_g - self._th_e
            w_s = self._cw_t * 1e-6
            if self._cw_maxg < p.tuning.complementary_gate_radps:
                beta_meas = (z - self._cw_z0) / w_s
                self._cb += min(1.0, w_s / p.tuning.complementary_tau_s) * (beta_meas - self._cb)
            self._cw_t = 0
            self._cw_z0 = z
            self._cw_maxg = 0.0
