"""The odometry estimator: calibration, fusion accuracy against bounds from the sensor specs, robustness."""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterable
from dataclasses import MISSING, fields, replace

import pytest

from hil_mock.sensors import SensorSuite, kinematic_states
from onboard.core.config import LeaderConfig, RatesConfig, SensorsConfig, parse_fleet
from onboard.core.estimator import (
    CalibrationError,
    CalibrationResult,
    Calibrator,
    EstimateOut,
    Estimator,
    EstimatorParams,
    EstimatorTuning,
)
from onboard.core.imu import GRAVITY_MPS2, ImuScale, dlpf_setting
from onboard.core.leader import leader_reference
from onboard.core.model import Pose, RawSensorFrame, VehicleParams

VEH = VehicleParams()
POSE0 = Pose(0.52, -0.3, 0.0)  # the experiment's leader
RATE = 200.0
T_CAL = 2.0
D2R = math.pi / 180.0
FLEET: dict[str, object] = {
    "name": "solo",
    "robots": [{"id": 0, "role": "leader", "initial_pose": [0, 0, 0]}],
    "shape": {"slots": {0: [0, 0]}, "edges": []},
}


EXPERIMENT_LEADER = LeaderConfig(profile="paper-experiment")


def omega_eq45(t: float) -> float:
    """The experiment's leader turn rate, eq. (45) (onboard.core.leader)."""
    return leader_reference(EXPERIMENT_LEADER, t).omega_radps


DEFAULT = SensorsConfig()


def params(cfg: SensorsConfig = DEFAULT, **kw: object) -> EstimatorParams:
    return replace(EstimatorParams.from_sections(VEH, cfg, RatesConfig()), **kw)


def calibrate(suite: SensorSuite, par: EstimatorParams, seconds: float = T_CAL) -> CalibrationResult:
    cal = Calibrator(par)
    for st in kinematic_states(lambda t: 0.0, lambda t: 0.0, seconds, RATE, VEH, POSE0, substeps=1):
        s = suite.sample(st.t_s, st)
        cal.add(s)
    return cal.result()


def leader_stream(
    suite: SensorSuite, duration_s: float = 70.0, omega: Callable[[float], float] = omega_eq45, v: float = 0.1
):
    """(true state, sensor sample) of the leader's motion, starting right after the calibration."""
    for st in kinematic_states(lambda t: v, omega, duration_s, RATE, VEH, POSE0, substeps=2):
        yield st, suite.sample(T_CAL + 1.0 / RATE + st.t_s, st)


def feed(est: Estimator, s: RawSensorFrame) -> EstimateOut:
    return est.update(s)


def run(
    cfg: SensorsConfig,
    seed: int,
    fusion: str = "kalman",
    duration_s: float = 70.0,
    keep: Callable[[int], bool] = lambda k: True,
    **suite_kw: object,
):
    """Errors of one run: final and worst |Δp_c| (m), final and worst |Δθ| (rad), the estimator."""
    suite = SensorSuite(cfg, VEH, seed, **suite_kw)  # type: ignore[arg-type]
    par = params(cfg, fusion=fusion)
    est = Estimator(par, POSE0, calibrate(suite, par), initial_v_mps=0.1)
    worst_p = worst_th = 0.0
    for k, (st, s) in enumerate(leader_stream(suite, duration_s)):
        if not keep(k):
            continue
        o = feed(est, s)
        ep = math.hypot(o.pose.x_m - st.x_m, o.pose.y_m - st.y_m)
        eth = abs(o.yaw_rad - st.yaw_rad)
        worst_p, worst_th = max(worst_p, ep), max(worst_th, eth)
    return ep, worst_p, eth, worst_th, est


# ---------------------------------------------------------------------------------------------- the bound


def heading_bound_rad(cfg: SensorsConfig, T: float, t_cal: float = T_CAL, omega_max: float = 0.081) -> float:
    """3σ heading error of the gyro alone after T seconds, from the sensor's specification (docs/sensing.md).

    Calibration residual ND/√(2 T_cal) times T; bias random walk W·T^1.5/√3; angle random walk ND·√(T/2);
    the DLPF's lag ω_max·delay. The fused heading does at least as well (it starts from the same calibration).
    """
    nd = cfg.gyro_noise_dps_per_sqrt_hz * D2R
    w = cfg.gyro_bias_walk_dps_per_sqrt_s * D2R
    return (
        3 * (nd / math.sqrt(2 * t_cal) * T + w * T**1.5 / math.sqrt(3) + nd * math.sqrt(T / 2))
        + omega_max * 4.8e-3
    )


