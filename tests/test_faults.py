"""hil_mock/faults.py: the row of a case from a fleet report and its true-state trace; the quick subset as a
real fleet run (marked hil)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hil_verdict import verdict_unless_the_host_failed

from hil_mock.faults import CASES, FAULT_AT_S, QUICK, FaultCase, format_faults, summarise
from hil_mock.report import Trace
from onboard.fleetfile import load_scenario

CFG = load_scenario("paper-experiment")
T0 = 1000.0


def _trace(stop_at_s: float | None) -> Trace:
    """Four robots; from stop_at_s on every wheel torque is zero and the speed decays to 0 in 0.4 s."""
    cols = ["t_s"]
    for k in range(4):
        cols += [f"{k}.v_mps"] + [f"{k}.tau_{w}_nm" for w in ("fl", "rl", "fr", "rr")]
        cols += [f"{k}.eta_x_m", f"{k}.eta_y_m"] if k else []
    tr = Trace(cols)
    for n in range(2401):
        t = n / 100
        stopped = stop_at_s is not None and t >= stop_at_s
        v = max(0.0, 0.1 - 0.25 * (t - stop_at_s)) if stop_at_s is not None and stopped else 0.1
        row: dict[str, float | None] = {"t_s": t}
        for k in range(4):
            row[f"{k}.v_mps"] = v
            for w in ("fl", "rl", "fr", "rr"):
                row[f"{k}.tau_{w}_nm"] = 0.0 if stopped else 0.05
            if k:
                row[f"{k}.eta_x_m"] = 0.01 * k
                row[f"{k}.eta_y_m"] = -0.002
        tr.append(row)
    return tr


def _robot(transitions: list[tuple[float, str, str, str]]) -> dict[str, Any]:
    return {
        "transitions": [
            {"life": 0, "at_unix_s": T0 + t, "src": s, "dst": d, "cause": c} for t, s, d, c in transitions
        ]
    }


def _report(robots: dict[str, Any], events: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "start_at_unix_s": T0,
        "sim_s": 24.0,
        "robots": robots,
        "events": [{"event": "start", "at_unix_s": T0, "sent_unix_s": T0 - 2}, *events],
        "edges": {"0-1": {"final_error_m": 0.012}, "0-2": {"final_error_m": 0.02}},
        "funnel_held": True,
        "processes": {"daemon-2": {"exit_code": -9}, "daemon-2.1": {"exit_code": 0}},
    }


def test_a_stop_and_its_recovery_are_timed_from_the_fault_and_the_new_start() -> None:
    f = FAULT_AT_S
    run, again = (0.0, "READY", "RUNNING", "start"), (f + 6.0, "STOPPED", "READY", "restart")
    robots = {
        "0": _robot([run, (f + 0.2, "RUNNING", "STOPPING", "out-neighbour 2 lost"), again,
                     (f + 8.01, "READY", "RUNNING", "start")]),
        "1": _robot([run, (f + 0.25, "RUNNING", "STOPPING", "fleet halt: robot 0"), again,
                     (f + 8.02, "READY", "RUNNING", "start")]),
        "2": _robot([run, (f + 8.05, "READY", "RUNNING", "start")]),  # its first life was killed
        "3": _robot([run, (f + 0.3, "RUNNING", "STOPPING", "in-neighbour 2 lost"), again,
                     (f + 8.03, "READY", "RUNNING", "start")]),
    }  # fmt: skip
    events = [
        {"event": "kill", "robot": 2, "t_s": f, "unix_s": T0 + f},
        {
            "event": "exit",
            "robot": 2,
            "t_s": f + 0.1,
            "unix_s": T0 + f + 0.1,
            "how": "was killed by SIGKILL (-9)",
        },
        {"event": "start", "robot": None, "t_s": f + 6.0, "unix_s": T0 + f + 6.0, "at_unix_s": T0 + f + 8.0},
    ]
    case = FaultCase("kill-restart", "daemon killed", {}, recover_at_s=f + 6.0)
    row = summarise(case, CFG, _report(robots, events), _trace(f + 0.1), exit_code=0)
    assert row.detect_s == pytest.approx(0.1)  # the daemon's death is the first stop
    assert set(row.stopped) == {"0", "1", "2", "3"} and row.stopped["2"].startswith("daemon was killed")
    assert row.zero_torque_s == pytest.approx(0.1, abs=0.011)
    assert row.standstill_s == pytest.approx(0.48, abs=0.011)  # 0.1 m/s at 0.25 m/s², down to 5 mm/s
    assert row.recovered == ["0", "1", "2", "3"] and row.recovery_s == pytest.approx(0.05)
    assert row.fleet_recovered
    assert row.max_abs_eta_tail_m == pytest.approx(0.03) and row.max_edge_error_m == pytest.approx(0.02)
    assert row.processes == {"daemon-2": "-9"}
    table = format_faults([row])
    assert "| kill-restart: daemon killed | 0.10 |" in table and "all RUNNING at new t = 0 + 0.05 s" in table


def test_a_fault_the_fleet_runs_through_has_no_stop_and_keeps_its_accuracy() -> None:
    robots = {str(k): _robot([(0.0, "READY", "RUNNING", "start")]) for k in range(4)}
    row = summarise(CASES[0], CFG, _report(robots, []), _trace(None))
    assert row.stopped == {} and row.detect_s is None and row.zero_torque_s is None and row.recovery_s is None
    assert row.max_abs_eta_tail_m == pytest.approx(0.03)
    assert row.funnel_held and "ran through, funnel held" in format_faults([row])


def test_a_fleet_that_did_not_recover_reports_no_accuracy() -> None:
    f = FAULT_AT_S
    robots = {
        str(k): _robot([(0.0, "READY", "RUNNING", "start"), (f + 0.2, "RUNNING", "STOPPING", "link lost: x")])
        for k in range(4)
    }
    row = summarise(CASES[0], CFG, _report(robots, []), _trace(f + 0.2))
    assert len(row.stopped) == 4 and row.recovered == [] and not row.fleet_recovered
    assert row.max_abs_eta_tail_m is None and row.max_edge_error_m is None
    assert "| none |" in format_faults([row])


def test_the_runs_own_end_is_not_a_stop_and_a_stepped_clock_is_undone() -> None:
    f = FAULT_AT_S
    robots = {
        str(k): _robot(
            [(0.0, "READY", "RUNNING", "start"), (23.8, "RUNNING", "STOPPING", "scenario duration")]
        )
        for k in range(4)
    }
    assert summarise(CASES[0], CFG, _report(robots, []), _trace(None)).stopped == {}
    # robot 2's clock went 5 s ahead at the fault: its journal says f + 5.02, truly f + 0.02
    robots["2"] = _robot(
        [(0.0, "READY", "RUNNING", "start"), (f + 5.02, "RUNNING", "STOPPING", "in-nb stale")]
    )
    robots["1"] = _robot(
        [(0.0, "READY", "RUNNING", "start"), (f + 0.05, "RUNNING", "STOPPING", "fleet halt")]
    )
    case = FaultCase("clock", "clock +5 s", {"clock_step": ((2, f, 5.0),)})
    row = summarise(case, CFG, _report(robots, []), _trace(f + 0.05))
    assert set(row.stopped) == {"1", "2"} and row.detect_s == pytest.approx(0.02)


def test_unknown_cases_and_short_runs_are_usage_errors() -> None:
    for args in (["--only", "nope"], ["--duration", "5"]):
        r = subprocess.run(
            [sys.executable, "-m", "hil_mock.cli", "faults", *args],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2 and "Traceback" not in r.stderr and "hil-mock faults:" in r.stderr


@pytest.mark.hil
def test_the_quick_fault_matrix_stops_safely_and_recovers(tmp_path: Path) -> None:
    out = tmp_path / "rows.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil_mock.cli",
            "faults",
            "--quick",
            "--out",
            str(tmp_path),
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row["name"]: row for row in json.loads(out.read_text())}
    assert set(rows) == set(QUICK) and "outage-short" in rows
    short = rows.pop("outage-short")  # shorter than the neighbours' timeout allows: the fleet runs through
    for name, row in rows.items():
        # each cell judged with its own fleet's report: a fleet the host stopped before the fault (e.g. a
        # board's watchdog while the stall probes were held off) is no verdict on the code (hil_verdict.py)
        with verdict_unless_the_host_failed(json.loads((tmp_path / name / "fleet.json").read_text())):
            # every robot stopped (the fleet-wide stop policy), fast, and its wheels were unpowered at once
            assert set(row["stopped"]) == {"0", "1", "2", "3"}, (name, row)
            assert row["detect_s"] is not None and row["detect_s"] < 1.0, (name, row)
            assert row["zero_torque_s"] is not None and row["zero_torque_s"] < 1.0, (name, row)
            assert row["standstill_s"] is not None and row["standstill_s"] < 3.0, (name, row)
            # the operator's new start ran the whole fleet again, on time, and it formed again
            assert row["recovered"] == ["0", "1", "2", "3"] and row["recovery_s"] < 0.5, (name, row)
            # forming again (the faults' plant has friction: it settles slower than the frictionless run)
            assert row["max_abs_eta_tail_m"] < 0.3 and row["max_edge_error_m"] < 0.3, (name, row)
    assert rows["kill-restart"]["processes"] == {"daemon-2": "-9"}
    assert rows["router-restart"]["processes"] == {}
    # the one cell that must run through: its own report says whether the host let it
    with verdict_unless_the_host_failed(json.loads((tmp_path / "outage-short" / "fleet.json").read_text())):
        assert short["stopped"] == {} and short["funnel_held"], short
