"""The adaptive law of the follower laws: the paper's (20) with Lemma 3's sat, and its robust modification.

Both follower laws (:mod:`.ftppc`, eq. 19-20, and the comparison law :mod:`.ft`, eq. 47) estimate the bound of
the disturbance δ per axis by δ̂ and use it through δ̂ sat(ζ) in their u (ζ = ζ2 below (24) for the FT-PPC,
the ∂V/∂δ̂ weight of the sliding variable for FT). The pieces here are shared by both.

Lemma 3 (k_sat = ``controller.k_sat``, docs/design.md §4.5)::

    sat(z) = k_sat z   for |z| < 1/k_sat,   sign(z) otherwise

Mode ``paper``, eq. (20)::

    δ̂̇ = κ1 ζ sat(ζ) - κ2 δ̂³

Mode ``robust`` (docs/design.md §4.8, §4.10; docs/robustness.md). (20) can only grow from noise:
ζ sat(ζ) ≥ 0 for any sign of the noise, so position noise of ~1 mm or held neighbour values after a loss
feed δ̂ until the switching term δ̂ sat(ζ) chatters the loop into the funnel's barrier. The robust law is

    δ̂̇ = κ1 ζ sat(ζ) · D(ξ) · W  - κ2 δ̂³ - λ δ̂,        δ̂ projected onto [0, δ̂_max]

- D(ξ): a dead-zone on the normalised sliding variable ξ = S / (ρ k_s) (eq. 17): D = 0 for |ξ| ≤ ξ_dz, rising
  linearly to 1 at 2 ξ_dz (continuous, so the law stays Lipschitz). Inside the dead-zone the state is well
  within its funnel and the fixed-time part of the law needs no help; noise lives there.
- W: conditional integration, W = 0 while the wheel torques are saturated (the anti-windup of a saturated
  integrator).
- λ: σ-modification (leakage) with rate ``leakage_per_s``: δ̂ forgets a drive that has stopped.
- the projection bound ``delta_hat_max`` caps the switching gain, hence the chatter amplitude.

Why the funnel guarantees survive: in the proof of Theorem 1 the barrier term of u2 (19) alone makes
ξ = ±bound repulsive for a bounded disturbance; δ̂ only reduces the steady error inside. The dead-zone and the
leakage act where ξ is small, i.e. far from the barrier; the projection keeps δ̂ ≥ 0 as (20) does. In the
noise-free paper scenarios the robust run keeps the funnel (tested, tests/test_adaptation.py).

Integration over one period dt: an Euler step of the drive κ1 ζ sat(ζ) (· D · W), then the exact solution of
δ̂̇ = -κ2 δ̂³ (δ̂ ← δ̂ / sqrt(1 + 2 κ2 δ̂² dt)): stable for any dt and never below 0 when δ̂(0) ≥ 0; in mode
``robust`` then the exact decay of the leakage and the projection, in mode ``paper`` a numeric cap
``delta_hat_cap`` (far above anything physical) that keeps the state finite even after a barrier hit.
Pure :mod:`math` on floats; the gains are read from any object with the fields of :class:`AdaptationGains`
(the laws pass their :class:`onboard.core.ftppc.FtppcParams`).
"""

from __future__ import annotations

import math
from typing import Protocol


class AdaptationGains(Protocol):
    """What the adaptive law reads (``FtppcParams`` has these fields; see its docstring for their meaning)."""

    @property
    def mode(self) -> str: ...  # "paper": (20); "robust": the robust modification
    @property
    def k_sat(self) -> float: ...
    @property
    def kappa1(self) -> float: ...
    @property
    def kappa2(self) -> float: ...
    @property
    def delta_hat_cap(self) -> float: ...
    @property
    def leakage_per_s(self) -> float: ...
    @property
    def delta_hat_max(self) -> float: ...
    @property
    def dead_zone_xi(self) -> float: ...


def sat(gains: AdaptationGains, z: float) -> float:
    """sat(z) of Lemma 3: k_sat z for |z| < 1/k_sat, sign(z) otherwise."""
    k = gains.k_sat
    if -1.0 < k * z < 1.0:
        return k * z
    return 1.0 if z > 0.0 else -1.0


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


def adapt_paper(gains: AdaptationGains, dhat: float, zeta: float, dt_s: float) -> float:
    """One step of (20) from δ̂ over dt_s (module docstring), capped at ``delta_hat_cap``."""
    P = gains
    drive = P.kappa1 * zeta * sat(P, zeta)  # ≥ 0
    x = dhat + dt_s * drive
    if P.kappa2 > 0.0:
        x = x / math.sqrt(1.0 + 2.0 * P.kappa2 * x * x * dt_s)
    return min(x, P.delta_hat_cap)


def adapt_robust(
    gains: AdaptationGains, dhat: float, zeta: float, xi: float, dt_s: float, saturated: bool
) -> float:
    """One step of the robust adaptive law (module docstring) from δ̂ over dt_s."""
    P = gains
    drive = 0.0 if saturated else P.kappa1 * zeta * sat(P, zeta) * dead_zone_weight(xi, P.dead_zone_xi)
    x = dhat + dt_s * drive
    if P.kappa2 > 0.0:
        x = x / math.sqrt(1.0 + 2.0 * P.kappa2 * x * x * dt_s)
    if P.leakage_per_s > 0.0:
        x *= math.exp(-P.leakage_per_s * dt_s)
    # min(max(x, 0), δ̂_max) written out (twice per follower and tick), NaN passing as through them
    if x < 0.0:
        x = 0.0
    cap = P.delta_hat_max
    return cap if cap < x else x


def adapt(
    gains: AdaptationGains, dhat: float, zeta: float, dt_s: float, saturated: bool, xi: float = 0.0
) -> float:
    """One step of the adaptive law of ``gains.mode``: :func:`adapt_robust` in ``robust``, else (20)."""
    if gains.mode == "robust":
        return adapt_robust(gains, dhat, zeta, xi, dt_s, saturated)
    return adapt_paper(gains, dhat, zeta, dt_s)
