"""Recordings on the mock's side (docs/recording.md): the simulator's trace as MCAP, the plants' true states
of a fleet run as MCAP, any recording back as a :class:`~hil_mock.report.Trace` for the report and the
plots, and the CSV export. The reading itself is onboard.recording's (one reader for sim, HIL and robot
files); this module only maps its channels onto the trace's columns.

Channels of a simulator trace (``hil-mock sim --trace OUT.mcap``), the same names and schemas as a
daemon's: ``/robot<k>/truth`` (every robot's true head point, heading, speeds, applied torques),
``/robot<i>/tick`` (each follower's controller quantities, ρ and the funnel bounds, the true-η margins;
the leader's: its reference). Log times: the simulated time.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_mock.report import Trace, fleet_of, rho
from onboard.core.config import FleetConfig
from onboard.core.formation import AXES
from onboard.core.model import WHEELS
from onboard.recording import (
    McapSink,
    Recording,
    RecordingError,
    column_of,
    merge,
    parse_topic,
    read_mcap,
    recording_files,
    robot_rows,
    robots_in,
    topic,
)

__all__ = [
    "Loaded",
    "export_csv",
    "load",
    "read_trace",
    "trace_from_recording",
    "write_trace_mcap",
    "write_truth_mcap",
]

_TRUTH_COLS = ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps", *(f"tau_{w}_nm" for w in WHEELS))


def _ns(t_s: float) -> int:
    return max(0, round(t_s * 1e9))


def write_trace_mcap(trace: Trace, path: str | Path, cfg: FleetConfig | None = None) -> Path:
    """The simulator's trace (``SimResult.trace``) as MCAP; ``cfg``: for ρ and the funnel bounds (default:
    the fleet in the trace's metadata)."""
    if cfg is None:
        cfg = fleet_of(trace)
    meta = {**trace.meta, "source": trace.meta.get("source", "hil-mock sim")}
    ids = [int(i) for i in meta.get("ids", [r.id for r in cfg.robots])]
    leader = int(meta.get("leader_id", cfg.leader_id))
    k_s: dict[str, float] = dict(meta.get("k_s") or {})
    k_eta = cfg.funnel.k_eta
    sink = McapSink(path, meta)
    cols = trace.columns
    truth_ch = {k: sink.channel(topic(k, "truth"), "truth") for k in ids}
    tick_ch = {k: sink.channel(topic(k, "tick"), "tick") for k in ids}
    plan_truth = {k: [(f, cols[f"{k}.{f}"]) for f in _TRUTH_COLS if f"{k}.{f}" in cols] for k in ids}
    plan_tick: dict[int, list[tuple[str, Any]]] = {}
    for k in ids:
        head = f"{k}."
        if k == leader:
            plan_tick[k] = [("ref_" + n[4:], cols[n]) for n in ("ref.v_mps", "ref.omega_radps") if n in cols]
        else:
            fields = [n[len(head) :] for n in trace.names if n.startswith(head)]
            plan_tick[k] = [(f, cols[head + f]) for f in fields if f not in _TRUTH_COLS]
    t = cols["t_s"]
    for q in range(len(trace)):
        ts = t[q]
        ns = _ns(ts)
        r = rho(cfg, ts)
        for k in ids:
            obj: dict[str, Any] = {"t_s": ts}
            obj.update((f, c[q]) for f, c in plan_truth[k])
            sink.write_obj(truth_ch[k], ns, obj)
            obj = {"t_s": ts}
            obj.update((f, c[q]) for f, c in plan_tick[k])
            if k != leader:
                obj.update({"rho_m": r, "eta_max_m": r, "eta_min_m": -k_eta * r})
                for a in AXES:
                    ks = k_s.get(f"{k}{a}")
                    if ks is not None:
                        obj.update({f"k_s_{a}": ks, f"S_max_{a}": ks * r, f"S_min_{a}": -ks * k_eta * r})
            sink.write_obj(tick_ch[k], ns, obj)
    sink.close()
    return Path(path)


