"""Formation geometry and the error model (eq. 4-7, docs/design.md §4.1-§4.3).

g and J are checked against finite differences of η along exact trajectories of the vehicle dynamics
(eq. 1, 3: ẋ_c = v cos θ, ẏ_c = v sin θ, θ̇ = ω, m r v̇ = τ_L + τ_R, I_z r ω̇ = l (τ_R - τ_L)), integrated here
with RK4 independently of the code under test. Neighbours move at constant v, ω (zero torque) and their
formation frames rotate at constant rate, so δ = 0 and η̈ = g + J τ must hold exactly.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.core.config import FleetConfigError, ShapeConfig
from onboard.core.formation import (
    FormationError,
    build_formation,
    formation_error,
    formation_frame,
    formation_frame_alpha,
    head_acceleration,
    residual,
)
from onboard.core.model import RobotState, VehicleParams

VEH = VehicleParams()


@dataclass(frozen=True)
class Body:
    xc: float
    yc: float
    th: float
    v: float
    w: float
    frame_yaw: float
    frame_omega: float
    tau_l: float = 0.0
    tau_r: float = 0.0


def _deriv(b: Body, veh: VehicleParams) -> tuple[float, float, float, float, float, float]:
    m, iz, l_, r = veh.mass_kg, veh.inertia_kgm2, veh.half_track_m, veh.wheel_radius_m
    return (
        b.v * math.cos(b.th),
        b.v * math.sin(b.th),
        b.w,
        (b.tau_l + b.tau_r) / (m * r),
        l_ * (b.tau_r - b.tau_l) / (iz * r),
        b.frame_omega,
    )


def _add(b: Body, k: tuple[float, ...], dt: float) -> Body:
    return Body(
        b.xc + dt * k[0],
        b.yc + dt * k[1],
        b.th + dt * k[2],
        b.v + dt * k[3],
        b.w + dt * k[4],
        b.frame_yaw + dt * k[5],
        b.frame_omega,
        b.tau_l,
        b.tau_r,
    )


def rk4(b: Body, veh: VehicleParams, t: float, steps: int) -> Body:
    """Integrate ``b`` over time t in ``steps`` RK4 steps (t may be negative)."""
    if steps == 0:
        return b
    dt = t / steps
    for _ in range(steps):
        k1 = _deriv(b, veh)
        k2 = _deriv(_add(b, k1, dt / 2), veh)
        k3 = _deriv(_add(b, k2, dt / 2), veh)
        k4 = _deriv(_add(b, k3, dt), veh)
        k = tuple((a + 2 * bb + 2 * c + d) / 6 for a, bb, c, d in zip(k1, k2, k3, k4, strict=True))
        b = _add(b, k, dt)
    return b


def state(b: Body, veh: VehicleParams) -> RobotState:
    h = veh.head_offset_m
    return RobotState(
        x_m=b.xc + h * math.cos(b.th),
        y_m=b.yc + h * math.sin(b.th),
        yaw_rad=b.th,
        v_mps=b.v,
        omega_radps=b.w,
        frame_yaw_rad=b.frame_yaw,
        frame_omega_radps=b.frame_omega,
    )


def rhombus_slots(side: float) -> dict[int, tuple[float, float]]:
    """The paper's rhombus (docs/design.md §4.2): leader 0 at the origin, 1 left, 2 right, 3 behind."""
    c, s = side * math.cos(math.pi / 6), side * math.sin(math.pi / 6)
    return {0: (0.0, 0.0), 1: (-c, s), 2: (-c, -s), 3: (-2 * c, 0.0)}


PAPER_EDGES = ((0, 1), (0, 2), (1, 3), (2, 3))


def paper_formation(side: float = 0.9):
    return build_formation(ShapeConfig(slots=rhombus_slots(side), edges=PAPER_EDGES), 0, VEH)


# --- geometry -------------------------------------------------------------------------------------------


