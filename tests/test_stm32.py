"""The mock STM32: firmware behaviour (sans-I/O), throttled pseudo-terminal, the board over a real pty,
its fault switches and its command line."""

from __future__ import annotations

import itertools
import json
import os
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
    ACK_OUT_OF_RANGE,
    ACK_REFUSED_ARMED,
    ACK_REFUSED_NO_HELLO,
    ACK_REFUSED_VERSION,
    FAULT_VERSION,
    FAULT_WATCHDOG,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    STATUS_ARMED,
    STATUS_CMD_TIMEOUT,
    STATUS_ENABLED,
    STATUS_FAULT,
    STATUS_HELLO_OK,
    STATUS_TORQUE_LIMITED,
    Ack,
    Arm,
    Config,
    Decoder,
    Disarm,
    Encoder,
    FaultReport,
    Hello,
    McuStats,
    Message,
    Ping,
    Pong,
    Telemetry,
    TorqueCommand,
)
from hil_mock.pty_throttle import ThrottledPty, TokenBucket
from hil_mock.sensors import SensorSample
from hil_mock.stm32 import FaultSwitches, Firmware, MockOptions, MockStm32, impair, send_control
from onboard.core.config import load_scenario

HELLO = Hello(protocol_version=PROTOCOL_VERSION, firmware_id=0x1234, schema_hash=SCHEMA_HASH)
SAMPLE = SensorSample(mcu_time_us=0, encoder_counts=(0, 0, 0, 0), gyro_raw=(0, 0, 0), accel_raw=(0, 0, 16384))


def _acks(msgs: list[Message]) -> list[int]:
    return [m.status for m in msgs if isinstance(m, Ack)]


def _armed_fw(now_us: int = 0) -> Firmware:
    fw = Firmware(now_us)
    fw.receive(HELLO, now_us)
    assert _acks(fw.receive(Arm(), now_us)) == [ACK_OK]
    return fw


# ----------------------------------------------------------------------------------------------------------
# Firmware behaviour


def test_hello_is_answered_with_the_mcu_identity() -> None:
    fw = Firmware()
    out = fw.receive(HELLO, 10)
    assert len(out) == 1 and isinstance(out[0], Hello)
    assert out[0].protocol_version == PROTOCOL_VERSION and out[0].schema_hash == SCHEMA_HASH
    assert fw.hello_ok and fw.status & STATUS_HELLO_OK


def test_arm_needs_a_matching_hello() -> None:
    fw = Firmware()
    assert _acks(fw.receive(Arm(), 0)) == [ACK_REFUSED_NO_HELLO]
    out = fw.receive(Hello(protocol_version=PROTOCOL_VERSION, firmware_id=1, schema_hash=SCHEMA_HASH ^ 1), 0)
    reports = [m for m in out if isinstance(m, FaultReport)]
    assert len(reports) == 1 and reports[0].fault == FAULT_VERSION
    assert _acks(fw.receive(Arm(), 0)) == [ACK_REFUSED_VERSION]
    assert not fw.armed
    fw.receive(HELLO, 0)
    assert _acks(fw.receive(Arm(), 0)) == [ACK_OK]
    assert fw.armed and fw.faults == 0


def test_config_only_while_disarmed_and_in_range() -> None:
    fw = Firmware()
    fw.receive(HELLO, 0)
    assert _acks(fw.receive(Config(watchdog_ms=5, torque_limit_mnm=1000, telemetry_hz=100), 0)) == [
        ACK_OUT_OF_RANGE
    ]
    assert _acks(fw.receive(Config(watchdog_ms=50, torque_limit_mnm=1000, telemetry_hz=100), 0)) == [ACK_OK]
    assert (fw.watchdog_ms, fw.torque_limit_mnm, fw.telemetry_hz) == (50, 1000, 100)
    fw.receive(Arm(), 0)
    assert _acks(fw.receive(Config(watchdog_ms=60, torque_limit_mnm=1000, telemetry_hz=100), 0)) == [
        ACK_REFUSED_ARMED
    ]
    assert fw.watchdog_ms == 50


def test_torque_only_while_armed_and_enabled_and_clipped_to_the_limit() -> None:
    fw = Firmware()
    fw.receive(HELLO, 0)
    fw.receive(Config(watchdog_ms=100, torque_limit_mnm=1500, telemetry_hz=200), 0)
    fw.receive(TorqueCommand(torque_mnm=(500, 500, 500, 500), enable=True, seq=7), 0)
    assert fw.torque_mnm == (0, 0, 0, 0)  # disarmed: recorded, not applied
    assert fw.last_cmd_seq == 7
    fw.receive(Arm(), 1000)
    fw.receive(TorqueCommand(torque_mnm=(500, -2000, 3000, 0), enable=True, seq=8), 2000)
    assert fw.torque_mnm == (500, -1500, 1500, 0)
    assert fw.status & (STATUS_ARMED | STATUS_ENABLED | STATUS_TORQUE_LIMITED) == (
        STATUS_ARMED | STATUS_ENABLED | STATUS_TORQUE_LIMITED
    )
    fw.receive(TorqueCommand(torque_mnm=(500, 500, 500, 500), enable=False, seq=9), 3000)
    assert fw.torque_mnm == (0, 0, 0, 0) and fw.armed
    fw.receive(TorqueCommand(torque_mnm=(100, 100, 100, 100), enable=True, seq=10), 4000)
    fw.receive(Disarm(), 5000)
    assert fw.torque_mnm == (0, 0, 0, 0) and not fw.armed


