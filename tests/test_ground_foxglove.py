"""The live view (onboard/ground/foxglove.py) over a real fleet: ``hil-mock fleet`` with two robots (a router,
two daemons, two mock boards) and ``onboard-ctl foxglove`` beside it, read by a client of our own that speaks
the Foxglove WebSocket protocol: JSON ``serverInfo`` and ``advertise``, a JSON ``subscribe``, binary message
data ``0x01 | u32 subscription | u64 time | payload``. The client offers both subprotocol names,
``foxglove.websocket.v1`` and ``foxglove.sdk.v1``, the same protocol under its new name; foxglove-sdk 0.30's
server accepts only the new one (it answers 400 to a client offering only the old). And the Foxglove
messages of a scene, without a server."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import defaultdict
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
import yaml

from onboard.core.formation import Formation, initial_states
from onboard.fleetfile import load_scenario

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
DESIGN_HZ = {"scene": 10.0, "tf": 10.0, "health": 10.0, "status": 2.0}
BAND = (0.5, 1.5)  # measured / design: a wide band, this 2-core machine is shared and noisy
WINDOW_S = 5.0


def test_scene_update_and_transforms_encode() -> None:
    """The shell's conversion of a pure scene into Foxglove messages (protobuf) for every robot."""
    from onboard.ground.foxglove import frame_transforms, scene_update
    from onboard.ground.live import build_scene

    cfg = load_scenario("paper-experiment")
    f = Formation.from_config(cfg)
    states = initial_states(cfg, f)
    msg = scene_update(build_scene(f, states), 1.8e9, 0.3, 0.4)
    one = scene_update(build_scene(f, {0: states[0]}), 1.8e9, 0.3, 0.4)
    assert len(msg.encode()) > len(one.encode()) > 0  # four robots, three slots, four edges vs one robot
    assert len(frame_transforms(states, 1.8e9).encode()) > len(
        frame_transforms({0: states[0]}, 1.8e9).encode()
    )


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self._p = key, payload
        self.payload = self

    def to_bytes(self) -> bytes:
        return self._p


class _Session:
    """Enough of a Zenoh session for LiveView: it keeps the callbacks."""

    def __init__(self) -> None:
        self.callbacks: dict[str, Any] = {}

    def declare_subscriber(self, key: str, cb: Any, **_kw: Any) -> Any:
        self.callbacks[key] = cb
        return self

    def liveliness(self) -> Any:
        return self

    def undeclare(self) -> None:
        pass


def test_what_the_network_sends_is_untrusted() -> None:
    """Junk on every key is dropped and counted; nothing raises on Zenoh's thread; a good state is kept."""
    from onboard import wire
    from onboard.core.neighbours import NeighbourState
    from onboard.ground.foxglove import LiveView

    cfg = load_scenario("paper-experiment")
    sess = _Session()
    view = LiveView(sess, cfg, port=0)
    try:
        p = "formation/paper-experiment/robot"
        beat, health, status = (sess.callbacks[f"{p}/*/{k}"] for k in ("heartbeat", "health", "status"))
        good = wire.encode(NeighbourState(1, 7, time.time_ns(), initial_states(cfg)[1], 4, 99))
        beat(_Sample(f"{p}/1/heartbeat", good))
        beat(_Sample(f"{p}/2/heartbeat", good))  # robot 1's state on robot 2's key
        beat(_Sample(f"{p}/3/heartbeat", b"FS\x02"))
        beat(_Sample(f"{p}/9/heartbeat", good))  # not of the fleet: ignored, not counted
        health(_Sample(f"{p}/1/health", b"[" * 100 + b"]" * 100))
        health(_Sample(f"{p}/1/health", b'{"eta_m": [1e999, 0]}'))
        status(_Sample(f"{p}/1/status", b"\xff"))
        status(_Sample(f"{p}/1/status", json.dumps({"state": "RUNNING"}).encode()))
        health(_Sample(f"{p}/1/health", json.dumps({"eta_m": [0.1, 0.2], "rho_m": 0.5}).encode()))
        assert view.dropped == 5
        assert list(view._states) == [1]
    finally:
        view.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _two_robot_fleet(path: Path) -> Path:
    text = resources.files("onboard").joinpath("scenarios/paper-experiment.yaml").read_text(encoding="utf-8")
    data = yaml.safe_load(text)
    data["name"] = "live-view-2"
    data["robots"] = [r for r in data["robots"] if r["id"] in (0, 1)]
    data["shape"] = {"slots": {0: data["shape"]["slots"][0], 1: data["shape"]["slots"][1]}, "edges": [[0, 1]]}
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


