"""Processor in the loop (hil_mock/qemu_stm32.py): the firmware's qemu build under QEMU with the mock's plant
behind its bridge. (Named after the module it drives; it also runs after tests/test_fleet.py, so that the
Python-mock fleet's lateness checks do not follow straight on the emulators' load.)

The paper's experiment with all four robots on firmware, the MCU watchdog against a frozen host, a schema
mismatch, and a reset of the emulated MCU (QEMU restarted). Marked ``hil`` like the other fleet tests (tens of
seconds each); skipped with the reason when QEMU or the ARM toolchain is missing (.ci/run installs both).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import tty
import warnings
from pathlib import Path
from typing import Any

import pytest
from hil_verdict import verdict_unless_the_host_failed
from paper_bounds import final_error_bound_m

import firmware_protocol as fp
from hil_mock.control_socket import send_control
from hil_mock.firmware import build, toolchain_missing
from hil_mock.qemu_stm32 import _FirmwareObserver, qemu_missing
from onboard.fleetfile import load_scenario

MISSING = toolchain_missing() or qemu_missing()
pytestmark = [
    pytest.mark.hil,
    pytest.mark.skipif(MISSING is not None, reason=f"{MISSING} (.ci/run installs it; in CI this test runs)"),
]
EXPERIMENT = load_scenario("paper-experiment")
SIDE_M = 0.9
QUIET_OTHER_CPU_PERCENT = 25.0
PIL_FLEET_CORES = 3  # the fleet's own 1.3-1.8 cores leave a 2-core host no headroom (docs/firmware.md)
four_boards = pytest.mark.skipif(
    (os.cpu_count() or 1) < PIL_FLEET_CORES and os.environ.get("PIL_FLEET") != "1",
    reason=f"four emulated boards beside the fleet need >= {PIL_FLEET_CORES} cores (docs/firmware.md)",
)


@pytest.fixture(scope="module")
def elf() -> Path:
    return build("qemu")


def _fleet(
    tmp_path: Path, *args: str, timeout_s: float, scenario: str = "paper-experiment"
) -> tuple[int, dict[str, Any], str]:
    out = tmp_path / "fleet.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil_mock.cli",
            "fleet",
            "--scenario",
            scenario,
            "--mcu",
            "qemu",
            "--json",
            str(out),
            "--run-dir",
            str(tmp_path / "run"),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    report = json.loads(out.read_text()) if out.exists() else {}
    return r.returncode, report, r.stderr


def _ran_to_the_end(r: dict[str, Any]) -> None:
    """No robot left RUNNING before the end of the run (the report's ``stopped_early``); else what stopped it,
    with each emulated board's late loop passes after the start (s from the start, ms)."""
    t0 = r["start_at_unix_s"]
    gaps = {
        rid: [(round(t - t0, 2), ms) for t, ms in m["loop_gaps"] or [] if t > t0]
        for rid, m in r["mocks"].items()
    }
    assert r["stopped_early"] is None, (r["stopped_early"], gaps, r["host"])


@four_boards
def test_paper_experiment_on_firmware(tmp_path: Path, elf: Path) -> None:
    rc, r, err = _fleet(tmp_path, timeout_s=400)
    assert r, err[-3000:]
    table = {
        rid: (rb["cpu_percent"], rb.get("qemu_cpu_percent"), rb["overruns"], rb["overruns_unexplained"])
        for rid, rb in r["robots"].items()
    }
    print(f"robot: (daemon cpu %, qemu cpu %, overruns, of them ours): {table}; host {r['host']}")
    for rid in r["robots"]:
        board = json.loads((tmp_path / "run" / f"mock{rid}.json").read_text())["board"]
        late = board["loop_gaps_over_50ms"]
        print(f"board {rid}: {late} passes of its loop 50 ms late, the longest {board['max_loop_gap_ms']} ms")
    assert rc == 0, (err[-3000:], r.get("processes"))
    for m in r["mocks"].values():
        assert m["mcu"] == "qemu" and m["qemu_cpu_percent"] is not None
    for robot in r["robots"].values():  # a safety check: whatever the host did
        assert not robot["torque_before_start"], robot
    with verdict_unless_the_host_failed(r):  # e.g. four boards beside the fleet did not fit this host's cores
        _ran_to_the_end(r)
        # the paper's claims on the true states, with the Python mock run's bounds (tests/test_fleet.py)
        assert r["funnel_held"], r["axes"]
        for key, edge in r["edges"].items():
            bound_m = final_error_bound_m(EXPERIMENT.shape.edges, key, SIDE_M)
            assert edge["final_error_m"] < bound_m, (key, edge)
            assert (
                edge["max_error_rotation_m"] is not None and edge["max_error_rotation_m"] < 0.05 * SIDE_M
            ), key
        assert r["leader_in_front"]
        assert r["max_wheel_torque_nm"] > 0.0  # the torque did reach the wheels, through the firmware's duty
    other = r["host"]["other_cpu_percent"]
    for rid, robot in r["robots"].items():
        # Reported, not asserted, as in the Python-mock fleet's test (tests/test_fleet.py): overruns are a
        # timing figure of a shared 2-vCPU host (bench/bench_fleet.py measures them); the claims above hold.
        if other is not None and other < QUIET_OTHER_CPU_PERCENT:
            if robot["overruns_unexplained"]:
                note = f"robot {rid}: {robot['overruns_unexplained']} own overrun(s) on a quiet host"
                warnings.warn(f"{note}: {robot['overrun_events']} {r['host']}", stacklevel=1)
        else:
            warnings.warn(f"not a quiet host: {r['host']}", stacklevel=1)


PIL_MARGIN = 3.0
"""The two-board fleet's timeouts are this many times the robot's (command watchdog 300 ms, link 0.6 s,
neighbours 1.5 s). Its purpose is the firmware's path end to end (the daemon's torque reaching the wheels only
through the firmware's duty), not the timeouts: those are the Python-mock fleet's (tests/test_fleet.py) and
the firmware watchdog test's below. The emulated boards share two virtual cores with their daemons, and the
chain pty, mock, socket, QEMU runs late whenever the host does: in the project's CI (a virtual machine with
22.5 % of its CPU stolen by the hypervisor) the 100 ms firmware watchdog tripped 11 s into the run; here,
beside one busy process, a neighbour state once took 503 ms (> 0.5 s)."""


def _two_robot_fleet(tmp_path: Path, **overrides: dict[str, Any]) -> Path:
    """The paper's experiment cut to the leader and robot 1 (edge (0, 1)): two emulated boards fit on two
    cores beside their daemons, where four do not; timeouts widened by ``PIL_MARGIN``; ``overrides``:
    sections' keys to change."""
    import yaml

    from onboard.core.config import fleet_to_data

    data = fleet_to_data(EXPERIMENT)
    data["name"] = "pil-two"
    data["robots"] = [r for r in data["robots"] if r["id"] in (0, 1)]
    data["shape"]["slots"] = {k: v for k, v in data["shape"]["slots"].items() if int(k) in (0, 1)}
    data["shape"]["edges"] = [e for e in data["shape"]["edges"] if tuple(e) == (0, 1)]
    data["serial"]["watchdog_ms"] = round(data["serial"]["watchdog_ms"] * PIL_MARGIN)
    for key in ("link_timeout_s", "neighbour_timeout_s"):
        data["failsafe"][key] = data["failsafe"][key] * PIL_MARGIN
    for section, values in overrides.items():
        data[section] = {**data[section], **values}
    path = tmp_path / "pil-two.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_two_robots_of_the_paper_experiment_on_firmware(tmp_path: Path, elf: Path) -> None:
    """The daemons' torques reach the wheels only through the firmware (its PWM duty and the motor model),
    for the leader and a follower: the follower holds its funnel and its edge while the pair turns."""
    rc, r, err = _fleet(tmp_path, "--duration", "30", timeout_s=300, scenario=str(_two_robot_fleet(tmp_path)))
    assert r, err[-3000:]
    table = {
        rid: (rb["cpu_percent"], rb.get("qemu_cpu_percent"), rb["overruns"])
        for rid, rb in r["robots"].items()
    }
    print(f"robot: (daemon cpu %, qemu cpu %, overruns): {table}; host {r['host']}")
    assert rc == 0, (err[-3000:], r.get("processes"))
    for m in r["mocks"].values():
        assert m["mcu"] == "qemu" and m["qemu_cpu_percent"] is not None
    for rid, robot in r["robots"].items():  # a safety check: whatever the host did
        assert not robot["torque_before_start"], rid
    with verdict_unless_the_host_failed(r):
        _ran_to_the_end(r)
        assert r["funnel_held"], r["axes"]
        (edge,) = r["edges"].values()
        assert edge["final_error_m"] < 0.03 * SIDE_M, edge
        assert edge["max_error_rotation_m"] is not None and edge["max_error_rotation_m"] < 0.05 * SIDE_M, edge
        assert r["leader_in_front"] and r["max_wheel_torque_nm"] > 0.0


_HOST = textwrap.dedent(
    """
    import os, sys, time, tty
    import firmware_protocol as fp
    fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    enc = fp.Encoder()
    os.write(fd, enc.encode(fp.Hello(protocol_version=fp.PROTOCOL_VERSION, firmware_id=0,
                                     schema_hash=fp.SCHEMA_HASH)))
    time.sleep(0.3)
    os.write(fd, enc.encode(fp.Arm()))
    print("armed", flush=True)
    while True:  # the daemon's 100 Hz commands, forever (the test freezes this process)
        os.write(fd, enc.encode(fp.TorqueCommand(torque_mnm=(300, 300, 300, 300), enable=True)))
        time.sleep(0.01)
    """
)


def _board(tmp_path: Path, elf: Path, *args: str) -> tuple[subprocess.Popen[str], str, str]:
    ctl = str(tmp_path / "board.sock")
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil_mock.cli",
            "stm32",
            "--firmware",
            str(elf),
            "--id",
            "1",
            "--control",
            ctl,
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=open(tmp_path / "board.log", "w"),  # noqa: SIM115 (closed with the process)
        text=True,
    )
    assert p.stdout is not None
    dev = p.stdout.readline().strip()
    assert dev, (tmp_path / "board.log").read_text()
    return p, dev, ctl


