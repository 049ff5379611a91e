"""The report's definitions on hand-made traces: funnel margin, settling, edges, turning, leader in front."""

from __future__ import annotations

import math

import pytest

from hil_mock.report import (
    Trace,
    build_report,
    desired_angles,
    desired_distances,
    fleet_of,
    format_table,
    funnel_margin,
    polygon_order,
    rho,
    settling_time,
)
from onboard.fleetfile import load_scenario

CFG = load_scenario("paper-experiment")
SLOTS = CFG.shape.slots


def formed_trace(
    n: int = 101,
    dt: float = 1.0,
    eta: float = 0.0,
    omega_ref: float = 0.0,
    shift: dict[int, tuple[float, float]] | None = None,
) -> Trace:
    """The exact rhombus moving along +x (leader heading 0), optionally with one robot displaced."""
    shift = shift or {}
    tr = Trace(["t_s", "ref.v_mps", "ref.omega_radps"])
    for k in range(n):
        row: dict[str, float] = {"t_s": k * dt, "ref.v_mps": 0.1, "ref.omega_radps": omega_ref}
        for rid, (sx, sy) in SLOTS.items():
            dx, dy = shift.get(rid, (0.0, 0.0))
            row[f"{rid}.x_m"] = 0.1 * k * dt + sx + dx
            row[f"{rid}.y_m"] = sy + dy
            row[f"{rid}.yaw_rad"] = 0.0
            row[f"{rid}.tau_fl_nm"] = 0.1 if rid == 2 else 0.0
            if rid != CFG.leader_id:
                row[f"{rid}.eta_x_m"] = eta
                row[f"{rid}.eta_y_m"] = -eta
        tr.append(row)
    return tr


def test_funnel_margin_definition() -> None:
    assert funnel_margin(0.0, 0.5, 1.2) == 1.0
    assert funnel_margin(0.5, 0.5, 1.2) == 0.0
    assert funnel_margin(-0.6, 0.5, 1.2) == pytest.approx(0.0)
    assert funnel_margin(0.25, 0.5, 1.2) == pytest.approx(0.5)
    assert funnel_margin(-0.3, 0.5, 1.2) == pytest.approx(0.5)
    assert funnel_margin(0.6, 0.5, 1.2) < 0.0
    assert rho(CFG, 0.0) == pytest.approx(0.7) and rho(CFG, 1e6) == pytest.approx(0.07)


def test_settling_time_definition() -> None:
    from array import array

    t = array("d", [0, 1, 2, 3, 4, 5])
    assert settling_time(t, array("d", [0.5, 0.2, 0.05, 0.2, 0.01, 0.0]), 0.1) == 4.0
    assert settling_time(t, array("d", [0.0] * 6), 0.1) == 0.0
    assert settling_time(t, array("d", [0.0, 0, 0, 0, 0, 0.5]), 0.1) == math.inf


def test_desired_geometry_of_the_rhombus() -> None:
    want = desired_distances(CFG)
    assert list(want)[:4] == ["0-1", "0-2", "1-3", "2-3"]  # graph edges first
    assert set(want) == {"0-1", "0-2", "1-3", "2-3", "0-3", "1-2"}
    for key in ("0-1", "0-2", "1-3", "2-3", "1-2"):
        assert want[key] == pytest.approx(0.9)
    assert want["0-3"] == pytest.approx(0.9 * math.sqrt(3))
    angles = {k: math.degrees(v) for k, v in desired_angles(CFG).items()}
    assert angles[0] == pytest.approx(60) and angles[3] == pytest.approx(60)
    assert angles[1] == pytest.approx(120) and angles[2] == pytest.approx(120)
    order = polygon_order(CFG)
    assert {frozenset((order[k], order[(k + 1) % 4])) for k in range(4)} == {
        frozenset(e) for e in CFG.shape.edges
    }


def test_report_of_a_perfect_formation() -> None:
    r = build_report(CFG, formed_trace(omega_ref=0.05))
    assert r["funnel_held"] and r["leader_in_front"]
    assert r["min_funnel_margin"] == 1.0
    assert r["funnel_checked_at"] == "ticks"
    for e in r["edges"].values():
        assert e["final_error_m"] == pytest.approx(0.0, abs=1e-12)
        assert e["max_error_rotation_m"] == pytest.approx(0.0, abs=1e-12)
    assert r["axes"]["1x"]["settling_time_s"] == 0.0
    assert r["formed_s"] == 0.0 and r["turning_samples"] == 101
    assert r["max_wheel_torque_nm"] == pytest.approx(0.1)
    assert r["max_wheel_torque_per_robot_nm"]["2"] == pytest.approx(0.1)
    assert "funnel held: True" in format_table(r)
    assert r["claims"]["shape_converged"] and r["claims"]["rigid_while_turning"]


