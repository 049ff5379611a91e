"""The daemon's recorder: CPU per tick and bytes per minute, MCAP against the JSON-lines recorder, measured in
the same run (prints numbers; not a test).

    .venv/bin/python bench/bench_recording.py [--seconds S] [--from ROBOT.mcap]

Rows: a follower's (robot 2 of paper-experiment, two in-neighbours) at 100 Hz, their values taken from a
simulated run of S seconds (default 60: sizes per minute), or from a daemon's recording (``--from``: e.g. a
``hil-mock fleet --record DIR`` file). Each recorder writes the same rows into a temporary file:

- CPU per row: the process's CPU time (every thread: the tick's append and the writer thread's encoding,
  compression and writing) over the rows, divided by their number; the least of 5 runs of each, the two
  recorders alternating;
- the reference tick: one follower control step (FollowerController.step), timed in the same run;
- bytes per minute of run: the file's size scaled to 60 s at the rows' rate.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from onboard.core.formation import Formation, initial_states
from onboard.core.robot import FollowerController
from onboard.fleetfile import load_scenario
from onboard.recording import JsonlRecorder, McapRecorder, columns, read

RID = 2
NBS = (0, 1)
HZ = 100.0


def rows_from_sim(seconds: float) -> tuple[list[str], list[list[float | None]]]:
    from hil_mock.sim import SimOptions, run_sim

    cfg = load_scenario("paper-experiment")
    tr = run_sim(cfg, SimOptions(duration_s=seconds)).trace
    names = columns(RID, "follower", NBS)
    rows: list[list[float | None]] = []
    t0 = 1.7e9
    for q in range(len(tr)):
        row: list[float | None] = [None] * len(names)
        for i, n in enumerate(names):
            if n in tr:
                row[i] = tr[n][q]
        t = tr["t_s"][q]
        row[0], row[1] = t, t0 + t
        row[names.index(f"{RID}.state")] = 4.0
        row[names.index(f"{RID}.frame_yaw_rad")] = tr["0.yaw_rad"][q]
        row[names.index(f"{RID}.rho_m")] = (0.7 - 0.07) * math.exp(-0.06 * t) + 0.07
        row[names.index(f"{RID}.k_s_x")] = row[names.index(f"{RID}.k_s_y")] = 0.8
        for j in NBS:
            row[names.index(f"{RID}.age_{j}_s")] = 0.002 + 0.0001 * (q % 7)
        row[names.index(f"{RID}.lateness_us")] = 80.0 + (q * 37) % 50
        row[names.index(f"{RID}.dt_s")] = 0.01 + 1e-6 * ((q * 13) % 20 - 10)
        for n, v in (("overruns", 0), ("skipped", 0), ("states_received", 2 * q), ("states_dropped", 0)):
            row[names.index(f"{RID}.{n}")] = v
        if q % 10 == 0:
            for n, v in (("states_rejected", 0), ("frames_in", 2 * q), ("crc_errors", 0), ("resyncs", 0)):
                row[names.index(f"{RID}.{n}")] = v
            row[names.index(f"{RID}.reconnects")] = row[names.index(f"{RID}.tx_dropped")] = 0
        for n, x in (("mcu_t_s", t + 2.0), ("gyro_bias_radps", 1e-4), ("slip", 0.0), ("frames", 2.0 * q)):
            row[names.index(f"{RID}.est_{n}")] = x
        for n in ("rejected", "gaps", "frames_lost"):
            row[names.index(f"{RID}.est_{n}")] = 0
        rows.append(row)
    return names, rows


def rows_from_recording(path: Path) -> tuple[list[str], list[list[float | None]]]:
    meta, flat = read(path)
    rid = int(meta["robot_id"])
    names = columns(rid, str(meta.get("role", "follower")), tuple(meta.get("in_neighbours", ())))
    return names, [[r.get(n) for n in names] for r in flat]


def cpu_per_row(kind: str, names: Sequence[str], rows: Sequence[Sequence[float | None]]) -> tuple[float, int]:
    """(CPU µs per row of one run, file bytes)."""
    meta = {"robot_id": RID, "role": "follower", "k_eta": 1.2, "control_hz": HZ}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / ("r.mcap" if kind == "mcap" else "r.jsonl")
        c0 = time.process_time()
        rec = McapRecorder(path, names, meta) if kind == "mcap" else JsonlRecorder(path, names, meta)
        for r in rows:
            rec.record(r)
        rec.close()
        cpu = time.process_time() - c0
        size = sum(os.path.getsize(p) for p in Path(d).iterdir())
    return cpu / len(rows) * 1e6, size


def best_of(
    runs: int, names: Sequence[str], rows: Sequence[Sequence[float | None]]
) -> dict[str, tuple[float, int]]:
    """Each recorder ``runs`` times, alternating (a shared machine's load hits both alike): the least CPU."""
    out: dict[str, tuple[float, int]] = {}
    for _ in range(runs):
        for kind in ("jsonl", "mcap"):
            cpu, size = cpu_per_row(kind, names, rows)
            out[kind] = (min(cpu, out.get(kind, (math.inf, 0))[0]), size)
    return out


def control_step_us(n: int = 3000) -> float:
    cfg = load_scenario("paper-experiment")
    formation = Formation.from_config(cfg)
    states = initial_states(cfg, formation)
    ctl = FollowerController(cfg, formation, RID)
    nbs = {j: states[j] for j in formation.in_neighbours(RID)}
    ctl.start(0.0, states[RID], nbs)
    ages = dict.fromkeys(nbs, 0.002)
    c0 = time.process_time()
    for k in range(n):
        ctl.step(0.01 * k, 0.01, states[RID], nbs, ages)
    return (time.process_time() - c0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds of rows (default 60)")
    ap.add_argument("--from", dest="source", type=Path, help="take the rows from this daemon recording")
    a = ap.parse_args()
    names, rows = rows_from_recording(a.source) if a.source else rows_from_sim(a.seconds)
    span_s = len(rows) / HZ
    print(f"rows: {len(rows)} ({span_s:.1f} s at {HZ:g} Hz), {len(names)} columns")
    step = control_step_us()
    print(f"reference: one follower control step {step:.1f} µs CPU")
    best = best_of(5, names, rows)
    (base_cpu, base_size), (mcap_cpu, mcap_size) = best["jsonl"], best["mcap"]
    for kind, cpu, size in (("jsonl", base_cpu, base_size), ("mcap", mcap_cpu, mcap_size)):
        per_min = size / span_s * 60.0
        print(
            f"{kind:6s} CPU {cpu:6.1f} µs/row ({cpu / step:5.2f} x the control step)  "
            f"{size / 1e6:7.3f} MB, {per_min / 1e6:7.3f} MB per minute"
        )
    print(f"mcap / jsonl: CPU {mcap_cpu / base_cpu:.2f}, size {mcap_size / base_size:.3f}")


if __name__ == "__main__":
    main()
