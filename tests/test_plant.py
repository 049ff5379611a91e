"""The virtual plant: eq. (1) and (3), saturation, disturbance bounds, integrator accuracy, friction."""

from __future__ import annotations

import itertools
import math
import random

import pytest

from hil_mock.plant import Disturbance, Plant, advance_plants
from onboard.core.config import PlantConfig
from onboard.core.imu import GRAVITY_MPS2
from onboard.core.model import Pose, VehicleParams, WheelTorques

P = VehicleParams()


def equal(tau: float) -> WheelTorques:
    """τ on every wheel: τ_L = τ_R = 2τ."""
    return WheelTorques(tau, tau, tau, tau)


def test_straight_line_under_equal_torques() -> None:
    # eq. (3): m v̇ = (τ_L + τ_R)/r, with τ_L = τ_R = 2τ (two wheels a side) -> v̇ = 4τ/(m r); ω̇ = 0.
    plant = Plant(P, Pose(1.0, 2.0, 0.3), v0_mps=0.2)
    tau, t = 0.05, 2.0
    s = plant.step(t, equal(tau))
    a = 4 * tau / (P.mass_kg * P.wheel_radius_m)
    assert s.accel_long_mps2 == pytest.approx(a, rel=1e-12)
    assert s.v_mps == pytest.approx(0.2 + a * t, rel=1e-12)
    assert s.omega_radps == 0.0 and s.yaw_rad == pytest.approx(0.3)
    dist = 0.2 * t + 0.5 * a * t * t
    assert s.x_m == pytest.approx(1.0 + dist * math.cos(0.3), abs=1e-12)
    assert s.y_m == pytest.approx(2.0 + dist * math.sin(0.3), abs=1e-12)
    assert s.accel_lat_mps2 == 0.0
    # side totals per eq. (2): v̇ = 2 τ_side / (m r)
    assert s.accel_long_mps2 == pytest.approx(2 * s.wheel_torques.left_nm / (P.mass_kg * P.wheel_radius_m))


def test_pure_rotation_keeps_the_centroid_in_place() -> None:
    plant = Plant(P, Pose(0.0, 0.0, 0.0))
    tau, t = 0.01, 1.5
    s = plant.step(t, WheelTorques(-tau, -tau, tau, tau))
    alpha = P.half_track_m * (4 * tau) / (P.inertia_kgm2 * P.wheel_radius_m)  # l (τ_R - τ_L) / (I_z r)
    assert s.alpha_radps2 == pytest.approx(alpha)
    assert s.omega_radps == pytest.approx(alpha * t, rel=1e-12)
    assert s.yaw_rad == pytest.approx(0.5 * alpha * t * t, rel=1e-12)
    assert s.v_mps == 0.0 and s.x_m == 0.0 and s.y_m == 0.0
    # wheels turn in opposite directions by l θ / r
    fl, rl, fr, rr = s.wheel_angles_rad
    expect = P.half_track_m * s.yaw_rad / P.wheel_radius_m
    assert fr == pytest.approx(expect) and rr == pytest.approx(expect)
    assert fl == pytest.approx(-expect) and rl == pytest.approx(-expect)


def test_constant_turn_is_an_exact_circle_no_lateral_slip() -> None:
    # Zero torque, v and ω constant: the centroid moves on a circle of radius v/ω around a fixed centre,
    # which is what the nonholonomic constraint (no lateral velocity) implies.
    v, w = 0.5, 0.4
    plant = Plant(P, Pose(0.0, 0.0, 0.0), v0_mps=v, omega0_radps=w)
    radius = v / w
    centre = (0.0, radius)
    worst = 0.0
    for _ in range(200):
        s = plant.step(0.05, WheelTorques.zero())
        worst = max(worst, abs(math.hypot(s.x_m - centre[0], s.y_m - centre[1]) - radius))
        # the velocity direction equals the heading: the displacement towards the centre is orthogonal
        # to the heading, so (p - c) · (cos θ, sin θ) = 0
        dot = (s.x_m - centre[0]) * math.cos(s.yaw_rad) + (s.y_m - centre[1]) * math.sin(s.yaw_rad)
        assert abs(dot) < 1e-9
    assert worst < 1e-10
    assert s.accel_lat_mps2 == pytest.approx(v * w)


