"""The secured fleet on loopback: a real ``onboard-router`` in mutual-TLS + access-control mode, configured
with what ``deploy.acl`` renders from the paper's fleet and certificates from ``deploy.certs``."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from deploy import acl  # noqa: E402
from deploy.certs import OPERATOR_CN, ROUTER_CN, Pki, ensure_pki, robot_cn  # noqa: E402
from onboard.bus.keys import Keys  # noqa: E402
from onboard.core.config import FleetConfig  # noqa: E402
from onboard.fleetfile import load_scenario  # noqa: E402

FLEET: FleetConfig = load_scenario("paper-experiment")
KEYS = Keys.for_fleet(FLEET.zenoh.key_prefix, FLEET.name)
DELIVERY_TIMEOUT_S = 5.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    ensure_pki(d, [r.id for r in FLEET.robots], fleet_name=FLEET.name)
    return Pki(d)


@pytest.fixture(scope="module")
def foreign_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """Another CA issuing certificates with the very same names."""
    d = tmp_path_factory.mktemp("foreign")
    ensure_pki(d, [r.id for r in FLEET.robots], fleet_name="impostor")
    return Pki(d)


@pytest.fixture(scope="module")
def router(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    port = _free_port()
    cfg = acl.router_config(
        FLEET,
        root_ca=str(pki.ca_cert),
        certificate=str(pki.cert(ROUTER_CN)),
        private_key=str(pki.key(ROUTER_CN)),
        listen=[f"tls/127.0.0.1:{port}"],
    )
    path = acl.write(cfg, tmp_path_factory.mktemp("router") / "router.json5")
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.router", "--zenoh-config", str(path), "--log-format", "json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "router up" in line, f"router did not start: {line}{proc.stdout.read() if proc.poll() else ''}"
    threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep draining
    try:
        yield port
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()


def client_config(port: int, pki: Pki, name: str) -> dict[str, Any]:
    return acl.client_config(
        FLEET,
        connect=[f"tls/localhost:{port}"],
        root_ca=str(pki.ca_cert),
        certificate=str(pki.cert(name)),
        private_key=str(pki.key(name)),
    )


def open_session(cfg: dict[str, Any], timeout_ms: int = 3000) -> Any:
    c = zenoh.Config.from_json5(json.dumps(cfg))
    c.insert_json5("connect/timeout_ms", str(timeout_ms))
    return zenoh.open(c)


class Inbox:
    """A subscriber that records (key, payload) and lets a test wait for one."""

    def __init__(self, session: Any, key: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        with self._cv:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cv.notify_all()

    def wait_for(self, key: str, payload: bytes, timeout: float = DELIVERY_TIMEOUT_S) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: (key, payload) in self.got, timeout)

    def keys(self) -> set[str]:
        with self._cv:
            return {k for k, _ in self.got}

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def sessions(router: int, pki: Pki) -> Iterator[dict[str, Any]]:
    names = [OPERATOR_CN, *(robot_cn(r.id) for r in FLEET.robots)]
    opened: dict[str, Any] = {}
    try:
        for n in names:
            opened[n] = open_session(client_config(router, pki, n))
        yield opened
    finally:
        for s in opened.values():
            s.close()


def test_rendered_acl_is_default_deny_with_one_subject_per_robot() -> None:
    rules = acl.render_acl(FLEET)
    assert rules["enabled"] is True and rules["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in rules["subjects"]}
    for r in FLEET.robots:
        assert subjects[robot_cn(r.id)] == [robot_cn(r.id)]
    assert subjects["operator"] == [OPERATOR_CN]
    by_id = {r["id"]: r for r in rules["rules"]}
    assert by_id["robot-2-publishes"]["key_exprs"] == [f"{KEYS.prefix}/robot/2/**"]
    assert by_id["commands"]["key_exprs"] == [f"{KEYS.prefix}/cmd/**"]
    policies = {p["id"]: p for p in rules["policies"]}
    assert policies["operator-commands"]["subjects"] == ["operator"]


def test_client_without_certificate_is_refused(router: int, pki: Pki) -> None:
    cfg = client_config(router, pki, OPERATOR_CN)
    tls = cfg["transport"]["link"]["tls"]
    for k in ("connect_certificate", "connect_private_key", "enable_mtls"):
        del tls[k]
    with pytest.raises(zenoh.ZError):
        open_session(cfg, timeout_ms=1500).close()


def test_plain_tcp_client_is_refused(router: int) -> None:
    cfg = {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{router}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    with pytest.raises(zenoh.ZError):
        open_session(cfg, timeout_ms=1500).close()


def test_client_with_certificate_of_another_ca_is_refused(router: int, pki: Pki, foreign_pki: Pki) -> None:
    cfg = client_config(router, foreign_pki, robot_cn(1))
    cfg["transport"]["link"]["tls"]["root_ca_certificate"] = str(pki.ca_cert)  # it trusts the real router
    with pytest.raises(zenoh.ZError):
        open_session(cfg, timeout_ms=1500).close()


def publisher(session: Any, key: str) -> Any:
    """A publisher declared as the daemon's bus declares its state publisher (onboard/bus/session.py)."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True
    )