def test_rhombus_phi_and_d_follow_design_4_2() -> None:
    f = paper_formation(0.9)
    expect = {(0, 1): -math.pi / 6, (0, 2): math.pi / 6, (1, 3): math.pi / 6, (2, 3): -math.pi / 6}
    for (j, i), phi in expect.items():
        e = f.edge(j, i)
        assert e.phi_rad == pytest.approx(phi, abs=1e-12)
        assert e.d_m == pytest.approx(0.9, abs=1e-12)
        # slot_i - slot_j = -d [cos φ, sin φ]
        assert e.dx_m == pytest.approx(-e.d_m * math.cos(e.phi_rad), abs=1e-12)
        assert e.dy_m == pytest.approx(-e.d_m * math.sin(e.phi_rad), abs=1e-12)
    assert f.in_neighbours(3) == (1, 2)
    assert f.in_neighbours(0) == ()
    assert f.followers == (1, 2, 3)


def test_laplacian_of_the_paper_graph() -> None:
    lap = paper_formation().laplacian()
    assert lap == [
        [0.0, 0.0, 0.0, 0.0],
        [-1.0, 1.0, 0.0, 0.0],
        [-1.0, 0.0, 1.0, 0.0],
        [0.0, -1.0, -1.0, 2.0],
    ]
    assert all(sum(row) == 0.0 for row in lap)


@pytest.mark.parametrize(
    ("edges", "match"),
    [
        (((0, 1), (0, 2)), "follower 3 has no in-neighbour"),
        (((0, 1), (0, 2), (1, 3), (3, 0)), "leader"),
        (((0, 1), (2, 1), (1, 2), (1, 3)), "cycle"),
        (((0, 1), (0, 1), (0, 2), (1, 3)), "duplicate"),
        (((0, 1), (0, 2), (1, 3), (3, 3)), "self-loop"),
        (((0, 1), (0, 2), (1, 4)), "no slot"),
    ],
)
def test_invalid_graphs_are_refused(edges: tuple[tuple[int, int], ...], match: str) -> None:
    with pytest.raises(FleetConfigError, match=match):
        build_formation(ShapeConfig(slots=rhombus_slots(1.0), edges=edges), 0)


def test_coincident_slots_are_refused() -> None:
    slots = {0: (0.0, 0.0), 1: (0.0, 0.0)}
    with pytest.raises(FleetConfigError, match="coincide"):
        build_formation(ShapeConfig(slots=slots, edges=((0, 1),)), 0)


def _st(
    x: float,
    y: float,
    yaw: float,
    v: float = 0.0,
    w: float = 0.0,
    fy: float | None = None,
    fw: float = 0.0,
    alpha: float = 0.0,
) -> RobotState:
    return RobotState(x, y, yaw, v, w, yaw if fy is None else fy, fw, frame_alpha_radps2=alpha)


def test_formation_frame_leader_is_own_and_follower_is_circular_mean() -> None:
    f = paper_formation()
    own = _st(0, 0, 0.3, w=0.05, fy=1.0, fw=9.0)
    assert formation_frame(f, 0, own, {}) == (0.3, 0.05)
    # across the ±π cut: the circular mean of 179° and -179° is 180°, not 0°
    a, b = math.radians(179.0), math.radians(-179.0)
    nbs = {1: _st(0, 0, 0, fy=a, fw=0.1), 2: _st(0, 0, 0, fy=b, fw=0.3)}
    th, w = formation_frame(f, 3, own, nbs)
    assert abs(math.remainder(th - math.pi, 2 * math.pi)) < 1e-12
    assert w == pytest.approx(0.2)
    # opposite headings cancel: the first in-neighbour's frame is used, never NaN
    nbs = {1: _st(0, 0, 0, fy=0.5), 2: _st(0, 0, 0, fy=0.5 + math.pi)}
    assert formation_frame(f, 3, own, nbs)[0] == pytest.approx(0.5)
    nbs = {1: _st(0, 0, 0, alpha=0.2), 2: _st(0, 0, 0, alpha=0.4)}
    assert formation_frame_alpha(f, 3, 0.0, nbs) == pytest.approx(0.3)
    assert formation_frame_alpha(f, 0, 0.7, nbs) == 0.7


