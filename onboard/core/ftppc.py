"""The distributed fixed-time prescribed-performance controller FT-PPC: paper Section III, eq. 10, 15-20.

Per follower i and axis a ∈ {x, y} (the index i, a is dropped below), from η, η̇, g, J (eq. 6-7, see
:mod:`onboard.core.formation`) at time t:

    ρ   = (ρ0 - ρ∞) e^(-k_ρ t') + ρ∞,  ρ̇ = -k_ρ (ρ0 - ρ∞) e^(-k_ρ t'),  t' = t - t0           (10)
    ψ   = (α η^(m/n - p/q) + β)^(-1)                                                           (15)
    S   = η + (ψ η̇)^(q/p)                                                                      (15)
    ξ   = S / (ρ k_s),  kept strictly inside (-k_η, 1)                                         (17)
    μ   = 1 if |η̇| > σ^(p/(q-p)), else η̇^(q/p-1) / σ                                          (18)
    B   = (1 - ξ)(ξ + k_η)
    ζ2  = (q/p)(ψ η̇)^(q/p-1) ψ k_η² ξ (k_η + ξ²) / (B³ k_s ρ)                                  (below 24)
    u1  = ψ (g + δ̂ sat(ζ2))                                                                    (19)
    u2  = [(q/p)(ψ η̇)^(q/p-1)]^(-1) [η̇ - μ k_s ξ (ρ̇ - k_ξ k_η² ρ / B)]                        (19)
    u3  = -α (m/n - p/q) η^(m/n-p/q-1) (ψ η̇)²                                                  (19)
    u   = -ψ^(-1) (u1 + u2 + u3)                                                               (19)
    δ̂̇  = κ1 ζ2 sat(ζ2) - κ2 δ̂³                                                                (20)
    sat(z) = k_sat z for |z| < 1/k_sat, sign(z) otherwise                                      (Lemma 3)

then τ = J⁻¹ u (side totals τ_L, τ_R), saturated per wheel and split front/rear (:mod:`.allocation`).
Powers are real and sign-aware (:mod:`.powers`, docs/design.md §4.4). With this law and δ = δ̂ = 0, μ = 1 the
closed loop obeys ξ̇ = -k_ξ k_η² ξ / ((1 - ξ)(ξ + k_η)).

Numerics:
- u2 is evaluated without the removable singularity at η̇ = 0 (Remark 4): its first term is
  (p/q) ψ^-(q/p-1) sign(η̇)|η̇|^(2 - q/p) and the factor μ / |η̇|^(q/p-1) equals 1/max(|η̇|^(q/p-1), σ),
  which is exactly (18): 1/|η̇|^(q/p-1) outside the σ-region, 1/σ inside.
- ξ is clipped to [-k_η + ε, 1 - ε] (ε = ``xi_margin``); every clip is counted in the state and flagged in
  the output (the funnel's barrier was reached: the paper's guarantee no longer holds).
- δ̂ (20) and sat (Lemma 3) are :mod:`.adaptation`'s (shared with :mod:`.ft`): an Euler step of the κ1
  term followed by the exact solution of δ̂̇ = -κ2 δ̂³, stable for any dt and never below 0 when δ̂(0) ≥ 0;
  a numeric cap ``delta_hat_cap`` (far above anything physical) keeps the state finite after a barrier hit.
- Non-finite inputs give zero torque and ``ok = False``; the state is then left unchanged.

Modes (ControllerConfig.mode):
- ``paper``: exactly the above.
- ``robust`` (docs/design.md §4.8): the adaptive law becomes δ̂̇ = κ1 ζ2 sat(ζ2) - κ2 δ̂³ - λ δ̂ (leakage λ =
  ``leakage_per_s``), δ̂ is projected onto [0, ``delta_hat_max``], and δ̂ does not grow while the torques are
  saturated (conditional integration, an anti-windup), with an optional dead-zone on ξ (``dead_zone_xi``):
  :mod:`onboard.core.adaptation`. The follower step adds feed-forward and neighbour extrapolation
  (:mod:`onboard.core.robot`); the law itself is otherwise as in ``paper``.

Initial conditions (Remark 5, docs/design.md §4.6): :func:`init_ftppc` computes ξ(0) per axis; where it is
outside (-k_η, 1) that axis's k_s is enlarged so that ξ(0) = ``xi0_target`` × the violated bound (0.9 by
default); the change is recorded in the state's ``notes``. ``strict_initial`` raises
:class:`InitialConditionError` instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from onboard.core.adaptation import adapt, sat
from onboard.core.allocation import saturate, split_sides
from onboard.core.formation import FormationError
from onboard.core.model import WheelTorques
from onboard.core.powers import odd_ratio, spow
from onboard.core.values import fast_frozen

if TYPE_CHECKING:
    from onboard.core.config import FleetConfig

XI_MARGIN = 1e-9
"""ε of the barrier guard: ξ is clipped to [-k_η + ε, 1 - ε] (a numeric guard, not a gain)."""
DELTA_HAT_CAP = 1e6
"""Mode ``paper``: δ̂ is capped here (far above anything physical) to stay finite after a barrier hit."""


class InitialConditionError(ValueError):
    """S(0) outside its funnel with ``strict_initial`` set (Remark 5)."""


@dataclass(frozen=True)
class FtppcParams:
    """Everything the FT-PPC (and the comparison law of :mod:`.ft`) needs, with derived exponents.

    Build with :meth:`from_config`: every field is the fleet file's (``controller`` and ``funnel``, same
    names; :class:`onboard.core.config.ControllerConfig` has the defaults and the ranges, and there is no
    default here) or derived from it. Exponents (all real, sign-aware, docs/design.md §4.4):
    e_c = m/n - p/q (even numerator: |η|^e_c), e_cm1 = e_c - 1 (odd), e_qp = q/p (odd),
    e_r = q/p - 1 (even), e_1mr = 2 - q/p (odd); mu_threshold = σ^(p/(q-p)) (18); ft_e_mf = m_f/n_f,
    ft_e_pf = p_f/q_f (47, from ``ft_m_f`` ... ``ft_q_f``). xi_margin, delta_hat_cap: the numeric guards
    :data:`XI_MARGIN`, :data:`DELTA_HAT_CAP`. These derived fields are computed by from_config:
    ``dataclasses.replace`` of m_s..q_s, sigma or ft_m_f..ft_q_f does not update them.
    """

    kind: Literal["ftppc", "ft"]
    mode: Literal["robust", "paper"]
    frame: Literal["formation", "literal"]
    m_s: int
    n_s: int
    p_s: int
    q_s: int
    alpha: float
    beta: float
    k_xi: float
    k_s: float
    kappa1: float
    kappa2: float
    sigma: float
    k_sat: float
    delta_hat0: float
    xi0_target: float
    strict_initial: bool
    torque_limit_nm: float
    rho0_m: float
    rho_inf_m: float
    k_rho_per_s: float
    k_eta: float
    e_c: float
    e_cm1: float
    e_qp: float
    e_r: float
    e_1mr: float
    mu_threshold: float
    xi_margin: float
    delta_hat_cap: float
    leakage_per_s: float
    delta_hat_max: float
    dead_zone_xi: float
    ft_alpha: float
    ft_beta: float
    ft_alpha_f: float
    ft_beta_f: float
    ft_e_mf: float
    ft_e_pf: float

    @staticmethod
    def from_config(cfg: FleetConfig) -> FtppcParams:
        """From the fleet file's controller and funnel sections, as :func:`onboard.core.config.parse_fleet`
        validated them (ranges, odd integers and the exponent conditions of eq. 15 and 47 are checked there,
        once, and not again here)."""
        c = cfg.controller
        fn = cfg.funnel
        m, n, p, q = c.m_s, c.n_s, c.p_s, c.q_s
        e_c = odd_ratio(m * q - p * n, n * q)
        e_qp = odd_ratio(q, p)
        e_r = odd_ratio(q - p, p)
        return FtppcParams(
            kind=c.kind,
            mode=c.mode,
            frame=c.frame,
            m_s=m,
            n_s=n,
            p_s=p,
            q_s=q,
            alpha=c.alpha,
            beta=c.beta,
            k_xi=c.k_xi,
            k_s=c.k_s,
            kappa1=c.kappa1,
            kappa2=c.kappa2,
            sigma=c.sigma,
            k_sat=c.k_sat,
            delta_hat0=c.delta_hat0,
            xi0_target=c.xi0_target,
            strict_initial=c.strict_initial,
            torque_limit_nm=c.torque_limit_nm,
            rho0_m=fn.rho0_m,
            rho_inf_m=fn.rho_inf_m,
            k_rho_per_s=fn.k_rho_per_s,
            k_eta=fn.k_eta,
            e_c=float(e_c),
            e_cm1=float(e_c - 1),
            e_qp=float(e_qp),
            e_r=float(e_r),
            e_1mr=float(1 - e_r),
            mu_threshold=c.sigma ** (p / (q - p)),
            xi_margin=XI_MARGIN,
            delta_hat_cap=DELTA_HAT_CAP,
            leakage_per_s=c.leakage_per_s,
            delta_hat_max=c.delta_hat_max,
            dead_zone_xi=c.dead_zone_xi,
            ft_alpha=c.ft_alpha,
            ft_beta=c.ft_beta,
            ft_alpha_f=c.ft_alpha_f,
            ft_beta_f=c.ft_beta_f,
            ft_e_mf=float(odd_ratio(c.ft_m_f, c.ft_n_f)),
            ft_e_pf=float(odd_ratio(c.ft_p_f, c.ft_q_f)),
        )


@fast_frozen
@dataclass(frozen=True)
class FtppcState:
    """Controller state of one follower: δ̂ and the effective k_s per axis, the start time t0.

    notes: what :func:`init_ftppc` changed (Remark 5), for the shell to log. xi_clips: how many times ξ
    had to be clipped at the funnel's barrier.
    """

    delta_hat_x: float
    delta_hat_y: float
    k_s_x: float
    k_s_y: float
    initialised: bool = False
    t0_s: float = 0.0
    xi_clips: int = 0
    notes: tuple[str, ...] = ()

    @staticmethod
    def fresh(params: FtppcParams) -> FtppcState:
        """Not yet initialised: the first step (or :func:`init_ftppc`) applies Remark 5."""
        return FtppcState(params.delta_hat0, params.delta_hat0, params.k_s, params.k_s)


@fast_frozen
@dataclass(frozen=True)
class ControlOutput:
    """One controller step, everything worth recording. Per axis values have _x/_y suffixes.

    s: S (15); xi: ξ as used (after the barrier guard); rho, rho_dot: ρ, ρ̇ (10); delta_hat: δ̂ used in this
    step; u: the virtual input (19); mu: μ (18); zeta: ζ2 (the argument of sat); tau_l/tau_r: side totals
    after saturation; tau_l_raw/tau_r_raw: J⁻¹u before it; wheels: the four wheel torques; saturated: a
    wheel hit the limit; xi_clipped: ξ reached the barrier; k_s: effective k_s per axis; ax/ay_cmd: the own
    head point's commanded acceleration f + J τ (publish it for feed-forward); ok: every input was finite.
    """

    t_s: float
    eta_x: float
    eta_y: float
    eta_dot_x: float
    eta_dot_y: float
    s_x: float
    s_y: float
    xi_x: float
    xi_y: float
    rho: float
    rho_dot: float
    delta_hat_x: float
    delta_hat_y: float
    u_x: float
    u_y: float
    mu_x: float
    mu_y: float
    zeta_x: float
    zeta_y: float
    tau_l: float
    tau_r: float
    tau_l_raw: float
    tau_r_raw: float
    wheels: WheelTorques
    saturated: bool
    xi_clipped: bool
    k_s_x: float
    k_s_y: float
    ax_cmd: float
    ay_cmd: float
    ok: bool


def funnel(params: FtppcParams, t_s: float, t0_s: float) -> tuple[float, float]:
    """(ρ, ρ̇) of eq. (10) at t_s for a start at t0_s (ρ = ρ0 before the start)."""
    tt = t_s - t0_s
    if tt < 0.0:
        tt = 0.0
    a = (params.rho0_m - params.rho_inf_m) * math.exp(-params.k_rho_per_s * tt)
    return a + params.rho_inf_m, -params.k_rho_per_s * a


def sliding_variable(params: FtppcParams, eta: float, eta_dot: float, alpha: float, beta: float) -> float:
    """S = η + (ψ η̇)^(q/p), ψ = (α |η|^(m/n-p/q) + β)^(-1) (eq. 15)."""
    psi = 1.0 / (alpha * abs(eta) ** params.e_c + beta)
    return eta + spow(psi * eta_dot, params.e_qp)


# Per-axis result: (u, S, ξ, ζ, μ, ξ clipped)
AxisResult = tuple[float, float, float, float, float, bool]


def _ppc_axis(
    P: FtppcParams, eta: float, deta: float, g: float, dhat: float, k_s: float, rho: float, rho_dot: float
) -> AxisResult:
    k_eta = P.k_eta
    # every power's result declared float (float ** float is untyped, and the compiled simulator,
    # hil_mock/native.py, would do the arithmetic after it on boxed objects); the bases are >= 0
    ae = abs(eta)
    ae_c: float = ae**P.e_c
    psi = 1.0 / (P.alpha * ae_c + P.beta)
    pd = psi * deta
    apd = abs(pd)
    apd_qp: float = apd**P.e_qp
    s = eta + math.copysign(apd_qp, pd)
    xi = s / (rho * k_s)
    clipped = False
    lo = -k_eta + P.xi_margin
    hi = 1.0 - P.xi_margin
    if not lo < xi < hi:  # also catches NaN
        clipped = True
        xi = hi if xi >= hi else lo if xi <= lo else 0.0
    adeta = abs(deta)
    r: float = adeta**P.e_r  # |η̇|^(q/p-1)
    if adeta > P.mu_threshold:
        mu = 1.0
        w = 1.0 / r  # μ / |η̇|^(q/p-1)
    else:
        mu = r / P.sigma
        w = 1.0 / P.sigma
    psi_r: float = psi**P.e_r
    inv_lead = 1.0 / (P.e_qp * psi_r)  # [(q/p) ψ^(q/p-1)]^(-1); |ψη̇|^(q/p-1) = ψ^(q/p-1) |η̇|^(q/p-1)
    b = (1.0 - xi) * (xi + k_eta)
    kxk2 = P.k_xi * k_eta * k_eta
    adeta_1mr: float = adeta**P.e_1mr
    u2 = inv_lead * (math.copysign(adeta_1mr, deta) - w * k_s * xi * (rho_dot - kxk2 * rho / b))
    ae_cm1: float = ae**P.e_cm1
    u3 = -P.alpha * P.e_c * math.copysign(ae_cm1, eta) * pd * pd
    apd_r: float = apd**P.e_r
    zeta = P.e_qp * apd_r * psi * k_eta * k_eta * xi * (k_eta + xi * xi) / (b * b * b * k_s * rho)
    u = -(g + dhat * sat(P, zeta)) - (u2 + u3) / psi
    return u, s, xi, zeta, mu, clipped


def init_ftppc(params: FtppcParams, t_s: float, err: FormationError) -> FtppcState:
    """Remark 5 at the start t_s: put S(0) inside its funnel by enlarging k_s per axis (docs/design.md §4.6).

    ξ(0) = S(0) / (ρ0 k_s). If ξ(0) ≥ 1, k_s = S(0) / (ρ0 ξ0) with ξ0 = xi0_target; if ξ(0) ≤ -k_η,
    k_s = S(0) / (ρ0 (-ξ0 k_η)). Raises :class:`InitialConditionError` instead if ``strict_initial``.
    η(0) outside its own funnel (-k_η ρ0, ρ0) is noted (ρ0 is the user's choice, Remark 5).
    """
    P = params
    notes: list[str] = []
    ks: list[float] = []
    for axis, eta, deta in (("x", err.eta_x, err.eta_dot_x), ("y", err.eta_y, err.eta_dot_y)):
        s0 = sliding_variable(P, eta, deta, P.alpha, P.beta)
        k_s = P.k_s
        xi0 = s0 / (P.rho0_m * k_s)
        if not -P.k_eta < xi0 < 1.0:
            target = P.xi0_target if xi0 >= 1.0 else -P.xi0_target * P.k_eta
            new_k_s = s0 / (P.rho0_m * target)
            msg = (
                f"axis {axis}: S(0) = {s0:.6g} gives xi(0) = {xi0:.6g} outside (-{P.k_eta:g}, 1) with "
                f"k_s = {k_s:g}; k_s enlarged to {new_k_s:.6g} (xi(0) = {target:.6g})"
            )
            if P.strict_initial:
                raise InitialConditionError(msg.split("; ")[0] + " (strict_initial)")
            if new_k_s >= 1.0:
                msg += "; note k_s >= 1 is outside the paper's 0 < k_s < 1 (Theorem 2 needs k_s < 1)"
            notes.append(msg)
            k_s = new_k_s
        if not -P.k_eta * P.rho0_m < eta < P.rho0_m:
            notes.append(f"axis {axis}: eta(0) = {eta:.6g} outside its funnel (-{P.k_eta:g} rho0, rho0)")
        ks.append(k_s)
    return FtppcState(
        delta_hat_x=P.delta_hat0,
        delta_hat_y=P.delta_hat0,
        k_s_x=ks[0],
        k_s_y=ks[1],
        initialised=True,
        t0_s=t_s,
        notes=tuple(notes),
    )


def finish_step(
    params: FtppcParams,
    state: FtppcState,
    t_s: float,
    dt_s: float,
    err: FormationError,
    rho: float,
    rho_dot: float,
    rx: AxisResult,
    ry: AxisResult,
) -> tuple[FtppcState, ControlOutput]:
    """Common tail of a controller step: τ = J⁻¹u, saturation, split, δ̂ update, output (also used by .ft)."""
    ux, sx, xix, zx, mux, cx = rx
    uy, sy, xiy, zy, muy, cy = ry
    j_xl, j_xr, j_yl, j_yr = err.j_xl, err.j_xr, err.j_yl, err.j_yr
    det = j_xl * j_yr - j_xr * j_yl
    tl_raw = (j_yr * ux - j_xr * uy) / det
    tr_raw = (-j_yl * ux + j_xl * uy) / det
    isfinite = math.isfinite
    ok = isfinite(tl_raw) and isfinite(tr_raw) and isfinite(zx) and isfinite(zy)
    tl, tr, saturated = saturate(tl_raw, tr_raw, params.torque_limit_nm)
    clipped = cx or cy
    if ok:
        new_state = FtppcState(
            adapt(params, state.delta_hat_x, zx, dt_s, saturated, xix),
            adapt(params, state.delta_hat_y, zy, dt_s, saturated, xiy),
            state.k_s_x,
            state.k_s_y,
            state.initialised,
            state.t0_s,
            state.xi_clips + (1 if clipped else 0),
            state.notes,
        )
    else:
        new_state = state
    # positional, in ControlOutput's field order (this runs every tick for every follower)
    out = ControlOutput(
        t_s, err.eta_x, err.eta_y, err.eta_dot_x, err.eta_dot_y, sx, sy, xix, xiy, rho, rho_dot,
        state.delta_hat_x, state.delta_hat_y, ux, uy, mux, muy, zx, zy, tl, tr, tl_raw, tr_raw,
        split_sides(tl, tr), saturated, clipped, state.k_s_x, state.k_s_y,
        err.f_x + j_xl * tl + j_xr * tr, err.f_y + j_yl * tl + j_yr * tr, ok,
    )  # fmt: skip
    return new_state, out


def ftppc_step(
    params: FtppcParams, state: FtppcState, t_s: float, dt_s: float, err: FormationError
) -> tuple[FtppcState, ControlOutput]:
    """One FT-PPC tick at time t_s; δ̂ is advanced over dt_s (the time until the next tick).

    An uninitialised state is initialised here first (:func:`init_ftppc`, t0 = t_s).
    """
    if not state.initialised:
        state = init_ftppc(params, t_s, err)
    rho, rho_dot = funnel(params, t_s, state.t0_s)
    rx = _ppc_axis(params, err.eta_x, err.eta_dot_x, err.g_x, state.delta_hat_x, state.k_s_x, rho, rho_dot)
    ry = _ppc_axis(params, err.eta_y, err.eta_dot_y, err.g_y, state.delta_hat_y, state.k_s_y, rho, rho_dot)
    return finish_step(params, state, t_s, dt_s, err, rho, rho_dot, rx, ry)
