"""The virtual plant: eq. (1) and (3), saturation, disturbance bounds, integrator accuracy."""

from __future__ import annotations

import math

import pytest

from hil_mock.plant import Disturbance, Plant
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
