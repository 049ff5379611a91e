"""The motor board as one hardware component, in the manner of a ros2_control hardware interface.

The daemon (the manager: it owns the loop and the clock) never speaks the serial protocol itself. It calls,
from its control tick, with the tick's monotonic time:

- :meth:`MotorBoard.configure`: bring the board to INACTIVE: the Hello exchange (repeated every
  ``HELLO_PERIOD_S`` until the board answers with matching versions), then the Config (the fleet file's
  watchdog, torque limit and telemetry rate; resent every ``RETRY_S`` until acknowledged);
- :meth:`MotorBoard.activate` / :meth:`MotorBoard.deactivate`: arm / disarm, retried every ``RETRY_S`` until
  the board's status bit says so (arming only from INACTIVE: a board that refused its Config is never armed);
- :meth:`MotorBoard.read`: the raw sensor frames received since the last read (bounded; drops counted);
- :meth:`MotorBoard.write`: the four wheel torques (zero and ``enable`` false outside RUNNING: the daemon
  decides, the board only sends).

States (:class:`BoardState`)::

    DISCONNECTED --link up--> HANDSHAKE --matching Hello--> CONFIGURING --Config acknowledged--> INACTIVE
    INACTIVE --armed--> ACTIVE --disarmed (asked, watchdog, fault)--> INACTIVE
    HANDSHAKE --versions differ--> MISMATCH      CONFIGURING --Config refused--> REFUSED
    any --link down--> DISCONNECTED              any but DISCONNECTED --restart()--> HANDSHAKE
    CONFIGURING, INACTIVE, ACTIVE, REFUSED --telemetry without the handshake bit (a reset)--> HANDSHAKE

MISMATCH and REFUSED hold until the link drops (a new board or firmware). What the daemon must react to
comes as :class:`BoardEvent` through ``on_event``: ``link_up``, ``link_down``, ``hello`` (versions match),
``mismatch``, ``refused``, ``fault`` (a FaultReport) and ``reset`` (the board forgot the handshake).

The serial transport is ``onboard.link.SerialLink`` by default (it reopens the device by itself); any
:class:`McuLink` will do (tests use an in-memory one driven by the firmware's own session logic).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from firmware_protocol import (
    ACK_NAMES,
    ACK_OK,
    ACK_REFUSED_ARMED,
    FAULT_NAMES,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    STATUS_ARMED,
    STATUS_HELLO_OK,
    Ack,
    Arm,
    Config,
    Disarm,
    FaultReport,
    Hello,
    McuStats,
    Message,
    Telemetry,
    TorqueCommand,
)
from onboard.core.config import WiringConfig
from onboard.core.model import RawSensorFrame, WheelTorques

HELLO_PERIOD_S = 0.5
RETRY_S = 0.25
"""Config, Arm and Disarm are sent again while the board's answer (Ack, status bit) has not come."""
READ_QUEUE = 64
"""Frames kept between two reads (0.32 s of 200 Hz telemetry); older ones are dropped and counted."""
HOST_FIRMWARE_ID = 0x484F5354  # "HOST"


class McuLink(Protocol):
    """What the board needs of a serial link (onboard.link.SerialLink, adapted by :func:`serial_link`)."""

    @property
    def connected(self) -> bool: ...

    def counters(self) -> dict[str, Any]: ...

    async def run(self) -> None: ...

    def send(self, msg: Message) -> bool: ...

    def poll(self) -> int:
        """Deliver (to ``on_message``) what has arrived since the last poll; the number of messages. A link
        that delivers on arrival by itself returns 0."""
        ...

    async def close(self) -> None: ...


LinkFactory = Callable[[str, int, Callable[[Message], None], Callable[[bool, str], None]], McuLink]
"""(device, baud, on_message(msg), on_connection(connected, detail)) -> McuLink."""


def serial_link(
    device: str, baud: int, on_message: Callable[[Message], None], on_connection: Callable[[bool, str], None]
) -> McuLink:
    """The real link: onboard.link.SerialLink (a tty or a pseudo-terminal; reopens by itself)."""
    from onboard.link import SerialLink

    # polled: the board reads the device at the tick (MotorBoard.read), not on every frame's arrival
    return _SerialLinkAdapter(SerialLink(device, baud, on_message, on_state=on_connection, polled=True))


