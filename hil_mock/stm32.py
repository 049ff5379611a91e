"""The mock STM32 motor board: the firmware's behaviour in Python, on a throttled pseudo-terminal.

Two layers:

- :class:`Firmware` is the MCU's behaviour of firmware_protocol/SPEC.md, sans-I/O (the Python twin of the C
  watchdog/arming module): Hello handshake, Config while disarmed, Arm/Disarm with Acks, TorqueCommand applied
  only while armed and enabled (clipped to the torque limit), the command watchdog (no valid command within
  the timeout while armed: zero torque, disarmed, FAULT_WATCHDOG latched, one FaultReport), Ping/Pong,
  Telemetry at the configured rate and McuStats every second. Times are the MCU's µs clock, passed in.
- :class:`MockStm32` is the board: a :class:`~hil_mock.pty_throttle.ThrottledPty` (the UART at its baud rate),
  the virtual :class:`~hil_mock.plant.Plant` stepped at the physics rate in batches on the monotonic clock
  (scaled by ``time_scale``), the :class:`~hil_mock.sensors.SensorSuite` sampled for each Telemetry frame, a
  true-state trace file for the fleet runner, fault switches and a control socket. One thread, one
  ``selectors`` loop, no busy waiting: it wakes for input, for the next Telemetry frame and for the UART.

Fault switches (:class:`FaultSwitches`, settable from the command line and at run time through the control
socket, see docs/hil.md): drop or corrupt bytes in either direction (per-byte probabilities), ``silent`` (stop
answering: nothing is sent and nothing received is acted upon; the watchdog still runs), unplug the device
(optionally for a time), reset the MCU (reboot: disarmed, handshake forgotten, clock and counters restart; the
plant keeps moving).

The plant starts at rest at the robot's initial pose (a robot on the floor is still before its start; the
daemon calibrates the gyro at standstill), whatever initial speed the fleet file gives for the paper's
simulation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import selectors
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

from firmware_protocol import (
    ACK_OK,
    ACK_OUT_OF_RANGE,
    ACK_REFUSED_ARMED,
    ACK_REFUSED_NO_HELLO,
    ACK_REFUSED_VERSION,
    FAULT_NAMES,
    FAULT_VERSION,
    FAULT_WATCHDOG,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    STATS_PERIOD_MS,
    STATUS_ARMED,
    STATUS_CMD_TIMEOUT,
    STATUS_ENABLED,
    STATUS_FAULT,
    STATUS_HELLO_OK,
    STATUS_TORQUE_LIMITED,
    TELEMETRY_HZ_DEFAULT,
    TORQUE_LIMIT_MNM_DEFAULT,
    WATCHDOG_MS_DEFAULT,
    Ack,
    Arm,
    Config,
    Decoder,
    Disarm,
    Encoder,
    FaultReport,
    Hello,
    McuStats,
    Message,
    Ping,
    Pong,
    Telemetry,
    TorqueCommand,
)
from hil_mock.plant import Plant
from hil_mock.pty_throttle import ThrottledPty
from hil_mock.sensors import SensorSample, SensorSuite
from onboard.core.config import FleetConfig
from onboard.core.model import WheelTorques

__all__ = ["FIRMWARE_ID", "FaultSwitches", "Firmware", "MockStm32", "send_control"]

FIRMWARE_ID = 0x4D4F434B  # "MOCK"
_U32 = 0xFFFF_FFFF
_U16_SAT = 0xFFFF


def _elapsed_us(now_us: int, then_us: int) -> int:
    """now - then on the wrapping 32-bit µs clock."""
    return (now_us - then_us) & _U32


# ------------------------------------------------------------------------------------------------------------
# The firmware (sans-I/O)


@dataclass
class McuCounters:
    """The MCU's own counters (McuStats, SPEC.md §9), kept as plain ints here."""

    tx_frames: int = 0
    watchdog_trips: int = 0
    tx_overflows: int = 0
    commands: int = 0
    commands_applied: int = 0


