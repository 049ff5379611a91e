"""The assembled daemon, in-process: a real Zenoh router on 127.0.0.1, the MCU played by the firmware's
own session logic (firmware_protocol.mcu) behind an in-memory link, a robot standing still."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import random
import re
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from firmware_protocol import ACK_OUT_OF_RANGE, Ack, Arm, Config, Disarm, Message, TorqueCommand
from firmware_protocol.mcu import McuStateMachine
from onboard import logging as olog
from onboard import wire
from onboard.bus.commands import command_payload, send_command
from onboard.bus.config import DAEMON_ZENOH_RUNTIME, ZENOH_RUNTIME_ENV, router_config, session_config
from onboard.bus.keys import Keys
from onboard.core.config import FleetConfig
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.core.statemachine import State
from onboard.daemon import Daemon, DaemonOptions, Notifier
from onboard.fleetfile import load_scenario

pytestmark = pytest.mark.timeout(90)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeMcu:
    """An MCU at standstill behind an in-memory link: telemetry at 200 Hz from the firmware state machine."""

    def __init__(
        self, on_message: Callable[[Message], None], on_connection: Callable[[bool, str], None]
    ) -> None:
        self.on_message = on_message
        self.on_connection = on_connection
        self.mcu = McuStateMachine(firmware_id=0xF00D, now_us=0)
        self.t0 = time.monotonic()
        self.connected = True
        self.sent: list[tuple[Message, bool]] = []  # (message, MCU armed after it)
        self.daemon_state: Callable[[], State] = lambda: State.BOOT
        self.enabled_in: set[State] = set()  # daemon states in which an enabled command arrived
        self.rng = random.Random(1)
        self._closed = False

    def now_us(self) -> int:
        return int((time.monotonic() - self.t0) * 1e6) & 0xFFFFFFFF

    def counters(self) -> dict[str, Any]:
        return {"frames_out": len(self.sent)}

    def poll(self) -> int:  # delivers on arrival: nothing waits for a poll
        return 0

    def send(self, msg: Message) -> bool:
        if not self.connected:
            return False
        if isinstance(msg, TorqueCommand) and (msg.enable or msg.torque_mnm != (0, 0, 0, 0)):
            self.enabled_in.add(self.daemon_state())
        replies = self.mcu.on_message(msg, self.now_us())
        self.sent.append((msg, self.mcu.armed))
        loop = asyncio.get_running_loop()
        for r in replies:
            loop.call_soon(self.on_message, r)
        return True

    async def run(self) -> None:
        self.on_connection(True, "fake")
        while not self._closed:
            now = self.now_us()
            tick = self.mcu.tick(now)
            if tick.fault_report is not None:
                self.on_message(tick.fault_report)
            if tick.telemetry and self.connected:
                g = tuple(self.rng.randint(-2, 2) + b for b in (40, -20, 60))
                a = (self.rng.randint(-3, 3), self.rng.randint(-3, 3), 16384 + self.rng.randint(-3, 3))
                self.on_message(self.mcu.telemetry(now, (0, 0, 0, 0), g, a))  # type: ignore[arg-type]
            await asyncio.sleep(0.002)

    async def close(self) -> None:
        self._closed = True

    def commands(self) -> list[TorqueCommand]:
        return [m for m, _ in self.sent if isinstance(m, TorqueCommand)]


class RecordingNotifier(Notifier):
    def __init__(self) -> None:
        self.calls: list[str] = []

    def ready(self, status: str | None = None) -> None:
        self.calls.append("ready")

    def watchdog(self) -> None:
        if not self.calls or self.calls[-1] != "watchdog":
            self.calls.append("watchdog")

    def stopping(self, status: str | None = None) -> None:
        self.calls.append("stopping")


@pytest.fixture(scope="module")
def router_ep() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    from onboard.core.config import ZenohConfig

    s = zenoh.open(router_config(ZenohConfig(router_listen=(ep,))))
    try:
        yield ep
    finally:
        s.close()


def fleet(ep: str, name: str, **failsafe: float) -> FleetConfig:
    cfg = load_scenario("paper-experiment")
    sensors = dataclasses.replace(cfg.sensors, calibration_s=0.5)
    fs = dataclasses.replace(cfg.failsafe, **failsafe)
    return dataclasses.replace(
        cfg, name=name, sensors=sensors, failsafe=fs, zenoh=dataclasses.replace(cfg.zenoh, connect=(ep,))
    )


def make(
    cfg: FleetConfig, rid: int, tmp_path: Any = None, **kw: Any
) -> tuple[Daemon, list[FakeMcu], RecordingNotifier]:
    olog.configure("json", "warning")
    mcus: list[FakeMcu] = []

    def factory(dev: str, baud: int, on_msg: Any, on_conn: Any) -> FakeMcu:
        m = FakeMcu(on_msg, on_conn)
        mcus.append(m)
        return m

    record = None if tmp_path is None else str(tmp_path / f"rec{rid}.jsonl")
    opts = DaemonOptions(fleet=cfg, robot_id=rid, serial_device="fake", baud=1, record_path=record)
    n = RecordingNotifier()
    d = Daemon(opts, notifier=n, link_factory=factory, **kw)
    for m in mcus:
        m.daemon_state = lambda: d.sm.state
    return d, mcus, n


async def until(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        await asyncio.sleep(0.01)


def neighbour_state(
    rid: int,
    seq: int,
    x: float,
    y: float,
    status: State = State.RUNNING,
    t_ns: int | None = None,
    boot: int = 1,
) -> bytes:
    s = RobotState(x, y, 0.0, 0.0, 0.0, 0.0, 0.0)
    return wire.encode(
        NeighbourState(rid, seq, time.time_ns() if t_ns is None else t_ns, s, int(status), boot)
    )


class Peers:
    """Stand-ins for the robots a daemon watches: each publishes its state at 100 Hz from its own session,
    with a status that follows the daemon's (READY until it runs, then RUNNING) unless ``status`` is set."""

    def __init__(
        self, cfg: FleetConfig, ids: tuple[int, ...], d: Daemon, wall: Callable[[], float] = time.time
    ) -> None:
        self.keys = Keys.for_fleet(cfg.zenoh.key_prefix, cfg.name)
        self.ids = ids
        self.d = d
        self.wall = wall
        self.status: dict[int, State | None] = dict.fromkeys(ids)
        self.silent: set[int] = set()
        self.session = zenoh.open(session_config(cfg.zenoh))
        self._task: asyncio.Task[None] | None = None

    def _mirror(self) -> State:
        return State.RUNNING if self.d.sm.state in (State.RUNNING, State.STOPPING) else State.READY

    async def _run(self) -> None:
        seq = 0
        while True:
            seq += 1
            for j in self.ids:
                if j not in self.silent:
                    st = self.status[j] or self._mirror()
                    t_ns = int(self.wall() * 1e9)
                    payload = neighbour_state(j, seq, 0.0, 0.0, st, t_ns)
                    self.session.put(self.keys.state(j), payload)
                    if seq % 10 == 0:  # as a daemon does: its heartbeat, for those that only watch it
                        self.session.put(self.keys.heartbeat(j), payload)
            await asyncio.sleep(0.01)

    def start(self) -> Peers:
        self._task = asyncio.ensure_future(self._run())
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.session.close()


