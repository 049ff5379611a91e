"""The fast lockstep simulator: every robot's controller at the control rate (zero-order hold), every plant
at the physics rate, the neighbour exchange through :class:`hil_mock.network.Network`, true states.

One control tick at t_k = k / control_hz, robots in topological order (leader first):

1. the network hands over everything that has arrived by t_k;
2. each robot takes its own state (the plant's true head-point state: :meth:`Simulator.own_state`, the hook
   where sensing replaces it by an estimate) and its in-neighbours' latest received states, computes its
   formation frame (θ_F, ω_F) and its wheel torques, and publishes its state with θ_F, ω_F and the
   feed-forward accelerations;
3. one row of the trace is recorded (:mod:`hil_mock.report` documents the columns);
4. every plant integrates to t_{k+1} with its torques held, in physics steps of 1/physics_hz (≤ 1 ms); after
   every physics step the true formation error of every follower is checked against its funnel.

The true formation error at a physics step uses the true head points and, in the formation frame, the
leader's true heading (the frame every follower's θ_F tracks); with ``frame: literal`` the neighbours' own
headings. The controllers' own η (computed from what they received) is in the trace as ``<i>.eta_<a>_m``.

``run_sim(cfg, options) -> SimResult`` is the entry point; :class:`Simulator` is the reusable stepping loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, TypeVar

from hil_mock.network import Network
from hil_mock.plant import Plant
from hil_mock.report import AXES, WHEELS, Trace, build_report
from onboard.core.allocation import split_sides
from onboard.core.config import FleetConfig, fleet_to_data
from onboard.core.formation import (
    Formation,
    build_formation,
    formation_error,
    formation_frame,
    formation_frame_alpha,
)
from onboard.core.ftppc import FtppcParams, ftppc_step, init_ftppc
from onboard.core.leader import leader_reference, leader_torques
from onboard.core.model import RobotState, VehicleParams, WheelTorques

__all__ = [
    "ControllerKind",
    "FollowerOutput",
    "LeaderOutput",
    "SimOptions",
    "SimResult",
    "Simulator",
    "run_sim",
]

ControllerKind = Literal["ftppc", "ft"]


@dataclass(frozen=True)
class SimOptions:
    """Overrides of the fleet file for one run; None keeps the file's value.

    rate_hz: control rate; physics_hz: plant rate (its step is 1/physics_hz, at most 1 ms);
    duration_s: simulated time; controller: ``ftppc`` or ``ft``; delay_s, jitter_s, loss, seed: the
    neighbour exchange (network section); plant_vehicle: the plants' true parameters (model mismatch);
    disturbance_nm: the plants' bounded disturbance; record_every: record one trace row every N ticks.
    """

    rate_hz: float | None = None
    physics_hz: float | None = None
    duration_s: float | None = None
    controller: ControllerKind | None = None
    delay_s: float | None = None
    jitter_s: float | None = None
    loss: float | None = None
    seed: int | None = None
    plant_vehicle: VehicleParams | None = None
    disturbance_nm: float | None = None
    record_every: int = 1


@dataclass(frozen=True)
class LeaderOutput:
    """The leader's decision at one tick: wheel torques, the reference it tracks, its commanded ω̇."""

    torques: WheelTorques
    v_ref_mps: float
    omega_ref_radps: float
    alpha_cmd_radps2: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0


@dataclass(frozen=True)
class FollowerOutput:
    """A follower's decision at one tick: torques plus what the trace records (per axis x, y)."""

    torques: WheelTorques
    eta: tuple[float, float] = (math.nan, math.nan)
    s: tuple[float, float] = (math.nan, math.nan)
    xi: tuple[float, float] = (math.nan, math.nan)
    delta_hat: tuple[float, float] = (math.nan, math.nan)
    u: tuple[float, float] = (math.nan, math.nan)
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0


class LeaderController(Protocol):
    def step(self, t_s: float, own: RobotState) -> LeaderOutput: ...


class FollowerController(Protocol):
    def step(self, t_s: float, own: RobotState, neighbours: Mapping[int, RobotState]) -> FollowerOutput: ...

    def axis_k_s(self) -> dict[str, float]:
        """k_s per axis ("x", "y") as used (Remark 5 may enlarge it)."""
        ...


@dataclass
class SimResult:
    cfg: FleetConfig
    options: SimOptions
    trace: Trace
    sim_s: float
    wall_s: float
    report: dict[str, Any] = field(default_factory=dict)


