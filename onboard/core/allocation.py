"""From side totals τ = (τ_L, τ_R) to four wheel torques (paper Section II-A, Fig. 7 and 12).

The paper distributes each side's total equally to its front and rear wheel (τ_Lf = τ_Lr = τ_L/2). Saturation
keeps every wheel within ±limit: since a wheel carries half its side's total, each side total is limited to
±2·limit. When a side exceeds that, both sides are scaled by the same factor, which keeps the direction of τ
(the ratio τ_L : τ_R, hence the ratio of the commanded v̇ and ω̇) and only shortens it. Non-finite input gives
zero torque (docs/design.md §7: zero torque is the answer to every doubt).
"""

from __future__ import annotations

import math

from onboard.core.model import WheelTorques


def saturate(tau_l_nm: float, tau_r_nm: float, wheel_limit_nm: float) -> tuple[float, float, bool]:
    """(τ_L, τ_R, saturated): both sides scaled equally so that no wheel exceeds ``wheel_limit_nm``.

    Non-finite input returns (0, 0, True).
    """
    if not (math.isfinite(tau_l_nm) and math.isfinite(tau_r_nm)):
        return 0.0, 0.0, True
    side_limit = 2.0 * wheel_limit_nm
    peak, other = abs(tau_l_nm), abs(tau_r_nm)
    if other > peak:  # max(|τ_L|, |τ_R|) written out
        peak = other
    if peak <= side_limit:
        return tau_l_nm, tau_r_nm, False
    k = side_limit / peak
    return tau_l_nm * k, tau_r_nm * k, True


def split_sides(tau_l_nm: float, tau_r_nm: float) -> WheelTorques:
    """Each side's total split equally between its front and rear wheel."""
    hl = 0.5 * tau_l_nm
    hr = 0.5 * tau_r_nm
    return WheelTorques(hl, hl, hr, hr)  # fl, rl, fr, rr (positional: the faster call)