def test_leader_boot_to_running_and_sigterm(router_ep: str, tmp_path: Any) -> None:
    cfg = fleet(router_ep, "dl")
    keys = Keys.for_fleet("formation", "dl")
    d, mcus, notifier = make(cfg, 0, tmp_path)
    seen: list[State] = []
    beats: list[bytes] = []  # the heartbeat: every 10th state, for the robots that only watch this one

    async def main() -> tuple[int, float]:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()  # the leader's out-neighbours
        op = zenoh.open(session_config(cfg.zenoh))
        states: list[bytes] = []
        sub = op.declare_subscriber(keys.state(0), lambda s: states.append(s.payload.to_bytes()))
        status: list[bytes] = []
        sub2 = op.declare_subscriber(keys.status(0), lambda s: status.append(s.payload.to_bytes()))
        sub3 = op.declare_subscriber(keys.heartbeat(0), lambda s: beats.append(s.payload.to_bytes()))
        try:
            await until(lambda: d.sm.state is State.READY)
            seen.extend(t.dst for t in d.sm.history)
            await until(lambda: bool(states) and bool(status))
            n_before = len(mcus[0].commands())
            assert all(c.torque_mnm == (0, 0, 0, 0) and not c.enable for c in mcus[0].commands())
            at = time.time() + 0.5
            op.put(keys.cmd("start"), json.dumps({"at_unix_s": at}))
            await until(lambda: d.sm.state is State.RUNNING)
            assert time.time() >= at
            await asyncio.sleep(0.3)
            cmds = mcus[0].commands()[n_before:]
            assert any(c.enable and c.torque_mnm != (0, 0, 0, 0) for c in cmds)  # the leader accelerates
            st = wire.decode(states[-1], expected_id=0)
            assert st.status == int(State.RUNNING)
            js = json.loads(status[-1])
            assert js["robot"] == 0 and js["state"] in ("READY", "RUNNING")
            t0 = time.monotonic()
            d.request_shutdown("SIGTERM")
            rc = await asyncio.wait_for(task, 5)
            return rc, time.monotonic() - t0
        finally:
            sub.undeclare()
            sub2.undeclare()
            sub3.undeclare()
            op.close()
            await peers.stop()

    rc, took = asyncio.run(main())
    assert rc == 0 and took < 1.0
    assert beats and all(wire.decode(b, expected_id=0).seq % 10 == 0 for b in beats)
    assert seen == [State.LINK, State.CALIBRATE, State.READY]
    assert d.sm.state is State.STOPPED
    m = mcus[0]
    last_cmd = m.commands()[-1]
    assert last_cmd.torque_mnm == (0, 0, 0, 0) and not last_cmd.enable
    assert isinstance(m.sent[-1][0], Disarm) and not m.mcu.armed
    assert m.enabled_in == {State.RUNNING}  # never torque outside RUNNING
    assert notifier.calls[0] == "watchdog" and "ready" in notifier.calls and notifier.calls[-1] == "stopping"
    rows = [json.loads(x) for x in (tmp_path / "rec0.jsonl").read_text().splitlines()]
    assert rows[0]["meta"]["robot_id"] == 0
    running = [r for r in rows[1:] if r["0.state"] == int(State.RUNNING)]
    assert running and all(r["t_s"] >= 0 for r in running)
    assert all(r["0.tau_fl_nm"] == 0 for r in rows[1:] if r["0.state"] != int(State.RUNNING))
    assert any(r["0.tau_fl_nm"] != 0 for r in running) and running[0]["ref.v_mps"] == pytest.approx(0.1)


