"""The FT-PPC law (eq. 10, 15-20), Remark 5 (docs/design.md §4.6) and its numerics.

Closed-loop checks use an ideal double integrator η̈ = g + J τ (+ δ), exactly the model the controller is
designed on, so the design ODE of the sliding variable can be checked to integration accuracy.
"""

from __future__ import annotations

import functools
import math
from dataclasses import MISSING, fields, replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.core.adaptation import sat
from onboard.core.config import ControllerConfig, FleetConfig, parse_fleet
from onboard.core.formation import Formation, FormationError, formation_error, initial_states
from onboard.core.ftppc import (
    DELTA_HAT_CAP,
    XI_MARGIN,
    FtppcParams,
    FtppcState,
    InitialConditionError,
    ftppc_step,
    funnel,
    init_ftppc,
    sliding_variable,
)
from onboard.core.model import VehicleParams
from onboard.fleetfile import load_scenario


@functools.cache
def _base_params(scenario: str) -> FtppcParams:
    return FtppcParams.from_config(load_scenario(scenario))


def params(scenario: str = "paper-experiment", **kw: object) -> FtppcParams:
    return replace(_base_params(scenario), **kw)  # type: ignore[arg-type]


VEH = VehicleParams()
_FLEET: dict[str, object] = {
    "name": "pair",
    "robots": [
        {"id": 0, "role": "leader", "initial_pose": [0, 0, 0]},
        {"id": 1, "role": "follower", "initial_pose": [-1, 0, 0]},
    ],
    "shape": {"slots": {0: [0, 0], 1: [-1, 0]}, "edges": [[0, 1]]},
}


def jacobian(theta: float, veh: VehicleParams = VEH) -> tuple[float, float, float, float]:
    c, s = math.cos(theta), math.sin(theta)
    iz, m = veh.inertia_kgm2, veh.mass_kg
    hlm = veh.head_offset_m * veh.half_track_m * m
    k = 1.0 / (iz * m * veh.wheel_radius_m)
    return ((iz * c + hlm * s) * k, (iz * c - hlm * s) * k, (iz * s - hlm * c) * k, (iz * s + hlm * c) * k)


G = (0.3, -0.2)
J = jacobian(0.4)


def err_of(x: tuple[float, float, float, float], g: tuple[float, float] = G) -> FormationError:
    return FormationError(x[0], x[1], x[2], x[3], g[0], g[1], *J, 0.0, 0.0)


def realised(o, g=G) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """η̈ = g + J τ with the torques the controller actually commands."""
    return g[0] + J[0] * o.tau_l + J[1] * o.tau_r, g[1] + J[2] * o.tau_l + J[3] * o.tau_r


# --- parameters ---------------------------------------------------------------------------------------


def test_from_config_derives_the_exponents() -> None:
    p = params()
    assert p.e_c == pytest.approx(46 / 45)
    assert p.e_cm1 == pytest.approx(1 / 45)
    assert p.e_qp == pytest.approx(9 / 7)
    assert p.e_r == pytest.approx(2 / 7)
    assert p.e_1mr == pytest.approx(5 / 7)
    assert p.mu_threshold == pytest.approx(0.01**3.5)
    assert (p.alpha, p.beta, p.k_xi, p.k_s) == (0.1, 0.15, 0.2, 0.8)
    assert (p.rho0_m, p.rho_inf_m, p.k_rho_per_s, p.k_eta) == (0.7, 0.07, 0.06, 1.2)