def test_eta_is_zero_at_the_slots_and_measures_the_offset() -> None:
    f = paper_formation(10.0)
    lead = _st(3.0, -2.0, 0.7)
    nbs = {0: lead}
    for i in (1, 2):
        x, y = f.desired_position(i, lead)
        err = formation_error(f, i, _st(x, y, 0.1), nbs)
        assert (err.eta_x, err.eta_y) == pytest.approx((0.0, 0.0), abs=1e-12)
        err = formation_error(f, i, _st(x + 0.3, y - 0.2, 0.1), nbs)
        assert (err.eta_x, err.eta_y) == pytest.approx((0.3, -0.2), abs=1e-12)
        nbs[i] = _st(x, y, 0.1, fy=0.7)
    x, y = f.desired_position(3, lead)
    err = formation_error(f, 3, _st(x + 1.0, y, 0.0), nbs)
    assert (err.eta_x, err.eta_y) == pytest.approx((1.0, 0.0), abs=1e-12)


# --- η̇, g and J against finite differences of η along exact trajectories ---------------------------------


def _random_scene(rng: random.Random, frame_offsets: bool) -> tuple[dict[int, Body], int]:
    bodies: dict[int, Body] = {}
    for k in range(4):
        th = rng.uniform(-math.pi, math.pi)
        fy = th + (rng.uniform(-1.0, 1.0) if frame_offsets else 0.0)
        w = rng.uniform(-0.8, 0.8)
        bodies[k] = Body(
            xc=rng.uniform(-5, 5),
            yc=rng.uniform(-5, 5),
            th=th,
            v=rng.uniform(-1.0, 1.5),
            w=w,
            frame_yaw=fy,
            frame_omega=rng.uniform(-0.5, 0.5) if frame_offsets else w,
        )
    i = rng.choice((1, 2, 3))
    bodies[i] = replace(bodies[i], tau_l=rng.uniform(-2, 2), tau_r=rng.uniform(-2, 2))
    return bodies, i


def _fd_eta(f, bodies: dict[int, Body], i: int, frame: str, hstep: float = 2e-4):  # type: ignore[no-untyped-def]
    """(error at t = 0, central-difference η̇, central-difference η̈) along the exact trajectories."""

    def eta_at(t: float):  # type: ignore[no-untyped-def]
        sts = {k: state(rk4(b, VEH, t, 10), VEH) for k, b in bodies.items()}
        return formation_error(f, i, sts[i], sts, frame)  # type: ignore[arg-type]

    em, e0, ep = eta_at(-hstep), eta_at(0.0), eta_at(hstep)
    d1 = ((ep.eta_x - em.eta_x) / (2 * hstep), (ep.eta_y - em.eta_y) / (2 * hstep))
    d2 = (
        (ep.eta_x - 2 * e0.eta_x + em.eta_x) / hstep**2,
        (ep.eta_y - 2 * e0.eta_y + em.eta_y) / hstep**2,
    )
    return e0, d1, d2


@pytest.mark.parametrize("frame", ["formation", "literal"])
@pytest.mark.parametrize("seed", range(12))
def test_g_and_J_match_finite_differences_of_eta(frame: str, seed: int) -> None:
    rng = random.Random(seed)
    f = paper_formation(rng.uniform(0.5, 10.0))
    bodies, i = _random_scene(rng, frame_offsets=(frame == "formation"))
    e0, d1, d2 = _fd_eta(f, bodies, i, frame)
    # η̇ from the states equals the central difference of η
    assert d1 == pytest.approx((e0.eta_dot_x, e0.eta_dot_y), abs=1e-6)
    # η̈ = g + J τ (δ = 0 here: neighbours have no torque, frames rotate uniformly)
    tl, tr = bodies[i].tau_l, bodies[i].tau_r
    assert d2[0] == pytest.approx(e0.g_x + e0.j_xl * tl + e0.j_xr * tr, abs=1e-3)
    assert d2[1] == pytest.approx(e0.g_y + e0.j_yl * tl + e0.j_yr * tr, abs=1e-3)