class Firmware:
    """The MCU's protocol behaviour. Feed it decoded messages with :meth:`receive`, call :meth:`tick` often
    (the main loop's tick), :meth:`telemetry` at the telemetry rate; both return the messages to send.

    :attr:`torque_mnm` is what the motors get right now: the last command's torques while armed and enabled,
    clipped to the configured limit; zero otherwise.
    """

    def __init__(self, now_us: int = 0, firmware_id: int = FIRMWARE_ID) -> None:
        self.firmware_id = firmware_id
        self.decoder = Decoder()
        self.counters = McuCounters()
        self.watchdog_ms = WATCHDOG_MS_DEFAULT
        self.torque_limit_mnm = TORQUE_LIMIT_MNM_DEFAULT
        self.telemetry_hz = TELEMETRY_HZ_DEFAULT
        self.hello_ok = False
        self.version_mismatch = False
        self.armed = False
        self.faults = 0
        self.enabled = False
        self.torque_limited = False
        self.torque_mnm: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.last_cmd: TorqueCommand | None = None
        self.last_cmd_seq = 0
        self._last_cmd_us: int | None = None
        self._armed_us = now_us
        self._next_stats_us = now_us + STATS_PERIOD_MS * 1000
        self._boot_us = now_us
        self.events: list[tuple[int, str, dict[str, Any]]] = []  # (mcu µs, event, details) for the shell

    # -- helpers -----------------------------------------------------------------------------------------
    def _event(self, now_us: int, name: str, **details: Any) -> None:
        self.events.append((now_us, name, details))

    def _zero(self) -> None:
        self.torque_mnm = (0, 0, 0, 0)
        self.enabled = False
        self.torque_limited = False

    def _raise_fault(self, now_us: int, bit: int, detail: int) -> FaultReport:
        self.faults |= bit
        self._event(now_us, "fault", fault=FAULT_NAMES.get(bit, str(bit)), detail=detail)
        return FaultReport(fault=bit, faults=self.faults, mcu_time_us=now_us & _U32, detail=min(detail, _U32))

    @property
    def status(self) -> int:
        s = 0
        if self.armed:
            s |= STATUS_ARMED
        if self.armed and self.enabled:
            s |= STATUS_ENABLED
        if self.hello_ok:
            s |= STATUS_HELLO_OK
        if self.faults:
            s |= STATUS_FAULT
        if self.torque_limited:
            s |= STATUS_TORQUE_LIMITED
        return s

    # -- inputs ------------------------------------------------------------------------------------------
    def receive(self, msg: Message, now_us: int) -> list[Message]:
        """Act on one decoded message from the host; returns the replies."""
        if isinstance(msg, TorqueCommand):
            return self._on_command(msg, now_us)
        if isinstance(msg, Hello):
            ok = msg.protocol_version == PROTOCOL_VERSION and msg.schema_hash == SCHEMA_HASH
            out: list[Message] = []
            if ok:
                self.hello_ok, self.version_mismatch = True, False
                self.faults &= ~FAULT_VERSION
                self._event(now_us, "hello", firmware_id=msg.firmware_id)
            else:
                self.hello_ok, self.version_mismatch = False, True
                if self.armed:
                    self.armed = False
                    self._zero()
                    self._event(now_us, "disarmed", cause="version")
                out.append(self._raise_fault(now_us, FAULT_VERSION, msg.protocol_version))
            out.insert(
                0,
                Hello(
                    protocol_version=PROTOCOL_VERSION, firmware_id=self.firmware_id, schema_hash=SCHEMA_HASH
                ),
            )
            return out
        if isinstance(msg, Ping):
            return [Pong(host_time_us=msg.host_time_us, mcu_rx_us=now_us & _U32, mcu_tx_us=now_us & _U32)]
        if isinstance(msg, Config):
            if self.armed:
                status = ACK_REFUSED_ARMED
            elif not msg.in_spec():
                status = ACK_OUT_OF_RANGE
            else:
                status = ACK_OK
                self.watchdog_ms = msg.watchdog_ms
                self.torque_limit_mnm = msg.torque_limit_mnm
                self.telemetry_hz = msg.telemetry_hz
                self._event(
                    now_us,
                    "config",
                    watchdog_ms=msg.watchdog_ms,
                    torque_limit_mnm=msg.torque_limit_mnm,
                    telemetry_hz=msg.telemetry_hz,
                )
            return [Ack(acked_type=Config.TYPE, acked_seq=msg.seq, status=status)]
        if isinstance(msg, Arm):
            if self.version_mismatch:
                status = ACK_REFUSED_VERSION
            elif not self.hello_ok:
                status = ACK_REFUSED_NO_HELLO
            else:
                status = ACK_OK
                if not self.armed:
                    self._event(now_us, "armed", cleared_faults=self.faults)
                self.faults = 0  # the latched faults' conditions are gone (the mock has no active faults)
                self.armed = True
                self._armed_us = now_us
                self._last_cmd_us = None
                self._zero()
            return [Ack(acked_type=Arm.TYPE, acked_seq=msg.seq, status=status)]
        if isinstance(msg, Disarm):
            if self.armed:
                self._event(now_us, "disarmed", cause="host")
            self.armed = False
            self._zero()
            return [Ack(acked_type=Disarm.TYPE, acked_seq=msg.seq, status=ACK_OK)]
        return []  # MCU-to-host types sent to the MCU: ignored

    def _on_command(self, cmd: TorqueCommand, now_us: int) -> list[Message]:
        self.counters.commands += 1
        self.last_cmd = cmd
        self.last_cmd_seq = cmd.seq
        self._last_cmd_us = now_us
        if self.armed and cmd.enable:
            lim = self.torque_limit_mnm
            clipped = tuple(max(-lim, min(lim, t)) for t in cmd.torque_mnm)
            self.torque_limited = clipped != cmd.torque_mnm
            self.torque_mnm = clipped  # type: ignore[assignment]
            self.enabled = True
            self.counters.commands_applied += 1
        else:
            self._zero()
        return []

    def tick(self, now_us: int) -> list[Message]:
        """The firmware's periodic work: the command watchdog and the McuStats period."""
        out: list[Message] = []
        if self.armed:
            ref = self._last_cmd_us if self._last_cmd_us is not None else self._armed_us
            late = _elapsed_us(now_us, ref)
            if late > self.watchdog_ms * 1000:
                self.armed = False
                self._zero()
                self.counters.watchdog_trips += 1
                self._event(now_us, "disarmed", cause="watchdog")
                out.append(self._raise_fault(now_us, FAULT_WATCHDOG, late))
        if _elapsed_us(now_us, self._next_stats_us) < 0x8000_0000:
            self._next_stats_us = (now_us + STATS_PERIOD_MS * 1000) & _U32
            out.append(self.stats())
        return out

    def stats(self) -> McuStats:
        c = self.decoder.counters

        def sat(n: int) -> int:
            return min(n, _U16_SAT)

        return McuStats(
            rx_frames=c.frames & _U32,
            crc_errors=sat(c.crc_errors),
            framing_errors=sat(c.framing_errors),
            length_errors=sat(c.length_errors),
            version_errors=sat(c.version_errors),
            unknown_type=sat(c.unknown_type),
            seq_lost=sat(c.seq_lost),
            tx_overflows=sat(self.counters.tx_overflows),
            watchdog_trips=sat(self.counters.watchdog_trips),
        )

    def telemetry(self, sample: SensorSample) -> Telemetry:
        """One Telemetry frame from a sensor sample (its MCU time is the sample's)."""
        status = self.status
        if self._timed_out(sample.mcu_time_us):
            status |= STATUS_CMD_TIMEOUT
        return Telemetry(
            mcu_time_us=sample.mcu_time_us,
            encoder_counts=sample.encoder_counts,
            gyro_raw=sample.gyro_raw,
            accel_raw=sample.accel_raw,
            status=status,
            faults=self.faults,
            last_cmd_seq=self.last_cmd_seq,
        )

    def _timed_out(self, now_us: int) -> bool:
        if self._last_cmd_us is None:
            return True
        return _elapsed_us(now_us, self._last_cmd_us) > self.watchdog_ms * 1000


