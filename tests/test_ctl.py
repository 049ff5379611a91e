"""``onboard-ctl``: parsing, the status table, errors, and commands over a real (plain TCP) router.
The mutual-TLS path is in tests/test_security.py."""

from __future__ import annotations

import datetime as dt
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from onboard.ctl import RobotView, parse_at, status_age, status_table

zenoh = pytest.importorskip("zenoh")

PREFIX = "formation/paper-experiment"


def ctl(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "onboard.ctl", *args], capture_output=True, text=True, timeout=timeout
    )


def test_parse_at() -> None:
    now = 1_800_000_000.0
    assert parse_at("1800000123.5", now) == 1800000123.5
    assert (
        parse_at("2027-01-15T08:00:00Z", now)
        == dt.datetime(2027, 1, 15, 8, tzinfo=dt.timezone.utc).timestamp()
    )
    assert parse_at("2027-01-15T09:00:00+01:00", now) == parse_at("2027-01-15T08:00:00Z", now)
    local = dt.datetime.fromtimestamp(now).replace(hour=14, minute=30, second=0, microsecond=0)
    assert parse_at("14:30:00", now) == local.timestamp()
    with pytest.raises(ValueError, match="--at"):
        parse_at("tomorrow", now)


def test_status_table_and_ages() -> None:
    """The columns come from the daemon's status JSON (docs/daemon.md)."""
    views = [
        RobotView(0, "leader", alive=True, status={"state": "RUNNING", "unix_s": 100.0, "neighbours": {}}),
        RobotView(
            1,
            "follower",
            alive=True,
            status={
                "state": "RUNNING",
                "unix_s": 99.9,
                "neighbours": {"0": {"age_ms": 11.5, "problem": None}},
                "formation": {"eta_x_m": 0.0123, "eta_y_m": -0.004, "rho_m": 0.6, "margin": 0.8},
            },
        ),
        RobotView(
            3,
            "follower",
            alive=True,
            status={"state": "STOPPED", "stop_cause": "estop: operator"},
            received_mono=49.5,
        ),
        RobotView(2, "follower"),
    ]
    assert status_age(views[0], 100.25, 50.0) == pytest.approx(0.25)
    assert status_age(views[2], 100.25, 50.0) == pytest.approx(0.5)
    assert status_age(views[3], 100.25, 50.0) is None
    table = status_table(views, 100.25, 50.0).splitlines()
    assert table[0].split()[:4] == ["robot", "role", "alive", "state"]
    assert table[1].split() == ["0", "leader", "yes", "RUNNING", "250", "ms", "-", "-"]
    assert table[2].split()[:7] == ["1", "follower", "yes", "RUNNING", "350", "ms", "0:12ms"]
    assert "eta (+0.012, -0.004) m, rho 0.600 m, margin 0.80" in table[2]
    assert "STOPPED (estop: operator)" in table[3]
    assert table[4].split() == ["2", "follower", "NO", "-", "-", "-", "-"]


def test_bad_arguments_are_one_line_exit_2() -> None:
    for args in (
        ["start", "--at", "noon-ish"],
        ["start", "--at", "1000"],
        ["launch"],
        ["start", "--at", "1", "--in", "2"],
    ):
        out = ctl("--connect", "tcp/127.0.0.1:9", *args)
        assert out.returncode == 2, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_unreachable_router_is_exit_1() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.monotonic()
    out = ctl("--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1", "stop")
    assert out.returncode == 1 and "cannot reach the router" in out.stderr
    assert time.monotonic() - t < 15


@pytest.fixture(scope="module")
def router() -> Iterator[int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    assert "router up" in proc.stdout.readline()
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    yield port
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)


def session(port: int) -> object:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_start_and_stop_reach_a_robot(router: int) -> None:
    s = session(router)
    got: list[tuple[str, bytes]] = []
    sub = s.declare_subscriber(
        f"{PREFIX}/cmd/*", lambda x: got.append((str(x.key_expr), x.payload.to_bytes()))
    )
    time.sleep(0.3)
    try:
        t0 = time.time()
        out = ctl("--connect", f"tcp/127.0.0.1:{router}", "start", "--in", "3")
        assert out.returncode == 0, out.stderr
        assert "not alive: robot(s) [0, 1, 2, 3]" in out.stderr
        out = ctl("--connect", f"tcp/127.0.0.1:{router}", "stop", "--reason", "end of run")
        assert out.returncode == 0, out.stderr
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        keys = [k for k, _ in got]
        assert keys == [f"{PREFIX}/cmd/start", f"{PREFIX}/cmd/stop"]
        at = json.loads(got[0][1])["at_unix_s"]
        assert t0 + 2.5 < at < time.time() + 3.5
        assert json.loads(got[1][1]) == {"reason": "end of run"}
    finally:
        sub.undeclare()
        s.close()  # type: ignore[attr-defined]


def test_status_lists_alive_robots_and_their_state(router: int) -> None:
    s = session(router)
    tok = s.liveliness().declare_token(f"{PREFIX}/robot/2/alive")  # type: ignore[attr-defined]
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            s.put(f"{PREFIX}/robot/2/status", json.dumps({"state": "CALIBRATE"}))  # type: ignore[attr-defined]
            stop.wait(0.2)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        out = ctl("--connect", f"tcp/127.0.0.1:{router}", "status", "--wait", "1")
        assert out.returncode == 1  # robots 0, 1, 3 are not alive
        rows = {line.split()[0]: line.split() for line in out.stdout.splitlines()[1:]}
        assert rows["2"][2:4] == ["yes", "CALIBRATE"]
        assert rows["0"][2:4] == ["NO", "-"]
    finally:
        stop.set()
        t.join()
        tok.undeclare()
        s.close()  # type: ignore[attr-defined]