def test_params_have_no_defaults_of_their_own() -> None:
    """Every field is the fleet file's (whose schema has the defaults and ranges, checked there once) or
    derived from it: a default here would be a second one, as delta_hat_max 1.0 vs 0.1 and dead_zone_xi 0.0
    vs 0.3 once were (tests/test_config.py checks the whole core)."""
    assert [
        f.name for f in fields(FtppcParams) if f.default is not MISSING or f.default_factory is not MISSING
    ] == []
    odd = {"m_s": 13, "n_s": 7, "p_s": 5, "q_s": 7, "ft_m_f": 11, "ft_n_f": 9, "ft_p_f": 3, "ft_q_f": 5}
    floats = {f.name: 0.5 + 0.01 * k for k, f in enumerate(fields(ControllerConfig)) if f.type == "float"}
    ctrl = {**floats, **odd, "kind": "ft", "mode": "paper", "frame": "literal", "strict_initial": True}
    funnel = {"rho0_m": 0.8, "rho_inf_m": 0.05, "k_rho_per_s": 0.1, "k_eta": 1.5}
    cfg = parse_fleet({**_FLEET, "controller": ctrl, "funnel": funnel})
    p = FtppcParams.from_config(cfg)
    same = {f.name for f in fields(FtppcParams)} & ({f.name for f in fields(ControllerConfig)} | set(funnel))
    assert len(same) == 30
    for name in same:
        section = cfg.funnel if name in funnel else cfg.controller
        assert getattr(p, name) == getattr(section, name), name
    assert (p.e_c, p.e_qp, p.e_r) == pytest.approx((8 / 7, 7 / 5, 2 / 5))
    assert (p.ft_e_mf, p.ft_e_pf) == pytest.approx(
        (11 / 9, 3 / 5)
    )  # the comparison law's exponents are settable (47)
    assert p.mu_threshold == pytest.approx(cfg.controller.sigma ** (5 / 2))
    assert (p.xi_margin, p.delta_hat_cap) == (XI_MARGIN, DELTA_HAT_CAP)


def test_funnel_eq10() -> None:
    p = params()
    assert funnel(p, 5.0, 5.0) == pytest.approx((0.7, -0.06 * 0.63))
    rho, drho = funnel(p, 15.0, 5.0)
    assert rho == pytest.approx(0.63 * math.exp(-0.6) + 0.07)
    assert drho == pytest.approx(-0.06 * 0.63 * math.exp(-0.6))
    assert funnel(p, 0.0, 5.0)[0] == pytest.approx(0.7)  # before the start: ρ0


def test_sliding_variable_is_sign_aware() -> None:
    p = params()
    # S = η + (ψ η̇)^(9/7), ψ = 1/(α |η|^(46/45) + β): odd in (η, η̇) together, real for negative arguments
    for eta, deta in ((0.3, -0.2), (-0.3, 0.2), (0.0, -1.0), (-2.0, -0.5)):
        s = sliding_variable(p, eta, deta, p.alpha, p.beta)
        psi = 1.0 / (p.alpha * abs(eta) ** (46 / 45) + p.beta)
        assert s == pytest.approx(eta + math.copysign(abs(psi * deta) ** (9 / 7), deta))
        assert sliding_variable(p, -eta, -deta, p.alpha, p.beta) == pytest.approx(-s)


# --- the closed loop follows the design ODE -------------------------------------------------------------


def _rk4(f, t, x, dt):  # type: ignore[no-untyped-def]
    """Classical RK4 for ẋ = f(t, x)."""
    k1 = f(t, x)
    k2 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(x, k1, strict=True)))
    k3 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(x, k2, strict=True)))
    k4 = f(t + dt, tuple(a + dt * b for a, b in zip(x, k3, strict=True)))
    return tuple(
        a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
    )


