"""The per-tick trace of a formation run and the JSON report built from it.

Trace format (docs/simulator.md): a table of float columns, one row per control tick, plus a ``meta`` dict.
On disk it is JSON lines: the first line is ``{"meta": {...}}``, every further line one row as a flat
object ``{"t_s": ..., "0.x_m": ..., ...}``; a missing key or ``null`` means "not recorded" (NaN). Columns:

    t_s                              tick time (s)
    ref.v_mps, ref.omega_radps       the leader's reference (v_L(t), ω_L(t))
    <k>.x_m, <k>.y_m                 robot k's head point p_k (true state in the simulator)
    <k>.yaw_rad, <k>.v_mps, <k>.omega_radps
    <k>.tau_fl_nm ... <k>.tau_rr_nm  wheel torques applied from this tick on (after saturation)
    <i>.eta_<a>_m, <i>.S_<a>, <i>.xi_<a>, <i>.delta_hat_<a>, <i>.u_<a>
                                     follower i's controller quantities for axis a ∈ {x, y} (as computed)
    <i>.margin_<a>                   optional: the smallest normalised funnel margin of the true η over every
                                     physics step since the previous row (the simulator writes it)

Only ``t_s`` and the robots' head points are required by :func:`build_report`; everything else is used when
present. The daemon's per-tick recording can produce the same rows for its own robot.

Definitions (docs/simulator.md explains why):

- normalised funnel margin of η ∈ [-k_η ρ, ρ]: ``min(1 - η/ρ, 1 + η/(k_η ρ))``: 1 at η = 0, 0 on a bound,
  negative outside; ``funnel_held`` iff the minimum over every axis, follower and sample is > 0.
- settling time of an axis: the first time after which |η| stays ≤ the band until the end; the band is 1% of
  the shortest desired distance (9 mm for the experiment's 0.9 m rhombus) unless given.
- "the leader turns": |ω_L,ref| > ``TURN_THRESHOLD_RADPS``, at samples from ``formed_s`` on (the first
  sample at which every |η| is within the band), so that the rotation error measures the formed shape, not
  the initial approach; a shape that deforms in the turn afterwards still counts.
- "leader in front": in the leader's frame (origin its head point, x along its heading) every follower's head
  point has x < 0, at every sample.
"""

from __future__ import annotations

import json
import math
import struct
from array import array
from collections.abc import Iterable, Iterator, Mapping
from itertools import combinations
from pathlib import Path
from typing import Any

from onboard.core.config import FleetConfig, parse_fleet
from onboard.core.formation import AXES
from onboard.core.model import WHEELS
from onboard.fleetfile import load_scenario

__all__ = [
    "TURN_THRESHOLD_RADPS",
    "Trace",
    "build_report",
    "desired_distances",
    "fleet_of",
    "format_table",
    "funnel_margin",
    "polygon_order",
    "rho",
]

TURN_THRESHOLD_RADPS = 1e-3
SETTLE_BAND_FRACTION = 0.01  # settled: |η| within 1% of the shortest desired distance
CONVERGED_REL = 0.01  # claim "shape converged": every final pair error < 1% of its desired distance ...
CONVERGED_DEG = 1.0  # ... and every final interior-angle error < 1 degree
RIGID_TURN_REL = 0.02  # claim "rigid while turning": every pair error while turning < 2% of its distance
NAN = float("nan")


