"""Sensor models of the virtual plant: statistics match the configuration (docs/sensing.md)."""

from __future__ import annotations

import itertools
import math
import statistics
from dataclasses import replace

import pytest

from hil_mock.plant import Plant, PlantState
from hil_mock.sensors import SensorSuite, kinematic_states
from onboard.core.config import SensorsConfig
from onboard.core.imu import ACCEL_LSB_PER_G, DLPF, GRAVITY_MPS2, GYRO_LSB_PER_DPS, ImuScale
from onboard.core.model import Pose, VehicleParams, WheelTorques

VEH = VehicleParams()
QUIET = SensorsConfig(
    gyro_noise_dps_per_sqrt_hz=0.0,
    accel_noise_ug_per_sqrt_hz=0.0,
    gyro_bias_dps=(0.0, 0.0, 0.0),
    accel_bias_mg=(0.0, 0.0, 0.0),
    gyro_bias_walk_dps_per_sqrt_s=0.0,
)


def state(
    t: float = 0.0,
    yaw: float = 0.0,
    w: float = 0.0,
    wheels: tuple[float, ...] = (0.0,) * 4,
    a_long: float = 0.0,
    a_lat: float = 0.0,
) -> PlantState:
    return PlantState(
        t,
        0.0,
        0.0,
        yaw,
        0.0,
        w,
        (wheels[0], wheels[1], wheels[2], wheels[3]),
        a_long,
        a_lat,
        0.0,
        WheelTorques.zero(),
        (0.0, 0.0),
    )


def stationary(cfg: SensorsConfig, seconds: float, rate_hz: float = 200.0, seed: int = 1):
    suite = SensorSuite(cfg, VEH, seed)
    st = state()
    return suite, [suite.sample(k / rate_hz, st) for k in range(round(seconds * rate_hz) + 1)]


def window_means(xs: list[float], n: int) -> list[float]:
    return [statistics.fmean(xs[i : i + n]) for i in range(0, len(xs) - n + 1, n)]


def test_gyro_noise_density_and_bias_match_config() -> None:
    """Averages over τ of white noise with one-sided density ND have σ = ND/√(2τ); the mean is the bias."""
    cfg = replace(SensorsConfig(), gyro_bias_walk_dps_per_sqrt_s=0.0, gyro_noise_dps_per_sqrt_hz=0.01)
    _, samples = stationary(cfg, 300.0)
    lsb = GYRO_LSB_PER_DPS[cfg.gyro_full_scale_dps]
    tau = 0.5
    for axis in range(3):
        dps = [s.gyro_raw[axis] / lsb for s in samples]
        means = window_means(dps, round(tau * 200))
        sd = statistics.stdev(means)
        expected = cfg.gyro_noise_dps_per_sqrt_hz / math.sqrt(2 * tau)
        assert sd == pytest.approx(expected, rel=0.15), (axis, sd, expected)
        # Mean = configured bias, within 4 standard errors of the mean over the record.
        se = cfg.gyro_noise_dps_per_sqrt_hz / math.sqrt(2 * 300.0)
        assert abs(statistics.fmean(dps) - cfg.gyro_bias_dps[axis]) < 4 * se + 0.5 / lsb


def test_accel_noise_density_bias_and_gravity() -> None:
    cfg = SensorsConfig()
    _, samples = stationary(cfg, 300.0, seed=3)
    lsb = ACCEL_LSB_PER_G[cfg.accel_full_scale_g]
    tau = 0.5
    nd_g = cfg.accel_noise_ug_per_sqrt_hz * 1e-6
    for axis in range(3):
        g = [s.accel_raw[axis] / lsb for s in samples]
        sd = statistics.stdev(window_means(g, round(tau * 200)))
        assert sd == pytest.approx(nd_g / math.sqrt(2 * tau), rel=0.15)
        expected_mean = cfg.accel_bias_mg[axis] * 1e-3 + (1.0 if axis == 2 else 0.0)
        assert abs(statistics.fmean(g) - expected_mean) < 4 * nd_g / math.sqrt(600.0) + 0.5 / lsb


def test_raw_noise_rms_matches_dlpf_bandwidth() -> None:
    """One reading's σ: ND·√(π/2·f_c) for the first-order DLPF model at bandwidth f_c (plus quantisation)."""
    for dlpf in (2, 3, 4):  # (5 and 6: the model's bandwidth follows the delay, see sensors.py)
        cfg = replace(SensorsConfig(), dlpf=dlpf, gyro_bias_walk_dps_per_sqrt_s=0.0)
        _, samples = stationary(cfg, 60.0, seed=dlpf)
        lsb = GYRO_LSB_PER_DPS[cfg.gyro_full_scale_dps]
        sd = statistics.stdev(s.gyro_raw[2] / lsb for s in samples)
        f_c = DLPF[dlpf].gyro_bandwidth_hz
        ts = 1.0 / cfg.sample_hz  # the discrete first-order filter's exact noise gain
        a = 1.0 - math.exp(-2 * math.pi * f_c * ts)
        expected = math.sqrt(
            (cfg.gyro_noise_dps_per_sqrt_hz**2 * cfg.sample_hz / 2) * a / (2 - a) + 1 / (12 * lsb**2)
        )
        assert sd == pytest.approx(expected, rel=0.1), (dlpf, sd, expected)


