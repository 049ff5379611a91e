"""The leader's reference profiles (eq. 43, 45, piecewise) and its velocity tracker on eq. (3)."""

from __future__ import annotations

import math

import pytest

from onboard.core.config import LeaderConfig, ProfileSegment
from onboard.core.leader import LeaderReference, leader_reference, leader_torques
from onboard.core.model import VehicleParams
from onboard.fleetfile import load_scenario

EXP = LeaderConfig(profile="paper-experiment", v_mps=0.1)
SIM = LeaderConfig(profile="paper-simulation", v_mps=1.0)
K45 = 0.00129 * math.pi
K43 = 6.98e-5


@pytest.mark.parametrize(
    ("t", "omega", "domega"),
    [
        (-1.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        (4.999, 0.0, 0.0),
        (5.0, 0.0, K45),
        (10.0, 5 * K45, K45),
        (24.9, 19.9 * K45, K45),
        (25.0, 20 * K45, -K45),
        (30.0, 15 * K45, -K45),
        (44.0, 1 * K45, -K45),
        (45.0, 0.0, 0.0),
        (60.0, 0.0, 0.0),
        (70.0, 0.0, 0.0),
        (100.0, 0.0, 0.0),
    ],
)
def test_eq45(t: float, omega: float, domega: float) -> None:
    ref = leader_reference(EXP, t)
    assert ref.v_mps == 0.1
    assert ref.dv_mps2 == 0.0
    assert ref.omega_radps == pytest.approx(omega, abs=1e-15)
    assert ref.domega_radps2 == domega


@pytest.mark.parametrize(
    ("t", "omega", "domega"),
    [
        (0.0, 0.0, 0.0),
        (19.99, 0.0, 0.0),
        (20.0, 0.0, K43),
        (120.0, 100 * K43, K43),
        (319.0, 299 * K43, K43),
        (320.0, 300 * K43, 0.0),
        (400.0, 300 * K43, 0.0),
        (470.0, 300 * K43, 0.0),
    ],
)
def test_eq43(t: float, omega: float, domega: float) -> None:
    ref = leader_reference(SIM, t)
    assert (ref.v_mps, ref.dv_mps2) == (1.0, 0.0)
    assert ref.omega_radps == pytest.approx(omega, abs=1e-15)
    assert ref.domega_radps2 == domega


def _turn(cfg: LeaderConfig, t_end: float, dt: float = 1e-3) -> float:
    """∫ ω_L dt by the midpoint rule (exact for the piecewise-linear profiles away from breakpoints)."""
    n = round(t_end / dt)
    return sum(leader_reference(cfg, (k + 0.5) * dt).omega_radps for k in range(n)) * dt


def test_eq45_total_turn() -> None:
    # Two triangles' halves: ∫_5^25 k(t-5) + ∫_25^45 k(45-t) = 200k + 200k = 400k = 0.516π rad ≈ 92.9°.
    assert _turn(EXP, 25.0) == pytest.approx(200 * K45, rel=1e-9)
    assert _turn(EXP, 70.0) == pytest.approx(400 * K45, rel=1e-9)


def test_eq43_total_turn() -> None:
    # k_ω 300²/2 = 45000 k_ω ≈ π by 320 s, then 150 s at 300 k_ω: another 45000 k_ω; ≈ 2π by 470 s.
    assert _turn(SIM, 320.0, dt=1e-2) == pytest.approx(45000 * K43, rel=1e-9)
    assert _turn(SIM, 470.0, dt=1e-2) == pytest.approx(90000 * K43, rel=1e-9)


def test_shipped_scenarios_use_the_paper_profiles() -> None:
    assert load_scenario("paper-experiment").leader == EXP
    assert load_scenario("paper-simulation").leader == SIM


def test_piecewise() -> None:
    cfg = LeaderConfig(
        profile="piecewise",
        segments=(
            ProfileSegment(0.0, 0.0, 0.0, dv_mps2=0.05),
            ProfileSegment(4.0, 0.2, 0.0),
            ProfileSegment(10.0, 0.2, 0.1, domega_radps2=-0.01),
        ),
    )
    assert leader_reference(cfg, -2.0) == LeaderReference(0.0, 0.0, 0.05, 0.0)
    assert leader_reference(cfg, 2.0) == LeaderReference(0.1, 0.0, 0.05, 0.0)
    assert leader_reference(cfg, 4.0) == LeaderReference(0.2, 0.0, 0.0, 0.0)
    assert leader_reference(cfg, 9.99) == LeaderReference(0.2, 0.0, 0.0, 0.0)
    r = leader_reference(cfg, 15.0)
    assert (r.v_mps, r.dv_mps2, r.domega_radps2) == (0.2, 0.0, -0.01)
    assert r.omega_radps == pytest.approx(0.05)
    with pytest.raises(ValueError, match="segment"):
        leader_reference(LeaderConfig(profile="piecewise"), 0.0)


# --- the tracker --------------------------------------------------------------------------------------------


P = VehicleParams()


def _accelerations(p: VehicleParams, tau_l: float, tau_r: float) -> tuple[float, float]:
    """Eq. (3) without τ_d: m v̇ = (τ_L + τ_R)/r, I_z ω̇ = l (τ_R - τ_L)/r."""
    r = p.wheel_radius_m
    return (tau_l + tau_r) / (r * p.mass_kg), p.half_track_m * (tau_r - tau_l) / (r * p.inertia_kgm2)


def test_computed_torque_gives_the_commanded_acceleration() -> None:
    cfg = LeaderConfig(k_v_per_s=2.0, k_omega_per_s=3.0)
    ref = LeaderReference(v_mps=0.3, omega_radps=0.2, dv_mps2=0.01, domega_radps2=-0.02)
    tau_l, tau_r = leader_torques(P, cfg, ref, v_mps=0.25, omega_radps=0.1, torque_limit_nm=10.0)
    a_v, a_w = _accelerations(P, tau_l, tau_r)
    assert a_v == pytest.approx(0.01 + 2.0 * 0.05)
    assert a_w == pytest.approx(-0.02 + 3.0 * 0.1)


def test_on_reference_only_feed_forward() -> None:
    ref = LeaderReference(0.1, 0.05, 0.0, K45)
    tau_l, tau_r = leader_torques(P, EXP, ref, 0.1, 0.05, 2.0)
    assert tau_l == pytest.approx(-tau_r)  # pure yaw acceleration
    assert _accelerations(P, tau_l, tau_r)[1] == pytest.approx(K45)


def _track(
    cfg: LeaderConfig,
    t_end: float,
    v0: float,
    w0: float,
    limit_nm: float = 2.0,
    control_hz: float = 100.0,
    physics_hz: float = 1000.0,
) -> list[tuple[float, float, float, float, float]]:
    """The ideal eq. (3) vehicle under the tracker at control_hz (zero-order hold), integrated exactly at
    physics_hz. Returns (t, v - v_L, ω - ω_L, τ_L, τ_R) at every control tick."""
    v, w, t = v0, w0, 0.0
    sub = round(physics_hz / control_hz)
    h = 1.0 / physics_hz
    out = []
    for k in range(round(t_end * control_hz)):
        t = k / control_hz
        ref = leader_reference(cfg, t)
        tau_l, tau_r = leader_torques(P, cfg, ref, v, w, limit_nm)
        out.append((t, v - ref.v_mps, w - ref.omega_radps, tau_l, tau_r))
        a_v, a_w = _accelerations(P, tau_l, tau_r)
        for _ in range(sub):
            v += a_v * h
            w += a_w * h
    return out


def test_tracker_follows_the_eq45_ramp() -> None:
    trace = _track(EXP, 70.0, v0=0.0, w0=0.0)
    settled = [row for row in trace if row[0] >= 4.0]
    # Feed-forward: the ramps of ω_L (5-45 s) are followed without lag. The breakpoints fall on control ticks,
    # so even the zero-order hold is exact on the nominal model: v, ω at every tick are the reference's.
    assert max(abs(row[1]) for row in settled) < 1e-9  # 0.1 · 0.95^400 of the start-up is left at 4 s
    assert max(abs(row[2]) for row in settled) < 1e-12
    # The start from rest is the only effort of note: 0.1 m/s at k_v = 5 s⁻¹ is 0.5 m/s² -> 0.22 N·m a side.
    assert max(max(abs(row[3]), abs(row[4])) for row in trace) == pytest.approx(
        0.5 * 11.8 * 0.075 / 2, rel=1e-9
    )
    assert max(max(abs(row[3]), abs(row[4])) for row in settled) < 0.01


def test_tracker_error_decays_at_its_gain() -> None:
    cfg = LeaderConfig(profile="paper-simulation", v_mps=1.0, k_v_per_s=2.0, k_omega_per_s=4.0)
    trace = _track(cfg, 30.0, v0=0.4, w0=0.3, limit_nm=50.0)
    by_t = {round(row[0], 2): row for row in trace}
    # First-order decay e^(-k t) of each error (the 100 Hz hold makes it (1 - k/100)^(100 t)).
    assert by_t[1.0][1] == pytest.approx(-0.6 * (1 - 2.0 / 100) ** 100, rel=1e-6)
    assert by_t[1.0][2] == pytest.approx(0.3 * (1 - 4.0 / 100) ** 100, rel=1e-6)
    # The ramp of eq. (43) from 20 s on: no lag (0.3 · 0.96^500 of the start is left at 5 s).
    assert max(abs(row[2]) for row in trace if row[0] >= 5.0) < 1e-9


def test_saturation_keeps_every_wheel_within_the_limit() -> None:
    ref = LeaderReference(1.0, 1.0, 0.0, 0.0)
    tau_l, tau_r = leader_torques(P, EXP, ref, v_mps=0.0, omega_radps=-1.0, torque_limit_nm=0.3)
    assert max(abs(tau_l), abs(tau_r)) / 2 == pytest.approx(0.3)
    # The direction of τ is kept: the unsaturated pair, scaled.
    big_l, big_r = leader_torques(P, EXP, ref, v_mps=0.0, omega_radps=-1.0, torque_limit_nm=1e6)
    assert tau_l * big_r == pytest.approx(tau_r * big_l)
    assert leader_torques(P, EXP, ref, v_mps=math.nan, omega_radps=0.0, torque_limit_nm=2.0) == (0.0, 0.0)


def test_saturated_start_still_converges() -> None:
    trace = _track(SIM, 30.0, v0=0.0, w0=0.0, limit_nm=0.2)
    assert max(max(abs(row[3]), abs(row[4])) / 2 for row in trace) <= 0.2 + 1e-12
    assert abs(trace[-1][1]) < 1e-6
