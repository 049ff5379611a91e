"""The onboard daemon: one asyncio program per robot (docs/design.md §3, §7; docs/daemon.md).

Concurrent tasks in one task group: the motor board's serial link (:class:`onboard.hardware.MotorBoard`,
which owns the protocol: handshake, Config, arming, telemetry in, torques out), the Zenoh session (opened
off the loop), the fixed-rate control loop (state machine, controller, torque command, state publication,
recording), the status publisher (~2 Hz) and the shutdown supervisor. The daemon wires them, owns the tick
and the clocks, and maps the board's events onto the state machine.

The control tick, in order:

0. the board's raw sensor frames since the last tick: the standstill calibrator, then the estimator; the
   board configured (Hello, Config) while the state machine waits for it;
1. health: the link (connected, telemetry younger than ``failsafe.link_timeout_s``), the in-neighbours (fresh
   and valid: :class:`~onboard.core.neighbours.NeighbourCache`), the MCU (armed when it must be);
2. the state machine's time-driven transitions (READY -> RUNNING at the start time; RUNNING -> STOPPING on a
   stale neighbour);
3. in RUNNING, the control step (:mod:`onboard.core.robot`); the scenario's duration, a non-finite output or
   a funnel breach beyond ``failsafe.funnel_margin`` stop the robot;
4. the torque command, zeroed by the state machine outside RUNNING (``enable`` only in RUNNING); arming is
   reconciled (armed from the start command on, disarmed otherwise); STOPPING ends in STOPPED once zero torque
   was sent and the MCU reports disarmed (or after ``STOP_CONFIRM_S``);
5. the own state is published (status byte = state), the tick recorded.

SIGTERM/SIGINT: controlled stop (zero torque, disarm), everything closed, exit 0 within a second.

systemd hook: :class:`Notifier` (``ready()`` after calibration, ``status(text)``, ``watchdog()`` from every
healthy tick, ``stopping()``); the default does nothing; :func:`run` uses ``onboard.sdnotify`` when present.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from onboard import __version__, wire
from onboard import logging as olog
from onboard.bus.commands import parse_command, printable
from onboard.bus.config import ZENOH_RUNTIME_ENV, describe_zenoh_error, session_config, zenoh_runtime_default
from onboard.bus.keys import HEARTBEAT_HZ, Keys
from onboard.bus.session import Bus
from onboard.core.config import FleetConfig, fleet_to_data
from onboard.core.estimator import CalibrationError, Calibrator, Estimator, EstimatorParams
from onboard.core.formation import Formation
from onboard.core.model import RawSensorFrame, RobotState, WheelTorques
from onboard.core.neighbours import NeighbourCache, NeighbourState, NeighbourView
from onboard.core.robot import FollowerController, LeaderController, StepOutput
from onboard.core.statemachine import StartRefused, State, StateMachine, Transition
from onboard.core.stats import LogHistogram
from onboard.hardware import BoardEvent, BoardLimits, LinkFactory, MotorBoard, fault_names
from onboard.health import HEALTH_EVERY_S, health_payload
from onboard.loop import ArrivalGate, FixedRateLoop, LoopSnapshot, Overrun
from onboard.recording import HEALTH_EVERY, Recorder, columns, open_recorder
from onboard.timer import best_sleeper

STOP_CONFIRM_S = 0.3
_LINK_RECORDED = ("frames_in", "crc_errors", "resyncs", "reconnects", "tx_dropped")
"""The link counters the recording's health channel samples (onboard/recording.py columns())."""
SHUTDOWN_BUDGET_S = 0.6
STATUS_PERIOD_S = 0.5
STATS_PERIOD_S = 10.0
OVERRUN_LOGS_PER_S = 10
"""At most this many ``overrun`` log lines a second; the rest are counted (``overruns_not_logged``)."""


# ------------------------------------------------------------------------------------------- hooks


class Notifier:
    """systemd readiness hook (sd_notify); every method is a no-op here. onboard/sdnotify.py implements it."""

    def ready(self, status: str | None = None) -> Any:
        return None

    def status(self, text: str) -> Any:
        return None

    def watchdog(self) -> Any:
        return None

    def stopping(self, status: str | None = None) -> Any:
        return None


# ------------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class DaemonOptions:
    fleet: FleetConfig
    robot_id: int
    serial_device: str
    baud: int
    zenoh_config_file: str | None = None
    record_path: str | None = None
    log_format: olog.LogFormat = "json"
    log_level: str = "info"


def _depths(formation: Formation) -> dict[int, int]:
    """Hops from the leader along the graph: 0 for the leader, 1 + the deepest in-neighbour otherwise."""
    depth: dict[int, int] = {}
    for k in formation.topo_order:
        nbs = formation.in_neighbours(k)
        depth[k] = 0 if k == formation.leader_id or not nbs else 1 + max(depth[j] for j in nbs)
    return depth


def _finite_torques(t: WheelTorques) -> bool:
    fin = math.isfinite
    return fin(t.fl_nm) and fin(t.rl_nm) and fin(t.fr_nm) and fin(t.rr_nm)


