"""Formation geometry and the formation tracking error (the paper's Section II-B, eq. 4-7;
docs/design.md §4.1-§4.3).

Shape: slots are head-point positions in the leader's frame (x forward, y left). For a directed edge (j, i)
(i reads j) the paper's constants d_ji, φ_ji of eq. (5) follow from

    slot_i - slot_j = -d_ji [cos φ_ji, sin φ_ji]        (in the leader frame, i.e. with heading 0)

so the desired vector from p_j to p_i in the world is D_ji = -d_ji [cos(φ_ji + θ), sin(φ_ji + θ)] with θ the
formation heading (docs/design.md §4.1, ``frame="formation"``: θ = θ_F,j, the neighbour's published formation
frame) or the neighbour's own heading θ_j (eq. 5 read literally, ``frame="literal"``).

Error (eq. 6), with l_ij/l_ii = -1/N_i over the N_i in-neighbours of i:

    η_i = p_i - (1/N_i) Σ_j (p_j + D_ji)
    η̇_i = ṗ_i - (1/N_i) Σ_j (ṗ_j + Ḋ_ji),   ṗ = [v cos θ - h ω sin θ, v sin θ + h ω cos θ]
    η̈_i = g_i + J_i τ_i + δ_i                                                         (eq. 7)

g_i = f_i - (1/N_i) Σ_j (f_j + d_ji ω_j² [cos(φ_ji + θ_j), sin(φ_ji + θ_j)]), with the y-row sign of the
neighbour term corrected to + (docs/design.md §4.3), f_i = [-v ω sin θ - h ω² cos θ, v ω cos θ - h ω² sin θ]
from the own robot's v, ω, θ. In the formation frame the D terms use θ_F,j and ω_F,j. The neighbours'
torques and the frame's angular acceleration are not in g (they are part of δ_i) unless
``feedforward=True`` (docs/design.md §4.10): then each neighbour's published head-point acceleration
(ax, ay) replaces f_j and the frame's angular acceleration α_F,j adds d α_F [sin(φ+θ_F), -cos(φ+θ_F)]
to D̈_ji.

η̇ is computed from velocities and headings, never by differentiating positions.
The per-tick functions use :mod:`math` on plain floats (no numpy on 2-vectors).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal

from onboard.core.config import FleetConfigError, ShapeConfig
from onboard.core.model import RobotState, VehicleParams
from onboard.core.values import fast_frozen

if TYPE_CHECKING:
    from onboard.core.config import FleetConfig

Frame = Literal["formation", "literal"]

AXES = ("x", "y")
"""The world axes of η (eq. 6), as they suffix every per-axis quantity (η_x, ``eta_x_m``, ``<i>.S_y``)."""


@dataclass(frozen=True)
class Edge:
    """Directed edge (j, i): i reads j. d_m = d_ji, phi_rad = φ_ji (eq. 5), dx_m/dy_m = slot_i - slot_j."""

    j: int
    i: int
    d_m: float
    phi_rad: float
    dx_m: float
    dy_m: float


@dataclass(frozen=True)
class Formation:
    """The shape, its graph and the nominal vehicle (for h and J). Built by :func:`build_formation`."""

    leader_id: int
    ids: tuple[int, ...]
    slots: Mapping[int, tuple[float, float]]
    edges: tuple[Edge, ...]
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    in_edges: Mapping[int, tuple[Edge, ...]] = field(default_factory=lambda: MappingProxyType({}))
    topo_order: tuple[int, ...] = ()
    """Leader first, every robot after all its in-neighbours: the order in which frames propagate."""

    @property
    def followers(self) -> tuple[int, ...]:
        return tuple(k for k in self.ids if k != self.leader_id)

    def in_neighbours(self, i: int) -> tuple[int, ...]:
        """The j of every edge (j, i), in file order (empty for the leader)."""
        return tuple(e.j for e in self.in_edges.get(i, ()))

    def edge(self, j: int, i: int) -> Edge:
        for e in self.in_edges.get(i, ()):
            if e.j == j:
                return e
        raise KeyError(f"no edge ({j}, {i})")

    def laplacian(self) -> list[list[float]]:
        """The directed Laplacian of Section II-B, rows/columns in the order of ``ids``.

        l_ii = number of in-neighbours of i, l_ij = -1 if (j, i) is an edge (i reads j), else 0.
        """
        index = {k: n for n, k in enumerate(self.ids)}
        lap = [[0.0] * len(self.ids) for _ in self.ids]
        for e in self.edges:
            lap[index[e.i]][index[e.j]] -= 1.0
            lap[index[e.i]][index[e.i]] += 1.0
        return lap

    def desired_position(self, i: int, leader: RobotState) -> tuple[float, float]:
        """Where slot i is in the world for a leader head point and heading (rigid shape, formation frame)."""
        lx, ly = self.slots[self.leader_id]
        sx, sy = self.slots[i]
        c, s = math.cos(leader.frame_yaw_rad), math.sin(leader.frame_yaw_rad)
        dx, dy = sx - lx, sy - ly
        return leader.x_m + c * dx - s * dy, leader.y_m + s * dx + c * dy

    @staticmethod
    def from_config(cfg: FleetConfig) -> Formation:
        """The fleet file's formation; every robot must have a slot and every slot a robot."""
        robots = {r.id for r in cfg.robots}
        if robots != set(cfg.shape.slots):
            raise FleetConfigError(
                f"shape.slots: ids {sorted(cfg.shape.slots)} do not match the robots' ids {sorted(robots)}"
            )
        return build_formation(cfg.shape, cfg.leader_id, cfg.vehicle)