def test_follower_waits_for_fresh_neighbour_and_stops_when_it_goes_stale(router_ep: str) -> None:
    cfg = fleet(router_ep, "df", neighbour_timeout_s=0.3)
    keys = Keys.for_fleet("formation", "df")
    d, mcus, _ = make(cfg, 1)  # robot 1 reads robot 0

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        nb = zenoh.open(session_config(cfg.zenoh))
        peers = Peers(cfg, (3,), d).start()  # robot 3 reads robot 1
        try:
            await until(lambda: d.sm.state is State.READY)
            nb.put(keys.cmd("start"), json.dumps({"at_unix_s": time.time() + 0.2}))
            await asyncio.sleep(0.6)
            assert d.sm.state is State.READY  # start time passed, but no neighbour state yet
            assert all(not c.enable for c in mcus[0].commands())
            # robot 0 appears; also garbage on its key and a state claiming another id
            nb.put(keys.state(0), b"garbage")
            nb.put(keys.state(0), neighbour_state(2, 1, 0.67, -0.3))
            seq = 0
            while d.sm.state is not State.RUNNING:
                seq += 1
                nb.put(keys.state(0), neighbour_state(0, seq, 0.67, -0.3))
                await asyncio.sleep(0.01)
                assert seq < 500
            for _ in range(20):
                seq += 1
                nb.put(keys.state(0), neighbour_state(0, seq, 0.67, -0.3))
                await asyncio.sleep(0.01)
            assert d.sm.state is State.RUNNING
            t_last = time.monotonic()
            await until(lambda: d.sm.state is State.STOPPED, timeout=3)
            took = time.monotonic() - t_last
            assert 0.25 < took < 0.8, took
            assert "stale" in (d.sm.stop_cause or "")
            rej = d.cache.counters()[0]["rejected"]
            assert rej == {"length": 1, "id_mismatch": 1}
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            nb.close()
            await peers.stop()

    asyncio.run(main())
    assert mcus[0].enabled_in <= {State.RUNNING}
    ages = d.neighbour_age_stats()
    assert ages["neighbour_age_p50_ms"] is not None and 0 <= ages["neighbour_age_p50_ms"] < 100
    # the own state's put delay (tick start to put) was measured on the RUNNING ticks, and is a tick's work
    put50, put99 = ages["state_put_delay_p50_ms"], ages["state_put_delay_p99_ms"]
    assert put50 is not None and put99 is not None and 0 < put50 <= put99 < 10
    summary = d.summary()
    assert summary["states_rejected"] == 2 and summary["ticks"] > 0
    cmds = mcus[0].commands()
    assert cmds[-1].torque_mnm == (0, 0, 0, 0) and not cmds[-1].enable
    assert not mcus[0].mcu.armed


def test_estop_before_start_latches_and_never_arms(router_ep: str) -> None:
    cfg = fleet(router_ep, "de")
    keys = Keys.for_fleet("formation", "de")
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        op = zenoh.open(session_config(cfg.zenoh))
        try:
            await until(lambda: d.sm.state is State.READY)
            await until(lambda: d.bus.is_open)
            await asyncio.sleep(0.3)  # the command subscriber is declared with the session
            op.put(keys.cmd("estop"), json.dumps({"reason": "test"}))
            await until(lambda: d.sm.state is State.STOPPED)
            op.put(keys.cmd("start"), json.dumps({"at_unix_s": time.time()}))
            await asyncio.sleep(0.3)
            assert d.sm.state is State.STOPPED
            d.request_shutdown("SIGINT")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            op.close()

    asyncio.run(main())
    assert "emergency stop: test" in (d.sm.stop_cause or "")
    assert all(not c.enable for c in mcus[0].commands())
    assert not any(armed for _, armed in mcus[0].sent)
    assert mcus[0].enabled_in == set()


def test_lost_link_while_running_stops(router_ep: str) -> None:
    cfg = fleet(router_ep, "dk")
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()
        await until(lambda: d.sm.state is State.READY)
        d.sm.start_command(*[time.time()] * 2)
        await until(lambda: d.sm.state is State.RUNNING)
        mcus[0].connected = False  # telemetry stops, sends fail
        await until(lambda: d.sm.state is State.STOPPED, timeout=2)
        d.request_shutdown("SIGTERM")
        assert await asyncio.wait_for(task, 5) == 0
        await peers.stop()

    asyncio.run(main())
    assert "link lost" in (d.sm.stop_cause or "")


def test_follower_stops_when_its_in_neighbour_stops(router_ep: str) -> None:
    cfg = fleet(router_ep, "dc")
    keys = Keys.for_fleet("formation", "dc")
    d, mcus, _ = make(cfg, 2)  # robot 2 reads robot 0
    assert len(mcus) == 1

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        nb = zenoh.open(session_config(cfg.zenoh))
        peers = Peers(cfg, (3,), d).start()
        try:
            await until(lambda: d.sm.state is State.READY)
            d.sm.start_command(*[time.time()] * 2)
            seq = 0
            status = State.RUNNING
            while d.sm.state is not State.STOPPED:
                seq += 1
                if d.sm.state is State.RUNNING and seq > 50:
                    status = State.STOPPED
                nb.put(keys.state(0), neighbour_state(0, seq, 0.67, -0.3, status))
                await asyncio.sleep(0.01)
                assert seq < 1000
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            nb.close()
            await peers.stop()

    asyncio.run(main())
    assert d.sm.stop_cause == "in-neighbour 0 is STOPPED"
    assert any(t.dst is State.RUNNING for t in d.sm.history)