def test_integrator_is_accurate_with_changing_speed_and_turn() -> None:
    # Compare 1 ms sub-steps against a 20x finer reference with both v and ω ramping.
    def run(max_step: float) -> Pose:
        plant = Plant(P, Pose(0.0, 0.0, 0.0), v0_mps=0.3, omega0_radps=0.0, max_step_s=max_step)
        for _ in range(100):
            plant.step(0.01, WheelTorques(0.02, 0.02, 0.08, 0.08))
        return plant.pose

    coarse, fine = run(1e-3), run(5e-5)
    assert math.hypot(coarse.x_m - fine.x_m, coarse.y_m - fine.y_m) < 1e-9
    assert coarse.yaw_rad == pytest.approx(fine.yaw_rad, abs=1e-12)


def test_step_splits_into_substeps_of_at_most_max_step() -> None:
    plant = Plant(P, Pose(0.0, 0.0, 0.0))
    calls: list[tuple[int, float]] = []
    original = plant.advance_n

    def spy(n: int, h: float, record: bool = False) -> tuple[list[float], ...]:
        calls.append((n, h))
        return original(n, h, record)

    plant.advance_n = spy  # type: ignore[method-assign]
    plant.step(0.0105, equal(0.0))
    assert calls == [(11, pytest.approx(0.0105 / 11))]
    assert plant.t_s == pytest.approx(0.0105)
    with pytest.raises(ValueError):
        Plant(P, Pose(0, 0, 0), max_step_s=2e-3)
    with pytest.raises(ValueError):
        plant.advance_n(1, 2e-3)


def test_recorded_substeps_match_the_snapshots() -> None:
    a = Plant(P, Pose(0.0, 0.0, 0.2), v0_mps=0.3, omega0_radps=0.1)
    b = Plant(P, Pose(0.0, 0.0, 0.2), v0_mps=0.3, omega0_radps=0.1)
    torques = WheelTorques(0.01, 0.01, 0.03, 0.03)
    a.set_torques(torques)
    xs, ys, cs, ss = a.advance_n(10, 1e-3, record=True)
    for k in range(10):
        b.step(1e-3, torques)
        assert (xs[k], ys[k]) == pytest.approx(b.head_xy(), abs=1e-12)
        assert cs[k] == pytest.approx(math.cos(b.pose.yaw_rad)) and ss[k] == pytest.approx(
            math.sin(b.pose.yaw_rad)
        )
    assert a.state == b.state


def test_energy_balance_work_equals_kinetic_energy() -> None:
    # Power delivered by the wheels, τ_L ω_L + τ_R ω_R with wheel rates (v ∓ l ω)/r, integrates to the change
    # in kinetic energy m v²/2 + I_z ω²/2 (no damping, no disturbance).
    plant = Plant(P, Pose(0.0, 0.0, 0.0), v0_mps=0.1, omega0_radps=0.05)
    e0 = 0.5 * P.mass_kg * 0.1**2 + 0.5 * P.inertia_kgm2 * 0.05**2
    torques = WheelTorques(0.03, 0.03, 0.06, 0.06)
    a0 = plant.state.wheel_angles_rad
    s = plant.step(3.0, torques)
    work = sum(
        t * (a1 - a)
        for t, a, a1 in zip(
            (torques.fl_nm, torques.rl_nm, torques.fr_nm, torques.rr_nm), a0, s.wheel_angles_rad, strict=True
        )
    )
    e1 = 0.5 * P.mass_kg * s.v_mps**2 + 0.5 * P.inertia_kgm2 * s.omega_radps**2
    assert work == pytest.approx(e1 - e0, rel=1e-9)