@pytest.mark.parametrize("fs", sorted(GYRO_LSB_PER_DPS))
def test_gyro_quantisation_and_saturation(fs: int) -> None:
    cfg = replace(QUIET, gyro_full_scale_dps=fs)
    lsb = GYRO_LSB_PER_DPS[fs]
    for rate_dps in (0.0, 0.3, -1.234, 17.0, 0.5 * fs):
        suite = SensorSuite(cfg, VEH, 0)
        s = suite.sample(0.0, state(w=math.radians(rate_dps)))
        assert s.gyro_raw == (0, 0, round(rate_dps * lsb))
    for rate_dps, raw in ((1.5 * fs, 32767), (-1.5 * fs, -32768)):
        s = SensorSuite(cfg, VEH, 0).sample(0.0, state(w=math.radians(rate_dps)))
        assert s.gyro_raw[2] == raw
    # The estimator's conversion is the inverse of the model's (one place: onboard.core.imu).
    sc = ImuScale(fs, 2)
    assert sc.gyro_from_raw(sc.gyro_to_raw(0.1)) == pytest.approx(0.1, abs=0.5 * sc.gyro_radps_per_lsb)


@pytest.mark.parametrize("fs", sorted(ACCEL_LSB_PER_G))
def test_accel_quantisation(fs: int) -> None:
    cfg = replace(QUIET, accel_full_scale_g=fs)
    lsb = ACCEL_LSB_PER_G[fs]
    s = SensorSuite(cfg, VEH, 0).sample(0.0, state(a_long=0.5, a_lat=-0.25))
    assert s.accel_raw == (round(0.5 / GRAVITY_MPS2 * lsb), round(-0.25 / GRAVITY_MPS2 * lsb), round(lsb))


def test_dlpf_delay_matches_datasheet() -> None:
    """On a ramp the output lags by the datasheet delay (first-order lag + pure delay), to one sample."""
    for dlpf in (1, 3, 5, 6):
        cfg = replace(QUIET, dlpf=dlpf, gyro_full_scale_dps=2000)
        suite = SensorSuite(cfg, VEH, 0)
        k = 1.0  # rad/s per s
        lags = []
        for i in range(2001):
            t = i * 1e-3
            s = suite.sample(t, state(w=k * t))
            if t > 0.5:
                lags.append(t - suite.scale.gyro_from_raw(s.gyro_raw[2]) / k)
        lag = statistics.fmean(lags)
        assert lag == pytest.approx(DLPF[dlpf].gyro_delay_s, abs=1.0e-3), (dlpf, lag)


def test_sample_rate_holds_between_internal_samples() -> None:
    """Read at 1 kHz from an MPU sampling at 100 Hz: each value repeats for 10 reads."""
    cfg = replace(QUIET, sample_hz=100.0, dlpf=6, gyro_full_scale_dps=2000)
    suite = SensorSuite(cfg, VEH, 0)
    raws = [suite.sample(i * 1e-3, state(w=0.01 * i)).gyro_raw[2] for i in range(1000)]
    changes = sum(1 for a, b in itertools.pairwise(raws) if a != b)
    assert 95 <= changes <= 100


def test_bias_random_walk_grows_as_configured() -> None:
    walk = 0.01  # °/s/√s
    cfg = replace(QUIET, gyro_bias_walk_dps_per_sqrt_s=walk, sample_hz=200.0)
    T = 20.0
    ends = []
    for seed in range(60):
        suite = SensorSuite(cfg, VEH, seed)
        for i in range(round(T * 200) + 1):
            suite.sample(i / 200.0, state())
        ends.append(math.degrees(suite.gyro_bias_radps[2]))
    sd = math.sqrt(statistics.fmean(e * e for e in ends))
    assert sd == pytest.approx(walk * math.sqrt(T), rel=0.3)


