"""The robust pieces of the ``robust`` controller mode (DESIGN.md §4.8, §4.10; docs/robustness.md).

Adaptive law. The paper's (20), δ̂̇ = κ1 ζ2 sat(ζ2) - κ2 δ̂³, can only grow from noise: ζ2 sat(ζ2) ≥ 0 for any
sign of the noise, so position noise of ~1 mm or held neighbour values after a loss feed δ̂ until the switching
term δ̂ sat(ζ2) chatters the loop into the funnel's barrier. The robust law is

    δ̂̇ = κ1 ζ2 sat(ζ2) · D(ξ) · W  - κ2 δ̂³ - λ δ̂,        δ̂ projected onto [0, δ̂_max]

- D(ξ): a dead-zone on the normalised sliding variable ξ = S / (ρ k_s): D = 0 for |ξ| ≤ ξ_dz, rising linearly
  to 1 at 2 ξ_dz (continuous, so the law stays Lipschitz). Inside the dead-zone the state is well within its
  funnel and the fixed-time part of the law needs no help; noise lives there.
- W: conditional integration, W = 0 while the wheel torques are saturated (the anti-windup of a saturated
  integrator).
- λ: σ-modification (leakage) with rate ``leakage_per_s``: δ̂ forgets a drive that has stopped.
- the projection bound ``delta_hat_max`` caps the switching gain, hence the chatter amplitude.

Why the funnel guarantees survive: in the proof of Theorem 1 the barrier term of u2 alone makes ξ = ±bound
repulsive for a bounded disturbance; δ̂ only reduces the steady error inside. The dead-zone and the leakage
act where ξ is small, i.e. far from the barrier; the projection keeps δ̂ ≥ 0 as (20) does. In the noise-free
paper scenarios the robust run keeps the funnel (tested, tests/test_robust.py).

Integration over one period dt: an Euler step of the drive, the exact solution of δ̂̇ = -κ2 δ̂³, the exact
decay of the leakage, then the projection. Pure :mod:`math` on floats.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from onboard.core.formation import FormationError
    from onboard.core.ftppc import FtppcParams


def dead_zone_weight(xi: float, dead_zone_xi: float) -> float:
    """D(ξ) of the module docstring: 0 for |ξ| ≤ ξ_dz, linear to 1 at 2 ξ_dz, 1 beyond (1 if ξ_dz = 0)."""
    if dead_zone_xi <= 0.0:
        return 1.0
    a = abs(xi)
    if a <= dead_zone_xi:
        return 0.0
    if a >= 2.0 * dead_zone_xi:
        return 1.0
    return (a - dead_zone_xi) / dead_zone_xi


def adapt_robust(
    params: FtppcParams, dhat: float, zeta: float, xi: float, dt_s: float, saturated: bool
) -> float:
    """One step of the robust adaptive law (module docstring) from δ̂ over dt_s."""
    P = params
    k = P.k_sat
    sat = k * zeta if -1.0 < k * zeta < 1.0 else (1.0 if zeta > 0.0 else -1.0)
    drive = 0.0 if saturated else P.kappa1 * zeta * sat * dead_zone_weight(xi, P.dead_zone_xi)
    x = dhat + dt_s * drive
    if P.kappa2 > 0.0:
        x = x / math.sqrt(1.0 + 2.0 * P.kappa2 * x * x * dt_s)
    if P.leakage_per_s > 0.0:
        x *= math.exp(-P.leakage_per_s * dt_s)
    return min(max(x, 0.0), P.delta_hat_max)


def residual(
    before: FormationError, after: FormationError, dt_s: float, tau_l_nm: float, tau_r_nm: float
) -> tuple[float, float]:
    """The disturbance δ of eq. (7) over one step: (η̇(t + dt) - η̇(t)) / dt - g(t) - J(t) τ.

    ``before``/``after``: the formation error of the same follower at t and t + dt (from true states), τ the
    side torques applied in between. What g leaves out (the neighbours' accelerations, the frame's angular
    acceleration) shows here; with feed-forward it is removed (docs/robustness.md).
    """
    gx = before.g_x + before.j_xl * tau_l_nm + before.j_xr * tau_r_nm
    gy = before.g_y + before.j_yl * tau_l_nm + before.j_yr * tau_r_nm
    return (
        (after.eta_dot_x - before.eta_dot_x) / dt_s - gx,
        (after.eta_dot_y - before.eta_dot_y) / dt_s - gy,
    )