def test_wheel_torques_saturate_per_wheel() -> None:
    plant = Plant(P, Pose(0.0, 0.0, 0.0), torque_limit_nm=1.0)
    applied = plant.set_torques(WheelTorques(5.0, -3.0, 0.5, -0.2))
    assert applied == WheelTorques(1.0, -1.0, 0.5, -0.2)
    s = plant.step(0.1, WheelTorques(9.0, 9.0, 9.0, 9.0))
    assert s.wheel_torques == WheelTorques(1.0, 1.0, 1.0, 1.0)
    assert s.accel_long_mps2 == pytest.approx(4.0 / (P.mass_kg * P.wheel_radius_m))
    with pytest.raises(ValueError):
        plant.set_torques(WheelTorques(math.nan, 0.0, 0.0, 0.0))


def test_disturbance_is_bounded_seeded_and_not_trivial() -> None:
    d = Disturbance(0.4, 0.5, seed=3)
    samples = [d(0.01 * k) for k in range(20000)]
    peak = max(max(abs(a), abs(b)) for a, b in samples)
    assert peak <= 0.4 + 1e-12
    assert peak > 0.2  # it does reach a good part of its bound
    assert samples == [Disturbance(0.4, 0.5, seed=3)(0.01 * k) for k in range(20000)]
    assert samples[:50] != [Disturbance(0.4, 0.5, seed=4)(0.01 * k) for k in range(50)]
    assert Disturbance(0.0)(1.0) == (0.0, 0.0)


def test_disturbance_moves_the_plant_within_its_bound() -> None:
    amp = 0.3
    plant = Plant(P, Pose(0.0, 0.0, 0.0), disturbance_nm=amp, seed=1)
    max_acc = 2 * amp / (P.mass_kg * P.wheel_radius_m)  # |d_L + d_R| ≤ 2 amp
    max_alpha = 2 * amp * P.half_track_m / (P.inertia_kgm2 * P.wheel_radius_m)
    for _ in range(300):
        s = plant.step(0.01, WheelTorques.zero())
        assert abs(s.accel_long_mps2) <= max_acc + 1e-12
        assert abs(s.alpha_radps2) <= max_alpha + 1e-12
        assert max(abs(x) for x in s.disturbance_nm) <= amp + 1e-12
    assert abs(s.v_mps) > 0.0 or abs(s.omega_radps) > 0.0
    assert abs(s.v_mps) <= max_acc * 3.0 + 1e-12


def test_model_mismatch_uses_the_plants_own_parameters() -> None:
    heavy = VehicleParams(mass_kg=2 * P.mass_kg)
    s_nom = Plant(P, Pose(0, 0, 0)).step(1.0, equal(0.05))
    s_heavy = Plant(heavy, Pose(0, 0, 0)).step(1.0, equal(0.05))
    assert s_heavy.v_mps == pytest.approx(0.5 * s_nom.v_mps)


def test_state_snapshot_and_head_point() -> None:
    plant = Plant(P, Pose(1.0, 1.0, math.pi / 2), v0_mps=0.1, omega0_radps=0.2)
    st = plant.state
    rs = st.robot_state(P.head_offset_m)
    assert rs.x_m == pytest.approx(1.0) and rs.y_m == pytest.approx(1.0 + P.head_offset_m)
    assert plant.head_xy() == pytest.approx((rs.x_m, rs.y_m))
    assert plant.robot_state() == rs
    assert st.yaw_rate_radps == 0.2 and st.pose == Pose(1.0, 1.0, math.pi / 2)
    with pytest.raises(AttributeError):
        st.x_m = 0.0  # type: ignore[misc]


