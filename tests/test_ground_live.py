"""What the live view shows (onboard/ground/live.py): the scene from the robots' states, the plots from a
health message, the log lines from two statuses."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from onboard.core.formation import Formation, initial_states
from onboard.core.model import RobotState
from onboard.fleetfile import load_scenario
from onboard.ground.live import LogLine, build_scene, health_plot, status_logs

CFG = load_scenario("paper-experiment")
FORMATION = Formation.from_config(CFG)


def test_slots_are_the_leaders_pose_composed_with_the_shape() -> None:
    """Leader at (2, 1) heading +90°: slot 3, 1.559 m behind it in the shape, is 1.559 m below it (-y)."""
    states = initial_states(CFG, FORMATION)
    leader = replace(states[0], x_m=2.0, y_m=1.0, yaw_rad=math.pi / 2, frame_yaw_rad=math.pi / 2)
    scene = build_scene(FORMATION, {**states, 0: leader})
    slots = {s.id: s for s in scene.slots}
    assert set(slots) == {1, 2, 3}
    assert (slots[3].x_m, slots[3].y_m) == pytest.approx((2.0, 1.0 - 1.5588457268119897))
    assert (slots[1].x_m, slots[1].y_m) == pytest.approx((2.0 - 0.45, 1.0 - 0.7794228634059949))
    assert slots[1].yaw_rad == pytest.approx(math.pi / 2)
    robots = {r.id: r for r in scene.robots}
    assert robots[0].leader and not robots[1].leader
    # the body's centre is the head offset (0.15 m) behind the head point
    assert (robots[0].centroid_x_m, robots[0].centroid_y_m) == pytest.approx((2.0, 1.0 - 0.15))


def test_edges_join_the_robots_that_read_each_other() -> None:
    states = initial_states(CFG, FORMATION)
    scene = build_scene(FORMATION, states)
    assert {(e.j, e.i) for e in scene.edges} == {(0, 1), (0, 2), (1, 3), (2, 3)}
    e = next(e for e in scene.edges if (e.j, e.i) == (1, 3))
    assert (e.x0_m, e.y0_m, e.x1_m, e.y1_m) == (states[1].x_m, states[1].y_m, states[3].x_m, states[3].y_m)


def test_robots_not_heard_of_are_left_out_and_no_slots_without_the_leader() -> None:
    states = initial_states(CFG, FORMATION)
    scene = build_scene(FORMATION, {1: states[1], 3: states[3], 9: RobotState(0, 0, 0, 0, 0, 0, 0)})
    assert [r.id for r in scene.robots] == [1, 3]  # 9 is not of the fleet
    assert scene.slots == ()
    assert [(e.j, e.i) for e in scene.edges] == [(1, 3)]


def test_health_plot_puts_eta_beside_both_funnel_bounds() -> None:
    h = {
        "robot": 1, "state": "RUNNING", "t_s": 3.0, "eta_m": [0.03, -0.04], "rho_m": 0.5, "margin": 0.9,
        "late_max_ms": 1.5, "overruns": 0, "ages_ms": {"0": 2.5, "2": None},
    }  # fmt: skip
    p = health_plot(h, k_eta=1.2)
    assert p["eta_x_m"] == 0.03 and p["eta_y_m"] == -0.04
    assert p["eta_norm_m"] == pytest.approx(0.05)
    assert p["rho_m"] == 0.5 and p["rho_lower_m"] == pytest.approx(-0.6)
    assert p["age_from_0_ms"] == 2.5 and p["age_from_2_ms"] is None
    assert p["late_max_ms"] == 1.5 and p["state"] == "RUNNING"


def test_health_plot_of_a_malformed_message_is_nulls() -> None:
    p = health_plot({"eta_m": [1, "x"], "rho_m": True, "ages_ms": {"../x": 1, "0": "y"}, "state": 5}, 1.2)
    assert p["eta_x_m"] == 1.0 and p["eta_y_m"] is None and p["eta_norm_m"] is None
    assert p["rho_m"] is None and p["rho_lower_m"] is None and p["state"] is None
    assert p["age_from_0_ms"] is None and not any("../x" in k for k in p)


def _status(**over: object) -> dict[str, object]:
    s: dict[str, object] = {
        "state": "RUNNING",
        "stop_cause": None,
        "loop": {"overruns": 0},
        "link": {"connected": True},
        "mcu": {"faults": "none"},
        "bus": {"publish_errors": 0},
        "neighbours": {"0": {"problem": None}},
    }
    s.update(over)
    return s


def test_status_logs_state_changes_and_new_warnings_once() -> None:
    first = status_logs(1, None, _status(state="READY"))
    assert first == (LogLine(1, "info", "state ? -> READY"),)
    prev = _status(state="READY")
    assert status_logs(1, prev, _status()) == (LogLine(1, "info", "state READY -> RUNNING"),)
    bad = _status(
        state="STOPPING",
        stop_cause="stale in-neighbour 0",
        loop={"overruns": 3},
        link={"connected": False},
        mcu={"faults": "watchdog"},
        bus={"publish_errors": 2},
        neighbours={"0": {"problem": "stale (612 ms)"}},
    )
    lines = status_logs(1, _status(), bad)
    assert [(x.level, x.message) for x in lines] == [
        ("warning", "state RUNNING -> STOPPING (stale in-neighbour 0)"),
        ("warning", "neighbour 0: stale (612 ms)"),
        ("warning", "3 overrun(s), 3 in all"),
        ("error", "serial link to the motor board down"),
        ("error", "MCU faults: watchdog"),
        ("warning", "2 publish error(s)"),
    ]
    assert status_logs(1, bad, bad) == ()  # nothing new: nothing said again


def test_status_logs_of_a_restarted_daemon_and_of_junk() -> None:
    assert status_logs(2, _status(loop={"overruns": 40}), _status(loop={"overruns": 1})) == ()
    assert status_logs(2, _status(), _status(loop="x", link=[], mcu=None, neighbours={"0": 7})) == ()