@pytest.mark.parametrize("scenario", ["paper-experiment", "paper-simulation"])
def test_xi_follows_the_design_ode_with_delta_zero_and_kappa1_zero(scenario: str) -> None:
    """ξ̇ = -k_ξ k_η² ξ / ((1-ξ)(ξ+k_η)) for η̈ = g + u, δ = 0, κ1 = 0 (so δ̂ ≡ 0), μ = 1 (|η̇| large)."""
    p = params(scenario, mode="paper", kappa1=0.0, torque_limit_nm=1e9)
    scale = p.rho0_m / 0.7
    x0 = (0.3 * scale, -0.5 * scale, 0.05 * scale, 0.1 * scale)
    state = init_ftppc(p, 0.0, err_of(x0))  # in the simulation's funnel, Remark 5 enlarges k_s_y: fine too
    kk, ke = p.k_xi * p.k_eta**2, p.k_eta

    def xi_dot(t: float, z):  # type: ignore[no-untyped-def]
        return tuple(-kk * a / ((1 - a) * (a + ke)) for a in z)

    def plant(t: float, x):  # type: ignore[no-untyped-def]
        _, o = ftppc_step(p, state, t, 0.0, err_of(x))
        ax, ay = realised(o)
        return (x[2], x[3], ax, ay)

    _, o = ftppc_step(p, state, 0.0, 0.0, err_of(x0))
    xi = xi0 = (o.xi_x, o.xi_y)
    assert 0.5 < abs(xi[0]) < 1.0 and 0.1 < abs(xi[1]) < p.k_eta  # far from zero, inside the funnel
    x, t, dt = x0, 0.0, 2e-3
    worst = [0.0, 0.0]
    for _ in range(5000):  # 10 s
        x = _rk4(plant, t, x, dt)
        xi = _rk4(xi_dot, t, xi, dt)
        t += dt
        _, o = ftppc_step(p, state, t, 0.0, err_of(x))
        assert o.mu_x == 1.0 and o.mu_y == 1.0
        worst = [max(worst[0], abs(o.xi_x - xi[0])), max(worst[1], abs(o.xi_y - xi[1]))]
    # the x-axis passes η̇ = 0 once (the law is not Lipschitz there, RK4 loses order; measured 3e-5);
    # the y-axis does not (measured 3e-15)
    assert worst[0] < 1e-4 and worst[1] < 1e-10, worst
    assert abs(o.xi_x) < 0.8 * abs(xi0[0]) and abs(o.xi_y) < 0.8 * abs(xi0[1])  # it converges


# --- Remark 5 (docs/design.md §4.6) -------------------------------------------------------------------------


def _scenario_errors(name: str) -> tuple[FleetConfig, dict[int, FormationError]]:
    cfg = load_scenario(name)
    f = Formation.from_config(cfg)
    sts = initial_states(cfg, f)
    return cfg, {i: formation_error(f, i, sts[i], sts) for i in f.followers}


def test_remark5_enlarges_k_s_for_the_paper_simulation_start() -> None:
    cfg, errs = _scenario_errors("paper-simulation")
    p = FtppcParams.from_config(cfg)
    assert p.k_s == 0.5
    enlarged = []
    for i, e in errs.items():
        st0 = init_ftppc(p, 0.0, e)
        for axis, eta, deta, k_s in (
            ("x", e.eta_x, e.eta_dot_x, st0.k_s_x),
            ("y", e.eta_y, e.eta_dot_y, st0.k_s_y),
        ):
            s0 = sliding_variable(p, eta, deta, p.alpha, p.beta)
            xi_nominal = s0 / (p.rho0_m * p.k_s)
            xi0 = s0 / (p.rho0_m * k_s)
            assert -p.k_eta < xi0 < 1.0
            if -p.k_eta < xi_nominal < 1.0:
                assert k_s == p.k_s
            else:
                enlarged.append((i, axis))
                assert k_s > p.k_s
                assert xi0 == pytest.approx(0.9 if xi_nominal >= 1 else -0.9 * p.k_eta)
        _, out = ftppc_step(p, st0, 0.0, 0.01, e)
        assert -p.k_eta < out.xi_x < 1 and -p.k_eta < out.xi_y < 1 and not out.xi_clipped
        assert (out.k_s_x, out.k_s_y) == (st0.k_s_x, st0.k_s_y)
    # followers 2 and 3 start with S_x(0) beyond k_s ρ0 = 3 m (docs/design.md §4.6: "for some axes")
    assert enlarged == [(2, "x"), (3, "x")]
    st2 = init_ftppc(p, 0.0, errs[2])
    assert len(st2.notes) == 1 and "k_s enlarged" in st2.notes[0]
    with pytest.raises(InitialConditionError, match="outside"):
        init_ftppc(replace(p, strict_initial=True), 0.0, errs[2])


def test_remark5_leaves_the_paper_experiment_alone() -> None:
    cfg, errs = _scenario_errors("paper-experiment")
    p = FtppcParams.from_config(cfg)
    for e in errs.values():
        st0 = init_ftppc(replace(p, strict_initial=True), 0.0, e)
        assert (st0.k_s_x, st0.k_s_y, st0.notes) == (0.8, 0.8, ())