def test_from_config_takes_the_fleet_files_true_parameters() -> None:
    from dataclasses import replace

    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-experiment")
    p3 = Plant.from_config(cfg, 3)
    r3 = cfg.robot(3)
    assert p3.pose == r3.initial_pose and p3.v_mps == r3.initial_v_mps
    assert p3.params == cfg.vehicle and p3.torque_limit_nm == cfg.controller.torque_limit_nm
    assert p3.max_step_s == pytest.approx(1.0 / cfg.rates.physics_hz)
    true = VehicleParams(mass_kg=12.5)
    mismatched = replace(cfg, plant=replace(cfg.plant, vehicle=true, disturbance_nm=0.2))
    p = Plant.from_config(mismatched, 1)
    assert p.params == true and p.disturbance.amplitude_nm == 0.2
    # every robot has its own disturbance stream
    d1, d2 = Plant.from_config(mismatched, 1).disturbance, Plant.from_config(mismatched, 2).disturbance
    assert d1(1.0) != d2(1.0)


# --- friction: rolling resistance with stiction, viscous drag (hil_mock/plant.py docstring) -----------------

DEFAULTS = PlantConfig()  # the fleet file's defaults, documented in docs/fleet-file.md (plant)
DOCUMENTED_STOP_S = 0.50  # docs/fleet-file.md: zero torque from 0.1 m/s stops in 0.50 s ...
DOCUMENTED_STOP_M = 0.0248  # ... after 24.8 mm


def rough(
    params: VehicleParams = P,
    pose: Pose | None = None,
    rolling_resistance: float = DEFAULTS.rolling_resistance,
    drag_n_per_mps: float = DEFAULTS.drag_n_per_mps,
    yaw_drag_nm_per_radps: float = DEFAULTS.yaw_drag_nm_per_radps,
    v0_mps: float = 0.0,
    omega0_radps: float = 0.0,
) -> Plant:
    """A plant with the fleet file's default friction (or the given one)."""
    return Plant(
        params,
        pose or Pose(0.0, 0.0, 0.0),
        v0_mps=v0_mps,
        omega0_radps=omega0_radps,
        rolling_resistance=rolling_resistance,
        drag_n_per_mps=drag_n_per_mps,
        yaw_drag_nm_per_radps=yaw_drag_nm_per_radps,
    )


def side_speeds(plant: Plant) -> tuple[float, float]:
    ll = plant.params.half_track_m
    return plant.v_mps - ll * plant.omega_radps, plant.v_mps + ll * plant.omega_radps


def breakaway_per_wheel_nm(c_rr: float = DEFAULTS.rolling_resistance) -> float:
    """Per-wheel torque at which a side breaks away: two wheels push c_rr m g / 2 at radius r."""
    return 0.5 * c_rr * P.mass_kg * GRAVITY_MPS2 / 2 * P.wheel_radius_m


def test_the_default_friction_is_on_and_the_scenarios_are_frictionless() -> None:
    assert (
        DEFAULTS.rolling_resistance > 0 and DEFAULTS.drag_n_per_mps > 0 and DEFAULTS.yaw_drag_nm_per_radps > 0
    )
    from onboard.fleetfile import load_scenario, scenario_names

    for name in scenario_names():  # the controllers' claims are measured on the paper's frictionless plant
        pc = load_scenario(name).plant
        assert (pc.rolling_resistance, pc.drag_n_per_mps, pc.yaw_drag_nm_per_radps) == (0.0, 0.0, 0.0), name