def test_the_printed_sign_of_the_g_y_neighbour_term_fails_the_same_check() -> None:
    """docs/design.md §4.3: with the paper's printed '-' in the y-row, η̈_y ≠ g_y + J_y τ."""
    rng = random.Random(99)
    f = paper_formation(5.0)
    bodies, i = _random_scene(rng, frame_offsets=False)
    bodies = {k: replace(b, w=0.6, frame_omega=0.6) if k != i else b for k, b in bodies.items()}
    e0, _, d2 = _fd_eta(f, bodies, i, "literal")
    sts = {k: state(b, VEH) for k, b in bodies.items()}
    # printed: g_y = f_y - (1/N) Σ (f_j,y - d ω_j² sin(φ + θ_j)), i.e. ours + (2/N) Σ d ω_j² sin(φ + θ_j)
    edges = f.in_edges[i]
    g_y_printed = e0.g_y + 2 / len(edges) * sum(
        e.d_m * sts[e.j].omega_radps ** 2 * math.sin(e.phi_rad + sts[e.j].yaw_rad) for e in edges
    )
    tl, tr = bodies[i].tau_l, bodies[i].tau_r
    assert d2[1] == pytest.approx(e0.g_y + e0.j_yl * tl + e0.j_yr * tr, abs=1e-3)
    assert abs(d2[1] - (g_y_printed + e0.j_yl * tl + e0.j_yr * tr)) > 0.1


def test_J_is_invertible_with_the_closed_form_determinant() -> None:
    f = paper_formation()
    for th in (0.0, 0.4, -2.0, math.pi):
        e = formation_error(f, 1, _st(0, 0, th), {0: _st(1, 1, 0)})
        det = e.j_xl * e.j_yr - e.j_xr * e.j_yl
        v = VEH
        expect = (
            2
            * v.inertia_kgm2
            * v.head_offset_m
            * v.half_track_m
            * v.mass_kg
            / (v.inertia_kgm2 * v.mass_kg * v.wheel_radius_m) ** 2
        )
        assert det == pytest.approx(expect, rel=1e-12)


def test_head_acceleration_is_f_plus_J_tau() -> None:
    rng = random.Random(5)
    bodies, i = _random_scene(rng, frame_offsets=False)
    f = paper_formation()
    b = bodies[i]
    hstep = 1e-3
    sm, sp = state(rk4(b, VEH, -hstep, 10), VEH), state(rk4(b, VEH, hstep, 10), VEH)
    s0 = state(b, VEH)
    ax = (sp.x_m - 2 * s0.x_m + sm.x_m) / hstep**2
    ay = (sp.y_m - 2 * s0.y_m + sm.y_m) / hstep**2
    e0 = formation_error(f, i, s0, {k: state(bb, VEH) for k, bb in bodies.items()})
    assert head_acceleration(e0, b.tau_l, b.tau_r) == pytest.approx((ax, ay), abs=2e-4)


def test_feedforward_removes_the_neighbours_accelerations_from_delta() -> None:
    """With feed-forward, neighbours that accelerate (torques, frame angular acceleration) are in g."""
    rng = random.Random(11)
    f = paper_formation(2.0)
    bodies, i = _random_scene(rng, frame_offsets=False)
    # all robots accelerate; each frame is the robot's own heading, so α_F = ω̇
    veh = VEH
    bodies = {k: replace(b, tau_l=rng.uniform(-2, 2), tau_r=rng.uniform(-2, 2)) for k, b in bodies.items()}
    hstep = 1e-3

    def snap(t: float) -> dict[int, RobotState]:
        out = {}
        for k, b in bodies.items():
            bb = rk4(b, veh, t, 20)
            bb = replace(bb, frame_yaw=bb.th, frame_omega=bb.w)
            out[k] = state(bb, veh)
        return out

    s0 = snap(0.0)
    ff = {}
    for k, b in bodies.items():
        e_k = formation_error(f, i, s0[k], s0)  # only f_k, J_k of robot k are used below
        ax, ay = head_acceleration(e_k, b.tau_l, b.tau_r)
        alpha = veh.half_track_m * (b.tau_r - b.tau_l) / (veh.inertia_kgm2 * veh.wheel_radius_m)
        ff[k] = replace(s0[k], ax_mps2=ax, ay_mps2=ay, frame_alpha_radps2=alpha)
    em = formation_error(f, i, snap(-hstep)[i], snap(-hstep))
    ep = formation_error(f, i, snap(hstep)[i], snap(hstep))
    e0 = formation_error(f, i, s0[i], s0)
    e_ff = formation_error(f, i, ff[i], ff, feedforward=True)
    tl, tr = bodies[i].tau_l, bodies[i].tau_r
    ddx = (ep.eta_x - 2 * e0.eta_x + em.eta_x) / hstep**2
    ddy = (ep.eta_y - 2 * e0.eta_y + em.eta_y) / hstep**2
    assert ddx == pytest.approx(e_ff.g_x + e_ff.j_xl * tl + e_ff.j_xr * tr, abs=5e-4)
    assert ddy == pytest.approx(e_ff.g_y + e_ff.j_yl * tl + e_ff.j_yr * tr, abs=5e-4)
    # without feed-forward the same neighbours' accelerations are a disturbance δ ≠ 0
    assert (
        abs(ddx - (e0.g_x + e0.j_xl * tl + e0.j_xr * tr)) > 1e-2
        or abs(ddy - (e0.g_y + e0.j_yl * tl + e0.j_yr * tr)) > 1e-2
    )


