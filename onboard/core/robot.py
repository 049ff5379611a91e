"""One robot's control step, as the daemon runs it each tick (time and states are parameters; no I/O).

The daemon (onboard/daemon.py) and the lockstep simulator (hil_mock/sim.py) both run these two controllers,
so that a fleet run and a simulated run compute the same thing:

- :class:`LeaderController` follows :func:`onboard.core.leader.leader_reference` with the computed-torque
  velocity tracker :func:`onboard.core.leader.leader_torques`, and publishes its commanded head-point
  acceleration p̈ = R(θ) [v̇ - h ω², v ω + h ω̇] and ω̇ (feed-forward, docs/design.md §4.10);
- :class:`FollowerController` takes its formation frame (θ_F, ω_F) from its in-neighbours
  (:func:`formation_frame`), then :func:`formation_error` and one step of the follower law that
  ``controller.kind`` names in the registry :mod:`onboard.core.laws` (``ftppc``: the FT-PPC; ``ft``: the
  comparison law), and publishes its commanded head-point acceleration and the frame's angular acceleration.

Mode ``robust`` (docs/robustness.md) adds: the leader's reference is shaped (:mod:`onboard.core.shaping`);
the follower uses the neighbours' published accelerations in g (feed-forward) and extrapolates each neighbour
by its age (:mod:`onboard.core.extrapolate`); the law's adaptive law is the robust one
(:mod:`onboard.core.adaptation`).

:meth:`FollowerController.start` initialises the law from the states at the fleet's t = 0 (Remark 5). Both
controllers are stateful objects (the shaper's filter; the law's state, ``stale_ticks``), changed only by
their own methods.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

from onboard.core.allocation import split_sides
from onboard.core.config import FleetConfig
from onboard.core.extrapolate import neighbours_at
from onboard.core.formation import Formation, formation_error, formation_frame, formation_frame_alpha
from onboard.core.ftppc import FtppcParams, FtppcState
from onboard.core.laws import FollowerLaw, follower_law
from onboard.core.leader import leader_reference, leader_torques
from onboard.core.model import RobotState, WheelTorques
from onboard.core.shaping import ReferenceShaper
from onboard.core.values import fast_frozen

NAN = math.nan


@fast_frozen
@dataclass(frozen=True)
class StepOutput:
    """One tick's decision. ``published``: the own state to publish (with θ_F, ω_F and the feed-forward
    accelerations). Follower quantities per axis (x, y) are NaN for the leader; the leader's reference is NaN
    for followers. ``margin``: the smallest normalised funnel margin of the controller's η (1 at η = 0, 0 on a
    bound, negative outside)."""

    torques: WheelTorques
    published: RobotState
    v_ref_mps: float = NAN
    omega_ref_radps: float = NAN
    eta: tuple[float, float] = (NAN, NAN)
    s: tuple[float, float] = (NAN, NAN)
    xi: tuple[float, float] = (NAN, NAN)
    delta_hat: tuple[float, float] = (NAN, NAN)
    u: tuple[float, float] = (NAN, NAN)
    rho_m: float = NAN
    margin: float = NAN
    ok: bool = True


class LeaderController:
    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        # mode robust: the reference is shaped so that the whole formation can follow it
        # (docs/design.md §4.10)
        self.shaper = ReferenceShaper.from_config(cfg) if cfg.controller.mode == "robust" else None

    def step(self, t_s: float, own: RobotState) -> StepOutput:
        cfg, p = self.cfg, self.cfg.vehicle
        ref = leader_reference(cfg.leader, t_s)
        if self.shaper is not None:
            ref = self.shaper.step(t_s, ref)
        tl, tr = leader_torques(
            p, cfg.leader, ref, own.v_mps, own.omega_radps, cfg.controller.torque_limit_nm
        )
        a_v = (tl + tr) / (p.mass_kg * p.wheel_radius_m)
        a_w = p.half_track_m * (tr - tl) / (p.inertia_kgm2 * p.wheel_radius_m)
        c, s = math.cos(own.yaw_rad), math.sin(own.yaw_rad)
        h, w = p.head_offset_m, own.omega_radps
        along = a_v - h * w * w
        across = own.v_mps * w + h * a_w
        # own with frame = own heading and rate and the commanded accelerations (a constructor, not
        # dataclasses.replace: this runs every tick)
        pub = RobotState(
            own.x_m, own.y_m, own.yaw_rad, own.v_mps, own.omega_radps, own.yaw_rad, own.omega_radps,
            c * along - s * across, s * along + c * across, a_w,
        )  # fmt: skip
        return StepOutput(split_sides(tl, tr), pub, ref.v_mps, ref.omega_radps)

    def idle(self, own: RobotState) -> RobotState:
        """What to publish while not running: own state, frame = own heading, no acceleration."""
        return replace(
            own, frame_yaw_rad=own.yaw_rad, frame_omega_radps=own.omega_radps, ax_mps2=0.0, ay_mps2=0.0,
            frame_alpha_radps2=0.0,
        )  # fmt: skip


class FollowerController:
    def __init__(self, cfg: FleetConfig, formation: Formation, robot_id: int) -> None:
        self.cfg = cfg
        self.formation = formation
        self.i = robot_id
        self.params = FtppcParams.from_config(cfg)
        self.frame = cfg.controller.frame
        self.feedforward = cfg.controller.mode == "robust"
        self.horizon_s = cfg.controller.extrapolation_horizon_s
        self.stale_ticks = 0  # ticks on which an in-neighbour was older than the extrapolation horizon
        # the follower law of controller.kind (ValueError naming the registered ones if there is none)
        self.law: FollowerLaw = follower_law(self.params.kind)
        self.state: FtppcState | None = None

    def framed(self, own: RobotState, neighbours: Mapping[int, RobotState]) -> RobotState:
        """``own`` with the formation frame taken from the in-neighbours (docs/design.md §4.1)."""
        th_f, w_f = formation_frame(self.formation, self.i, own, neighbours)
        return RobotState(
            own.x_m, own.y_m, own.yaw_rad, own.v_mps, own.omega_radps, th_f, w_f,
            own.ax_mps2, own.ay_mps2, own.frame_alpha_radps2,
        )  # fmt: skip

    def idle(self, own: RobotState, neighbours: Mapping[int, RobotState]) -> RobotState:
        """What to publish while not running (the frame still propagates along the graph)."""
        if len(neighbours) < len(self.formation.in_edges[self.i]):
            return replace(own, ax_mps2=0.0, ay_mps2=0.0, frame_alpha_radps2=0.0)
        return replace(self.framed(own, neighbours), ax_mps2=0.0, ay_mps2=0.0, frame_alpha_radps2=0.0)

    def start(self, t_s: float, own: RobotState, neighbours: Mapping[int, RobotState]) -> tuple[str, ...]:
        """Initialise at t_s (Remark 5: k_s may be enlarged); returns the notes to log."""
        own = self.framed(own, neighbours)
        err = formation_error(
            self.formation, self.i, own, neighbours, self.frame, feedforward=self.feedforward
        )
        self.state = self.law.init(self.params, t_s, err)
        return self.state.notes

    def step(
        self,
        t_s: float,
        dt_s: float,
        own: RobotState,
        neighbours: Mapping[int, RobotState],
        ages_s: Mapping[int, float] | None = None,
    ) -> StepOutput:
        """One tick. ``ages_s``: how old each neighbour's state is (s); in mode ``robust`` the states are
        extrapolated by it (onboard.core.extrapolate; older than the horizon: counted in ``stale_ticks``)."""
        if ages_s is not None and self.feedforward:
            neighbours, stale = neighbours_at(
                neighbours, ages_s, self.formation.vehicle.head_offset_m, self.horizon_s
            )
            if stale:
                self.stale_ticks += 1
        if self.state is None:
            self.start(t_s, own, neighbours)
        assert self.state is not None
        # the own formation frame (published below; η, η̇, g and J read the own pose and speeds, not the frame)
        th_f, w_f = formation_frame(self.formation, self.i, own, neighbours)
        err = formation_error(
            self.formation, self.i, own, neighbours, self.frame, feedforward=self.feedforward
        )
        self.state, out = self.law.step(self.params, self.state, t_s, dt_s, err)
        alpha_f = formation_frame_alpha(self.formation, self.i, 0.0, neighbours)
        pub = RobotState(
            own.x_m, own.y_m, own.yaw_rad, own.v_mps, own.omega_radps, th_f, w_f, out.ax_cmd, out.ay_cmd,
            alpha_f,
        )  # fmt: skip
        margin = NAN
        rho = out.rho
        if rho > 0:
            lo = self.params.k_eta * rho
            ex, ey = out.eta_x, out.eta_y
            # min(min(mx_hi, mx_lo), min(my_hi, my_lo)) written out (min(a, b) is b if b < a else a)
            a, b = 1.0 - ex / rho, 1.0 + ex / lo
            mx = b if b < a else a
            a, b = 1.0 - ey / rho, 1.0 + ey / lo
            my = b if b < a else a
            margin = my if my < mx else mx
        return StepOutput(  # positional, in the field order (the faster call; this runs every tick)
            out.wheels,
            pub,
            NAN,
            NAN,
            (out.eta_x, out.eta_y),
            (out.s_x, out.s_y),
            (out.xi_x, out.xi_y),
            (out.delta_hat_x, out.delta_hat_y),
            (out.u_x, out.u_y),
            out.rho,
            margin,
            out.ok,
        )