@pytest.mark.parametrize("declared", [True, False], ids=["declared-publishers", "session-put"])
def test_normal_traffic_flows_and_robot_2_cannot_publish_as_robot_1(
    sessions: dict[str, Any], declared: bool
) -> None:
    inboxes = {n: Inbox(s, f"{KEYS.prefix}/robot/*/state") for n, s in sessions.items()}
    time.sleep(0.3)  # let the subscriptions reach the router (and the publishers)
    r1, r2 = sessions[robot_cn(1)], sessions[robot_cn(2)]
    pubs = [publisher(r2, KEYS.state(1)), publisher(r2, KEYS.state(2)), publisher(r1, KEYS.state(1))]
    time.sleep(0.3)
    try:
        if declared:
            spoof, own2, own1 = (p.put for p in pubs)
        else:
            spoof, own2, own1 = (lambda b, s=s, k=k: s.put(k, b) for s, k in
                                 ((r2, KEYS.state(1)), (r2, KEYS.state(2)), (r1, KEYS.state(1))))  # fmt: skip
        spoof(b"spoofed by robot 2")
        own2(b"robot 2 own")  # same link, after the spoof: once this is in, so would the spoof be
        own1(b"robot 1 own")
        for name, box in inboxes.items():
            if name != robot_cn(2):  # zenoh delivers a session's own puts locally, before any router
                assert box.wait_for(KEYS.state(2), b"robot 2 own"), name
            if name != robot_cn(1):
                assert box.wait_for(KEYS.state(1), b"robot 1 own"), name
        for name, box in inboxes.items():
            if name != robot_cn(2):
                assert (KEYS.state(1), b"spoofed by robot 2") not in box.got, name
    finally:
        for p in pubs:
            p.undeclare()
        for box in inboxes.values():
            box.close()


def test_robot_liveliness_only_under_its_own_key(sessions: dict[str, Any]) -> None:
    op, r3 = sessions[OPERATOR_CN], sessions[robot_cn(3)]
    fake = r3.liveliness().declare_token(KEYS.alive(1))
    own = r3.liveliness().declare_token(KEYS.alive(3))
    try:
        deadline = time.monotonic() + DELIVERY_TIMEOUT_S
        seen: set[str] = set()
        while time.monotonic() < deadline and KEYS.alive(3) not in seen:
            seen = {str(r.ok.key_expr) for r in op.liveliness().get(KEYS.alive_all, timeout=1.0) if r.ok}
        assert KEYS.alive(3) in seen
        assert KEYS.alive(1) not in seen
    finally:
        fake.undeclare()
        own.undeclare()


