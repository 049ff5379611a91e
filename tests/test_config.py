"""The fleet file's schema and validation (onboard/core/config/): plain data to a FleetConfig or one
FleetConfigError naming the field; the schema as the one place of defaults; the core reads no YAML. Reading
the file (and the shipped scenarios): tests/test_fleetfile.py."""

from __future__ import annotations

import copy
import dataclasses
import re
import subprocess
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol.messages import (
    TELEMETRY_HZ_MAX,
    TELEMETRY_HZ_MIN,
    TORQUE_LIMIT_MNM_MAX,
    WATCHDOG_MS_MAX,
    WATCHDOG_MS_MIN,
    Config,
    ProtocolValueError,
)
from onboard.core.config import (
    ControllerConfig,
    FleetConfig,
    FleetConfigError,
    Outage,
    ProfileSegment,
    RatesConfig,
    RobotConfig,
    ShapeConfig,
    WiringConfig,
    fleet_to_data,
    parse_fleet,
)
from onboard.core.model import Pose, VehicleParams

Data = dict[str, Any]


def _base() -> Data:
    """A minimal valid fleet: leader 0, followers 1 and 2 (a triangle)."""
    return {
        "name": "tri",
        "robots": [
            {"id": 0, "role": "leader", "initial_pose": [0, 0, 0]},
            {"id": 1, "role": "follower", "initial_pose": [-1, 1, 0]},
            {"id": 2, "role": "follower", "initial_pose": [-1, -1, 0]},
        ],
        "shape": {"slots": {0: [0, 0], 1: [-1, 0.5], 2: [-1, -0.5]}, "edges": [[0, 1], [0, 2]]},
    }


def _error(data: object) -> str:
    with pytest.raises(FleetConfigError) as info:
        parse_fleet(data)
    return str(info.value)


# --- defaults and forms ------------------------------------------------------------------------------------


def test_minimal_file_gets_defaults() -> None:
    cfg = parse_fleet(_base())
    assert cfg.controller == ControllerConfig()
    assert cfg.vehicle == VehicleParams()
    assert cfg.in_neighbours(1) == (0,)
    assert cfg.robot(2).initial_pose == Pose(-1.0, -1.0, 0.0)
    assert isinstance(cfg.robot(2).initial_pose.x_m, float)


def test_string_slot_keys() -> None:
    data = _base()
    data["shape"]["slots"] = {str(k): v for k, v in data["shape"]["slots"].items()}
    assert parse_fleet(data).shape.slots[1] == (-1.0, 0.5)


def test_plain_data_round_trip() -> None:
    data = _base()
    data["leader"] = {"profile": "piecewise", "segments": [{"t_start_s": 0, "v_mps": 0.2, "omega_radps": 0}]}
    data["plant"] = {"vehicle": {"mass_kg": 13.0}}
    data["network"] = {"outages": [{"robot_id": 1, "at_s": 2, "duration_s": 0.5}]}
    cfg = parse_fleet(data)
    assert cfg.network.outages == (Outage(robot_id=1, at_s=2.0, duration_s=0.5),)
    assert parse_fleet(fleet_to_data(cfg)) == cfg


def test_an_error_carries_its_field() -> None:
    data = _base()
    data["robots"][2]["initial_pose"] = [-1, -1]
    with pytest.raises(FleetConfigError) as info:
        parse_fleet(data, "f.yaml")
    e = info.value
    assert str(e) == "f.yaml: robots[2].initial_pose: expected 3 numbers, got 2"
    assert (e.field_path, e.problem) == (
        "robots[2].initial_pose",
        "robots[2].initial_pose: expected 3 numbers, got 2",
    )


def test_piecewise_leader() -> None:
    data = _base()
    data["leader"] = {
        "profile": "piecewise",
        "segments": [
            {"t_start_s": 0, "v_mps": 0.2, "omega_radps": 0},
            {"t_start_s": 10, "v_mps": 0.2, "omega_radps": 0.0, "domega_radps2": 0.01},
        ],
    }
    segs = parse_fleet(data).leader.segments
    assert segs == (ProfileSegment(0.0, 0.2, 0.0), ProfileSegment(10.0, 0.2, 0.0, 0.0, 0.01))


def test_plant_vehicle_override() -> None:
    data = _base()
    data["plant"] = {"vehicle": {"mass_kg": 13.0}}
    cfg = parse_fleet(data)
    assert cfg.plant.vehicle == VehicleParams(mass_kg=13.0)
    assert cfg.vehicle == VehicleParams()