def test_onboard_process_against_the_mock_stm32(tmp_path: Any) -> None:
    """`onboard-router`, `hil-mock stm32` and `onboard` as real processes: boot to READY, start, run, SIGTERM:
    exit 0 within a second, the last command the board received is zero torque, the board is disarmed."""
    import os
    import signal
    import subprocess
    import sys
    import threading

    import yaml

    from onboard.core.config import fleet_to_data

    ep = f"tcp/127.0.0.1:{free_port()}"
    data = fleet_to_data(load_scenario("paper-experiment"))
    data["name"] = "proc"
    data["zenoh"]["connect"] = [ep]
    data["zenoh"]["router_listen"] = [ep]
    data["sensors"]["calibration_s"] = 0.5
    fleet_path = tmp_path / "fleet.yaml"
    fleet_path.write_text(yaml.safe_dump(data))
    py = sys.executable
    procs: list[subprocess.Popen[str]] = []

    def spawn(args: list[str], **kw: Any) -> subprocess.Popen[str]:
        p = subprocess.Popen([py, "-m", *args], text=True, **kw)
        procs.append(p)
        return p

    try:
        router = spawn(["onboard.router", "--config", str(fleet_path)], stdout=subprocess.PIPE)
        assert router.stdout is not None and "router up" in router.stdout.readline()
        summary = tmp_path / "mock.json"
        mock = spawn(
            [
                "hil_mock.stm32_cli",
                "stm32",
                "--config",
                str(fleet_path),
                "--id",
                "0",
                "--summary",
                str(summary),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        assert mock.stdout is not None
        dev = mock.stdout.readline().strip()
        log_path = tmp_path / "onboard.log"
        with open(log_path, "w") as log:
            d = spawn(
                ["onboard.cli", "--role", "leader", "--id", "0", "--config", str(fleet_path), "--serial", dev,
                 "--record", str(tmp_path / "rec.jsonl")],
                stdout=log,
                stderr=subprocess.STDOUT,
                env={k: v for k, v in os.environ.items() if k != ZENOH_RUNTIME_ENV},  # the daemon's default
            )  # fmt: skip

        def events() -> list[dict[str, Any]]:
            return [json.loads(x) for x in log_path.read_text().splitlines() if x.startswith("{")]

        def wait_for(pred: Callable[[list[dict[str, Any]]], bool], timeout: float = 15.0) -> None:
            t0 = time.monotonic()
            while not pred(events()):
                assert d.poll() is None, log_path.read_text()
                assert time.monotonic() - t0 < timeout, log_path.read_text()
                time.sleep(0.05)

        def reached(state: str) -> Callable[[list[dict[str, Any]]], bool]:
            return lambda ev: any(e.get("event") == "transition" and e.get("dst") == state for e in ev)

        wait_for(reached("READY"))
        wait_for(lambda ev: any(e.get("event") == "zenoh session open" for e in ev))
        opened = next(e for e in events() if e.get("event") == "zenoh session open")
        assert opened["zenoh_runtime"] == DAEMON_ZENOH_RUNTIME, opened
        # Zenoh's runtimes all handed to app: no rx-*, tx-*, acc-*, net-* thread (as by default)
        task = Path(f"/proc/{d.pid}/task")
        names = {(t / "comm").read_text().strip() for t in task.iterdir()}
        zenoh_threads = {n.split("-")[0] for n in names if re.fullmatch(r"(app|acc|tx|rx|net)-\d+", n)}
        assert zenoh_threads == {"app"}, names  # app-1 and on: its blocking pool
        cfg = load_scenario(str(fleet_path))
        op = zenoh.open(session_config(cfg.zenoh))
        keys = Keys.for_fleet("formation", "proc")
        peer_status = [State.READY]
        done = threading.Event()

        def peers() -> None:  # the leader's out-neighbours, 1 and 2, as stand-ins
            seq = 0
            while not done.wait(0.1):
                seq += 1
                for j in (1, 2):
                    op.put(keys.heartbeat(j), neighbour_state(j, seq, 0.0, 0.0, peer_status[0]))

        feeder = threading.Thread(target=peers, daemon=True)
        feeder.start()
        try:
            assert send_command(op, keys, "start", command_payload("start", at_unix_s=time.time() + 0.3))
            wait_for(reached("RUNNING"))
            peer_status[0] = State.RUNNING
            time.sleep(1.0)
        finally:
            done.set()
            feeder.join()
            op.close()
        t0 = time.monotonic()
        d.send_signal(signal.SIGTERM)
        rc = d.wait(5)
        took = time.monotonic() - t0
        mock.send_signal(signal.SIGTERM)
        mock.wait(5)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert rc == 0 and took < 1.0, (rc, took)
    ev = events()
    assert [e["dst"] for e in ev if e.get("event") == "transition"] == [
        "LINK", "CALIBRATE", "READY", "RUNNING", "STOPPING", "STOPPED"]  # fmt: skip
    assert all(e.get("cause") for e in ev if e.get("event") == "transition")
    st = json.loads(summary.read_text())
    assert st["last_command"]["torque_mnm"] == [0, 0, 0, 0] and st["last_command"]["enable"] is False
    assert st["armed"] is False and st["faults"] == []
    assert os.path.getsize(tmp_path / "rec.jsonl") > 0


def test_mcu_reset_is_a_lost_link_then_hello_and_calibration_again(router_ep: str) -> None:
    cfg = fleet(router_ep, "dr")
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        await until(lambda: d.sm.state is State.READY)
        mcus[0].mcu = McuStateMachine(firmware_id=0xF00D, now_us=mcus[0].now_us())  # reboot: handshake gone
        await until(lambda: len(d.sm.history) >= 6, timeout=5)  # LINK, CALIBRATE, READY again
        d.request_shutdown("SIGTERM")
        assert await asyncio.wait_for(task, 5) == 0

    asyncio.run(main())
    dst = [t.dst for t in d.sm.history]
    assert dst[:7] == [State.LINK, State.CALIBRATE, State.READY, State.LINK, State.CALIBRATE, State.READY,
                       State.STOPPING]  # fmt: skip
    assert "forgot the handshake" in d.sm.history[3].cause


def solo(cfg: FleetConfig) -> FleetConfig:
    """The fleet's leader alone (no out-neighbours to watch)."""
    shape = dataclasses.replace(cfg.shape, slots={0: cfg.shape.slots[0]}, edges=())
    return dataclasses.replace(cfg, robots=(cfg.robot(0),), shape=shape)


def test_a_wall_clock_step_while_running_does_not_move_the_fleet_time(router_ep: str) -> None:
    cfg = solo(fleet(router_ep, "dw"))
    step = [0.0]
    d, _, _ = make(cfg, 0, wall=lambda: time.time() + step[0])

    async def main() -> tuple[float, float]:
        task = asyncio.ensure_future(d.run())
        await until(lambda: d.sm.state is State.READY)
        d.sm.start_command(*[time.time()] * 2)
        await until(lambda: d.sm.state is State.RUNNING)
        await asyncio.sleep(0.2)
        before = d._fleet_time(d._wall(), time.monotonic())
        step[0] = 100.0  # chrony steps the clock by 100 s
        await asyncio.sleep(0.3)
        after = d._fleet_time(d._wall(), time.monotonic())
        assert d.sm.state is State.RUNNING  # not "duration reached"
        d.request_shutdown("SIGTERM")
        assert await asyncio.wait_for(task, 5) == 0
        assert before is not None and after is not None
        return before, after

    before, after = asyncio.run(main())
    assert 0.25 < after - before < 0.5


@pytest.mark.parametrize("body", [b"not json", b"[1, 2]", b"\xff\xfe"])
def test_a_stop_with_an_unreadable_body_still_stops_a_start_does_not_start(body: bytes) -> None:
    cfg = fleet("tcp/127.0.0.1:9", "du")
    d, _, _ = make(cfg, 0)
    d._on_command("start", body)
    assert d.sm.start_at_unix_s is None
    d._on_command("start", b'{"at_unix_s": "soon"}')
    assert d.sm.start_at_unix_s is None
    d._on_command("estop", body)
    assert d.sm.state is State.STOPPED and "unreadable body" in (d.sm.stop_cause or "")


def test_an_own_state_that_does_not_encode_is_counted_not_published(monkeypatch: pytest.MonkeyPatch) -> None:
    """An own state the wire format cannot carry (struct.error from the encoder) is not published but counted
    (states_unpublishable, in the summary too). A non-finite one does encode: its receivers reject it."""
    import struct

    from onboard.core.formation import initial_states

    cfg = fleet("tcp/127.0.0.1:9", "du")
    d, _, _ = make(cfg, 0)
    own = initial_states(cfg)[0]
    assert wire.encode(wire.NeighbourState(0, 1, 0, dataclasses.replace(own, x_m=math.nan), 4))

    def refuse(msg: object) -> bytes:
        raise struct.error("out of range")

    monkeypatch.setattr(wire, "encode", refuse)
    d._publish(own, None, {}, 1000.0)
    assert d.states_unpublishable == 1 and d.summary()["states_unpublishable"] == 1
    assert d.bus.published == 0


def test_ticks_are_phased_along_the_graph() -> None:
    from onboard.core.formation import Formation
    from onboard.daemon import _depths

    cfg = fleet("tcp/127.0.0.1:9", "dp")
    assert _depths(Formation.from_config(cfg)) == {0: 0, 1: 1, 2: 1, 3: 2}
    d, _, _ = make(cfg, 3, wall=lambda: 1000.0037)
    # robot 3 (depth 2) ticks at wall phase 2 · rates.phase_step_s (2 ms by default) of the 10 ms period
    assert cfg.rates.phase_step_s == 0.002
    assert d._phase_delay() == pytest.approx((2 * 0.002 - 0.0037) % 0.01, abs=1e-6)
    assert 0 <= d._phase_delay() < 0.01


def test_the_tick_timing_comes_from_the_fleet_file() -> None:
    """rates.phase_step_s sets the phase per hop; rates.neighbour_wait_s the gate's window, 0: no gate."""
    cfg = fleet("tcp/127.0.0.1:9", "dt")
    d, _, _ = make(cfg, 3)
    assert d.gate is not None and d.gate.max_wait_s == 0.004  # the defaults
    rates = dataclasses.replace(cfg.rates, phase_step_s=0.003, neighbour_wait_s=0.0)
    d, _, _ = make(dataclasses.replace(cfg, rates=rates), 3, wall=lambda: 1000.0037)
    assert d.gate is None
    assert d._phase_delay() == pytest.approx((2 * 0.003 - 0.0037) % 0.01, abs=1e-6)
    d, _, _ = make(dataclasses.replace(cfg, rates=dataclasses.replace(rates, neighbour_wait_s=0.002)), 1)
    assert d.gate is not None and d.gate.max_wait_s == 0.002
    assert make(cfg, 0)[0].gate is None  # the leader has no in-neighbours to wait for


def test_the_tick_spin_comes_from_the_fleet_file() -> None:
    """rates.tick_spin_s: 0 by default (the timerfd alone), else the timerfd sleeper spins that long."""
    from onboard.timer import TimerFdSleeper

    cfg = fleet("tcp/127.0.0.1:9", "ds")
    assert cfg.rates.tick_spin_s == 0.0
    d, _, _ = make(cfg, 1)
    if not isinstance(d.sleeper, TimerFdSleeper):
        pytest.skip("no timerfd on this platform")
    assert d.sleeper._spin_s == 0.0
    d, _, _ = make(dataclasses.replace(cfg, rates=dataclasses.replace(cfg.rates, tick_spin_s=0.0002)), 1)
    assert isinstance(d.sleeper, TimerFdSleeper) and d.sleeper._spin_s == 0.0002


def test_the_prepare_pass_comes_from_the_fleet_file() -> None:
    """rates.prepare_lead_s: 0.5 ms by default, the daemon's loop calls its prepare pass (the states and the
    telemetry received so far) that long before each deadline; 0: no prepare pass."""
    cfg = fleet("tcp/127.0.0.1:9", "dp")
    assert cfg.rates.prepare_lead() == 0.0005
    for rid in (0, 1):  # the leader too: its state is the first its out-neighbours wait for
        d, _, _ = make(cfg, rid)
        assert d.loop._prepare == d._prepare and d.loop._prepare_lead_s == 0.0005
    d, _, _ = make(dataclasses.replace(cfg, rates=dataclasses.replace(cfg.rates, prepare_lead_s=0.0)), 1)
    assert d.loop._prepare is None


def test_overruns_are_logged_with_wall_clock_times_at_most_ten_a_second(capsys: Any) -> None:
    from onboard.loop import Overrun

    cfg = fleet("tcp/127.0.0.1:9", "do")
    d, _, _ = make(cfg, 1, wall=lambda: 5000.0, mono=lambda: 100.0)
    olog.configure("json", "info")
    d.log = olog.get_logger(robot=1)
    for k in range(12):  # twelve overruns within one second: ten logged, two counted
        d._on_overrun(
            Overrun(
                deadline_s=99.0 + 0.05 * k, start_s=99.012 + 0.05 * k, done_s=99.013 + 0.05 * k, skipped=1
            )
        )
    d._on_overrun(
        Overrun(deadline_s=100.5, start_s=100.52, done_s=100.53, skipped=2)
    )  # a second later: logged
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if '"overrun"' in x]
    assert len(lines) == 11 and d.overruns_not_logged == 2
    first = lines[0]
    assert first["deadline_unix_s"] == pytest.approx(4999.0) and first["done_unix_s"] == pytest.approx(
        4999.013
    )
    assert (first["late_ms"], first["work_ms"], first["skipped"]) == (12.0, 1.0, 1)
    assert lines[-1]["skipped"] == 2 and d.summary()["overruns_not_logged"] == 2


def running_daemon(rid: int = 0) -> Daemon:
    """A daemon whose state machine was walked to RUNNING (no tasks run): for the command handlers."""
    d, _, _ = make(fleet("tcp/127.0.0.1:9", "dh"), rid)
    now = time.time()
    d.sm.booted(now)
    d.sm.hello(True, "", now)
    d.sm.calibrated("", now)
    d.sm.start_command(now, now)
    d.sm.tick(now, None)
    assert d.sm.state is State.RUNNING
    return d


HOSTILE_BODIES = [
    b"[" * 100_000 + b"]" * 100_000,  # nested far beyond the parser's recursion limit (and the size cap)
    b"[" * 2000 + b"]" * 2000,  # within the size cap, still too deep for the parser
    b'{"reason": ' + b"[" * 1500 + b"]" * 1500 + b"}",
    b'{"reason": ' + b"9" * 401 + b"}",
    b'{"reason": "' + b"x" * 10_000 + b'"}',
    b"\xff\xfe",
    b"not json",
    b"null",
]


@pytest.mark.parametrize("name", ["stop", "estop"])
@pytest.mark.parametrize("body", HOSTILE_BODIES, ids=range(len(HOSTILE_BODIES)))
def test_a_stop_or_estop_stops_a_running_robot_whatever_its_body(name: str, body: bytes) -> None:
    """Before: a deeply nested body raised RecursionError in the handler before its "stop anyway" fallback,
    and the robot kept RUNNING. Now parse_command never raises and the stop stands."""
    d = running_daemon()
    d._on_command(name, body)
    assert d.sm.state is State.STOPPING
    assert len(d.sm.stop_cause or "") < 300


@pytest.mark.parametrize(
    "body",
    [b'{"at_unix_s": ' + b"9" * 401 + b"}", b'{"at_unix_s": 1e999}', b'{"at_unix_s": ' + b"[" * 3000 + b"}"],
)
def test_a_start_with_a_hostile_body_is_ignored_without_raising(body: bytes) -> None:
    """Before: a start whose at_unix_s was a 401-digit integer raised OverflowError in the handler."""
    d, _, _ = make(fleet("tcp/127.0.0.1:9", "dh"), 0)
    d._on_command("start", body)
    assert d.sm.start_at_unix_s is None and d.commands_unreadable == 1


def test_a_start_in_the_past_or_too_far_ahead_is_refused_by_the_daemon() -> None:
    d, _, _ = make(fleet("tcp/127.0.0.1:9", "ds"), 0)
    now = time.time()
    for at in (now - 30.0, now + 10 * 365 * 86400.0, now + d.cfg.failsafe.max_start_ahead_s + 5):
        d._on_command("start", json.dumps({"at_unix_s": at}).encode())
        assert d.sm.start_at_unix_s is None
    d._on_command("start", json.dumps({"at_unix_s": now + 5}).encode())
    assert d.sm.start_at_unix_s == pytest.approx(now + 5)


def test_a_halt_from_another_robot_stops_a_running_robot_under_the_fleet_policy() -> None:
    d = running_daemon(0)
    d._on_halt(3, b'{"robot": 3, "cause": "\\u001b[2Jlink lost"}')
    assert d.sm.state is State.STOPPING and d.halts_received == 1
    assert d.sm.stop_cause == "fleet halt: robot 3: \\x1b[2Jlink lost"  # escaped, never raw


def test_the_board_is_armed_only_just_before_the_start(router_ep: str) -> None:
    """Before: a start 10 years ahead armed the board at once and kept it armed. Now the board is armed
    failsafe.arm_lead_s before the start time, not earlier."""
    cfg = fleet(router_ep, "da")
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()
        try:
            await until(lambda: d.sm.state is State.READY and d.board.configured)
            at = time.time() + 1.5
            d._on_command("start", json.dumps({"at_unix_s": at}).encode())
            await until(lambda: mcus[0].mcu.armed, timeout=3)
            lead = at - time.time()
            assert 0.3 < lead <= cfg.failsafe.arm_lead_s + 0.02, lead
            await until(lambda: d.sm.state is State.RUNNING, timeout=3)
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            await peers.stop()

    asyncio.run(main())


def refusing_fleet(ep: str, name: str, **changes: Any) -> FleetConfig:
    """A fleet file the motor board must refuse (built past the loader's checks, as a stale file would be)."""
    cfg = fleet(ep, name)
    serial = dataclasses.replace(cfg.serial, **{k: v for k, v in changes.items() if k == "watchdog_ms"})
    rates = dataclasses.replace(cfg.rates, **{k: v for k, v in changes.items() if k == "telemetry_hz"})
    ctl = dataclasses.replace(cfg.controller, **{k: v for k, v in changes.items() if k == "torque_limit_nm"})
    return dataclasses.replace(cfg, serial=serial, rates=rates, controller=ctl)


@pytest.mark.parametrize(
    "change",
    [{"torque_limit_nm": 70.0}, {"torque_limit_nm": 40.0}, {"watchdog_ms": 5000}, {"telemetry_hz": 1500.0}],
    ids=lambda c: next(iter(c)) + "=" + str(next(iter(c.values()))),
)
def test_a_config_the_board_refuses_never_leads_to_arming(router_ep: str, change: dict[str, Any]) -> None:
    """Before: 70 N·m raised a ProtocolValueError in the Hello handler (daemon stuck in CALIBRATE); 40 N·m,
    5 s or 1500 Hz were refused by the board and the daemon armed anyway on the board's defaults. Now the
    daemon latches STOPPED with the cause and never sends an Arm."""
    cfg = refusing_fleet(router_ep, "dz", **change)
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        await until(lambda: d.sm.state is State.STOPPED, timeout=5)
        d._on_command("start", json.dumps({"at_unix_s": time.time() + 0.1}).encode())
        await asyncio.sleep(0.3)
        d.request_shutdown("SIGTERM")
        assert await asyncio.wait_for(task, 5) == 0

    asyncio.run(main())
    assert "motor board refused" in (d.sm.stop_cause or "")
    assert not any(isinstance(m, Arm) for m, _ in mcus[0].sent)
    assert not any(armed for _, armed in mcus[0].sent)


def test_a_config_refused_on_the_wire_latches_stopped(router_ep: str) -> None:
    """The board's own refusal (its limits could differ from ours: another firmware) is honoured too."""
    cfg = fleet(router_ep, "dy")
    d, mcus, _ = make(cfg, 0)

    def refuse(msg: Message, now_us: int, orig: Callable[..., list[Message]]) -> list[Message]:
        if isinstance(msg, Config):
            return [Ack(Config.TYPE, msg.seq, ACK_OUT_OF_RANGE)]
        return orig(msg, now_us)

    orig = mcus[0].mcu.on_message
    mcus[0].mcu.on_message = lambda m, t: refuse(m, t, orig)  # type: ignore[method-assign]

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        await until(lambda: d.sm.state is State.STOPPED, timeout=5)
        d.request_shutdown("SIGTERM")
        assert await asyncio.wait_for(task, 5) == 0

    asyncio.run(main())
    assert "refused" in (d.sm.stop_cause or "") and "out_of_range" in (d.sm.stop_cause or "")
    assert not any(isinstance(m, Arm) for m, _ in mcus[0].sent)


@pytest.mark.parametrize("policy", ["fleet", "downstream"])
def test_the_leader_stops_when_it_loses_the_robots_that_follow_it(router_ep: str, policy: str) -> None:
    """Before: with the router killed the followers stopped, the leader drove on alone for 12 s. Now it
    watches its out-neighbours: under the fleet policy losing one stops it; under downstream, losing all."""
    cfg = fleet(router_ep, f"dl{policy[0]}", neighbour_timeout_s=0.3)
    cfg = dataclasses.replace(cfg, failsafe=dataclasses.replace(cfg.failsafe, stop_policy=policy))
    keys = Keys.for_fleet("formation", cfg.name)
    d, _, _ = make(cfg, 0)
    halts: list[bytes] = []

    async def main() -> float:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()
        sub = peers.session.declare_subscriber(keys.halt_all, lambda s: halts.append(s.payload.to_bytes()))
        try:
            await until(lambda: d.sm.state is State.READY and d.board.configured)
            d._on_command("start", json.dumps({"at_unix_s": time.time() + 0.2}).encode())
            await until(lambda: d.sm.state is State.RUNNING)
            await asyncio.sleep(0.5)
            peers.silent.add(1)
            await asyncio.sleep(0.6)
            assert (d.sm.state is State.RUNNING) == (policy == "downstream")
            peers.silent.add(2)  # now every robot it watches is gone (the router died)
            t0 = time.monotonic()
            await until(lambda: d.sm.state is State.STOPPED, timeout=3)
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
            await asyncio.sleep(0.1)
            return time.monotonic() - t0
        finally:
            sub.undeclare()
            await peers.stop()

    took = asyncio.run(main())
    assert "out-neighbour" in (d.sm.stop_cause or "") and "stale" in (d.sm.stop_cause or "")
    if policy == "fleet":  # its own stop is told to the fleet; downstream tells nobody
        assert halts and json.loads(halts[0])["robot"] == 0 and d.halts_sent == 1
    else:
        assert took < 1.0 and not halts and "lost every out-neighbour" in (d.sm.stop_cause or "")


def test_a_follower_does_not_start_while_its_in_neighbour_is_only_ready_and_misses_the_start(
    router_ep: str,
) -> None:
    """Before: a follower started (drove off towards its slot) while the leader it reads stood READY. Now
    it waits for the in-neighbour to be RUNNING, and after start_grace_s it cancels and halts the fleet."""
    cfg = fleet(router_ep, "dm")
    keys = Keys.for_fleet("formation", "dm")
    d, mcus, _ = make(cfg, 1)  # reads 0, read by 3
    halts: list[bytes] = []

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (0, 3), d).start()
        peers.status[0] = State.READY  # the leader never starts
        sub = peers.session.declare_subscriber(keys.halt_all, lambda s: halts.append(s.payload.to_bytes()))
        try:
            await until(lambda: d.sm.state is State.READY and d.board.configured)
            d._on_command("start", json.dumps({"at_unix_s": time.time() + 0.1}).encode())
            await until(lambda: any(t.missed_start for t in d.sm.history), timeout=4)
            await asyncio.sleep(0.2)
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            sub.undeclare()
            await peers.stop()

    asyncio.run(main())
    assert State.RUNNING not in [t.dst for t in d.sm.history]
    assert mcus[0].enabled_in == set()
    missed = next(t for t in d.sm.history if t.missed_start)
    assert "in-neighbour 0 is READY" in missed.cause
    assert halts and "start missed" in json.loads(halts[0])["cause"]