def test_zero_torque_from_0p1_mps_stops_in_the_documented_time_and_stays_at_rest() -> None:
    plant = rough(pose=Pose(1.0, 2.0, 0.4), v0_mps=0.1)
    a = DEFAULTS.rolling_resistance * GRAVITY_MPS2  # Coulomb deceleration, both sides rolling
    beta = DEFAULTS.drag_n_per_mps / P.mass_kg
    # v̇ = -a - β v: v(t) = (v0 + a/β) e^(-βt) - a/β, zero at t* = ln(1 + β v0 / a) / β
    t_star = math.log(1.0 + beta * 0.1 / a) / beta
    d_star = (0.1 + a / beta) * -math.expm1(-beta * t_star) / beta - a * t_star / beta
    assert t_star == pytest.approx(DOCUMENTED_STOP_S, abs=0.005)
    assert d_star == pytest.approx(DOCUMENTED_STOP_M, abs=5e-5)
    v_prev, t_stop = 0.1, None
    for _ in range(1000):
        s = plant.step(1e-3, WheelTorques.zero())
        assert 0.0 <= s.v_mps <= v_prev  # monotone, never backwards
        v_prev = s.v_mps
        if s.v_mps > 0.0:
            # while rolling, the accelerometer sees exactly the friction's deceleration
            assert s.accel_long_mps2 == pytest.approx(-a - beta * s.v_mps, rel=1e-12)
            assert v_prev == pytest.approx((0.1 + a / beta) * math.exp(-beta * s.t_s) - a / beta, abs=1e-12)
        elif t_stop is None:
            t_stop, rest = s.t_s, s
    assert t_stop is not None
    assert t_stop == pytest.approx(t_star, abs=1.01e-3)  # the sub-step where v reaches zero ends there
    travelled = math.hypot(rest.x_m - 1.0, rest.y_m - 2.0)
    assert travelled == pytest.approx(d_star, abs=1e-6)
    assert rest.yaw_rad == 0.4 and rest.omega_radps == 0.0
    # at rest: exactly still for the rest of the second and ten more (no creep, no oscillation)
    for _ in range(100):
        s = plant.step(0.1, WheelTorques.zero())
        assert (s.x_m, s.y_m, s.yaw_rad, s.v_mps, s.omega_radps) == (rest.x_m, rest.y_m, 0.4, 0.0, 0.0)
        assert (s.accel_long_mps2, s.alpha_radps2) == (0.0, 0.0)
        assert s.wheel_angles_rad == rest.wheel_angles_rad


def test_a_drive_below_the_breakaway_leaves_a_robot_at_rest() -> None:
    tau = 0.95 * breakaway_per_wheel_nm()
    for torques in (
        equal(tau),  # forward
        equal(-tau),  # backward
        WheelTorques(-tau, -tau, tau, tau),  # turn in place
        WheelTorques(tau, tau, 0.0, 0.0),  # one side only
    ):
        plant = rough(pose=Pose(0.5, -0.5, 1.0))
        for _ in range(50):
            s = plant.step(0.02, torques)
            assert (s.x_m, s.y_m, s.yaw_rad, s.v_mps, s.omega_radps) == (0.5, -0.5, 1.0, 0.0, 0.0), torques
            assert (s.accel_long_mps2, s.alpha_radps2) == (0.0, 0.0)
        # the same plant under a held drive, in one call: still nothing moves
        plant.set_torques(torques)
        xs, ys, _, _ = plant.advance_n(500, 1e-3, record=True)
        assert set(xs) == {0.5 + P.head_offset_m * math.cos(1.0)} and len(ys) == 500
        assert plant.v_mps == 0.0 and plant.t_s == pytest.approx(1.5)


def test_a_drive_above_the_breakaway_moves_the_robot_against_the_friction() -> None:
    f_max = 0.5 * DEFAULTS.rolling_resistance * P.mass_kg * GRAVITY_MPS2
    tau = 1.5 * breakaway_per_wheel_nm()
    plant = rough(drag_n_per_mps=0.0)
    s = plant.step(1.0, equal(tau))
    # m v̇ = 4τ/r - 2 F_max from the first sub-step on
    a = (4 * tau / P.wheel_radius_m - 2 * f_max) / P.mass_kg
    assert s.v_mps == pytest.approx(a * 1.0, rel=1e-9)
    assert s.x_m == pytest.approx(0.5 * a, rel=1e-9) and s.omega_radps == 0.0
    # one side only, above its breakaway: the robot pivots about the other, stuck side (v_L = 0 exactly)
    plant = rough()
    for _ in range(100):
        s = plant.step(0.01, WheelTorques(0.0, 0.0, tau, tau))
        v_l, v_r = side_speeds(plant)
        assert v_l == pytest.approx(0.0, abs=1e-15) and v_r > 0.0
    assert s.omega_radps > 0.0 and s.v_mps == pytest.approx(P.half_track_m * s.omega_radps)