async def _measure(port: int, window_s: float, deadline_s: float) -> dict[str, Any]:
    """Connect (retrying until the server is up), subscribe to every advertised channel, wait until robot 1's
    health says RUNNING, then count each channel's messages over ``window_s``."""
    t_end = time.monotonic() + deadline_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info: dict[str, Any] = {}
        channels: dict[int, dict[str, Any]] = {}
        subs: dict[int, str] = {}
        counts: dict[str, int] = defaultdict(int)
        logs: list[str] = []
        running_at: float | None = None
        while time.monotonic() < t_end:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=max(0.01, t_end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            now = time.monotonic()
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    info = msg
                elif msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["topic"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert raw[0] == 0x01, raw[:1]
            sid, _ns = struct.unpack_from("<IQ", raw, 1)
            topic, payload = subs[sid], raw[13:]
            if (
                topic == "/robot/1/health"
                and running_at is None
                and json.loads(payload)["state"] == "RUNNING"
            ):
                running_at = now
            if topic == "/log":
                logs.append(payload.decode("utf-8", "replace"))
            if running_at is not None and now - running_at > 0.5:  # half a second to settle
                counts[topic] += 1
                if now - running_at > 0.5 + window_s:
                    break
        return {
            "info": info,
            "channels": channels,
            "counts": dict(counts),
            "logs": logs,
            "running": running_at,
        }


@pytest.mark.hil
def test_onboard_ctl_foxglove_serves_a_real_fleet_at_its_design_rates(tmp_path: Path) -> None:
    fleet = _two_robot_fleet(tmp_path / "fleet.yaml")
    run_dir, ctl_port, runner_port = tmp_path / "run", _free_port(), _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    hil = subprocess.Popen(
        [sys.executable, "-m", "hil_mock.cli", "fleet", "--fleet", str(fleet), "--duration", "12",
         "--run-dir", str(run_dir), "--foxglove", str(runner_port), "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    ctl: subprocess.Popen[str] | None = None
    try:
        deadline = time.monotonic() + 30
        while not (run_dir / "fleet.yaml").exists():  # the run's fleet file names its router
            assert hil.poll() is None and time.monotonic() < deadline, hil.stderr
            time.sleep(0.1)
        time.sleep(0.2)
        ctl = subprocess.Popen(
            [sys.executable, "-m", "onboard.ctl", "--fleet", str(run_dir / "fleet.yaml"), "foxglove",
             "--port", str(ctl_port)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip

        async def both() -> tuple[dict[str, Any], dict[str, Any]]:
            a = _measure(ctl_port, WINDOW_S, 45.0)
            b = _measure(runner_port, 1.0, 45.0)
            return await asyncio.gather(a, b)

        got, runner = asyncio.run(both())
        ctl.send_signal(signal.SIGINT)
        out, err = ctl.communicate(timeout=15)
        assert ctl.returncode == 0, err
        assert "Traceback" not in err and out.startswith(f"foxglove: ws://127.0.0.1:{ctl_port}")
    finally:
        if ctl is not None and ctl.poll() is None:
            ctl.kill()
        _, hil_err = hil.communicate(timeout=90)
    assert hil.returncode == 0, hil_err
    assert got["info"]["name"] == "formation live-view-2"
    topics = {ch["topic"]: ch for ch in got["channels"].values()}
    expected = {
        "/scene",
        "/tf",
        "/log",
        "/robot/0/health",
        "/robot/1/health",
        "/robot/0/status",
        "/robot/1/status",
    }
    assert set(topics) == expected
    assert (
        topics["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        and topics["/scene"]["encoding"] == "protobuf"
    )
    assert topics["/log"]["schemaName"] == "foxglove.Log"
    assert topics["/robot/1/health"]["encoding"] == "json"
    assert got["running"] is not None, "robot 1 never reported RUNNING"
    rates = {t: n / WINDOW_S for t, n in sorted(got["counts"].items())}
    print("\nlive view update rates (Hz) over", WINDOW_S, "s:", json.dumps(rates))
    for topic in expected - {"/log"}:
        design = DESIGN_HZ[topic.rsplit("/", 1)[-1]]
        assert BAND[0] * design <= rates.get(topic, 0.0) <= BAND[1] * design, (topic, rates)
    assert any("RUNNING" in line for line in got["logs"]), got["logs"]  # the READY -> RUNNING transition
    # the same live view from hil-mock fleet --foxglove
    assert {ch["topic"] for ch in runner["channels"].values()} == expected
    assert runner["counts"].get("/scene", 0) > 0, runner["counts"]
