"""The Zenoh bus over a real router on 127.0.0.1 (random free port, multicast scouting off), two sessions."""

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from onboard import wire
from onboard.bus.commands import command_payload, send_command
from onboard.bus.config import (
    DAEMON_ZENOH_RUNTIME,
    ZENOH_RUNTIME_ENV,
    router_config,
    session_config,
    zenoh_runtime_default,
)
from onboard.bus.keys import Keys
from onboard.bus.session import Bus
from onboard.core.config import ZenohConfig
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def router() -> Iterator[ZenohConfig]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    z = ZenohConfig(connect=(ep,), router_listen=(ep,), lease_ms=1000)
    s = zenoh.open(router_config(z))
    try:
        yield z
    finally:
        s.close()


def test_keys() -> None:
    k = Keys.for_fleet("formation", "paper-experiment")
    assert k.state(2) == "formation/paper-experiment/robot/2/state"
    assert k.alive(2) == "formation/paper-experiment/robot/2/alive"
    assert k.status(2) == "formation/paper-experiment/robot/2/status"
    assert k.cmd("start") == "formation/paper-experiment/cmd/start"
    assert k.robot_id_of("formation/paper-experiment/robot/17/state") == 17
    assert k.robot_id_of("other/x") is None
    for bad in ("a/b", "a*", "", "x y"):
        with pytest.raises(ValueError):
            Keys.for_fleet("formation", bad)


