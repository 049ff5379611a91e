"""Per-tick recording of one robot, in the simulator's trace format (hil_mock/report.py, docs/simulator.md).

JSON lines: the first line is ``{"meta": {...}}``, every further line one tick as a flat object; ``null``
means "not recorded". Columns, for robot k (the ``<k>.`` names are those of the simulator's trace, so its
report and plot tools read a recording as they read a simulated run):

    t_s                               the fleet's time (s since the start command's wall time; null before
                                      a start is scheduled, negative while waiting for it)
    unix_s                            wall time of the tick
    <k>.state                         state machine state (onboard.core.statemachine.State)
    <k>.x_m, <k>.y_m, <k>.yaw_rad, <k>.v_mps, <k>.omega_radps
                                      own estimated head-point state
    <k>.frame_yaw_rad                 formation frame θ_F
    <k>.tau_fl_nm ... <k>.tau_rr_nm   wheel torques sent this tick (zero outside RUNNING)
    ref.v_mps, ref.omega_radps        the leader's reference (leader only)
    <k>.eta_<a>_m, <k>.S_<a>, <k>.xi_<a>, <k>.delta_hat_<a>, <k>.u_<a>  (a ∈ {x, y}; followers only)
    <k>.rho_m                         the funnel ρ(t) (followers only)
    <k>.age_<j>_s                     age of in-neighbour j's state (sender wall time), per in-neighbour
    <k>.lateness_us, <k>.dt_s         the loop's wake-up lateness and measured dt of this tick

Writing happens on a background thread: the control tick only appends a tuple of floats to a batch, handed
over every ``BATCH`` rows (one thread wake-up per batch, not per tick); :meth:`close` flushes. :func:`merge`
joins the recordings of several robots into one fleet trace (rows aligned on the tick grid), which is what
the simulator's report and plots expect.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

from onboard.core.formation import AXES
from onboard.core.laws import FOLLOWER_RECORDED, RECORDED_COLUMNS
from onboard.core.model import WHEELS


def columns(robot_id: int, role: str, in_neighbours: Sequence[int]) -> list[str]:
    k = robot_id
    cols = ["t_s", "unix_s", f"{k}.state"]
    cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps", "frame_yaw_rad")]
    cols += [f"{k}.tau_{w}_nm" for w in WHEELS]
    if role == "leader":
        cols += ["ref.v_mps", "ref.omega_radps"]
    else:
        for q in FOLLOWER_RECORDED:  # the daemon writes StepOutput's eta, s, xi, delta_hat, u in this order
            cols += [f"{k}." + RECORDED_COLUMNS[q].format(a=a) for a in AXES]
        cols.append(f"{k}.rho_m")
    cols += [f"{k}.age_{j}_s" for j in in_neighbours]
    cols += [f"{k}.lateness_us", f"{k}.dt_s"]
    return cols


_STOP = object()
BATCH = 25


class Recorder:
    """Queue rows from the control tick; a thread writes them as JSON lines."""

    def __init__(self, path: str | Path, names: Sequence[str], meta: dict[str, Any]) -> None:
        self.path = Path(path)
        self.names = list(names)
        self.rows = 0
        self.errors = 0
        self._fh: IO[str] = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._fh.write(json.dumps({"meta": meta}) + "\n")
        self._fh.flush()
        self._q: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._batch: list[tuple[float | None, ...]] = []
        self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)
        self._thread.start()
        self._closed = False

    def record(self, values: Sequence[float | None]) -> None:
        """One row, values in the order of ``names`` (None or NaN: not recorded). Cheap: only queues."""
        if not self._closed:
            self._batch.append(tuple(values))
            self.rows += 1
            if len(self._batch) >= BATCH:
                self._q.put(self._batch)
                self._batch = []

    def _writer(self) -> None:
        names = self.names
        fh = self._fh
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            assert isinstance(item, list)
            lines = []
            for values in item:
                row = {
                    n: (None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                    for n, v in zip(names, values, strict=True)
                }
                lines.append(json.dumps(row) + "\n")
            try:
                fh.write("".join(lines))
                fh.flush()
            except (OSError, ValueError):
                self.errors += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._batch:
            self._q.put(self._batch)
            self._batch = []
        self._q.put(_STOP)
        self._thread.join(timeout=2.0)
        try:
            self._fh.close()
        except OSError:
            self.errors += 1


def read(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(meta, rows) of one recording."""
    meta: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            obj = json.loads(line)
            if isinstance(obj, dict) and set(obj) == {"meta"}:
                meta.update(obj["meta"])
            elif isinstance(obj, dict):
                rows.append(obj)
    return meta, rows


def merge(
    paths: Iterable[str | Path], period_s: float | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Join several robots' recordings into one fleet trace: rows with t_s >= 0, aligned on the tick grid
    (t_s rounded to the control period), robot columns side by side; only ticks every robot recorded.

    Returns (meta, rows) for the simulator's ``Trace`` (write them as JSON lines, or build a Trace with
    ``Trace.append``). ``meta`` has ``ids`` and ``control_hz`` as the simulator's does.
    """
    metas: list[dict[str, Any]] = []
    grids: list[dict[int, dict[str, Any]]] = []
    for p in paths:
        meta, rows = read(p)
        metas.append(meta)
        grids.append({})
        period = period_s or 1.0 / float(meta.get("control_hz", 100.0))
        for r in rows:
            t = r.get("t_s")
            if t is None or t < 0:
                continue
            grids[-1].setdefault(round(t / period), r)
    if not grids:
        return {}, []
    period = period_s or 1.0 / float(metas[0].get("control_hz", 100.0))
    common = sorted(set.intersection(*(set(g) for g in grids)))
    out: list[dict[str, Any]] = []
    for k in common:
        row: dict[str, Any] = {"t_s": k * period}
        for g in grids:
            for n, v in g[k].items():
                if n not in ("t_s", "unix_s"):
                    row[n] = v
        out.append(row)
    ids = sorted(m["robot_id"] for m in metas if "robot_id" in m)
    leader = next((m["robot_id"] for m in metas if m.get("role") == "leader"), None)
    merged_meta = {
        "scenario": metas[0].get("scenario"),
        "control_hz": 1.0 / period,
        "ids": ([leader] if leader is not None else []) + [i for i in ids if i != leader],
        "leader_id": leader,
        "source": "onboard recordings",
    }
    return merged_meta, out