def _effective_cfg(cfg: FleetConfig, opt: SimOptions) -> FleetConfig:
    """The fleet file with the options applied (rates, duration, controller kind, network, plant)."""
    rates = replace(
        cfg.rates,
        control_hz=_or(opt.rate_hz, cfg.rates.control_hz),
        physics_hz=_or(opt.physics_hz, cfg.rates.physics_hz),
    )
    if not (rates.control_hz > 0 and rates.physics_hz > 0):
        raise ValueError(
            f"rates must be > 0, got control {rates.control_hz} Hz, physics {rates.physics_hz} Hz"
        )
    net = cfg.network
    net = replace(
        net,
        delay_s=_or(opt.delay_s, net.delay_s),
        jitter_s=_or(opt.jitter_s, net.jitter_s),
        loss=_or(opt.loss, net.loss),
        seed=_or(opt.seed, net.seed),
    )
    plant = cfg.plant
    plant = replace(
        plant,
        vehicle=_or(opt.plant_vehicle, plant.vehicle),
        disturbance_nm=_or(opt.disturbance_nm, plant.disturbance_nm),
        seed=_or(opt.seed, plant.seed),
    )
    return replace(
        cfg,
        rates=rates,
        network=net,
        plant=plant,
        controller=replace(cfg.controller, kind=_or(opt.controller, cfg.controller.kind)),
        duration_s=_or(opt.duration_s, cfg.duration_s),
    )


T = TypeVar("T")


def _or(value: T | None, default: T) -> T:
    return default if value is None else value


def topological_order(formation: Formation) -> list[int]:
    """Leader first, then every follower after all of its in-neighbours."""
    order = [formation.leader_id]
    placed = {formation.leader_id}
    rest = list(formation.followers)
    while rest:
        ready = [k for k in rest if all(j in placed for j in formation.in_neighbours(k))]
        if not ready:
            raise ValueError(f"robots {rest} are on a cycle or unreachable")
        order.extend(ready)
        placed.update(ready)
        rest = [k for k in rest if k not in placed]
    return order


# Controller factories: (cfg, formation, robot_id, initial states of everyone) -> controller.
LeaderFactory = Callable[[FleetConfig, Formation, int], LeaderController]
FollowerFactory = Callable[[FleetConfig, Formation, int, Mapping[int, RobotState]], FollowerController]