def write_truth_mcap(
    path: str | Path,
    cfg: FleetConfig,
    robot_id: int,
    rows: Sequence[Sequence[Any]],
    start_at_unix_s: float,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """One plant's true states of a fleet run (the mock's rows ``[wall_s, x, y, yaw, v, ω, [τ×4], armed]``,
    centroid x, y) as ``/robot<id>/truth`` (head point, as every channel), log time: the wall time."""
    from onboard.core.config import fleet_to_data

    h = cfg.vehicle.head_offset_m
    m = {
        **(meta or {}),
        "source": "hil-mock fleet (true states)",
        "robot_id": robot_id,
        "fleet": fleet_to_data(cfg),
        "start_at_unix_s": start_at_unix_s,
        "head_offset_m": h,
    }
    sink = McapSink(path, m)
    ch = sink.channel(topic(robot_id, "truth"), "truth")
    for r in rows:
        wall, x, y, yaw, v, om, tq, armed = r
        obj = {
            "t_s": wall - start_at_unix_s,
            "unix_s": wall,
            "x_m": x + h * math.cos(yaw),
            "y_m": y + h * math.sin(yaw),
            "yaw_rad": yaw,
            "v_mps": v,
            "omega_radps": om,
            "tau_fl_nm": tq[0],
            "tau_rl_nm": tq[1],
            "tau_fr_nm": tq[2],
            "tau_rr_nm": tq[3],
            "armed": int(bool(armed)),
        }
        sink.write_obj(ch, _ns(wall), obj)
    sink.close()
    return Path(path)


def _trace_of_rows(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> Trace:
    names: dict[str, None] = {"t_s": None}
    for r in rows:
        names.update(dict.fromkeys(r))
    trace = Trace(names, meta)
    for r in rows:
        trace.append({n: (v if isinstance(v, (int, float)) else None) for n, v in r.items()})
    return trace


def trace_from_recording(rec: Recording) -> Trace:
    """Every robot channel of a recording on one grid (its log times), in the trace's columns; the true
    state (``/truth``) where there is one, the robot's estimate otherwise."""
    grid: dict[int, dict[str, Any]] = {}
    for kind in ("tick", "health", "estimator", "truth"):
        for k in robots_in(rec, kind):
            for lt, obj in rec.messages[topic(k, kind)]:
                row = grid.setdefault(lt, {})
                for f, v in obj.items():
                    if f != "unix_s":
                        row[column_of(k, kind, f)] = v
    rows = [grid[k] for k in sorted(grid)]
    return _trace_of_rows(rows, rec.meta)


def read_trace(path: str | Path) -> Trace:
    """One robot's recording (MCAP, with its rotated files, or JSON lines) as a trace (the fleet runner's
    and recording_stats' reader)."""
    p = Path(path)
    if p.suffix == ".jsonl":
        return Trace.read_jsonl(p)
    rec = read_mcap(recording_files(p))
    rid = rec.meta.get("robot_id")
    ids = [int(rid)] if rid is not None else robots_in(rec)
    rows = [r for k in ids for r in robot_rows(rec, k)]
    return _trace_of_rows(rows, rec.meta)


@dataclass(frozen=True)
class Loaded:
    """A recording ready to plot: the trace, its fleet, and whether its states are the robots' estimates
    (files from real robots: no true state)."""

    trace: Trace
    cfg: FleetConfig
    estimated: bool
    source: str


def _fleet(meta: Mapping[str, Any], scenario: str | None) -> FleetConfig:
    return fleet_of(Trace(["t_s"], meta), scenario)


def load(path: str | Path, scenario: str | None = None) -> Loaded:
    """A sim trace (JSON lines or MCAP), a fleet recording folder (``hil-mock fleet --record DIR``: the
    daemons' recordings and the plants' true states), or robots' MCAP files (a folder or one file)."""
    p = Path(path)
    if p.suffix == ".jsonl":
        tr = Trace.read_jsonl(p)
        return Loaded(tr, fleet_of(tr, scenario), False, "trace")
    files = recording_files(p)
    if not files or not all(f.exists() for f in files):
        raise RecordingError(f"{p}: no MCAP file there")
    truth_files: list[Path] = []
    robot_files: list[Path] = []
    sim: list[Path] = []
    for f in files:
        rec = read_mcap(f)
        kinds = {pt[1] for pt in map(parse_topic, rec.messages) if pt is not None}
        if "truth" in kinds and "start_at_unix_s" in rec.meta:
            truth_files.append(f)
        elif "truth" in kinds:
            sim.append(f)
        elif "tick" in kinds and _is_first_part(f):
            robot_files.append(f)
    if sim:
        rec = read_mcap(sim)
        tr = trace_from_recording(rec)
        return Loaded(tr, _fleet(rec.meta, scenario), False, "simulator")
    if truth_files:
        return _load_fleet(truth_files, robot_files, scenario)
    if not robot_files:
        raise RecordingError(f"{p}: no robot channels (/robot<k>/tick or /truth) in its MCAP files")
    meta, rows = merge(robot_files)
    tr = _trace_of_rows(rows, meta)
    return Loaded(tr, _fleet(meta, scenario), True, "robot recordings")


def _is_first_part(f: Path) -> bool:
    """Not a rotation (``<stem>-0001.mcap``): :func:`read_mcap` of the first part reads the rest."""
    stem = f.stem
    return not (len(stem) > 5 and stem[-5] == "-" and stem[-4:].isdigit())


def _load_fleet(truth_files: list[Path], robot_files: list[Path], scenario: str | None) -> Loaded:
    from hil_mock.fleet.truth import truth_trace

    truths: dict[int, list[list[Any]]] = {}
    meta: dict[str, Any] = {}
    for f in truth_files:
        rec = read_mcap(f)
        meta = meta or rec.meta
        h = float(rec.meta.get("head_offset_m", 0.0))
        for k in robots_in(rec, "truth"):
            rows = truths.setdefault(k, [])
            for _, o in rec.messages[topic(k, "truth")]:
                yaw = o["yaw_rad"]
                tq = [o.get(f"tau_{w}_nm", 0.0) for w in ("fl", "rl", "fr", "rr")]
                cx, cy = o["x_m"] - h * math.cos(yaw), o["y_m"] - h * math.sin(yaw)
                rows.append([o["unix_s"], cx, cy, yaw, o["v_mps"], o["omega_radps"], tq, o.get("armed", 0)])
    cfg = _fleet(meta, scenario)
    start = float(meta["start_at_unix_s"])
    recordings: dict[int, Trace] = {}
    for f in robot_files:
        tr = read_trace(f)
        rid = tr.meta.get("robot_id")
        if rid is not None:
            recordings[int(rid)] = tr
    missing = [r.id for r in cfg.robots if not truths.get(r.id)]
    if missing:
        raise RecordingError(f"no true state of robot(s) {missing} in the folder")
    t_end = min(rows[-1][0] for rows in truths.values()) - start
    t_end = min(t_end, cfg.duration_s)
    tr = truth_trace(cfg, truths, start, t_end, recordings=recordings)
    tr.meta["fleet"] = meta.get("fleet")
    return Loaded(tr, cfg, False, "fleet recording")


# ------------------------------------------------------------------------------------------- CSV export


def _safe(name: str) -> str:
    return name.strip("/").replace("/", "_") or "root"


def export_csv(path: str | Path, out_dir: str | Path) -> list[Path]:
    """One CSV per channel of an MCAP file (with its rotations) or of a folder's MCAP files: first column
    ``time`` (s: the log time, Unix time for robots, simulated time for the simulator), then the fields in
    their schema's order; empty where a message lacks a field (PlotJuggler's CSV loader reads it)."""
    from onboard.recording import SCHEMAS

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = recording_files(path)
    if not files or not all(f.exists() for f in files):
        raise RecordingError(f"{path}: no MCAP file there")
    written: list[Path] = []
    for f in files:
        if not _is_first_part(f) and f.parent == files[0].parent and len(files) > 1:
            continue  # a rotation: read with its first part
        rec = read_mcap(recording_files(f))
        for name, msgs in rec.messages.items():
            if not msgs:
                continue
            kind = parse_topic(name)
            order: dict[str, None] = {}
            if kind is not None and kind[1] in SCHEMAS:
                order.update(dict.fromkeys(SCHEMAS[kind[1]].get("properties", {})))
            seen: dict[str, None] = {}
            for _, o in msgs:
                seen.update(dict.fromkeys(_flat(o)))
            fields = [n for n in order if n in seen] + [n for n in seen if n not in order]
            target = out / f"{_safe(name)}.csv"
            if target in written:  # the same channel in two files (two rotations are one file here)
                target = out / f"{f.stem}_{_safe(name)}.csv"
            with open(target, "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow(["time", *fields])
                for lt, o in msgs:
                    flat = _flat(o)
                    w.writerow([f"{lt / 1e9:.9f}", *(_cell(flat.get(n)) for n in fields)])
            written.append(target)
    return written


def _flat(obj: Mapping[str, Any], head: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obj.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{head}{k}."))
        else:
            out[f"{head}{k}"] = v
    return out


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, (int, float, str)):
        return str(v)
    return json.dumps(v)
