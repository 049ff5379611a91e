"""hil_mock/fleet/metrics.py: the fleet report's figures from the daemons' journals (the pure parts)."""

from __future__ import annotations

from typing import Any

from hil_mock.fleet.metrics import EARLY_STOP_S, stopped_early

T0 = 1_797_582_298.0
RUN_S = 70.0


def _robot(running: float | None, stopped: float | None, cause: str | None) -> dict[str, Any]:
    return {"running_at_unix_s": running, "stopped_at_unix_s": stopped, "stop_cause": cause}


def test_a_fleet_stopped_by_the_runner_at_the_end_did_not_stop_early() -> None:
    end = "stop command: hil-mock fleet: end of run"
    robots = {str(r): _robot(T0 + 0.01, T0 + RUN_S + 0.05, end) for r in range(4)}
    robots["3"]["stopped_at_unix_s"] = T0 + RUN_S - EARLY_STOP_S  # just within the margin
    assert stopped_early(robots, T0, RUN_S) is None


def test_the_first_robot_to_leave_running_is_named_with_its_time_and_cause() -> None:
    halt = "fleet halt: robot 3: MCU fault watchdog (latched: watchdog)"
    robots = {
        "0": _robot(T0 + 0.01, T0 + 2.365, halt),
        "1": _robot(T0 + 0.02, T0 + 2.379, halt),
        "3": _robot(T0 + 0.03, T0 + 2.343, "MCU fault watchdog (latched: watchdog)"),
        "2": _robot(T0 + 0.02, T0 + 2.370, halt),
    }
    assert stopped_early(robots, T0, RUN_S) == {
        "robot": 3,
        "at_s": 2.343,
        "cause": "MCU fault watchdog (latched: watchdog)",
    }


def test_a_robot_that_never_ran_is_named_with_its_first_transition_from_the_start_on() -> None:
    robots = {"0": _robot(T0, T0 + RUN_S + 0.1, "end"), "1": _robot(None, None, None)}
    assert stopped_early(robots, T0, RUN_S) == {"robot": 1, "at_s": None, "cause": "never RUNNING"}
    missed = "start missed: not ready 1.006 s after the start time (out-neighbour 3 is CALIBRATE)"
    robots["1"]["transitions"] = [
        {"at_unix_s": T0 - 3.7, "src": "CALIBRATE", "dst": "READY", "cause": "gyro calibrated"},
        {"at_unix_s": T0 + 1.006, "src": "READY", "dst": "READY", "cause": missed},
        {"at_unix_s": T0 + 45.0, "src": "READY", "dst": "LINK", "cause": "link lost"},
    ]
    assert stopped_early(robots, T0, RUN_S) == {
        "robot": 1,
        "at_s": None,
        "cause": f"never RUNNING: READY -> READY: {missed}",
    }


def test_a_robot_still_running_at_the_end_did_not_stop_early() -> None:
    # a daemon killed before the runner's stop command leaves no RUNNING -> exit transition: not "early" here
    # (the run's exit code and clean_exit report that)
    robots = {"0": _robot(T0, None, None), "1": _robot(T0, T0 + RUN_S + 0.2, "end")}
    assert stopped_early(robots, T0, RUN_S) is None
