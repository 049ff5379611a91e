"""The plants' true states: the mocks' traces read back and resampled into the simulator's trace format, with
the true formation error η of every follower (docs/design.md §4.1)."""

from __future__ import annotations

import bisect
import json
import math
from pathlib import Path
from typing import Any

from hil_mock.fleet.options import CONTROLLER_COLUMNS, TRUTH_HZ, FleetError
from hil_mock.report import Trace
from onboard.core.config import FleetConfig
from onboard.core.formation import Formation, eta_from_positions, eta_terms
from onboard.core.leader import leader_reference
from onboard.core.model import Pose, RobotState


def read_truth(path: Path) -> tuple[dict[str, Any], list[list[Any]]]:
    """A mock's true-state trace: (header, rows ``[wall_s, x, y, yaw, v, ω, [τ×4], armed]``)."""
    header: dict[str, Any] = {}
    rows: list[list[Any]] = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f):
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except ValueError:
                continue  # a line cut short by a kill
            if n == 0 and isinstance(obj, dict):
                header = obj
            elif isinstance(obj, list) and len(obj) == 8:
                rows.append(obj)
    return header, rows


def truth_trace(
    cfg: FleetConfig,
    truths: dict[int, list[list[Any]]],
    t0_unix_s: float,
    t_end_s: float,
    rate_hz: float = TRUTH_HZ,
    recordings: dict[int, Trace] | None = None,
) -> Trace:
    """The fleet's true states on one time grid (t = 0 at ``t0_unix_s``) in the simulator's trace format:
    head points, headings, speeds, applied torques (zero-order hold), the leader's reference and every
    follower's true η (formation frame: the leader's true heading; docs/design.md §4.1, as the simulator).

    ``recordings``: the daemons' per-tick recordings; the followers' own controller quantities (S, ξ, δ̂, u:
    computed from their estimates) are added from them, held from one recorded tick to the next."""
    formation = Formation.from_config(cfg)
    h = formation.vehicle.head_offset_m
    ids = [r.id for r in cfg.robots]
    followers = [i for i in ids if i != cfg.leader_id]
    cols = ["t_s", "ref.v_mps", "ref.omega_radps"]
    for k in ids:
        cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps")]
        cols += [f"{k}.tau_{w}_nm" for w in ("fl", "rl", "fr", "rr")]
    for i in followers:
        cols += [f"{i}.eta_x_m", f"{i}.eta_y_m"]
    held: list[tuple[list[float], list[list[float]]]] = []  # per recorded follower: tick times, columns
    for i, rec in sorted((recordings or {}).items()):
        names = [f"{i}.{c}" for c in CONTROLLER_COLUMNS if f"{i}.{c}" in rec]
        if i not in followers or not names or "t_s" not in rec:
            continue
        rt = rec["t_s"]
        ok = [q for q in range(len(rt)) if math.isfinite(rt[q])]
        held.append(([rt[q] for q in ok], [[rec[c][q] for q in ok] for c in names]))
        cols += names
    trace = Trace(
        cols,
        {
            "scenario": cfg.name,
            "source": "hil-mock fleet (true states)",
            "control_hz": cfg.rates.control_hz,
            "physics_hz": cfg.rates.physics_hz,
        },
    )
    walls = {k: [r[0] for r in truths[k]] for k in ids}
    n = math.floor(t_end_s * rate_hz + 1e-9) + 1
    terms = {i: eta_terms(formation, i, cfg.controller.frame, cfg.leader_id) for i in followers}
    for s in range(n):
        t = s / rate_hz
        wall = t0_unix_s + t
        states: dict[int, RobotState] = {}
        row: list[float] = [t]
        ref = leader_reference(cfg.leader, t)
        row += [ref.v_mps, ref.omega_radps]
        for k in ids:
            rows, w = truths[k], walls[k]
            j = bisect.bisect_right(w, wall)
            if j == 0 or j >= len(rows):
                return trace if len(trace) else _raise_short(k)
            a, b = rows[j - 1], rows[j]
            f = (wall - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
            x, y, yaw, v, om = (a[q] + f * (b[q] - a[q]) for q in range(1, 6))
            pose = Pose(x, y, yaw)
            states[k] = RobotState.from_centroid(pose, v, om, h)
            st = states[k]
            row += [st.x_m, st.y_m, yaw, v, om, *a[6]]
        heads = {k: (st.x_m, st.y_m) for k, st in states.items()}
        rot = {k: (math.cos(st.yaw_rad), math.sin(st.yaw_rad)) for k, st in states.items()}
        for i in followers:
            row += eta_from_positions(terms[i], heads[i], heads, rot)
        for times, values in held:
            q = bisect.bisect_right(times, t + 1e-9) - 1
            row += [v[q] if q >= 0 else math.nan for v in values]
        trace.append_values(row)
    return trace


def _raise_short(robot_id: int) -> Trace:
    raise FleetError(f"robot {robot_id}: its true-state trace does not cover the start of the run")
