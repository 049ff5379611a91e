"""``onboard-ctl``: parsing, the status table, errors, and commands over a real (plain TCP) router.
The mutual-TLS path is in tests/test_security.py."""

from __future__ import annotations

import datetime as dt
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.ctl import (
    MAX_STATUS_BYTES,
    RobotView,
    StatusError,
    parse_at,
    read_status,
    status_age,
    status_document,
    status_table,
)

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


# --- a robot's status is untrusted input (one line, never a traceback) ------------------------------------

DEEP = b"[" * 30_000 + b"]" * 30_000  # under the size cap, far over json's recursion limit
BIG = b'{"state": "RUNNING", "unix_s": 1' + b"0" * 400 + b"}"  # a 401-digit number

MALFORMED: list[tuple[str, bytes, str]] = [
    ("nested", DEEP, "nested deeper than"),
    ("nested in an object", b'{"state": ' + DEEP + b"}", "nested deeper than"),
    ("401-digit number", BIG, "number"),
    ("5000-digit number", b'{"unix_s": ' + b"9" * 5000 + b"}", "number"),
    ("1e400", b'{"unix_s": 1e400}', "number"),
    ("NaN", b'{"unix_s": NaN}', "number"),
    ("not an object", b"[1, 2]", "not a JSON object"),
    ("a string", b'"RUNNING"', "not a JSON object"),
    ("invalid UTF-8", b'{"state": "\xff\xfe"}', "not UTF-8"),
    ("not JSON", b"RUNNING", "not JSON"),
    ("empty", b"", "not JSON"),
    ("too large", b'{"state": "' + b"x" * MAX_STATUS_BYTES + b'"}', "bytes"),
]


@pytest.mark.parametrize(("raw", "expected"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_status_is_one_status_error(raw: bytes, expected: str) -> None:
    with pytest.raises(StatusError) as info:
        read_status(raw)
    assert expected in str(info.value)
    assert "\n" not in str(info.value) and len(str(info.value)) < 200


def test_unreadable_robot_is_marked_and_the_others_shown() -> None:
    views = [
        RobotView(0, "leader", alive=True, status={"state": "RUNNING", "unix_s": 100.0}),
        RobotView(1, "follower", alive=True, unreadable="nested deeper than 32 levels"),
    ]
    rows = status_table(views, 100.25, 50.0).splitlines()
    assert rows[1].split()[:4] == ["0", "leader", "yes", "RUNNING"]
    assert rows[2].split()[:4] == ["1", "follower", "yes", "UNREADABLE"]
    assert "nested deeper than 32 levels" in rows[2]
    doc = status_document("paper-experiment", views, 100.25, 50.0)
    assert doc["robots"][1]["status"] is None
    assert doc["robots"][1]["unreadable"] == "nested deeper than 32 levels"


def test_control_characters_from_the_network_are_escaped() -> None:
    evil = "\x1b]0;owned\x07\x1b[2J\x9b31m\u202e\r\n"
    status = read_status(
        json.dumps(
            {
                "state": "STOPPED",
                "stop_cause": evil,
                "unix_s": 100.0,
                "neighbours": {evil: {"age_ms": 5}},
                "formation": {"eta_x_m": evil},
            }
        ).encode()
    )
    views = [
        RobotView(0, "leader", alive=True, status=status),
        RobotView(1, "follower", status={"state": evil}),
    ]
    table = status_table(views, 100.25, 50.0)
    assert len(table.splitlines()) == 3
    for bad in ("\x1b", "\x07", "\x9b", "\u202e", "\r"):
        assert bad not in table
    assert "\\x1b]0;owned\\x07" in table
    text = json.dumps(status_document("f", views, 100.25, 50.0), sort_keys=True, allow_nan=False)
    assert "\x1b" not in text and json.loads(text)["robots"][0]["status"]["stop_cause"] == evil


def _json_values() -> st.SearchStrategy[object]:
    scalars = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(10**450), max_value=10**450),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(max_size=12),
        st.sampled_from(["RUNNING", "STOPPED", "\x1b[2J", "\x9b", "\u202e"]),
    )
    return st.recursive(
        scalars,
        lambda inner: st.one_of(
            st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)
        ),
        max_leaves=16,
    )


