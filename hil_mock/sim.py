"""The fast lockstep simulator: every robot's controller at the control rate (zero-order hold), every plant
at the physics rate, the neighbour exchange through :class:`hil_mock.network.Network`, true states.

One control tick at t_k = k / control_hz, robots in topological order (leader first):

1. the network hands over everything that has arrived by t_k;
2. each robot takes its own state (the plant's true head-point state: :meth:`Simulator.own_state`, the hook
   where sensing replaces it by an estimate) and its in-neighbours' latest received states, and runs the
   daemon's own per-robot step (:mod:`onboard.core.robot`: formation frame, η, FT-PPC or FT, torques; the
   leader's velocity tracker), then publishes its state with θ_F, ω_F and the feed-forward accelerations;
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

import numpy as np

from hil_mock.network import Network
from hil_mock.plant import Plant, advance_plants
from hil_mock.report import Trace, build_report
from hil_mock.sensors import FleetSensing
from onboard.core.config import FleetConfig, fleet_to_data
from onboard.core.formation import (
    AXES,
    EtaTerms,
    Formation,
    build_formation,
    eta_from_positions,
    eta_terms,
    initial_states,
)
from onboard.core.ftppc import FtppcState
from onboard.core.laws import RECORDED_COLUMNS, follower_law
from onboard.core.model import WHEELS, RobotState, VehicleParams
from onboard.core.robot import FollowerController, LeaderController, StepOutput

__all__ = [
    "ControllerKind",
    "SimOptions",
    "SimResult",
    "Simulator",
    "run_sim",
]

ControllerKind = Literal["ftppc", "ft"]

PROGRESS_EVERY_TICKS = 10
"""How often :meth:`Simulator.run` reports its progress (the callback throttles its own output)."""

VECTORISE_MIN_ROBOTS = 32
"""From this many robots on (and without ``sensors``), the physics and the funnel check run vectorised over
the robots (:func:`hil_mock.plant.advance_plants`, numpy); below, numpy's per-call cost outweighs it. The
results are the same either way (tests/test_sim.py)."""


@dataclass(frozen=True)
class SimOptions:
    """Overrides of the fleet file for one run; None keeps the file's value.

    rate_hz: control rate; physics_hz: plant rate (its step is 1/physics_hz, at most 1 ms);
    duration_s: simulated time; controller: ``ftppc`` or ``ft``; delay_s, jitter_s, loss, seed: the
    neighbour exchange (network section); plant_vehicle: the plants' true parameters (model mismatch);
    disturbance_nm: the plants' bounded disturbance; record_every: record one trace row every N ticks.
    sensors: each robot controls on (and publishes) its own estimate from the sensor models, with telemetry
    at the fleet file's rate (hil_mock.sensors.FleetSensing); the report adds ``estimator``.
    mode: the controller mode, ``paper`` (the law as printed) or ``robust`` (docs/robustness.md).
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
    sensors: bool = False
    mode: Literal["paper", "robust"] | None = None


class LeaderCtl(Protocol):
    def step(self, t_s: float, own: RobotState) -> StepOutput: ...


class FollowerCtl(Protocol):
    state: FtppcState | None

    def start(self, t_s: float, own: RobotState, neighbours: Mapping[int, RobotState]) -> tuple[str, ...]: ...

    def step(
        self,
        t_s: float,
        dt_s: float,
        own: RobotState,
        neighbours: Mapping[int, RobotState],
        ages_s: Mapping[int, float] | None = None,
    ) -> StepOutput: ...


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
        controller=replace(
            cfg.controller,
            kind=_or(opt.controller, cfg.controller.kind),
            mode=_or(opt.mode, cfg.controller.mode),
        ),
        duration_s=_or(opt.duration_s, cfg.duration_s),
    )


T = TypeVar("T")


def _or(value: T | None, default: T) -> T:
    return default if value is None else value