def test_without_s_columns_the_s_claim_is_unknown() -> None:
    r = build_report(CFG, formed_trace())
    assert r["s_funnel_held"] is None and r["claims"]["s_inside_funnel"] is None
    tr = formed_trace()
    tr.append({**tr.row(len(tr) - 1), "t_s": 101.0, "1.S_x": 0.0})
    assert build_report(CFG, tr)["s_funnel_held"] is True


def test_no_turning_means_no_rotation_error() -> None:
    r = build_report(CFG, formed_trace(omega_ref=0.0))
    assert r["turning_samples"] == 0
    assert all(e["max_error_rotation_m"] is None for e in r["edges"].values())


def test_turning_counts_from_when_the_shape_first_formed() -> None:
    tr = formed_trace(n=10, omega_ref=0.05)
    late = Trace(tr.names)
    for k in range(10):
        row = tr.row(k)
        if k < 4:  # not formed yet: η outside the band (1% of 0.9 m)
            row["2.eta_x_m"] = 0.05
        if k == 7:  # formed, then deformed while turning: this must count
            row["3.x_m"] -= 0.1
            row["2.eta_x_m"] = 0.05
        late.append(row)
    r = build_report(CFG, late)
    assert r["formed_s"] == 4.0 and r["settled_s"] == 8.0
    assert r["turning_samples"] == 6 and r["turning_first_last_s"] == [4.0, 9.0]
    assert r["edges"]["0-3"]["max_error_rotation_m"] == pytest.approx(0.1)


def test_edge_errors_and_a_funnel_breach() -> None:
    # robot 3 displaced 0.1 m backwards: edges 1-3, 2-3 and the diagonal 0-3 are off
    r = build_report(CFG, formed_trace(eta=0.8, omega_ref=0.05, shift={3: (-0.1, 0.0)}))
    assert r["funnel_held"] is False  # η = 0.8 > ρ(0) = 0.7
    assert r["axes"]["1x"]["min_funnel_margin"] < 0
    assert r["edges"]["0-3"]["final_error_m"] == pytest.approx(0.1)
    assert r["edges"]["0-1"]["final_error_m"] == pytest.approx(0.0, abs=1e-12)
    assert r["edges"]["1-3"]["final_error_m"] > 0.05
    assert r["claims"]["shape_converged"] is False and r["claims"]["eta_inside_funnel"] is False


def test_physics_margins_override_tick_margins() -> None:
    tr = formed_trace()
    tr.append({**tr.row(len(tr) - 1), "t_s": 101.0, "1.margin_x": -0.01})
    r = build_report(CFG, tr)
    assert r["funnel_checked_at"] == "physics steps"
    assert r["funnel_held"] is False and r["axes"]["1x"]["min_funnel_margin"] == pytest.approx(-0.01)


def test_leader_not_in_front_is_detected() -> None:
    # follower 1 ahead of the leader (in the leader's frame x > 0) for one sample
    tr = formed_trace(n=5)
    row = tr.row(2)
    row["1.x_m"] = row["0.x_m"] + 0.05
    tr2 = Trace(tr.names)
    for k in range(5):
        tr2.append(row if k == 2 else tr.row(k))
    r = build_report(CFG, tr2)
    assert r["leader_in_front"] is False
    assert r["leader_front_margin_m"] == pytest.approx(-0.05)


def test_trace_append_adds_columns_and_fills_nan(tmp_path) -> None:  # type: ignore[no-untyped-def]
    tr = Trace(["t_s", "a"], {"scenario": "paper-experiment"})
    tr.append({"t_s": 0.0, "a": 1.0})
    tr.append({"t_s": 1.0, "b": 2.0})
    assert math.isnan(tr["b"][0]) and tr["b"][1] == 2.0 and math.isnan(tr["a"][1])
    path = tmp_path / "t.jsonl"
    tr.write_jsonl(path)
    lines = path.read_text().splitlines()
    assert lines[0] == '{"meta": {"scenario": "paper-experiment"}}'
    back = Trace.read_jsonl(path)
    assert back.names == ["t_s", "a", "b"] and math.isnan(back["a"][1])
    assert fleet_of(back).name == "paper-experiment"
    (tmp_path / "bad.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:1"):
        Trace.read_jsonl(tmp_path / "bad.jsonl")
    with pytest.raises(ValueError, match="no fleet"):
        fleet_of(Trace(["t_s"]))


def test_report_is_strict_json_even_with_unrecorded_values() -> None:
    import json

    tr = formed_trace(n=5)
    tr.append({**tr.row(4), "t_s": 5.0, "1.eta_x_m": None})  # a tick without the controller's η
    r = build_report(CFG, tr)
    json.dumps(r, allow_nan=False)
    assert r["axes"]["1x"]["settling_time_s"] is None  # NaN counts as outside the band: never settled
