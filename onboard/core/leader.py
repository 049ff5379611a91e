"""The leader: its reference (v_L(t), ω_L(t)) and a velocity tracker on its own dynamics
(docs/design.md §4.9).

Reference profiles (``LeaderConfig.profile``), with v_L = ``v_mps`` constant for the paper's two:

- ``paper-experiment``, eq. (45)::

      ω_L(t) = 0                    t < 5
               0.00129π (t - 5)     5 <= t < 25
               0.00129π (45 - t)    25 <= t < 45
               0                    t >= 45          (the paper stops at 70 s; it stays 0 after)

  a turn of 400 · 0.00129π = 0.516π rad (92.9°) in total, all of it between 5 s and 45 s.

- ``paper-simulation``, eq. (43), k_ω = 6.98e-5 rad/s²::

      ω_L(t) = 0                    t < 20
               k_ω (t - 20)         20 <= t < 320
               300 k_ω              t >= 320

  a turn of 45000 k_ω = 3.141 rad (≈ π) by 320 s and another ≈ π by 470 s.

- ``piecewise``: ``segments``; segment k holds on [t_k, t_k+1) (the last one for ever) with
  v = v_k + v̇_k (t - t_k), ω = ω_k + ω̇_k (t - t_k).

Before t = 0 the reference is its value at t = 0. The reference's own derivatives (v̇_L, ω̇_L) are returned with
it: at a breakpoint, the derivative of the piece that starts there.

Tracker. With the nonholonomic constraint eliminated, eq. (3) reads M v̇ = B τ + τ_d, M = diag(m, I_z),
B = r⁻¹ [[1, 1], [-l, l]], v = [v_c, ω], τ = [τ_L, τ_R] (side totals), i.e.

      m v̇_c = (τ_L + τ_R) / r + τ_d,v          I_z ω̇ = l (τ_R - τ_L) / r + τ_d,ω

Computed torque with the reference acceleration fed forward and proportional feedback on the velocity errors:

      a_v = v̇_L + k_v (v_L - v_c),     a_ω = ω̇_L + k_ω (ω_L - ω)
      τ = B⁻¹ M [a_v, a_ω]:   τ_L = (r/2) (m a_v - (I_z / l) a_ω),   τ_R = (r/2) (m a_v + (I_z / l) a_ω)

so on the nominal model without τ_d each velocity error decays as e^(-k t) and a ramp is followed without lag;
a constant τ_d leaves an offset of τ_d / (M k). The result is saturated by
:func:`onboard.core.allocation.saturate` (each wheel carries half its side's total; both sides are scaled
together, which keeps the direction of τ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.core.allocation import saturate
from onboard.core.config import LeaderConfig
from onboard.core.model import VehicleParams
from onboard.core.values import fast_frozen

EXPERIMENT_RATE_RADPS2 = 0.00129 * math.pi
"""The slope of eq. (45), rad/s²."""
SIMULATION_K_OMEGA_RADPS2 = 6.98e-5
"""k_ω of eq. (43), rad/s²."""


@fast_frozen
@dataclass(frozen=True)
class LeaderReference:
    """The leader's reference at one instant: v_L (m/s), ω_L (rad/s) and their time derivatives."""

    v_mps: float
    omega_radps: float
    dv_mps2: float
    domega_radps2: float


def _experiment_omega(t_s: float) -> tuple[float, float]:
    """ω_L and ω̇_L of eq. (45)."""
    if t_s < 5.0:
        return 0.0, 0.0
    if t_s < 25.0:
        return EXPERIMENT_RATE_RADPS2 * (t_s - 5.0), EXPERIMENT_RATE_RADPS2
    if t_s < 45.0:
        return EXPERIMENT_RATE_RADPS2 * (45.0 - t_s), -EXPERIMENT_RATE_RADPS2
    return 0.0, 0.0


def _simulation_omega(t_s: float) -> tuple[float, float]:
    """ω_L and ω̇_L of eq. (43)."""
    if t_s < 20.0:
        return 0.0, 0.0
    if t_s < 320.0:
        return SIMULATION_K_OMEGA_RADPS2 * (t_s - 20.0), SIMULATION_K_OMEGA_RADPS2
    return 300.0 * SIMULATION_K_OMEGA_RADPS2, 0.0


def leader_reference(cfg: LeaderConfig, t_s: float) -> LeaderReference:
    """The reference (v_L, ω_L, v̇_L, ω̇_L) at time t_s (s since the start) for the configured profile."""
    t = max(t_s, 0.0)
    if cfg.profile != "piecewise":
        omega, domega = (_experiment_omega if cfg.profile == "paper-experiment" else _simulation_omega)(t)
        return LeaderReference(cfg.v_mps, omega, 0.0, domega)  # v, ω, v̇, ω̇ (positional: the faster call)
    if not cfg.segments:
        raise ValueError("leader.segments: profile 'piecewise' needs at least one segment")
    seg = cfg.segments[0]
    for s in cfg.segments[1:]:
        if s.t_start_s > t:
            break
        seg = s
    dt = t - seg.t_start_s
    return LeaderReference(
        v_mps=seg.v_mps + seg.dv_mps2 * dt,
        omega_radps=seg.omega_radps + seg.domega_radps2 * dt,
        dv_mps2=seg.dv_mps2,
        domega_radps2=seg.domega_radps2,
    )


def leader_torques(
    params: VehicleParams,
    cfg: LeaderConfig,
    ref: LeaderReference,
    v_mps: float,
    omega_radps: float,
    torque_limit_nm: float,
) -> tuple[float, float]:
    """Side totals (τ_L, τ_R), N·m, that make the leader follow ``ref`` (computed torque on eq. 3, see above).

    v_mps, omega_radps: the leader's centroid speed v_c and yaw rate ω. Saturated so that each wheel
    (half a side) stays within ±torque_limit_nm; non-finite input gives zero torque.
    """
    a_v = ref.dv_mps2 + cfg.k_v_per_s * (ref.v_mps - v_mps)
    a_w = ref.domega_radps2 + cfg.k_omega_per_s * (ref.omega_radps - omega_radps)
    common = 0.5 * params.wheel_radius_m * params.mass_kg * a_v
    differential = 0.5 * params.wheel_radius_m * params.inertia_kgm2 / params.half_track_m * a_w
    tau_l, tau_r, _ = saturate(common - differential, common + differential, torque_limit_nm)
    return tau_l, tau_r