class Simulator:
    """The lockstep loop over plants, controllers and the network. Reusable: construct, then :meth:`run`
    (or :meth:`tick` / :meth:`advance_physics` step by step)."""

    def __init__(
        self,
        cfg: FleetConfig,
        options: SimOptions | None = None,
        *,
        leader_factory: LeaderFactory | None = None,
        follower_factory: FollowerFactory | None = None,
    ) -> None:
        self.options = options or SimOptions()
        self.cfg = cfg = _effective_cfg(cfg, self.options)
        self.formation = build_formation(cfg.shape, cfg.leader_id, cfg.vehicle)
        self.order = topological_order(self.formation)
        self.leader_id = cfg.leader_id
        self.followers = [k for k in self.order if k != self.leader_id]
        self._in_nbs = {i: self.formation.in_neighbours(i) for i in self.followers}
        self.dt_s = 1.0 / cfg.rates.control_hz
        self.n_sub = max(1, math.ceil(self.dt_s * cfg.rates.physics_hz - 1e-9))
        self.h_s = self.dt_s / self.n_sub
        if self.h_s > 1e-3 + 1e-12:
            raise ValueError(f"physics step {self.h_s * 1e3:.3f} ms exceeds 1 ms")
        self.plants: dict[int, Plant] = {r.id: Plant.from_config(cfg, r.id) for r in cfg.robots}
        for p in self.plants.values():
            p.max_step_s = self.h_s
        self.network: Network[RobotState] = Network.from_config(cfg.shape.edges, cfg.network)
        self.frame = cfg.controller.frame
        # Initial published states: every robot knows the others' initial states (formation frame = leader's).
        lead0 = self.plants[self.leader_id].robot_state()
        self.published: dict[int, RobotState] = {}
        for k in self.order:
            s = self.plants[k].robot_state()
            self.published[k] = replace(s, frame_yaw_rad=lead0.yaw_rad, frame_omega_radps=lead0.omega_radps)
        for k in self.order:
            self.network.prime(k, self.published[k], 0.0)
        lf = leader_factory or default_leader_factory
        ff = follower_factory or default_follower_factory
        self.leader_ctl = lf(cfg, self.formation, self.leader_id)
        self.follower_ctl = {i: ff(cfg, self.formation, i, self.published) for i in self.followers}
        self.t_s = 0.0
        self.k = 0
        self._init_trace()
        self._init_true_eta()
        self._margin_since_row = {f"{i}{a}": math.inf for i in self.followers for a in AXES}

    # -------------------------------------------------------------------------------- trace

    def _init_trace(self) -> None:
        cols = ["t_s", "ref.v_mps", "ref.omega_radps"]
        for k in self.order:
            cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps")]
            cols += [f"{k}.tau_{w}_nm" for w in WHEELS]
        for i in self.followers:
            for q in ("eta_{a}_m", "S_{a}", "xi_{a}", "delta_hat_{a}", "u_{a}", "margin_{a}"):
                cols += [f"{i}." + q.format(a=a) for a in AXES]
        cfg = self.cfg
        self.trace = Trace(
            cols,
            {
                "scenario": cfg.name,
                "fleet": fleet_to_data(cfg),
                "controller": cfg.controller.kind,
                "mode": cfg.controller.mode,
                "frame": cfg.controller.frame,
                "control_hz": cfg.rates.control_hz,
                "physics_hz": 1.0 / self.h_s,
                "ids": list(self.order),
                "leader_id": self.leader_id,
                "network": {
                    "delay_s": cfg.network.delay_s,
                    "jitter_s": cfg.network.jitter_s,
                    "loss": cfg.network.loss,
                    "seed": cfg.network.seed,
                },
                "k_s": {
                    f"{i}{a}": ks for i, ctl in self.follower_ctl.items() for a, ks in ctl.axis_k_s().items()
                },
            },
        )

    # -------------------------------------------------------------------------------- true η

    def _init_true_eta(self) -> None:
        """Precompute the true-η terms of every follower i (module docstring):

        η_i = p_i - (1/N_i) Σ_j (p_j - d_ji R(θ) [cos φ_ji, sin φ_ji]),  θ = θ_L (formation) or θ_j (literal),

        where d_ji R(0) [cos φ_ji, sin φ_ji] = slot_j - slot_i; per edge (j, rotation source, -dx, -dy)."""
        literal = self.frame == "literal"
        self._eta_terms: list[tuple[int, tuple[tuple[int, int, float, float], ...]]] = []
        for i in self.followers:
            edges = self.formation.in_edges[i]
            terms = tuple((e.j, e.j if literal else self.leader_id, -e.dx_m, -e.dy_m) for e in edges)
            self._eta_terms.append((i, terms))

    def true_eta(self) -> dict[int, tuple[float, float]]:
        """η of every follower from the true states now (see the module docstring)."""
        heads = {k: p.head_xy() for k, p in self.plants.items()}
        rot = {k: (math.cos(p.pose.yaw_rad), math.sin(p.pose.yaw_rad)) for k, p in self.plants.items()}
        out: dict[int, tuple[float, float]] = {}
        for i, terms in self._eta_terms:
            sx = sy = 0.0
            for j, r, dx, dy in terms:
                c, s = rot[r]
                sx += heads[j][0] - (c * dx - s * dy)
                sy += heads[j][1] - (s * dx + c * dy)
            n = len(terms)
            out[i] = (heads[i][0] - sx / n, heads[i][1] - sy / n)
        return out

    # -------------------------------------------------------------------------------- the loop

    def own_state(self, robot_id: int) -> RobotState:
        """What robot ``robot_id`` knows of itself at this tick: the true head-point state (sensing hook)."""
        return self.plants[robot_id].robot_state()

    def tick(self) -> None:
        """One control tick at self.t_s: decide, publish, record (no physics)."""
        t = self.t_s
        net = self.network
        net.deliver(t)
        lid = self.leader_id
        lead_own = self.own_state(lid)
        lout = self.leader_ctl.step(t, lead_own)
        self.plants[lid].set_torques(lout.torques)
        pub = _published(
            lead_own,
            lead_own.yaw_rad,
            lead_own.omega_radps,
            lout.ax_mps2,
            lout.ay_mps2,
            lout.alpha_cmd_radps2,
        )
        self.published[lid] = pub
        net.send(t, lid, pub)
        fouts: dict[int, FollowerOutput] = {}
        formation = self.formation
        for i in self.followers:
            nbs: dict[int, RobotState] = {}
            for j in self._in_nbs[i]:
                got = net.latest(i, j)
                assert got is not None  # primed at construction
                nbs[j] = got.message
            own = self.own_state(i)
            th_f, w_f = formation_frame(formation, i, own, nbs)
            own = _published(own, th_f, w_f)
            out = self.follower_ctl[i].step(t, own, nbs)
            fouts[i] = out
            self.plants[i].set_torques(out.torques)
            alpha_f = formation_frame_alpha(formation, i, 0.0, nbs)
            pub = _published(own, th_f, w_f, out.ax_mps2, out.ay_mps2, alpha_f)
            self.published[i] = pub
            net.send(t, i, pub)
        if self.k % self.options.record_every == 0:
            self._record(lout, fouts)

    def _record(self, lout: LeaderOutput, fouts: Mapping[int, FollowerOutput]) -> None:
        if self.k == 0:
            # the margin at t = 0 itself
            self._check_funnel(self.t_s)
        vals: list[float] = [self.t_s, lout.v_ref_mps, lout.omega_ref_radps]
        for k in self.order:
            p = self.plants[k]
            hx, hy = p.head_xy()
            pose = p.pose
            tq = p.applied_torques
            vals += [hx, hy, pose.yaw_rad, p.v_mps, p.omega_radps, tq.fl_nm, tq.rl_nm, tq.fr_nm, tq.rr_nm]
        for i in self.followers:
            o = fouts[i]
            vals += [*o.eta, *o.s, *o.xi, *o.delta_hat, *o.u]
            for a in AXES:
                key = f"{i}{a}"
                vals.append(self._margin_since_row[key])
                self._margin_since_row[key] = math.inf
        self.trace.append_values(vals)

    def _check_funnel(self, t_s: float) -> None:
        """Fold the true η's funnel margins at t_s into the running minimum (slow path, used at t = 0)."""
        f = self.cfg.funnel
        rho = (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * t_s) + f.rho_inf_m
        lo = f.k_eta * rho
        ms = self._margin_since_row
        for i, (ex, ey) in self.true_eta().items():
            ms[f"{i}x"] = min(ms[f"{i}x"], 1.0 - ex / rho, 1.0 + ex / lo)
            ms[f"{i}y"] = min(ms[f"{i}y"], 1.0 - ey / rho, 1.0 + ey / lo)

    def advance_physics(self) -> None:
        """Integrate every plant over one control period, checking the funnel after every physics step."""
        n, h = self.n_sub, self.h_s
        rec = {k: p.advance_n(n, h, record=True) for k, p in self.plants.items()}
        f = self.cfg.funnel
        # ρ(t + h) - ρ∞ = (ρ(t) - ρ∞) e^(-k h): one exp per control period
        decay = math.exp(-f.k_rho_per_s * h)
        excess0 = (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * self.t_s)
        rho_inf, k_eta = f.rho_inf_m, f.k_eta
        ms = self._margin_since_row
        for i, terms in self._eta_terms:
            px, py = rec[i][0], rec[i][1]
            edges = [(rec[j][0], rec[j][1], rec[r][2], rec[r][3], dx, dy) for j, r, dx, dy in terms]
            inv_n = 1.0 / len(edges)
            kx, ky = f"{i}x", f"{i}y"
            mx, my = ms[kx], ms[ky]
            e = excess0
            for s in range(n):
                e *= decay
                rho = e + rho_inf
                sx = sy = 0.0
                for bx, by, bc, bs, dx, dy in edges:
                    c, sn = bc[s], bs[s]
                    sx += bx[s] - (c * dx - sn * dy)
                    sy += by[s] - (sn * dx + c * dy)
                ex = px[s] - sx * inv_n
                ey = py[s] - sy * inv_n
                lo = k_eta * rho
                m = 1.0 - ex / rho
                if m < mx:
                    mx = m
                m = 1.0 + ex / lo
                if m < mx:
                    mx = m
                m = 1.0 - ey / rho
                if m < my:
                    my = m
                m = 1.0 + ey / lo
                if m < my:
                    my = m
            ms[kx], ms[ky] = mx, my
        self.k += 1
        self.t_s = self.k * self.dt_s

    def run(self) -> SimResult:
        n_ticks = round(self.cfg.duration_s / self.dt_s)
        wall0 = time.perf_counter()
        for _ in range(n_ticks):
            self.tick()
            self.advance_physics()
        # the final state at t = duration (decided but not applied)
        self.options = replace(self.options, record_every=1)
        self.tick()
        wall = time.perf_counter() - wall0
        sim_s = n_ticks * self.dt_s
        self.trace.meta.update(
            {"sim_s": sim_s, "wall_s": wall, "speed_x": sim_s / wall if wall > 0 else None}
        )
        result = SimResult(self.cfg, self.options, self.trace, sim_s, wall)
        result.report = build_report(self.cfg, self.trace)
        return result


