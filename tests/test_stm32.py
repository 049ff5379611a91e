"""The mock STM32: firmware behaviour (sans-I/O), throttled pseudo-terminal, the board over a real pty,
its fault switches and its command line."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from firmware_protocol import (
    ACK_OK,
    ACK_REFUSED_FAULT,
    FAULT_OVERCURRENT,
    FAULT_WATCHDOG,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    STATUS_ARMED,
    STATUS_ENABLED,
    STATUS_HELLO_OK,
    Ack,
    Arm,
    Config,
    Decoder,
    Disarm,
    Encoder,
    FaultReport,
    Hello,
    Message,
    Telemetry,
    TorqueCommand,
)
from hil_mock.control_socket import send_control
from hil_mock.pty_throttle import ThrottledPty, TokenBucket
from hil_mock.stm32 import FaultSwitches, MockOptions, MockStm32, impair
from onboard.core.model import WheelTorques
from onboard.fleetfile import load_scenario

HELLO = Hello(protocol_version=PROTOCOL_VERSION, firmware_id=0x1234, schema_hash=SCHEMA_HASH)


# ----------------------------------------------------------------------------------------------------------
# Fault switches (the MCU's session logic is firmware_protocol.mcu, tested with the C module it mirrors)


def test_impair_statistics() -> None:
    import random

    rng = random.Random(1)
    data = bytes(range(256)) * 200
    out, dropped, corrupted = impair(data, 0.1, 0.0, rng)
    assert len(out) == len(data) - dropped and 0.08 < dropped / len(data) < 0.12
    out, dropped, corrupted = impair(data, 0.0, 0.05, rng)
    assert len(out) == len(data) and sum(a != b for a, b in zip(out, data, strict=True)) == corrupted
    assert 0.04 < corrupted / len(data) < 0.06
    assert impair(data, 0.0, 0.0, rng) == (data, 0, 0)


def test_fault_switches_validate() -> None:
    f = FaultSwitches()
    f.update({"tx_drop": 0.5, "silent": True})
    assert f.tx_drop == 0.5 and f.silent
    with pytest.raises(ValueError):
        f.update({"rx_drop": 0.1, "tx_drop": 2})
    assert f.rx_drop == 0.0  # all or nothing
    with pytest.raises(ValueError):
        f.update({"silent": "yes"})
    with pytest.raises(ValueError):
        f.update({"nonsense": 1})


# ----------------------------------------------------------------------------------------------------------
# The throttled pseudo-terminal


def test_token_bucket_rate() -> None:
    b = TokenBucket(1000.0, 10)
    assert b.available(0.0) == 10
    b.take(10)
    assert b.available(0.005) == 5
    assert b.time_until(10, 0.005) == pytest.approx(0.005)
    assert b.available(100.0) == 10  # capped at the burst


def _read_slave(path: str, n: int, timeout_s: float) -> tuple[bytes, float]:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    t0 = time.monotonic()
    buf = b""
    try:
        while len(buf) < n and time.monotonic() - t0 < timeout_s:
            buf += os.read(fd, 65536)
    finally:
        os.close(fd)
    return buf, time.monotonic() - t0


def test_pty_is_throttled_to_the_baud_rate(tmp_path: Path) -> None:
    link = str(tmp_path / "dev")
    p = ThrottledPty(115200, link)
    try:
        n = 5760  # 0.5 s at 115200 baud (11 520 bytes/s)
        result: list[tuple[bytes, float]] = []
        reader = threading.Thread(target=lambda: result.append(_read_slave(link, n, 5.0)))
        reader.start()
        time.sleep(0.05)
        payload = bytes((i * 7) & 0xFF for i in range(n))
        p.write(payload)
        t0 = time.monotonic()
        while p.tx_queued and time.monotonic() - t0 < 5.0:
            now = time.monotonic()
            p.pump(now)
            d = p.next_deadline(now)
            time.sleep(max(0.0, (d or now + 0.001) - now))
        reader.join()
        data, _ = result[0]
        elapsed = time.monotonic() - t0
        assert data == payload
        # 0.5 s on the wire: never faster; the upper bound only catches a stuck pump
        assert 0.45 < elapsed < 2.5, elapsed
    finally:
        p.close()
    assert not os.path.lexists(link)


def test_pty_unplug_is_seen_by_the_host_and_the_link_follows_the_replug(tmp_path: Path) -> None:
    link = str(tmp_path / "dev")
    p = ThrottledPty(1_000_000, link)
    try:
        first = os.readlink(link)
        host = serial.Serial(link, 1_000_000, timeout=0.05)
        p.write(b"abc")
        p.pump(time.monotonic())
        assert host.read(3) == b"abc"
        p.unplug()
        with pytest.raises(serial.SerialException):
            host.read(1)
        host.close()
        assert os.path.lexists(link)  # the link stays; it points nowhere useful until the replug
        p.plug()
        assert os.readlink(link) == p.device and p.device is not None
        host = serial.Serial(link, 1_000_000, timeout=0.05)
        host.write(b"xyz")
        time.sleep(0.02)
        p.read_ready()
        assert p.pump(time.monotonic()) == b"xyz"
        host.close()
        del first
    finally:
        p.close()


def test_pty_survives_the_host_closing_and_reopening(tmp_path: Path) -> None:
    link = str(tmp_path / "dev")
    p = ThrottledPty(1_000_000, link)
    try:
        for k in range(3):
            host = serial.Serial(link, 1_000_000, timeout=0.05)
            host.write(b"%d" % k)
            time.sleep(0.02)
            assert p.read_ready()
            assert p.pump(time.monotonic()) == b"%d" % k
            host.close()
    finally:
        p.close()


# ----------------------------------------------------------------------------------------------------------
# The board over a real pseudo-terminal


class Host:
    """A minimal host side for the tests: pyserial + the codec."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 1_000_000, timeout=0)
        self.enc = Encoder()
        self.dec = Decoder()

    def send(self, *msgs: Message) -> None:
        self.port.write(b"".join(self.enc.encode(m) for m in msgs))

    def read(self, seconds: float) -> list[Message]:
        out: list[Message] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            out += self.dec.feed(self.port.read(65536))
            time.sleep(0.002)
        return out

    def close(self) -> None:
        self.port.close()