def test_viscous_drag_matches_the_analytic_exponential_decay() -> None:
    b, v0 = 2.5, 0.3
    plant = rough(rolling_resistance=0.0, drag_n_per_mps=b, yaw_drag_nm_per_radps=0.0, v0_mps=v0)
    beta = b / P.mass_kg
    for _ in range(20):
        s = plant.step(0.5, WheelTorques.zero())
        t = s.t_s
        assert s.v_mps == pytest.approx(v0 * math.exp(-beta * t), rel=1e-12)
        assert s.x_m == pytest.approx(v0 / beta * -math.expm1(-beta * t), rel=1e-12)
        assert s.accel_long_mps2 == pytest.approx(-beta * s.v_mps, rel=1e-12)
        assert s.wheel_angles_rad[0] == pytest.approx(s.x_m / P.wheel_radius_m, rel=1e-12)
    assert s.v_mps > 0.0  # viscous drag alone never stops the robot
    # under a constant torque the speed tends to its terminal value 4τ/(r b)
    tau = 0.05
    plant = rough(rolling_resistance=0.0, drag_n_per_mps=b, yaw_drag_nm_per_radps=0.0, v0_mps=v0)
    v_inf = 4 * tau / (P.wheel_radius_m * b)
    s = plant.step(7.0, equal(tau))
    assert s.v_mps == pytest.approx(v_inf + (v0 - v_inf) * math.exp(-beta * 7.0), rel=1e-12)


def test_rotation_decays_too() -> None:
    # yaw drag alone: ω(t) = ω0 e^(-γt), θ(t) = ω0 (1 - e^(-γt)) / γ
    bw, w0 = 0.02, 1.5
    gamma = bw / P.inertia_kgm2
    plant = rough(rolling_resistance=0.0, drag_n_per_mps=0.0, yaw_drag_nm_per_radps=bw, omega0_radps=w0)
    s = plant.step(3.0, WheelTorques.zero())
    assert s.omega_radps == pytest.approx(w0 * math.exp(-gamma * 3.0), rel=1e-12)
    assert s.yaw_rad == pytest.approx(w0 / gamma * -math.expm1(-gamma * 3.0), rel=1e-12)
    assert s.alpha_radps2 == pytest.approx(-gamma * s.omega_radps, rel=1e-12)
    assert (s.x_m, s.y_m, s.v_mps) == (0.0, 0.0, 0.0)
    # with rolling resistance a spin in place stops: both sides' Coulomb forces make the moment 2 l F_max
    f_max = 0.5 * DEFAULTS.rolling_resistance * P.mass_kg * GRAVITY_MPS2
    gamma = DEFAULTS.yaw_drag_nm_per_radps / P.inertia_kgm2
    a = 2 * P.half_track_m * f_max / P.inertia_kgm2
    t_star = math.log(1.0 + gamma * w0 / a) / gamma
    plant = rough(omega0_radps=w0)
    t_stop = None
    for _ in range(2000):
        s = plant.step(1e-3, WheelTorques.zero())
        assert s.v_mps == 0.0 and s.x_m == 0.0 and s.omega_radps >= 0.0
        if t_stop is None and s.omega_radps == 0.0:
            t_stop, yaw = s.t_s, s.yaw_rad
    assert t_stop == pytest.approx(t_star, abs=1.01e-3)
    assert s.yaw_rad == yaw and s.omega_radps == 0.0