def position_bound_m(cfg: SensorsConfig, T: float, v: float = 0.1) -> float:
    """A heading error growing to θ_b over T moves the centroid sideways by at most v·θ_b·T/2 (θ_b ∝ t or
    faster), plus one encoder count of distance."""
    count = 2 * math.pi * VEH.wheel_radius_m / cfg.encoder_counts_per_rev
    return v * heading_bound_rad(cfg, T) * T / 2 + count


def test_bound_is_what_the_docs_say() -> None:
    cfg = SensorsConfig()
    assert heading_bound_rad(cfg, 70.0) == pytest.approx(0.0200, abs=2e-4)
    assert position_bound_m(cfg, 70.0) == pytest.approx(0.070, abs=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drift_over_the_experiment_within_the_spec_bound(seed: int) -> None:
    """70 s of the leader's motion (eq. 45), default sensors with 10% skid-steer slip."""
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    _, worst_p, _, worst_th, est = run(cfg, seed)
    assert worst_th < heading_bound_rad(cfg, 70.0)
    assert worst_p < position_bound_m(cfg, 70.0)
    assert est.counters.rejected == 0 and est.counters.gaps == 0
    assert est.last.slip == pytest.approx(0.1, abs=0.02)  # the slip fraction is learnt in the turn


def test_complementary_fusion_stays_within_the_bound_too() -> None:
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    _, worst_p, _, worst_th, _ = run(cfg, 3, fusion="complementary")
    assert worst_th < heading_bound_rad(cfg, 70.0)
    assert worst_p < position_bound_m(cfg, 70.0)


def test_params_from_the_fleet_file_use_the_nominal_vehicle() -> None:
    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-experiment")
    cfg = replace(
        cfg,
        plant=replace(cfg.plant, vehicle=replace(cfg.vehicle, wheel_radius_m=0.08)),
        sensors=replace(cfg.sensors, fusion="gyro", dlpf=5, gyro_full_scale_dps=500),
        rates=replace(cfg.rates, telemetry_hz=100.0),
    )
    par = EstimatorParams.from_config(cfg)
    assert par.wheel_radius_m == cfg.vehicle.wheel_radius_m == 0.075  # never the plant's true 0.08
    assert (par.fusion, par.gyro_delay_s, par.telemetry_hz) == ("gyro", 13.4e-3, 100.0)
    assert par.scale.gyro_lsb_per_radps == pytest.approx(65.5 * 180 / math.pi)
    assert par.tuning == EstimatorTuning()


def test_params_have_no_defaults_of_their_own() -> None:
    """Every field comes from the fleet file (whose schema has the defaults and ranges) or is derived from it:
    a default here would be a second one (tests/test_config.py checks the whole core)."""
    assert [f.name for f in fields(EstimatorParams) if f.default is not MISSING] == []
    assert [f.name for f in fields(EstimatorParams) if f.default_factory is not MISSING] == []
    sensors = {
        "encoder_counts_per_rev": 1320,
        "gyro_full_scale_dps": 1000,
        "accel_full_scale_g": 8,
        "gyro_noise_dps_per_sqrt_hz": 0.01,
        "accel_noise_ug_per_sqrt_hz": 300.0,
        "gyro_bias_walk_dps_per_sqrt_s": 0.001,
        "dlpf": 5,
        "fusion": "complementary",
        "calibration_s": 3.0,
    }
    cfg = parse_fleet({**FLEET, "sensors": sensors, "rates": {"telemetry_hz": 100.0}})
    par = EstimatorParams.from_config(cfg)
    s = cfg.sensors
    same = {f.name for f in fields(SensorsConfig)} & {f.name for f in fields(EstimatorParams)}
    assert same == {"gyro_full_scale_dps", "accel_full_scale_g", "fusion", "calibration_s"}
    for name in same:
        assert getattr(par, name) == getattr(s, name), name
    assert par.counts_per_rev == 1320
    assert par.telemetry_hz == 100.0
    assert par.gyro_noise_radps_per_sqrt_hz == pytest.approx(math.radians(0.01))
    assert par.accel_noise_mps2_per_sqrt_hz == pytest.approx(300e-6 * GRAVITY_MPS2)
    assert par.gyro_bias_walk_radps_per_sqrt_s == pytest.approx(math.radians(0.001))
    assert (par.gyro_bandwidth_hz, par.gyro_delay_s) == (
        dlpf_setting(5).gyro_bandwidth_hz,
        dlpf_setting(5).gyro_delay_s,
    )
    assert par.scale == ImuScale(1000, 8)
    assert par.tuning == EstimatorTuning()


def test_fusion_beats_encoders_under_slip() -> None:
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    _, _, fused, _, _ = run(cfg, 4)
    _, _, enc, _, _ = run(cfg, 4, fusion="encoders")
    # Encoders alone take the 10% slip of the 1.62 rad turn for heading: ~0.16 rad.
    assert enc > 0.1
    assert fused < enc / 20


def test_fusion_beats_gyro_on_drift() -> None:
    """A gyro whose bias wanders 10x the spec (warm-up): the fusion re-learns it when driving straight."""
    cfg = replace(SensorsConfig(), wheel_slip=0.1, gyro_bias_walk_dps_per_sqrt_s=0.005, sample_hz=500.0)
    fused = [run(cfg, seed)[2] for seed in range(4)]
    gyro = [run(cfg, seed, fusion="gyro")[2] for seed in range(4)]
    rms = lambda xs: math.sqrt(sum(x * x for x in xs) / len(xs))  # noqa: E731
    assert rms(fused) < 0.6 * rms(gyro)


def test_a_long_turn_neither_slip_nor_bias_walk_fools_the_fusion() -> None:
    """The simulation scenario's leader (eq. 43, 1 m/s) for 200 s: 10 s straight, then a slow ramp into a
    turn that never ends. Heading is observable only from the gyro there; the filter must stay within the
    gyro's own bound (an earlier design reached 0.14 rad here by explaining the bias walk as slip)."""
    cfg = replace(SensorsConfig(), wheel_slip=0.1, sample_hz=500.0)
    k_w = 6.98e-5
    suite = SensorSuite(cfg, VEH, 1)
    par = params(cfg)
    est = Estimator(par, POSE0, calibrate(suite, par), initial_v_mps=1.0)
    worst = 0.0
    for st, s in leader_stream(suite, 200.0, omega=lambda t: k_w * max(0.0, t - 10.0), v=1.0):
        o = feed(est, s)
        worst = max(worst, abs(o.yaw_rad - st.yaw_rad))
    assert worst < heading_bound_rad(cfg, 200.0, omega_max=0.014)
    # The slip is learnt only where the turn is slow (0.001-0.005 rad/s: the first 60 s of the ramp).
    assert o.slip == pytest.approx(0.1, abs=0.04)


def omega_eq43(t: float) -> float:
    """The simulation scenario's leader turn rate, eq. (43)."""
    k_w = 6.98e-5
    return 0.0 if t < 20.0 else k_w * (min(t, 320.0) - 20.0)


@pytest.mark.slow
def test_the_470_s_turn_of_the_simulation_scenario() -> None:
    """eq. (43) at 1 m/s: 450 s of turning without a straight stretch to learn the bias from. The fusion may
    not do much better than the gyro here, but it must not do worse by much (the design that explained the
    bias walk as slip was 2.8x worse: docs/sensing.md)."""
    cfg = replace(SensorsConfig(), sample_hz=500.0)
    errs: dict[str, list[float]] = {"kalman": [], "gyro": []}
    for seed in range(3):
        for fusion, out in errs.items():
            suite = SensorSuite(cfg, VEH, seed)
            par = params(cfg, fusion=fusion)
            est = Estimator(par, POSE0, calibrate(suite, par), initial_v_mps=1.0)
            err = 0.0
            for st, s in leader_stream(suite, 470.0, omega=omega_eq43, v=1.0):
                err = feed(est, s).yaw_rad - st.yaw_rad
            out.append(err)
    rms = {k: math.sqrt(sum(e * e for e in v) / len(v)) for k, v in errs.items()}
    assert rms["kalman"] < 1.5 * rms["gyro"]
    assert rms["kalman"] < heading_bound_rad(cfg, 470.0, omega_max=0.021)


def test_outputs_v_omega_and_head_point() -> None:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, VEH, 5)
    par = params(cfg)
    est = Estimator(par, POSE0, calibrate(suite, par), initial_v_mps=0.1)
    worst_v = worst_w = 0.0
    for st, s in leader_stream(suite, 30.0):
        o = feed(est, s)
        if st.t_s > 0.5:
            worst_v = max(worst_v, abs(o.v_mps - st.v_mps))
            worst_w = max(worst_w, abs(o.omega_radps - st.omega_radps))
    assert worst_v < 0.01  # 1 cm/s: encoder quantisation through a 50 ms complementary filter
    assert worst_w < 0.005  # gyro noise at 42 Hz is 0.7 mrad/s; DLPF lag on the ramp 0.02 mrad/s
    rs = o.state
    assert rs.x_m == pytest.approx(o.pose.x_m + VEH.head_offset_m * math.cos(o.yaw_rad))
    assert rs.y_m == pytest.approx(o.pose.y_m + VEH.head_offset_m * math.sin(o.yaw_rad))
    assert (rs.yaw_rad, rs.v_mps, rs.omega_radps) == (o.yaw_rad, o.v_mps, o.omega_radps)
    assert o.t_s == pytest.approx(30.0)


