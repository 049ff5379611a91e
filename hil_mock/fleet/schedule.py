"""The run's timed fault actions, in the order the runner carries them out (pure: no processes, no clock).

``hil-mock fleet`` flags and :class:`~hil_mock.fleet.options.FleetOptions` fields become one sorted list of
:class:`Action`: ``--kill ID@S`` (SIGKILL), ``--freeze ID@S:DUR`` (SIGSTOP, then SIGCONT ``DUR`` later),
``--fault ID@S:JSON`` (a mock's fault switch), ``--router-restart S`` (the router stopped as ``systemctl
restart`` does, SIGTERM, and started again on the same port), ``--clock-step ID@S:STEP`` (that daemon's wall
clock steps by STEP seconds) and ``--start-again S`` (the operator's new
start command: a clearable stop runs again, docs/daemon.md). Times are seconds after the fleet's start.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from hil_mock.fleet.options import ROUTER, FleetOptions

ActionKind = Literal["kill", "freeze", "thaw", "fault", "clock_step", "router_restart", "start"]

_ORDER: dict[str, int] = {
    "thaw": 0,
    "kill": 1,
    "freeze": 2,
    "fault": 3,
    "clock_step": 4,
    "router_restart": 5,
    "start": 6,
}
"""Ties at one instant: a thaw before a new freeze of the same robot, the operator's start last."""


@dataclass(frozen=True)
class Action:
    at_s: float
    kind: ActionKind
    robot: int | None = None  # None: the router or the whole fleet
    command: dict[str, Any] = field(default_factory=dict)  # a fault switch, or a clock step's step_s


def actions(opts: FleetOptions) -> list[Action]:
    """Every timed action of the run, sorted by time (stable for ties, see ``_ORDER``)."""
    out: list[Action] = []
    for rid, at in opts.kill:
        out.append(Action(at, "kill", rid))
    for rid, at, dur in opts.freeze:
        out.append(Action(at, "freeze", rid))
        out.append(Action(at + dur, "thaw", rid))
    for rid, at, cmd in opts.faults:
        out.append(Action(at, "fault", rid, dict(cmd)))
    for rid, at, step in opts.clock_step:
        out.append(Action(at, "clock_step", rid, {"step_s": step}))
    for at in opts.router_restart:
        out.append(Action(at, "router_restart", ROUTER))
    for at in opts.start_again:
        out.append(Action(at, "start"))
    return sorted(out, key=lambda a: (a.at_s, _ORDER[a.kind]))


def due(pending: list[Action], t_s: float) -> list[Action]:
    """Pop and return the actions due at ``t_s`` (``pending`` sorted, as :func:`actions` returns it)."""
    n = 0
    while n < len(pending) and pending[n].at_s <= t_s:
        n += 1
    taken = pending[:n]
    del pending[:n]
    return taken