def test_remark5_lower_bound_and_uninitialised_first_step() -> None:
    p = params()
    e = err_of((-1.5, 0.0, 0.0, 0.0))  # S = η = -1.5 < -k_η k_s ρ0 = -0.672
    _, out = ftppc_step(p, FtppcState.fresh(p), 3.0, 0.01, e)
    assert out.xi_x == pytest.approx(-0.9 * p.k_eta)
    assert out.k_s_x == pytest.approx(-1.5 / (0.7 * -0.9 * 1.2))
    assert out.rho == pytest.approx(p.rho0_m)  # t0 is the first step's time
    st1, _ = ftppc_step(p, FtppcState.fresh(p), 3.0, 0.01, e)
    assert st1.initialised and st1.t0_s == 3.0
    assert any("eta(0)" in n for n in st1.notes)  # η(0) is outside its own funnel too: noted


# --- numerics -------------------------------------------------------------------------------------------


def test_mu_region_and_eta_dot_exactly_zero() -> None:
    p = params(mode="paper")
    st0 = init_ftppc(p, 0.0, err_of((0.2, -0.1, 0.0, 0.0)))
    _, o = ftppc_step(p, st0, 0.0, 0.01, err_of((0.2, -0.1, 0.0, 0.0)))
    assert o.mu_x == 0.0 and o.zeta_x == 0.0 and o.ok and math.isfinite(o.u_x)
    # continuity of u across the σ-region's edge |η̇| = σ^(p/(q-p)) (Remark 4: no singularity, no jump)
    th = p.mu_threshold
    _, lo = ftppc_step(p, st0, 1.0, 0.0, err_of((0.2, -0.1, th * (1 - 1e-9), 0.0)))
    _, hi = ftppc_step(p, st0, 1.0, 0.0, err_of((0.2, -0.1, th * (1 + 1e-9), 0.0)))
    assert lo.mu_x == pytest.approx(1.0, rel=1e-6) and hi.mu_x == 1.0
    assert lo.u_x == pytest.approx(hi.u_x, rel=1e-6)
    # and towards η̇ = 0 from inside the region u converges to its value at 0
    _, tiny = ftppc_step(p, st0, 1.0, 0.0, err_of((0.2, -0.1, 1e-300, 0.0)))
    _, zero = ftppc_step(p, st0, 1.0, 0.0, err_of((0.2, -0.1, 0.0, 0.0)))
    assert tiny.u_x == pytest.approx(zero.u_x, rel=1e-9)


def test_xi_at_the_barrier_is_clipped_counted_and_finite() -> None:
    p = params(mode="paper")
    st0 = init_ftppc(p, 0.0, err_of((0.0, 0.0, 0.0, 0.0)))
    for eta in (p.rho0_m * p.k_s, 10.0, -p.k_eta * p.rho0_m * p.k_s, -10.0):
        st1, o = ftppc_step(p, st0, 0.0, 0.01, err_of((eta, 0.0, 0.0, 0.0)))
        assert o.xi_clipped and st1.xi_clips == 1
        assert -p.k_eta < o.xi_x < 1.0
        assert o.ok and o.saturated and all(math.isfinite(v) for v in (o.u_x, o.tau_l, o.tau_r))
        assert math.isfinite(st1.delta_hat_x)