def test_no_side_changes_direction_while_coasting() -> None:
    # v_L < 0 < v_R: each side decelerates towards zero, sticks there, and never reverses (no sign flip)
    plant = rough(v0_mps=0.05, omega0_radps=1.0)
    v_l0, v_r0 = side_speeds(plant)
    assert v_l0 < 0.0 < v_r0
    stuck: dict[str, int | None] = {"l": None, "r": None}
    for k in range(1500):
        plant.step(1e-3, WheelTorques.zero())
        v_l, v_r = side_speeds(plant)
        assert v_l <= 1e-15 and v_r >= -1e-15
        for side, v in (("l", v_l), ("r", v_r)):
            if stuck[side] is None and abs(v) <= 1e-15:
                stuck[side] = k
            if stuck[side] is not None:
                assert abs(v) <= 1e-15, (side, k)  # once at zero, it stays there
    assert stuck["l"] is not None and stuck["r"] is not None
    assert (plant.v_mps, plant.omega_radps) == (0.0, 0.0)


def test_a_reversing_drive_passes_through_zero_once() -> None:
    plant = rough(v0_mps=0.1)
    speeds = [plant.step(1e-3, equal(-0.2)).v_mps for _ in range(1000)]
    assert all(b < a for a, b in itertools.pairwise(speeds) if a != 0.0)  # strictly decreasing but at zero
    assert sum(1 for v in speeds if v == 0.0) <= 1  # at most one sub-step at rest on the way
    assert speeds[-1] < -0.3


def test_batching_the_substeps_changes_nothing_with_friction() -> None:
    # the mock boards advance the plant in batches of any size: one call or many give the same state
    cases = [
        (Pose(0.0, 0.0, 0.1), 0.1, 0.0, WheelTorques.zero()),  # a stop
        (Pose(0.0, 0.0, 0.0), 0.05, 1.0, WheelTorques.zero()),  # a pivot, then a stop
        (Pose(1.0, 0.0, 0.0), 0.0, 0.0, WheelTorques(0.0, 0.0, 0.06, 0.06)),  # a breakaway
    ]
    for pose, v0, w0, torques in cases:
        one, many = rough(pose=pose, v0_mps=v0, omega0_radps=w0), rough(pose=pose, v0_mps=v0, omega0_radps=w0)
        one.set_torques(torques)
        rec = one.advance_n(900, 1e-3, record=True)
        many.set_torques(torques)
        parts = [many.advance_n(n, 1e-3, record=True) for n in (1, 7, 92, 300, 500)]
        assert one.state == many.state
        assert rec == tuple(list(itertools.chain.from_iterable(p[i] for p in parts)) for i in range(4))


NAMES = ("rolling_resistance", "drag_n_per_mps", "yaw_drag_nm_per_radps")


def test_the_plant_refuses_negative_or_non_finite_friction() -> None:
    for name in NAMES:
        for bad in (-0.01, math.nan, math.inf):
            c_rr, b, b_w = (bad if name == n else 0.0 for n in NAMES)
            with pytest.raises(ValueError, match=name):
                rough(rolling_resistance=c_rr, drag_n_per_mps=b, yaw_drag_nm_per_radps=b_w)


@pytest.mark.parametrize("key", NAMES)
def test_the_fleet_file_refuses_bad_friction_naming_the_field(key: str) -> None:
    from onboard.core.config import FleetConfigError, fleet_to_data, parse_fleet
    from onboard.fleetfile import load_scenario

    data = fleet_to_data(load_scenario("paper-experiment"))
    for bad, what in (
        (-0.01, "a value >= 0"),
        (math.nan, "finite"),
        (math.inf, "finite"),
        ("high", "number"),
    ):
        data["plant"] = {key: bad}
        with pytest.raises(FleetConfigError) as info:
            parse_fleet(data, "f.yaml")
        assert f"plant.{key}" in str(info.value) and what in str(info.value)
    data["plant"] = {key: 0.0}
    assert getattr(parse_fleet(data).plant, key) == 0.0


