"""The standstill calibration before the start: :class:`Calibrator` averages the gyro (its zero-rate offset
is up to ±20 °/s) and the accelerometer's x, y (level ground) into a :class:`CalibrationResult`.

A robot whose encoders move or whose gyro or accelerometer varies more than the sensor's noise explains is
refused (:class:`CalibrationError`), and so is a record that is too short or a gyro offset beyond the
datasheet's range (the thresholds: :class:`.params.EstimatorTuning` ``calib_*``; docs/sensing.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.core.estimator.frames import HALF32, UINT32, check_frame
from onboard.core.estimator.params import D2R, EstimatorParams
from onboard.core.imu import GRAVITY_MPS2
from onboard.core.model import RawSensorFrame

__all__ = ["CalibrationError", "CalibrationResult", "Calibrator"]


class CalibrationError(ValueError):
    """The standstill calibration is refused: the robot moved, the sensor is noisy, or too few samples."""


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
        chk = check_frame(frame)
        if isinstance(chk, str):
            self.rejected += 1
            return False
        t, c, g, a = chk
        if self._t0 is None:
            self._t0 = t
            self._c_first = c
        else:
            dt = (t - self._t_last) % UINT32
            if dt == 0 or dt >= HALF32:
                self.rejected += 1
                return False
            self._elapsed_us += dt
            span = max(
                abs(((ci - c0 + HALF32) % UINT32) - HALF32) for ci, c0 in zip(c, self._c_first, strict=True)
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
                    f"robot moved during calibration: gyro {axis} std {s / D2R:.4f} °/s "
                    f"> {g_lim / D2R:.4f} °/s"
                )
        off_lim = p.tuning.calib_max_gyro_offset_dps * D2R
        for axis, m in zip("xyz", g_mean, strict=True):
            if abs(m) > off_lim:
                raise CalibrationError(
                    f"gyro {axis} zero-rate offset {m / D2R:.2f} °/s "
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
