"""The fleet file loader/validator and the shipped paper scenarios."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from onboard.core.config import (
    ControllerConfig,
    FleetConfig,
    FleetConfigError,
    ProfileSegment,
    RobotConfig,
    ShapeConfig,
    fleet_to_data,
    load_fleet,
    load_scenario,
    parse_fleet,
    scenario_names,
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


# --- the shipped scenarios ---------------------------------------------------------------------------------


def test_scenario_names() -> None:
    assert scenario_names() == ["chain-4", "paper-experiment", "paper-simulation", "rhombus-steps", "wedge-5"]


def _phi(cfg: FleetConfig, j: int, i: int) -> tuple[float, float]:
    """(d_ji, φ_ji) from slots: slot_i - slot_j = -d [cos φ, sin φ] (eq. 5 at θ = 0)."""
    (xj, yj), (xi, yi) = cfg.shape.slots[j], cfg.shape.slots[i]
    dx, dy = xi - xj, yi - yj
    return math.hypot(dx, dy), math.atan2(-dy, -dx)


@pytest.mark.parametrize(("name", "side"), [("paper-experiment", 0.9), ("paper-simulation", 10.0)])
def test_paper_shape(name: str, side: float) -> None:
    cfg = load_scenario(name)
    assert cfg.name == name
    assert cfg.leader_id == 0
    assert [r.id for r in cfg.robots] == [0, 1, 2, 3]
    assert cfg.shape.edges == ((0, 1), (0, 2), (1, 3), (2, 3))
    expected_phi = {(0, 1): -math.pi / 6, (0, 2): math.pi / 6, (1, 3): math.pi / 6, (2, 3): -math.pi / 6}
    for (j, i), phi in expected_phi.items():
        d, got = _phi(cfg, j, i)
        assert d == pytest.approx(side, rel=1e-12)
        assert got == pytest.approx(phi, abs=1e-12)
    # The rhombus: interior angle π/3 at the leader, diagonal 1-2 equals the side, diagonal L-3 is √3 d.
    (x1, y1), (x2, y2), (x3, y3) = (cfg.shape.slots[k] for k in (1, 2, 3))
    assert math.hypot(x1 - x2, y1 - y2) == pytest.approx(side, rel=1e-12)
    assert math.hypot(x3, y3) == pytest.approx(math.sqrt(3) * side, rel=1e-12)
    assert cfg.vehicle == VehicleParams(11.8, 0.153, 0.1, 0.15, 0.075)
    c = cfg.controller
    assert (c.m_s, c.n_s, c.p_s, c.q_s) == (9, 5, 7, 9)
    assert (c.kappa1, c.kappa2, c.sigma) == (0.1, 0.05, 0.01)
    assert (cfg.rates.control_hz, cfg.rates.telemetry_hz, cfg.rates.physics_hz) == (100, 200, 1000)


def test_paper_experiment_values() -> None:
    cfg = load_scenario("paper-experiment")
    assert cfg.duration_s == 70
    assert [r.initial_pose for r in cfg.robots] == [
        Pose(0.52, -0.3, 0.0),
        Pose(0.14, 0.45, 0.0),
        Pose(0.14, -0.95, 0.0),
        Pose(-1.12, -0.1, 0.0),
    ]
    assert [r.initial_v_mps for r in cfg.robots] == [0.1] * 4
    assert [r.initial_omega_radps for r in cfg.robots] == [0.0] * 4
    f = cfg.funnel
    assert (f.rho0_m, f.rho_inf_m, f.k_rho_per_s, f.k_eta) == (0.7, 0.07, 0.06, 1.2)
    c = cfg.controller
    assert (c.alpha, c.beta, c.k_xi, c.k_s) == (0.1, 0.15, 0.2, 0.8)
    assert (cfg.leader.profile, cfg.leader.v_mps) == ("paper-experiment", 0.1)


def test_paper_simulation_values() -> None:
    cfg = load_scenario("paper-simulation")
    assert cfg.duration_s == 470
    poses = [r.initial_pose for r in cfg.robots]
    expected = [(0, 5, 0), (-6, 9, -math.pi / 12), (-3, 2, -math.pi / 9), (-10, 5, -math.pi / 3)]
    for pose, (x, y, yaw) in zip(poses, expected, strict=True):
        assert (pose.x_m, pose.y_m) == (x, y)
        assert pose.yaw_rad == pytest.approx(yaw, abs=1e-15)
    assert [r.initial_v_mps for r in cfg.robots] == [1.0, 0.3, 0.3, 0.6]
    f = cfg.funnel
    assert (f.rho0_m, f.rho_inf_m, f.k_rho_per_s, f.k_eta) == (6.0, 0.3, 0.1, 0.9)
    c = cfg.controller
    assert (c.alpha, c.beta, c.k_xi, c.k_s) == (0.2, 0.3, 0.05, 0.5)
    assert (cfg.leader.profile, cfg.leader.v_mps) == ("paper-simulation", 1.0)


@pytest.mark.parametrize("name", ["paper-experiment", "paper-simulation"])
def test_scenario_round_trip(name: str, tmp_path: Path) -> None:
    cfg = load_scenario(name)
    assert parse_fleet(fleet_to_data(cfg)) == cfg
    path = tmp_path / "copy.yaml"
    path.write_text(yaml.safe_dump(fleet_to_data(cfg)))
    assert load_fleet(path) == cfg
    assert load_scenario(str(path)) == cfg


# --- defaults and forms ------------------------------------------------------------------------------------


def test_minimal_file_gets_defaults() -> None:
    cfg = parse_fleet(_base())
    assert cfg.controller == ControllerConfig()
    assert cfg.vehicle == VehicleParams()
    assert cfg.in_neighbours(1) == (0,)
    assert cfg.robot(2).initial_pose == Pose(-1.0, -1.0, 0.0)
    assert isinstance(cfg.robot(2).initial_pose.x_m, float)


def test_exponent_floats_and_string_slot_keys(tmp_path: Path) -> None:
    text = yaml.safe_dump(_base()) + "controller: {sigma: 1e-3, delta_hat0: 2E+0}\n"
    path = tmp_path / "f.yaml"
    path.write_text(text)
    cfg = load_fleet(path)
    assert (cfg.controller.sigma, cfg.controller.delta_hat0) == (1e-3, 2.0)
    data = _base()
    data["shape"]["slots"] = {str(k): v for k, v in data["shape"]["slots"].items()}
    assert parse_fleet(data).shape.slots[1] == (-1.0, 0.5)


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
        parse_fleet({"robots": [], "shape": {}}, source="f.yaml")


def test_yaml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nrobots: [\n  {id: 0\nshape: {}\n")
    with pytest.raises(FleetConfigError) as info:
        load_fleet(path)
    message = str(info.value)
    assert message.startswith(f"{path}:")
    assert "YAML syntax error" in message
    line = int(message[len(str(path)) + 1 :].split(":")[0])
    assert 3 <= line <= 4


def test_error_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "f.yaml"
    text = yaml.safe_dump(_base(), default_flow_style=None, sort_keys=False)
    lines = text.splitlines()
    pose_line = next(k for k, ln in enumerate(lines, 1) if "[-1, -1, 0]" in ln)
    path.write_text(text.replace("[-1, -1, 0]", "[-1, -1]") + "controller:\n  k_s: 0.5\n  alpah: 1\n")
    with pytest.raises(FleetConfigError) as info:
        load_fleet(path)
    assert str(info.value) == f"{path}:{pose_line}: robots[2].initial_pose: expected 3 numbers, got 2"
    path.write_text(text + "controller:\n  k_s: 0.5\n  alpah: 1\n")
    with pytest.raises(FleetConfigError, match=rf"f\.yaml:{len(lines) + 3}: controller\.alpah: unknown key"):
        load_fleet(path)
    path.write_text(text + "funnel: {rho0_m: 0.7,\n  rho_inf_m: 0.9}\n")
    with pytest.raises(FleetConfigError, match=rf"f\.yaml:{len(lines) + 2}: funnel\.rho_inf_m: expected 0 <"):
        load_fleet(path)
    path.write_text(text.replace("name: tri\n", ""))  # a missing key: no line to point at
    with pytest.raises(FleetConfigError, match=r"f\.yaml: name: required"):
        load_fleet(path)


def test_duplicate_yaml_key(tmp_path: Path) -> None:
    path = tmp_path / "dup.yaml"
    path.write_text(yaml.safe_dump(_base()) + "controller:\n  k_s: 0.5\n  k_s: 0.6\n")
    with pytest.raises(FleetConfigError, match=r"dup\.yaml:\d+:\d+: YAML syntax error: duplicate key 'k_s'"):
        load_fleet(path)


def test_yaml_objects_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.yaml"
    path.write_text("name: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(FleetConfigError, match="YAML"):
        load_fleet(path)


def test_file_that_is_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(FleetConfigError, match=r"list\.yaml: expected a mapping of sections"):
        load_fleet(path)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(FleetConfigError, match=r"empty\.yaml: expected a mapping of sections .*got null"):
        load_fleet(empty)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FleetConfigError, match="cannot read the fleet file"):
        load_fleet(tmp_path / "nope.yaml")


def test_unknown_scenario() -> None:
    with pytest.raises(FleetConfigError, match=r"neither a shipped scenario .*paper-experiment"):
        load_scenario("paper-experiments")


def test_error_is_a_value_error() -> None:
    assert issubclass(FleetConfigError, ValueError)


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