def test_from_config_takes_the_fleet_files_friction() -> None:
    from dataclasses import replace

    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-experiment")
    assert Plant.from_config(cfg, 1).rolling_resistance == 0.0
    rough_cfg = replace(cfg, plant=PlantConfig())
    p = Plant.from_config(rough_cfg, 1)
    assert (p.rolling_resistance, p.drag_n_per_mps, p.yaw_drag_nm_per_radps) == (0.02, 1.0, 0.01)


def _mixed_plants(seed: int) -> list[Plant]:
    """Frictionless plants with different masses, poses, speeds and limits, and one each with friction and
    with a disturbance (those take advance_n's own path in advance_plants)."""
    rng = random.Random(seed)
    plants = [
        Plant(
            VehicleParams(mass_kg=rng.uniform(5.0, 15.0), head_offset_m=rng.uniform(0.05, 0.2)),
            Pose(rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-4, 4)),
            rng.uniform(-0.5, 0.5),
            rng.uniform(-1.0, 1.0),
            torque_limit_nm=2.0,
        )
        for _ in range(6)
    ]
    plants.append(
        Plant(VehicleParams(), Pose(0, 0, 0), 0.1, 0.0, rolling_resistance=0.02, drag_n_per_mps=1.0)
    )
    plants.append(Plant(VehicleParams(), Pose(1, 0, 0), 0.1, 0.0, disturbance_nm=0.3, seed=4))
    return plants


@pytest.mark.parametrize("n_sub", [1, 10])
def test_advance_plants_is_advance_n_to_the_last_bit(n_sub: int) -> None:
    a, b = _mixed_plants(3), _mixed_plants(3)
    assert [p.closed_form(1e-3) for p in a] == [True] * 6 + [False, False]
    rng = random.Random(9)
    for _ in range(200):
        for p, q in zip(a, b, strict=True):
            tq = WheelTorques(*(rng.uniform(-3.0, 3.0) for _ in range(4)))
            p.set_torques(tq)
            q.set_torques(tq)
        one_by_one = [p.advance_n(n_sub, 1e-3, record=True) for p in a]
        together = advance_plants(b, n_sub, 1e-3)
        for k, rec in enumerate(one_by_one):
            assert [arr[k].tolist() for arr in together] == list(rec)
            assert a[k].state == b[k].state  # every field, t_s and the wheel angles included


def test_advance_plants_rejects_a_step_above_the_physics_step() -> None:
    with pytest.raises(ValueError, match="exceeds the physics step"):
        advance_plants(_mixed_plants(1), 1, 2e-3)


@pytest.mark.parametrize("n_sub", [1, 10])
def test_advance_closed_form_is_advance_n_to_the_last_bit(n_sub: int) -> None:
    a, b = _mixed_plants(5)[:6], _mixed_plants(5)[:6]
    rng = random.Random(11)
    for _ in range(200):
        for p, q in zip(a, b, strict=True):
            tq = WheelTorques(*(rng.uniform(-3.0, 3.0) for _ in range(4)))
            p.set_torques(tq)
            q.set_torques(tq)
            assert q.advance_closed_form(n_sub, 1e-3) == p.advance_n(n_sub, 1e-3, record=True)
            assert p.state == q.state  # every field, t_s and the wheel angles included


def test_advance_closed_form_refuses_friction_and_disturbance() -> None:
    for p in _mixed_plants(1)[6:]:
        with pytest.raises(ValueError, match="friction, drag or a disturbance"):
            p.advance_closed_form(1, 1e-3)
    frictionless = _mixed_plants(1)[0]
    with pytest.raises(ValueError, match="exceeds the physics step"):
        frictionless.advance_closed_form(1, 2.0 * frictionless.max_step_s)  # as advance_n refuses it
