"""The daemon's safety state machine (docs/design.md §7). Pure: time and every observation are parameters.

    BOOT --shell up--> LINK --hello, versions match--> CALIBRATE --gyro calibrated--> READY
    READY --start time reached and in-neighbours fresh--> RUNNING
    RUNNING --stop | estop | stale/invalid in-neighbour | link lost | fault | shutdown--> STOPPING
    STOPPING --zero torque sent and disarmed--> STOPPED
    STOPPED (clearable) --start command--> READY, or LINK when the serial link was lost

- LINK waits for the hello exchange; a protocol version mismatch is a fault: -> STOPPED (never armed).
- The motor board refusing the Config (:meth:`StateMachine.mcu_refused`) latches STOPPED before RUNNING:
  a board running on other limits than the fleet file's is never armed.
- A lost link before RUNNING goes back to LINK (hello again, then calibrate again: the MCU may have reset).
- A start is accepted only for a time not in the past and at most ``max_start_ahead_s`` ahead; a robot still
  in READY ``start_grace_s`` after its start time has *missed* the start: the start is cancelled (a
  READY -> READY transition, so that the shell can tell the fleet).
- ``stop`` before RUNNING cancels a pending start; ``estop`` before RUNNING latches STOPPED; a fleet halt
  (another robot stopped for a fault, docs/daemon.md) acts like ``stop``.
- ``shutdown`` (SIGTERM/SIGINT) from any state: -> STOPPING, then STOPPED once the shell zeroed and disarmed.
- STOPPED is *latched* after an emergency stop, a fault of the robot's own (funnel breach, non-finite output,
  MCU fault or refusal, version mismatch) or a shutdown: the process stays up (zero torque, disarmed,
  reporting) until it is restarted. Any other stop (a stop command, the end of the scenario, a fleet halt, a
  lost or stopped neighbour: the network; a lost serial link: the MCU reset) is *clearable*: a new start
  command leaves STOPPED for READY, or for LINK when the serial link was lost since the last run (the board
  must show itself again: hello, Config, calibration), and the robot runs again at the new start time.

Torque is allowed in RUNNING only: :meth:`StateMachine.gate` zeroes everything else.
Every transition carries its cause and goes to the ``on_transition`` callback (the shell logs it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from onboard.core.model import WheelTorques


class State(IntEnum):
    """Also the status byte of the published state (onboard/wire.py)."""

    BOOT = 0
    LINK = 1
    CALIBRATE = 2
    READY = 3
    RUNNING = 4
    STOPPING = 5
    STOPPED = 6


@dataclass(frozen=True)
class Transition:
    """``commanded``: a stop every robot comes to by itself (a stop or estop command, a fleet halt, the end
    of the scenario); any other stop of a running robot is its own, and the shell tells the fleet."""

    src: State
    dst: State
    cause: str
    at_unix_s: float
    commanded: bool = False

    @property
    def missed_start(self) -> bool:
        return self.src is State.READY and self.dst is State.READY


class StartRefused(ValueError):
    """A start command for a time the state machine does not accept (in the past, too far ahead)."""


class StateMachine:
    def __init__(
        self,
        on_transition: Callable[[Transition], None] | None = None,
        *,
        max_start_ahead_s: float = 60.0,
        start_grace_s: float = 1.0,
    ) -> None:
        self.state = State.BOOT
        self.start_at_unix_s: float | None = None
        self.stop_cause: str | None = None
        self.latched = False  # STOPPED may be left only by a restart of the process
        self.relink = False  # the serial link was lost since the last run: a restart goes through LINK
        self.restarts = 0  # clearable stops left by a new start command
        self.history: list[Transition] = []
        self._on_transition = on_transition
        self.max_start_ahead_s = float(max_start_ahead_s)
        self.start_grace_s = float(start_grace_s)

    # -- queries --------------------------------------------------------------------------------------------
    @property
    def torque_allowed(self) -> bool:
        return self.state is State.RUNNING

    def gate(self, torques: WheelTorques) -> WheelTorques:
        """The torques to send: ``torques`` in RUNNING, zero in every other state."""
        return torques if self.state is State.RUNNING else WheelTorques.zero()

    def t_s(self, now_unix_s: float) -> float | None:
        """Time since the fleet's t = 0 (the start command's wall time), once a start is scheduled."""
        return None if self.start_at_unix_s is None else now_unix_s - self.start_at_unix_s

    def arm_wanted(self, now_unix_s: float, lead_s: float) -> bool:
        """Whether the motor board should be armed: in RUNNING, and in READY within ``lead_s`` of a
        scheduled start (never earlier: a start far ahead must not leave the board armed meanwhile)."""
        if self.state is State.RUNNING:
            return True
        at = self.start_at_unix_s
        return self.state is State.READY and at is not None and at - now_unix_s <= lead_s

    # -- events ---------------------------------------------------------------------------------------------
    def _go(self, dst: State, cause: str, now_unix_s: float, commanded: bool = False) -> Transition:
        tr = Transition(self.state, dst, cause, now_unix_s, commanded)
        self.state = dst
        self.history.append(tr)
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr

    def _stop(
        self, cause: str, now_unix_s: float, commanded: bool = False, *, latch: bool = False
    ) -> Transition | None:
        """A controlled stop from wherever we are; ``latch``: only a restart of the process clears it."""
        if self.state in (State.STOPPING, State.STOPPED):
            self.latched = self.latched or latch  # a shutdown while stopping still latches
            return None
        self.stop_cause = cause
        self.latched = latch
        return self._go(State.STOPPING, cause, now_unix_s, commanded)

    def _latch(self, cause: str, now_unix_s: float) -> Transition:
        """Straight to a latched STOPPED (before RUNNING: never armed)."""
        self.start_at_unix_s = None
        self.stop_cause = cause
        self.latched = True
        return self._go(State.STOPPED, cause, now_unix_s)

    def booted(self, now_unix_s: float, cause: str = "shell up, waiting for hello") -> Transition | None:
        if self.state is State.BOOT:
            return self._go(State.LINK, cause, now_unix_s)
        return None

    def hello(self, versions_match: bool, detail: str, now_unix_s: float) -> Transition | None:
        """The MCU's hello arrived. ``detail`` names the versions (for the log)."""
        if self.state is not State.LINK:
            return None
        if not versions_match:
            return self._latch(f"protocol version mismatch: {detail}", now_unix_s)
        self.relink = False
        return self._go(State.CALIBRATE, f"hello exchanged, {detail}", now_unix_s)

    def calibrated(self, detail: str, now_unix_s: float) -> Transition | None:
        if self.state is not State.CALIBRATE:
            return None
        return self._go(State.READY, f"gyro calibrated at standstill: {detail}", now_unix_s)

    def mcu_refused(self, detail: str, now_unix_s: float) -> Transition | None:
        """The motor board refused what it must run with (the Config): never arm. Latches STOPPED before
        RUNNING; a controlled stop while running."""
        cause = f"motor board refused: {detail}"
        if self.state in (State.LINK, State.CALIBRATE, State.READY):
            return self._latch(cause, now_unix_s)
        return self.fault(cause, now_unix_s)

    def link_lost(self, detail: str, now_unix_s: float) -> Transition | None:
        cause = f"link lost: {detail}"
        if self.state in (State.CALIBRATE, State.READY):
            return self._go(State.LINK, cause, now_unix_s)
        if self.state is State.RUNNING:
            self.relink = True
            return self._stop(cause, now_unix_s)
        if self.state in (State.STOPPING, State.STOPPED):
            self.relink = True
        return None

    def start_command(self, at_unix_s: float, now_unix_s: float) -> bool:
        """Schedule the start (t = 0 at ``at_unix_s``); accepted before RUNNING, and in a clearable STOPPED
        (the restart: -> READY, or -> LINK when the serial link was lost since the run). Returns whether.

        Raises :class:`StartRefused` for a time in the past or more than ``max_start_ahead_s`` ahead (a
        pending start is left as it was)."""
        if self.state in (State.RUNNING, State.STOPPING) or (self.state is State.STOPPED and self.latched):
            return False
        ahead = at_unix_s - now_unix_s
        if not ahead >= 0.0:  # NaN included
            raise StartRefused(f"start time {at_unix_s!r} is {-ahead:.3f} s in the past")
        if ahead > self.max_start_ahead_s:
            raise StartRefused(
                f"start time is {ahead:.3f} s ahead, more than failsafe.max_start_ahead_s = "
                f"{self.max_start_ahead_s:g} s"
            )
        self.start_at_unix_s = float(at_unix_s)
        if self.state is State.STOPPED:
            self.restarts += 1
            was = self.stop_cause
            self.stop_cause = None
            dst = State.LINK if self.relink else State.READY
            self._go(dst, f"restart: new start command in {ahead:.3f} s (stopped for: {was})", now_unix_s)
        return True

    def stop_command(self, reason: str, now_unix_s: float) -> Transition | None:
        if self.state is State.RUNNING:
            return self._stop(f"stop command: {reason}", now_unix_s, commanded=True)
        self.start_at_unix_s = None  # cancels a pending start
        return None

    def fleet_halt(self, cause: str, now_unix_s: float) -> Transition | None:
        """Another robot of the fleet stopped for a fault (the fleet-wide stop policy): like ``stop``."""
        if self.state is State.RUNNING:
            return self._stop(f"fleet halt: {cause}", now_unix_s, commanded=True)
        self.start_at_unix_s = None
        return None

    def estop(self, reason: str, now_unix_s: float) -> Transition | None:
        cause = f"emergency stop: {reason}"
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s, commanded=True, latch=True)
        if self.state in (State.STOPPING, State.STOPPED):
            self.latched = True  # an estop of a stopped robot latches it all the same
            return None
        return self._latch(cause, now_unix_s)

    def fault(self, cause: str, now_unix_s: float) -> Transition | None:
        """Anything of the robot's own the shell judges unsafe while running (funnel breach, MCU fault,
        non-finite output): latched."""
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s, latch=True)
        return None

    def finished(self, cause: str, now_unix_s: float) -> Transition | None:
        """The scenario's duration is over (every robot reaches it on its own clock)."""
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s, commanded=True)
        return None

    def shutdown(self, cause: str, now_unix_s: float) -> Transition | None:
        return self._stop(cause, now_unix_s, latch=True)

    def halted(self, detail: str, now_unix_s: float) -> Transition | None:
        """The shell has sent zero torque and disarmed."""
        if self.state is State.STOPPING:
            return self._go(State.STOPPED, detail, now_unix_s)
        return None

    def tick(self, now_unix_s: float, neighbour_problem: str | None) -> Transition | None:
        """Time-driven transitions, once per control tick.

        neighbour_problem: why the robot may not (keep) run(ning), or None when it may.
        """
        if self.state is State.READY:
            at = self.start_at_unix_s
            if at is None or now_unix_s < at:
                return None
            late = now_unix_s - at
            if neighbour_problem is None:
                return self._go(State.RUNNING, f"start time reached (t = {late:.3f} s)", now_unix_s)
            if late > self.start_grace_s:
                self.start_at_unix_s = None
                cause = f"start missed: not ready {late:.3f} s after the start time ({neighbour_problem})"
                return self._go(State.READY, cause, now_unix_s)
            return None
        if self.state is State.RUNNING and neighbour_problem is not None:
            return self._stop(neighbour_problem, now_unix_s)
        return None
