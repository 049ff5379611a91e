"""Reading a fleet file (onboard/fleetfile.py): the shipped scenarios, YAML errors with their lines, and the
hostile-input defences (size cap before reading, /dev/zero, pipes, directories, nesting depth, alias bombs,
unconvertible scalars): always one FleetConfigError naming the file, never a traceback."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.core.config import FleetConfig, FleetConfigError, fleet_to_data, parse_fleet
from onboard.core.model import Pose, VehicleParams
from onboard.fleetfile import MAX_FLEET_FILE_BYTES, _load_text, load_fleet, load_scenario, scenario_names

Data = dict[str, Any]


def _base() -> Data:
    """A minimal valid fleet: leader 0, followers 1 and 2 (a triangle); as tests/test_config.py's."""
    return {
        "name": "tri",
        "robots": [
            {"id": 0, "role": "leader", "initial_pose": [0, 0, 0]},
            {"id": 1, "role": "follower", "initial_pose": [-1, 1, 0]},
            {"id": 2, "role": "follower", "initial_pose": [-1, -1, 0]},
        ],
        "shape": {"slots": {0: [0, 0], 1: [-1, 0.5], 2: [-1, -0.5]}, "edges": [[0, 1], [0, 2]]},
    }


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


# --- YAML ---------------------------------------------------------------------------------------------------


def test_exponent_floats(tmp_path: Path) -> None:
    text = yaml.safe_dump(_base()) + "controller: {sigma: 1e-3, delta_hat0: 2E+0}\n"
    path = tmp_path / "f.yaml"
    path.write_text(text)
    cfg = load_fleet(path)
    assert (cfg.controller.sigma, cfg.controller.delta_hat0) == (1e-3, 2.0)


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
    first = f"{path}:{pose_line}: robots[2].initial_pose: expected 3 numbers, got 2"
    # both problems at once, each with its line
    assert str(info.value).startswith(
        f"{first} (and 1 more: line {len(lines) + 3}: controller.alpah: unknown key"
    )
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


# --- hostile fleet files: one FleetConfigError, bounded time and memory ------------------------------------


def _load_error(path: Path) -> str:
    with pytest.raises(FleetConfigError) as info:
        load_fleet(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    assert "\n" not in message and len(message) < 400, message
    return message


def _valid_text() -> str:
    return yaml.safe_dump(_base())


_BOMB = "a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 10)}]\n" for k in range(1, 9)
)