# ------------------------------------------------------------------------------------------------------------
# Fault switches


@dataclass
class FaultSwitches:
    """What the fault-injection work can do to the board. Probabilities are per byte.

    tx_*: the MCU's output (what the daemon's decoder sees); rx_*: the daemon's commands on their way in.
    silent: stop answering (send nothing, act on nothing; the watchdog keeps running).
    """

    tx_drop: float = 0.0
    tx_corrupt: float = 0.0
    rx_drop: float = 0.0
    rx_corrupt: float = 0.0
    silent: bool = False

    def update(self, values: dict[str, Any]) -> None:
        for k, v in values.items():
            if k == "silent":
                self.silent = bool(v)
            elif k in ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt"):
                p = float(v)
                if not 0.0 <= p <= 1.0:
                    raise ValueError(f"{k}: expected a probability in [0, 1], got {v!r}")
                setattr(self, k, p)
            else:
                raise ValueError(f"unknown fault switch {k!r}")


def impair(data: bytes, drop_p: float, corrupt_p: float, rng: random.Random) -> tuple[bytes, int, int]:
    """Drop and bit-flip bytes independently with these probabilities. Returns (bytes, dropped, corrupted)."""
    if not data or (drop_p <= 0.0 and corrupt_p <= 0.0):
        return data, 0, 0
    out = bytearray()
    dropped = corrupted = 0
    rnd = rng.random
    for b in data:
        if drop_p > 0.0 and rnd() < drop_p:
            dropped += 1
            continue
        if corrupt_p > 0.0 and rnd() < corrupt_p:
            b ^= 1 << rng.randrange(8)
            corrupted += 1
        out.append(b)
    return bytes(out), dropped, corrupted