def test_a_network_stop_is_cleared_by_a_new_start_and_the_robot_runs_again(router_ep: str) -> None:
    cfg = fleet(router_ep, "dn", neighbour_timeout_s=0.3)
    keys = Keys.for_fleet("formation", "dn")
    d, mcus, _ = make(cfg, 0)  # the leader; robots 1 and 2 read it (fleet policy: it watches them)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()
        op = zenoh.open(session_config(cfg.zenoh))
        try:
            await until(lambda: d.sm.state is State.READY)
            await asyncio.sleep(0.3)  # the command subscriber is declared with the session
            op.put(keys.cmd("start"), json.dumps({"at_unix_s": time.time() + 0.3}))
            await until(lambda: d.sm.state is State.RUNNING)
            peers.silent = {1, 2}  # the network is gone
            await until(lambda: d.sm.state is State.STOPPED, timeout=3)
            assert "out-neighbour" in (d.sm.stop_cause or "") and not d.sm.latched
            assert not mcus[0].mcu.armed
            n_enabled = sum(c.enable for c in mcus[0].commands())
            peers.silent = set()  # back; the operator starts again
            await asyncio.sleep(0.2)
            assert d.sm.state is State.STOPPED  # not by itself
            op.put(keys.cmd("start"), json.dumps({"at_unix_s": time.time() + 0.6}))
            await until(lambda: d.sm.state is State.READY, timeout=2)
            await until(lambda: d.sm.state is State.RUNNING, timeout=3)
            await asyncio.sleep(0.3)
            assert d.sm.restarts == 1 and d.status()["restarts"] == 1
            assert mcus[0].mcu.armed and sum(c.enable for c in mcus[0].commands()) > n_enabled
            assert d.sm.t_s(time.time()) is not None and 0.0 < d.sm.t_s(time.time()) < 1.0  # type: ignore[operator]
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            op.close()
            await peers.stop()

    asyncio.run(main())
    assert mcus[0].enabled_in <= {State.RUNNING}
    dst = [t.dst for t in d.sm.history]
    assert dst.count(State.RUNNING) == 2 and dst[-1] is State.STOPPED and d.sm.latched  # SIGTERM latches