def _published(
    s: RobotState,
    frame_yaw: float,
    frame_omega: float,
    ax: float = 0.0,
    ay: float = 0.0,
    frame_alpha: float = 0.0,
) -> RobotState:
    """``s`` with the formation frame and feed-forward fields set (a plain constructor call: this runs
    several times per tick, and dataclasses.replace costs several times more)."""
    return RobotState(
        s.x_m, s.y_m, s.yaw_rad, s.v_mps, s.omega_radps, frame_yaw, frame_omega, ax, ay, frame_alpha
    )


def run_sim(cfg: FleetConfig, options: SimOptions | None = None) -> SimResult:
    """Run a scenario in the lockstep simulator and build its report."""
    return Simulator(cfg, options).run()


# ------------------------------------------------------------------------------------------------ controllers


def default_leader_factory(cfg: FleetConfig, formation: Formation, robot_id: int) -> LeaderController:
    return VelocityTrackerLeader(cfg)


def default_follower_factory(
    cfg: FleetConfig, formation: Formation, robot_id: int, initial: Mapping[int, RobotState]
) -> FollowerController:
    return CoreFollower(cfg, formation, robot_id, initial)


class CoreFollower:
    """A follower running the onboard core: :func:`formation_error` then the FT-PPC step (or, with
    ``controller.kind: ft``, the comparison law of :mod:`onboard.core.ft`). Feed-forward of the
    neighbours' published accelerations (DESIGN.md §4.10) is on in ``mode: robust``, off in ``paper``."""

    def __init__(
        self, cfg: FleetConfig, formation: Formation, robot_id: int, initial: Mapping[int, RobotState]
    ) -> None:
        self.formation = formation
        self.i = robot_id
        self.params = FtppcParams.from_config(cfg)
        self.frame = cfg.controller.frame
        self.feedforward = cfg.controller.mode == "robust"
        self.dt_s = 1.0 / cfg.rates.control_hz
        if cfg.controller.kind == "ft":
            from onboard.core.ft import ft_step

            self._step = ft_step
        else:
            self._step = ftppc_step
        own = initial[robot_id]
        err = formation_error(formation, robot_id, own, initial, self.frame, feedforward=self.feedforward)
        self.state = init_ftppc(self.params, 0.0, err)
        self.notes = self.state.notes

    def axis_k_s(self) -> dict[str, float]:
        return {"x": self.state.k_s_x, "y": self.state.k_s_y}

    def step(self, t_s: float, own: RobotState, neighbours: Mapping[int, RobotState]) -> FollowerOutput:
        err = formation_error(
            self.formation, self.i, own, neighbours, self.frame, feedforward=self.feedforward
        )
        self.state, out = self._step(self.params, self.state, t_s, self.dt_s, err)
        return FollowerOutput(
            torques=out.wheels,
            eta=(out.eta_x, out.eta_y),
            s=(out.s_x, out.s_y),
            xi=(out.xi_x, out.xi_y),
            delta_hat=(out.delta_hat_x, out.delta_hat_y),
            u=(out.u_x, out.u_y),
            ax_mps2=out.ax_cmd,
            ay_mps2=out.ay_cmd,
        )


