"""Odometry of one robot from its telemetry: cumulative encoder counts and the MPU6050 (pure; no clocks).

Inputs are the raw Telemetry fields (firmware_protocol) of :class:`onboard.core.model.RawSensorFrame`; raw ->
SI conversions live in :mod:`onboard.core.imu`. Design and measurements: docs/sensing.md. One module per
concept:

- :mod:`.params`: what the estimator knows (:class:`EstimatorParams`, derived once from the validated fleet
  file, no defaults of its own) and its own constants (:class:`EstimatorTuning`); the fusions' names
  (:data:`Fusion`).
- :mod:`.frames`: the raw frame's range checks (a non-integer, non-finite or out-of-range field is rejected).
- :mod:`.calibration`: at standstill before the start, the gyro's zero-rate offset and the accelerometer's
  x, y (:class:`Calibrator`, :class:`CalibrationResult`); a robot that moves, a noisy sensor or a short
  record is refused (:class:`CalibrationError`).
- :mod:`.heading`: the heading fusions behind one protocol (``HeadingFusion``), by name: ``kalman`` (default;
  a 4-state Kalman filter on the gyro's and the encoders' heading errors), ``complementary``, and the
  single-sensor baselines ``encoders`` and ``gyro``.
- :mod:`.odometry`: :class:`Estimator` (increments from modular differences of counts and MCU times, so a
  lost frame loses no odometry; the speed from the accelerometer pulled to the encoders'; rejected frames
  counted and the estimate held; re-anchoring after an MCU reset), its output :class:`EstimateOut` and its
  :class:`EstimatorCounters`.
"""

from onboard.core.estimator.calibration import CalibrationError, CalibrationResult, Calibrator
from onboard.core.estimator.odometry import EstimateOut, Estimator, EstimatorCounters
from onboard.core.estimator.params import EstimatorParams, EstimatorTuning, Fusion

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