def test_watchdog_zeroes_torque_disarms_and_latches_once() -> None:
    fw = _armed_fw(0)
    t = 0
    for _ in range(10):  # commands every 50 ms keep it alive
        t += 50_000
        fw.receive(TorqueCommand(torque_mnm=(300, 300, 300, 300), enable=True), t)
        assert fw.tick(t + 1) == [] or all(isinstance(m, McuStats) for m in fw.tick(t + 1))
    assert fw.armed and fw.torque_mnm == (300, 300, 300, 300)
    out = fw.tick(t + 100_000)  # exactly the timeout: still fine
    assert fw.armed
    out = fw.tick(t + 100_001)
    reports = [m for m in out if isinstance(m, FaultReport)]
    assert len(reports) == 1 and reports[0].fault == FAULT_WATCHDOG and reports[0].detail == 100_001
    assert not fw.armed and fw.torque_mnm == (0, 0, 0, 0) and fw.faults & FAULT_WATCHDOG
    assert not [m for m in fw.tick(t + 200_000) if isinstance(m, FaultReport)]  # latched, reported once
    # commands after the trip do nothing until re-armed
    fw.receive(TorqueCommand(torque_mnm=(300, 300, 300, 300), enable=True), t + 210_000)
    assert fw.torque_mnm == (0, 0, 0, 0)
    tel = fw.telemetry(SAMPLE)
    assert tel.status & STATUS_FAULT and tel.faults & FAULT_WATCHDOG and not tel.status & STATUS_ARMED
    assert _acks(fw.receive(Arm(), t + 220_000)) == [ACK_OK]
    assert fw.faults == 0


def test_watchdog_runs_from_arming_when_no_command_follows() -> None:
    fw = _armed_fw(1_000_000)
    assert not [m for m in fw.tick(1_100_000) if isinstance(m, FaultReport)]
    assert [m for m in fw.tick(1_100_001) if isinstance(m, FaultReport)]
    assert not fw.armed


def test_watchdog_across_the_clock_wrap() -> None:
    start = 0xFFFF_FFFF - 30_000
    fw = _armed_fw(start)
    fw.receive(TorqueCommand(torque_mnm=(1, 1, 1, 1), enable=True), start + 10_000)
    assert not [m for m in fw.tick((start + 90_000) & 0xFFFF_FFFF) if isinstance(m, FaultReport)]
    assert fw.armed
    assert [m for m in fw.tick((start + 120_000) & 0xFFFF_FFFF) if isinstance(m, FaultReport)]


def test_ping_pong_and_stats_period() -> None:
    fw = Firmware(0)
    (pong,) = fw.receive(Ping(host_time_us=123456789), 4242)
    assert isinstance(pong, Pong) and pong.host_time_us == 123456789 and pong.mcu_rx_us == 4242
    assert not fw.tick(999_999)
    stats = fw.tick(1_000_000)
    assert len(stats) == 1 and isinstance(stats[0], McuStats)
    assert not fw.tick(1_500_000)


def test_telemetry_reports_timeout_and_last_seq() -> None:
    fw = _armed_fw(0)
    tel = fw.telemetry(SAMPLE)
    assert tel.status & STATUS_CMD_TIMEOUT  # no command yet
    fw.receive(TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=True, seq=41), 10)
    tel = fw.telemetry(SensorSample(20, (1, 2, 3, 4), (5, 6, 7), (8, 9, 10)))
    assert not tel.status & STATUS_CMD_TIMEOUT and tel.last_cmd_seq == 41
    assert tel.encoder_counts == (1, 2, 3, 4) and tel.gyro_raw == (5, 6, 7) and tel.mcu_time_us == 20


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
        f.update({"tx_drop": 2})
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
        assert 0.45 < elapsed < 0.65, elapsed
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
        host.send(HELLO, Config(watchdog_ms=100, torque_limit_mnm=2000, telemetry_hz=200), Arm())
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
        assert not board.fw.hello_ok  # silent: nothing acted upon
        send_control(sock, {"silent": False})
        host.send(HELLO)
        host.read(0.1)
        assert board.fw.hello_ok
        # reset: the handshake is forgotten and the MCU says hello again
        send_control(sock, {"reset": True})
        msgs = host.read(0.1)
        assert not board.fw.hello_ok and any(isinstance(m, Hello) for m in msgs)
        reply = send_control(sock, {"bogus": 1})
        assert not reply["ok"] and "bogus" in reply["error"]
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
        p.terminate()
        assert p.wait(5) == 0
        assert json.loads(summary.read_text())["robot_id"] == 3
    finally:
        p.kill()
        p.wait()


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
        p.wait()
