"""The daemon's safety state machine (DESIGN.md §7). Pure: time and every observation are parameters.

    BOOT --shell up--> LINK --hello, versions match--> CALIBRATE --gyro calibrated--> READY
    READY --start time reached and in-neighbours fresh--> RUNNING
    RUNNING --stop | estop | stale/invalid in-neighbour | link lost | fault | shutdown--> STOPPING
    STOPPING --zero torque sent and disarmed--> STOPPED

- LINK waits for the hello exchange; a protocol version mismatch is a fault: -> STOPPED (never armed).
- A lost link before RUNNING goes back to LINK (hello again, then calibrate again: the MCU may have reset).
- ``stop`` before RUNNING cancels a pending start; ``estop`` before RUNNING latches STOPPED.
- ``shutdown`` (SIGTERM/SIGINT) from any state: -> STOPPING, then STOPPED once the shell zeroed and disarmed.
- STOPPED is terminal: the process stays up (zero torque, disarmed, reporting) until it is told to exit.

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
    src: State
    dst: State
    cause: str
    at_unix_s: float


class StateMachine:
    def __init__(self, on_transition: Callable[[Transition], None] | None = None) -> None:
        self.state = State.BOOT
        self.start_at_unix_s: float | None = None
        self.stop_cause: str | None = None
        self.history: list[Transition] = []
        self._on_transition = on_transition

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

    # -- events ---------------------------------------------------------------------------------------------
    def _go(self, dst: State, cause: str, now_unix_s: float) -> Transition:
        tr = Transition(self.state, dst, cause, now_unix_s)
        self.state = dst
        self.history.append(tr)
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr

    def _stop(self, cause: str, now_unix_s: float) -> Transition | None:
        """A controlled stop from wherever we are."""
        if self.state in (State.STOPPING, State.STOPPED):
            return None
        self.stop_cause = cause
        return self._go(State.STOPPING, cause, now_unix_s)

    def booted(self, now_unix_s: float, cause: str = "shell up, waiting for hello") -> Transition | None:
        if self.state is State.BOOT:
            return self._go(State.LINK, cause, now_unix_s)
        return None

    def hello(self, versions_match: bool, detail: str, now_unix_s: float) -> Transition | None:
        """The MCU's hello arrived. ``detail`` names the versions (for the log)."""
        if self.state is not State.LINK:
            return None
        if not versions_match:
            self.stop_cause = f"protocol version mismatch: {detail}"
            return self._go(State.STOPPED, self.stop_cause, now_unix_s)
        return self._go(State.CALIBRATE, f"hello exchanged, {detail}", now_unix_s)

    def calibrated(self, detail: str, now_unix_s: float) -> Transition | None:
        if self.state is not State.CALIBRATE:
            return None
        return self._go(State.READY, f"gyro calibrated at standstill: {detail}", now_unix_s)

    def link_lost(self, detail: str, now_unix_s: float) -> Transition | None:
        cause = f"link lost: {detail}"
        if self.state in (State.CALIBRATE, State.READY):
            return self._go(State.LINK, cause, now_unix_s)
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s)
        return None

    def start_command(self, at_unix_s: float, now_unix_s: float) -> bool:
        """Schedule the start (t = 0 at ``at_unix_s``); accepted before RUNNING only (returns whether)."""
        if self.state in (State.RUNNING, State.STOPPING, State.STOPPED):
            return False
        self.start_at_unix_s = float(at_unix_s)
        return True

    def stop_command(self, reason: str, now_unix_s: float) -> Transition | None:
        if self.state is State.RUNNING:
            return self._stop(f"stop command: {reason}", now_unix_s)
        self.start_at_unix_s = None  # cancels a pending start
        return None

    def estop(self, reason: str, now_unix_s: float) -> Transition | None:
        cause = f"emergency stop: {reason}"
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s)
        if self.state in (State.STOPPING, State.STOPPED):
            return None
        self.start_at_unix_s = None
        self.stop_cause = cause
        return self._go(State.STOPPED, cause, now_unix_s)

    def fault(self, cause: str, now_unix_s: float) -> Transition | None:
        """Anything the shell judges unsafe while running (funnel breach, MCU fault, duration over, ...)."""
        if self.state is State.RUNNING:
            return self._stop(cause, now_unix_s)
        return None

    def shutdown(self, cause: str, now_unix_s: float) -> Transition | None:
        return self._stop(cause, now_unix_s)

    def halted(self, detail: str, now_unix_s: float) -> Transition | None:
        """The shell has sent zero torque and disarmed."""
        if self.state is State.STOPPING:
            return self._go(State.STOPPED, detail, now_unix_s)
        return None

    def tick(self, now_unix_s: float, neighbour_problem: str | None) -> Transition | None:
        """Time-driven transitions, once per control tick.

        neighbour_problem: why the in-neighbours are not all fresh and valid, or None when they are.
        """
        if self.state is State.READY:
            at = self.start_at_unix_s
            if at is not None and now_unix_s >= at and neighbour_problem is None:
                late = now_unix_s - at
                return self._go(State.RUNNING, f"start time reached (t = {late:.3f} s)", now_unix_s)
            return None
        if self.state is State.RUNNING and neighbour_problem is not None:
            return self._stop(neighbour_problem, now_unix_s)
        return None
