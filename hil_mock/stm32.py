"""The mock STM32 motor board: the firmware's behaviour in Python, on a throttled pseudo-terminal.

Two layers:

- The MCU's behaviour of firmware_protocol/SPEC.md §7 is :class:`firmware_protocol.mcu.McuStateMachine`, the
  line-for-line Python mirror of the C module the real firmware runs: Hello handshake, Config while disarmed,
  Arm/Disarm with Acks, TorqueCommand applied only while armed and enabled (clipped to the torque limit), the
  command watchdog (no valid command within the timeout while armed: zero torque, disarmed, FAULT_WATCHDOG
  latched, one FaultReport), Ping/Pong, Telemetry at the configured rate and McuStats every second.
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
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any, Protocol

from firmware_protocol import (
    FAULT_NAMES,
    Decoder,
    Encoder,
    Message,
    TorqueCommand,
)
from firmware_protocol.mcu import McuStateMachine
from hil_mock.control_socket import ControlSocket
from hil_mock.plant import Plant
from hil_mock.pty_throttle import ThrottledPty
from hil_mock.sensors import SensorSuite
from onboard.core.config import FleetConfig
from onboard.core.model import WheelTorques

__all__ = ["FIRMWARE_ID", "FaultSwitches", "MockStm32"]

FIRMWARE_ID = 0x4D4F434B  # "MOCK"
_U32 = 0xFFFF_FFFF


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
        """Set some switches; nothing changes if any value is invalid."""
        new: dict[str, Any] = {}
        for k, v in values.items():
            if k == "silent":
                if not isinstance(v, bool):
                    raise ValueError(f"silent: expected true or false, got {v!r}")
                new[k] = v
            elif k in ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt"):
                p = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else -1.0
                if not 0.0 <= p <= 1.0:
                    raise ValueError(f"{k}: expected a probability in [0, 1], got {v!r}")
                new[k] = p
            else:
                raise ValueError(f"unknown fault switch {k!r}")
        for k, v in new.items():
            setattr(self, k, v)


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
    frames_tx: int = 0
    telemetry: int = 0
    commands: int = 0
    commands_applied: int = 0
    resets: int = 0
    physics_steps: int = 0
    loop_wakeups: int = 0
    wakeups_late_over_20ms: int = 0  # woke more than 20 ms after its deadline (the host did not run it)
    max_wakeup_late_ms: float = 0.0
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


_FAULT_BITS = {name: bit for bit, name in FAULT_NAMES.items()}
_SWITCH_KEYS = ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt", "silent")
_CONTROL_KEYS = (*_SWITCH_KEYS, "unplug", "plug", "reset", "fault", "clear_fault", "status", "stop")


class MockStm32:
    """One mock motor board (see the module docstring). ``run()`` blocks until :meth:`stop` or a signal.

    The firmware's session logic is :class:`firmware_protocol.mcu.McuStateMachine`, the Python mirror of the C
    module the real board runs (``c/fp_mcu.c``): this class only gives it a clock, a UART and a plant.
    """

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
        self.last_cmd: TorqueCommand | None = None
        self.last_cmd_wall_s: float | None = None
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
        self._sel = selectors.DefaultSelector()
        self._registered_fd: int | None = None
        self._boot(self._mono0)
        self._ctl: ControlSocket | None = None
        if opts.control:
            self._ctl = ControlSocket(opts.control)
            self._sel.register(self._ctl.sock, selectors.EVENT_READ, "ctl")  # type: ignore[arg-type]
        self._watch_pty()
        if self._trace_file:
            header = {
                "robot_id": self.robot_id,
                "head_offset_m": self.vehicle.head_offset_m,
                "physics_hz": cfg.rates.physics_hz,
                "trace_hz": cfg.rates.physics_hz / max(1, self._trace_every),
                "wall0_s": self._wall0,
                "time_scale": opts.time_scale,
                "fields": ["wall_s", "x_m", "y_m", "yaw_rad", "v_mps", "omega_radps", "tau_nm", "armed"],
            }
            self._trace_file.write(json.dumps(header) + "\n")
            self._trace_sample()

    # -- time ----------------------------------------------------------------------------------------------
    def _sim_s(self, mono: float) -> float:
        return (mono - self._mono0) * self.opts.time_scale

    def _mcu_us(self, mono: float) -> int:
        return round((mono - self._boot_mono) * self.opts.time_scale * 1e6) & _U32

    def _mono_at_us(self, mcu_us: int, mono: float) -> float:
        """The monotonic time at which the MCU clock reads ``mcu_us`` (the next such time from ``mono``)."""
        ahead = (mcu_us - self._mcu_us(mono)) & _U32
        if ahead >= 0x8000_0000:
            ahead = 0
        return mono + ahead / 1e6 / self.opts.time_scale

    def _wall(self, mono: float) -> float:
        return self._wall0 + (mono - self._mono0)

    def _boot(self, mono: float) -> None:
        """Power-on (or reset): a fresh MCU, clock at 0; the plant keeps its state, its wheels stop."""
        self._boot_mono = mono
        self.mcu = McuStateMachine(firmware_id=FIRMWARE_ID, now_us=0)
        self.decoder = Decoder()
        self.encoder = Encoder()
        seed = self.opts.seed * 1000 + self.robot_id + 7919 * self.counters.resets
        self.sensors = SensorSuite(self.cfg.sensors, self.vehicle, seed=seed)
        self._applied_mnm: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._seen_armed = False
        self._seen_faults = 0
        self._wake_late_ms = 0.0  # how late the current loop pass woke after its deadline
        self.plant.set_torques(WheelTorques.zero())

    def stop(self) -> None:
        self._stop = True

    def request(self, cmd: dict[str, Any]) -> None:
        """Run a control command on the loop's next pass (safe from a signal handler)."""
        self._schedule.insert(0, (0.0, cmd))

    # -- physics ------------------------------------------------------------------------------------------
    def _advance(self, mono: float) -> None:
        """Step the plant up to ``mono`` at the physics rate with the torques held since the last change,
        in batches between two trace samples."""
        target = int(self._sim_s(mono) / self._dt)
        n = target - self._steps
        if n <= 0:
            return
        self.counters.physics_steps += n
        every = self._trace_every
        while self._steps < target:
            batch = target - self._steps
            if every:
                batch = min(batch, every - self._steps % every)
            self.plant.advance_n(batch, self._dt)
            self._steps += batch
            if every and self._steps % every == 0:
                self._trace_sample()

    def _trace_sample(self) -> None:
        if self._trace_file is None:
            return
        p = self.plant
        pose = p.pose
        tau = p.applied_torques
        wall = self._wall0 + self._steps * self._dt / self.opts.time_scale
        self._trace_file.write(
            f"[{wall:.6f},{pose.x_m:.6f},{pose.y_m:.6f},{pose.yaw_rad:.6f},{p.v_mps:.6f},{p.omega_radps:.6f},"
            f"[{tau.fl_nm:.4f},{tau.rl_nm:.4f},{tau.fr_nm:.4f},{tau.rr_nm:.4f}],{int(self.mcu.armed)}]\n"
        )

    def _apply_torque(self, mono: float) -> None:
        """Hand the MCU's output to the wheels (and log arming/fault transitions)."""
        mcu = self.mcu
        if mcu.armed != self._seen_armed:
            self._seen_armed = mcu.armed
            self._log({"event": "armed" if mcu.armed else "disarmed", "wall_s": self._wall(mono)})
        if mcu.faults != self._seen_faults:
            raised = mcu.faults & ~self._seen_faults
            self._seen_faults = mcu.faults
            if raised:
                names = [n for b, n in FAULT_NAMES.items() if raised & b]
                since = None if self.last_cmd_wall_s is None else self._wall(mono) - self.last_cmd_wall_s
                self._log(
                    {
                        "event": "fault",
                        "faults": names,
                        "wall_s": self._wall(mono),
                        "since_last_command_ms": None if since is None else round(since * 1e3, 1),
                        "wakeup_late_ms": round(self._wake_late_ms, 1),
                    }
                )
        t = mcu.torque_mnm
        if t == self._applied_mnm:
            return
        self._applied_mnm = t
        self.plant.set_torques(WheelTorques(t[0] / 1000.0, t[1] / 1000.0, t[2] / 1000.0, t[3] / 1000.0))
        if self.counters.first_torque_wall_s is None and any(t):
            self.counters.first_torque_wall_s = self._wall(mono)

    # -- serial -------------------------------------------------------------------------------------------
    def _emit(self, msgs: list[Message]) -> None:
        if not msgs or self.faults.silent or not self.pty.plugged:
            return
        data = b"".join(self.encoder.encode(m) for m in msgs)
        self.counters.frames_tx += len(msgs)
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
        for msg in self.decoder.feed(data):
            if isinstance(msg, TorqueCommand):
                self.counters.commands += 1
                self.last_cmd, self.last_cmd_wall_s = msg, self._wall(mono)
            self._emit(self.mcu.on_message(msg, now_us))
            if isinstance(msg, TorqueCommand) and self.mcu.enabled:
                self.counters.commands_applied += 1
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
        unknown = set(cmd) - set(_CONTROL_KEYS)
        if unknown:
            raise ValueError(f"unknown control key(s): {', '.join(sorted(unknown))}")
        for key in ("fault", "clear_fault"):
            if key in cmd and cmd[key] not in _FAULT_BITS:
                raise ValueError(f"{key}: expected one of {', '.join(_FAULT_BITS)}, got {cmd[key]!r}")
        unplug_s: float | None = None  # None: until "plug"
        if "unplug" in cmd:
            secs = cmd["unplug"]
            if secs is not None and secs is not True:
                if isinstance(secs, bool) or not isinstance(secs, (int, float)) or not 0 <= secs < 1e6:
                    raise ValueError(f"unplug: expected seconds >= 0, true or null, got {secs!r}")
                unplug_s = float(secs) or None
        mono = time.monotonic()
        self._advance(mono)
        switches = {k: v for k, v in cmd.items() if k in _SWITCH_KEYS}
        if switches:
            self.faults.update(switches)
            self._log({"event": "switches", **dataclasses.asdict(self.faults)})
        if "fault" in cmd:  # a fault condition appears: latched, reported, and it keeps Arm refused
            bit = _FAULT_BITS[cmd["fault"]]
            self.mcu.active_faults |= bit
            report = self.mcu.raise_fault(bit, 0, self._mcu_us(mono))
            self._emit([report] if report else [])
        if "clear_fault" in cmd:
            self.mcu.active_faults &= ~_FAULT_BITS[cmd["clear_fault"]]
        if "unplug" in cmd:
            self.pty.unplug()
            self._watch_pty()
            self._replug_at = None if unplug_s is None else mono + unplug_s
            self._log({"event": "unplugged", "for_s": unplug_s})
        if cmd.get("plug"):
            self._plug()
        if cmd.get("reset"):
            self.reset(mono)
        if cmd.get("stop"):
            self.stop()
        self._apply_torque(mono)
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
        self._log({"event": "reset", "wall_s": self._wall(mono)})

    def status(self) -> dict[str, Any]:
        mcu, last = self.mcu, self.last_cmd
        return {
            "robot_id": self.robot_id,
            "device": self.pty.device if self.pty.plugged else None,
            "link": self.opts.link,
            "plugged": self.pty.plugged,
            "armed": mcu.armed,
            "hello_ok": mcu.hello_ok,
            "faults": [n for b, n in FAULT_NAMES.items() if mcu.faults & b],
            "config": {
                "watchdog_ms": mcu.watchdog_ms,
                "torque_limit_mnm": mcu.torque_limit_mnm,
                "telemetry_hz": mcu.telemetry_hz,
            },
            "torque_mnm": list(mcu.torque_mnm),
            "last_command": None
            if last is None
            else {
                "seq": last.seq,
                "torque_mnm": list(last.torque_mnm),
                "enable": last.enable,
                "wall_s": self.last_cmd_wall_s,
            },
            "watchdog_trips": mcu.watchdog_trips,
            "switches": dataclasses.asdict(self.faults),
            "sim_s": self._steps * self._dt,
            "decoder": self.decoder.counters.as_dict(),
            "board": dataclasses.asdict(self.counters),
            "pty": dataclasses.asdict(self.pty.counters),
        }

    # -- the loop ---------------------------------------------------------------------------------------
    def run_once(self, timeout_s: float = 0.05) -> None:
        """One pass of the loop: wait for input or the next deadline (at most ``timeout_s``), then act."""
        now = time.monotonic()
        mcu = self.mcu
        deadlines = [now + timeout_s, self._mono_at_us(mcu.next_telemetry_us, now)]
        if mcu.armed and mcu.have_cmd:  # wake exactly when the watchdog would trip
            deadlines.append(self._mono_at_us(mcu.last_cmd_us + mcu.watchdog_ms * 1000 + 1, now))
        d = self.pty.next_deadline(now)
        if d is not None:
            deadlines.append(d)
        if self._replug_at is not None:
            deadlines.append(self._replug_at)
        if self._schedule:
            deadlines.append(self._mono0 + self._schedule[0][0] / self.opts.time_scale)
        wake_at = min(deadlines)
        for key, _ in self._sel.select(max(0.0, wake_at - now)):
            if key.data == "pty":
                if not self.pty.read_ready():
                    self.pty.unplug()
                    self._watch_pty()
            elif key.data == "ctl" and self._ctl is not None:
                self._ctl.serve(self.control)
        self.counters.loop_wakeups += 1
        mono = time.monotonic()
        self._wake_late_ms = max(0.0, (mono - wake_at) * 1e3)
        if self._wake_late_ms > 20.0:
            self.counters.wakeups_late_over_20ms += 1
            if self.counters.wakeups_late_over_20ms <= 20:  # the first ones, to lay against other journals
                self._log(
                    {
                        "event": "late_wakeup",
                        "late_ms": round(self._wake_late_ms, 1),
                        "wall_s": self._wall(mono),
                    }
                )
        self.counters.max_wakeup_late_ms = max(self.counters.max_wakeup_late_ms, round(self._wake_late_ms, 1))
        self._advance(mono)
        while self._schedule and mono >= self._mono0 + self._schedule[0][0] / self.opts.time_scale:
            _, cmd = self._schedule.pop(0)
            self._log({"event": "command", "command": cmd})
            self.control(cmd)
        if self._replug_at is not None and mono >= self._replug_at:
            self._plug()
        data = self.pty.pump(mono)
        if data:
            self._on_rx(data, mono)
        now_us = self._mcu_us(mono)
        tick = self.mcu.tick(now_us)
        out: list[Message] = []
        if tick.fault_report is not None:
            out.append(tick.fault_report)
        if tick.telemetry:
            t_s = (mono - self._boot_mono) * self.opts.time_scale
            s = self.sensors.sample(t_s, self.plant.state)
            out.append(self.mcu.telemetry(s.mcu_time_us, s.encoder_counts, s.gyro_raw, s.accel_raw))
            self.counters.telemetry += 1
        if tick.stats:
            out.append(self.mcu.stats(self.decoder.counters))
        self._emit(out)
        self._apply_torque(mono)
        self.pty.pump(mono)

    def run(self) -> None:
        try:
            while not self._stop:
                self.run_once()
        finally:
            self.close()

    def close(self) -> None:
        mono = time.monotonic()
        self._advance(mono)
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
        if self._ctl is not None:
            self._ctl.close()
            self._ctl = None
        self._sel.close()


class SignalledBoard(Protocol):
    """What :func:`install_signal_handlers` needs of a board (the Python mock and the firmware under QEMU)."""

    faults: FaultSwitches

    def stop(self) -> None: ...

    def request(self, cmd: dict[str, Any]) -> None: ...


def install_signal_handlers(board: SignalledBoard) -> None:
    """SIGTERM/SIGINT: stop cleanly (summary written, device closed); SIGUSR1: reset the MCU;
    SIGUSR2: toggle ``silent``."""

    def _stop(signum: int, frame: object) -> None:
        board.stop()

    def _reset(signum: int, frame: object) -> None:
        board.request({"reset": True})

    def _silent(signum: int, frame: object) -> None:
        board.request({"silent": not board.faults.silent})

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
