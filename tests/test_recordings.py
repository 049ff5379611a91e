"""hil_mock/recordings.py: the simulator's trace as MCAP, a fleet recording folder, robots' files, the CSV
export, and `hil-mock plot` / `hil-mock export` on all of them."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hil_verdict import verdict_unless_the_host_failed

from hil_mock.cli import main
from hil_mock.recordings import export_csv, load
from onboard.recording import McapRecorder, columns, read_mcap

FIGURES = {"trajectories.png", "distances_angles.png", "funnels.png", "torques.png"}


def _sim(out: Path) -> Path:
    rc = main(["sim", "--fleet", "paper-experiment", "--duration", "3", "--trace", str(out), "--quiet"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sim(tmp_path_factory.mktemp("sim") / "sim.mcap")


def test_sim_trace_mcap_has_the_daemons_channels_and_schemas(sim_mcap: Path) -> None:
    rec = read_mcap(sim_mcap)
    assert not rec.truncated
    ids = [0, 1, 2, 3]
    assert set(rec.schemas) == {f"/robot{k}/{c}" for k in ids for c in ("tick", "truth")}
    assert {rec.schemas[f"/robot{k}/truth"] for k in ids} == {"formation.Truth"}
    assert {rec.schemas[f"/robot{k}/tick"] for k in ids} == {"formation.Tick"}
    n = {len(m) for m in rec.messages.values()}
    assert n == {301}  # 3 s at 100 Hz and the final state: one message per tick on every channel
    t10 = rec.messages["/robot1/tick"][10][1]
    assert math.isclose(t10["t_s"], 0.1)
    rho = t10["rho_m"]
    assert rho < 0.7 and math.isclose(t10["eta_max_m"], rho) and t10["eta_min_m"] < 0 < t10["S_max_x"]
    assert "ref_v_mps" in rec.messages["/robot0/tick"][10][1]
    assert rec.meta["ids"] == ids and "fleet" in rec.meta


def test_sim_trace_mcap_plots_like_its_json_lines(sim_mcap: Path, tmp_path: Path) -> None:
    loaded = load(sim_mcap)
    assert not loaded.estimated and len(loaded.trace) == 301
    jsonl = load(_sim(tmp_path / "sim.jsonl")).trace  # the same (deterministic) run as JSON lines
    for name in ("1.x_m", "3.yaw_rad", "2.S_x", "2.eta_y_m", "0.tau_fl_nm", "ref.omega_radps", "1.margin_x"):
        assert list(loaded.trace[name]) == list(jsonl[name]), name
    rc = main(["plot", str(sim_mcap), "--out", str(tmp_path / "plots")])
    assert rc == 0
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= FIGURES


def test_export_writes_one_plotjuggler_csv_per_channel(sim_mcap: Path, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    rc = main(["export", str(sim_mcap), "--csv", str(out)])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"robot{k}_{c}.csv" for k in range(4) for c in ("tick", "truth"))
    with open(out / "robot2_tick.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert head[0] == "time" and "rho_m" in head and "eta_x_m" in head
    assert len(rows) == 1 + 301
    times = [float(r[0]) for r in rows[1:]]
    assert times == sorted(times) and times[1] == pytest.approx(0.01)
    assert float(rows[11][head.index("t_s")]) == pytest.approx(0.1)


def test_export_and_plot_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_text("not mcap\n")
    for args in (
        ["export", str(bad), "--csv", str(tmp_path / "o")],
        ["plot", str(bad), "--out", str(tmp_path)],
    ):
        out = subprocess.run(
            [sys.executable, "-m", "hil_mock.cli", *args], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "not an MCAP file" in out.stderr


def _robot_file(path: Path, rid: int, role: str, nbs: tuple[int, ...], n: int) -> None:
    names = columns(rid, role, nbs)
    meta = {"robot_id": rid, "role": role, "control_hz": 100.0, "scenario": "paper-experiment", "k_eta": 1.2}
    rec = McapRecorder(path, names, meta)
    for k in range(n):
        row: list[float | None] = [None] * len(names)
        row[0], row[1] = 0.01 * k, 1.7e9 + 0.01 * k
        for c, v in (("x_m", -float(rid)), ("y_m", 0.1 * rid), ("yaw_rad", 0.0), ("v_mps", 0.1)):
            row[names.index(f"{rid}.{c}")] = v
        if role != "leader":
            row[names.index(f"{rid}.eta_x_m")] = 0.1
            row[names.index(f"{rid}.rho_m")] = 0.5
        rec.record(row)
    rec.close()


def test_robots_files_without_truth_plot_their_estimates(tmp_path: Path) -> None:
    d = tmp_path / "robots"
    d.mkdir()
    nbs = {0: (), 1: (0,), 2: (0, 1), 3: (1, 2)}
    for rid, ins in nbs.items():
        _robot_file(d / f"robot{rid}.mcap", rid, "leader" if rid == 0 else "follower", ins, 120)
    loaded = load(d)
    assert loaded.estimated and len(loaded.trace) == 120
    assert loaded.trace["3.x_m"][5] == -3.0 and loaded.trace["2.eta_x_m"][5] == 0.1
    rc = main(["plot", str(d), "--out", str(tmp_path / "plots")])
    assert rc == 0
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= FIGURES
    csvs = export_csv(d, tmp_path / "csv")
    assert {p.name for p in csvs} >= {"robot3_tick.csv", "robot3_health.csv", "robot3_estimator.csv"}


@pytest.mark.hil
def test_a_fleet_recording_folder_plots_and_exports(tmp_path: Path) -> None:
    """A real `hil-mock fleet --record DIR` (4 daemons, mocks, router): MCAP per daemon and per plant."""
    rec = tmp_path / "rec"
    out = subprocess.run(
        [sys.executable, "-m", "hil_mock.cli", "fleet", "--fleet", "paper-experiment", "--duration", "4",
         "--record", str(rec), "--quiet", "--json", str(tmp_path / "fleet.json")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    names = {p.name for p in rec.iterdir()}
    mcaps = {f"robot{k}.mcap" for k in range(4)} | {f"truth{k}.mcap" for k in range(4)}
    assert names == mcaps | {f"truth{k}.jsonl" for k in range(4)}  # and the mocks' own truth traces
    r2 = read_mcap(rec / "robot2.mcap")
    assert not r2.truncated  # closed properly by the daemon's SIGTERM path
    assert set(r2.schemas) == {"/robot2/tick", "/robot2/health", "/robot2/estimator"}
    ticks = r2.messages["/robot2/tick"]
    n_slow = (len(ticks) + 9) // 10  # every 10th tick
    assert len(r2.messages["/robot2/health"]) == len(r2.messages["/robot2/estimator"]) == n_slow
    running = [o for _, o in ticks if o.get("t_s") is not None and o["t_s"] >= 0 and "rho_m" in o]
    with verdict_unless_the_host_failed(json.loads((tmp_path / "fleet.json").read_text())):
        assert len(running) > 300, len(running)  # the fleet ran its 4 s (a host that stops it: no verdict)
    assert all(o["eta_min_m"] < 0 < o["eta_max_m"] for o in running)
    truth = read_mcap(rec / "truth2.mcap")
    assert truth.schemas == {"/robot2/truth": "formation.Truth"} and truth.messages["/robot2/truth"]
    loaded = load(rec)
    assert not loaded.estimated and len(loaded.trace) > 100 and "2.S_x" in loaded.trace
    rc = main(["plot", str(rec), "--out", str(tmp_path / "plots")])
    assert rc == 0
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= FIGURES
    csvs = {p.name for p in export_csv(rec, tmp_path / "csv")}
    assert {"robot2_tick.csv", "robot2_health.csv", "robot2_truth.csv"} <= csvs