@pytest.fixture()
def board(tmp_path: Path) -> Iterator[MockStm32]:
    cfg = load_scenario("paper-experiment")
    b = MockStm32(
        cfg,
        MockOptions(
            robot_id=1,
            link=str(tmp_path / "tty"),
            trace=str(tmp_path / "trace.jsonl"),
            summary=str(tmp_path / "summary.json"),
            control=str(tmp_path / "ctl.sock"),
        ),
    )
    th = threading.Thread(target=b.run, daemon=True)
    th.start()
    yield b
    b.stop()
    th.join(5)
    assert not th.is_alive()


def _telemetry(msgs: list[Message]) -> list[Telemetry]:
    return [m for m in msgs if isinstance(m, Telemetry)]


def test_board_drives_its_plant_and_reports_at_the_telemetry_rate(board: MockStm32, tmp_path: Path) -> None:
    host = Host(str(tmp_path / "tty"))
    try:
        host.send(HELLO, TorqueCommand.from_nm((0.5, 0.5, 0.5, 0.5), True))
        host.read(0.05)
        assert board.plant.applied_torques == WheelTorques.zero()  # not armed: no torque
        assert board.counters.commands == 1
        host.send(Config(watchdog_ms=100, torque_limit_mnm=2000, telemetry_hz=200), Arm())
        first = host.read(0.05)
        assert [m.status for m in first if isinstance(m, Ack)] == [ACK_OK, ACK_OK]
        tel = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            host.send(TorqueCommand.from_nm((0.5, 0.5, 0.5, 0.5), True))
            tel += _telemetry(host.read(0.01))
        assert 170 <= len(tel) <= 215, len(tel)
        dt = [(b.mcu_time_us - a.mcu_time_us) for a, b in itertools.pairwise(tel)]
        assert abs(sum(dt) / len(dt) - 5000) < 250  # a timer interrupt is exact; a woken thread is not
        assert tel[-1].status & STATUS_ENABLED
        # 1 N·m per side for 1 s: v = 2·(2·0.5)/(m r)·t ≈ 2.26 m/s... the wheels moved forward, all four alike
        counts = tel[-1].encoder_counts
        assert min(counts) > 1000 and max(counts) - min(counts) <= 1
        assert board.plant.v_mps > 1.0
        # stop commanding: the watchdog zeroes the torque and latches
        late = host.read(0.3)
        reports = [m for m in late if isinstance(m, FaultReport)]
        assert len(reports) == 1 and reports[0].fault == FAULT_WATCHDOG
        last = _telemetry(late)[-1]
        assert not last.status & STATUS_ARMED and last.faults & FAULT_WATCHDOG
        assert board.plant.applied_torques.left_nm == 0.0
        assert host.dec.counters.crc_errors == 0
    finally:
        host.close()