# ---------------------------------------------------------------------------------------------- robustness


def test_lost_frames_do_not_corrupt_odometry() -> None:
    """30% of frames lost at random, a 0.5 s blackout in the turn (bridged by the gyro's trapezoid) and a
    2 s one on the straight (over max_gyro_gap_s: bridged by the encoders): same pose as with every frame."""
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    rnd = random.Random(1)
    drop = (
        {k for k in range(14_001) if rnd.random() < 0.3} | set(range(4000, 4100)) | set(range(11000, 11400))
    )
    full = run(cfg, 6)
    lossy = run(cfg, 6, keep=lambda k: k not in drop or k == 14_000)
    a, b = full[4].last, lossy[4].last
    assert math.hypot(a.pose.x_m - b.pose.x_m, a.pose.y_m - b.pose.y_m) < 0.003
    assert abs(a.yaw_rad - b.yaw_rad) < 0.002
    c = lossy[4].counters
    assert c.gaps > 1000 and c.frames_lost == pytest.approx(len(drop), rel=0.01)
    assert c.gyro_gap_fallbacks == 1 and c.rejected == 0
    assert lossy[1] < position_bound_m(cfg, 70.0) and lossy[3] < heading_bound_rad(cfg, 70.0)


def test_wraparound_of_clock_and_counters_changes_nothing() -> None:
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    plain = run(cfg, 7, duration_s=10.0)
    wrapped = run(
        cfg,
        7,
        duration_s=10.0,
        mcu_time_start_us=2**32 - 5_000_000,  # wraps 3 s into the run
        encoder_count_start=(2**31 - 2000, -(2**31) + 10, 2**31 - 1, 0),
    )
    a, b = plain[4].last, wrapped[4].last
    assert (a.pose, a.v_mps, a.omega_radps, a.t_s) == (b.pose, b.v_mps, b.omega_radps, b.t_s)
    assert wrapped[4].counters.time_wraps == 1
    assert wrapped[4].counters.encoder_wraps >= 2
    assert plain[4].counters.time_wraps == plain[4].counters.encoder_wraps == 0