HOSTILE: list[tuple[str, str, str]] = [
    ("nested flow", "name: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested deeper than"),
    ("nested mappings", "name: " + "{a: " * 5_000 + "1" + "}" * 5_000 + "\n", "nested deeper than"),
    ("nested block", "".join("  " * k + "- \n" for k in range(300)), "nested deeper than"),
    (
        "401-digit float field",
        _valid_text() + "duration_s: 1" + "0" * 400 + "\n",
        "duration_s: expected a finite",
    ),
    ("401-digit int field", _valid_text() + "serial: {baud: 1" + "0" * 400 + "}\n", "serial.baud: expected"),
    (
        "401-digit odd int",
        _valid_text() + "controller: {n_s: 1" + "0" * 399 + "1}\n",
        "controller.n_s: expected",
    ),
    ("5000-digit int", "name: " + "9" * 5000 + "\n", "value has 5000 digits"),
    (
        "1000-digit slot key",
        _valid_text().replace("slots:\n", "slots:\n    '" + "1" * 1000 + "': [3, 3]\n"),
        "slots",
    ),
    ("bad timestamp", "name: 2024-13-45\n", "fleet"),
    ("alias bomb", _BOMB + "name: x\n", "aliases"),
    ("control characters", "name: \x1b[31mred\n", "YAML"),
    ("escape in a key", _valid_text() + '"\\e[2J\\nevil": 1\n', "unknown key"),
]


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("text", "expected"), [h[1:] for h in HOSTILE], ids=[h[0] for h in HOSTILE])
def test_hostile_fleet_file_is_one_error(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "hostile.yaml"
    path.write_text(text, encoding="utf-8")
    message = _load_error(path)
    assert expected in message
    assert "\x1b" not in message


def _in_a_small_process(path: str) -> subprocess.CompletedProcess[str]:
    """load_fleet(path) in a child limited to 512 MiB of address space and 60 s: before the bounds, /dev/zero
    was read until MemoryError (and a 50 MB file took > 20 s and > 3.8 GB)."""
    code = (
        "import resource, sys\n"
        "resource.setrlimit(resource.RLIMIT_AS, (512 << 20, 512 << 20))\n"
        "from onboard.core.config import FleetConfigError\n"
        "from onboard.fleetfile import load_fleet\n"
        "try:\n"
        "    load_fleet(sys.argv[1])\n"
        "except FleetConfigError as e:\n"
        "    print(e)\n"
        "    sys.exit(2)\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code, path], capture_output=True, text=True, timeout=60, check=False
    )


@pytest.mark.timeout(120)
def test_dev_zero_is_refused_without_reading_it() -> None:
    r = _in_a_small_process("/dev/zero")
    assert r.returncode == 2, r.stderr[-500:]
    assert r.stdout.strip() == "/dev/zero: expected a regular file (a fleet file), got a character device"


@pytest.mark.timeout(120)
def test_a_pipe_is_refused_without_waiting_for_a_writer(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    r = _in_a_small_process(str(fifo))
    assert r.returncode == 2, r.stderr[-500:]
    assert r.stdout.strip().endswith("expected a regular file (a fleet file), got a pipe")


@pytest.mark.timeout(120)
def test_a_large_file_is_refused_by_its_size(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    with big.open("w", encoding="utf-8") as f:
        f.write(_valid_text() + "network:\n  seed: [")
        f.write("0, " * (50_000_000 // 3))
        f.write("0]\n")
    r = _in_a_small_process(str(big))
    assert r.returncode == 2, r.stderr[-500:]
    size = big.stat().st_size
    assert r.stdout.strip() == (
        f"{big}: expected a fleet file of at most {MAX_FLEET_FILE_BYTES} bytes, got {size} bytes"
    )


def test_a_directory_is_refused(tmp_path: Path) -> None:
    assert "expected a regular file" in _load_error(tmp_path)


def test_a_file_of_the_limit_is_read(tmp_path: Path) -> None:
    path = tmp_path / "padded.yaml"
    text = _valid_text()
    path.write_text(text + "#" * (MAX_FLEET_FILE_BYTES - len(text) - 1) + "\n", encoding="utf-8")
    assert path.stat().st_size == MAX_FLEET_FILE_BYTES
    assert load_fleet(path).name == "tri"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    text=st.one_of(
        st.text(max_size=200),
        st.text(alphabet="[]{}:,-&*!|>'\"#%@ \n\tab01.e", max_size=300),
        st.builds(lambda t: _valid_text() + t, st.text(alphabet="[]{}:,-&*!?|>'\" \n01abe", max_size=200)),
    )
)
def test_fuzz_yaml_text_raises_only_fleet_config_error(text: str) -> None:
    try:
        _load_text(text, "fuzz.yaml")
    except FleetConfigError as e:
        assert str(e).startswith("fuzz.yaml") and "\n" not in str(e)


def test_every_problem_of_a_file_comes_with_its_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nrobots: []\nshape: {}\nrates:\n  control_hz: -1\n", encoding="utf-8")
    with pytest.raises(FleetConfigError) as e:
        load_fleet(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}:3: shape.slots: required (and 2 more: line 3: shape.edges: required; ")
    assert "line 5: rates.control_hz: expected a value > 0, got -1.0)" in msg
    assert [p for p, _ in e.value.problems] == ["shape.slots", "shape.edges", "rates.control_hz"]
