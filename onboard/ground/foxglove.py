"""The live view's shell: the fleet over Zenoh in, a Foxglove WebSocket server out (docs/live-view.md).

Subscribes to every robot's heartbeat (its state at 10 Hz), health (10 Hz, onboard/health.py), status
(2 Hz) and liveliness, and serves, on ``ws://HOST:PORT`` (subprotocol ``foxglove.websocket.v1``):

| topic | schema | rate |
| --- | --- | --- |
| ``/scene`` | ``foxglove.SceneUpdate``: robots, their slots, the formation edges | :data:`SCENE_HZ` |
| ``/tf`` | ``foxglove.FrameTransforms``: ``world`` -> ``robot_<id>`` (head point) | :data:`SCENE_HZ` |
| ``/robot/<id>/health`` | JSON (:func:`onboard.ground.live.health_plot`) | each health message, 10 Hz |
| ``/robot/<id>/status`` | JSON, the status as the robot sent it | each status, 2 Hz |
| ``/log`` | ``foxglove.Log``: state changes, warnings, liveliness | on events |

Zenoh's callbacks only decode and log (the Foxglove SDK's channels are thread-safe); one thread draws the
scene. Everything received is untrusted: a state that does not decode, a health or status that is not a
readable JSON object (:func:`onboard.ctl.read_status`) is dropped and counted (``dropped``).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from typing import Any

from onboard import wire
from onboard.bus.keys import Keys
from onboard.core.config import FleetConfig
from onboard.core.formation import Formation
from onboard.core.model import RobotState
from onboard.ctl import StatusError, printable, read_status
from onboard.ground.live import LogLine, Scene, build_scene, health_plot, status_logs

SCENE_HZ = 10.0
WORLD = "world"

_HEALTH_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        k: {"type": ["number", "null"]}
        for k in (
            "robot", "t_s", "eta_x_m", "eta_y_m", "eta_norm_m", "rho_m", "rho_lower_m", "margin",
            "late_max_ms", "overruns",
        )
    }
    | {"state": {"type": ["string", "null"]}},
    "additionalProperties": {"type": ["number", "null"]},
}  # fmt: skip


def _quat(yaw: float) -> Any:
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, z: float, yaw: float) -> Any:
    from foxglove.messages import Pose, Vector3

    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(yaw))


def scene_update(scene: Scene, stamp_unix_s: float, vehicle_width_m: float, vehicle_length_m: float) -> Any:
    """The scene as a ``foxglove.SceneUpdate``: one entity per robot (body, head point, label), one per
    slot (a ring at the slot), one for the formation edges (a line list)."""
    from foxglove.messages import (
        Color,
        CubePrimitive,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        TextPrimitive,
        Timestamp,
        Vector3,
    )

    ts = Timestamp.from_epoch_secs(stamp_unix_s)
    leader_c = Color(r=0.85, g=0.33, b=0.1, a=0.9)
    follower_c = Color(r=0.12, g=0.47, b=0.71, a=0.9)
    entities = []
    for r in scene.robots:
        c = leader_c if r.leader else follower_c
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=WORLD,
                id=f"robot/{r.id}",
                cubes=[
                    CubePrimitive(
                        pose=_pose(r.centroid_x_m, r.centroid_y_m, 0.1, r.yaw_rad),
                        size=Vector3(x=vehicle_length_m, y=vehicle_width_m, z=0.2),
                        color=c,
                    )
                ],
                spheres=[
                    SpherePrimitive(
                        pose=_pose(r.x_m, r.y_m, 0.1, r.yaw_rad),
                        size=Vector3(x=0.06, y=0.06, z=0.06),
                        color=c,
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(r.x_m, r.y_m, 0.45, 0.0),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                        text=f"{r.id}",
                    )
                ],
            )
        )
    for s in scene.slots:
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=WORLD,
                id=f"slot/{s.id}",
                spheres=[
                    SpherePrimitive(
                        pose=_pose(s.x_m, s.y_m, 0.02, s.yaw_rad),
                        size=Vector3(x=0.12, y=0.12, z=0.02),
                        color=Color(r=0.2, g=0.8, b=0.2, a=0.6),
                    )
                ],
            )
        )
    points = []
    for e in scene.edges:
        points += [Point3(x=e.x0_m, y=e.y0_m, z=0.1), Point3(x=e.x1_m, y=e.y1_m, z=0.1)]
    entities.append(
        SceneEntity(
            timestamp=ts,
            frame_id=WORLD,
            id="edges",
            lines=[
                LinePrimitive(
                    type=LinePrimitiveLineType.LineList,
                    thickness=2.0,
                    scale_invariant=True,
                    points=points,
                    color=Color(r=0.6, g=0.6, b=0.6, a=0.9),
                )
            ],
        )
    )
    return SceneUpdate(entities=entities)


def frame_transforms(states: dict[int, RobotState], stamp_unix_s: float) -> Any:
    from foxglove.messages import FrameTransform, FrameTransforms, Timestamp, Vector3

    ts = Timestamp.from_epoch_secs(stamp_unix_s)
    return FrameTransforms(
        transforms=[
            FrameTransform(
                timestamp=ts,
                parent_frame_id=WORLD,
                child_frame_id=f"robot_{rid}",
                translation=Vector3(x=s.x_m, y=s.y_m, z=0.0),
                rotation=_quat(s.yaw_rad),
            )
            for rid, s in sorted(states.items())
        ]
    )


class LiveView:
    """The server and its subscriptions on an open Zenoh ``session`` (the caller's: it closes it)."""

    def __init__(
        self, session: Any, fleet: FleetConfig, *, host: str = "127.0.0.1", port: int = 8765
    ) -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel

        self.fleet = fleet
        self.keys = Keys.for_fleet(fleet.zenoh.key_prefix, fleet.name)
        self.formation = Formation.from_config(fleet)
        self.ids = tuple(r.id for r in fleet.robots)
        self._k_eta = fleet.funnel.k_eta
        self._lock = threading.Lock()
        self._states: dict[int, RobotState] = {}
        self._statuses: dict[int, dict[str, Any]] = {}
        self.dropped = 0
        self._stop = threading.Event()
        self._ctx = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"formation {fleet.name}", host=host, port=port, context=self._ctx
        )
        ctx = self._ctx
        self._scene_ch = SceneUpdateChannel("/scene", context=ctx)
        self._tf_ch = FrameTransformsChannel("/tf", context=ctx)
        self._log_ch = LogChannel("/log", context=ctx)
        self._health_ch = {
            rid: foxglove.Channel(f"/robot/{rid}/health", schema=_HEALTH_SCHEMA, context=ctx)
            for rid in self.ids
        }
        self._status_ch = {
            rid: foxglove.Channel(f"/robot/{rid}/status", message_encoding="json", context=ctx)
            for rid in self.ids
        }
        k = self.keys
        self._subs: list[Any] = [
            session.declare_subscriber(k.heartbeat_all, self._on_heartbeat),
            session.declare_subscriber(k.health_all, self._on_health),
            session.declare_subscriber(k.status_all, self._on_status),
            session.liveliness().declare_subscriber(k.alive_all, self._on_alive, history=True),
        ]
        self._thread = threading.Thread(target=self._scene_loop, name="live-view-scene", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.server.port)

    # -- Zenoh's threads ---------------------------------------------------------------------------------
    def _rid(self, sample: Any) -> int | None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        return rid if rid in self.ids else None

    def _on_heartbeat(self, sample: Any) -> None:
        rid = self._rid(sample)
        if rid is None:
            return
        try:
            msg = wire.decode(sample.payload.to_bytes(), expected_id=rid)
        except wire.WireError:
            self.dropped += 1
            return
        with self._lock:
            self._states[rid] = msg.state

    def _on_health(self, sample: Any) -> None:
        rid = self._rid(sample)
        if rid is None:
            return
        try:
            health = read_status(sample.payload.to_bytes())
        except StatusError:
            self.dropped += 1
            return
        self._health_ch[rid].log(json.dumps(health_plot(health, self._k_eta)).encode())

    def _on_status(self, sample: Any) -> None:
        rid = self._rid(sample)
        if rid is None:
            return
        raw = sample.payload.to_bytes()
        try:
            status = read_status(raw)
        except StatusError as e:
            self.dropped += 1
            self._log(LogLine(rid, "error", f"unreadable status ({e})"))
            return
        self._status_ch[rid].log(raw)
        with self._lock:
            prev = self._statuses.get(rid)
            self._statuses[rid] = status
        for line in status_logs(rid, prev, status):
            self._log(line)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        rid = self._rid(sample)
        if rid is not None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._log(LogLine(rid, "info" if alive else "warning", "alive" if alive else "liveliness lost"))

    def _log(self, line: LogLine) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        level = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}[line.level]
        self._log_ch.log(
            Log(
                timestamp=Timestamp.from_epoch_secs(time.time()),
                level=level,
                message=printable(line.message, 300),
                name=f"robot {line.robot}",
            )
        )

    # -- the scene's thread ------------------------------------------------------------------------------
    def _scene_loop(self) -> None:
        period = 1.0 / SCENE_HZ
        v = self.fleet.vehicle
        width, length = 2 * v.half_track_m + 0.1, 2 * v.head_offset_m + 0.1
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                states = dict(self._states)
            now = time.time()
            if states:
                scene = build_scene(self.formation, states)
                self._scene_ch.log(scene_update(scene, now, width, length))
                self._tf_ch.log(frame_transforms(states, now))
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # a session already closed
                continue
        self.server.stop()


def serve(session: Any, fleet: FleetConfig, host: str, port: int, stop: threading.Event | None = None) -> int:
    """``onboard-ctl foxglove``: serve until Ctrl-C (or ``stop``); 0 then, 1 when the port cannot be had."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print("onboard-ctl: error: foxglove needs the ground extra (pip install 'formation-onboard[ground]')",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        view = LiveView(session, fleet, host=host, port=port)
    except Exception as e:  # foxglove's RuntimeError: the address is taken or cannot be bound
        print(
            f"onboard-ctl: error: foxglove server on {host}:{port}: {printable(str(e), 200)}", file=sys.stderr
        )
        return 1
    print(
        f"foxglove: ws://{host}:{view.port} (fleet {fleet.name}, {len(view.ids)} robots); Ctrl-C to stop",
        flush=True,
    )
    stop = stop or threading.Event()
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        view.close()
    return 0
