"""Neighbour extrapolation (onboard.core.extrapolate) and its effect in the closed loop."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace

import pytest

from hil_mock.matrix import CONDITIONS
from hil_mock.sim import SimOptions, Simulator
from onboard.core.config import FleetConfig
from onboard.core.extrapolate import extrapolate_state, neighbours_at
from onboard.core.model import RobotState
from onboard.core.robot import FollowerController, StepOutput
from onboard.fleetfile import load_scenario

H = 0.15


def turning(v: float = 0.2, w: float = 0.3, th: float = 0.4) -> RobotState:
    """A robot on a steady circle: its head point's acceleration is the centripetal one, R(θ)[-h ω², v ω]."""
    c, s = math.cos(th), math.sin(th)
    ax, ay = c * (-H * w * w) - s * (v * w), s * (-H * w * w) + c * (v * w)
    return RobotState(1.0, 2.0, th, v, w, th + 0.1, w, ax_mps2=ax, ay_mps2=ay, frame_alpha_radps2=0.0)


def exact_after(st: RobotState, tau: float) -> tuple[float, float, float]:
    """The exact head point and heading after tau on the steady circle."""
    th = st.yaw_rad + st.omega_radps * tau
    cx = st.x_m - H * math.cos(st.yaw_rad)
    cy = st.y_m - H * math.sin(st.yaw_rad)
    r = st.v_mps / st.omega_radps
    cx += r * (math.sin(th) - math.sin(st.yaw_rad))
    cy -= r * (math.cos(th) - math.cos(st.yaw_rad))
    return cx + H * math.cos(th), cy + H * math.sin(th), th


@pytest.mark.parametrize("tau", [0.01, 0.03, 0.1])
def test_extrapolation_follows_a_steady_turn_to_third_order(tau: float) -> None:
    st = turning()
    ex = extrapolate_state(st, tau, H)
    assert ex is not None
    x, y, th = exact_after(st, tau)
    err = math.hypot(ex.x_m - x, ex.y_m - y)
    held = math.hypot(st.x_m - x, st.y_m - y)
    speed = math.hypot(st.v_mps, H * st.omega_radps)
    assert err < 1.1 * speed * st.omega_radps**2 * tau**3 / 6  # the jerk term τ³/6; holding is O(τ)
    assert held > 100 * err
    assert ex.yaw_rad == pytest.approx(th, abs=1e-12)  # ω̇ = 0 recovered from the acceleration
    assert ex.v_mps == pytest.approx(st.v_mps, abs=1e-12) and ex.omega_radps == pytest.approx(0.3, abs=1e-12)
    assert ex.frame_yaw_rad == pytest.approx(st.frame_yaw_rad + 0.3 * tau)


def test_accelerating_state_and_frame() -> None:
    # straight along x, speeding up at 0.5 m/s², the frame turning up at 0.2 rad/s²
    st = RobotState(0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.05, ax_mps2=0.5, ay_mps2=0.0, frame_alpha_radps2=0.2)
    ex = extrapolate_state(st, 0.1, H)
    assert ex is not None
    assert ex.x_m == pytest.approx(0.1 * 0.1 + 0.5 * 0.5 * 0.01)
    assert ex.v_mps == pytest.approx(0.15)
    assert ex.frame_yaw_rad == pytest.approx(0.005 + 0.5 * 0.2 * 0.01)
    assert ex.frame_omega_radps == pytest.approx(0.07)
    assert (ex.ax_mps2, ex.frame_alpha_radps2) == (0.5, 0.2)


def test_horizon_and_odd_ages() -> None:
    st = turning()
    assert extrapolate_state(st, 0.0, H) is st
    assert extrapolate_state(st, -0.01, H) is st  # a sender clock slightly ahead: not into the past
    assert extrapolate_state(st, 0.21, H, horizon_s=0.2) is None
    assert extrapolate_state(st, math.nan, H) is None
    states, stale = neighbours_at({1: st, 2: st, 3: st}, {1: 0.05, 2: 0.5}, H, 0.2)
    assert stale == (2,)
    assert states[3] is st  # no age known: used as given
    assert states[2] == extrapolate_state(st, 0.2, H, 0.2)  # stale: extrapolated to the horizon only


class HoldingFollower(FollowerController):
    """The robust controller with the neighbours held instead of extrapolated (for the comparison)."""

    def step(
        self,
        t_s: float,
        dt_s: float,
        own: RobotState,
        neighbours: Mapping[int, RobotState],
        ages_s: Mapping[int, float] | None = None,
    ) -> StepOutput:
        return super().step(t_s, dt_s, own, neighbours, None)


def _steady_error(cfg: FleetConfig, factory: type[FollowerController] | None) -> float:
    """Mean true |η| of all followers over 24-30 s (formed, straight) with 30 ± 10 ms delay and 2 % loss."""
    sim = Simulator(cfg, SimOptions(duration_s=30.0, **CONDITIONS["net"]), follower_factory=factory)
    tot, n = 0.0, 0
    while sim.t_s < 30.0:
        sim.tick()
        sim.advance_physics()
        if sim.t_s >= 24.0:
            tot += sum(math.hypot(ex, ey) for ex, ey in sim.true_eta().values())
            n += len(sim.followers)
    return tot / n


def test_extrapolation_removes_the_delay_bias_in_the_loop() -> None:
    """A formed chain driving straight at 0.15 m/s behind a 30 ± 10 ms link with 2 % loss: held states leave
    every follower short of its slot by about v × the age; extrapolated ones remove most of it."""
    cfg = load_scenario("chain-4")
    straight = replace(cfg.leader, segments=cfg.leader.segments[:1])
    cfg = replace(cfg, leader=straight, controller=replace(cfg.controller, mode="robust"))
    held = _steady_error(cfg, HoldingFollower)
    extrapolated = _steady_error(cfg, None)
    assert held > 3e-3
    assert extrapolated < 0.2 * held, (held, extrapolated)
