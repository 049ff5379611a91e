"""onboard/bringup.py: ``onboard bringup`` against the mock STM32 (``hil-mock stm32 --lifted``) on a
pseudo-terminal, with and without the mock's wiring faults. The robot is put "on the floor" when the command
asks for it: the test switches the mock's ``lifted`` off through its control socket and presses Enter.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil_mock.control_socket import send_control
from onboard.core.config import fleet_to_data
from onboard.fleetfile import load_scenario

ROBOT = 2
MOCK = [sys.executable, "-m", "hil_mock.stm32_cli", "stm32"]
BRINGUP = [sys.executable, "-m", "onboard.cli", "bringup"]


@contextmanager
def mock(tmp_path: Path, *flags: str) -> Iterator[tuple[str, str]]:
    """A mock STM32 for robot 2 with its wheels lifted; yields (device link, control socket)."""
    link, sock = str(tmp_path / "tty"), str(tmp_path / "ctl.sock")
    for p in (link, sock):
        if os.path.lexists(p):
            os.unlink(p)
    m = subprocess.Popen(
        [*MOCK, "--id", str(ROBOT), "--link", link, "--control", sock, "--lifted", *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert m.stdout is not None and m.stdout.readline().strip() == link
        yield link, sock
    finally:
        m.terminate()
        m.wait(10)


def bringup(link: str, sock: str, *args: str, fleet: str = "paper-experiment") -> tuple[int, str, str]:
    """Run ``onboard bringup``; put the robot on the floor when it asks. (exit code, stdout, stderr)"""
    cmd = [sys.executable, "-m", "onboard.cli", "bringup", "--id", str(ROBOT), "--port", link]
    p = subprocess.Popen(
        [*cmd, "--fleet", fleet, "--i-have-lifted-the-wheels", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None and p.stdin is not None
    out = []
    try:
        for line in p.stdout:
            out.append(line)
            if line.startswith(f"Put robot {ROBOT} down on the floor"):
                send_control(sock, {"lifted": False})
                p.stdin.write("\n")
                p.stdin.flush()
        rc = p.wait(30)
        assert p.stderr is not None
        return rc, "".join(out), p.stderr.read()
    finally:
        p.kill()
        p.communicate()


def rows(stdout: str) -> dict[str, str]:
    """check -> PASS/FAIL/SKIP from the printed table."""
    out = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.split(" | ")]
        if len(cells) == 4 and cells[3] in ("PASS", "FAIL", "SKIP"):
            out[cells[0]] = cells[3]
    return out


def apply_snippet(stdout: str, tmp_path: Path) -> str:
    """Write the paper-experiment fleet with the printed snippet merged into robot 2's entry."""
    text = stdout[stdout.index("robots:\n") :]
    snippet = yaml.safe_load(text[: text.index("\n\n")])
    (entry,) = snippet["robots"]
    data: Any = fleet_to_data(load_scenario("paper-experiment"))
    for r in data["robots"]:
        if r["id"] == entry["id"]:
            r["wiring"] = entry["wiring"]
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return str(path)


def test_it_refuses_to_run_unless_the_wheels_are_lifted() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "onboard.cli", "bringup", "--id", "2"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "--i-have-lifted-the-wheels" in r.stderr, r.stderr


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--id", "9"], "--id 9: no such robot"),
        (["--id", "2", "--torque", "0.9"], "--torque: expected N·m in (0, 0.5], got 0.9"),
        (["--id", "2", "--baud", "3"], "argument --baud: expected an integer in"),
        (["--id", "2", "--fleet", "nowhere.yaml"], "nowhere.yaml: no such file"),
    ],
)
def test_user_errors_are_one_line_exit_2(args: list[str], expected: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "onboard.cli", "bringup", *args, "--i-have-lifted-the-wheels"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and r.stderr.startswith("onboard bringup: ") and expected in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1


@pytest.mark.hil
def test_no_board_is_one_line_exit_1(tmp_path: Path) -> None:
    r = subprocess.run(
        [*BRINGUP, "--id", "2", "--port", str(tmp_path / "none"), "--i-have-lifted-the-wheels"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 1 and "the link did not open" in r.stderr and "board disarmed" in r.stderr, (
        r.stderr
    )
    assert r.stderr.count("\n") == 1


@pytest.mark.hil
def test_a_correctly_wired_board_passes_every_check(tmp_path: Path) -> None:
    with mock(tmp_path) as (link, sock):
        rc, out, err = bringup(link, sock)
        status = send_control(sock, {"status": True})
    checks = rows(out)
    assert rc == 0, out + err
    assert len(checks) == 15 and set(checks.values()) == {"PASS"}, checks
    assert "all checks passed" in out and "The fix" not in out
    assert not status["armed"] and status["torque_mnm"] == [0, 0, 0, 0] and status["watchdog_trips"] == 0


@pytest.mark.hil
@pytest.mark.parametrize(
    ("flags", "failing", "fixed"),
    [
        (["--flip-motor", "0"], "FL forward pulse, on the floor: yaw", "motor_sign: [-1, 1, 1, 1]"),
        (["--flip-encoder", "2"], "FR forward pulse, lifted: its encoder", "encoder_sign: [1, 1, -1, 1]"),
        (["--imu-axes=+x-y-z"], "IMU at rest: gravity", 'imu_axes: "+x-y-z"'),
    ],
)
def test_a_wiring_fault_is_found_and_the_snippet_fixes_it(
    tmp_path: Path, flags: list[str], failing: str, fixed: str
) -> None:
    with mock(tmp_path, *flags) as (link, sock):
        rc, out, err = bringup(link, sock)
    assert rc == 1 and rows(out)[failing] == "FAIL", out + err
    assert fixed in out, out
    fleet = apply_snippet(out, tmp_path)
    with mock(tmp_path, *flags) as (link, sock):
        rc, out, err = bringup(link, sock, fleet=fleet)
    assert rc == 0 and set(rows(out).values()) == {"PASS"}, out + err


@pytest.mark.hil
def test_lifted_only_says_what_it_cannot_decide(tmp_path: Path) -> None:
    with mock(tmp_path, "--flip-encoder", "1") as (link, sock):
        rc, out, _ = bringup(link, sock, "--no-floor")
    checks = rows(out)
    assert rc == 1 and checks["RL forward pulse, lifted: its encoder"] == "FAIL"
    assert list(checks.values()).count("SKIP") == 6 and "Put robot" not in out
    assert "RL: its motor or its encoder is reversed" in out and "The fix" not in out


@pytest.mark.hil
def test_ctrl_c_leaves_zero_torque_and_a_disarmed_board(tmp_path: Path) -> None:
    with mock(tmp_path) as (link, sock):
        p = subprocess.Popen(
            [*BRINGUP, "--id", str(ROBOT), "--port", link, "--i-have-lifted-the-wheels", "--no-floor"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert p.stdout is not None
            for line in p.stdout:
                if "lifted: rear-left forward" in line:
                    break
            time.sleep(0.2)  # inside the pulse: the board armed with torque on a wheel
            assert send_control(sock, {"status": True})["armed"]
            p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=10)
            status = send_control(sock, {"status": True})
        finally:
            p.kill()
            p.communicate()
    assert p.returncode == 1 and err.strip() == "onboard bringup: stopped (torque zero, board disarmed)", err
    # disarmed by the command's Disarm, not by the board's watchdog after the command went quiet
    assert not status["armed"] and status["torque_mnm"] == [0, 0, 0, 0] and status["watchdog_trips"] == 0