def test_non_finite_input_gives_zero_torque_and_keeps_the_state() -> None:
    p = params()
    st0 = init_ftppc(p, 0.0, err_of((0.1, 0.1, 0.0, 0.0)))
    st1, o = ftppc_step(p, st0, 0.5, 0.01, err_of((math.nan, 0.1, 0.0, 0.0)))
    assert not o.ok and (o.tau_l, o.tau_r) == (0.0, 0.0) and st1 == st0
    st1, o = ftppc_step(p, st0, 0.5, 0.01, err_of((0.1, 0.1, math.inf, 0.0)))
    assert not o.ok and (o.tau_l, o.tau_r) == (0.0, 0.0) and st1 == st0


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=400, deadline=None)
@given(
    eta=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    deta=st.tuples(
        st.one_of(st.just(0.0), st.floats(-1e-6, 1e-6), st.floats(-50, 50)),
        st.one_of(st.just(0.0), st.floats(-1e-6, 1e-6), st.floats(-50, 50)),
    ),
    g=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    theta=st.floats(-10, 10),
    t=st.floats(0, 1e4),
    dhat=st.floats(0, 1e6),
    mode=st.sampled_from(["paper", "robust"]),
    scenario=st.sampled_from(["paper-experiment", "paper-simulation"]),
)
def test_never_nan_and_torques_within_limits(eta, deta, g, theta, t, dhat, mode, scenario) -> None:  # type: ignore[no-untyped-def]
    p = params(scenario, mode=mode)
    jac = jacobian(theta)
    e = FormationError(eta[0], eta[1], deta[0], deta[1], g[0], g[1], *jac, 0.1, -0.1)
    st0 = replace(FtppcState.fresh(p), delta_hat_x=dhat, delta_hat_y=dhat, initialised=True)
    st1, o = ftppc_step(p, st0, t, 0.01, e)
    values = [getattr(o, n) for n in o.__dataclass_fields__ if n != "wheels"]
    assert all(math.isfinite(v) for v in values), o
    assert o.ok
    w = o.wheels
    assert max(abs(w.fl_nm), abs(w.rl_nm), abs(w.fr_nm), abs(w.rr_nm)) <= p.torque_limit_nm * (1 + 1e-12)
    assert -p.k_eta < o.xi_x < 1.0 and -p.k_eta < o.xi_y < 1.0
    assert 0.0 <= st1.delta_hat_x <= (p.delta_hat_max if mode == "robust" else p.delta_hat_cap)
    assert math.isfinite(st1.delta_hat_y)
    # u = J τ_raw: the inversion is exact (to rounding of the terms' size)
    for a, b, u in ((jac[0], jac[1], o.u_x), (jac[2], jac[3], o.u_y)):
        terms = abs(a * o.tau_l_raw) + abs(b * o.tau_r_raw)
        assert abs(a * o.tau_l_raw + b * o.tau_r_raw - u) <= 1e-12 * terms + 1e-300


# --- the adaptive law (20) ------------------------------------------------------------------------------


def test_delta_hat_decay_is_the_exact_solution_of_the_cubic_term() -> None:
    """With ζ2 = 0 (η̇ = 0, μ-region), (20) is δ̂̇ = -κ2 δ̂³: δ̂(t) = δ̂0 / sqrt(1 + 2 κ2 δ̂0² t)."""
    p = params(mode="paper")
    st0 = replace(init_ftppc(p, 0.0, err_of((0.1, 0.1, 0.0, 0.0))), delta_hat_x=3.0, delta_hat_y=0.0)
    s = st0
    for k in range(100):
        s, _ = ftppc_step(p, s, 0.1 * k, 0.1, err_of((0.1, 0.1, 0.0, 0.0)))
    assert s.delta_hat_x == pytest.approx(3.0 / math.sqrt(1 + 2 * 0.05 * 9.0 * 10.0), rel=1e-12)
    assert s.delta_hat_y == 0.0


def test_delta_hat_grows_by_kappa1_zeta_sat_zeta() -> None:
    p = params(mode="paper", kappa2=0.0)
    e = err_of((0.3, -0.2, 0.05, 0.02))
    st0 = init_ftppc(p, 0.0, e)
    st1, o = ftppc_step(p, st0, 0.0, 0.01, e)
    assert o.zeta_x != 0.0
    assert st1.delta_hat_x == pytest.approx(0.01 * p.kappa1 * o.zeta_x * sat(p, o.zeta_x))
    assert st1.delta_hat_y == pytest.approx(0.01 * p.kappa1 * o.zeta_y * sat(p, o.zeta_y))


def test_robust_mode_projects_leaks_and_freezes_when_saturated() -> None:
    p = params(mode="robust", kappa1=1e6, kappa2=0.0, leakage_per_s=0.5, delta_hat_max=0.4)
    e = err_of((0.3, -0.2, 0.05, 0.02))
    st0 = init_ftppc(p, 0.0, e)
    st1, o = ftppc_step(p, st0, 0.0, 0.01, e)
    assert not o.saturated and st1.delta_hat_x == 0.4  # projected onto [0, delta_hat_max]
    # ζ2 = 0: pure leakage, δ̂ e^(-λ dt)
    ez = err_of((0.3, -0.2, 0.0, 0.0))
    st2, _ = ftppc_step(p, st1, 0.0, 0.01, ez)
    assert st2.delta_hat_x == pytest.approx(0.4 * math.exp(-0.005))
    # saturated torques: no growth (anti-windup), only leakage
    big = err_of((0.3, -0.2, 5.0, 5.0), g=(80.0, 80.0))
    st3, o3 = ftppc_step(p, st2, 0.0, 0.01, big)
    assert o3.saturated and st3.delta_hat_x == pytest.approx(st2.delta_hat_x * math.exp(-0.005))