def build_formation(shape: ShapeConfig, leader_id: int, vehicle: VehicleParams | None = None) -> Formation:
    """Derive d_ji, φ_ji from the slots and check the graph (docs/design.md §4.2).

    Requirements (Section II-B): the leader has a slot and no in-edge; every follower has at least one
    in-neighbour; the graph is acyclic and every robot is reachable from the leader; slots of an edge differ.
    Raises :class:`FleetConfigError` otherwise.
    """
    slots = {int(k): (float(v[0]), float(v[1])) for k, v in shape.slots.items()}
    if leader_id not in slots:
        raise FleetConfigError(f"shape.slots: no slot for the leader {leader_id}")
    edges: list[Edge] = []
    seen: set[tuple[int, int]] = set()
    for n, (j, i) in enumerate(shape.edges):
        where = f"shape.edges[{n}]"
        if j == i:
            raise FleetConfigError(f"{where}: self-loop ({j}, {i})")
        for k in (j, i):
            if k not in slots:
                raise FleetConfigError(f"{where}: robot {k} has no slot")
        if i == leader_id:
            raise FleetConfigError(f"{where}: the leader {leader_id} must not read a neighbour")
        if (j, i) in seen:
            raise FleetConfigError(f"{where}: duplicate edge ({j}, {i})")
        seen.add((j, i))
        dx = slots[i][0] - slots[j][0]
        dy = slots[i][1] - slots[j][1]
        d = math.hypot(dx, dy)
        if d <= 1e-9:
            raise FleetConfigError(f"{where}: slots of {j} and {i} coincide")
        edges.append(Edge(j=j, i=i, d_m=d, phi_rad=math.atan2(-dy, -dx), dx_m=dx, dy_m=dy))
    ids = tuple(sorted(slots))
    in_edges: dict[int, tuple[Edge, ...]] = {k: tuple(e for e in edges if e.i == k) for k in ids}
    for k in ids:
        if k != leader_id and not in_edges[k]:
            raise FleetConfigError(f"shape.edges: follower {k} has no in-neighbour")
    # Acyclic and rooted at the leader: a topological order from the leader must reach every robot.
    order: list[int] = [leader_id]
    placed = {leader_id}
    while len(order) < len(ids):
        ready = [k for k in ids if k not in placed and all(e.j in placed for e in in_edges[k])]
        if not ready:
            rest = sorted(set(ids) - placed)
            raise FleetConfigError(
                f"shape.edges: robots {rest} are on a cycle or not reachable from the leader"
            )
        order.extend(ready)
        placed.update(ready)
    return Formation(
        leader_id=leader_id,
        ids=ids,
        slots=MappingProxyType(slots),
        edges=tuple(edges),
        vehicle=vehicle if vehicle is not None else VehicleParams(),
        in_edges=MappingProxyType(in_edges),
        topo_order=tuple(order),
    )