def test_an_mcu_reset_while_running_stops_then_a_new_start_recalibrates_and_rearms(router_ep: str) -> None:
    cfg = fleet(router_ep, "dz")
    d, mcus, _ = make(cfg, 0)

    async def main() -> None:
        task = asyncio.ensure_future(d.run())
        peers = Peers(cfg, (1, 2), d).start()
        try:
            await until(lambda: d.sm.state is State.READY)
            d.sm.start_command(*[time.time()] * 2)
            await until(lambda: d.sm.state is State.RUNNING)
            mcus[0].mcu = McuStateMachine(firmware_id=0xF00D, now_us=mcus[0].now_us())  # reboot
            await until(lambda: d.sm.state is State.STOPPED, timeout=3)
            assert d.sm.relink and not d.sm.latched
            await asyncio.sleep(0.3)
            assert not mcus[0].mcu.armed  # nothing re-arms it on its own
            now = time.time()
            assert d.sm.start_command(now + 2.0, now)
            assert d.sm.state is State.LINK
            await until(lambda: d.sm.state is State.READY, timeout=3)  # hello, Config, calibration again
            await until(lambda: d.sm.state is State.RUNNING, timeout=3)
            await asyncio.sleep(0.2)
            assert mcus[0].mcu.armed
            d.request_shutdown("SIGTERM")
            assert await asyncio.wait_for(task, 5) == 0
        finally:
            await peers.stop()

    asyncio.run(main())
    assert mcus[0].enabled_in <= {State.RUNNING}
    seq = [(t.src, t.dst) for t in d.sm.history]
    i = seq.index((State.STOPPED, State.LINK))
    assert seq[i + 1 : i + 4] == [
        (State.LINK, State.CALIBRATE),
        (State.CALIBRATE, State.READY),
        (State.READY, State.RUNNING),
    ]