# ------------------------------------------------------------------------------------------------------------
# The board


@dataclass
class BoardCounters:
    bytes_dropped_tx: int = 0
    bytes_corrupted_tx: int = 0
    bytes_dropped_rx: int = 0
    bytes_corrupted_rx: int = 0
    bytes_ignored_silent: int = 0
    telemetry: int = 0
    resets: int = 0
    physics_steps: int = 0
    loop_wakeups: int = 0
    first_torque_wall_s: float | None = None  # first time a non-zero torque reached the wheels


@dataclass
class MockOptions:
    """How to run one board. ``link``: a stable path (symbolic link) to the current pseudo-terminal."""

    robot_id: int = 0
    link: str | None = None
    baud: int | None = None  # default: the fleet file's serial.baud
    throttle: bool = True
    trace: str | None = None  # true-state trace (JSON lines) for the fleet runner
    trace_hz: float = 100.0
    summary: str | None = None  # JSON written at exit
    control: str | None = None  # UNIX socket path for run-time fault switches
    time_scale: float = 1.0
    seed: int = 0
    faults: FaultSwitches = field(default_factory=FaultSwitches)
    schedule: tuple[tuple[float, dict[str, Any]], ...] = ()  # (seconds after start, control command)


class MockStm32:
    """One mock motor board (see the module docstring). ``run()`` blocks until :meth:`stop` or a signal."""

    def __init__(
        self, cfg: FleetConfig, opts: MockOptions, log: Callable[[dict[str, Any]], None] | None = None
    ) -> None:
        if not opts.time_scale > 0.0:
            raise ValueError(f"time_scale must be > 0, got {opts.time_scale}")
        self.cfg = cfg
        self.opts = opts
        self.robot_id = opts.robot_id
        cfg.robot(opts.robot_id)  # raises FleetConfigError for an unknown id
        rest = dataclasses.replace(
            cfg,
            robots=tuple(
                dataclasses.replace(r, initial_v_mps=0.0, initial_omega_radps=0.0) for r in cfg.robots
            ),
        )
        self.plant = Plant.from_config(rest, opts.robot_id)
        self.vehicle = cfg.plant.vehicle or cfg.vehicle
        self.faults = opts.faults
        self.counters = BoardCounters()
        self._log = log or (lambda rec: None)
        self._rng = random.Random(f"stm32-faults:{opts.seed}:{opts.robot_id}")
        self.pty = ThrottledPty(opts.baud or cfg.serial.baud, opts.link, throttle=opts.throttle)
        self._dt = 1.0 / cfg.rates.physics_hz
        self._trace_every = max(1, round(cfg.rates.physics_hz / opts.trace_hz)) if opts.trace_hz > 0 else 0
        self._trace_file: IO[str] | None = None
        if opts.trace:
            self._trace_file = open(opts.trace, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._mono0 = time.monotonic()
        self._wall0 = time.time()
        self._steps = 0
        self._stop = False
        self._replug_at: float | None = None
        self._schedule = sorted(opts.schedule, key=lambda s: s[0])
        self._boot(self._mono0)
        self._ctl_sock: socket.socket | None = None
        self._sel = selectors.DefaultSelector()
        if opts.control:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(opts.control)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(opts.control)
            s.listen(4)
            s.setblocking(False)
            self._ctl_sock = s
            self._sel.register(s, selectors.EVENT_READ, "ctl")
        self._registered_fd: int | None = None
        self._watch_pty()
        if self._trace_file:
            self._trace_file.write(
                json.dumps(
                    {
                        "robot_id": self.robot_id,
                        "head_offset_m": self.vehicle.head_offset_m,
                        "physics_hz": cfg.rates.physics_hz,
                        "trace_hz": cfg.rates.physics_hz / max(1, self._trace_every),
                        "wall0_s": self._wall0,
                        "time_scale": opts.time_scale,
                        "fields": [
                            "wall_s",
                            "x_m",
                            "y_m",
                            "yaw_rad",
                            "v_mps",
                            "omega_radps",
                            "tau_nm",
                            "armed",
                        ],
                    }
                )
                + "\n"
            )
            self._trace_sample()

    # -- time ----------------------------------------------------------------------------------------------
    def _sim_s(self, mono: float) -> float:
        return (mono - self._mono0) * self.opts.time_scale

    def _mcu_us(self, mono: float) -> int:
        return round((mono - self._boot_mono) * self.opts.time_scale * 1e6) & _U32

    def _boot(self, mono: float) -> None:
        self._boot_mono = mono
        self.fw = Firmware(now_us=0)
        self.encoder = Encoder()
        self.sensors = SensorSuite(
            self.cfg.sensors,
            self.vehicle,
            seed=self.opts.seed * 1000 + self.robot_id + 7919 * self.counters.resets,
        )
        self._next_telemetry = mono
        self._applied_mnm: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.plant.set_torques(WheelTorques.zero())
        self._emit(
            [Hello(protocol_version=PROTOCOL_VERSION, firmware_id=FIRMWARE_ID, schema_hash=SCHEMA_HASH)]
        )

    def stop(self) -> None:
        self._stop = True

    # -- physics ------------------------------------------------------------------------------------------
    def _advance(self, mono: float) -> None:
        """Step the plant up to ``mono`` at the physics rate with the torques held since the last change."""
        target = int(self._sim_s(mono) / self._dt)
        dt = self._dt
        n = target - self._steps
        if n <= 0:
            return
        plant = self.plant
        every = self._trace_every
        for _ in range(n):
            plant.advance(dt)
            self._steps += 1
            if every and self._steps % every == 0:
                self._trace_sample()
        self.counters.physics_steps += n

    def _trace_sample(self) -> None:
        if self._trace_file is None:
            return
        p = self.plant
        pose = p.pose
        tau = p.applied_torques
        wall = self._wall0 + self._steps * self._dt / self.opts.time_scale
        self._trace_file.write(
            f"[{wall:.6f},{pose.x_m:.6f},{pose.y_m:.6f},{pose.yaw_rad:.6f},{p.v_mps:.6f},{p.omega_radps:.6f},"
            f"[{tau.fl_nm:.4f},{tau.rl_nm:.4f},{tau.fr_nm:.4f},{tau.rr_nm:.4f}],{int(self.fw.armed)}]\n"
        )

    def _apply_torque(self, mono: float) -> None:
        t = self.fw.torque_mnm
        if t == self._applied_mnm:
            return
        self._applied_mnm = t
        self.plant.set_torques(WheelTorques(t[0] / 1000.0, t[1] / 1000.0, t[2] / 1000.0, t[3] / 1000.0))
        if self.counters.first_torque_wall_s is None and any(t):
            self.counters.first_torque_wall_s = self._wall(mono)

    def _wall(self, mono: float) -> float:
        return self._wall0 + (mono - self._mono0)

    # -- serial -------------------------------------------------------------------------------------------
    def _emit(self, msgs: list[Message]) -> None:
        if not msgs:
            return
        if self.faults.silent or not self.pty.plugged:
            return
        data = b"".join(self.encoder.encode(m) for m in msgs)
        self.fw.counters.tx_frames += len(msgs)
        data, d, c = impair(data, self.faults.tx_drop, self.faults.tx_corrupt, self._rng)
        self.counters.bytes_dropped_tx += d
        self.counters.bytes_corrupted_tx += c
        self.pty.write(data)

    def _on_rx(self, data: bytes, mono: float) -> None:
        if self.faults.silent:
            self.counters.bytes_ignored_silent += len(data)
            return
        data, d, c = impair(data, self.faults.rx_drop, self.faults.rx_corrupt, self._rng)
        self.counters.bytes_dropped_rx += d
        self.counters.bytes_corrupted_rx += c
        now_us = self._mcu_us(mono)
        for msg in self.fw.decoder.feed(data):
            self._emit(self.fw.receive(msg, now_us))
        self._apply_torque(mono)

    def _watch_pty(self) -> None:
        fd = self.pty.fd
        if fd == self._registered_fd:
            return
        if self._registered_fd is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self._registered_fd)
        self._registered_fd = fd
        if fd is not None:
            self._sel.register(fd, selectors.EVENT_READ, "pty")

    # -- faults and control ----------------------------------------------------------------------------------
    def control(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Apply one control command (see docs/hil.md) and return the board's status."""
        if not isinstance(cmd, dict):
            raise ValueError("expected a JSON object")
        mono = time.monotonic()
        switches = {
            k: v for k, v in cmd.items() if k in ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt", "silent")
        }
        unknown = set(cmd) - set(switches) - {"unplug", "plug", "reset", "status", "stop"}
        if unknown:
            raise ValueError(f"unknown control key(s): {', '.join(sorted(unknown))}")
        self.faults.update(switches)
        if switches:
            self._log({"event": "faults", **dataclasses.asdict(self.faults)})
        if "unplug" in cmd:
            secs = cmd["unplug"]
            self.pty.unplug()
            self._watch_pty()
            self._replug_at = None if secs in (None, True, 0) else mono + float(secs)
            self._log({"event": "unplugged", "for_s": self._replug_at and float(secs)})
        if cmd.get("plug"):
            self._plug()
        if cmd.get("reset"):
            self.reset(mono)
        if cmd.get("stop"):
            self.stop()
        return self.status()

    def _plug(self) -> None:
        self._replug_at = None
        dev = self.pty.plug()
        self._watch_pty()
        self._log({"event": "plugged", "device": dev})

    def reset(self, mono: float | None = None) -> None:
        """Reboot the MCU (as its reset pin would): everything but the plant starts over."""
        mono = time.monotonic() if mono is None else mono
        self._advance(mono)
        self.counters.resets += 1
        self._boot(mono)
        self._log({"event": "reset"})

    def status(self) -> dict[str, Any]:
        fw = self.fw
        last = fw.last_cmd
        return {
            "robot_id": self.robot_id,
            "device": self.pty.device if self.pty.plugged else None,
            "link": self.opts.link,
            "plugged": self.pty.plugged,
            "armed": fw.armed,
            "hello_ok": fw.hello_ok,
            "faults": [n for b, n in FAULT_NAMES.items() if fw.faults & b],
            "config": {
                "watchdog_ms": fw.watchdog_ms,
                "torque_limit_mnm": fw.torque_limit_mnm,
                "telemetry_hz": fw.telemetry_hz,
            },
            "torque_mnm": list(fw.torque_mnm),
            "last_command": None
            if last is None
            else {"seq": last.seq, "torque_mnm": list(last.torque_mnm), "enable": last.enable},
            "switches": dataclasses.asdict(self.faults),
            "sim_s": self._steps * self._dt,
            "mcu": dataclasses.asdict(fw.counters),
            "decoder": fw.decoder.counters.as_dict(),
            "board": dataclasses.asdict(self.counters),
            "pty": dataclasses.asdict(self.pty.counters),
        }

    def _serve_control(self) -> None:
        assert self._ctl_sock is not None
        try:
            conn, _ = self._ctl_sock.accept()
        except BlockingIOError:
            return
        with conn:
            conn.settimeout(1.0)
            buf = b""
            try:
                while not buf.endswith(b"\n"):
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                try:
                    reply: dict[str, Any] = {"ok": True, **self.control(json.loads(buf or b"{}"))}
                except (ValueError, TypeError) as e:
                    reply = {"ok": False, "error": str(e)}
                conn.sendall(json.dumps(reply).encode() + b"\n")
            except OSError:
                pass

    # -- the loop ---------------------------------------------------------------------------------------
    def _drain_events(self, mono: float) -> None:
        fw = self.fw
        if fw.events:
            boot_wall = self._wall(self._boot_mono)
            for us, name, details in fw.events:
                self._log(
                    {
                        "event": name,
                        "mcu_s": us / 1e6,
                        "wall_s": boot_wall + us / 1e6 / self.opts.time_scale,
                        **details,
                    }
                )
            fw.events.clear()

    def run_once(self, timeout_s: float = 0.05) -> None:
        """One pass of the loop: wait for input or the next deadline (at most ``timeout_s``), then act."""
        now = time.monotonic()
        deadlines = [now + timeout_s, self._next_telemetry]
        d = self.pty.next_deadline(now)
        if d is not None:
            deadlines.append(d)
        if self._replug_at is not None:
            deadlines.append(self._replug_at)
        if self._schedule:
            deadlines.append(self._mono0 + self._schedule[0][0] / self.opts.time_scale)
        wait = max(0.0, min(deadlines) - now)
        for key, _ in self._sel.select(wait):
            if key.data == "pty":
                if not self.pty.read_ready():
                    self.pty.unplug()
                    self._watch_pty()
            elif key.data == "ctl":
                self._serve_control()
        self.counters.loop_wakeups += 1
        mono = time.monotonic()
        self._advance(mono)
        while self._schedule and mono >= self._mono0 + self._schedule[0][0] / self.opts.time_scale:
            _, cmd = self._schedule.pop(0)
            self._log({"event": "scheduled", "command": cmd})
            self.control(cmd)
        if self._replug_at is not None and mono >= self._replug_at:
            self._plug()
        data = self.pty.pump(mono)
        if data:
            self._on_rx(data, mono)
        now_us = self._mcu_us(mono)
        if not self.faults.silent:
            self._emit(self.fw.tick(now_us))
        else:
            self.fw.tick(now_us)
        self._apply_torque(mono)
        if mono >= self._next_telemetry:
            period = 1.0 / (self.fw.telemetry_hz * self.opts.time_scale)
            sample = self.sensors.sample((mono - self._boot_mono) * self.opts.time_scale, self.plant.state)
            self._emit([self.fw.telemetry(sample)])
            self.counters.telemetry += 1
            self._next_telemetry += period
            if self._next_telemetry < mono:  # fell behind (e.g. after a stall): no burst of stale frames
                self._next_telemetry = mono + period
        self.pty.pump(mono)
        self._drain_events(mono)

    def run(self) -> None:
        try:
            while not self._stop:
                self.run_once()
        finally:
            self.close()

    def close(self) -> None:
        mono = time.monotonic()
        self._advance(mono)
        self._drain_events(mono)
        if self._trace_file is not None:
            self._trace_sample()
            self._trace_file.close()
            self._trace_file = None
        if self.opts.summary:
            tmp = self.opts.summary + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(self.status(), f, indent=1)
            os.replace(tmp, self.opts.summary)
        self.pty.close()
        if self._ctl_sock is not None:
            self._ctl_sock.close()
            self._ctl_sock = None
            if self.opts.control:
                with contextlib.suppress(OSError):
                    os.unlink(self.opts.control)
        self._sel.close()


def send_control(path: str, command: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one control command to a running mock's control socket and return its reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(json.dumps(command).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    reply = json.loads(buf)
    if not isinstance(reply, dict):
        raise ValueError(f"unexpected reply {reply!r}")
    return reply


def install_signal_handlers(board: MockStm32) -> None:
    """SIGTERM/SIGINT: stop cleanly (summary written, device closed); SIGUSR1: reset the MCU;
    SIGUSR2: toggle ``silent``."""

    def _stop(signum: int, frame: object) -> None:
        board.stop()

    def _reset(signum: int, frame: object) -> None:
        board._schedule.insert(0, (0.0, {"reset": True}))

    def _silent(signum: int, frame: object) -> None:
        board._schedule.insert(0, (0.0, {"silent": not board.faults.silent}))

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGUSR1, _reset)
    signal.signal(signal.SIGUSR2, _silent)


def json_logger(robot_id: int, stream: IO[str] = sys.stderr) -> Callable[[dict[str, Any]], None]:
    def log(rec: dict[str, Any]) -> None:
        rec = {"ts": round(time.time(), 6), "component": "stm32", "robot_id": robot_id, **rec}
        stream.write(json.dumps(rec, default=str) + "\n")
        stream.flush()

    return log


__all__ += ["BoardCounters", "MockOptions", "impair", "install_signal_handlers", "json_logger"]
