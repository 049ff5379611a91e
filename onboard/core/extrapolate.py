"""Neighbour states at the control instant: extrapolated by their age instead of held (docs/design.md §4.10).

A neighbour's state arrives ``age`` seconds after it was sent (network delay, jitter, held values after a
loss). Holding it biases η by the distance the neighbour travelled meanwhile (30 ms at 0.1 m/s: 3 mm, a
third of the 1 % edge budget of a 0.9 m edge). Every published state carries what is needed to predict it:
the head point's velocity (from v, ω, θ), its commanded acceleration (ax, ay) and the formation frame's rate
and angular acceleration. Over an age τ (second order in τ, accelerations held):

    p(τ)   = p + ṗ τ + ½ a τ²,          ṗ = [v cos θ - h ω sin θ, v sin θ + h ω cos θ]
    θ(τ)   = θ + ω τ + ½ ω̇ τ²,          ω(τ) = ω + ω̇ τ,          v(τ) = v + v̇ τ
    θ_F(τ) = θ_F + ω_F τ + ½ α_F τ²,    ω_F(τ) = ω_F + α_F τ

where v̇ and ω̇ follow from the head point's acceleration in the body frame, R(-θ) a = [v̇ - h ω², v ω + h ω̇].

The horizon is bounded: a state older than ``horizon_s`` is *stale* (:func:`extrapolate_state` returns None),
because the prediction error grows with τ² (an unknown acceleration change of 1 m/s² costs 2 cm at 0.2 s).
A negative age (the sender's wall clock slightly ahead) is treated as 0. Pure, :mod:`math` on floats.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from onboard.core.model import RobotState

DEFAULT_HORIZON_S = 0.2
"""Default extrapolation horizon: 20 control periods at 100 Hz, ~6 consecutive losses at 30 ms delay."""


def extrapolate_state(
    state: RobotState, age_s: float, head_offset_m: float, horizon_s: float = DEFAULT_HORIZON_S
) -> RobotState | None:
    """``state`` predicted ``age_s`` seconds ahead (module docstring), or None when ``age_s > horizon_s``.

    Non-finite ages give None (stale). The published accelerations are carried unchanged.
    """
    if not age_s <= horizon_s:  # also NaN
        return None
    if age_s <= 0.0:
        return state
    tau = age_s
    h = head_offset_m
    th, v, w = state.yaw_rad, state.v_mps, state.omega_radps
    c, s = math.cos(th), math.sin(th)
    ax, ay = state.ax_mps2, state.ay_mps2
    # head-point acceleration in the body frame -> v̇, ω̇
    a_along = c * ax + s * ay
    a_across = -s * ax + c * ay
    dv = a_along + h * w * w
    dw = (a_across - v * w) / h
    half_t2 = 0.5 * tau * tau
    vx = v * c - h * w * s
    vy = v * s + h * w * c
    wf, af = state.frame_omega_radps, state.frame_alpha_radps2
    return RobotState(  # x, y, yaw, v, omega, frame yaw, frame omega, ax, ay, frame alpha
        state.x_m + vx * tau + ax * half_t2,
        state.y_m + vy * tau + ay * half_t2,
        th + w * tau + dw * half_t2,
        v + dv * tau,
        w + dw * tau,
        state.frame_yaw_rad + wf * tau + af * half_t2,
        wf + af * tau,
        ax,
        ay,
        af,
    )


def neighbours_at(
    neighbours: Mapping[int, RobotState],
    ages_s: Mapping[int, float],
    head_offset_m: float,
    horizon_s: float = DEFAULT_HORIZON_S,
) -> tuple[dict[int, RobotState], tuple[int, ...]]:
    """Every neighbour extrapolated by its age; a stale one is extrapolated to the horizon only.

    Returns (states, stale ids). Neighbours without an age in ``ages_s`` are used as given.
    """
    out: dict[int, RobotState] = {}
    stale: list[int] = []
    for j, st in neighbours.items():
        age = ages_s.get(j)
        if age is None:
            out[j] = st
            continue
        ex = extrapolate_state(st, age, head_offset_m, horizon_s)
        if ex is None:
            stale.append(j)
            ex = extrapolate_state(st, horizon_s, head_offset_m, horizon_s)
            assert ex is not None
        out[j] = ex
    return out, tuple(stale)
