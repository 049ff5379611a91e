"""Odometry of one robot from its raw telemetry frames (:class:`Estimator`): dead reckoning from the encoders,
the heading from the gyro and the encoders through a heading fusion (:mod:`.heading`), the speed from the
accelerometer and the encoders; the estimate after each frame (:class:`EstimateOut`) and the anomalies seen
(:class:`EstimatorCounters`). Pure: no clocks, time is the MCU's (design and measurements: docs/sensing.md).

- **Odometry**: each frame's increments come from differences of cumulative counts and of MCU times
  (modular arithmetic), so a lost frame only makes the next increment longer: no odometry is lost. Distance
  travelled = r · mean of the four wheel angles; the encoders' yaw increment is the two sides' difference /
  2l, integrated to θ_e. The gyro's trapezoid on the calibrated rate integrates to θ_g; over a gap longer
  than ``max_gyro_gap_s`` or with the gyro saturated that increment is the encoders' divided by 1 + the
  fusion's slip estimate. Position by the midpoint rule with the fused heading.
- **Speed**: v̂ integrates the accelerometer's x (minus its calibrated offset and a tracked residual) and is
  pulled to the encoders' frame speed with time constant ``v_time_constant_s`` (complementary filter: the
  accelerometer removes the lag, the encoders the drift). The residual offset b̂_a (a slope's g·sin, tilt)
  is the filter's integral term, time constant ``accel_bias_tau_s``; without it 1° of slope would bias v̂ by
  g·sin 1°·τ = 17 mm/s.
- **Rejected inputs** (counted, never used; the estimate is held): a frame failing :mod:`.frames`' checks
  (``"nonfinite"``, ``"range"``), a duplicate or backwards MCU time (``"time"``), wheel speeds beyond
  ``max_wheel_speed_radps`` (``"implausible"``). After ``resync_after`` backwards or implausible frames in a
  row (an MCU reset: its clock and counters restart) the references are re-anchored without moving the
  estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from onboard.core.estimator.calibration import CalibrationResult
from onboard.core.estimator.frames import HALF32, UINT32, check_frame
from onboard.core.estimator.heading import heading_fusion
from onboard.core.estimator.params import EstimatorParams
from onboard.core.imu import INT16_MAX, INT16_MIN
from onboard.core.model import Pose, RawSensorFrame, RobotState
from onboard.core.values import fast_frozen

__all__ = ["EstimateOut", "Estimator", "EstimatorCounters"]


@fast_frozen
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


@fast_frozen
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
        tu = p.tuning  # read on every frame: kept as plain attributes
        self._resync_after = tu.resync_after
        self._max_gyro_gap_s = tu.max_gyro_gap_s
        self._v_tau_s = tu.v_time_constant_s
        self._use_accel = tu.use_accel
        self._accel_bias_tau_s = tu.accel_bias_tau_s
        self._telemetry_hz = p.telemetry_hz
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
        self._fusion = heading_fusion(p, calibration)  # the heading fusion params.fusion names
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
        chk = check_frame(frame)
        if isinstance(chk, str):
            return self._reject(chk)
        t, c, g, a = chk
        gz_raw = g[2]
        g_rate = gz_raw * self._g_scale - self._b0
        if self._t_last is None:  # first frame: the reference
            self._t_last, self._c_last, self._g_prev = t, c, g_rate
            self._frames += 1
            self._out = replace(self._out, omega_radps=g_rate, frames=self._frames)
            return self._out
        t_last = self._t_last
        dt_us = (t - t_last) % UINT32
        if dt_us == 0:  # a duplicate
            return self._reject("time")
        c0, c1, c2, c3 = c
        l0, l1, l2, l3 = self._c_last
        # the counts' increments, modulo 2^32 (a wrap of the int32 counter is a small step)
        d0 = ((c0 - l0 + HALF32) % UINT32) - HALF32
        d1 = ((c1 - l1 + HALF32) % UINT32) - HALF32
        d2 = ((c2 - l2 + HALF32) % UINT32) - HALF32
        d3 = ((c3 - l3 + HALF32) % UINT32) - HALF32
        backwards = dt_us >= HALF32 or dt_us > self._max_gap_us
        if backwards or max(abs(d0), abs(d1), abs(d2), abs(d3)) > self._max_counts_per_s * dt_us * 1e-6 + 2.0:
            # A clock that went back (or jumped by more than max_gap_s) or counts that jumped. One bad frame
            # is rejected; resync_after of them in a row are an MCU reset (clock and counters restart; after
            # 35 min of uptime a restarted clock looks like a jump forward): re-anchor there, keep the pose.
            self._bad_run += 1
            if self._bad_run >= self._resync_after:
                self._bad_run = 0
                self._t_last, self._c_last, self._g_prev = t, c, g_rate
                self._count("resyncs")
            return self._reject("time" if backwards else "implausible")
        self._bad_run = 0
        # Accepted: bookkeeping of wraps and gaps.
        cnt = self._cnt
        events = False
        if t < t_last:
            cnt["time_wraps"] += 1
            events = True
        if c0 - l0 != d0 or c1 - l1 != d1 or c2 - l2 != d2 or c3 - l3 != d3:
            cnt["encoder_wraps"] += 1
            events = True
        if dt_us > self._gap_us:
            cnt["gaps"] += 1
            cnt["frames_lost"] += max(0, round(dt_us * 1e-6 * self._telemetry_hz) - 1)
            events = True
        dt = dt_us * 1e-6
        self._t_us += dt_us
        self._t_last, self._c_last = t, c
        d_s = (d0 + d1 + d2 + d3) * self._dist_per_count
        d_th_e = ((d2 + d3) - (d0 + d1)) * self._yaw_per_count
        self._th_e += d_th_e

        # Gyro heading increment (trapezoid), or the encoders' (slip-corrected) over long gaps / saturation.
        fusion = self._fusion
        saturated = gz_raw >= INT16_MAX or gz_raw <= INT16_MIN
        fallback = saturated or dt > self._max_gyro_gap_s
        if fallback:
            cnt["gyro_saturated"] += saturated
            cnt["gyro_gap_fallbacks"] += 1
            events = True
            d_th_g = d_th_e / (1.0 + fusion.slip)
            if saturated:
                g_rate = d_th_g / dt
        else:
            d_th_g = 0.5 * (self._g_prev + g_rate) * dt
        self._g_prev = g_rate
        self._th_g += d_th_g
        if events:
            self._counters = EstimatorCounters(**cnt)

        th_prev = self._th
        self._th, w, beta = fusion.fuse(dt_us, dt, g_rate, d_th_g, d_th_e, self._th_g, self._th_e, fallback)

        # Speed: accelerometer-propagated, pulled to the encoders' frame speed.
        v_enc = d_s / dt
        k = dt / (self._v_tau_s + dt)
        if self._use_accel:
            self._v += (a[0] * self._a_scale - self._ab0 - self._ab) * dt
            self._ab -= k / self._accel_bias_tau_s * (v_enc - self._v)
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
            self._fusion.slip,
            self._counters,
            self._frames,
        )
        return self._out
