"""The command line as users meet it: subprocesses, one-line errors, exit code 2, no traceback."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from onboard.core.config import fleet_to_data
from onboard.fleetfile import load_scenario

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
        (("--role", "leader", "--id", "0", "--baud", "0"), "--baud: expected an integer in [50, 4000000]"),
        (
            ("--role", "leader", "--id", "0", "--baud", "4000001"),
            "--baud: expected an integer in [50, 4000000]",
        ),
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


def _torque(nm: float) -> object:
    def edit(d: dict) -> None:  # type: ignore[type-arg]
        d["controller"]["torque_limit_nm"] = nm

    return edit


def _watchdog_5000(d: dict) -> None:  # type: ignore[type-arg]
    d["serial"]["watchdog_ms"] = 5000


def _telemetry_1500(d: dict) -> None:  # type: ignore[type-arg]
    d["rates"]["telemetry_hz"] = 1500
    d["rates"]["physics_hz"] = 2000


@pytest.mark.parametrize(
    "edit,needle",
    [
        (_drop_robots, "robots"),
        (_bad_pose, "robots[2].initial_pose"),
        (_bad_rate, "rates.control_hz"),
        (_two_leaders, "leader"),
        (_unknown_key, "colour"),
        # what the motor board would refuse fails the check (70 N·m gave a traceback at run time)
        (_torque(70), "controller.torque_limit_nm: expected 0.001..32.767 N·m"),
        (_torque(40), "controller.torque_limit_nm: expected 0.001..32.767 N·m"),
        (
            _watchdog_5000,
            "serial.watchdog_ms: expected 10..1000 ms (the motor board's Config range), got 5000",
        ),
        (_telemetry_1500, "rates.telemetry_hz: expected 1..1000 Hz"),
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


# --- hostile fleet files, in every command that loads one (one line, never a traceback) -------------------


def _hostile_files(tmp_path: Path) -> dict[str, str]:
    good = yaml.safe_dump(fleet_to_data(load_scenario("paper-experiment")))
    files = {
        "nested": "name: " + "[" * 100_000 + "]" * 100_000 + "\n",  # RecursionError
        "401 digits": good + "duration_s: 1" + "0" * 400 + "\n",  # OverflowError
        "5000 digits": "name: " + "9" * 5000 + "\n",  # ValueError
        "large": good + "#" * 400_000 + "\n",  # refused by its size (50 MB took > 20 s, > 3.8 GB)
    }
    out = {}
    for name, text in files.items():
        f = tmp_path / f"{name.replace(' ', '-')}.yaml"
        f.write_text(text)
        out[name] = str(f)
    out["/dev/zero"] = "/dev/zero"  # was read until MemoryError
    return out


def _limited() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))  # bounded memory (zenoh reserves ~1 GiB)


FLEET_COMMANDS: dict[str, list[str]] = {
    "onboard --check-config": ["onboard.cli", "--check-config", "{f}"],
    "onboard": ["onboard.cli", "--role", "leader", "--id", "0", "--config", "{f}"],
    "onboard-ctl": ["onboard.ctl", "--config", "{f}", "--timeout", "1", "status"],
    "onboard-router": ["onboard.router", "--config", "{f}"],
    "onboard-deploy": [
        "deploy.provision",
        "render",
        "--fleet",
        "{f}",
        "--inventory",
        "i",
        "--pki",
        "p",
        "--root",
        "r",
    ],
    "onboard-certs": ["deploy.certs", "--fleet", "{f}", "--out", "{tmp}/pki"],
    "hil-mock sim": ["hil_mock.cli", "sim", "--scenario", "{f}"],
    "hil-mock fleet": ["hil_mock.cli", "fleet", "--scenario", "{f}"],
    "hil-mock matrix": ["hil_mock.cli", "matrix", "--scenarios", "{f}"],
    "hil-mock stm32": ["hil_mock.cli", "stm32", "--config", "{f}", "--id", "0"],
}
CASES = [("onboard --check-config", k) for k in ("nested", "401 digits", "5000 digits", "large", "/dev/zero")]
CASES += [(cmd, k) for cmd in list(FLEET_COMMANDS)[1:] for k in ("nested", "/dev/zero")]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("command", "kind"), CASES, ids=[f"{c}:{k}" for c, k in CASES])
def test_hostile_fleet_file_is_one_line_in_every_command(tmp_path: Path, command: str, kind: str) -> None:
    path = _hostile_files(tmp_path)[kind]
    argv = [a.format(f=path, tmp=tmp_path) for a in FLEET_COMMANDS[command]]
    r = subprocess.run(
        [sys.executable, "-m", *argv], capture_output=True, text=True, timeout=60, preexec_fn=_limited
    )
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) < 400, r.stderr[-500:]
    assert path in lines[0] and "Traceback" not in r.stderr


def test_every_command_says_its_version() -> None:
    from onboard import __version__

    for module, prog in (
        ("onboard.cli", "onboard"),
        ("onboard.router", "onboard-router"),
        ("onboard.ctl", "onboard-ctl"),
        ("deploy.provision", "onboard-deploy"),
        ("deploy.certs", "onboard-certs"),
        ("hil_mock.cli", "hil-mock"),
    ):
        code = f"import sys, {module} as m; sys.argv[0] = {prog!r}; sys.exit(m.main(['--version']))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.strip() == f"{prog} {__version__}", (prog, r.stdout, r.stderr)


def test_help_texts_have_no_source_markup() -> None:
    """The subcommands' descriptions are their module docstrings: the backticks of the source and a
    doubled per cent sign (a description is not %-formatted) do not belong on a terminal."""
    for sub in ("fleet", "faults", "netproxy", "stm32", "matrix", "sim", "plot"):
        r = subprocess.run(
            [sys.executable, "-m", "hil_mock.cli", sub, "--help"], capture_output=True, text=True, timeout=60
        )
        assert r.returncode == 0 and r.stdout, sub
        assert "`" not in r.stdout and "%%" not in r.stdout, (
            sub,
            [ln for ln in r.stdout.splitlines() if "`" in ln or "%%" in ln],
        )


def test_one_fleet_flag_in_every_command_with_the_old_ones_as_aliases() -> None:
    import onboard.cli
    import onboard.ctl
    import onboard.router
    from hil_mock.cli import build_parser as hil_parser

    for parser, dest, extra in (
        (onboard.cli.build_parser(), "config", []),
        (onboard.ctl.build_parser(), "config", ["status"]),
        (onboard.router.build_parser(), "config", []),
    ):
        for flag in ("--fleet", "--config"):
            assert getattr(parser.parse_args([flag, "wedge-5", *extra]), dest) == "wedge-5", (
                parser.prog,
                flag,
            )
    for sub in ("fleet", "sim", "plot", "stm32"):
        extra = {"plot": ["--trace", "t.jsonl", "--out", "o"], "stm32": ["--id", "1"]}.get(sub, [])
        for flag in ("--fleet", "--scenario"):
            assert hil_parser().parse_args([sub, flag, "wedge-5", *extra]).scenario == "wedge-5", (sub, flag)
    # and a shipped scenario's name is a fleet for the daemon's commands too, not only a file
    assert onboard.cli.load_fleet_or_exit("wedge-5").name == load_scenario("wedge-5").name
