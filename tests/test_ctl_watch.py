"""``onboard-ctl status --watch`` (onboard/ctl_watch.py): the health table, and the refreshing output without
a terminal over a real router (one table per interval, Ctrl-C exits 0)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from onboard.ctl import RobotView
from onboard.ctl_watch import frame, health_table

zenoh = pytest.importorskip("zenoh")

PREFIX = "formation/paper-experiment"
STATUS = {
    "state": "RUNNING",
    "loop": {"loop_hz": 99.96, "lateness_p50_us": 512.0, "lateness_p99_us": 1890.4, "lateness_max_us": 3500.0,
             "overruns": 2},
    "link": {"connected": True, "telemetry_age_ms": 4.2, "crc_errors": 0},
    "bus": {"dropped": 0, "publish_errors": 1},
}  # fmt: skip


def test_health_table_shows_loop_and_link() -> None:
    views = [
        RobotView(0, "leader", alive=True, status=STATUS),
        RobotView(1, "follower", alive=True, status={"state": "LINK", "link": {"connected": False}}),
        RobotView(2, "follower"),
    ]
    lines = health_table(views).splitlines()
    assert lines[0].split()[:3] == ["robot", "loop", "Hz"]
    assert lines[1].split() == ["0", "100.0", "0.5/1.9/3.5", "ms", "2", "up", "4", "ms", "0", "0", "1"]
    assert lines[2].split() == ["1", "-", "-", "-", "DOWN", "-", "-", "-", "-"]
    assert lines[3].split() == ["2", "-", "-", "-", "-", "-", "-", "-", "-"]
    text = frame(views, "paper-experiment", 1_800_000_000.0, 10.0)
    assert text.startswith("-- 2027-01-15T08:00:00+00:00  fleet paper-experiment: 2/3 alive\n")
    assert "formation error" in text and "lateness p50/p99/max" in text  # both tables


def test_health_table_escapes_and_ignores_junk() -> None:
    junk = {"loop": {"loop_hz": "\x1b[2J", "overruns": 1e300}, "link": "x", "bus": {"dropped": True}}
    out = health_table([RobotView(0, "leader", alive=True, status=junk)])
    assert "\x1b" not in out and out.splitlines()[1].split() == ["0"] + ["-"] * 8


def test_watch_without_a_terminal_prints_a_table_per_interval_until_ctrl_c(
    router: int, zenoh_client: Callable[[int], Any]
) -> None:
    s = zenoh_client(router)
    tok = s.liveliness().declare_token(f"{PREFIX}/robot/2/alive")
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            s.put(f"{PREFIX}/robot/2/status", json.dumps({**STATUS, "unix_s": time.time()}))
            stop.wait(0.2)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        p = subprocess.Popen(
            [sys.executable, "-m", "onboard.ctl", "--connect", f"tcp/127.0.0.1:{router}", "status", "--watch",
             "--interval", "0.5"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert p.stdout is not None
        frames: list[list[str]] = []
        deadline = time.monotonic() + 30
        for line in p.stdout:  # one table per interval, each after its "-- <time>" line
            if line.startswith("-- "):
                frames.append([])
            if frames:
                frames[-1].append(line.rstrip("\n"))
            if len(frames) >= 5 or time.monotonic() > deadline:
                break
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=15)
        assert p.returncode == 0, err
        assert "Traceback" not in err
        assert len(frames) == 5
        last = frames[-2]  # a whole one
        assert all("\x1b" not in line for f in frames for line in f)  # no terminal: no screen control
        assert "1/4 alive" in last[0]
        rows = [line.split() for line in last if line[:1].isdigit()]
        status_rows = {r[0]: r for r in rows[:4]}
        health_rows = {r[0]: r for r in rows[4:]}
        assert status_rows["2"][2:4] == ["yes", "RUNNING"] and status_rows["0"][2] == "NO"
        assert health_rows["2"][1:3] == ["100.0", "0.5/1.9/3.5"] and health_rows["2"][5] == "up"
    finally:
        stop.set()
        t.join()
        tok.undeclare()
        s.close()


def test_watch_interval_must_be_positive() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "onboard.ctl", "status", "--watch", "--interval", "0"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.strip() == "onboard-ctl: error: --interval 0: expected seconds > 0"
