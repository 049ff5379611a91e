"""sd_notify against a fake NOTIFY_SOCKET (a datagram socket this test binds, path or abstract namespace)."""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.sdnotify import SdNotifier, from_environment, parse_watchdog_usec, socket_address


class FakeSystemd:
    """The service manager's end: receives datagrams and timestamps them."""

    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def wait_for(self, text: str, timeout: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in m for _, m in self.messages):
                return True
            time.sleep(0.005)
        return False

    def times(self, text: str) -> list[float]:
        return [t for t, m in self.messages if text in m.split("\n")]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[tuple[FakeSystemd, str]]:
    path = str(tmp_path / "notify.sock")
    f = FakeSystemd(path)
    yield f, path
    f.close()


def test_parse_watchdog_usec() -> None:
    assert parse_watchdog_usec({"WATCHDOG_USEC": "2000000"}) == 2_000_000
    assert parse_watchdog_usec({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2_000_000
    assert parse_watchdog_usec({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, pid=2) is None
    for bad in ("", "0", "-5", "abc", "1.5"):
        assert parse_watchdog_usec({"WATCHDOG_USEC": bad}) is None
    assert parse_watchdog_usec({}) is None


def test_socket_address_forms() -> None:
    assert socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert socket_address("@/org/freedesktop/systemd1/notify/42") == b"\0/org/freedesktop/systemd1/notify/42"
    assert socket_address("") is None
    assert socket_address("vsock:2:1234") is None


def test_ready_status_stopping_reach_the_socket(fake: tuple[FakeSystemd, str]) -> None:
    f, path = fake
    n = SdNotifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.status("CALIBRATE: gyro\nat standstill")
    assert n.ready("READY")
    assert n.stopping()
    assert f.wait_for("STOPPING=1")
    texts = [m for _, m in f.messages]
    assert texts == ["STATUS=CALIBRATE: gyro at standstill", "READY=1\nSTATUS=READY", "STOPPING=1"]
    n.close()


def test_abstract_namespace_socket() -> None:
    name = f"@onboard-test-{uuid.uuid4().hex}"
    f = FakeSystemd(b"\0" + name[1:].encode())
    try:
        n = SdNotifier({"NOTIFY_SOCKET": name})
        assert n.ready()
        assert f.wait_for("READY=1")
        n.close()
    finally:
        f.close()


def test_without_notify_socket_everything_is_a_quiet_no_op(tmp_path: Path) -> None:
    n = SdNotifier({})
    assert not n.enabled
    assert not n.ready() and not n.status("x") and not n.watchdog() and not n.stopping()
    gone = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens"), "WATCHDOG_USEC": "1000"})
    assert gone.enabled
    assert not gone.ready()  # ENOENT: counted, never raised
    assert gone.errors == 1


def test_from_environment(monkeypatch: pytest.MonkeyPatch, fake: tuple[FakeSystemd, str]) -> None:
    _, path = fake
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert from_environment() is None
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    n = from_environment()
    assert n is not None and n.enabled
    n.close()


def test_watchdog_pings_every_half_period_with_an_injected_clock(fake: tuple[FakeSystemd, str]) -> None:
    f, path = fake
    now = [0.0]
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"}, clock=lambda: now[0])
    assert n.watchdog_interval_s == pytest.approx(0.1)
    sent = 0
    for _ in range(100):  # a 100 Hz loop for 1 s calls it every tick
        sent += n.watchdog()
        now[0] += 0.01
    assert sent == 10
    assert f.wait_for("WATCHDOG=1")
    n.close()


def test_no_watchdog_pings_without_watchdog_usec(fake: tuple[FakeSystemd, str]) -> None:
    _, path = fake
    n = SdNotifier({"NOTIFY_SOCKET": path})
    assert n.watchdog_interval_s is None
    assert not n.watchdog()
    n.close()


def test_pings_stop_while_the_loop_stalls(fake: tuple[FakeSystemd, str]) -> None:
    """A loop that pings from its healthy ticks: while it is stuck, systemd sees no ping for longer than
    WATCHDOG_USEC (and would kill it); when it recovers, pings resume."""
    f, path = fake
    watchdog_s = 0.3  # pings every 0.15 s
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))})
    start = time.monotonic()
    stall = (start + 0.8, start + 1.8)
    while time.monotonic() < start + 2.6:
        t = time.monotonic()
        if stall[0] <= t < stall[1]:
            time.sleep(stall[1] - t)  # the control loop is stuck in something
            continue
        n.watchdog()
        time.sleep(0.01)
    time.sleep(0.05)
    pings = f.times("WATCHDOG=1")
    n.close()
    gaps = [(a, b - a) for a, b in itertools.pairwise(pings)]
    assert len(pings) >= 8
    assert max(g for _, g in gaps) > 0.9  # the stall: no ping for ~1 s, over the 0.3 s watchdog
    healthy = [g for a, g in gaps if not stall[0] - 0.2 <= a <= stall[1]]
    assert len(healthy) >= 6 and max(healthy) < watchdog_s  # healthy ticks: every gap within WATCHDOG_USEC


