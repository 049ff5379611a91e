"""What the live view shows, built from what the fleet publishes (docs/live-view.md). Pure: no I/O, no clock.

- :func:`build_scene`: every robot's body and head point from its state (the heartbeat, 10 Hz), its slot of
  the shape (the leader's head point and formation heading composed with the robot's slot of the fleet
  file's shape: :meth:`Formation.desired_position`) and the formation edges (a line from each robot to each
  in-neighbour);
- :func:`health_plot`: one robot's health message (onboard/health.py) as a flat JSON object to plot: η (x, y)
  against its funnel ρ and the lower bound -k_η ρ (the funnel is η ∈ (-k_η ρ, ρ), docs/controller.md),
  the lateness and one ``age_from_<j>_ms`` per in-neighbour;
- :func:`status_logs`: the log lines a new status gives against the previous one (state changes and
  warnings: neighbour problems, overruns, the serial link, MCU faults, publish errors).

:mod:`onboard.ground.foxglove` turns these values into Foxglove messages and serves them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from onboard.core.formation import Formation
from onboard.core.model import RobotState

Level = Literal["info", "warning", "error"]


@dataclass(frozen=True)
class RobotMark:
    """A robot as the scene draws it: its head point (x_m, y_m), heading and its centroid (the body)."""

    id: int
    x_m: float
    y_m: float
    yaw_rad: float
    centroid_x_m: float
    centroid_y_m: float
    leader: bool


@dataclass(frozen=True)
class SlotMark:
    """Where robot ``id``'s head point should be: its slot, placed by the leader's head point and heading."""

    id: int
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True)
class EdgeLine:
    """A formation edge (j, i) (i reads j) between the two robots' head points."""

    j: int
    i: int
    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float


@dataclass(frozen=True)
class Scene:
    robots: tuple[RobotMark, ...]
    slots: tuple[SlotMark, ...]
    edges: tuple[EdgeLine, ...]


@dataclass(frozen=True)
class LogLine:
    robot: int
    level: Level
    message: str


def build_scene(formation: Formation, states: Mapping[int, RobotState]) -> Scene:
    """The scene for the latest known state of each robot; a robot not heard of yet is left out, and so are
    the slots while the leader is not known and the edges with an unknown end."""
    h = formation.vehicle.head_offset_m
    robots = tuple(
        RobotMark(
            rid,
            s.x_m,
            s.y_m,
            s.yaw_rad,
            s.x_m - h * math.cos(s.yaw_rad),
            s.y_m - h * math.sin(s.yaw_rad),
            rid == formation.leader_id,
        )
        for rid, s in sorted(states.items())
        if rid in formation.slots
    )
    leader = states.get(formation.leader_id)
    slots: tuple[SlotMark, ...] = ()
    if leader is not None:
        slots = tuple(
            SlotMark(i, *formation.desired_position(i, leader), leader.frame_yaw_rad)
            for i in formation.ids
            if i != formation.leader_id
        )
    edges = tuple(
        EdgeLine(e.j, e.i, a.x_m, a.y_m, b.x_m, b.y_m)
        for e in formation.edges
        if (a := states.get(e.j)) is not None and (b := states.get(e.i)) is not None
    )
    return Scene(robots, slots, edges)


def _num(x: object) -> float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    f = float(x)
    return f if math.isfinite(f) else None


def health_plot(health: Mapping[str, Any], k_eta: float) -> dict[str, Any]:
    """A health message as the plots read it: every value a top-level number (or null), the funnel's two
    bounds beside η. Fields that are missing or of the wrong type are null."""
    eta = health.get("eta_m")
    ex = ey = None
    if isinstance(eta, list) and len(eta) == 2:
        ex, ey = _num(eta[0]), _num(eta[1])
    rho = _num(health.get("rho_m"))
    out: dict[str, Any] = {
        "robot": _num(health.get("robot")),
        "state": health.get("state") if isinstance(health.get("state"), str) else None,
        "t_s": _num(health.get("t_s")),
        "eta_x_m": ex,
        "eta_y_m": ey,
        "eta_norm_m": None if ex is None or ey is None else math.hypot(ex, ey),
        "rho_m": rho,
        "rho_lower_m": None if rho is None else -k_eta * rho,
        "margin": _num(health.get("margin")),
        "late_max_ms": _num(health.get("late_max_ms")),
        "overruns": _num(health.get("overruns")),
    }
    ages = health.get("ages_ms")
    if isinstance(ages, dict):
        for j, a in sorted(ages.items()):
            if isinstance(j, str) and j.isdigit():
                out[f"age_from_{j}_ms"] = _num(a)
    return out


def _block(status: Mapping[str, Any] | None, key: str) -> Mapping[str, Any]:
    b = None if status is None else status.get(key)
    return b if isinstance(b, dict) else {}


def status_logs(robot: int, prev: Mapping[str, Any] | None, cur: Mapping[str, Any]) -> tuple[LogLine, ...]:
    """The log lines of a new status ``cur`` after ``prev`` (None: the first one heard of this robot)."""
    out: list[LogLine] = []
    state, before = cur.get("state"), None if prev is None else prev.get("state")
    if state != before:
        cause = cur.get("stop_cause")
        stopped = state in ("STOPPING", "STOPPED") and cause
        text = f"state {before or '?'} -> {state}" + (f" ({cause})" if stopped else "")
        out.append(LogLine(robot, "warning" if stopped else "info", text))
    nbs, nbs0 = _block(cur, "neighbours"), _block(prev, "neighbours")
    for j, nb in sorted(nbs.items()):
        problem = nb.get("problem") if isinstance(nb, dict) else None
        old = nbs0.get(j)
        if problem and problem != (old.get("problem") if isinstance(old, dict) else None):
            out.append(LogLine(robot, "warning", f"neighbour {j}: {problem}"))
    loop, loop0 = _block(cur, "loop"), _block(prev, "loop")
    n, n0 = _num(loop.get("overruns")), _num(loop0.get("overruns"))
    if n is not None and n > (n0 or 0):  # (a restarted daemon counts from 0 again: nothing to say)
        out.append(LogLine(robot, "warning", f"{n - (n0 or 0):.0f} overrun(s), {n:.0f} in all"))
    link, link0 = _block(cur, "link"), _block(prev, "link")
    if link.get("connected") is False and link0.get("connected") is not False:
        out.append(LogLine(robot, "error", "serial link to the motor board down"))
    faults, faults0 = _block(cur, "mcu").get("faults"), _block(prev, "mcu").get("faults")
    if faults not in (None, "none") and faults != faults0:
        out.append(LogLine(robot, "error", f"MCU faults: {faults}"))
    e, e0 = _num(_block(cur, "bus").get("publish_errors")), _num(_block(prev, "bus").get("publish_errors"))
    if e is not None and e > (e0 or 0):
        out.append(LogLine(robot, "warning", f"{e - (e0 or 0):.0f} publish error(s)"))
    return tuple(out)
