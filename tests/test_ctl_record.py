"""`onboard-ctl record`: a real router on 127.0.0.1, real Zenoh publishers (states in the wire format,
statuses, a halt, commands), the recorder as a user runs it (a subprocess), the file read back."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from onboard import wire
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.recording import read_mcap

zenoh = pytest.importorskip("zenoh")
PREFIX = "formation/paper-experiment"


def _recorder(port: int, out: Path, *extra: str) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "onboard.ctl",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "record",
            str(out),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None
    assert "recording" in p.stdout.readline()  # subscribed
    return p


def _publish(s: Any, n: int) -> None:
    try:
        time.sleep(0.3)
        for k in range(n):
            for rid in (1, 2):
                st = RobotState(0.1 * k, float(rid), 0.0, 0.2, 0.0, 0.0, 0.0)
                msg = NeighbourState(rid, k, time.time_ns(), st, 3, 77)
                s.put(f"{PREFIX}/robot/{rid}/state", wire.encode(msg))
            if k % 10 == 0:
                s.put(f"{PREFIX}/robot/1/status", json.dumps({"state": "RUNNING", "k": k}).encode())
            time.sleep(0.01)
        s.put(f"{PREFIX}/robot/2/state", b"not a state")
        s.put(f"{PREFIX}/robot/2/halt", json.dumps({"robot": 2, "cause": "test"}).encode())
        s.put(f"{PREFIX}/cmd/stop", json.dumps({"reason": "end"}).encode())
        time.sleep(0.5)
    finally:
        s.close()


def test_record_writes_the_fleets_traffic_until_sigterm(
    router: int, tmp_path: Path, zenoh_client: Callable[[int], Any]
) -> None:
    out = tmp_path / "ground.mcap"
    p = _recorder(router, out)
    try:
        _publish(zenoh_client(router), 50)
    finally:
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=20)
    assert p.returncode == 0, stderr
    assert "1 unreadable" in stdout
    rec = read_mcap(out)
    assert not rec.truncated  # closed properly: footer and summary
    assert rec.schemas["/bus/robot1/state"] == "formation.State"
    states = [o for _, o in rec.messages["/bus/robot2/state"]]
    assert [o["seq"] for o in states] == list(range(50))
    assert states[7]["x_m"] == pytest.approx(0.7) and states[7]["status"] == 3 and states[7]["boot_id"] == 77
    assert [o["k"] for _, o in rec.messages["/bus/robot1/status"]] == [0, 10, 20, 30, 40]
    assert [o["cause"] for _, o in rec.messages["/bus/robot2/halt"]] == ["test"]
    assert [o for _, o in rec.messages["/bus/cmd"]] == [{"command": "stop", "reason": "end"}]
    assert rec.meta["source"] == "onboard-ctl record" and rec.meta["key_prefix"] == PREFIX


def test_record_stops_by_itself_after_duration(router: int, tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    t0 = time.monotonic()
    p = _recorder(router, out, "--duration", "1.5")
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 0, stderr
    assert time.monotonic() - t0 >= 1.5
    rec = read_mcap(out)
    assert not rec.truncated and "0 messages" in stdout


def test_record_argument_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    for args in (["--duration", "0", str(tmp_path / "x.mcap")], [str(tmp_path / "no" / "x.mcap")]):
        out = subprocess.run(
            [sys.executable, "-m", "onboard.ctl", "--connect", "tcp/127.0.0.1:9", "record", *args],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