# --- closed loop at the control rate, with a disturbance --------------------------------------------------


@pytest.mark.parametrize("mode", ["paper", "robust"])
@pytest.mark.parametrize(
    ("scenario", "x0", "duration"),
    [
        ("paper-experiment", (0.399, 0.3, 0.0, 0.0), 60.0),
        ("paper-experiment", (-0.481, 0.15, 0.0, 0.0), 60.0),
        ("paper-simulation", (5.651, 1.949, -0.718, -0.103), 200.0),
    ],
)
def test_discrete_closed_loop_stays_in_the_funnel_with_a_disturbance(
    mode: str, scenario: str, x0: tuple[float, float, float, float], duration: float
) -> None:
    """100 Hz, zero-order hold, exact double integrator η̈ = g + J τ + δ with constant δ = (0.05, -0.05).

    Robust mode without its dead-zone and with a wide projection bound here (leakage, projection,
    anti-windup); the defaults (dead-zone 0.3, δ̂ ≤ 0.1) trade this steady-state accuracy for noise
    robustness and are tested in tests/test_adaptation.py."""
    p = params(scenario, mode=mode, dead_zone_xi=0.0, delta_hat_max=1.0)
    x = list(x0)
    dt = 0.01
    delta = (0.05, -0.05)
    s = FtppcState.fresh(p)
    for n in range(int(duration / dt)):
        s, o = ftppc_step(p, s, n * dt, dt, err_of(tuple(x)))  # type: ignore[arg-type]
        assert not o.xi_clipped and not o.saturated
        # η itself in its funnel (9)
        assert -p.k_eta * o.rho < x[0] < o.rho and -p.k_eta * o.rho < x[1] < o.rho
        ax, ay = realised(o)
        ax += delta[0]
        ay += delta[1]
        x = [
            x[0] + dt * x[2] + dt * dt / 2 * ax,
            x[1] + dt * x[3] + dt * dt / 2 * ay,
            x[2] + dt * ax,
            x[3] + dt * ay,
        ]
    assert abs(x[0]) < 0.25 * p.rho_inf_m and abs(x[1]) < 0.25 * p.rho_inf_m
    assert s.xi_clips == 0


# --- the whole fleet on the exact vehicle dynamics ------------------------------------------------------


RK4_HZ = 200.0
"""The rate of :func:`_fleet_run`'s RK4 steps of the vehicle dynamics. At 500 Hz its four runs took 2.5 times
the CPU and gave the same figures to 1e-5 (edge ratios, barrier clips, saturations, the leader's margin)."""