def _estimator(**suite_kw: int) -> tuple[Estimator, SensorSuite, Iterable]:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, VEH, 8, **suite_kw)  # type: ignore[arg-type]
    par = params(cfg)
    est = Estimator(par, POSE0, calibrate(suite, par), initial_v_mps=0.1)
    return est, suite, leader_stream(suite, 70.0)


def test_invalid_inputs_are_rejected_and_counted() -> None:
    est, _, stream = _estimator()
    it = iter(stream)
    for _ in range(100):
        _, s = next(it)
        good = feed(est, s)
    _, s = next(it)
    t, c, g, a = s.mcu_time_us, s.encoder_counts, s.gyro_raw, s.accel_raw
    bad = [
        ((t, c, (g[0], math.nan, g[2]), a), "nonfinite"),
        ((t, c, g, (a[0], math.inf, a[2])), "nonfinite"),
        ((float("nan"), c, g, a), "nonfinite"),
        ((t, c, (g[0], g[1], 40_000), a), "range"),
        ((t, (c[0], c[1], c[2], 2**31), g, a), "range"),
        ((-1, c, g, a), "range"),
        ((t, c, g, (1.5, a[1], a[2])), "range"),
        ((t, c[:3], g, a), "range"),
        ((t, c, ("x", g[1], g[2]), a), "range"),
        ((t - 5000, c, g, a), "time"),  # the previous frame's time again
        ((t, (c[0] + 100_000, c[1], c[2], c[3]), g, a), "implausible"),
    ]
    for args, reason in bad:
        o = est.update(RawSensorFrame(*args))  # type: ignore[arg-type]
        assert not o.accepted and o.reject_reason == reason, (args, reason)
        assert (o.pose, o.v_mps, o.omega_radps) == (good.pose, good.v_mps, good.omega_radps)
    c2 = est.counters
    assert (c2.rejected_nonfinite, c2.rejected_range, c2.rejected_time, c2.rejected_implausible) == (
        3,
        6,
        1,
        1,
    )
    o = feed(est, s)
    assert o.accepted and o.frames == 100 + len(bad) + 1