class VelocityTrackerLeader:
    """The leader: :func:`onboard.core.leader.leader_reference` and the computed-torque velocity tracker
    :func:`onboard.core.leader.leader_torques`; publishes its commanded head-point acceleration
    p̈ = R(θ) [v̇ - h ω², v ω + h ω̇] and ω̇ (from the saturated torques, on the nominal model)."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        self.p = cfg.vehicle

    def step(self, t_s: float, own: RobotState) -> LeaderOutput:
        cfg, p = self.cfg, self.p
        ref = leader_reference(cfg.leader, t_s)
        tl, tr = leader_torques(
            p, cfg.leader, ref, own.v_mps, own.omega_radps, cfg.controller.torque_limit_nm
        )
        a_v = (tl + tr) / (p.mass_kg * p.wheel_radius_m)
        a_w = p.half_track_m * (tr - tl) / (p.inertia_kgm2 * p.wheel_radius_m)
        c, s = math.cos(own.yaw_rad), math.sin(own.yaw_rad)
        h, w = p.head_offset_m, own.omega_radps
        along = a_v - h * w * w
        across = own.v_mps * w + h * a_w
        return LeaderOutput(
            split_sides(tl, tr),
            ref.v_mps,
            ref.omega_radps,
            alpha_cmd_radps2=a_w,
            ax_mps2=c * along - s * across,
            ay_mps2=s * along + c * across,
        )