def test_residual_is_what_eq7_leaves_out() -> None:
    """residual: (η̇(t + dt) - η̇(t)) / dt - g - J τ, i.e. δ of eq. (7) over one step."""
    j = (0.5, 0.4, -0.3, 0.7)
    before = FormationError(0.1, -0.2, 0.03, -0.04, 0.2, -0.1, *j, 0.0, 0.0)
    tl, tr, dt = 0.6, -0.2, 0.01
    delta = (0.05, -0.07)
    acc = (0.2 + j[0] * tl + j[1] * tr + delta[0], -0.1 + j[2] * tl + j[3] * tr + delta[1])
    after = replace(before, eta_dot_x=0.03 + dt * acc[0], eta_dot_y=-0.04 + dt * acc[1])
    assert residual(before, after, dt, tl, tr) == pytest.approx(delta, abs=1e-12)


def test_feedforward_removes_the_residual_of_a_turn_step() -> None:
    """δ_i = η̈ - g - J τ at the (shaped) step of the chain's turn rate, from the true states of the closed
    loop (hil_mock.matrix.measure_residual): without the neighbours' accelerations and the frame's angular
    acceleration in g it grows along the chain; with them it is two orders of magnitude smaller (what is
    left: one tick of zero-order hold)."""
    from hil_mock.matrix import measure_residual

    res = measure_residual("chain-4", 13.5, 16.0)
    without = [res[i]["peak_without_ff"] for i in (1, 2, 3)]
    with_ff = [res[i]["peak_with_ff"] for i in (1, 2, 3)]
    assert without[0] < without[1] < without[2] and without[0] > 0.03
    assert all(w < 0.02 * wo for w, wo in zip(with_ff, without, strict=True)), res


# --- a rigid formation in a steady turn -------------------------------------------------------------------


def _rigid_turn(f, v_l: float, w_l: float, t: float) -> dict[int, RobotState]:
    """Every robot on its slot, the whole shape rotating with the leader (v_L, ω_L constant), head points."""
    h = VEH.head_offset_m
    th_l = w_l * t
    # the leader's centroid runs on a circle of radius v/ω from the origin; its head point is h ahead
    if abs(w_l) < 1e-12:
        cx, cy = v_l * t, 0.0
    else:
        cx, cy = v_l * math.sin(th_l) / w_l, v_l * (1.0 - math.cos(th_l)) / w_l
    px, py = cx + h * math.cos(th_l), cy + h * math.sin(th_l)
    vlx = v_l * math.cos(th_l) - h * w_l * math.sin(th_l)
    vly = v_l * math.sin(th_l) + h * w_l * math.cos(th_l)
    lead = RobotState(px, py, th_l, v_l, w_l, th_l, w_l)
    out = {f.leader_id: lead}
    for i in f.followers:
        x, y = f.desired_position(i, lead)
        rx, ry = x - px, y - py
        vx, vy = vlx - w_l * ry, vly + w_l * rx  # rigid-body velocity of the slot
        speed2 = vx * vx + vy * vy - (h * w_l) ** 2
        assert speed2 > 0
        v = math.sqrt(speed2)
        th = math.atan2(vy, vx) - math.atan2(h * w_l, v)  # R(θ)(v, hω) = (vx, vy)
        out[i] = RobotState(x, y, th, v, w_l, th_l, w_l)
    return out