@pytest.mark.parametrize("reset", ["counters", "clock and counters", "after 50 min"])
def test_mcu_reset_resyncs_without_moving_the_estimate(reset: str) -> None:
    """An MCU reset: counts (and the clock) restart from zero. 3 frames are rejected, then re-anchored.
    After 50 min of uptime a restarted clock looks like a jump forward by 21 min: not bridged either."""
    start = 3_000_000_000 - 4_000_000 if reset == "after 50 min" else 0
    est, _, stream = _estimator(mcu_time_start_us=start)
    it = iter(stream)
    for _ in range(400):
        _, s = next(it)
        feed(est, s)
    offs: tuple[int, ...] = ()
    t_reset = 0
    for _ in range(300):
        st, s = next(it)
        if not offs:
            offs, t_reset = s.encoder_counts, s.mcu_time_us
        counts = tuple(ci - oi for ci, oi in zip(s.encoder_counts, offs, strict=True))
        t = s.mcu_time_us if reset == "counters" else (s.mcu_time_us - t_reset + 1000) % 2**32
        o = est.update(RawSensorFrame(t, counts, s.gyro_raw, s.accel_raw))  # type: ignore[arg-type]
    c = est.counters
    assert c.resyncs == 1 and c.rejected == 3
    assert (c.rejected_implausible if reset == "counters" else c.rejected_time) == 3
    assert o.accepted
    # Only the 3 rejected frames' motion is lost (15 ms at 0.1 m/s: 1.5 mm), on top of the usual drift.
    assert math.hypot(o.pose.x_m - st.x_m, o.pose.y_m - st.y_m) < 0.01


def test_gyro_saturation_falls_back_to_encoders() -> None:
    est, _, stream = _estimator()
    for k, (_, s) in enumerate(stream):
        if k > 2000:
            break
        g = s.gyro_raw if not 1000 <= k < 1010 else (s.gyro_raw[0], s.gyro_raw[1], 32767)
        o = est.update(RawSensorFrame(s.mcu_time_us, s.encoder_counts, g, s.accel_raw))  # type: ignore[arg-type]
    assert est.counters.gyro_saturated == 10
    assert abs(o.omega_radps) < 0.2


# ---------------------------------------------------------------------------------------------- calibration


def test_calibration_estimates_the_bias_at_standstill() -> None:
    cfg = SensorsConfig()
    for seed in range(3):
        suite = SensorSuite(cfg, VEH, seed)
        res = calibrate(suite, params(cfg))
        nd = cfg.gyro_noise_dps_per_sqrt_hz * D2R
        lsb = 1 / (131.0 / D2R)
        for i in range(3):
            assert (
                abs(res.gyro_bias_radps[i] - suite.gyro_bias_radps[i]) < 4 * nd / math.sqrt(2 * T_CAL) + lsb
            )
        assert res.accel_bias_mps2[0] == pytest.approx(cfg.accel_bias_mg[0] * 1e-3 * 9.80665, abs=0.01)
        assert res.duration_s == pytest.approx(T_CAL)