def _wait(ctl: str, pred: Any, timeout_s: float) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    st = send_control(ctl, {"status": True})
    while not pred(st) and time.monotonic() < end:
        time.sleep(0.02)
        st = send_control(ctl, {"status": True})
    return st


def test_mcu_watchdog_zeroes_duty_when_the_host_freezes_and_stays_disarmed(tmp_path: Path, elf: Path) -> None:
    board, dev, ctl = _board(tmp_path, elf)
    script = tmp_path / "host.py"
    script.write_text(_HOST)
    host = subprocess.Popen([sys.executable, str(script), dev], stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout is not None and host.stdout.readline().strip() == "armed"
        st = _wait(ctl, lambda s: s["drivers_enabled"] and any(s["duty"]), 5.0)
        assert st["armed"] and st["drivers_enabled"] and any(st["duty"]), st
        assert any(t > 0 for t in st["wheel_torque_nm"]), st
        assert st["link_by"] == "file", st  # the commands came by link.bin (the default route)
        assert st["tx_by"] == "fifo", st  # and the firmware's frames by its FIFOs
        host.send_signal(signal.SIGSTOP)  # the daemon frozen
        frozen_at = time.monotonic()
        st = _wait(ctl, lambda s: not s["drivers_enabled"], 5.0)
        print(f"duty zero seen {1e3 * (time.monotonic() - frozen_at):.0f} ms after SIGSTOP (watchdog 100 ms)")
        assert not st["drivers_enabled"] and not any(st["duty"]) and st["wheel_torque_nm"] == [0.0] * 4, st
        st = _wait(ctl, lambda s: "watchdog" in s["faults"], 2.0)
        assert "watchdog" in st["faults"] and not st["armed"], st
        host.send_signal(signal.SIGCONT)  # commands again, but no Arm: the motors stay off
        time.sleep(1.0)
        st = send_control(ctl, {"status": True})
        assert st["last_command"] is not None and st["last_command"]["enable"], st
        assert not st["armed"] and not st["drivers_enabled"] and not any(st["duty"]), st
    finally:
        host.kill()
        host.wait()
        board.send_signal(signal.SIGTERM)
        board.wait(10)
    assert board.returncode == 0


def _read_until(fd: int, dec: fp.Decoder, want: type[fp.Message], timeout_s: float) -> list[fp.Message]:
    out: list[fp.Message] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not any(isinstance(m, want) for m in out):
        try:
            out += dec.feed(os.read(fd, 4096))
        except BlockingIOError:
            time.sleep(0.005)
    return out


def test_schema_hash_mismatch_refuses_to_arm(tmp_path: Path, elf: Path) -> None:
    """On the old routes (every byte of the link on USART1), which this test keeps covered."""
    board, dev, ctl = _board(tmp_path, elf, "--link-by", "uart", "--tx-by", "uart")
    fd = os.open(dev, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        os.set_blocking(fd, False)
        enc, dec = fp.Encoder(), fp.Decoder()
        bad = fp.SCHEMA_HASH ^ 0x1
        os.write(
            fd, enc.encode(fp.Hello(protocol_version=fp.PROTOCOL_VERSION, firmware_id=0, schema_hash=bad))
        )
        msgs = _read_until(fd, dec, fp.FaultReport, 3.0)
        hellos = [m for m in msgs if isinstance(m, fp.Hello)]
        assert hellos and hellos[0].schema_hash == fp.SCHEMA_HASH  # the firmware says what it is
        reports = [m for m in msgs if isinstance(m, fp.FaultReport)]
        assert reports and reports[0].fault == fp.FAULT_VERSION and reports[0].detail == bad
        os.write(fd, enc.encode(fp.Arm()))
        acks = [m for m in _read_until(fd, dec, fp.Ack, 2.0) if isinstance(m, fp.Ack)]
        assert acks and acks[0].status == fp.ACK_REFUSED_VERSION
        for _ in range(20):
            os.write(fd, enc.encode(fp.TorqueCommand(torque_mnm=(500, 500, 500, 500), enable=True)))
            time.sleep(0.01)
        st = send_control(ctl, {"status": True})
        assert not st["armed"] and not st["drivers_enabled"] and "version" in st["faults"], st
        assert st["link_by"] == "uart" and st["tx_by"] == "uart", st
    finally:
        os.close(fd)
        board.send_signal(signal.SIGTERM)
        board.wait(10)


def test_qemu_restart_is_noticed_and_the_robot_rearms_only_on_command(tmp_path: Path, elf: Path) -> None:
    """QEMU restarted 4 s into the run (the MCU's reset): the daemon notices (the link goes quiet while QEMU
    starts, or the handshake is forgotten) and stops, and the board is not armed again until the operator's
    next start command (at 9 s, for 4 s later): then the daemon goes through the handshake, the Config and the
    calibration again (the robot stands still: the plant has friction), the board is armed and the robot
    runs. On the two-robot fleet (it fits on two cores)."""
    start_delay_s, again_s = 4.0, 9.0
    fleet = _two_robot_fleet(
        tmp_path,
        plant={"rolling_resistance": 0.02, "drag_n_per_mps": 1.0, "yaw_drag_nm_per_radps": 0.01},
        failsafe={"start_delay_s": start_delay_s},
    )
    _rc, report, err = _fleet(
        tmp_path,
        "--duration",
        "18",
        "--fault",
        '1@4:{"reset": true}',
        "--start-again",
        str(again_s),
        timeout_s=240,
        scenario=str(fleet),
    )
    run = tmp_path / "run"
    assert (run / "daemon1.log").exists(), err[-3000:]
    journal = [json.loads(ln) for ln in (run / "daemon1.log").read_text().splitlines() if ln.startswith("{")]
    board_log = [json.loads(ln) for ln in (run / "mock1.log").read_text().splitlines() if ln.startswith("{")]
    reset_wall = next(j["wall_s"] for j in board_log if j.get("event") == "reset")
    after = [
        (j["dst"], j["cause"])
        for j in journal
        if j.get("event") == "transition" and j["at_unix_s"] > reset_wall
    ]
    before = [
        (j["dst"], j["cause"])
        for j in journal
        if j.get("event") == "transition" and j["at_unix_s"] <= reset_wall
    ]
    assert before and before[-1][0] == "RUNNING", f"the run was not running at the reset: {before[-2:]}"
    # noticed (the link lost, or the handshake forgotten), and a controlled stop
    assert after and after[0][0] in ("LINK", "STOPPING"), after
    assert "handshake" in after[0][1] or "link" in after[0][1], after
    dst = [d for d, _ in after]
    i = dst.index("STOPPED")
    # nothing until the new start; then the handshake, the Config and the calibration again, and RUNNING
    assert dst[i + 1 : i + 5] == ["LINK", "CALIBRATE", "READY", "RUNNING"], after
    assert "restart: new start command" in after[i + 1][1], after[i + 1]
    summary = json.loads((run / "mock1.json").read_text())
    assert summary["board"]["resets"] == 1 and summary["board"]["starts"] == 2, summary["board"]
    (again,) = [e for e in report["events"] if e["event"] == "start" and "t_s" in e]
    rows = [json.loads(ln) for ln in (run / "truth1.jsonl").read_text().splitlines()[1:]]
    between = [row for row in rows if reset_wall + 0.5 < row[0] < again["at_unix_s"] - 1.0]
    assert between and all(row[7] == 0 for row in between), "armed again before the start command"
    assert all(tau == 0.0 for row in between for tau in row[6]), "torque after the reset"
    end = report["start_at_unix_s"] + 18.0  # the run's end: the runner's stop disarms every board
    driven = [row for row in rows if again["at_unix_s"] + 0.5 < row[0] < end - 0.5]
    assert driven and all(row[7] == 1 for row in driven), "not armed again after the new start"
    assert any(tau != 0.0 for row in driven for tau in row[6]), "no torque after the new start"


def test_the_firmware_observer_skips_only_the_frame_check() -> None:
    """The shell observes the firmware's frames (from QEMU's FIFOs: nothing lost or corrupted) without their
    CRC-32C: a frame whose check bytes are wrong still decodes; bad framing and a wrong length do not."""
    tlm = fp.Telemetry(
        mcu_time_us=7,
        encoder_counts=(1, -2, 3, -4),
        gyro_raw=(5, 6, 7),
        accel_raw=(-8, 9, 10),
        status=fp.STATUS_ARMED,
        faults=0,
        last_cmd_seq=11,
    )
    frame = fp.Encoder().encode(tlm)
    raw = fp.cobs_decode(frame.strip(b"\x00"))
    assert raw is not None
    bad_check = b"\x00" + fp.cobs_encode(raw[:-4] + bytes(4)) + b"\x00"
    strict, observer = fp.Decoder(), _FirmwareObserver()
    assert strict.feed(frame) == observer.feed(frame) == [tlm]
    assert strict.feed(bad_check) == [] and strict.counters.crc_errors == 1
    assert observer.feed(bad_check) == [tlm]
    wrong_len = b"\x00" + fp.cobs_encode(raw[:2] + bytes((raw[2] - 1,)) + raw[3:]) + b"\x00"
    assert observer.feed(wrong_len) == [] and observer.counters.length_errors == 1
    assert observer.feed(b"\x00\x05\x01\x00") == []
