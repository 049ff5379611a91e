"""Leader reference shaping (onboard.core.shaping): the limits from the fleet, the filter, feasibility."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.core.config import FleetConfig, LeaderConfig, ProfileSegment, parse_fleet
from onboard.core.leader import LeaderReference, leader_reference
from onboard.core.shaping import (
    ReferenceShaper,
    derive_limits,
    ideal_follower_torques,
    shaped_profile,
)
from onboard.fleetfile import load_scenario

DT = 0.01


def levers(cfg: FleetConfig) -> list[tuple[float, float]]:
    lx, ly = cfg.shape.slots[cfg.leader_id]
    return [(x - lx, y - ly) for k, (x, y) in cfg.shape.slots.items() if k != cfg.leader_id]


def raw_profile(cfg: FleetConfig, duration_s: float) -> list[tuple[float, LeaderReference]]:
    n = round(duration_s / DT)
    return [(k * DT, leader_reference(cfg.leader, k * DT)) for k in range(n + 1)]


def test_paper_profiles_pass_almost_unchanged() -> None:
    for name in ("paper-experiment", "paper-simulation"):
        cfg = load_scenario(name)
        shaper = ReferenceShaper.from_config(cfg)
        worst = 0.0
        for t, raw in raw_profile(cfg, min(cfg.duration_s, 120.0)):
            out = shaper.step(t, raw)
            worst = max(worst, abs(out.omega_radps - raw.omega_radps), abs(out.v_mps - raw.v_mps))
        # the ramps of (43), (45) are within the limits: only their corners are rounded (jerk limit)
        assert worst < 1e-3, (name, worst)


def test_a_step_is_shaped_and_reported() -> None:
    cfg = load_scenario("chain-4")
    lim = derive_limits(cfg)
    shaper = ReferenceShaper(lim)
    prev: LeaderReference | None = None
    for t, raw in raw_profile(cfg, cfg.duration_s):
        out = shaper.step(t, raw)
        assert abs(out.omega_radps) <= lim.omega_max(out.v_mps) + lim.alpha_max_radps2 * DT
        assert abs(out.domega_radps2) <= lim.alpha_max_radps2 * (1 + 1e-9)
        assert abs(out.dv_mps2) <= lim.dv_max_mps2 * (1 + 1e-9)
        if prev is not None:
            assert abs(out.domega_radps2 - prev.domega_radps2) <= lim.jerk_max_radps3 * DT * (1 + 1e-9)
        prev = out
    # the three steps of ω (14, 24, 34 s) are each reported once, with the limit that acted
    assert len(shaper.events) == 3, shaper.events
    assert all("turn acceleration" in e for e in shaper.events)
    assert shaper.events[0].startswith("t 14.0")
    # and the shaped reference reaches the user's value after each step
    assert abs(out.omega_radps) < 1e-9


def test_limits_scale_with_the_torque_limit_and_the_shape() -> None:
    cfg = load_scenario("rhombus-steps")
    lim = derive_limits(cfg)
    weaker = derive_limits(replace(cfg, controller=replace(cfg.controller, torque_limit_nm=0.5)))
    assert weaker.alpha_max_radps2 < lim.alpha_max_radps2 and weaker.dv_max_mps2 < lim.dv_max_mps2
    assert lim.r_min_m == 2 * 0.45  # inner slots keep half the leader's speed
    chain = derive_limits(load_scenario("chain-4"))
    assert chain.r_min_m == (2.4 - 0.15) / math.tan(math.radians(60))  # the rear robot's heading ≤ 60° off


def test_speed_floor_keeps_the_formation_moving_forward() -> None:
    cfg = load_scenario("chain-4")
    segs = (ProfileSegment(0.0, 0.2, 0.0), ProfileSegment(5.0, -0.1, 0.0))
    cfg = replace(cfg, leader=replace(cfg.leader, segments=segs))
    out = shaped_profile(cfg, DT, 20.0)
    lim = derive_limits(cfg)
    assert min(r.v_mps for _, r in out) == lim.v_floor_mps == 0.05


# --- the claim: the shaped reference never needs more than the torque limit -----------------------------


def _fleet_data(slots: list[tuple[float, float]], edges: list[tuple[int, int]], tau: float) -> dict[str, Any]:
    robots = [{"id": 0, "role": "leader", "initial_pose": [0.0, 0.0, 0.0]}]
    robots += [
        {"id": k, "role": "follower", "initial_pose": [x, y, 0.0]} for k, (x, y) in enumerate(slots, 1)
    ]
    return {
        "name": "random",
        "duration_s": 30.0,
        "robots": robots,
        "shape": {
            "slots": {0: [0.0, 0.0], **{k: [x, y] for k, (x, y) in enumerate(slots, 1)}},
            "edges": [list(e) for e in edges],
        },
        "controller": {"torque_limit_nm": tau},
    }


@st.composite
def fleets(draw: st.DrawFn) -> FleetConfig:
    n = draw(st.integers(1, 5))
    slots: list[tuple[float, float]] = []
    while len(slots) < n:
        x = draw(st.floats(-4.0, -0.3))
        y = draw(st.floats(-2.0, 2.0))
        if all(math.hypot(x - a, y - b) > 0.2 for a, b in slots):
            slots.append((x, y))
    edges: list[tuple[int, int]] = []
    for i in range(1, n + 1):  # a DAG: every follower reads 1-2 robots with a smaller id
        reads = draw(st.lists(st.integers(0, i - 1), min_size=1, max_size=2, unique=True))
        edges += [(j, i) for j in reads]
    tau = draw(st.floats(0.2, 3.0))
    cfg = parse_fleet(_fleet_data(slots, edges, tau))
    # a step-wise profile: steps in v and ω, some ramps
    k = draw(st.integers(1, 5))
    times = sorted(draw(st.lists(st.floats(1.0, 25.0), min_size=k, max_size=k, unique=True)))
    segs = [ProfileSegment(0.0, draw(st.floats(0.05, 1.0)), draw(st.floats(-0.5, 0.5)))]
    for t in times:
        if t - segs[-1].t_start_s < 0.1:
            continue
        segs.append(
            ProfileSegment(
                t,
                draw(st.floats(-0.2, 1.0)),
                draw(st.floats(-1.0, 1.0)),
                draw(st.sampled_from([0.0, 0.0, 0.05, -0.05])),
                draw(st.sampled_from([0.0, 0.0, 0.2, -0.2])),
            )
        )
    lead = LeaderConfig(profile="piecewise", segments=tuple(segs))
    return replace(cfg, leader=lead)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fleets())
def test_shaping_keeps_every_slot_within_its_torque_limit(cfg: FleetConfig) -> None:
    """Exact rigid tracking of the shaped reference (the followers' heading dynamics integrated) never needs
    more than the torque limit, at any slot or at the leader, for random shapes, graphs, limits, profiles."""
    refs = shaped_profile(cfg, DT, cfg.duration_s)
    peaks = ideal_follower_torques(cfg.vehicle, levers(cfg), refs)
    limit = cfg.controller.torque_limit_nm
    assert max(peaks) <= limit, (peaks, limit, derive_limits(cfg))


def test_unshaped_steps_are_infeasible() -> None:
    """The same check on the raw step profile: a step in ω needs unbounded torque (why shaping exists)."""
    cfg = load_scenario("chain-4")
    raw = raw_profile(cfg, cfg.duration_s)
    # a step is one sample of ω̇ = Δω / dt in the samples' derivative
    steps = [
        (t, replace(r, domega_radps2=(raw[k + 1][1].omega_radps - r.omega_radps) / DT))
        for k, (t, r) in enumerate(raw[:-1])
    ]
    assert max(ideal_follower_torques(cfg.vehicle, levers(cfg), steps)) > cfg.controller.torque_limit_nm
    shaped = shaped_profile(cfg, DT)
    assert max(ideal_follower_torques(cfg.vehicle, levers(cfg), shaped)) <= (
        cfg.leader.shaping_budget * cfg.controller.torque_limit_nm
    )