def test_a_robot_cannot_start_or_stop_the_fleet(sessions: dict[str, Any]) -> None:
    listeners = {n: Inbox(sessions[n], KEYS.cmd_all) for n in (robot_cn(0), robot_cn(3), OPERATOR_CN)}
    states = Inbox(sessions[robot_cn(0)], f"{KEYS.prefix}/robot/*/state")
    time.sleep(0.3)
    try:
        r1 = sessions[robot_cn(1)]
        r1.put(KEYS.cmd("start"), json.dumps({"at_unix_s": time.time()}))
        r1.put(KEYS.cmd("stop"), json.dumps({"reason": "robot 1"}))
        r1.put(KEYS.cmd("estop"), json.dumps({"reason": "robot 1"}))
        r1.put(KEYS.state(1), b"after the commands")  # the marker: the commands went before it on this link
        assert states.wait_for(KEYS.state(1), b"after the commands")
        time.sleep(0.2)
        for name, box in listeners.items():
            assert box.got == [], name
    finally:
        states.close()
        for box in listeners.values():
            box.close()


def _ctl(port: int, zenoh_cfg: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "onboard.ctl", "--zenoh-config", str(zenoh_cfg), *args],
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def test_the_operator_starts_and_stops_the_fleet_with_onboard_ctl(
    router: int, pki: Pki, sessions: dict[str, Any], tmp_path: Path
) -> None:
    op_cfg = acl.write(client_config(router, pki, OPERATOR_CN), tmp_path / "operator.json5")
    r0 = sessions[robot_cn(0)]
    inbox = Inbox(r0, KEYS.cmd_all)
    time.sleep(0.3)
    try:
        before = time.time()
        out = _ctl(router, op_cfg, "start", "--in", "5")
        assert out.returncode == 0, out.stderr
        assert "start sent" in out.stdout
        with inbox._cv:
            assert inbox._cv.wait_for(
                lambda: any(k == KEYS.cmd("start") for k, _ in inbox.got), DELIVERY_TIMEOUT_S
            )
        payload = json.loads(dict(inbox.got)[KEYS.cmd("start")])
        assert before + 4.5 < payload["at_unix_s"] < time.time() + 5.5
        out = _ctl(router, op_cfg, "estop", "--reason", "test")
        assert out.returncode == 0, out.stderr
        assert inbox.wait_for(KEYS.cmd("estop"), json.dumps({"reason": "test"}).encode())
    finally:
        inbox.close()


def test_onboard_ctl_status_over_mutual_tls(
    router: int, pki: Pki, sessions: dict[str, Any], tmp_path: Path
) -> None:
    op_cfg = acl.write(client_config(router, pki, OPERATOR_CN), tmp_path / "operator.json5")
    tokens = [sessions[robot_cn(r.id)].liveliness().declare_token(KEYS.alive(r.id)) for r in FLEET.robots]
    stop = threading.Event()

    def publish_status() -> None:
        while not stop.is_set():
            for r in FLEET.robots:
                status = {"state": "READY", "unix_s": time.time(), "neighbours": {"0": {"age_ms": 12.0}}}
                sessions[robot_cn(r.id)].put(KEYS.status(r.id), json.dumps(status))
            stop.wait(0.2)

    t = threading.Thread(target=publish_status, daemon=True)
    t.start()
    try:
        out = _ctl(router, op_cfg, "status", "--wait", "1.0", "--json")
        assert out.returncode == 0, out.stderr + out.stdout
        doc = json.loads(out.stdout)
        assert [r["id"] for r in doc["robots"]] == [r.id for r in FLEET.robots]
        assert all(r["alive"] and r["status"]["state"] == "READY" for r in doc["robots"])
        assert all(0 <= r["status_age_s"] < 1.0 for r in doc["robots"])
    finally:
        stop.set()
        t.join()
        for tok in tokens:
            tok.undeclare()


