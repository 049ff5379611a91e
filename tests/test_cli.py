"""The command line as users meet it: subprocesses, one-line errors, exit code 2, no traceback."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from onboard.core.config import fleet_to_data, load_scenario

pytestmark = pytest.mark.timeout(60)
ONBOARD = [sys.executable, "-m", "onboard.cli"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*ONBOARD, *args], capture_output=True, text=True, timeout=30)


def assert_one_line_error(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("onboard: error:"), lines[0]
    assert needle in lines[0], lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""


def fleet_file(tmp_path: Path, edit: object = None, text: str | None = None) -> str:
    f = tmp_path / "fleet.yaml"
    if text is not None:
        f.write_text(text)
    else:
        data = fleet_to_data(load_scenario("paper-experiment"))
        if callable(edit):
            edit(data)
        f.write_text(yaml.safe_dump(data))
    return str(f)


def test_version_and_help() -> None:
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == "onboard 0.1.0"
    r = run("--help")
    assert r.returncode == 0
    for opt in (
        "--role",
        "--id",
        "--config",
        "--serial",
        "--baud",
        "--zenoh-config",
        "--record",
        "--log-format",
        "--check-config",
    ):
        assert opt in r.stdout


@pytest.mark.parametrize(
    "args,needle",
    [
        ((), "required: --role"),
        (("--role", "leader"), "required: --id"),
        (("--role", "boss", "--id", "0"), "argument --role: invalid choice"),
        (("--role", "leader", "--id", "x"), "argument --id: invalid int value"),
        (("--role", "leader", "--id", "0", "--baud", "-5"), "--baud"),
        (("--role", "leader", "--id", "0", "--log-format", "xml"), "--log-format"),
        (("--role", "leader", "--id", "0", "--frobnicate"), "unrecognized arguments: --frobnicate"),
        (("--role", "follower", "--id", "0"), "--role follower does not match"),
        (("--role", "leader", "--id", "2"), "robot 2 is the follower"),
        (("--role", "leader", "--id", "9"), "--id 9: no such robot"),
        (("--role", "leader", "--id", "0", "--config", "/no/such.yaml"), "/no/such.yaml: no such file"),
        (
            ("--role", "leader", "--id", "0", "--zenoh-config", "/no/such.json5"),
            "--zenoh-config /no/such.json5",
        ),
        (
            ("--role", "leader", "--id", "0", "--record", "/no/such/dir/x.jsonl"),
            "--record /no/such/dir/x.jsonl",
        ),
        (("--check-config", "/no/such.yaml"), "no such file"),
        (("--check-config", "x.yaml", "--id", "1"), "--check-config takes no other options"),
    ],
)
def test_command_line_errors(args: tuple[str, ...], needle: str) -> None:
    assert_one_line_error(run(*args), needle)


def _drop_robots(d: dict) -> None:  # type: ignore[type-arg]
    del d["robots"]


def _bad_pose(d: dict) -> None:  # type: ignore[type-arg]
    d["robots"][2]["initial_pose"] = [0.1, 0.2]


def _bad_rate(d: dict) -> None:  # type: ignore[type-arg]
    d["rates"]["control_hz"] = "fast"


def _two_leaders(d: dict) -> None:  # type: ignore[type-arg]
    d["robots"][1]["role"] = "leader"


def _unknown_key(d: dict) -> None:  # type: ignore[type-arg]
    d["zenoh"]["colour"] = "blue"


@pytest.mark.parametrize(
    "edit,needle",
    [
        (_drop_robots, "robots"),
        (_bad_pose, "robots[2].initial_pose"),
        (_bad_rate, "rates.control_hz"),
        (_two_leaders, "leader"),
        (_unknown_key, "colour"),
    ],
)
def test_fleet_file_errors(tmp_path: Path, edit: object, needle: str) -> None:
    f = fleet_file(tmp_path, edit)
    assert_one_line_error(run("--role", "leader", "--id", "0", "--config", f), needle)
    assert_one_line_error(run("--check-config", f), needle)


@pytest.mark.parametrize("text", ["robots: [\n  {id: 0", "just a string", "", "name: x\n\tbad: tab\n"])
def test_broken_yaml(tmp_path: Path, text: str) -> None:
    f = fleet_file(tmp_path, text=text)
    r = run("--check-config", f)
    assert_one_line_error(r, "fleet.yaml")


def test_recording_directory_from_the_fleet_file_must_exist(tmp_path: Path) -> None:
    def rec(d: dict) -> None:  # type: ignore[type-arg]
        d["recording"] = {"enabled": True, "directory": str(tmp_path / "missing")}

    f = fleet_file(tmp_path, rec)
    assert_one_line_error(run("--role", "leader", "--id", "0", "--config", f), "no such directory")


def test_check_config_summary(tmp_path: Path) -> None:
    f = fleet_file(tmp_path)
    r = run("--check-config", f)
    assert r.returncode == 0, r.stderr
    assert "fleet 'paper-experiment' is valid" in r.stdout
    assert "robot 3: follower, in-neighbours [1, 2]" in r.stdout
    assert "zenoh: client" in r.stdout