class _SerialLinkAdapter:
    def __init__(self, link: Any) -> None:
        self._link = link

    @property
    def connected(self) -> bool:
        return bool(self._link.connected)

    def counters(self) -> dict[str, Any]:
        return dict(self._link.counters.as_dict())

    async def run(self) -> None:
        await self._link.run()

    def send(self, msg: Message) -> bool:
        return self._link.send(msg) is not None

    def poll(self) -> int:
        return int(self._link.poll())

    async def close(self) -> None:
        await self._link.close()


class BoardState(enum.Enum):
    DISCONNECTED = "disconnected"
    HANDSHAKE = "handshake"
    MISMATCH = "mismatch"
    CONFIGURING = "configuring"
    REFUSED = "refused"
    INACTIVE = "inactive"
    ACTIVE = "active"


EventKind = Literal["link_up", "link_down", "hello", "mismatch", "refused", "fault", "reset"]


@dataclass(frozen=True)
class BoardEvent:
    kind: EventKind
    detail: str


@dataclass(frozen=True)
class BoardLimits:
    """What the board is configured with (the fleet file's ``serial.watchdog_ms``,
    ``controller.torque_limit_nm``, ``rates.telemetry_hz``)."""

    watchdog_ms: float
    torque_limit_nm: float
    telemetry_hz: float

    def config(self) -> Config:
        """The Config message; raises ProtocolValueError (a ValueError) when a value does not fit."""
        return Config(
            watchdog_ms=int(self.watchdog_ms),
            torque_limit_mnm=round(self.torque_limit_nm * 1000),
            telemetry_hz=round(self.telemetry_hz),
        )


def fault_names(bits: int) -> str:
    return ",".join(n for b, n in FAULT_NAMES.items() if bits & b) or "none"


def raw_frame(t: Telemetry) -> RawSensorFrame:
    """The sensor content of a Telemetry frame, as the core takes it."""
    f = _new(RawSensorFrame)  # the frozen dataclass's fields stored at once (200 frames a second)
    f.__dict__.update(
        mcu_time_us=t.mcu_time_us,
        encoder_counts=t.encoder_counts,
        gyro_raw=t.gyro_raw,
        accel_raw=t.accel_raw,
    )
    return f


_new = object.__new__


_IDENTITY = WiringConfig()


def _i32(n: int) -> int:
    return ((n + (1 << 31)) % (1 << 32)) - (1 << 31)


def _i16(n: int) -> int:
    return max(-32768, min(32767, n))


def wired_frame(f: RawSensorFrame, wiring: WiringConfig) -> RawSensorFrame:
    """A frame as the robot's axes and wheels see it: the fleet file's ``wiring`` applied (encoder signs,
    wrapping like the counters; the IMU's signed axis permutation, saturating at the int16 range)."""
    if wiring == _IDENTITY:
        return f
    c, e = f.encoder_counts, wiring.encoder_sign
    counts = (_i32(c[0] * e[0]), _i32(c[1] * e[1]), _i32(c[2] * e[2]), _i32(c[3] * e[3]))
    (sx, ax), (sy, ay), (sz, az) = wiring.imu_map
    g, a = f.gyro_raw, f.accel_raw
    gyro = (_i16(sx * g[ax]), _i16(sy * g[ay]), _i16(sz * g[az]))
    accel = (_i16(sx * a[ax]), _i16(sy * a[ay]), _i16(sz * a[az]))
    return RawSensorFrame(f.mcu_time_us, counts, gyro, accel)


def wired_torques(t: WheelTorques, wiring: WiringConfig) -> WheelTorques:
    """The torques to send for the wanted ``t``: each wheel's ``motor_sign`` applied."""
    m = wiring.motor_sign
    return WheelTorques(t.fl_nm * m[0], t.rl_nm * m[1], t.fr_nm * m[2], t.rr_nm * m[3])