@pytest.mark.parametrize(("side", "v_l", "w_l"), [(0.9, 0.1, 0.08), (10.0, 1.0, 300 * 6.98e-5)])
def test_steady_turn_literal_eq5_deforms_formation_frame_does_not(
    side: float, v_l: float, w_l: float
) -> None:
    f = paper_formation(side)
    sts = _rigid_turn(f, v_l, w_l, t=7.0)
    # the construction is right: the leader's head point velocity from the closed form matches ṗ
    worst_literal = 0.0
    for i in f.followers:
        ef = formation_error(f, i, sts[i], sts, "formation")
        assert math.hypot(ef.eta_x, ef.eta_y) < 1e-9
        assert math.hypot(ef.eta_dot_x, ef.eta_dot_y) < 1e-9
        # a steady rigid turn needs zero torque (v, ω constant): η̈ = g must vanish too
        assert math.hypot(ef.g_x, ef.g_y) < 1e-9
        el = formation_error(f, i, sts[i], sts, "literal")
        worst_literal = max(worst_literal, math.hypot(el.eta_x, el.eta_y))
    # the literal reading sees the rigid shape as deformed by a visible amount (≥ 1% of the side)
    assert worst_literal > 0.01 * side


def test_rigid_turn_helper_is_consistent_with_the_error_model() -> None:
    """The rigid-turn scene satisfies its own kinematics: head points move as ṗ = R(θ)(v, hω)."""
    f = paper_formation(0.9)
    a, b = _rigid_turn(f, 0.1, 0.08, 3.0), _rigid_turn(f, 0.1, 0.08, 3.0 + 1e-6)
    h = VEH.head_offset_m
    for k, s in a.items():
        vx = s.v_mps * math.cos(s.yaw_rad) - h * s.omega_radps * math.sin(s.yaw_rad)
        vy = s.v_mps * math.sin(s.yaw_rad) + h * s.omega_radps * math.cos(s.yaw_rad)
        assert (b[k].x_m - s.x_m) / 1e-6 == pytest.approx(vx, abs=1e-6)
        assert (b[k].y_m - s.y_m) / 1e-6 == pytest.approx(vy, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-1e3, 1e3),
    st.floats(-1e3, 1e3),
    st.floats(-10, 10),
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(-10, 10),
    st.floats(-5, 5),
)
def test_formation_error_is_finite(
    x: float, y: float, th: float, v: float, w: float, fy: float, fw: float
) -> None:
    f = paper_formation()
    nb = RobotState(x, y, th, v, w, fy, fw)
    own = RobotState(-x, y, -th, w, v, fy, fw)
    e = formation_error(f, 3, own, {1: nb, 2: own})
    assert all(math.isfinite(getattr(e, n)) for n in e.__dataclass_fields__)


def test_from_config_needs_a_slot_per_robot() -> None:
    from onboard.core.formation import Formation
    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-experiment")
    assert Formation.from_config(cfg).ids == (0, 1, 2, 3)
    slots = dict(cfg.shape.slots)
    del slots[3]
    bad = replace(cfg, shape=ShapeConfig(slots=slots, edges=((0, 1), (0, 2))))
    with pytest.raises(FleetConfigError, match="do not match"):
        Formation.from_config(bad)


def test_initial_states_propagate_the_leaders_frame() -> None:
    from onboard.core.formation import Formation, initial_states
    from onboard.fleetfile import load_scenario

    cfg = load_scenario("paper-simulation")
    f = Formation.from_config(cfg)
    sts = initial_states(cfg, f)
    assert f.topo_order == (0, 1, 2, 3)
    lead = cfg.robot(0).initial_pose
    for k, s in sts.items():
        pose = cfg.robot(k).initial_pose
        assert s.yaw_rad == pose.yaw_rad  # each robot keeps its own heading ...
        assert s.frame_yaw_rad == pytest.approx(lead.yaw_rad)  # ... and carries the leader's frame
        assert s.x_m == pytest.approx(pose.x_m + VEH.head_offset_m * math.cos(pose.yaw_rad))
    assert sts[3].v_mps == 0.6