def test_the_daemon_under_a_fake_systemd(tmp_path: Path) -> None:
    """The real daemon (in-process, its MCU played by the firmware's own logic as in tests/test_daemon.py)
    with this notifier: STATUS follows the states, READY=1 only once linked and calibrated, WATCHDOG=1 pings
    from the healthy loop that stop while the loop is stuck, STOPPING=1 on the way out."""
    import asyncio
    import socket as so

    pytest.importorskip("zenoh")
    import zenoh
    from test_daemon import FakeMcu, fleet  # the daemon's own test doubles

    from onboard import logging as olog
    from onboard.bus.config import router_config
    from onboard.core.config import ZenohConfig
    from onboard.core.statemachine import State
    from onboard.daemon import Daemon, DaemonOptions

    with so.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = zenoh.open(router_config(ZenohConfig(router_listen=(ep,))))
    path = str(tmp_path / "notify.sock")
    systemd = FakeSystemd(path)
    watchdog_s = 1.0  # pings every 0.5 s
    notifier = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))})
    olog.configure("json", "warning")

    def factory(dev: str, baud: int, on_msg: object, on_conn: object) -> FakeMcu:
        return FakeMcu(on_msg, on_conn)  # type: ignore[arg-type]

    opts = DaemonOptions(fleet=fleet(ep, "sdn"), robot_id=0, serial_device="fake", baud=1)
    d = Daemon(opts, notifier=notifier, link_factory=factory)
    stall: list[float] = []

    async def main() -> int:
        task = asyncio.ensure_future(d.run())
        t0 = time.monotonic()
        while d.sm.state is not State.READY:
            assert time.monotonic() - t0 < 20, d.sm.state
            await asyncio.sleep(0.01)
        assert systemd.wait_for("READY=1")
        await asyncio.sleep(1.6)
        stall.append(time.monotonic())
        time.sleep(2.5)  # the event loop, and so the control loop, is stuck
        stall.append(time.monotonic())
        await asyncio.sleep(1.6)
        d.request_shutdown("SIGTERM")
        return await asyncio.wait_for(task, 5)

    try:
        assert asyncio.run(main()) == 0
        assert systemd.wait_for("STOPPING=1")
    finally:
        notifier.close()
        systemd.close()
        router.close()
    msgs = [m for _, m in systemd.messages]
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    ready = next(i for i, m in enumerate(msgs) if m.startswith("READY=1"))
    assert any(m.startswith("STATUS=LINK") for m in msgs[:ready])
    assert any(m.startswith("STATUS=CALIBRATE") for m in msgs[:ready])
    assert "STATUS=READY" in msgs[ready]
    # READY=1 only ever after a calibration: once at start, and again only if the stall made the daemon
    # lose its link and recalibrate (a READY daemon that loses the link goes back through LINK, CALIBRATE).
    readies = [i for i, m in enumerate(msgs) if m.startswith("READY=1")]
    assert readies[0] == ready
    for prev, nxt in itertools.pairwise(readies):
        assert any(m.startswith("STATUS=CALIBRATE") for m in msgs[prev + 1 : nxt]), msgs[prev : nxt + 1]
    ready_times = [t for t, m in systemd.messages if m.startswith("READY=1")]
    assert all(t >= stall[1] for t in ready_times[1:])  # no second READY=1 before the stall
    assert msgs[-1].startswith("STOPPING=1") or any(m.startswith("STOPPING=1") for m in msgs[-3:])
    assert statuses
    pings = systemd.times("WATCHDOG=1")
    gaps = list(itertools.pairwise(pings))
    during = [b - a for a, b in gaps if a <= stall[1] and b >= stall[0]]
    assert during and max(during) > 2 * watchdog_s  # no ping while stuck: systemd would have killed it
    healthy = [b - a for a, b in gaps if b < stall[0] or a > stall[1] + 0.1]
    assert len(healthy) >= 4 and max(healthy) < watchdog_s  # otherwise every ping within the period