def test_session_config_defaults() -> None:
    z = ZenohConfig()
    c = session_config(z)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(session_config(z, mode="peer").get_json("mode")) == "peer"
    r = router_config(z)
    assert json.loads(r.get_json("mode")) == "router"
    assert json.loads(r.get_json("scouting/delay")) == 0
    assert json.loads(r.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


class Inbox:
    def __init__(self) -> None:
        self.states: list[tuple[int, bytes]] = []
        self.alive: list[tuple[int, bool]] = []
        self.cmds: list[tuple[str, bytes]] = []
        self.threads: set[int] = set()
        self.arrivals: list[tuple[float, float]] = []

    def bus(self, cfg: Any, keys: Keys, rid: int, nbs: tuple[int, ...]) -> Bus:
        import threading

        def on_state(j: int, p: bytes, wall: float, mono: float) -> None:
            self.threads.add(threading.get_ident())
            self.states.append((j, p))
            self.arrivals.append((wall, mono))

        return Bus(
            cfg,
            keys,
            rid,
            nbs,
            on_state=on_state,
            on_alive=lambda j, a: self.alive.append((j, a)),
            on_command=lambda n, p: self.cmds.append((n, p)),
        )


async def until(cond: Any, timeout: float = 5.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        await asyncio.sleep(0.01)


def newest_seq(bus: Bus) -> int:
    """The sequence number of the newest state ``bus`` has queued (a peek: nothing is delivered)."""
    return wire.decode(bus._states[-1][1]).seq


def state(rid: int, seq: int) -> bytes:
    return wire.encode(NeighbourState(rid, seq, time.time_ns(), RobotState(1, 2, 0, 0.1, 0, 0, 0), 3))


def test_two_sessions_through_the_router(router: ZenohConfig) -> None:
    import threading

    keys = Keys.for_fleet("formation", "t")

    async def main() -> None:
        loop_thread = threading.get_ident()
        a_in, b_in = Inbox(), Inbox()
        a = a_in.bus(session_config(router), keys, 0, ())
        b = b_in.bus(session_config(router), keys, 1, (0,))  # 1 reads 0
        c = Inbox().bus(session_config(router), keys, 2, ())  # an outsider robot 2
        try:
            await asyncio.gather(a.open(), b.open(), c.open())
            await until(lambda: (0, True) in b_in.alive)  # liveliness of the in-neighbour
            for seq in range(20):
                a.publish_state(state(0, seq))
                c.publish_state(state(2, seq))  # not an in-neighbour of 1: never delivered
                b.publish_state(state(1, seq))  # 0 has no in-neighbours: never delivered to 0
                await asyncio.sleep(0.005)
            # 19 of the 20 at least (the first may go before the subscription reached the router), and the
            # newest: the last one can still be on its way when the count is reached
            await until(lambda: b.queued_states >= 19 and newest_seq(b) == 19)
            assert b_in.states == []  # queued, not delivered until the loop drains them
            t_drain = (time.time(), time.monotonic())
            assert b.deliver_states() >= 19 and a.deliver_states() == 0 and c.deliver_states() == 0
            assert {j for j, _ in b_in.states} == {0}
            assert a_in.states == []
            assert wire.decode(b_in.states[-1][1], expected_id=0).seq == 19
            assert b_in.threads == {loop_thread}  # handed to the loop, not run on zenoh's thread
            # stamped at arrival, in order, before the drain
            assert all(w <= t_drain[0] and m <= t_drain[1] for w, m in b_in.arrivals)
            assert [m for _, m in b_in.arrivals] == sorted(m for _, m in b_in.arrivals)
            assert b.received == len(b_in.states) and b.states_dropped == 0
            # a fleet command from an operator session
            op = zenoh.open(session_config(router))
            try:
                op.put(keys.cmd("start"), json.dumps({"at_unix_s": 123.5}))
                op.put(keys.cmd("estop"), b"{}")
                await until(lambda: len(b_in.cmds) >= 2 and len(a_in.cmds) >= 2)
            finally:
                op.close()
            # two keys: their relative order is not guaranteed
            assert sorted(b_in.cmds) == [("estop", b"{}"), ("start", b'{"at_unix_s": 123.5}')]
            # the neighbour leaves: its liveliness token goes at once
            a.close()
            await until(lambda: (0, False) in b_in.alive)
        finally:
            for x in (a, b, c):
                x.close()
        assert not b.is_open

    asyncio.run(main())


def test_status_publisher(router: ZenohConfig) -> None:
    keys = Keys.for_fleet("formation", "t")
    got: list[bytes] = []

    async def main() -> None:
        a = Inbox().bus(session_config(router), keys, 4, ())
        obs = zenoh.open(session_config(router))
        sub = obs.declare_subscriber(keys.status_all, lambda s: got.append(s.payload.to_bytes()))
        try:
            await a.open()
            await asyncio.sleep(0.2)
            a.publish_status(json.dumps({"state": "READY"}).encode())
            await until(lambda: bool(got))
        finally:
            sub.undeclare()
            obs.close()
            a.close()

    asyncio.run(main())
    assert json.loads(got[0]) == {"state": "READY"}


def test_open_does_not_block_the_loop_and_close_while_opening() -> None:
    """A client whose router is not there: open() waits, the loop keeps running, close() ends it."""
    z = ZenohConfig(connect=(f"tcp/127.0.0.1:{free_port()}",))

    async def main() -> int:
        bus = Inbox().bus(session_config(z), Keys("f/x"), 0, ())
        task = asyncio.ensure_future(bus.open())
        ticks = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:
            await asyncio.sleep(0.01)
            ticks += 1
        assert not task.done()
        bus.close()
        task.cancel()
        return ticks

    assert asyncio.run(main()) > 20


def test_frozen_neighbour_noticed_within_about_a_second(router: ZenohConfig) -> None:
    """A session that stops answering (not closed) loses its liveliness token after the lease."""
    import os
    import signal
    import subprocess
    import sys

    keys = Keys.for_fleet("formation", "t")
    code = (
        "import zenoh, json, sys, time\n"
        "c = zenoh.Config()\n"
        f"c.insert_json5('mode', '\"client\"')\n"
        f"c.insert_json5('connect/endpoints', json.dumps({list(router.connect)!r}))\n"
        "c.insert_json5('scouting/multicast/enabled', 'false')\n"
        "c.insert_json5('transport/link/tx/lease', '1000')\n"
        "s = zenoh.open(c)\n"
        f"t = s.liveliness().declare_token({keys.alive(0)!r})\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)

    async def main() -> float:
        inbox = Inbox()
        b = inbox.bus(session_config(router), keys, 1, (0,))
        try:
            await b.open()
            assert p.stdout is not None
            await asyncio.get_running_loop().run_in_executor(None, p.stdout.readline)
            await until(lambda: (0, True) in inbox.alive)
            os.kill(p.pid, signal.SIGSTOP)  # frozen: the TCP connection stays open
            t0 = time.monotonic()
            await until(lambda: (0, False) in inbox.alive, timeout=5.0)
            return time.monotonic() - t0
        finally:
            b.close()

    try:
        dt = asyncio.run(main())
    finally:
        p.kill()
        p.wait()
    assert dt < 1.5


def test_command_payloads() -> None:
    assert json.loads(command_payload("start", at_unix_s=12.5)) == {"at_unix_s": 12.5}
    assert json.loads(command_payload("stop")) == {}
    assert json.loads(command_payload("estop", reason="wall")) == {"reason": "wall"}
    with pytest.raises(ValueError):
        command_payload("start")
    with pytest.raises(ValueError):
        command_payload("jump")


def test_send_command_waits_for_a_subscriber(router: ZenohConfig) -> None:
    keys = Keys.for_fleet("formation", "t")

    async def main() -> tuple[list[tuple[str, bytes]], bool]:
        inbox = Inbox()
        bus = inbox.bus(session_config(router), keys, 0, ())
        op = zenoh.open(session_config(router))
        try:
            await bus.open()
            loop = asyncio.get_running_loop()
            payload = command_payload("stop", reason="test")
            matched = await loop.run_in_executor(None, lambda: send_command(op, keys, "stop", payload))
            await until(lambda: bool(inbox.cmds))
            alone = await loop.run_in_executor(
                None, lambda: send_command(op, Keys("nobody/x"), "stop", payload, wait_s=0.1)
            )
            assert not alone
            return inbox.cmds, matched
        finally:
            op.close()
            bus.close()

    cmds, matched = asyncio.run(main())
    assert matched and cmds == [("stop", b'{"reason": "test"}')]


def test_a_best_effort_link_is_a_second_locator_of_the_same_session() -> None:
    from onboard.bus.config import client_config_data, router_config
    from onboard.core.config import ZenohConfig

    z = ZenohConfig()
    plain = client_config_data(z, connect=["tcp/10.0.0.1:7447"])
    assert plain["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"] and "unicast" not in plain["transport"]
    both = client_config_data(z, connect=["tcp/10.0.0.1:7447"], best_effort="udp/10.0.0.1:7447")
    assert both["connect"]["endpoints"] == [
        {"strategy": "allOf", "locators": ["tcp/10.0.0.1:7447?rel=1", "udp/10.0.0.1:7447?rel=0"]}
    ]
    assert both["transport"]["unicast"] == {"max_links": 2}
    with pytest.raises(ValueError, match="beside one reliable endpoint"):
        client_config_data(z, connect=["tcp/a:1", "tcp/b:1"], best_effort="udp/a:1")
    zenoh.Config.from_json5(json.dumps(both))  # Zenoh takes it
    assert json.loads(router_config(z).get_json("transport/unicast/max_links")) == 2


class RecordingSession:
    """Stands in for a zenoh.Session in Bus._declare: records every key declared, and how."""

    def __init__(self) -> None:
        self.publishers: list[str] = []
        self.subscribers: list[str] = []
        self.tokens: list[str] = []
        self.alive_subscribers: list[str] = []

    class _Declared:
        def undeclare(self) -> None:
            return None

    def declare_publisher(self, key: str, **_: object) -> Any:
        self.publishers.append(key)
        return self._Declared()

    def declare_subscriber(self, key: str, _cb: object, **_: object) -> Any:
        self.subscribers.append(key)
        return self._Declared()

    def liveliness(self) -> Any:
        outer = self

        class _Liveliness:
            def declare_token(self, key: str) -> Any:
                outer.tokens.append(key)
                return outer._Declared()

            def declare_subscriber(self, key: str, _cb: object, **_: object) -> Any:
                outer.alive_subscribers.append(key)
                return outer._Declared()

        return _Liveliness()


def declared(in_neighbours: tuple[int, ...], watched: tuple[int, ...], halts: bool) -> RecordingSession:
    k = Keys.for_fleet("formation", "big")
    bus = Bus(
        ZenohConfig(),
        k,
        5,
        in_neighbours,
        on_state=lambda *_: None,
        on_alive=lambda *_: None,
        on_command=lambda *_: None,
        on_halt=(lambda *_: None) if halts else None,
        watched=watched,
    )
    s = RecordingSession()
    bus._declare(s)
    return s


def test_a_robot_subscribes_to_its_in_neighbours_and_watched_robots_only() -> None:
    """What a daemon is sent is bounded by its degree (docs/daemon.md, "Network budget"): the in-neighbours'
    states, the watched robots' heartbeats, their liveliness, the commands and the (rare) halts; no other
    robot's key and no wildcard but the halts'."""
    p = "formation/big"
    s = declared((1, 2), (7, 2), halts=True)  # 2 is both: read at the full rate, not also as a heartbeat
    assert sorted(s.subscribers) == sorted(
        [
            f"{p}/robot/1/state",
            f"{p}/robot/2/state",
            f"{p}/robot/7/heartbeat",
            f"{p}/cmd/start",
            f"{p}/cmd/stop",
            f"{p}/cmd/estop",
            f"{p}/robot/*/halt",
        ]
    )
    assert sorted(s.alive_subscribers) == [f"{p}/robot/{j}/alive" for j in (1, 2, 7)]
    assert s.tokens == [f"{p}/robot/5/alive"]
    assert all(key.startswith(f"{p}/robot/5/") for key in s.publishers)
    assert not any("*" in key for key in s.subscribers + s.alive_subscribers if not key.endswith("/halt"))
    lone = declared((), (), halts=False)  # the leader of a fleet with no out-neighbours: the commands only
    assert sorted(lone.subscribers) == [f"{p}/cmd/estop", f"{p}/cmd/start", f"{p}/cmd/stop"]
    assert lone.alive_subscribers == []


def test_the_daemons_zenoh_runtime_is_a_default_an_operator_can_override() -> None:
    env: dict[str, str] = {}
    assert zenoh_runtime_default(env) == DAEMON_ZENOH_RUNTIME
    assert env == {ZENOH_RUNTIME_ENV: DAEMON_ZENOH_RUNTIME}
    own = {ZENOH_RUNTIME_ENV: "(rx: (worker_threads: 2))"}  # e.g. Zenoh's defaults, from a systemd drop-in
    assert zenoh_runtime_default(own) == "(rx: (worker_threads: 2))"
    assert own == {ZENOH_RUNTIME_ENV: "(rx: (worker_threads: 2))"}


def test_an_unparsable_zenoh_runtime_is_a_clear_error_not_a_dead_open() -> None:
    """Zenoh panics on a ZENOH_RUNTIME it cannot parse; open() raises ZenohPanicError naming the variable
    (read once per process: so in a child)."""
    child = (
        "import asyncio\n"
        "from onboard.bus.config import session_config\n"
        "from onboard.bus.keys import Keys\n"
        "from onboard.bus.session import Bus, ZenohPanicError\n"
        "from onboard.core.config import ZenohConfig\n"
        "z = ZenohConfig(mode='peer', connect=())\n"
        "bus = Bus(session_config(z), Keys('f/x'), 0, (), on_state=print, on_alive=print, on_command=print)\n"
        "async def main():\n"
        "    try:\n"
        "        await asyncio.wait_for(bus.open(), 10)\n"
        "    except ZenohPanicError as e:\n"
        "        print('ERROR', e)\n"
        "asyncio.run(main())\n"
    )
    env = dict(os.environ, ZENOH_RUNTIME="not ron", RUST_BACKTRACE="0")
    r = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("ERROR"))
    assert "zenoh panicked while opening the session" in line and "ZENOH_RUNTIME='not ron'" in line, line