class Trace:
    """Columns of floats (``array('d')``) with one row per control tick, plus metadata.

    :meth:`append_values` (the simulator's per-tick path) only extends one flat buffer, with the row packed
    as doubles in one ``struct`` call (array's extend from a list converts item by item: 6.3 against 1.8 µs
    for a row of 75, ``timeit`` on the development machine); the columns are filled from it when next read.
    """

    def __init__(self, columns: Iterable[str], meta: Mapping[str, Any] | None = None) -> None:
        self.meta: dict[str, Any] = dict(meta or {})
        self.names: list[str] = list(dict.fromkeys(columns))
        self._columns: dict[str, array[float]] = {n: array("d") for n in self.names}
        self._pending: array[float] = array("d")
        self._pack = struct.Struct(f"{len(self.names)}d").pack  # one row as doubles, the width of names

    @property
    def columns(self) -> dict[str, array[float]]:
        if self._pending:
            n = len(self.names)
            flat = self._pending
            for c, name in enumerate(self.names):
                self._columns[name].extend(flat[c::n])
            self._pending = array("d")
        return self._columns

    def __len__(self) -> int:
        if not self.names:
            return 0
        return len(self._columns[self.names[0]]) + len(self._pending) // len(self.names)

    def __contains__(self, name: object) -> bool:
        return name in self._columns

    def __getitem__(self, name: str) -> array[float]:
        return self.columns[name]

    def append_values(self, values: list[float]) -> None:
        """Append one row given in column order (the fast path)."""
        if len(values) != len(self.names):
            raise ValueError(f"expected {len(self.names)} values, got {len(values)}")
        self._pending.frombytes(self._pack(*values))

    def append(self, row: Mapping[str, float | None]) -> None:
        """Append one row by name; missing or None values are NaN; unknown names add a column."""
        cols = self.columns
        n = len(self)
        for name in row:
            if name not in cols:
                self.names.append(name)
                cols[name] = array("d", [NAN] * n)
                self._pack = struct.Struct(f"{len(self.names)}d").pack
        for name, col in cols.items():
            val = row.get(name)
            col.append(NAN if val is None else float(val))

    def row(self, k: int) -> dict[str, float]:
        cols = self.columns
        return {n: cols[n][k] for n in self.names}

    def rows(self) -> Iterator[dict[str, float]]:
        for k in range(len(self)):
            yield self.row(k)

    def write_jsonl(self, path: str | Path) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"meta": self.meta}) + "\n")
            for row in self.rows():
                fh.write(json.dumps({k: (None if math.isnan(v) else v) for k, v in row.items()}) + "\n")

    @staticmethod
    def read_jsonl(path: str | Path) -> Trace:
        """Read a trace written by :meth:`write_jsonl` (or by the daemon's recording in the same format)."""
        meta: dict[str, Any] = {}
        rows: list[dict[str, Any]] = []
        with open(path, encoding="utf-8") as fh:
            for n, line in enumerate(fh, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not JSON: {exc.msg}") from None
                if not isinstance(obj, dict):
                    raise ValueError(f"{path}:{n}: expected an object per line")
                if "meta" in obj and len(obj) == 1 and isinstance(obj["meta"], dict):
                    meta.update(obj["meta"])
                else:
                    rows.append(obj)
        names: dict[str, None] = {}
        for r in rows:
            for k in r:
                if k not in names:
                    names[k] = None
        trace = Trace(names, meta)
        for name, col in trace.columns.items():
            col.extend(NAN if (v := r.get(name)) is None else float(v) for r in rows)
        return trace


def fleet_of(trace: Trace, scenario: str | None = None) -> FleetConfig:
    """The fleet a trace was recorded with.

    ``scenario`` (a name or file) if given, else the fleet stored in the trace's metadata (``meta["fleet"]``,
    as written by the simulator), else ``meta["scenario"]`` by name.
    """
    if scenario is not None:
        return load_scenario(scenario)
    data = trace.meta.get("fleet")
    if isinstance(data, dict):
        return parse_fleet(data, "trace metadata")
    name = trace.meta.get("scenario")
    if isinstance(name, str):
        return load_scenario(name)
    raise ValueError("the trace names no fleet (no meta.fleet or meta.scenario): pass --scenario")


# ---------------------------------------------------------------------------------------------- geometry


def rho(cfg: FleetConfig, t_s: float) -> float:
    """The funnel ρ(t) = (ρ0 - ρ∞) e^(-k t) + ρ∞ of eq. (10)."""
    f = cfg.funnel
    return (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * t_s) + f.rho_inf_m


def funnel_margin(eta: float, rho_m: float, k_eta: float) -> float:
    """Normalised margin of η in [-k_η ρ, ρ]: 1 at 0, 0 on a bound, < 0 outside."""
    return min(1.0 - eta / rho_m, 1.0 + eta / (k_eta * rho_m))


def pair_key(a: int, b: int) -> str:
    return f"{min(a, b)}-{max(a, b)}"


def desired_distances(cfg: FleetConfig) -> dict[str, float]:
    """Desired head-point distances from the slots: every graph edge first (file order), then the other pairs
    (the diagonals of the rhombus: 0-3 and 1-2)."""
    slots = cfg.shape.slots
    out: dict[str, float] = {}
    pairs = [(j, i) for j, i in cfg.shape.edges] + list(combinations(sorted(slots), 2))
    for a, b in pairs:
        key = pair_key(a, b)
        if key not in out:
            out[key] = math.dist(slots[a], slots[b])
    return out


def polygon_order(cfg: FleetConfig) -> list[int]:
    """The robots ordered around the shape (by angle about the slots' centroid): the polygon of Fig. 5(c)."""
    slots = cfg.shape.slots
    cx = sum(p[0] for p in slots.values()) / len(slots)
    cy = sum(p[1] for p in slots.values()) / len(slots)
    return sorted(slots, key=lambda k: math.atan2(slots[k][1] - cy, slots[k][0] - cx))


def interior_angle(prev: tuple[float, float], at: tuple[float, float], nxt: tuple[float, float]) -> float:
    """The angle at ``at`` between the directions to ``prev`` and ``nxt``, rad in [0, π]."""
    ax, ay = prev[0] - at[0], prev[1] - at[1]
    bx, by = nxt[0] - at[0], nxt[1] - at[1]
    return abs(math.atan2(ax * by - ay * bx, ax * bx + ay * by))


def desired_angles(cfg: FleetConfig) -> dict[int, float]:
    order = polygon_order(cfg)
    s = cfg.shape.slots
    n = len(order)
    return {order[k]: interior_angle(s[order[k - 1]], s[order[k]], s[order[(k + 1) % n]]) for k in range(n)}


def angles_at(cfg: FleetConfig, trace: Trace, k: int) -> dict[int, float]:
    """Interior angles of the actual polygon at sample k."""
    order = polygon_order(cfg)
    n = len(order)
    pts = {r: (trace[f"{r}.x_m"][k], trace[f"{r}.y_m"][k]) for r in order}
    return {
        order[m]: interior_angle(pts[order[m - 1]], pts[order[m]], pts[order[(m + 1) % n]]) for m in range(n)
    }


# ---------------------------------------------------------------------------------------------- the report


def _finite(values: Iterable[float]) -> list[float]:
    return [v for v in values if not math.isnan(v)]


def settling_time(times: array[float], eta: array[float], band: float) -> float:
    """First time after which |η| stays ≤ band to the end (the first sample if always; the last if never)."""
    last_out = -1
    for k in range(len(eta) - 1, -1, -1):
        if not abs(eta[k]) <= band:  # NaN counts as outside
            last_out = k
            break
    if last_out == len(eta) - 1:
        return math.inf
    return times[last_out + 1] if last_out >= 0 else times[0]


def _eta_columns(cfg: FleetConfig, trace: Trace) -> dict[str, array[float]]:
    """The controllers' η columns if recorded, by axis key ``"1x"``."""
    out: dict[str, array[float]] = {}
    for r in cfg.robots:
        if r.role == "leader":
            continue
        for a in AXES:
            name = f"{r.id}.eta_{a}_m"
            if name in trace:
                out[f"{r.id}{a}"] = trace[name]
    return out


def build_report(cfg: FleetConfig, trace: Trace, *, settle_band_m: float | None = None) -> dict[str, Any]:
    """The JSON report of a run (docs/simulator.md): funnel, per-axis, per-edge, leader-in-front, torques."""
    n = len(trace)
    if n == 0:
        raise ValueError("empty trace")
    t = trace["t_s"]
    f = cfg.funnel
    want = desired_distances(cfg)
    band = SETTLE_BAND_FRACTION * min(want.values()) if settle_band_m is None else settle_band_m
    rhos = [rho(cfg, tk) for tk in t]
    lead = cfg.leader_id
    followers = [r.id for r in cfg.robots if r.role != "leader"]

    # --- per axis
    axes: dict[str, dict[str, float | None]] = {}
    eta_cols = _eta_columns(cfg, trace)
    worst_margin = math.inf
    t_end = t[n - 1]
    last10 = [k for k in range(n) if t[k] >= t_end - 10.0]
    settle_all = 0.0
    for i in followers:
        for a in AXES:
            key = f"{i}{a}"
            eta = eta_cols.get(key)
            if eta is None:
                continue
            # NaN (a tick without a recorded η) is left out here; it does count against settling
            margins = _finite(funnel_margin(eta[k], rhos[k], f.k_eta) for k in range(n))
            margin_col = f"{i}.margin_{a}"
            if margin_col in trace:
                margins += _finite(trace[margin_col])
            m = min(margins, default=math.inf)
            worst_margin = min(worst_margin, m)
            ts = settling_time(t, eta, band)
            settle_all = max(settle_all, ts)
            entry: dict[str, float | None] = {
                "max_abs_eta_last10s_m": max(_finite(abs(eta[k]) for k in last10), default=None),
                "min_funnel_margin": m,
                "settling_time_s": ts if math.isfinite(ts) else None,
                "final_eta_m": eta[n - 1],
            }
            s_col = f"{i}.S_{a}"
            if s_col in trace:
                ks_a = axis_k_s(cfg, trace, i, a)
                s_margins = _finite(funnel_margin(trace[s_col][k] / ks_a, rhos[k], f.k_eta) for k in range(n))
                entry["min_S_funnel_margin"] = min(s_margins) if s_margins else None
            axes[key] = entry

    # --- edges and diagonals
    omega_ref = trace.columns.get("ref.omega_radps")
    turning_all = (
        [k for k in range(n) if abs(omega_ref[k]) > TURN_THRESHOLD_RADPS] if omega_ref is not None else []
    )
    # the shape has formed when every |η| is within the band at the same sample, for the first time
    formed_k = next(
        (k for k in range(n) if eta_cols and all(abs(col[k]) <= band for col in eta_cols.values())), None
    )
    formed_s = t[formed_k] if formed_k is not None else math.inf
    turning = [k for k in turning_all if t[k] >= formed_s]
    edges: dict[str, dict[str, float | None]] = {}
    for key, d_des in want.items():
        a_id, b_id = (int(s) for s in key.split("-"))
        ax, ay, bx, by = (
            trace[f"{a_id}.x_m"],
            trace[f"{a_id}.y_m"],
            trace[f"{b_id}.x_m"],
            trace[f"{b_id}.y_m"],
        )
        err = [math.hypot(ax[k] - bx[k], ay[k] - by[k]) - d_des for k in range(n)]
        edges[key] = {
            "desired_m": d_des,
            "final_m": err[n - 1] + d_des,
            "final_error_m": abs(err[n - 1]),
            "max_error_rotation_m": max(abs(err[k]) for k in turning) if turning else None,
            "max_error_turning_incl_transient_m": max(abs(err[k]) for k in turning_all)
            if turning_all
            else None,
            "max_error_last10s_m": max(abs(err[k]) for k in last10),
        }

    # --- interior angles
    want_ang = desired_angles(cfg)
    final_ang = angles_at(cfg, trace, n - 1)
    angles = {
        str(r): {
            "desired_deg": math.degrees(want_ang[r]),
            "final_deg": math.degrees(final_ang[r]),
            "final_error_deg": abs(math.degrees(final_ang[r] - want_ang[r])),
        }
        for r in want_ang
    }

    # --- leader in front
    lx, ly, lth = trace[f"{lead}.x_m"], trace[f"{lead}.y_m"], trace[f"{lead}.yaw_rad"]
    front_margin = math.inf
    front_violations = 0
    for k in range(n):
        c, s = math.cos(lth[k]), math.sin(lth[k])
        worst = -math.inf
        for i in followers:
            dx = trace[f"{i}.x_m"][k] - lx[k]
            dy = trace[f"{i}.y_m"][k] - ly[k]
            worst = max(worst, c * dx + s * dy)
        front_margin = min(front_margin, -worst)
        if worst >= 0.0:
            front_violations += 1

    # --- torques
    max_tau = 0.0
    per_robot_tau: dict[str, float] = {}
    for r in cfg.robots:
        peak = 0.0
        for w in WHEELS:
            name = f"{r.id}.tau_{w}_nm"
            if name in trace:
                vals = _finite(trace[name])
                if vals:
                    peak = max(peak, max(abs(v) for v in vals))
        per_robot_tau[str(r.id)] = peak
        max_tau = max(max_tau, peak)

    side = min(d for d in want.values())
    report: dict[str, Any] = {
        "scenario": cfg.name,
        "controller": trace.meta.get("controller", cfg.controller.kind),
        "funnel_held": worst_margin > 0.0,
        "min_funnel_margin": worst_margin if math.isfinite(worst_margin) else None,
        "funnel_checked_at": "physics steps" if any(f"{i}.margin_x" in trace for i in followers) else "ticks",
        "s_funnel_held": _s_funnel_held(axes),
        "settle_band_m": band,
        "settled_s": settle_all,
        "formed_s": formed_s,
        "axes": axes,
        "edges": edges,
        "max_edge_error_rotation_m": max(
            (e["max_error_rotation_m"] for e in edges.values() if e["max_error_rotation_m"] is not None),
            default=None,
        ),
        "max_edge_error_rotation_rel": (
            max(
                (
                    e["max_error_rotation_m"] / e["desired_m"]  # type: ignore[operator]
                    for e in edges.values()
                    if e["max_error_rotation_m"] is not None
                ),
                default=None,
            )
        ),
        "shortest_side_m": side,
        "turning_samples": len(turning),
        "turning_first_last_s": [t[turning[0]], t[turning[-1]]] if turning else None,
        "angles": angles,
        "leader_in_front": front_violations == 0,
        "leader_front_margin_m": front_margin,
        "max_wheel_torque_nm": max_tau,
        "max_wheel_torque_per_robot_nm": per_robot_tau,
        "torque_limit_nm": cfg.controller.torque_limit_nm,
        "sim_s": trace.meta.get("sim_s", t_end - t[0]),
        "wall_s": trace.meta.get("wall_s"),
        "speed_x": trace.meta.get("speed_x"),
        "ticks": n,
        "control_hz": trace.meta.get("control_hz", cfg.rates.control_hz),
        "physics_hz": trace.meta.get("physics_hz", cfg.rates.physics_hz),
        "network": trace.meta.get("network"),
        "k_s": trace.meta.get("k_s"),
        "notes": trace.meta.get("notes"),
    }
    report["claims"] = _claims(report)
    safe = _json_safe(report)
    assert isinstance(safe, dict)
    return safe


def _s_funnel_held(axes: Mapping[str, Mapping[str, float | None]]) -> bool | None:
    """S inside its funnel on every axis with a recorded S; None if no S was recorded."""
    margins = [a["min_S_funnel_margin"] for a in axes.values() if "min_S_funnel_margin" in a]
    if not margins:
        return None
    return all(m is not None and m > 0.0 for m in margins)


def _claims(r: Mapping[str, Any]) -> dict[str, bool | None]:
    """The paper's claims as booleans (thresholds: module constants, docs/simulator.md)."""
    edges = r["edges"].values()
    final_rel = max((e["final_error_m"] / e["desired_m"] for e in edges), default=math.inf)
    final_deg = max((a["final_error_deg"] for a in r["angles"].values()), default=math.inf)
    rot = r["max_edge_error_rotation_rel"]
    return {
        "eta_inside_funnel": r["funnel_held"],
        "s_inside_funnel": r["s_funnel_held"],
        "shape_converged": final_rel < CONVERGED_REL and final_deg < CONVERGED_DEG,
        "rigid_while_turning": (rot < RIGID_TURN_REL) if rot is not None and math.isfinite(rot) else None,
        "leader_in_front": r["leader_in_front"],
    }


def _json_safe(value: object) -> object:
    """Non-finite floats (a NaN from an unrecorded column, an infinite settling time) become None, so that the
    report is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def axis_k_s(cfg: FleetConfig, trace: Trace, i: int, a: str) -> float:
    """k_s of follower i's axis a as the controller used it (Remark 5 may have enlarged it)."""
    ks = trace.meta.get("k_s")
    if isinstance(ks, dict):
        val = ks.get(f"{i}{a}")
        if isinstance(val, (int, float)):
            return float(val)
    return cfg.controller.k_s


def format_table(report: Mapping[str, Any]) -> str:
    """A short human-readable summary of a report."""
    lines = [
        f"scenario {report['scenario']}  controller {report['controller']}  "
        f"sim {report['sim_s']:.1f} s  wall {report['wall_s'] or 0.0:.2f} s"
        + (f"  ({report['speed_x']:.0f}x real time)" if report.get("speed_x") else ""),
        f"funnel held: {report['funnel_held']}  (min margin {_fmt(report['min_funnel_margin'])}, "
        f"checked at {report['funnel_checked_at']})   leader in front: {report['leader_in_front']} "
        f"(margin {report['leader_front_margin_m']:.3f} m)   "
        f"max wheel torque {report['max_wheel_torque_nm']:.3f} N·m",
        "claims: " + "  ".join(f"{k} {v}" for k, v in (report.get("claims") or {}).items()),
        "",
        f"{'axis':>5} {'max|η| last 10 s (m)':>21} {'min margin':>11} {'settling (s)':>13}",
    ]
    for key, a in report["axes"].items():
        lines.append(
            f"{key:>5} {_fmt(a['max_abs_eta_last10s_m'], '.2e'):>21} {_fmt(a['min_funnel_margin']):>11} "
            f"{_fmt(a['settling_time_s'], '.2f'):>13}"
        )
    lines += ["", f"{'edge':>5} {'desired (m)':>12} {'final err (m)':>14} {'max err turning (m)':>20}"]
    for key, e in report["edges"].items():
        lines.append(
            f"{key:>5} {e['desired_m']:>12.4f} {e['final_error_m']:>14.2e} "
            f"{_fmt(e['max_error_rotation_m'], '.5f'):>20}"
        )
    return "\n".join(lines)


def _fmt(x: object, spec: str = ".3f") -> str:
    return "-" if not isinstance(x, (int, float)) else format(x, spec)