def test_encoder_counts_and_wrap() -> None:
    cfg = QUIET
    cpr = cfg.encoder_counts_per_rev
    angles = (0.0, 1.0, 2 * math.pi, -0.0001)
    s = SensorSuite(cfg, VEH, 0).sample(0.0, state(wheels=angles))
    assert s.encoder_counts == (0, math.floor(cpr / (2 * math.pi)), cpr, -1)
    start = (2**31 - 10, 0, -(2**31) + 5, 0)
    suite = SensorSuite(cfg, VEH, 0, encoder_count_start=start, mcu_time_start_us=2**32 - 1000)
    s = suite.sample(0.002, state(wheels=(20.5 * 2 * math.pi / cpr, 0.0, -10.5 * 2 * math.pi / cpr, 0.0)))
    assert s.encoder_counts[0] == -(2**31) + 10  # int32 wrap forward: 2^31 - 10 + 20
    assert s.encoder_counts[2] == 2**31 - 6  # and backward: -2^31 + 5 - 11
    assert s.mcu_time_us == 1000  # uint32 wrap


def test_skid_steer_slip_scales_the_wheels_differential() -> None:
    """Turning Δθ in place: the sides' difference is (1 + s)·2lΔθ/r in wheel angle; the mean is unaffected."""
    slip = 0.25
    cpr = 1440
    cfg = replace(QUIET, wheel_slip=slip, encoder_counts_per_rev=cpr)
    suite = SensorSuite(cfg, VEH, 0)
    dth = 1.0
    ll, r = VEH.half_track_m, VEH.wheel_radius_m
    suite.sample(0.0, state())
    phi = ll * dth / r  # no-slip wheel angle per side
    s = suite.sample(1.0, state(t=1.0, yaw=dth, wheels=(-phi, -phi, phi, phi)))
    fl, rl, fr, rr = s.encoder_counts
    diff_rad = ((fr + rr) - (fl + rl)) / 2 * 2 * math.pi / cpr
    assert diff_rad == pytest.approx((1 + slip) * 2 * phi, abs=3 * 2 * math.pi / cpr)
    assert abs((fl + rl + fr + rr) / 4) <= 1


def test_seeded_and_drives_from_the_plant() -> None:
    cfg = SensorsConfig()
    runs = []
    for seed in (7, 7, 8):
        plant = Plant(VEH, Pose(0.0, 0.0, 0.0), v0_mps=0.1)
        suite = SensorSuite(cfg, VEH, seed)
        out = []
        for _ in range(200):
            st = plant.step(0.005, WheelTorques(0.05, 0.05, 0.1, 0.1))
            out.append(suite.sample(st.t_s, st))
        runs.append(out)
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    last = runs[0][-1]
    assert last.mcu_time_us == 1_000_000
    assert last.encoder_counts[2] > last.encoder_counts[0] > 0  # turning left while driving forward
    assert last.gyro_raw[2] > 0 and last.accel_raw[0] > 0


def test_kinematic_states_follow_the_profile() -> None:
    states = list(kinematic_states(lambda t: 0.2, lambda t: 0.1, 10.0, 100.0, VEH, Pose(1.0, 2.0, 0.0)))
    last = states[-1]
    assert last.t_s == pytest.approx(10.0)
    assert last.yaw_rad == pytest.approx(1.0)
    assert last.x_m == pytest.approx(1.0 + 2.0 * math.sin(1.0), abs=1e-6)
    assert last.y_m == pytest.approx(2.0 + 2.0 * (1 - math.cos(1.0)), abs=1e-6)
    assert last.accel_lat_mps2 == pytest.approx(0.02)


def test_invalid_configuration_is_refused() -> None:
    for bad in (
        dict(dlpf=7),
        dict(gyro_full_scale_dps=300),
        dict(accel_full_scale_g=3),
        dict(sample_hz=2000.0),
        dict(encoder_counts_per_rev=0),
        dict(gyro_noise_dps_per_sqrt_hz=-1.0),
        dict(wheel_slip=math.nan),
    ):
        with pytest.raises(ValueError):
            SensorSuite(replace(SensorsConfig(), **bad), VEH, 0)  # type: ignore[arg-type]


def test_fleet_sensing_feeds_estimators_at_the_telemetry_rate() -> None:
    """The simulator's --sensors hook: records as Plant.advance_n gives them, one frame per 5 ms."""
    from hil_mock.sensors import FleetSensing
    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-experiment")
    plants = {r.id: Plant.from_config(cfg, r.id) for r in cfg.robots}
    sensing = FleetSensing(cfg, plants)
    for p in plants.values():
        p.set_torques(WheelTorques(0.02, 0.02, 0.03, 0.03))
    for tick in range(300):  # 3 s of 10 ms ticks at 1 ms physics
        recs = sensing.advance_n(plants, 10, 1e-3, tick * 0.01)
        assert all(len(r[0]) == 10 for r in recs.values())
    est = sensing.estimators[0]
    assert est.last.frames == 1 + 600 and est.last.t_s == pytest.approx(3.0)
    truth = plants[0].robot_state()
    own = sensing.own_state(0)
    assert math.hypot(own.x_m - truth.x_m, own.y_m - truth.y_m) < 0.005
    rep = sensing.report()
    assert rep["worst_heading_error_rad"] < 0.005 and rep["robots"]["0"]["rejected"] == 0