# Controller factories (default: the daemon's own per-robot step, onboard.core.robot).
LeaderFactory = Callable[[FleetConfig, int], LeaderCtl]
FollowerFactory = Callable[[FleetConfig, Formation, int], FollowerCtl]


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
        self.order = list(self.formation.topo_order)  # leader first, neighbours before readers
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
        self.sensing = FleetSensing(cfg, self.plants) if self.options.sensors else None
        self.network: Network[RobotState] = Network.from_config(cfg.shape.edges, cfg.network)
        self.frame = cfg.controller.frame
        # the per-axis quantities of the law's trace columns (onboard.core.laws), StepOutput field names
        self.recorded = follower_law(cfg.controller.kind).recorded
        # Initial published states: every robot knows the others' initial states (formation frame = leader's).
        self.published: dict[int, RobotState] = initial_states(cfg, self.formation)
        for k in self.order:
            self.network.prime(k, self.published[k], 0.0)
        lf: LeaderFactory = leader_factory or (lambda c, _i: LeaderController(c))
        ff: FollowerFactory = follower_factory or FollowerController
        self.leader_ctl = lf(cfg, self.leader_id)
        self.follower_ctl = {i: ff(cfg, self.formation, i) for i in self.followers}
        self.notes: dict[int, tuple[str, ...]] = {}
        for i, ctl in self.follower_ctl.items():
            nbs = {j: self.published[j] for j in self._in_nbs[i]}
            self.notes[i] = ctl.start(0.0, self.published[i], nbs)
        self.t_s = 0.0
        self.k = 0
        self._init_trace()
        self._init_true_eta()
        self._margin_since_row = {f"{i}{a}": math.inf for i in self.followers for a in AXES}
        self.vectorised = self.sensing is None and len(self.plants) >= VECTORISE_MIN_ROBOTS
        self._plant_list = list(self.plants.values())
        self._plants_in_order = [self.plants[k] for k in self.order]  # the trace's column order
        self._margin_keys = [(i, f"{i}x", f"{i}y") for i in self.followers]
        # an ideal network (no delay, jitter, loss or outage) delivers every state in the tick it was sent:
        # all ages are 0, which the controllers' extrapolation (mode robust) leaves as they are; the tick
        # then passes no ages (the same decisions, without the extrapolation's calls)
        nc = cfg.network
        self._ages_vary = bool(nc.delay_s or nc.jitter_s or nc.loss or nc.outages)
        # tick's loop: follower, its in-neighbours, controller and plant
        self._follower_loop = [
            (i, self._in_nbs[i], self.follower_ctl[i], self.plants[i], self._own_state_of(i))
            for i in self.followers
        ]
        self._init_eta_groups()
        # advance_physics: per follower its margins' keys and true-η terms; per plant its scalar physics
        self._fold = [(i, f"{i}x", f"{i}y", terms) for i, terms in self._eta_terms]
        self._advancers = [(k, _scalar_physics(p, self.h_s)) for k, p in self.plants.items()]

    # -------------------------------------------------------------------------------- trace

    def _init_trace(self) -> None:
        cols = ["t_s", "ref.v_mps", "ref.omega_radps"]
        for k in self.order:
            cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps")]
            cols += [f"{k}.tau_{w}_nm" for w in WHEELS]
        for i in self.followers:
            for q in self.recorded:
                cols += [f"{i}." + RECORDED_COLUMNS[q].format(a=a) for a in AXES]
            cols += [f"{i}.margin_{a}" for a in AXES]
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
                    f"{i}{a}": ks
                    for i, ctl in self.follower_ctl.items()
                    if ctl.state is not None
                    for a, ks in (("x", ctl.state.k_s_x), ("y", ctl.state.k_s_y))
                },
                "notes": {str(i): list(n) for i, n in self.notes.items() if n},
            },
        )

    # -------------------------------------------------------------------------------- true η

    def _init_true_eta(self) -> None:
        """The true-η terms of every follower (onboard.core.formation.eta_terms, eq. 6 on positions)."""
        self._eta_terms: list[tuple[int, EtaTerms]] = [
            (i, eta_terms(self.formation, i, self.frame, self.leader_id)) for i in self.followers
        ]

    def _init_eta_groups(self) -> None:
        """The true-η terms as index arrays into the plants' rows, one group per in-degree (the vectorised
        fold of :meth:`advance_physics` adds a group's edges in the order of the scalar one)."""
        row = {k: r for r, k in enumerate(self.plants)}
        by_degree: dict[int, list[tuple[int, EtaTerms]]] = {}
        for i, terms in self._eta_terms:
            by_degree.setdefault(len(terms), []).append((i, terms))
        # per group: follower ids, their rows, per edge position (rows of j, rows of r, -dx, -dy), 1 / degree
        self._eta_groups: list[tuple[list[int], Any, list[tuple[Any, Any, Any, Any]], float]] = []
        for d, members in by_degree.items():
            edges = []
            for e in range(d):
                col = [terms[e] for _, terms in members]
                edges.append(
                    (
                        np.array([row[j] for j, _, _, _ in col]),
                        np.array([row[r] for _, r, _, _ in col]),
                        np.array([[dx] for _, _, dx, _ in col]),
                        np.array([[dy] for _, _, _, dy in col]),
                    )
                )
            ids = [i for i, _ in members]
            self._eta_groups.append((ids, np.array([row[i] for i in ids]), edges, 1.0 / d))

    def true_eta(self) -> dict[int, tuple[float, float]]:
        """η of every follower from the true states now (onboard.core.formation.eta_from_positions)."""
        heads = {k: p.head_xy() for k, p in self.plants.items()}
        rot = {k: (math.cos(p.pose.yaw_rad), math.sin(p.pose.yaw_rad)) for k, p in self.plants.items()}
        return {i: eta_from_positions(terms, heads[i], heads, rot) for i, terms in self._eta_terms}

    # -------------------------------------------------------------------------------- the loop

    def own_state(self, robot_id: int) -> RobotState:
        """What robot ``robot_id`` knows of itself at this tick: the true head-point state, or with
        ``sensors`` its estimate."""
        if self.sensing is not None:
            return self.sensing.own_state(robot_id)
        return self.plants[robot_id].robot_state()

    def _own_state_of(self, robot_id: int) -> Callable[[], RobotState]:
        """:meth:`own_state` of robot ``robot_id`` as a call without arguments (the tick's loop)."""
        if self.sensing is not None:
            return lambda: self.own_state(robot_id)
        return self.plants[robot_id].robot_state

    def tick(self, record: bool | None = None) -> None:
        """One control tick at self.t_s: decide, publish, record (no physics).

        ``record``: whether to add a trace row (default: every ``options.record_every`` ticks)."""
        t = self.t_s
        net = self.network
        net.deliver(t)
        lid = self.leader_id
        lead_own = self.own_state(lid)
        lout = self.leader_ctl.step(t, lead_own)
        self.plants[lid].set_torques(lout.torques)
        self.published[lid] = lout.published
        net.send(t, lid, lout.published)
        fouts: dict[int, StepOutput] = {}
        latest, dt, published = net.latest, self.dt_s, self.published
        timed = self._ages_vary
        for i, in_nbs, ctl, plant, own_state in self._follower_loop:
            nbs: dict[int, RobotState] = {}
            ages: dict[int, float] | None = {} if timed else None
            for j in in_nbs:
                got = latest(i, j)
                assert got is not None  # primed at construction
                nbs[j] = got.message
                if ages is not None:
                    ages[j] = t - got.sent_s  # the controller extrapolates by it in mode robust
            out = ctl.step(t, dt, own_state(), nbs, ages)
            fouts[i] = out
            plant.set_torques(out.torques)
            published[i] = out.published
            net.send(t, i, out.published)
        if record or (record is None and self.k % self.options.record_every == 0):
            self._record(lout, fouts)

    def _record(self, lout: StepOutput, fouts: Mapping[int, StepOutput]) -> None:
        if self.k == 0:
            # the margin at t = 0 itself
            self._check_funnel(self.t_s)
        vals: list[float] = [self.t_s, lout.v_ref_mps, lout.omega_ref_radps]
        extend = vals.extend
        for p in self._plants_in_order:
            extend(p.trace_values())
        ms = self._margin_since_row
        recorded = self.recorded
        inf = math.inf
        for i, kx, ky in self._margin_keys:
            o = fouts[i]
            for q in recorded:
                extend(getattr(o, q))
            vals.append(ms[kx])
            vals.append(ms[ky])
            ms[kx] = ms[ky] = inf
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
        if self.vectorised:
            self._advance_vectorised(n, h)
            return
        if self.sensing is None:
            rec = {k: advance(n, h) for k, advance in self._advancers}
        else:  # the same records, split at the telemetry instants where the estimators are fed
            rec = self.sensing.advance_n(self.plants, n, h, self.t_s)
        f = self.cfg.funnel
        # ρ(t + h) - ρ∞ = (ρ(t) - ρ∞) e^(-k h): one exp per control period
        decay = math.exp(-f.k_rho_per_s * h)
        excess0 = (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * self.t_s)
        rho_inf, k_eta = f.rho_inf_m, f.k_eta
        ms = self._margin_since_row
        rhos: list[float] = []  # ρ and k_η ρ at the physics steps, the same for every follower
        los: list[float] = []
        e = excess0
        rho: float  # declared, as the zips' elements below (their comment)
        for _ in range(n):
            e *= decay
            rho = e + rho_inf
            rhos.append(rho)
            los.append(k_eta * rho)
        # eta_from_positions at every physics step, unrolled over the records and folded into the margins in
        # the same pass (the simulator's hot path; tests/test_sim.py checks that both give the same margins):
        # the sum over the in-edges adds them in order, then η = p - sum / N; one and two in-neighbours
        # written out (0.0 + a is a and a / 1 is a, a / 2 is a * 0.5, to the last bit). The margins' fold is
        # written into each of the three loops on purpose: η first into lists and one shared fold after cost
        # 71-77 against 63-64 µs of physics a tick for the paper experiment (thread time, 3 runs each, same
        # margins)
        # the zips' elements declared float: a zip of more than six lists is untyped, and the compiled build
        # (hil_mock/native.py) would do this arithmetic on boxed objects
        qx: float
        qy: float
        bx: float
        by: float
        c: float
        sn: float
        ax1: float
        ay1: float
        c1: float
        s1: float
        ax2: float
        ay2: float
        c2: float
        s2: float
        lo: float
        for i, kx, ky, terms in self._fold:
            px, py = rec[i][0], rec[i][1]
            mx, my = ms[kx], ms[ky]
            if len(terms) == 1:
                ((j, r, dx, dy),) = terms
                ra, rb = rec[j], rec[r]
                for qx, qy, bx, by, c, sn, rho, lo in zip(
                    px, py, ra[0], ra[1], rb[2], rb[3], rhos, los, strict=True
                ):
                    ex = qx - (bx - (c * dx - sn * dy))
                    ey = qy - (by - (sn * dx + c * dy))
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
            elif len(terms) == 2:
                (j1, r1, dx1, dy1), (j2, r2, dx2, dy2) = terms
                a1, b1, a2, b2 = rec[j1], rec[r1], rec[j2], rec[r2]
                for qx, qy, ax1, ay1, c1, s1, ax2, ay2, c2, s2, rho, lo in zip(
                    px, py, a1[0], a1[1], b1[2], b1[3], a2[0], a2[1], b2[2], b2[3], rhos, los, strict=True
                ):
                    ex = qx - ((ax1 - (c1 * dx1 - s1 * dy1)) + (ax2 - (c2 * dx2 - s2 * dy2))) * 0.5
                    ey = qy - ((ay1 - (s1 * dx1 + c1 * dy1)) + (ay2 - (s2 * dx2 + c2 * dy2))) * 0.5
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
            else:
                edges = [(rec[j][0], rec[j][1], rec[r][2], rec[r][3], dx, dy) for j, r, dx, dy in terms]
                inv_n = 1.0 / len(edges)
                for k in range(n):
                    sx = sy = 0.0
                    for bxs, bys, bc, bs, dx, dy in edges:
                        c, sn = bc[k], bs[k]
                        sx += bxs[k] - (c * dx - sn * dy)
                        sy += bys[k] - (sn * dx + c * dy)
                    ex, ey, rho, lo = px[k] - sx * inv_n, py[k] - sy * inv_n, rhos[k], los[k]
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

    def _advance_vectorised(self, n: int, h: float) -> None:
        """:meth:`advance_physics` over numpy arrays (robots x physics steps): the same operations in the
        same order per element, so the same margins."""
        hx, hy, cs, ss = advance_plants(self._plant_list, n, h)
        f = self.cfg.funnel
        decay = math.exp(-f.k_rho_per_s * h)
        e = (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * self.t_s)
        rhos: list[float] = []
        for _ in range(n):
            e *= decay
            rhos.append(e + f.rho_inf_m)
        rho = np.array(rhos)
        lo = f.k_eta * rho
        ms = self._margin_since_row
        fmin = np.fmin
        for ids, rows, edges, inv_n in self._eta_groups:
            # arrays after the first edge (declared so: the compiled build checks a float's type)
            sx: np.ndarray[Any, np.dtype[np.float64]] | float = 0.0
            sy: np.ndarray[Any, np.dtype[np.float64]] | float = 0.0
            for j, r, dx, dy in edges:
                c, sn = cs[r], ss[r]
                sx = sx + (hx[j] - (c * dx - sn * dy))
                sy = sy + (hy[j] - (sn * dx + c * dy))
            ex = hx[rows] - sx * inv_n
            ey = hy[rows] - sy * inv_n
            mx = fmin.reduce(fmin(1.0 - ex / rho, 1.0 + ex / lo), axis=1).tolist()
            my = fmin.reduce(fmin(1.0 - ey / rho, 1.0 + ey / lo), axis=1).tolist()
            for i, a, b in zip(ids, mx, my, strict=True):
                kx, ky = f"{i}x", f"{i}y"
                if a < ms[kx]:
                    ms[kx] = a
                if b < ms[ky]:
                    ms[ky] = b
        self.k += 1
        self.t_s = self.k * self.dt_s

    def run(self, progress: Callable[[float, float], None] | None = None) -> SimResult:
        """Run to the fleet's duration and build the report. ``progress(t_s, total_s)``: called every
        :data:`PROGRESS_EVERY_TICKS` ticks and at the end with the simulated time so far and in all."""
        n_ticks = round(self.cfg.duration_s / self.dt_s)
        total = n_ticks * self.dt_s
        wall0 = time.perf_counter()
        for k in range(n_ticks):
            self.tick()
            self.advance_physics()
            if progress is not None and k % PROGRESS_EVERY_TICKS == 0:
                progress(self.t_s, total)
        self.tick(record=True)  # the final state at t = duration (decided but not applied)
        if progress is not None:
            progress(self.t_s, total)
        wall = time.perf_counter() - wall0
        sim_s = n_ticks * self.dt_s
        self.trace.meta.update(
            {"sim_s": sim_s, "wall_s": wall, "speed_x": sim_s / wall if wall > 0 else None}
        )
        result = SimResult(self.cfg, self.options, self.trace, sim_s, wall)
        result.report = build_report(self.cfg, self.trace)
        if self.sensing is not None:
            result.report["estimator"] = self.sensing.report()
        return result


def _scalar_physics(plant: Plant, h_s: float) -> Callable[[int, float], tuple[list[float], ...]]:
    """The plant's records over n physics steps of h_s: :meth:`Plant.advance_closed_form` where it applies
    (frictionless and undisturbed: the shipped scenarios), else ``advance_n(n, h, record=True)``."""
    if plant.closed_form(h_s):
        return plant.advance_closed_form
    return lambda n, h: plant.advance_n(n, h, record=True)


def run_sim(
    cfg: FleetConfig,
    options: SimOptions | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> SimResult:
    """Run a scenario in the lockstep simulator and build its report (``progress``: :meth:`Simulator.run`)."""
    return Simulator(cfg, options).run(progress)