def _calibrate_with(
    v: Callable[[float], float], w: Callable[[float], float], **kw: object
) -> CalibrationResult:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, VEH, 0)
    cal = Calibrator(params(cfg))
    for st in kinematic_states(v, w, T_CAL, RATE, VEH, POSE0, substeps=1):
        s = suite.sample(st.t_s, replace(st, **kw) if kw else st)
        cal.add(s)
    return cal.result()


def test_calibration_refuses_a_robot_that_moves() -> None:
    with pytest.raises(CalibrationError, match="encoder"):
        _calibrate_with(lambda t: 0.01 if t > 1.0 else 0.0, lambda t: 0.0)  # creeps 1 cm
    with pytest.raises(CalibrationError, match="encoder"):
        _calibrate_with(lambda t: 0.0, lambda t: 0.05 if t > 1.5 else 0.0)  # turns on the spot


def test_calibration_refuses_rocking_and_short_records() -> None:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, VEH, 0)
    cal = Calibrator(params(cfg))
    for st in kinematic_states(lambda t: 0.0, lambda t: 0.0, T_CAL, RATE, VEH, POSE0, substeps=1):
        # Wheels still, but the body rocks at 1 Hz with 3 °/s: someone is holding the robot.
        rock = replace(st, omega_radps=3 * D2R * math.sin(2 * math.pi * st.t_s))
        s = suite.sample(st.t_s, rock)
        cal.add(s)
    with pytest.raises(CalibrationError, match="gyro z std"):
        cal.result()
    short = Calibrator(params(cfg))
    for k in range(10):
        short.add(RawSensorFrame(k * 5000, (0, 0, 0, 0), (0, 0, 0), (0, 0, 16384)))
    with pytest.raises(CalibrationError, match="needs"):
        short.result()
    assert not short.add(RawSensorFrame(45_000, (0, 0, 0, 0), (math.nan, 0, 0), (0, 0, 16384)))  # type: ignore[arg-type]
    assert short.rejected == 1


def test_speed_filter_rejects_an_accelerometer_offset() -> None:
    """Driving onto a 1° slope after calibrating on the level: g·sin 1° = 0.17 m/s² more on x. The filter's
    integral term learns it; without it v̂ would be off by 0.17 m/s² · τ = 17 mm/s."""
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, VEH, 9)
    par = params(cfg)
    cal = calibrate(suite, par)
    slope = 9.80665 * math.sin(math.radians(1.0))
    shifted = replace(cal, accel_bias_mps2=(cal.accel_bias_mps2[0] - slope, *cal.accel_bias_mps2[1:]))
    est = Estimator(par, POSE0, shifted, initial_v_mps=0.1)
    worst = 0.0
    for st, s in leader_stream(suite, 30.0, omega=lambda t: 0.0, v=0.1):
        o = feed(est, s)
        if st.t_s > 10.0:
            worst = max(worst, abs(o.v_mps - st.v_mps))
    assert worst < 0.004


# ---------------------------------------------------------------------------------------------- closed loop


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_paper_experiment_on_estimates_keeps_every_eta_in_its_funnel(seed: int) -> None:
    """hil-mock sim --scenario paper-experiment --sensors --seed N: controllers see only their estimates."""
    from hil_mock.sim import SimOptions, run_sim
    from onboard.fleetfile import load_scenario

    res = run_sim(load_scenario("paper-experiment"), SimOptions(seed=seed, sensors=True))
    rep = res.report
    assert rep["funnel_held"] and rep["leader_in_front"]
    est = rep["estimator"]
    assert est["worst_heading_error_rad"] < heading_bound_rad(SensorsConfig(), 70.0)
    assert est["worst_position_error_m"] < position_bound_m(SensorsConfig(), 70.0)
    assert all(r["rejected"] == 0 and r["gaps"] == 0 for r in est["robots"].values())
