import json
import math
from pathlib import Path

from hil_mock.report import Trace
from onboard.recording import Recorder, columns, merge, read


def test_columns_match_the_simulator_trace_names() -> None:
    lead = columns(0, "leader", ())
    fol = columns(3, "follower", (1, 2))
    assert {"t_s", "0.x_m", "0.y_m", "0.yaw_rad", "0.tau_fl_nm", "ref.v_mps", "ref.omega_radps"} <= set(lead)
    assert {"3.eta_x_m", "3.eta_y_m", "3.S_x", "3.xi_y", "3.delta_hat_x", "3.u_y", "3.rho_m"} <= set(fol)
    assert {"3.age_1_s", "3.age_2_s", "3.lateness_us", "3.dt_s"} <= set(fol)
    assert len(fol) == len(set(fol))


def _write(path: Path, rid: int, role: str, ts: list[float | None]) -> None:
    names = columns(rid, role, () if role == "leader" else (0,))
    rec = Recorder(path, names, {"robot_id": rid, "role": role, "control_hz": 100.0, "scenario": "s"})
    for k, t in enumerate(ts):
        row: list[float | None] = [0.0] * len(names)
        row[0] = t
        row[names.index(f"{rid}.x_m")] = float(k) + rid
        row[names.index(f"{rid}.yaw_rad")] = math.nan  # not finite: written as null
        rec.record(row)
    rec.close()


def test_recorder_writes_json_lines_readable_by_the_trace_reader(tmp_path: Path) -> None:
    p = tmp_path / "r.jsonl"
    _write(p, 0, "leader", [None, -0.01, 0.0, 0.01, 0.02])
    lines = p.read_text().splitlines()
    assert json.loads(lines[0]) == {
        "meta": {"robot_id": 0, "role": "leader", "control_hz": 100.0, "scenario": "s"}
    }
    assert len(lines) == 6
    assert json.loads(lines[1])["t_s"] is None and json.loads(lines[1])["0.yaw_rad"] is None
    meta, rows = read(p)
    assert meta["robot_id"] == 0 and len(rows) == 5
    tr = Trace.read_jsonl(p)
    assert len(tr) == 5 and tr["0.x_m"][4] == 4.0 and math.isnan(tr["0.yaw_rad"][0])


def test_merge_aligns_robots_on_the_tick_grid(tmp_path: Path) -> None:
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    _write(a, 0, "leader", [-0.01, 0.0, 0.01, 0.02, 0.03])
    _write(b, 1, "follower", [0.0001, 0.0102, 0.0199, 0.0301])  # jittered, starts with the others
    meta, rows = merge([a, b])
    assert meta["ids"] == [0, 1] and meta["leader_id"] == 0 and meta["control_hz"] == 100.0
    assert [round(r["t_s"], 6) for r in rows] == [0.0, 0.01, 0.02, 0.03]
    assert rows[1]["0.x_m"] == 2.0 and rows[1]["1.x_m"] == 2.0