_STATUS_KEYS = ["state", "stop_cause", "unix_s", "neighbours", "formation", "age_ms", "eta_x_m", "rho_m"]


def _payloads() -> st.SearchStrategy[bytes]:
    docs = st.dictionaries(st.sampled_from(_STATUS_KEYS), _json_values(), max_size=6)
    return st.one_of(
        st.binary(max_size=200),
        st.builds(lambda d: json.dumps(d).encode(), docs),
        st.builds(lambda v: json.dumps(v).encode(), _json_values()),
        st.builds(
            lambda n, v: b"[" * n + json.dumps(v).encode() + b"]" * n, st.integers(0, 3000), _json_values()
        ),
        st.builds(lambda d, cut: json.dumps(d).encode()[:cut], docs, st.integers(0, 100)),
    )


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=_payloads(), alive=st.booleans())
def test_fuzz_status_parsing_raises_only_status_error(raw: bytes, alive: bool) -> None:
    """Like h11's fuzzing: whatever a robot publishes, read_status raises StatusError or nothing, and the
    table and the JSON document come out (one row per robot, no control character, valid JSON)."""
    view = RobotView(0, "leader", alive=alive, received_mono=49.0)
    try:
        view.status = read_status(raw)
    except StatusError as e:
        assert "\n" not in str(e)
        view.unreadable = str(e)
    views = [view, RobotView(1, "follower", alive=True, status={"state": "RUNNING", "unix_s": 100.0})]
    table = status_table(views, 100.25, 50.0)
    lines = table.split("\n")
    assert len(lines) == 3 and lines[2].split()[:4] == ["1", "follower", "yes", "RUNNING"]
    assert all(c.isprintable() for c in table.replace("\n", ""))
    json.loads(json.dumps(status_document("f", views, 100.25, 50.0), allow_nan=False))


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


def test_start_and_stop_reach_a_robot(router: int, zenoh_client: Callable[[int], Any]) -> None:
    s = zenoh_client(router)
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


def test_status_lists_alive_robots_and_their_state(router: int, zenoh_client: Callable[[int], Any]) -> None:
    s = zenoh_client(router)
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


@pytest.mark.parametrize(
    "payload", [DEEP, BIG, b"\xff\xfe", b"[1]"], ids=["nested", "401 digits", "utf8", "list"]
)
def test_status_survives_one_robots_malformed_status(
    router: int, payload: bytes, zenoh_client: Callable[[int], Any]
) -> None:
    s = zenoh_client(router)
    toks = [s.liveliness().declare_token(f"{PREFIX}/robot/{k}/alive") for k in range(4)]  # type: ignore[attr-defined]
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            for k in (0, 1, 3):
                body = {"state": "RUNNING", "unix_s": time.time(), "stop_cause": "\x1b[2J"}
                s.put(f"{PREFIX}/robot/{k}/status", json.dumps(body))  # type: ignore[attr-defined]
            s.put(f"{PREFIX}/robot/2/status", payload)  # type: ignore[attr-defined]
            stop.wait(0.2)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        out = ctl("--connect", f"tcp/127.0.0.1:{router}", "status", "--wait", "1")
        assert out.returncode == 1, out.stderr
        assert "Traceback" not in out.stderr and "\x1b" not in out.stdout
        assert (
            out.stderr.strip().splitlines() == [out.stderr.strip()]
            and "unreadable status from robot 2" in out.stderr
        )
        rows = {line.split()[0]: line.split() for line in out.stdout.splitlines()[1:]}
        assert rows["2"][2:4] == ["yes", "UNREADABLE"]
        assert all(rows[k][2:4] == ["yes", "RUNNING"] for k in ("0", "1", "3"))
        out = ctl("--connect", f"tcp/127.0.0.1:{router}", "status", "--wait", "1", "--json")
        assert out.returncode == 1 and "Traceback" not in out.stderr
        doc = json.loads(out.stdout)
        by_id = {r["id"]: r for r in doc["robots"]}
        assert by_id[2]["status"] is None and by_id[2]["unreadable"]
        assert by_id[0]["status"]["state"] == "RUNNING"
    finally:
        stop.set()
        t.join()
        for tok in toks:
            tok.undeclare()
        s.close()  # type: ignore[attr-defined]