def formation_frame(
    formation: Formation, i: int, own: RobotState, neighbours: Mapping[int, RobotState]
) -> tuple[float, float]:
    """(θ_F, ω_F) of robot i (docs/design.md §4.1).

    The leader's frame is its own heading and yaw rate. A follower's is the circular mean of its
    in-neighbours' published frame headings and the mean of their frame rates. If the headings cancel
    (resultant shorter than 1e-9), the first in-neighbour's frame is used.
    """
    if i == formation.leader_id:
        return own.yaw_rad, own.omega_radps
    sx = sy = w = 0.0
    edges = formation.in_edges[i]
    for e in edges:
        nb = neighbours[e.j]
        sx += math.cos(nb.frame_yaw_rad)
        sy += math.sin(nb.frame_yaw_rad)
        w += nb.frame_omega_radps
    if sx * sx + sy * sy < 1e-18:
        first = neighbours[edges[0].j]
        return first.frame_yaw_rad, w / len(edges)
    return math.atan2(sy, sx), w / len(edges)


def initial_states(cfg: FleetConfig, formation: Formation | None = None) -> dict[int, RobotState]:
    """Every robot's state at t = 0 from the fleet file (head points from the centroid poses,
    docs/design.md §6).

    The formation frames are propagated along the graph (topological order): the leader's is its own
    heading and yaw rate, each follower's the circular mean of its in-neighbours' (:func:`formation_frame`).
    """
    f = formation if formation is not None else Formation.from_config(cfg)
    h = f.vehicle.head_offset_m
    out: dict[int, RobotState] = {}
    for k in f.topo_order:
        r = cfg.robot(k)
        s = RobotState.from_centroid(r.initial_pose, r.initial_v_mps, r.initial_omega_radps, h)
        th_f, w_f = formation_frame(f, k, s, out)
        out[k] = replace(s, frame_yaw_rad=th_f, frame_omega_radps=w_f)
    return out


def formation_frame_alpha(
    formation: Formation, i: int, own_alpha: float, neighbours: Mapping[int, RobotState]
) -> float:
    """The formation frame's angular acceleration α_F of robot i (feed-forward, docs/design.md §4.10).

    The leader's is its own commanded yaw acceleration ``own_alpha``; a follower's the mean of its
    in-neighbours' published ``frame_alpha_radps2``.
    """
    if i == formation.leader_id:
        return own_alpha
    edges = formation.in_edges[i]
    return sum([neighbours[e.j].frame_alpha_radps2 for e in edges]) / len(edges)  # a list: the faster sum


@fast_frozen
@dataclass(frozen=True)
class FormationError:
    """η_i, η̇_i, g_i, J_i of eq. (6)-(7) for one follower; η̈ = g + J τ + δ, τ = (τ_L, τ_R).

    J = [[j_xl, j_xr], [j_yl, j_yr]]. f_x, f_y: the own head point's torque-free acceleration f_i (eq. 7),
    so that the commanded head-point acceleration is f + J τ (see :func:`head_acceleration`).
    """

    eta_x: float
    eta_y: float
    eta_dot_x: float
    eta_dot_y: float
    g_x: float
    g_y: float
    j_xl: float
    j_xr: float
    j_yl: float
    j_yr: float
    f_x: float
    f_y: float


EtaTerms = tuple[tuple[int, int, float, float], ...]
"""Per in-edge (j, i) of a follower: (j, the robot whose heading turns the edge's offset, -dx, -dy)."""


def eta_terms(formation: Formation, i: int, frame: Frame, leader_id: int) -> EtaTerms:
    """The terms of follower i's η from positions and headings alone (eq. 6 without the speeds):

    η_i = p_i - (1/N_i) Σ_j (p_j - d_ji R(θ) [cos φ_ji, sin φ_ji]),  θ = θ_L (formation frame) or θ_j
    (literal), where d_ji R(0) [cos φ_ji, sin φ_ji] = slot_j - slot_i (the edge's -dx, -dy). What the
    simulator and the HIL fleet report as the true η, from the plants' true head points and headings."""
    if frame not in ("formation", "literal"):
        raise ValueError(f"frame must be 'formation' or 'literal', got {frame!r}")
    literal = frame == "literal"
    return tuple((e.j, e.j if literal else leader_id, -e.dx_m, -e.dy_m) for e in formation.in_edges[i])