# --- errors: one message naming the field path and what was expected ---------------------------------------


def _set(path: list[Any], value: Any) -> Callable[[Data], None]:
    def mutate(d: Data) -> None:
        node: Any = d
        for key in path[:-1]:
            node = node.setdefault(key, {}) if isinstance(node, dict) else node[key]
        node[path[-1]] = value

    return mutate


def _robot3(d: Data) -> None:
    d["robots"].append({"id": 3, "role": "follower", "initial_pose": [-2, 0, 0]})


def _cycle(d: Data) -> None:
    _robot3(d)
    d["shape"]["slots"][3] = [-2, 0]
    d["shape"]["edges"] = [[0, 1], [1, 2], [2, 3], [3, 2]]


def _delete(path: list[Any]) -> Callable[[Data], None]:
    def mutate(d: Data) -> None:
        node: Any = d
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


CASES: list[tuple[str, Callable[[Data], None], str]] = [
    (
        "pose length",
        _set(["robots", 2, "initial_pose"], [1, 2]),
        "robots[2].initial_pose: expected 3 numbers, got 2",
    ),
    (
        "pose type",
        _set(["robots", 1, "initial_pose", 0], "a"),
        "robots[1].initial_pose[0]: expected a number, got 'a'",
    ),
    ("pose nan", _set(["robots", 1, "initial_pose", 0], float("nan")), "expected a finite number"),
    (
        "bool is no number",
        _set(["robots", 1, "initial_v_mps"], True),
        "robots[1].initial_v_mps: expected a number",
    ),
    (
        "unknown key",
        _set(["controller", "alpah"], 0.1),
        "controller.alpah: unknown key (expected one of kind, mode",
    ),
    ("unknown top key", _set(["robts"], []), "robts: unknown key (expected one of name, robots, shape"),
    ("unknown robot key", _set(["robots", 0, "x"], 1), "robots[0].x: unknown key"),
    ("missing name", _delete(["name"]), "name: required"),
    ("missing shape", _delete(["shape"]), "shape: required"),
    ("missing pose", _delete(["robots", 1, "initial_pose"]), "robots[1].initial_pose: required"),
    ("section not mapping", _set(["controller"], [1]), "controller: expected a mapping, got a list of 1"),
    (
        "literal",
        _set(["controller", "kind"], "pid"),
        "controller.kind: expected one of 'ftppc', 'ft', got 'pid'",
    ),
    ("role", _set(["robots", 1, "role"], "boss"), "robots[1].role: expected one of 'leader', 'follower'"),
    ("int", _set(["controller", "m_s"], 9.0), "controller.m_s: expected an integer, got 9.0"),
    (
        "bool",
        _set(["controller", "strict_initial"], "yes"),
        "controller.strict_initial: expected true or false",
    ),
    ("string", _set(["serial", "device"], 5), "serial.device: expected a string, got 5"),
    ("mass", _set(["vehicle", "mass_kg"], 0), "vehicle.mass_kg: expected a value > 0, got 0"),
    (
        "plant mass",
        _set(["plant", "vehicle"], {"mass_kg": -1}),
        "plant.vehicle.mass_kg: expected a value > 0",
    ),
    ("h", _set(["vehicle", "head_offset_m"], 0.0), "vehicle.head_offset_m: expected a value > 0"),
    (
        "k_s = 1",
        _set(["controller", "k_s"], 1.0),
        "controller.k_s: expected a value with 0 < value < 1, got 1.0",
    ),
    ("k_s = 0", _set(["controller", "k_s"], 0), "controller.k_s: expected a value with 0 < value < 1"),
    ("even m_s", _set(["controller", "m_s"], 8), "controller.m_s: expected a positive odd integer, got 8"),
    ("negative q_s", _set(["controller", "q_s"], -9), "controller.q_s: expected a positive odd integer"),
    ("q_s >= 2p_s", _set(["controller", "q_s"], 15), "controller.q_s: expected p_s < q_s < 2·p_s (eq. 15)"),
    ("q_s <= p_s", _set(["controller", "q_s"], 7), "controller.q_s: expected p_s < q_s < 2·p_s"),
    ("m_s <= n_s", _set(["controller", "m_s"], 5), "controller.m_s: expected m_s > n_s"),
    # 7/5 - 7/9 = 0.62 <= 1
    ("eq15 ratio", _set(["controller", "m_s"], 7), "controller.m_s: expected m_s/n_s - p_s/q_s > 1 (eq. 15)"),
    ("alpha", _set(["controller", "alpha"], 0), "controller.alpha: expected a value > 0"),
    ("sigma", _set(["controller", "sigma"], -0.01), "controller.sigma: expected a value > 0"),
    ("kappa1", _set(["controller", "kappa1"], -0.1), "controller.kappa1: expected a value >= 0, got -0.1"),
    (
        "xi0_target",
        _set(["controller", "xi0_target"], 1.0),
        "controller.xi0_target: expected a value with 0 <",
    ),
    (
        "ft_alpha_f",
        _set(["controller", "ft_alpha_f"], 0),
        "controller.ft_alpha_f: expected a value > 0, got 0",
    ),
    (
        "even ft_m_f",
        _set(["controller", "ft_m_f"], 8),
        "controller.ft_m_f: expected a positive odd integer, got 8",
    ),
    (
        "even ft_q_f",
        _set(["controller", "ft_q_f"], 6),
        "controller.ft_q_f: expected a positive odd integer, got 6",
    ),
    (
        "ft_m_f <= ft_n_f",
        _set(["controller", "ft_m_f"], 7),
        "controller.ft_m_f: expected ft_m_f > ft_n_f (m_f/n_f > 1",
    ),
    (
        "ft_p_f >= ft_q_f",
        _set(["controller", "ft_p_f"], 9),
        "controller.ft_p_f: expected ft_p_f < ft_q_f (p_f/q_f < 1",
    ),
    (
        "torque",
        _set(["controller", "torque_limit_nm"], 0),
        "controller.torque_limit_nm: expected a value > 0",
    ),
    (
        "rho_inf >= rho0",
        _set(["funnel", "rho_inf_m"], 0.8),
        "funnel.rho_inf_m: expected 0 < rho_inf_m < rho0_m",
    ),
    ("rho_inf 0", _set(["funnel", "rho_inf_m"], 0), "funnel.rho_inf_m: expected a value > 0"),
    ("k_eta", _set(["funnel", "k_eta"], 0), "funnel.k_eta: expected a value > 0"),
    ("loss 1", _set(["network", "loss"], 1.0), "network.loss: expected a value with 0 <= value < 1, got 1.0"),
    ("loss neg", _set(["network", "loss"], -0.1), "network.loss: expected a value with 0 <= value < 1"),
    ("rate", _set(["rates", "control_hz"], 0), "rates.control_hz: expected a value > 0"),
    ("physics < control", _set(["rates", "physics_hz"], 50), "rates.physics_hz: expected >= control_hz"),
    ("phase neg", _set(["rates", "phase_step_s"], -0.001), "rates.phase_step_s: expected a value >= 0"),
    ("wait neg", _set(["rates", "neighbour_wait_s"], -1e-3), "rates.neighbour_wait_s: expected a value >= 0"),
    ("spin neg", _set(["rates", "tick_spin_s"], -1e-4), "rates.tick_spin_s: expected a value >= 0"),
    ("lead neg", _set(["rates", "prepare_lead_s"], -1e-4), "rates.prepare_lead_s: expected a value >= 0"),
    (
        "lead long",
        _set(["rates", "prepare_lead_s"], 0.006),
        "rates.prepare_lead_s: expected less than half a control period and 10 ms (5 ms), got 0.006",
    ),
    (
        "spin long",
        _set(["rates", "tick_spin_s"], 0.005),
        "rates.tick_spin_s: expected less than half a control period and 10 ms (5 ms), got 0.005",
    ),
    (
        "wait a period",
        _set(["rates", "neighbour_wait_s"], 0.01),
        "rates.neighbour_wait_s: expected less than one control period (10 ms), got 0.01",
    ),
    (
        "watchdog",
        _set(["serial", "watchdog_ms"], 10),
        "serial.watchdog_ms: expected more than one control period",
    ),
    (
        "gyro fs",
        _set(["sensors", "gyro_full_scale_dps"], 300),
        "sensors.gyro_full_scale_dps: expected one of 250",
    ),
    ("dlpf", _set(["sensors", "dlpf"], 7), "sensors.dlpf: expected one of 0, 1, 2, 3, 4, 5, 6, got 7"),
    (
        "bias len",
        _set(["sensors", "gyro_bias_dps"], [1, 2]),
        "sensors.gyro_bias_dps: expected 3 numbers, got 2",
    ),
    (
        "endpoint",
        _set(["zenoh", "connect"], ["127.0.0.1:7447"]),
        "zenoh.connect[0]: expected an endpoint like",
    ),
    (
        "endpoints not list",
        _set(["zenoh", "connect"], "tcp/a:1"),
        "zenoh.connect: expected a list, got 'tcp/a:1'",
    ),
    (
        "client no router",
        _set(["zenoh", "connect"], []),
        "zenoh.connect: expected at least one router endpoint",
    ),
    ("prefix", _set(["zenoh", "key_prefix"], "a/*"), "zenoh.key_prefix: expected key chunks"),
    (
        "tls pair",
        _set(["zenoh", "tls_certificate"], "c.pem"),
        "zenoh.tls_private_key: expected tls_certificate and",
    ),
    ("name", _set(["name"], "my fleet"), "name: expected letters, digits"),
    ("name slash", _set(["name"], "a/b"), "name: expected letters, digits"),
    ("duration", _set(["duration_s"], 0), "duration_s: expected a value > 0"),
    ("no robots", _set(["robots"], []), "robots: expected at least one robot"),
    ("robots not list", _set(["robots"], {"id": 0}), "robots: expected a list, got a mapping"),
    (
        "two leaders",
        _set(["robots", 1, "role"], "leader"),
        "robots: expected exactly one robot with role 'leader', got 2",
    ),
    (
        "no leader",
        _set(["robots", 0, "role"], "follower"),
        "expected exactly one robot with role 'leader', got 0",
    ),
    ("duplicate id", _set(["robots", 2, "id"], 1), "robots[2].id: duplicate id 1 (also robots[1])"),
    ("negative id", _set(["robots", 2, "id"], -1), "robots[2].id: expected an integer in [0, 65535], got -1"),
    ("missing slot", _delete(["shape", "slots", 2]), "shape.slots: robot 2 has no slot"),
    ("unknown slot", _set(["shape", "slots", 9], [1, 1]), "shape.slots.9: no robot with id 9"),
    ("slot length", _set(["shape", "slots", 1], [1]), "shape.slots.1: expected 2 numbers, got 1"),
    (
        "slots coincide",
        _set(["shape", "slots", 2], [-1, 0.5]),
        "shape.slots.2: coincides with the slot of robot 1",
    ),
    ("edge unknown", _set(["shape", "edges", 1], [0, 7]), "shape.edges[1]: no robot with id 7"),
    ("edge arity", _set(["shape", "edges", 1], [0, 2, 1]), "shape.edges[1]: expected 2 items, got 3"),
    ("self-loop", _set(["shape", "edges", 1], [2, 2]), "shape.edges[1]: self-loop (2, 2)"),
    ("duplicate edge", _set(["shape", "edges", 1], [0, 1]), "shape.edges[1]: duplicate edge (0, 1)"),
    ("into leader", _set(["shape", "edges", 1], [2, 0]), "shape.edges[1]: edge (2, 0) into the leader"),
    ("no in-neighbour", _set(["shape", "edges"], [[0, 1]]), "shape.edges: follower 2 has no in-neighbour"),
    (
        "cycle",
        _cycle,
        "shape.edges: cycle 2 -> 3 -> 2 (the graph must be acyclic)",
    ),
    (
        "piecewise empty",
        _set(["leader"], {"profile": "piecewise"}),
        "leader.segments: expected at least one segment for profile 'piecewise'",
    ),
    (
        "piecewise start",
        _set(
            ["leader"], {"profile": "piecewise", "segments": [{"t_start_s": 1, "v_mps": 0, "omega_radps": 0}]}
        ),
        "leader.segments[0].t_start_s: expected 0",
    ),
    (
        "piecewise order",
        _set(
            ["leader"],
            {
                "profile": "piecewise",
                "segments": [
                    {"t_start_s": 0, "v_mps": 0, "omega_radps": 0},
                    {"t_start_s": 0, "v_mps": 0, "omega_radps": 0},
                ],
            },
        ),
        "leader.segments[1].t_start_s: expected > 0.0 (the previous start), got 0.0",
    ),
    (
        "segments unused",
        _set(["leader"], {"segments": [{"t_start_s": 0, "v_mps": 0, "omega_radps": 0}]}),
        "leader.segments: only used with profile 'piecewise'",
    ),
    (
        "segment key",
        _set(["leader"], {"segments": [{"t_start_s": 0, "v": 1}]}),
        "leader.segments[0].v: unknown key",
    ),
    (
        "outage of an unknown robot",
        _set(["network"], {"outages": [{"robot_id": 7, "at_s": 1, "duration_s": 1}]}),
        "network.outages[0].robot_id: no robot with id 7 (ids: [0, 1, 2])",
    ),
    (
        "outage before the start",
        _set(["network"], {"outages": [{"robot_id": 1, "at_s": -1, "duration_s": 1}]}),
        "network.outages[0].at_s: expected a value >= 0, got -1",
    ),
    (
        "outage without duration",
        _set(["network"], {"outages": [{"robot_id": 1, "at_s": 1, "duration_s": 0}]}),
        "network.outages[0].duration_s: expected a value > 0, got 0",
    ),
    (
        "overlapping outages of one robot",
        _set(
            ["network"],
            {
                "outages": [
                    {"robot_id": 1, "at_s": 5, "duration_s": 2},
                    {"robot_id": 2, "at_s": 5, "duration_s": 2},
                    {"robot_id": 1, "at_s": 1, "duration_s": 4.5},
                ]
            },
        ),
        "network.outages[0].at_s: expected >= 5.5 (the end of network.outages[2] of the same robot 1",
    ),
]