class MotorBoard:
    """The STM32 motor board behind its serial link. ``clock``: the manager's monotonic clock (for the
    telemetry age and the retry timers, which also take the tick's time as an argument). ``wiring``: the
    robot's ``robots[k].wiring`` (reversed motors and encoders, the IMU's axes), applied here and only here:
    :meth:`read` returns frames in the robot's axes, :meth:`write` takes the torques the robot wants."""

    def __init__(
        self,
        device: str,
        baud: int,
        limits: BoardLimits,
        *,
        link_factory: LinkFactory | None = None,
        clock: Callable[[], float],
        on_event: Callable[[BoardEvent], None],
        wiring: WiringConfig = _IDENTITY,
    ) -> None:
        self.device = device
        self.limits = limits
        self.wiring = wiring
        self._wired = wiring != _IDENTITY  # compared once, not for every frame
        self._clock = clock
        self._on_event = on_event
        self.link = (link_factory or serial_link)(device, baud, self._on_message, self._on_connection)
        self.state = BoardState.DISCONNECTED
        self.hello: Hello | None = None
        self.status = 0
        self.faults = 0
        self.stats: McuStats | None = None
        self.arm_refused = 0
        self.telemetry_frames = 0
        self.frames_dropped = 0
        self._frames: deque[RawSensorFrame] = deque()
        self._last_tlm_mono = -math.inf
        self._next_hello = -math.inf
        self._last_config = -math.inf
        self._last_arm = -math.inf
        self._last_disarm = -math.inf
        self._config: Config | None = None

    # ---------------------------------------------------------------------------------- queries

    @property
    def connected(self) -> bool:
        return self.link.connected

    @property
    def configured(self) -> bool:
        """The board acknowledged this session's Config (INACTIVE or ACTIVE)."""
        return self.state in (BoardState.INACTIVE, BoardState.ACTIVE)

    @property
    def armed(self) -> bool:
        return bool(self.status & STATUS_ARMED)

    def telemetry_age_s(self, now_mono: float) -> float:
        return now_mono - self._last_tlm_mono

    def counters(self) -> dict[str, Any]:
        return self.link.counters()

    # ---------------------------------------------------------------------------------- the interface

    def configure(self, now_mono: float) -> BoardState:
        """Drive the handshake and the Config towards INACTIVE (call every tick until configured)."""
        if not self.link.connected:
            return self.state
        if self.state is BoardState.HANDSHAKE and now_mono >= self._next_hello:
            self.link.send(Hello(PROTOCOL_VERSION, HOST_FIRMWARE_ID, SCHEMA_HASH))
            self._next_hello = now_mono + HELLO_PERIOD_S
        elif self.state is BoardState.CONFIGURING and now_mono - self._last_config >= RETRY_S:
            self._send_config(now_mono)
        return self.state

    def activate(self, now_mono: float) -> bool:
        """Arm (retried until the board says armed). False, and nothing sent, unless configured."""
        if not self.configured:
            return False
        if not self.armed and now_mono - self._last_arm >= RETRY_S:
            self.link.send(Arm())
            self._last_arm = now_mono
        return self.armed

    def deactivate(self, now_mono: float, *, at_once: bool = False) -> bool:
        """Disarm (retried until the board says disarmed; ``at_once``: do not wait for the retry timer).
        True once disarmed."""
        if self.armed and self.link.connected and (at_once or now_mono - self._last_disarm >= RETRY_S):
            self.link.send(Disarm())
            self._last_disarm = now_mono
        return not self.armed

    def read(self, now_mono: float) -> list[RawSensorFrame]:
        """The telemetry frames' sensor content received since the last read, oldest first (a polled link
        is read here: what arrived since the last tick is decoded now)."""
        self.poll()
        out = list(self._frames)
        self._frames.clear()
        return out

    def poll(self) -> None:
        """Decode and handle what the board sent since the last poll (the link is polled: nothing is read
        between calls). :meth:`read` polls; a caller that waits for a state change without reading frames
        (a handshake loop) calls this each round."""
        self.link.poll()

    def write(self, now_mono: float, torques: WheelTorques, *, enable: bool) -> bool:
        """Send the torques (N·m, rounded to the wire's mN·m). False if not sent (link down, no handshake)."""
        if not self.link.connected or self.hello is None:
            return False
        w = wired_torques(torques, self.wiring) if self._wired else torques
        tq = (w.fl_nm, w.rl_nm, w.fr_nm, w.rr_nm)
        return self.link.send(TorqueCommand.from_nm(tq, enable=enable))

    def restart(self) -> None:
        """Do the handshake and the Config again (the manager judged the link lost, e.g. telemetry stopped
        for longer than its timeout while the device stayed open: the board may have reset or changed)."""
        if self.link.connected and self.state is not BoardState.HANDSHAKE:
            self._forget(BoardState.HANDSHAKE)

    def safe_off(self) -> None:
        """Last words: zero torque and disarm, best effort (at exit)."""
        if self.link.connected:
            self.link.send(TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=False))
            self.link.send(Disarm())

    async def run(self) -> None:
        await self.link.run()

    async def close(self) -> None:
        await self.link.close()

    # ---------------------------------------------------------------------------------- from the link

    def _emit(self, kind: EventKind, detail: str) -> None:
        self._on_event(BoardEvent(kind, detail))

    def _forget(self, state: BoardState) -> None:
        self.state = state
        self.hello = None
        self.status = 0
        self._next_hello = -math.inf

    def _on_connection(self, connected: bool, detail: str) -> None:
        if connected:
            self._forget(BoardState.HANDSHAKE)
            self._emit("link_up", detail)
        else:
            self._forget(BoardState.DISCONNECTED)
            self._emit("link_down", detail)

    def _on_message(self, msg: Message) -> None:
        if isinstance(msg, Telemetry):
            self._on_telemetry(msg)
        elif isinstance(msg, Hello):
            self._on_hello(msg)
        elif isinstance(msg, Ack):
            self._on_ack(msg)
        elif isinstance(msg, FaultReport):
            self.faults = msg.faults
            name = FAULT_NAMES.get(msg.fault, str(msg.fault))
            self._emit("fault", f"MCU fault {name} (latched: {fault_names(msg.faults)})")
        elif isinstance(msg, McuStats):
            self.stats = msg

    def _on_hello(self, msg: Hello) -> None:
        if self.state is not BoardState.HANDSHAKE:
            return  # a repeated answer
        self.hello = msg
        detail = (
            f"MCU protocol {msg.protocol_version} schema {msg.schema_hash:08x} "
            f"firmware {msg.firmware_id:08x}, host protocol {PROTOCOL_VERSION} schema {SCHEMA_HASH:08x}"
        )
        if msg.protocol_version != PROTOCOL_VERSION or msg.schema_hash != SCHEMA_HASH:
            self.state = BoardState.MISMATCH
            self._emit("mismatch", detail)
            return
        self._emit("hello", detail)
        try:
            self._config = self.limits.config()
        except ValueError as e:  # not representable on the wire (the fleet check should have said so)
            self._refuse(f"the fleet file's Config cannot be sent: {e}")
            return
        if not self._config.in_spec():  # the board would refuse it: do not even ask
            self._refuse(f"{self._config} is outside the range the motor board accepts")
            return
        self.state = BoardState.CONFIGURING
        self._send_config(self._clock())

    def _refuse(self, detail: str) -> None:
        self.state = BoardState.REFUSED
        self._emit("refused", detail)

    def _send_config(self, now_mono: float) -> None:
        if self._config is not None and self.link.send(self._config):
            self._last_config = now_mono

    def _on_ack(self, msg: Ack) -> None:
        if msg.acked_type == Config.TYPE:
            if self.state is not BoardState.CONFIGURING:
                return
            if msg.status == ACK_OK:
                self.state = BoardState.ACTIVE if self.armed else BoardState.INACTIVE
            elif msg.status == ACK_REFUSED_ARMED:  # still armed from before a short link loss: disarm first
                self.link.send(Disarm())
            else:
                self._refuse(f"Config {self._config} refused ({ACK_NAMES.get(msg.status, msg.status)})")
        elif msg.status != ACK_OK and msg.acked_type == Arm.TYPE:
            self.arm_refused += 1

    def _on_telemetry(self, t: Telemetry) -> None:
        self._last_tlm_mono = self._clock()
        self.telemetry_frames += 1
        self.status = t.status
        self.faults = t.faults
        handshaken = self.state not in (BoardState.DISCONNECTED, BoardState.HANDSHAKE)
        if handshaken and not t.status & STATUS_HELLO_OK:
            self._forget(BoardState.HANDSHAKE)
            self._emit("reset", "the MCU forgot the handshake (reset?)")
            return
        if self.state is BoardState.INACTIVE and self.armed:
            self.state = BoardState.ACTIVE
        elif self.state is BoardState.ACTIVE and not self.armed:
            self.state = BoardState.INACTIVE
        if len(self._frames) >= READ_QUEUE:
            self._frames.popleft()
            self.frames_dropped += 1
        f = raw_frame(t)
        self._frames.append(wired_frame(f, self.wiring) if self._wired else f)
