"""The heading fusions (onboard.core.estimator.heading): one class per ``sensors.fusion`` name, behind one
protocol, and what each makes of the gyro's and the encoders' headings."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import get_args, get_type_hints

import pytest

from onboard.core.config import RatesConfig, SensorsConfig
from onboard.core.estimator import CalibrationResult, Estimator, EstimatorParams, Fusion
from onboard.core.estimator.heading import (
    FUSIONS,
    ComplementaryHeading,
    EncoderHeading,
    GyroHeading,
    HeadingFusion,
    KalmanHeading,
    heading_fusion,
)
from onboard.core.model import Pose, VehicleParams

PAR = EstimatorParams.from_sections(VehicleParams(), SensorsConfig(), RatesConfig())
CAL = CalibrationResult((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), n_samples=400, duration_s=2.0)
DT_US = 5000  # 200 Hz
DT = DT_US * 1e-6


def fusion(name: str) -> HeadingFusion:
    return heading_fusion(replace(PAR, fusion=name), CAL)  # type: ignore[arg-type]


def test_every_fusion_name_of_the_schema_has_its_class() -> None:
    assert tuple(FUSIONS) == get_args(Fusion) == ("kalman", "complementary", "encoders", "gyro")
    assert get_args(get_type_hints(SensorsConfig)["fusion"]) == get_args(Fusion)
    classes = {"kalman": KalmanHeading, "complementary": ComplementaryHeading}
    classes |= {"encoders": EncoderHeading, "gyro": GyroHeading}
    for name in get_args(Fusion):
        assert type(fusion(name)) is classes[name], name
        assert fusion(name).slip == 0.0  # nothing learnt yet


def test_an_unknown_fusion_is_refused_naming_the_known_ones() -> None:
    bogus = replace(PAR, fusion="madgwick")  # type: ignore[arg-type]
    msg = "sensors.fusion: unknown heading fusion 'madgwick'; known: kalman, complementary, encoders, gyro"
    with pytest.raises(ValueError, match=msg):
        heading_fusion(bogus, CAL)
    with pytest.raises(ValueError, match="unknown heading fusion"):
        Estimator(bogus, Pose(0.0, 0.0, 0.0), CAL)


def test_the_baselines_pass_one_sensor_through() -> None:
    gyro, enc = fusion("gyro"), fusion("encoders")
    for k in range(1, 400):
        th_g, th_e = 0.01 * k, 0.011 * k
        assert gyro.fuse(DT_US, DT, 2.0, 0.01, 0.011, th_g, th_e, False) == (th_g, 2.0, 0.0)
        assert enc.fuse(DT_US, DT, 2.0, 0.01, 0.011, th_g, th_e, False) == (th_e, 0.011 / DT, 0.0)
    assert gyro.slip == enc.slip == 0.0


def _standstill_drift(f: HeadingFusion, beta: float, seconds: float) -> tuple[float, float, float, float]:
    """The robot stands still while the gyro reads a residual bias beta: θ_g drifts, θ_e stays at 0.
    Returns the last (θ̂, ω̂, β̂) and θ_g."""
    th_g = 0.0
    out = (0.0, 0.0, 0.0)
    for _ in range(round(seconds / DT)):
        th_g += beta * DT
        out = f.fuse(DT_US, DT, beta, beta * DT, 0.0, th_g, 0.0, False)
    return (*out, th_g)


@pytest.mark.parametrize("name", ["kalman", "complementary"])
@pytest.mark.parametrize("beta", [2e-5, 5e-4])
def test_a_residual_gyro_bias_is_learnt_at_standstill(name: str, beta: float) -> None:
    th, w, b, th_g = _standstill_drift(fusion(name), beta, 120.0)
    assert b == pytest.approx(beta, rel=0.01)
    assert abs(w) < 0.01 * beta  # the rate is the gyro's minus the bias: the robot stands
    assert abs(th) < 0.2 * th_g  # most of the gyro heading's drift is taken out
    if name == "kalman":
        assert abs(th) < 1e-3 * th_g


def test_the_kalman_filter_updates_once_per_kalman_update_s() -> None:
    """Between updates x stays: θ̂ = θ_g - B̂ - β̂·(time since the update); no update before 1 s."""
    f = fusion("kalman")
    assert PAR.tuning.kalman_update_s == 1.0
    th, w, b, th_g = _standstill_drift(f, 1e-4, 0.9)
    assert (th, w, b) == (th_g, 1e-4, 0.0)
    th, w, b, th_g = _standstill_drift(f, 1e-4, 0.2)
    assert b > 0.0 and math.isclose(w, 1e-4 - b)