@pytest.mark.parametrize(("mutate", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_invalid_fleet(mutate: Callable[[Data], None], expected: str) -> None:
    data = copy.deepcopy(_base())
    mutate(data)
    message = _error(data)
    assert message.startswith("<fleet>: ")
    assert expected in message
    assert "\n" not in message


def test_unreachable_follower_needs_cycle_free_graph() -> None:
    # Acyclic + an in-neighbour for every follower + none for the leader imply reachability from the leader;
    # a cycle among followers is the only way to be unreachable, and it is reported as the cycle.
    data = _base()
    _robot3(data)
    data["shape"]["slots"][3] = [-2, 0]
    data["shape"]["edges"] = [[0, 1], [3, 2], [2, 3]]
    assert "cycle 2 -> 3 -> 2" in _error(data)


def test_top_level_not_a_mapping() -> None:
    assert (
        _error([1, 2])
        == "<fleet>: expected a mapping of sections (name, robots, shape, ...), got a list of 2"
    )
    assert "got null" in _error(None)


def test_source_in_message() -> None:
    with pytest.raises(FleetConfigError, match=r"^f\.yaml: name: required$"):
        parse_fleet({"robots": [], "shape": {"slots": {}, "edges": []}}, source="f.yaml")


def test_every_problem_of_a_file_is_reported_at_once() -> None:
    """Before: only the first problem, so a file with three mistakes took three runs to fix."""
    with pytest.raises(FleetConfigError) as e:
        parse_fleet(
            {"robots": [], "shape": {}, "rates": {"control_hz": -1, "telemetry_hz": "x"}}, source="f.yaml"
        )
    assert [path for path, _ in e.value.problems] == [
        "name",
        "shape.slots",
        "shape.edges",
        "rates.telemetry_hz",  # a wrong type is found while parsing, a value out of range after it
        "rates.control_hz",
    ]
    assert str(e.value).startswith("f.yaml: name: required (and 4 more: shape.slots: required; ")
    assert e.value.field_path == "name" and e.value.problem == "name: required"
    assert "\n" not in str(e.value)  # one line, as every command prints it


def test_the_arrival_gates_default_window_fits_the_control_period() -> None:
    """Unset, rates.neighbour_wait_s is 4 ms, but at most 0.4 of the period (a 1 kHz fleet still loads)."""
    assert RatesConfig().neighbour_wait() == 0.004
    assert RatesConfig(control_hz=1000.0).neighbour_wait() == pytest.approx(0.0004)
    assert RatesConfig(control_hz=1000.0, neighbour_wait_s=0.0).neighbour_wait() == 0.0
    data = _base()
    data["rates"] = {"control_hz": 1000, "telemetry_hz": 500, "physics_hz": 2000}
    assert parse_fleet(data, "f").rates.neighbour_wait() == pytest.approx(0.0004)


def test_the_prepare_passs_default_lead_fits_the_control_period() -> None:
    """Unset, rates.prepare_lead_s is 0.5 ms, but at most a twentieth of the period (a 1 kHz fleet loads)."""
    assert RatesConfig().prepare_lead() == 0.0005
    assert RatesConfig(control_hz=1000.0).prepare_lead() == pytest.approx(0.00005)
    assert RatesConfig(prepare_lead_s=0.0).prepare_lead() == 0.0
    data = _base()
    data["rates"] = {"control_hz": 1000, "telemetry_hz": 500, "physics_hz": 2000}
    assert parse_fleet(data, "f").rates.prepare_lead() == pytest.approx(0.00005)


def test_error_is_a_value_error() -> None:
    assert issubclass(FleetConfigError, ValueError)


# --- the motor board's Config ranges, checked at load ------------------------------------------------------


def _wire(torque_nm: object, watchdog_ms: object, telemetry_hz: object) -> Data:
    data = _base()
    data["controller"] = {"torque_limit_nm": torque_nm}
    data["serial"] = {"watchdog_ms": watchdog_ms}
    # a 1 ms control period and a fast plant: only the board's ranges bind
    data["rates"] = {"control_hz": 1000, "telemetry_hz": telemetry_hz, "physics_hz": 2000}
    return data


@pytest.mark.parametrize(
    ("torque_nm", "watchdog_ms", "telemetry_hz", "expected"),
    [
        # 70 N·m is 70000 mN·m: not even representable in the 16-bit field (a ProtocolValueError later)
        (70, 100, 200, "controller.torque_limit_nm: expected 0.001..32.767 N·m (the motor board's Config"),
        (
            40,
            100,
            200,
            "controller.torque_limit_nm: expected 0.001..32.767 N·m",
        ),  # fits, but the board refuses
        (0.0004, 100, 200, "controller.torque_limit_nm: expected 0.001..32.767 N·m"),  # rounds to 0 mN·m
        (1e300, 100, 200, "controller.torque_limit_nm: expected 0.001..32.767 N·m"),  # x 1000 overflows
        (
            2.0,
            5000,
            200,
            "serial.watchdog_ms: expected 10..1000 ms (the motor board's Config range), got 5000",
        ),
        (2.0, 5, 200, "serial.watchdog_ms: expected 10..1000 ms"),
        (2.0, 100, 1500, "rates.telemetry_hz: expected 1..1000 Hz (the motor board's Config"),
        (2.0, 100, 0.4, "rates.telemetry_hz: expected 1..1000 Hz"),  # rounds to 0 Hz
    ],
)
def test_fleet_ranges_are_the_motor_boards(
    torque_nm: float, watchdog_ms: int, telemetry_hz: float, expected: str
) -> None:
    message = _error(_wire(torque_nm, watchdog_ms, telemetry_hz))
    assert expected in message
    assert "\n" not in message


def test_fleet_ranges_accept_the_motor_boards_limits() -> None:
    cfg = parse_fleet(_wire(TORQUE_LIMIT_MNM_MAX / 1000, WATCHDOG_MS_MAX, TELEMETRY_HZ_MAX))
    assert cfg.controller.torque_limit_nm == 32.767
    cfg = parse_fleet(_wire(0.001, WATCHDOG_MS_MIN, TELEMETRY_HZ_MIN))
    assert (cfg.serial.watchdog_ms, cfg.rates.telemetry_hz) == (10, 1.0)


def _board_accepts(torque_nm: float, watchdog_ms: int, telemetry_hz: float) -> bool:
    """What the motor board does with the Config the daemon builds from these (onboard/daemon.py): the same
    rounding, then the codec's field ranges and the MCU's Config.in_spec; a zero limit would never move."""
    try:
        msg = Config(
            watchdog_ms=int(watchdog_ms),
            torque_limit_mnm=round(torque_nm * 1000),
            telemetry_hz=round(telemetry_hz),
        )
    except (ProtocolValueError, OverflowError):
        return False
    return msg.in_spec() and msg.torque_limit_mnm >= 1


_NUMBERS = st.one_of(
    st.floats(min_value=-1.0, max_value=2000.0, allow_nan=False),
    st.sampled_from(
        [0.0, 0.0004, 0.0005, 0.0006, 0.5, 0.9, 1.0, 1.5, 999.4, 1000.0, 1000.5, 32.767, 32.7675]
    ),
)


@settings(max_examples=300, deadline=None)
@given(
    torque_nm=st.one_of(st.floats(min_value=-1.0, max_value=80.0, allow_nan=False), _NUMBERS),
    watchdog_ms=st.integers(min_value=-5, max_value=70_000),
    telemetry_hz=_NUMBERS,
)
def test_the_fleet_check_accepts_exactly_what_the_board_accepts(
    torque_nm: float, watchdog_ms: int, telemetry_hz: float
) -> None:
    try:
        parse_fleet(_wire(torque_nm, watchdog_ms, telemetry_hz))
        accepted = True
    except FleetConfigError:
        accepted = False
    assert accepted == _board_accepts(torque_nm, watchdog_ms, telemetry_hz)


def test_a_key_with_escapes_is_shown_escaped() -> None:
    data = _base()
    data["\x1b[2J\nevil"] = 1
    message = _error(data)
    assert "\x1b" not in message and "\n" not in message and "unknown key" in message


def test_huge_python_integers_are_refused() -> None:
    for value, path in ((10**400, "duration_s"), (10**5000, "robots[0].id")):
        data = _base()
        if path == "duration_s":
            data["duration_s"] = value
        else:
            data["robots"][0]["id"] = value
        message = _error(data)
        assert path in message and len(message) < 300


def _scalars() -> st.SearchStrategy[object]:
    return st.one_of(
        st.none(),
        st.booleans(),
        st.integers(),
        st.integers(min_value=-(10**450), max_value=10**450),
        st.floats(),
        st.text(max_size=20),
        st.sampled_from(["leader", "follower", "ftppc", "piecewise", "tcp/127.0.0.1:7447", "\x1b[2J"]),
    )


def _trees() -> st.SearchStrategy[object]:
    return st.recursive(
        _scalars(),
        lambda inner: st.one_of(
            st.lists(inner, max_size=4),
            st.dictionaries(st.one_of(st.text(max_size=8), st.integers()), inner, max_size=4),
        ),
        max_leaves=20,
    )


_SECTION_KEYS = [f.name for f in dataclasses.fields(FleetConfig)]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(section=st.sampled_from(_SECTION_KEYS), value=_trees(), key=st.text(max_size=12))
def test_fuzz_parse_fleet_raises_only_fleet_config_error(section: str, value: object, key: str) -> None:
    data = _base()
    if isinstance(data.get(section), dict) or section not in data:
        data[section] = {key: value} if key and section not in ("name", "duration_s") else value
    else:
        data[section] = value
    try:
        parse_fleet(data)
    except FleetConfigError as e:
        assert "\n" not in str(e) and "\x1b" not in str(e)


# --- the user's reference, docs/fleet-file.md ------------------------------------------------------------

DOC = Path(__file__).resolve().parent.parent / "docs" / "fleet-file.md"


def _schema_keys(cls: type, prefix: str) -> list[str]:
    out = []
    for f in dataclasses.fields(cls):
        out.append(f"{prefix}{f.name}")
        hint = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(hint) and f.name not in ("vehicle",):
            out.extend(_schema_keys(typing.cast(type, hint), f"{f.name}."))
    return out


def test_doc_names_every_key() -> None:
    text = DOC.read_text(encoding="utf-8")
    keys = _schema_keys(FleetConfig, "") + [f"segments.{f.name}" for f in dataclasses.fields(ProfileSegment)]
    keys += [f"robots.{f.name}" for f in dataclasses.fields(RobotConfig)]
    keys += [f"shape.{f.name}" for f in dataclasses.fields(ShapeConfig)]
    keys += [f"vehicle.{f.name}" for f in dataclasses.fields(VehicleParams)]
    missing = [k for k in keys if f"`{k.rsplit('.', 1)[-1]}`" not in text]
    assert not missing, f"docs/fleet-file.md does not describe: {missing}"


def test_doc_examples_are_valid() -> None:
    blocks = re.findall(r"```yaml\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    fleets = [yaml.safe_load(b) for b in blocks]
    complete = [f for f in fleets if isinstance(f, dict) and "name" in f]
    assert complete
    for data in complete:
        parse_fleet(data, "docs/fleet-file.md")
    base = _base()
    for part in fleets:
        if isinstance(part, dict) and "name" not in part:
            data = {**base, **part}
            if "shape" in part:  # the rhombus needs four robots
                data["robots"] = [*base["robots"], {"id": 3, "role": "follower", "initial_pose": [-2, 0, 0]}]
            parse_fleet(data, "docs/fleet-file.md")


# --- one source of truth: the schema's defaults are the only ones -------------------------------------------


def _core_dataclasses() -> list[type]:
    import importlib
    import inspect
    import pkgutil

    import onboard.core

    out: list[type] = []
    for info in pkgutil.walk_packages(onboard.core.__path__, "onboard.core."):
        mod = importlib.import_module(info.name)
        out += [
            c
            for c in vars(mod).values()
            if inspect.isclass(c) and dataclasses.is_dataclass(c) and c.__module__ == mod.__name__
        ]
    return out


def test_a_default_exists_in_one_place() -> None:
    """A fleet-file key's default is its schema field's, nowhere else in the core: no other dataclass of
    onboard.core gives a same-named field a default (delta_hat_max once defaulted to 0.1 in the schema and
    1.0 in FtppcParams), and the parameter objects built from the fleet file (FtppcParams, EstimatorParams)
    have no defaults at all (derived fields are computed from the config)."""
    schema = {c for c in _core_dataclasses() if c.__module__ == FleetConfig.__module__} | {VehicleParams}
    assert len(schema) == 18, schema  # the 15 sections, Outage, WiringConfig and VehicleParams
    keys = {f.name for c in schema for f in dataclasses.fields(c)}
    assert {"delta_hat_max", "dead_zone_xi", "fusion", "telemetry_hz"} <= keys
    doubled = [
        f"{c.__module__}.{c.__qualname__}.{f.name} = {f.default!r}"
        for c in _core_dataclasses()
        if c not in schema
        for f in dataclasses.fields(c)
        if f.name in keys and f.default is not dataclasses.MISSING and f.default is not None
    ]
    assert doubled == [], "defaults outside the schema for fleet-file keys"
    from onboard.core.estimator import EstimatorParams
    from onboard.core.ftppc import FtppcParams

    for cls in (FtppcParams, EstimatorParams):
        defaulted = [
            f.name
            for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        ]
        assert defaulted == [], f"{cls.__name__} has defaults of its own"


def test_the_core_imports_no_yaml() -> None:
    """The core takes plain data: reading the file and its YAML is onboard/fleetfile.py's."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import onboard.core\n"
        "for m in pkgutil.walk_packages(onboard.core.__path__, 'onboard.core.'):\n"
        "    importlib.import_module(m.name)\n"
        "shell = ('yaml', 'onboard.fleetfile')\n"
        "print(sorted(k for k in sys.modules if k in shell or k.startswith(tuple(p + '.' for p in shell))))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "[]"


# --- robots[k].wiring (docs/bringup.md) ------------------------------------------------------------------


def test_wiring_defaults_and_forms() -> None:
    cfg = parse_fleet(_base())
    assert cfg.robot(1).wiring == WiringConfig()
    assert cfg.robot(1).wiring.imu_map == ((1, 0), (1, 1), (1, 2))
    data = copy.deepcopy(_base())
    data["robots"][1]["wiring"] = {"motor_sign": [1, -1, 1, 1], "imu_axes": "-yxz"}
    w = parse_fleet(data).robot(1).wiring
    assert w.motor_sign == (1, -1, 1, 1) and w.encoder_sign == (1, 1, 1, 1)
    assert w.imu_map == ((-1, 1), (1, 0), (1, 2))
    assert parse_fleet(fleet_to_data(parse_fleet(data))) == parse_fleet(data)


@pytest.mark.parametrize(
    ("wiring", "expected"),
    [
        (
            {"motor_sign": [1, 0, 1, 1]},
            "robots[1].wiring.motor_sign: expected 4 signs, each 1 or -1, got [1, 0, 1, 1]",
        ),
        ({"encoder_sign": [1, 1, 1]}, "robots[1].wiring.encoder_sign: expected 4 items, got 3"),
        ({"imu_axes": "+x+x+z"}, "robots[1].wiring.imu_axes: expected a signed permutation of x, y, z"),
        ({"imu_axes": "xy"}, "robots[1].wiring.imu_axes: expected a signed permutation of x, y, z"),
        ({"imu_axis": "xyz"}, "robots[1].wiring.imu_axis: unknown key"),
    ],
)
def test_wiring_errors_name_the_field(wiring: Data, expected: str) -> None:
    data = copy.deepcopy(_base())
    data["robots"][1]["wiring"] = wiring
    message = _error(data)
    assert expected in message and "\n" not in message, message