def test_two_daemons_run_a_formation_through_the_secured_router(
    router: int, pki: Pki, tmp_path: Path
) -> None:
    """The real daemons (in-process, MCUs played by the firmware's own logic as in tests/test_daemon.py) with
    their rendered mutual-TLS client configurations: the leader's state reaches the follower through the ACL,
    the operator's start brings both to RUNNING, ``onboard-ctl status`` sees them, its estop stops both."""
    import asyncio
    import dataclasses

    from test_daemon import FakeMcu  # the daemon's own test double

    from onboard import logging as olog
    from onboard.core.statemachine import State
    from onboard.daemon import Daemon, DaemonOptions

    # the leader and robot 1 alone: a fleet of two (every robot a daemon watches is there)
    shape = dataclasses.replace(FLEET.shape, slots={k: FLEET.shape.slots[k] for k in (0, 1)}, edges=((0, 1),))
    cfg = dataclasses.replace(
        FLEET,
        robots=tuple(r for r in FLEET.robots if r.id in (0, 1)),
        shape=shape,
        sensors=dataclasses.replace(FLEET.sensors, calibration_s=0.5),
    )
    olog.configure("json", "warning")
    daemons: dict[int, Daemon] = {}
    mcus: dict[int, FakeMcu] = {}
    for rid in (0, 1):  # robot 1 reads robot 0
        path = acl.write(client_config(router, pki, robot_cn(rid)), tmp_path / f"robot-{rid}.json5")
        opts = DaemonOptions(
            fleet=cfg, robot_id=rid, serial_device="fake", baud=1, zenoh_config_file=str(path)
        )

        def factory(dev: str, baud: int, on_msg: Any, on_conn: Any, rid: int = rid) -> FakeMcu:
            mcus[rid] = FakeMcu(on_msg, on_conn)
            return mcus[rid]

        daemons[rid] = Daemon(opts, link_factory=factory)
    op_cfg = acl.write(client_config(router, pki, OPERATOR_CN), tmp_path / "operator.json5")
    op = open_session(client_config(router, pki, OPERATOR_CN))

    async def until(cond: Any, timeout: float = 20.0) -> None:
        t0 = time.monotonic()
        while not cond():
            assert time.monotonic() - t0 < timeout, json.dumps(
                {r: d.status() for r, d in daemons.items()}, default=str
            )
            await asyncio.sleep(0.01)

    async def main() -> None:
        tasks = [asyncio.ensure_future(d.run()) for d in daemons.values()]
        try:
            await until(lambda: all(d.sm.state is State.READY and d.bus.is_open for d in daemons.values()))
            await asyncio.sleep(0.3)
            op.put(KEYS.cmd("start"), json.dumps({"at_unix_s": time.time() + 0.3}))
            await until(lambda: all(d.sm.state is State.RUNNING for d in daemons.values()))
            await asyncio.sleep(0.3)
            assert daemons[1].cache.view(0, time.time(), time.monotonic()) is not None  # fresh leader state
            ctl = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "onboard.ctl", "--zenoh-config", str(op_cfg), "status", "--wait", "1.5",
                "--json", stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            out, err = await asyncio.wait_for(ctl.communicate(), 30)
            assert ctl.returncode == 1, err  # robots 2 and 3 are not there
            seen = {r["id"]: r for r in json.loads(out)["robots"]}
            assert [seen[i]["alive"] for i in range(4)] == [True, True, False, False]
            assert seen[0]["status"]["state"] == seen[1]["status"]["state"] == "RUNNING"
            assert seen[1]["status"]["neighbours"]["0"]["age_ms"] < 500
            op.put(KEYS.cmd("estop"), json.dumps({"reason": "test"}))
            await until(lambda: all(d.sm.state is State.STOPPED for d in daemons.values()))
        finally:
            for d in daemons.values():
                d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(asyncio.gather(*tasks), 10) == [0, 0]

    try:
        asyncio.run(main())
    finally:
        op.close()
    for rid, d in daemons.items():
        assert "emergency stop: test" in (d.sm.stop_cause or ""), rid
        assert mcus[rid].commands()[-1].torque_mnm == (0, 0, 0, 0)