def _fleet_run(scenario: str, rate_hz: float, frame: str, mode: str) -> dict[str, object]:
    """Followers under the controller at rate_hz (zero-order hold), the vehicle dynamics (eq. 1, 3) by RK4 at
    ``RK4_HZ``, the leader following its reference (v_L, ω_L) exactly; neighbour states one tick old."""
    from test_formation import Body, rk4, state

    from onboard.core.formation import formation_frame
    from onboard.core.leader import leader_reference

    cfg = load_scenario(scenario)
    cfg = replace(cfg, controller=replace(cfg.controller, frame=frame, mode=mode))  # type: ignore[arg-type]
    f = Formation.from_config(cfg)
    p = FtppcParams.from_config(cfg)
    veh = cfg.vehicle
    pub = initial_states(cfg, f)
    bodies = {}
    for k, s in pub.items():
        c = s.centroid(veh.head_offset_m)
        bodies[k] = Body(
            c.x_m, c.y_m, c.yaw_rad, s.v_mps, s.omega_radps, s.frame_yaw_rad, s.frame_omega_radps
        )
    states = {i: FtppcState.fresh(p) for i in f.followers}
    dt = 1.0 / rate_hz
    sub = round(RK4_HZ / rate_hz)
    breaches = clips = sats = 0
    behind_margin = math.inf  # min over time of how far every follower is behind the leader (its frame)
    for n in range(int(cfg.duration_s * rate_hz)):
        t = n * dt
        ref = leader_reference(cfg.leader, t)
        bodies[f.leader_id] = replace(bodies[f.leader_id], v=ref.v_mps, w=ref.omega_radps)
        cur = {}
        for k in f.topo_order:
            s = state(bodies[k], veh)
            th_f, w_f = formation_frame(f, k, s, pub)
            cur[k] = replace(s, frame_yaw_rad=th_f, frame_omega_radps=w_f)
        lead = cur[f.leader_id]
        for i in f.followers:
            states[i], o = ftppc_step(p, states[i], t, dt, formation_error(f, i, cur[i], pub, p.frame))
            breaches += not (-p.k_eta * o.rho < o.eta_x < o.rho and -p.k_eta * o.rho < o.eta_y < o.rho)
            clips += o.xi_clipped
            sats += o.saturated
            bodies[i] = replace(bodies[i], tau_l=o.tau_l, tau_r=o.tau_r)
            ahead = math.cos(lead.yaw_rad) * (lead.x_m - cur[i].x_m) + math.sin(lead.yaw_rad) * (
                lead.y_m - cur[i].y_m
            )
            behind_margin = min(behind_margin, ahead)
        pub = cur
        bodies = {k: rk4(b, veh, dt, sub) for k, b in bodies.items()}
    ratios = {
        (e.j, e.i): math.hypot(pub[e.i].x_m - pub[e.j].x_m, pub[e.i].y_m - pub[e.j].y_m) / e.d_m
        for e in f.edges
    }
    return {
        "breaches": breaches,
        "clips": clips,
        "sats": sats,
        "ratios": ratios,
        "behind_margin": behind_margin,
        "turn_deg": math.degrees(pub[f.leader_id].yaw_rad),
        "xi_clips": sum(s.xi_clips for s in states.values()),
    }


@pytest.mark.parametrize("mode", ["paper", "robust"])
def test_paper_experiment_fleet_keeps_funnels_and_shape(mode: str) -> None:
    r = _fleet_run("paper-experiment", 100.0, "formation", mode)
    assert r["breaches"] == 0 and r["clips"] == 0 and r["sats"] == 0
    assert all(abs(q - 1.0) < 0.005 for q in r["ratios"].values()), r["ratios"]  # type: ignore[attr-defined]
    assert r["behind_margin"] > 0.3  # the leader stays in front (Definition 2)
    assert r["turn_deg"] == pytest.approx(400 * 0.00129 * 180, abs=0.5)  # the whole 92.9° turn was made


@pytest.mark.slow
def test_paper_simulation_fleet_formation_frame_vs_literal() -> None:
    """470 s of the paper's simulation at 50 Hz: the formation frame holds the rhombus, eq. (5) read
    literally (a rigid turn looks like a deformation to it) ends visibly deformed and hits the barrier."""
    ff = _fleet_run("paper-simulation", 50.0, "formation", "paper")
    assert ff["breaches"] == 0 and ff["clips"] == 0 and ff["sats"] == 0
    assert all(abs(q - 1.0) < 0.005 for q in ff["ratios"].values()), ff["ratios"]  # type: ignore[attr-defined]
    assert ff["behind_margin"] > 2.0  # follower 2 starts 3 m behind the leader
    lit = _fleet_run("paper-simulation", 50.0, "literal", "paper")
    assert max(abs(q - 1.0) for q in lit["ratios"].values()) > 0.05, lit["ratios"]  # type: ignore[attr-defined]
    assert lit["clips"] > 0


def test_real_powers_design_4_4() -> None:
    from onboard.core.powers import is_odd_function, odd_ratio, spow

    assert spow(-8.0, 1 / 3) == pytest.approx(-2.0)
    assert spow(0.0, 5 / 7) == 0.0
    assert odd_ratio(92, 90) == odd_ratio(46, 45)
    assert not is_odd_function(odd_ratio(46, 45)) and is_odd_function(odd_ratio(9, 7))
    assert not is_odd_function(odd_ratio(2, 7)) and is_odd_function(odd_ratio(1, 45))
    with pytest.raises(ValueError, match="not real"):
        odd_ratio(1, 2)
