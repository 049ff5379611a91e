"""The comparison controller "FT" of the paper's Section V-B, eq. (47): fixed-time sliding mode, no funnel.

Eq. (47) is not well-defined as printed (its c3 mixes ψ^(-q/p) with η̇^(1-q/p) and uses ζ_i1 of the funnel
law; docs/design.md §4.7), so this is the standard nonsingular fixed-time sliding-mode law of its reference
[12], on the same manifold (15) and with the same adaptive term as the FT-PPC:

    ψ   = (α_ft η^(m/n - p/q) + β_ft)^(-1)                  (α_ft, β_ft = ControllerConfig.ft_alpha, ft_beta)
    S   = η + (ψ η̇)^(q/p)
    ζ   = (q/p)(ψ η̇)^(q/p-1) ψ S                            (the ∂V/∂δ̂ weight of V = S²/2 + δ̃²/(2κ1))
    c1  = ψ (g + δ̂ sat(ζ))
    c2  = -α_ft (m/n - p/q) η^(m/n-p/q-1) (ψ η̇)²
    c3  = [(q/p)(ψ η̇)^(q/p-1)]^(-1) [η̇ + μ (α_f S^(m_f/n_f) + β_f S^(p_f/q_f))]
    u   = -ψ^(-1) (c1 + c2 + c3)
    δ̂̇  = κ1 ζ sat(ζ) - κ2 δ̂³

with μ of (18) and sat of Lemma 3 (:mod:`.adaptation`). In closed loop with δ = δ̂ = 0 and μ = 1 this gives
the fixed-time reaching law Ṡ = -α_f S^(m_f/n_f) - β_f S^(p_f/q_f) (m_f/n_f > 1 > p_f/q_f, odd ratios,
sign-aware powers).
α_f, β_f, m_f/n_f, p_f/q_f are not given by the paper: defaults 0.3, 0.3, 9/7, 5/7 (the fleet file's
controller.ft_alpha_f, ft_beta_f, ft_m_f, ft_n_f, ft_p_f, ft_q_f).
The singularity at η̇ = 0 is removed as in :mod:`.ftppc`. δ̂ is advanced by the same adaptive law as the
FT-PPC's, (20) or in mode ``robust`` its robust modification (:mod:`.adaptation`, through
:func:`.ftppc.finish_step`). Registered as the follower law ``ft`` (:mod:`.laws`).

The funnel values (ρ, ρ̇, ξ = S/(ρ k_s) with the configured k_s, not clipped) are computed only for the
report: the FT law does not use them.
"""

from __future__ import annotations

import math

from onboard.core.adaptation import sat
from onboard.core.formation import FormationError
from onboard.core.ftppc import AxisResult, ControlOutput, FtppcParams, FtppcState, finish_step, funnel


def _ft_axis(
    P: FtppcParams, eta: float, deta: float, g: float, dhat: float, k_s: float, rho: float
) -> AxisResult:
    alpha = P.ft_alpha
    ae = abs(eta)
    psi = 1.0 / (alpha * ae**P.e_c + P.ft_beta)
    pd = psi * deta
    apd = abs(pd)
    s = eta + math.copysign(apd**P.e_qp, pd)
    adeta = abs(deta)
    r = adeta**P.e_r
    if adeta > P.mu_threshold:
        mu = 1.0
        w = 1.0 / r
    else:
        mu = r / P.sigma
        w = 1.0 / P.sigma
    inv_lead = 1.0 / (P.e_qp * psi**P.e_r)
    a_s = abs(s)
    reach = math.copysign(P.ft_alpha_f * a_s**P.ft_e_mf + P.ft_beta_f * a_s**P.ft_e_pf, s)
    c3 = inv_lead * (math.copysign(adeta**P.e_1mr, deta) + w * reach)
    c2 = -alpha * P.e_c * math.copysign(ae**P.e_cm1, eta) * pd * pd
    zeta = P.e_qp * apd**P.e_r * psi * s
    u = -(g + dhat * sat(P, zeta)) - (c2 + c3) / psi
    return u, s, s / (rho * k_s), zeta, mu, False


def init_ft(params: FtppcParams, t_s: float, err: FormationError) -> FtppcState:
    """The FT law has no funnel to fit: δ̂(0) and t0 only (k_s stays as configured, for the report's ξ)."""
    return FtppcState(
        params.delta_hat0, params.delta_hat0, params.k_s, params.k_s, initialised=True, t0_s=t_s
    )


def ft_step(
    params: FtppcParams, state: FtppcState, t_s: float, dt_s: float, err: FormationError
) -> tuple[FtppcState, ControlOutput]:
    """One tick of the comparison law; same signature and output as :func:`onboard.core.ftppc.ftppc_step`."""
    if not state.initialised:
        state = init_ft(params, t_s, err)
    rho, rho_dot = funnel(params, t_s, state.t0_s)
    rx = _ft_axis(params, err.eta_x, err.eta_dot_x, err.g_x, state.delta_hat_x, state.k_s_x, rho)
    ry = _ft_axis(params, err.eta_y, err.eta_dot_y, err.g_y, state.delta_hat_y, state.k_s_y, rho)
    return finish_step(params, state, t_s, dt_s, err, rho, rho_dot, rx, ry)
