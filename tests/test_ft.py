"""The comparison law (eq. 47 as the standard fixed-time sliding-mode law of the paper's ref. [12],
docs/design.md §4.7)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_ftppc import G, _rk4, err_of, jacobian, params, realised

from onboard.core.formation import FormationError
from onboard.core.ft import ft_step, init_ft
from onboard.core.ftppc import FtppcState, sliding_variable


def test_s_follows_the_fixed_time_reaching_law() -> None:
    """δ = 0, κ1 = 0: Ṡ = -α_f S^(m_f/n_f) - β_f S^(p_f/q_f) (sign-aware), with the FT's own ψ."""
    p = params(mode="paper", kind="ft", kappa1=0.0, torque_limit_nm=1e9)
    x0 = (0.6, -0.8, 0.05, 0.1)
    state = init_ft(p, 0.0, err_of(x0))

    def s_dot(t: float, s):  # type: ignore[no-untyped-def]
        return tuple(
            -p.ft_alpha_f * math.copysign(abs(a) ** p.ft_e_mf, a)
            - p.ft_beta_f * math.copysign(abs(a) ** p.ft_e_pf, a)
            for a in s
        )

    def plant(t: float, x):  # type: ignore[no-untyped-def]
        _, o = ft_step(p, state, t, 0.0, err_of(x))
        ax, ay = realised(o)
        return (x[2], x[3], ax, ay)

    _, o = ft_step(p, state, 0.0, 0.0, err_of(x0))
    s = s0 = (o.s_x, o.s_y)
    assert s0[0] == pytest.approx(sliding_variable(p, 0.6, 0.05, p.ft_alpha, p.ft_beta))
    x, t, dt = x0, 0.0, 1e-3
    worst = 0.0
    for _ in range(3000):  # 3 s, before S reaches zero (finite-time: not Lipschitz there)
        x = _rk4(plant, t, x, dt)
        s = _rk4(s_dot, t, s, dt)
        t += dt
        _, o = ft_step(p, state, t, 0.0, err_of(x))
        worst = max(worst, abs(o.s_x - s[0]), abs(o.s_y - s[1]))
    assert abs(s[0]) < 0.7 * abs(s0[0])
    assert worst < 1e-4, worst  # measured 2e-5 (η̇_x passes 0, where the law is not Lipschitz)


def test_funnel_values_are_reported_but_not_used() -> None:
    p = params(kind="ft")
    e = err_of((0.3, -0.2, 0.05, 0.02))
    _, o = ft_step(p, init_ft(p, 0.0, e), 10.0, 0.01, e)
    assert o.rho == pytest.approx(0.63 * math.exp(-0.6) + 0.07)
    assert o.xi_x == pytest.approx(o.s_x / (o.rho * p.k_s))
    # beyond the funnel the FT law neither clips nor changes: ξ is reported as it is
    e_far = err_of((3.0, -0.2, 0.0, 0.0))
    _, o_far = ft_step(p, init_ft(p, 0.0, e_far), 0.0, 0.01, e_far)
    assert o_far.xi_x > 1.0 and not o_far.xi_clipped


@settings(max_examples=300, deadline=None)
@given(
    eta=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    deta=st.tuples(st.one_of(st.just(0.0), st.floats(-50, 50)), st.one_of(st.just(0.0), st.floats(-50, 50))),
    theta=st.floats(-10, 10),
    mode=st.sampled_from(["paper", "robust"]),
)
def test_ft_never_nan(eta, deta, theta, mode) -> None:  # type: ignore[no-untyped-def]
    p = params(kind="ft", mode=mode)
    e = FormationError(eta[0], eta[1], deta[0], deta[1], G[0], G[1], *jacobian(theta), 0.0, 0.0)
    s1, o = ft_step(p, FtppcState.fresh(p), 1.0, 0.01, e)
    assert o.ok and all(math.isfinite(getattr(o, n)) for n in o.__dataclass_fields__ if n != "wheels")
    assert math.isfinite(s1.delta_hat_x) and math.isfinite(s1.delta_hat_y)


def test_ft_closed_loop_converges_with_a_disturbance() -> None:
    p = params(kind="ft", mode="paper")
    x = [0.399, 0.3, 0.0, 0.0]
    dt = 0.01
    s = FtppcState.fresh(p)
    for n in range(6000):
        s, o = ft_step(p, s, n * dt, dt, err_of(tuple(x)))  # type: ignore[arg-type]
        ax, ay = realised(o)
        ax, ay = ax + 0.05, ay - 0.05
        x = [
            x[0] + dt * x[2] + dt * dt / 2 * ax,
            x[1] + dt * x[3] + dt * dt / 2 * ay,
            x[2] + dt * ax,
            x[3] + dt * ay,
        ]
    assert abs(x[0]) < 0.1 and abs(x[1]) < 0.1


def test_ft_uses_its_own_psi_gains() -> None:
    p = params(kind="ft")
    e = err_of((0.3, -0.2, 0.05, 0.02))
    _, o1 = ft_step(p, init_ft(p, 0.0, e), 0.0, 0.0, e)
    _, o2 = ft_step(replace(p, ft_alpha=0.5), init_ft(p, 0.0, e), 0.0, 0.0, e)
    assert o1.s_x != o2.s_x