def test_board_notes_the_gaps_between_commands_and_the_commands_that_came_at_once(
    board: MockStm32, tmp_path: Path
) -> None:
    host = Host(str(tmp_path / "tty"))
    cmd = TorqueCommand.from_nm((0.0, 0.0, 0.0, 0.0), False)
    try:
        for _ in range(10):  # on time: one a control period, no gap noted
            host.send(cmd)
            host.read(0.01)
        host.read(0.08)
        host.send(cmd)  # one after 80 ms: a sender that did not send
        host.read(0.08)
        host.send(*[cmd] * 6)  # six at once after 80 ms: sent through the gap, held on the way
        host.read(0.05)
        gaps = board.counters.command_gaps
        assert board.counters.command_gaps_over_50ms == 2 == len(gaps), gaps
        assert [g[2] for g in gaps] == [1, 6], gaps
        assert all(75.0 <= g[1] < 200.0 for g in gaps), gaps
        assert board.counters.commands == 17
    finally:
        host.close()


def test_commands_that_arrive_while_the_board_is_not_run_feed_its_watchdog(tmp_path: Path) -> None:
    """A pass woken by its deadline with nothing to read, then not run for 150 ms (a host that gave its CPU
    to others), must act with the commands that reached the device meanwhile: a UART receives while its MCU
    is busy. Only then does the watchdog judge."""
    cfg = load_scenario("paper-experiment")
    b = MockStm32(cfg, MockOptions(robot_id=1, link=str(tmp_path / "tty")))
    host = Host(str(tmp_path / "tty"))
    cmd = TorqueCommand.from_nm((0.0, 0.0, 0.0, 0.0), False)

    def passes(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            b.run_once(0.002)
            host.read(0.0)

    try:
        host.send(HELLO, Config(watchdog_ms=100, torque_limit_mnm=2000, telemetry_hz=200), Arm(), cmd)
        passes(0.05)
        assert b.mcu.armed and b.counters.commands == 1
        wait = b._wait

        def woken_then_not_run(now: float, deadlines: list[float]) -> float:
            b._wait = wait  # type: ignore[method-assign]
            woke = wait(now, deadlines)  # the telemetry's deadline, nothing to read
            for _ in range(3):  # meanwhile the daemon sends, one a period
                time.sleep(0.05)
                host.send(cmd)
            return woke

        b._wait = woken_then_not_run  # type: ignore[method-assign]
        b.run_once(0.002)
        assert b.counters.commands == 4 and b.mcu.watchdog_trips == 0 and b.mcu.armed
    finally:
        host.close()
        b.close()


def test_board_trace_and_summary(board: MockStm32, tmp_path: Path) -> None:
    time.sleep(0.3)
    board.stop()
    time.sleep(0.2)
    lines = (tmp_path / "trace.jsonl").read_text().splitlines()
    header = json.loads(lines[0])
    assert header["robot_id"] == 1 and header["fields"][0] == "wall_s"
    rows = [json.loads(s) for s in lines[1:]]
    assert len(rows) >= 25  # 100 Hz
    walls = [r[0] for r in rows]
    assert all(b >= a for a, b in itertools.pairwise(walls))
    assert rows[0][1:3] == [0.14, 0.45]  # robot 1's initial pose, at rest
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["robot_id"] == 1 and summary["last_command"] is None
    assert summary["board"]["first_torque_wall_s"] is None


def test_board_fault_switches_at_run_time(board: MockStm32, tmp_path: Path) -> None:
    sock = str(tmp_path / "ctl.sock")
    host = Host(str(tmp_path / "tty"))
    try:
        assert len(_telemetry(host.read(0.2))) > 20
        # corrupt the MCU's output: the host's decoder sees CRC errors and resynchronises
        assert send_control(sock, {"tx_corrupt": 0.01})["switches"]["tx_corrupt"] == 0.01
        host.read(0.5)
        assert host.dec.counters.crc_errors + host.dec.counters.framing_errors > 0
        send_control(sock, {"tx_corrupt": 0.0, "silent": True})
        host.read(0.05)
        assert _telemetry(host.read(0.2)) == []
        host.send(HELLO)
        time.sleep(0.05)
        assert not board.mcu.hello_ok  # silent: nothing acted upon
        send_control(sock, {"silent": False})
        host.send(HELLO)
        host.read(0.1)
        assert board.mcu.hello_ok
        # reset: the handshake is forgotten, the MCU clock restarts
        before = _telemetry(host.read(0.05))[-1]
        assert before.status & STATUS_HELLO_OK
        send_control(sock, {"reset": True})
        after = _telemetry(host.read(0.1))
        assert not board.mcu.hello_ok and not after[-1].status & STATUS_HELLO_OK
        assert after[-1].mcu_time_us < before.mcu_time_us  # (after[0] may have left before the reset)
        # a fault condition: latched, reported, Arm refused while it lasts
        host.send(HELLO)
        host.read(0.05)
        send_control(sock, {"fault": "overcurrent"})
        host.send(Arm())
        msgs = host.read(0.1)
        assert [m.status for m in msgs if isinstance(m, Ack)] == [ACK_REFUSED_FAULT]
        assert [m.fault for m in msgs if isinstance(m, FaultReport)] == [FAULT_OVERCURRENT]
        send_control(sock, {"clear_fault": "overcurrent"})
        host.send(Arm())
        assert [m.status for m in host.read(0.1) if isinstance(m, Ack)] == [ACK_OK]
        reply = send_control(sock, {"bogus": 1})
        assert not reply["ok"] and "bogus" in reply["error"]
        reply = send_control(sock, {"unplug": "soon"})
        assert not reply["ok"] and "unplug" in reply["error"] and board.pty.plugged
        # unplug for 0.3 s: the host's reads fail, then the device is back under the same link
        send_control(sock, {"unplug": 0.3})
        with pytest.raises(serial.SerialException):
            host.read(0.05)
        host.close()
        time.sleep(0.4)
        host = Host(str(tmp_path / "tty"))
        assert len(_telemetry(host.read(0.2))) > 20
    finally:
        host.close()


def test_board_time_scale(tmp_path: Path) -> None:
    cfg = load_scenario("paper-experiment")
    b = MockStm32(cfg, MockOptions(robot_id=0, link=str(tmp_path / "tty"), time_scale=0.5))
    th = threading.Thread(target=b.run, daemon=True)
    th.start()
    try:
        host = Host(str(tmp_path / "tty"))
        tel = _telemetry(host.read(0.6))
        host.close()
        span_us = tel[-1].mcu_time_us - tel[0].mcu_time_us
        assert 0.4 < span_us / 1e6 / (0.6 * 0.5) < 1.1
        assert len(tel) < 70  # 200 Hz of simulated time = 100 Hz of wall time
    finally:
        b.stop()
        th.join(5)


# ----------------------------------------------------------------------------------------------------------
# The command line


def _hil_mock() -> list[str]:
    return [sys.executable, "-m", "hil_mock.stm32_cli"]


def test_cli_prints_the_device_and_stops_on_sigterm(tmp_path: Path) -> None:
    link = tmp_path / "tty"
    summary = tmp_path / "s.json"
    p = subprocess.Popen(
        [
            *_hil_mock(),
            "stm32",
            "--scenario",
            "paper-experiment",
            "--id",
            "3",
            "--link",
            str(link),
            "--summary",
            str(summary),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdout is not None
        assert p.stdout.readline().strip() == str(link)
        host = Host(str(link))
        assert len(_telemetry(host.read(0.2))) > 20
        host.close()
        p.send_signal(signal.SIGUSR1)  # reset
        p.send_signal(signal.SIGUSR2)  # silent
        time.sleep(0.3)
        p.terminate()
        assert p.wait(5) == 0
        status = json.loads(summary.read_text())
        assert status["robot_id"] == 3 and status["board"]["resets"] == 1 and status["switches"]["silent"]
    finally:
        p.kill()
        p.communicate()


def test_cli_errors_are_one_line_exit_2() -> None:
    r = subprocess.run([*_hil_mock(), "stm32", "--id", "9"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "9" in r.stderr
    r = subprocess.run(
        [*_hil_mock(), "stm32", "--id", "1", "--tx-drop", "2"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2


def test_cli_ctl(tmp_path: Path) -> None:
    sock = tmp_path / "ctl.sock"
    p = subprocess.Popen(
        [*_hil_mock(), "stm32", "--id", "0", "--control", str(sock), "--duration", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert p.stdout is not None and p.stdout.readline().startswith("/dev/")
        r = subprocess.run(
            [*_hil_mock(), "stm32-ctl", str(sock), "rx_drop=0.25", "silent=true"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 0, r.stderr
        status = json.loads(r.stdout)
        assert status["switches"]["rx_drop"] == 0.25 and status["switches"]["silent"] is True
        r = subprocess.run(
            [*_hil_mock(), "stm32-ctl", str(sock), "stop"], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 0
        assert p.wait(5) == 0
    finally:
        p.kill()
        p.communicate()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("option", "value", "expected"),
    [
        ("--baud", "0", "--baud: expected an integer with 50 <= value <= 4000000"),  # ran, exit 0
        ("--baud", "-9600", "--baud: expected an integer with 50 <= value <= 4000000"),
        ("--baud", "4000001", "--baud: expected an integer with 50 <= value <= 4000000"),
        ("--trace-hz", "0", "--trace-hz: expected"),
        ("--trace-hz", "inf", "--trace-hz: expected"),
        ("--time-scale", "inf", "--time-scale: expected"),
        ("--time-scale", "nan", "--time-scale: expected"),
        ("--duration", "-1", "--duration: expected"),
        ("--duration", "inf", "--duration: expected"),
        ("--seed", "-1", "--seed: expected"),
    ],
)
def test_cli_numeric_options_are_refused_in_one_line(option: str, value: str, expected: str) -> None:
    # (--duration 1: before the check, a bad --baud ran the board and exited 0 after a second)
    duration = [] if option == "--duration" else ["--duration", "1"]
    r = subprocess.run(
        [*_hil_mock(), "stm32", "--id", "1", *duration, option, value],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, (r.returncode, r.stderr[-300:])
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("hil-mock stm32: ") and expected in r.stderr, r.stderr
    assert r.stdout == ""


# ----------------------------------------------------------------------------------------------------------
# Wiring faults and lifted wheels (for onboard bringup)


def _armed_pulse(host: Host, nm: tuple[float, float, float, float], seconds: float) -> list[Telemetry]:
    host.send(HELLO, Config(watchdog_ms=100, torque_limit_mnm=2000, telemetry_hz=200), Arm())
    host.read(0.05)
    tel: list[Telemetry] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        host.send(TorqueCommand.from_nm(nm, True))
        tel += _telemetry(host.read(0.01))
    host.send(Disarm())
    return tel + _telemetry(host.read(0.05))


def test_lifted_wheels_spin_alone_and_the_body_stays(board: MockStm32, tmp_path: Path) -> None:
    board.control({"lifted": True})
    host = Host(str(tmp_path / "tty"))
    try:
        tel = _armed_pulse(host, (0.0, 0.0, 0.2, 0.0), 0.4)
        d = [b - a for a, b in zip(tel[0].encoder_counts, tel[-1].encoder_counts, strict=True)]
        assert d[2] > 300 and d[0] == d[1] == d[3] == 0, d  # front-right alone
        assert board.plant.v_mps == 0.0 and board.plant.omega_radps == 0.0
    finally:
        host.close()


def test_a_flipped_motor_drives_its_wheel_backwards(board: MockStm32, tmp_path: Path) -> None:
    board.control({"flip_motor": [1]})
    host = Host(str(tmp_path / "tty"))
    try:
        _armed_pulse(host, (0.5, 0.5, 0.5, 0.5), 0.1)
        assert board.plant.applied_torques == WheelTorques(0.0, 0.0, 0.0, 0.0)  # disarmed at the end
        assert list(board.status()["wiring"]["flip_motor"]) == [1]
        board.control({"lifted": True})
        tel = _armed_pulse(host, (0.0, 0.3, 0.0, 0.0), 0.3)
        d = [b - a for a, b in zip(tel[0].encoder_counts, tel[-1].encoder_counts, strict=True)]
        assert d[1] < -100, d
    finally:
        host.close()


def test_flipped_encoder_and_imu_axes_in_the_telemetry(board: MockStm32, tmp_path: Path) -> None:
    board.control({"lifted": True, "flip_encoder": [0], "imu_axes": "-z+y+x"})
    host = Host(str(tmp_path / "tty"))
    try:
        tel = _armed_pulse(host, (0.2, 0.0, 0.0, 0.2), 0.3)
        d = [b - a for a, b in zip(tel[0].encoder_counts, tel[-1].encoder_counts, strict=True)]
        assert d[0] < -100 and d[3] > 100, d
        ax, _ay, az = tel[-1].accel_raw
        assert ax < -15000 and abs(az) < 2000, tel[-1].accel_raw  # x reads the true -z: -1 g at rest
    finally:
        host.close()


@pytest.mark.parametrize(
    ("cmd", "expected"),
    [
        ({"flip_motor": [4]}, "flip_motor: expected a list of wheel indices 0-3"),
        ({"flip_encoder": 1}, "flip_encoder: expected a list of wheel indices 0-3"),
        ({"imu_axes": "+x+x+z"}, "imu_axes: expected a signed permutation"),
        ({"lifted": 1}, "lifted: expected true or false"),
    ],
)
def test_wiring_switch_errors_change_nothing(board: MockStm32, cmd: dict[str, object], expected: str) -> None:
    with pytest.raises(ValueError, match=expected):
        board.control({"flip_encoder": [2], **cmd})
    assert list(board.status()["wiring"]["flip_encoder"]) == []


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--flip-motor", "4"], "expected a wheel index 0-3"),
        (["--imu-axes=xxz"], "expected a signed permutation of x, y, z"),
        (["--lifted", "--firmware", "x.elf"], "need the Python mock (not --firmware)"),
    ],
)
def test_cli_wiring_flag_errors(args: list[str], expected: str) -> None:
    r = subprocess.run(
        [*_hil_mock(), "stm32", "--id", "1", *args], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2 and expected in r.stderr.splitlines()[-1], r.stderr