class _TaskGroup:
    """asyncio.TaskGroup where it exists (3.11+); a minimal equivalent for 3.10."""

    def __init__(self) -> None:
        self._tg: Any = asyncio.TaskGroup() if hasattr(asyncio, "TaskGroup") else None
        self._tasks: list[asyncio.Task[Any]] = []

    async def __aenter__(self) -> _TaskGroup:
        if self._tg is not None:
            await self._tg.__aenter__()
        return self

    def create_task(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        if self._tg is not None:
            t: asyncio.Task[Any] = self._tg.create_task(coro, name=name)
        else:
            t = asyncio.ensure_future(coro)
        self._tasks.append(t)
        return t

    async def __aexit__(self, *exc: Any) -> bool | None:
        if self._tg is not None:
            return bool(await self._tg.__aexit__(*exc))
        try:
            done, _pending = await asyncio.wait(self._tasks, return_when=asyncio.FIRST_EXCEPTION)
        finally:
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
        for t in done:
            if not t.cancelled() and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
        return None


# ------------------------------------------------------------------------------------------- the daemon


class Daemon:
    def __init__(
        self,
        opts: DaemonOptions,
        *,
        notifier: Notifier | None = None,
        link_factory: LinkFactory | None = None,
        zenoh_config: Any = None,
        wall: Callable[[], float] = time.time,
        mono: Callable[[], float] = time.monotonic,
    ) -> None:
        cfg = opts.fleet
        self.opts = opts
        self.cfg = cfg
        self.rid = opts.robot_id
        self.role = cfg.robot(self.rid).role
        self.notifier = notifier or Notifier()
        self._wall = wall
        self._mono = mono
        self.log = olog.get_logger(robot=self.rid, role=self.role)
        self.formation = Formation.from_config(cfg)
        fs = cfg.failsafe
        self.in_neighbours = cfg.in_neighbours(self.rid)
        # the robots that read this one; watched for the fleet-wide stop policy and for loss of the network
        self.out_neighbours = tuple(j for j in cfg.out_neighbours(self.rid) if j not in self.in_neighbours)
        self.fleet_stop = fs.stop_policy == "fleet"
        kinds = {j: "out-neighbour" for j in self.out_neighbours}
        self.keys = Keys.for_fleet(cfg.zenoh.key_prefix, cfg.name)
        self.cache = NeighbourCache(self.in_neighbours + self.out_neighbours, fs.neighbour_timeout_s, kinds)
        self.sm = StateMachine(
            on_transition=self._on_transition,
            max_start_ahead_s=fs.max_start_ahead_s,
            start_grace_s=fs.start_grace_s,
        )
        self.boot_id = int.from_bytes(os.urandom(4), "little")  # tells receivers a restart from a seq wrap
        self.est_params = EstimatorParams.from_config(cfg)
        self.calibrator: Calibrator | None = None
        self.estimator: Estimator | None = None
        self._pose0 = cfg.robot(self.rid).initial_pose
        self.leader: LeaderController | None = None
        self.follower: FollowerController | None = None
        if self.role == "leader":
            self.leader = LeaderController(cfg)
        else:
            self.follower = FollowerController(cfg, self.formation, self.rid)
        self.board = MotorBoard(
            opts.serial_device,
            opts.baud,
            BoardLimits(cfg.serial.watchdog_ms, cfg.controller.torque_limit_nm, cfg.rates.telemetry_hz),
            link_factory=link_factory,
            clock=mono,
            on_event=self._on_board_event,
            wiring=cfg.robot(self.rid).wiring,
        )
        wait_s = cfg.rates.neighbour_wait()
        self.gate = ArrivalGate(self.in_neighbours, wait_s) if self.in_neighbours and wait_s > 0 else None
        self.sleeper = best_sleeper(mono, cfg.rates.tick_spin_s)
        zcfg = zenoh_config
        if zcfg is None:
            zcfg = session_config(cfg.zenoh, file=opts.zenoh_config_file)
        self.bus = Bus(
            zcfg,
            self.keys,
            self.rid,
            self.in_neighbours,
            on_state=self._on_neighbour_state,
            on_alive=self._on_neighbour_alive,
            on_command=self._on_command,
            on_halt=self._on_halt if self.fleet_stop else None,
            watched=self.out_neighbours,
            wall=wall,
            mono=mono,
            on_arrival=None if self.gate is None else self.gate.arrived,
        )
        self.depth = _depths(self.formation)[self.rid]
        self._beat_every = max(1, round(cfg.rates.control_hz / HEARTBEAT_HZ))
        self.loop = FixedRateLoop(
            cfg.rates.control_hz,
            self._tick,
            clock=mono,
            on_stats=self._on_loop_stats,
            stats_every_s=STATS_PERIOD_S,
            phase=self._phase_delay,
            on_overrun=self._on_overrun,
            sleeper=self.sleeper,
            gate=self.gate,
            prepare=self._prepare,
            prepare_lead_s=cfg.rates.prepare_lead(),
        )
        self._overrun_logged: deque[float] = deque(maxlen=OVERRUN_LOGS_PER_S)
        self.overruns_not_logged = 0
        self.recorder: Recorder | None = None
        self._stopping_since: float | None = None
        self.halts_sent = 0
        self.halts_received = 0
        self.commands_unreadable = 0
        self.states_unpublishable = 0  # own states that did not encode (out of the wire format's range)
        # control and publication
        self._seq = 0
        self._last_out: StepOutput | None = None
        self._was_running = False
        self._last_problem: str | None = None
        self._shutdown_cause: str | None = None
        self._halted = asyncio.Event()
        self._shutdown = asyncio.Event()
        self.exit_code = 0
        self._ages = LogHistogram()  # in-neighbour ages the controller used, while RUNNING (s)
        # in-neighbour ages at arrival (the sender's work before its put, Zenoh, our callback), while RUNNING
        self._arrival_ages = LogHistogram()
        # from the tick's start (the stamp in the own state) to its put, while RUNNING: the part of an
        # out-neighbour's arrival age that is this robot's own work (the estimate and the control step first)
        self._put_delays = LogHistogram()
        self._run_anchor: tuple[float, float] | None = None  # (t_s, monotonic) at the RUNNING transition
        self._health_late_s, self._health_next = 0.0, 0.0  # the live view's 10 Hz health (onboard/health.py)

    # ---------------------------------------------------------------------------------- logging

    def _on_transition(self, tr: Transition) -> None:
        self.log.info(
            "transition", src=tr.src.name, dst=tr.dst.name, cause=tr.cause, at_unix_s=round(tr.at_unix_s, 6)
        )
        self.notifier.status(f"{tr.dst.name}: {tr.cause}")
        if tr.dst is State.RUNNING:  # loop statistics from here on are the run's
            self.log.info("loop before start", **self.loop.stats.snapshot().as_dict())
            self.loop.stats.reset()
        if tr.dst is State.STOPPED:
            self._halted.set()
        if tr.src is State.STOPPED:  # a restart (a clearable stop and a new start): a fresh run
            self._halted.clear()
            self._stopping_since = None
            if self.leader is not None:
                self.leader = LeaderController(self.cfg)  # the reference shaper starts over at t = 0
        if tr.dst is State.LINK and tr.src is not State.BOOT:  # lost: the board must show itself again
            self.board.restart()
        own_stop = tr.src is State.RUNNING and tr.dst is State.STOPPING and not tr.commanded
        if self.fleet_stop and (own_stop or tr.missed_start):
            self._tell_fleet(tr.cause, tr.at_unix_s)

    def _tell_fleet(self, cause: str, at_unix_s: float) -> None:
        """Fleet-wide stop policy: this robot stopped (or missed the start) for a cause of its own."""
        body = {"robot": self.rid, "cause": cause[:200], "at_unix_s": at_unix_s}
        sent = self.bus.publish_halt(json.dumps(body).encode())
        self.halts_sent += sent
        self.log.warning("fleet halt sent" if sent else "fleet halt not sent (bus closed)", cause=cause)

    def _on_overrun(self, o: Overrun) -> None:
        """Each overrun in the journal with its wall-clock time, so that it can be laid against other clocks'
        events (a host stall seen by another process, a Zenoh hiccup)."""
        q = self._overrun_logged
        if len(q) == q.maxlen and o.done_s - q[0] < 1.0:
            self.overruns_not_logged += 1
            return
        q.append(o.done_s)
        to_wall = self._wall() - self._mono()
        self.log.warning(
            "overrun",
            state=self.sm.state.name,
            deadline_unix_s=round(o.deadline_s + to_wall, 6),
            done_unix_s=round(o.done_s + to_wall, 6),
            late_ms=round(o.late_s * 1e3, 3),
            work_ms=round(o.work_s * 1e3, 3),
            skipped=o.skipped,
        )

    def _on_loop_stats(self, snap: LoopSnapshot) -> None:
        self.log.info("loop", state=self.sm.state.name, **snap.as_dict())

    # ---------------------------------------------------------------------------------- inputs

    def _on_board_event(self, ev: BoardEvent) -> None:
        """What the motor board reports (onboard/hardware): the state machine's link and MCU events."""
        now = self._wall()
        kind = ev.kind
        if kind == "link_up":
            self.log.info("serial link up", device=self.opts.serial_device, detail=ev.detail)
        elif kind == "link_down":
            log = self.log.info if self._shutdown_cause is not None else self.log.warning
            log("serial link down", device=self.opts.serial_device, detail=ev.detail)
            self.sm.link_lost(f"serial device {self.opts.serial_device}: {ev.detail}", now)
        elif kind == "reset":
            self.sm.link_lost(ev.detail, now)
        elif kind in ("hello", "mismatch"):
            tr = self.sm.hello(kind == "hello", ev.detail, now)
            if tr is not None and tr.dst is State.CALIBRATE:
                self.calibrator = Calibrator(self.est_params)
        elif kind == "refused":
            self.log.error("mcu refused the config", detail=ev.detail)
            self.sm.mcu_refused(ev.detail, now)
        elif kind == "fault":
            self.log.warning("mcu fault", detail=ev.detail)
            self.sm.fault(ev.detail, now)

    def _on_frame(self, f: RawSensorFrame) -> None:
        """One telemetry frame's sensors: the calibration at standstill, then the estimator."""
        state = self.sm.state
        if state is State.CALIBRATE:
            cal = self.calibrator
            if cal is None:
                return
            cal.add(f)
            if cal.duration_s >= self.est_params.calibration_s:
                try:
                    res = cal.result()
                except CalibrationError as e:
                    self.log.warning("calibration refused, again", reason=str(e))
                    self.calibrator = Calibrator(self.est_params)
                    return
                pose = self._pose0
                if self.estimator is not None:  # recalibration after a lost link: keep the pose
                    pose = self.estimator.last.pose
                self.estimator = Estimator(self.est_params, pose, res)
                self.estimator.update(f)
                detail = (
                    f"gyro z bias {res.gyro_bias_radps[2]:.5f} rad/s over {res.duration_s:.2f} s "
                    f"({res.n_samples} frames)"
                )
                self.sm.calibrated(detail, self._wall())
                self.notifier.ready(f"READY: {detail}")
                gc.freeze()  # what exists now lives for the whole run: keep it out of the collector's scans
        elif self.estimator is not None and state in (
            State.READY,
            State.RUNNING,
            State.STOPPING,
            State.STOPPED,
        ):
            self.estimator.update(f)

    def _on_neighbour_state(self, rid: int, payload: bytes, arrival_wall: float, arrival_mono: float) -> None:
        """A state or heartbeat, drained from the bus at the tick and judged at its arrival time."""
        try:
            msg = wire.decode(payload, expected_id=rid)
        except wire.WireError as e:
            self.cache.reject(rid, e.reason)
            return
        accepted = self.cache.accept(msg, arrival_wall, arrival_mono)
        if accepted and self.sm.state is State.RUNNING and rid in self.in_neighbours:
            self._arrival_ages.add(arrival_wall - msg.sent_unix_s)

    def _on_neighbour_alive(self, rid: int, alive: bool) -> None:
        self.cache.set_alive(rid, alive)
        self.log.info("in-neighbour liveliness", neighbour=rid, alive=alive)

    def _on_command(self, name: str, payload: bytes) -> None:
        """A fleet command. A stop or an estop stops whatever its body (parse_command never raises)."""
        now = self._wall()
        cmd = parse_command(name, payload)
        if cmd.error is not None:
            self.commands_unreadable += 1
            self.log.warning("bad fleet command body", command=printable(name), error=cmd.error)
        if name == "stop":
            self.log.info("stop command", reason=cmd.reason, state=self.sm.state.name)
            self.sm.stop_command(cmd.reason, now)
        elif name == "estop":
            self.log.warning("emergency stop command", reason=cmd.reason, state=self.sm.state.name)
            self.sm.estop(cmd.reason, now)
        elif name == "start" and cmd.at_unix_s is not None:
            at = cmd.at_unix_s
            try:
                ok = self.sm.start_command(at, now)
            except StartRefused as e:
                self.log.warning("start refused", at_unix_s=at, error=str(e), state=self.sm.state.name)
                return
            self.log.info(
                "start command", at_unix_s=at, in_s=round(at - now, 3), accepted=ok, state=self.sm.state.name
            )

    def _on_halt(self, rid: int, payload: bytes) -> None:
        """Robot ``rid`` (the key's id: the router's access control lets only robot ``rid`` publish there)
        stopped for a fault of its own: the fleet-wide stop policy stops this robot too."""
        self.halts_received += 1
        cause = parse_command("halt", payload, default_reason="unreadable halt notice").reason
        self.log.warning("fleet halt received", robot_from=rid, cause=cause, state=self.sm.state.name)
        self.sm.fleet_halt(f"robot {rid}: {cause}", self._wall())

    # ---------------------------------------------------------------------------------- shutdown

    def request_shutdown(self, cause: str) -> None:
        if self._shutdown_cause is None:
            self._shutdown_cause = cause
            self.log.info("shutdown requested", cause=cause, state=self.sm.state.name)
        self.sm.shutdown(cause, self._wall())
        if self.sm.state is State.STOPPED:
            self._halted.set()
        self._shutdown.set()

    # ---------------------------------------------------------------------------------- the tick

    def _health(self, now: float, now_mono: float) -> None:
        st = self.sm.state
        if st in (State.CALIBRATE, State.READY, State.RUNNING):
            age = self.board.telemetry_age_s(now_mono)
            timeout = self.cfg.failsafe.link_timeout_s
            if not self.board.connected:
                self.sm.link_lost("serial link down", now)
            elif age > timeout:
                self.sm.link_lost(f"no telemetry for {age:.3f} s > {timeout:g} s", now)

    def _problem(
        self, now: float, now_mono: float, own: RobotState | None, views: dict[int, NeighbourView]
    ) -> str | None:
        """Why the robot may not (keep) run(ning), or None. ``views``: the fresh in-neighbours.

        In-neighbours must be fresh and, to start, RUNNING (a follower never starts against a leader that
        stands still). Out-neighbours (docs/daemon.md, "Failure policy") must be fresh and READY or RUNNING to
        start; while running, under ``stop_policy: fleet`` each must stay fresh and be RUNNING once
        ``start_grace_s`` has passed, under ``downstream`` the robot stops only when it has lost every one of
        them (it is cut off from the network)."""
        st = self.sm.state
        p = self.cache.problem_of(self.in_neighbours, now, now_mono)
        if p is not None:
            return p
        for j, v in views.items():
            stopped = v.status in (State.STOPPING, State.STOPPED)
            if stopped or (st is State.READY and v.status != State.RUNNING):
                return f"in-neighbour {j} is {State(v.status).name}"
        p = self._out_problem(st, now, now_mono)
        if p is not None:
            return p
        board = self.board
        if st is State.READY:
            if own is None:
                return "no own state estimate yet"
            if not board.configured:
                return "motor board has not acknowledged the Config"
            if not board.armed:
                return "MCU not armed yet"
        elif st is State.RUNNING and not board.armed:
            return f"MCU disarmed itself (faults: {fault_names(board.faults)})"
        return None

    def _out_problem(self, st: State, now: float, now_mono: float) -> str | None:
        outs = self.out_neighbours
        if not outs:
            return None
        problems = [self.cache.problem(j, now, now_mono) for j in outs]
        if st is State.RUNNING and not self.fleet_stop:
            return None if any(p is None for p in problems) else f"lost every out-neighbour: {problems[0]}"
        for p in problems:
            if p is not None:
                return p
        t_s = self.sm.t_s(now)
        late = st is State.RUNNING and t_s is not None and t_s > self.cfg.failsafe.start_grace_s
        for j in outs:  # every one fresh here (no problem above): its view, as fresh_views would give it
            v = self.cache.view(j, now, now_mono)
            if v is None:
                continue
            if v.status in (State.STOPPING, State.STOPPED) or (late and v.status != State.RUNNING):
                return f"out-neighbour {j} is {State(v.status).name}"
            if v.status not in (State.READY, State.RUNNING):
                return f"out-neighbour {j} is {State(v.status).name}"
        return None

    def _phase_delay(self) -> float:
        """Delay of the first tick so that ticks fall at wall-clock phase depth·phase_step_s of the period."""
        period = self.loop.period_s
        return ((self.depth * self.cfg.rates.phase_step_s) % period - self._wall()) % period

    def _fleet_time(self, now: float, now_mono: float) -> float | None:
        """The fleet's t: from the start command's wall time up to RUNNING, then on the monotonic clock
        (a wall-clock step during the run does not move t)."""
        if self.sm.state is State.RUNNING:
            if self._run_anchor is None:
                t0 = self.sm.t_s(now)
                if t0 is None:
                    return None
                self._run_anchor = (t0, now_mono)
            t_a, mono_a = self._run_anchor
            return t_a + (now_mono - mono_a)
        return self.sm.t_s(now)

    def _prepare(self, now_mono: float) -> None:
        """``rates.prepare_lead_s`` before the tick: the states and the telemetry received so far, decoded and
        folded in (each state judged at its arrival time, each frame in order, as the tick would), so that
        the tick, which takes in only what arrives after this, publishes sooner after its start."""
        self.bus.deliver_states()
        for f in self.board.read(now_mono):
            self._on_frame(f)

    def _tick(self, now_mono: float, dt: float, lateness: float) -> None:
        now = self._wall()
        sm = self.sm
        self._prepare(now_mono)
        self._health(now, now_mono)
        if sm.state in (State.LINK, State.CALIBRATE, State.READY):
            self.board.configure(now_mono)
        own = self.estimator.last.state if self.estimator is not None else None
        views = self.cache.fresh_views(now, now_mono, self.in_neighbours)
        problem = self._problem(now, now_mono, own, views)
        if sm.state is State.READY and sm.start_at_unix_s is not None and problem != self._last_problem:
            if problem is not None:
                self.log.info("waiting to start", problem=problem)
            self._last_problem = problem
        sm.tick(now, problem)
        nbs = {j: v.state for j, v in views.items()}
        t_s = self._fleet_time(now, now_mono)
        out: StepOutput | None = None
        if sm.state is State.RUNNING and own is not None and t_s is not None:
            out = self._control(t_s, dt, own, nbs, {j: v.age_s for j, v in views.items()}, now)
        elif sm.state is not State.RUNNING:
            self._was_running = False
            self._run_anchor = None
        torques = sm.gate(out.torques if out is not None else WheelTorques.zero())
        if not _finite_torques(torques):
            torques = WheelTorques.zero()
        # the own state first, then the torque command (ros2_control's order: the controllers' outputs are
        # published in update(), before write()): the out-neighbours get it ~0.1 ms sooner; _publish never
        # raises (a failed encode or put is counted: states_unpublishable, bus.publish_errors), and the
        # command is sent whatever happens there
        try:
            self._publish(own, out, nbs, now)
        finally:
            self._command(torques, now_mono, now)
        self._record(now, t_s, own, out, torques, now_mono, lateness, dt, views)
        if sm.state is State.RUNNING:
            self._ages.extend(v.age_s for v in views.values())
        self._last_out = out
        self._publish_health(now, now_mono, lateness, t_s, out, views)
        if lateness < self.loop.period_s:  # a healthy tick (STOPPED included: the loop still runs)
            self.notifier.watchdog()

    def _control(
        self,
        t_s: float,
        dt: float,
        own: RobotState,
        nbs: dict[int, RobotState],
        ages: dict[int, float],
        now: float,
    ) -> StepOutput | None:
        sm = self.sm
        if not self._was_running:
            self._was_running = True
            if self.follower is not None:
                notes = self.follower.start(t_s, own, nbs)
                for n in notes:
                    self.log.info("controller initial conditions", note=n)
        if self.leader is not None:
            out = self.leader.step(t_s, own)
        else:
            assert self.follower is not None
            out = self.follower.step(t_s, dt, own, nbs, ages)  # robust mode extrapolates by the ages
        margin = self.cfg.failsafe.funnel_margin
        if t_s >= self.cfg.duration_s:
            sm.finished(f"scenario duration {self.cfg.duration_s:g} s reached", now)
        elif not out.ok or not _finite_torques(out.torques):
            sm.fault("controller output not finite", now)
        elif out.margin < -margin:
            sm.fault(
                f"funnel breach: η = ({out.eta[0]:.3f}, {out.eta[1]:.3f}) m, ρ = {out.rho_m:.3f} m, "
                f"margin {out.margin:.3f} < -{margin:g}",
                now,
            )
        return out if sm.state is State.RUNNING else None

    def _command(self, torques: WheelTorques, now_mono: float, now: float) -> None:
        """Torques to the board (``enable`` only in RUNNING), and its arming reconciled with the state
        machine: armed from ``arm_lead_s`` before the start, disarmed otherwise; STOPPING ends once the board
        is disarmed (or after STOP_CONFIRM_S, or at once when the link is down: its watchdog zeroes it)."""
        sm = self.sm
        board = self.board
        if not board.write(now_mono, torques, enable=sm.state is State.RUNNING):
            if sm.state is State.STOPPING:
                sm.halted("link down: the MCU's watchdog zeroes the torque", now)
            return
        if sm.state is State.STOPPING:
            first = self._stopping_since is None
            if first:
                self._stopping_since = now_mono
            disarmed = board.deactivate(now_mono, at_once=first)
            if disarmed:
                sm.halted("zero torque sent, MCU disarmed", now)
            elif self._stopping_since is not None and now_mono - self._stopping_since > STOP_CONFIRM_S:
                sm.halted(f"zero torque sent, disarm not confirmed within {STOP_CONFIRM_S:g} s", now)
        elif sm.arm_wanted(now, self.cfg.failsafe.arm_lead_s):
            board.activate(now_mono)
        else:
            board.deactivate(now_mono)

    def _publish(
        self, own: RobotState | None, out: StepOutput | None, nbs: dict[int, RobotState], now: float
    ) -> None:
        if own is None:
            return
        if out is not None:
            pub = out.published
        elif self.leader is not None:
            pub = self.leader.idle(own)
        else:
            assert self.follower is not None
            pub = self.follower.idle(own, nbs)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        msg = NeighbourState(self.rid, self._seq, int(now * 1e9), pub, int(self.sm.state), self.boot_id)
        try:
            payload = wire.encode(msg)
        except Exception:
            # out of the wire format's range: not published, counted (a NaN does encode, and its receivers
            # reject it: their states_rejected)
            self.states_unpublishable += 1
            return
        self.bus.publish_state(payload, heartbeat=self._seq % self._beat_every == 0)
        if out is not None:  # a RUNNING tick's state
            self._put_delays.add(self._wall() - now)

    def _record(
        self,
        now: float,
        t_s: float | None,
        own: RobotState | None,
        out: StepOutput | None,
        tq: WheelTorques,
        now_mono: float,
        lateness: float,
        dt: float,
        views: dict[int, NeighbourView],
    ) -> None:
        rec = self.recorder
        if rec is None:
            return
        nan = math.nan
        s = own
        vals: list[float | None] = [t_s, now, float(self.sm.state)]
        if s is None:
            vals += [None] * 6
        else:
            fy = out.published.frame_yaw_rad if out is not None else nan
            vals += [s.x_m, s.y_m, s.yaw_rad, s.v_mps, s.omega_radps, fy]
        vals += [tq.fl_nm, tq.rl_nm, tq.fr_nm, tq.rr_nm]
        if self.leader is not None:
            vals += [out.v_ref_mps, out.omega_ref_radps] if out is not None else [None, None]
        elif out is not None:
            fs = self.follower.state if self.follower is not None else None
            ks = [fs.k_s_x, fs.k_s_y] if fs is not None else [None, None]
            vals += [*out.eta, *out.s, *out.xi, *out.delta_hat, *out.u, out.rho_m, *ks]
        else:
            vals += [None] * 13
        for j in self.in_neighbours:  # the tick's fresh views; a stale neighbour's age from the cache
            v = views.get(j) or self.cache.view(j, now, now_mono)
            vals.append(None if v is None else v.age_s)
        ls, bus = self.loop.stats, self.bus
        vals += [lateness * 1e6, dt, ls.overruns, ls.skipped, bus.received, bus.states_dropped]
        if rec.rows % HEALTH_EVERY == 0:  # the counters' snapshots cost more: a tenth of the ticks
            c = self.board.counters()
            vals += [self.cache.rejected_total()] + [c.get(n) for n in _LINK_RECORDED]
        else:
            vals += [None] * (1 + len(_LINK_RECORDED))
        e = self.estimator.last if self.estimator is not None else None
        if e is None:
            vals += [None] * 7
        else:
            ec = e.counters
            vals += [e.t_s, e.gyro_bias_radps, e.slip, e.frames, ec.rejected, ec.gaps, ec.frames_lost]
        rec.record(vals)

    # ---------------------------------------------------------------------------------- status

    def neighbour_age_stats(self) -> dict[str, float | None]:
        """p50/p99/max (ms) of the in-neighbours' ages over the RUNNING ticks (the age the controller used),
        p50/p99 of their ages on arrival (the sender's work before its put, Zenoh, our callback), and p50/p99
        of the own state's put delay (from the tick's start to the put: the sender's part, as this robot's
        out-neighbours see it); None without."""

        def ms(x: float | None) -> float | None:
            return None if x is None else round(x * 1e3, 3)

        out: dict[str, float | None] = {}
        for name, h in (
            ("neighbour_age", self._ages),
            ("neighbour_arrival_age", self._arrival_ages),
            ("state_put_delay", self._put_delays),
        ):
            out[f"{name}_p50_ms"] = ms(h.quantile(0.5))
            out[f"{name}_p99_ms"] = ms(h.quantile(0.99))
            if name == "neighbour_age":
                out[f"{name}_max_ms"] = ms(h.max) if h.count else None
        return out

    def summary(self) -> dict[str, Any]:
        """The run's figures (logged at exit as the ``stopped`` event)."""
        link = self.board.counters()
        return {
            **self.loop.stats.snapshot().as_dict(),
            "overruns_not_logged": self.overruns_not_logged,
            **self.neighbour_age_stats(),
            "crc_errors": link.get("crc_errors"),
            "resyncs": link.get("resyncs"),
            "reconnects": link.get("reconnects"),
            "states_rejected": self.cache.rejected_total(),
            "published": self.bus.published,
            "received": self.bus.received,
            "states_dropped": self.bus.states_dropped,
            "halts_sent": self.halts_sent,
            "halts_received": self.halts_received,
            "commands_unreadable": self.commands_unreadable,
            "states_unpublishable": self.states_unpublishable,
        }

    def status(self) -> dict[str, Any]:
        now, now_mono = self._wall(), self._mono()
        nbs: dict[str, Any] = {}
        counters = self.cache.counters()
        for j in self.in_neighbours + self.out_neighbours:
            v = self.cache.view(j, now, now_mono)
            nbs[str(j)] = {
                "age_ms": None if v is None else round(v.age_s * 1e3, 2),
                "problem": self.cache.problem(j, now, now_mono),
                **counters[j],
            }
        out = self._last_out
        formation = None
        if out is not None and self.follower is not None:
            formation = {
                "eta_x_m": out.eta[0],
                "eta_y_m": out.eta[1],
                "rho_m": out.rho_m,
                "margin": out.margin,
                "stale_ticks": self.follower.stale_ticks,  # neighbour older than the extrapolation horizon
            }
        est = self.estimator
        return {
            "robot": self.rid,
            "role": self.role,
            "fleet": self.cfg.name,
            "version": __version__,
            "unix_s": now,
            "state": self.sm.state.name,
            "stop_cause": self.sm.stop_cause,
            "latched": self.sm.latched,  # STOPPED that only a restart of the process clears
            "restarts": self.sm.restarts,
            "start_at_unix_s": self.sm.start_at_unix_s,
            "t_s": self.sm.t_s(now),
            "loop": self.loop.stats.snapshot().as_dict(),
            "neighbour_ages": self.neighbour_age_stats(),
            "neighbours": nbs,
            "formation": formation,
            "link": {
                "connected": self.board.connected,
                "telemetry_age_ms": None
                if math.isinf(tlm_age := self.board.telemetry_age_s(now_mono))
                else round(tlm_age * 1e3, 2),
                "telemetry_frames": self.board.telemetry_frames,
                "frames_dropped": self.board.frames_dropped,
                **self.board.counters(),
            },
            "mcu": {
                "state": self.board.state.value,
                "armed": self.board.armed,
                "faults": fault_names(self.board.faults),
                "firmware_id": None if self.board.hello is None else f"{self.board.hello.firmware_id:08x}",
                "arm_refused": self.board.arm_refused,
                "config_acknowledged": self.board.configured,
                "rx": None if self.board.stats is None else self.board.stats.to_json(),
            },
            "estimator": None
            if est is None
            else {
                "rejected": est.counters.rejected,
                "resyncs": est.counters.resyncs,
                "frames": est.last.frames,
            },
            "bus": {
                "open": self.bus.is_open,
                "published": self.bus.published,
                "received": self.bus.received,
                "dropped": self.bus.states_dropped,
                "rejected": self.cache.rejected_total(),
                "publish_errors": self.bus.publish_errors,
            },
        }

    def _publish_health(
        self,
        now: float,
        now_mono: float,
        late_s: float,
        t_s: float | None,
        out: StepOutput | None,
        views: dict[int, NeighbourView],
    ) -> None:
        """The 10 Hz health message (onboard/health.py): its lateness is the largest since the last one."""
        self._health_late_s = max(self._health_late_s, late_s)
        if now_mono < self._health_next:
            return
        self._health_next = max(self._health_next + HEALTH_EVERY_S, now_mono + HEALTH_EVERY_S / 2)
        fo = out if self.follower is not None else None  # η, ρ: a follower's
        payload = health_payload(
            robot_id=self.rid,
            unix_s=now,
            state=self.sm.state.name,
            t_s=t_s,
            eta_m=None if fo is None else fo.eta,
            rho_m=None if fo is None else fo.rho_m,
            margin=None if fo is None else fo.margin,
            late_max_s=self._health_late_s,
            overruns=self.loop.stats.overruns,
            ages_s={j: (views[j].age_s if j in views else None) for j in self.in_neighbours},
        )
        self.bus.publish_status(payload, health=True)
        self._health_late_s = 0.0

    async def _status_task(self) -> None:
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            try:
                st = self.status()
                self.bus.publish_status(json.dumps(st, allow_nan=False, default=str).encode())
            except ValueError:  # a NaN somewhere: publish without the formation block
                st["formation"] = None
                with contextlib.suppress(ValueError):
                    self.bus.publish_status(json.dumps(st, allow_nan=False, default=str).encode())

    async def _bus_task(self) -> None:
        self.log.info("zenoh session opening", keys=self.keys.prefix, in_neighbours=list(self.in_neighbours))
        try:
            await self.bus.open()
        except Exception as e:
            self.log.error("zenoh session failed", error=describe_zenoh_error(e))
            self.exit_code = 1
            self.request_shutdown(f"zenoh session failed: {describe_zenoh_error(e)}")
            return
        self.log.info("zenoh session open", zenoh_runtime=os.environ.get(ZENOH_RUNTIME_ENV))

    async def _link_task(self) -> None:
        await self.board.run()

    async def _supervisor(self, tasks: list[asyncio.Task[Any]]) -> None:
        await self._shutdown.wait()
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._halted.wait(), SHUTDOWN_BUDGET_S)
        self.loop.stop()
        for t in tasks:
            t.cancel()

    # ---------------------------------------------------------------------------------- run

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.request_shutdown, signal.Signals(sig).name)
        if self.opts.record_path is not None:
            self.recorder = open_recorder(
                self.opts.record_path,
                columns(self.rid, self.role, self.in_neighbours),
                {
                    "scenario": self.cfg.name,
                    "robot_id": self.rid,
                    "role": self.role,
                    "in_neighbours": list(self.in_neighbours),
                    "control_hz": self.cfg.rates.control_hz,
                    "controller": self.cfg.controller.kind,
                    "mode": self.cfg.controller.mode,
                    "frame": self.cfg.controller.frame,
                    "leader_id": self.cfg.leader_id,
                    "version": __version__,
                    "source": "onboard",
                    "k_eta": self.cfg.funnel.k_eta,
                    "fleet": fleet_to_data(self.cfg),
                },
                max_bytes=self.cfg.recording.max_bytes or None,
            )
        self.log.info(
            "starting",
            version=__version__,
            fleet=self.cfg.name,
            serial=self.opts.serial_device,
            baud=self.opts.baud,
            control_hz=self.cfg.rates.control_hz,
            record=self.opts.record_path,
        )
        try:
            async with _TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._link_task(), "link"),
                    tg.create_task(self._bus_task(), "bus"),
                    tg.create_task(self.loop.run(), "control"),
                    tg.create_task(self._status_task(), "status"),
                ]
                self.sm.booted(self._wall(), "shell up: serial link, Zenoh and control loop started")
                tg.create_task(self._supervisor(tasks), "supervisor")
        except Exception as e:
            self.log.exception("daemon failed", error=str(e))
            self.exit_code = 1
        finally:
            self._safe_off()
            self.notifier.stopping(f"STOPPED: {self.sm.stop_cause or self._shutdown_cause}")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.board.close(), 0.2)
            self.bus.close()
            self.sleeper.close()
            if self.recorder is not None:
                self.recorder.close()
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
            self.log.info(
                "stopped",
                state=self.sm.state.name,
                cause=self.sm.stop_cause or self._shutdown_cause,
                exit_code=self.exit_code,
                **self.summary(),
            )
        return self.exit_code

    def _safe_off(self) -> None:
        """Last words to the MCU: zero torque, disarm (best effort)."""
        with contextlib.suppress(Exception):
            self.board.safe_off()
        now = self._wall()
        self.sm.shutdown(self._shutdown_cause or "exit", now)
        self.sm.halted("exit: zero torque sent, disarm sent", now)


def _notifier_from_environment() -> Notifier | None:
    try:
        from onboard import sdnotify
    except ImportError:
        return None
    make = getattr(sdnotify, "from_environment", None)
    n = make() if make is not None else None
    return n  # type: ignore[no-any-return]


GIL_SWITCH_INTERVAL_S = 0.0005
"""How long another Python thread (the recorder's writer, Zenoh's callback thread) may keep the GIL once the
control loop's thread wants it back. CPython's default, 5 ms, let a busy writer delay a tick by up to two
intervals: 10-13 ms lateness maxima, overruns at 100 Hz. At 0.5 ms the hand-off costs a few more switches."""


def run(opts: DaemonOptions) -> int:
    """Run the daemon until SIGTERM/SIGINT; the process exit code."""
    olog.configure(opts.log_format, opts.log_level)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    zenoh_runtime_default(os.environ)  # before the session opens: Zenoh reads it once

    async def main() -> int:
        d = Daemon(opts, notifier=_notifier_from_environment())
        return await d.run()

    return asyncio.run(main())