def eta_from_positions(
    terms: EtaTerms,
    head_i: tuple[float, float],
    heads: Mapping[int, tuple[float, float]],
    rot: Mapping[int, tuple[float, float]],
) -> tuple[float, float]:
    """η_i = (η_x, η_y) of :func:`eta_terms` from follower i's head point ``head_i``, every robot's head point
    (``heads``) and (cos θ, sin θ) of every robot's heading (``rot``)."""
    sx = sy = 0.0
    for j, r, dx, dy in terms:
        c, s = rot[r]
        sx += heads[j][0] - (c * dx - s * dy)
        sy += heads[j][1] - (s * dx + c * dy)
    n = len(terms)
    return head_i[0] - sx / n, head_i[1] - sy / n


def formation_error(
    formation: Formation,
    i: int,
    own: RobotState,
    neighbours: Mapping[int, RobotState],
    frame: Frame = "formation",
    *,
    feedforward: bool = False,
) -> FormationError:
    """η_i (eq. 6), η̇_i, g_i and J_i (eq. 7) of follower i from its own and its in-neighbours' states.

    ``neighbours`` must hold every in-neighbour of i (extra entries are ignored); a missing one raises
    KeyError. See the module docstring for the frame options and ``feedforward``.
    """
    veh = formation.vehicle
    h = veh.head_offset_m
    literal = frame == "literal"
    if not literal and frame != "formation":
        raise ValueError(f"frame must be 'formation' or 'literal', got {frame!r}")
    sum_px = sum_py = sum_vx = sum_vy = sum_ax = sum_ay = 0.0
    edges = formation.in_edges[i]
    for e in edges:
        nb = neighbours[e.j]
        th_j = nb.yaw_rad
        w_j = nb.omega_radps
        v_j = nb.v_mps
        if literal:
            th_f, w_f, a_f = th_j, w_j, 0.0
        else:
            th_f, w_f, a_f = nb.frame_yaw_rad, nb.frame_omega_radps, nb.frame_alpha_radps2
        ang = e.phi_rad + th_f
        ca = math.cos(ang)
        sa = math.sin(ang)
        d = e.d_m
        cj = math.cos(th_j)
        sj = math.sin(th_j)
        # p_j + D_ji
        sum_px += nb.x_m - d * ca
        sum_py += nb.y_m - d * sa
        # ṗ_j + Ḋ_ji
        dw = d * w_f
        sum_vx += v_j * cj - h * w_j * sj + dw * sa
        sum_vy += v_j * sj + h * w_j * cj - dw * ca
        # f_j + D̈_ji (without the neighbour's torques and the frame's angular acceleration)
        dw2 = dw * w_f
        if feedforward:
            sum_ax += nb.ax_mps2 + dw2 * ca + d * a_f * sa
            sum_ay += nb.ay_mps2 + dw2 * sa - d * a_f * ca
        else:
            vw = v_j * w_j
            hw2 = h * w_j * w_j
            sum_ax += -vw * sj - hw2 * cj + dw2 * ca
            sum_ay += vw * cj - hw2 * sj + dw2 * sa
    inv_n = 1.0 / len(edges)
    th = own.yaw_rad
    c = math.cos(th)
    s = math.sin(th)
    v = own.v_mps
    w = own.omega_radps
    f_x = -v * w * s - w * w * h * c
    f_y = v * w * c - w * w * h * s
    m = veh.mass_kg
    iz = veh.inertia_kgm2
    hlm = h * veh.half_track_m * m
    k = 1.0 / (iz * m * veh.wheel_radius_m)
    # positional, in the field order (eta, eta_dot, g, J, f): a keyword call costs more than the rest here
    return FormationError(
        own.x_m - inv_n * sum_px,
        own.y_m - inv_n * sum_py,
        v * c - h * w * s - inv_n * sum_vx,
        v * s + h * w * c - inv_n * sum_vy,
        f_x - inv_n * sum_ax,
        f_y - inv_n * sum_ay,
        (iz * c + hlm * s) * k,
        (iz * c - hlm * s) * k,
        (iz * s - hlm * c) * k,
        (iz * s + hlm * c) * k,
        f_x,
        f_y,
    )


def head_acceleration(err: FormationError, tau_l_nm: float, tau_r_nm: float) -> tuple[float, float]:
    """The own head point's acceleration f + J τ for side torques τ (what a robot publishes as ax, ay)."""
    return (
        err.f_x + err.j_xl * tau_l_nm + err.j_xr * tau_r_nm,
        err.f_y + err.j_yl * tau_l_nm + err.j_yr * tau_r_nm,
    )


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
