"""The mock STM32 motor board: the firmware's behaviour in Python, on a throttled pseudo-terminal.

Two layers:

- The MCU's behaviour of firmware_protocol/SPEC.md §7 is :class:`firmware_protocol.mcu.McuStateMachine`, the
  line-for-line Python mirror of the C module the real firmware runs: Hello handshake, Config while disarmed,
  Arm/Disarm with Acks, TorqueCommand applied only while armed and enabled (clipped to the torque limit), the
  command watchdog (no valid command within the timeout while armed: zero torque, disarmed, FAULT_WATCHDOG
  latched, one FaultReport), Ping/Pong, Telemetry at the configured rate and McuStats every second.
- :class:`MockStm32` is the board, in the shell it shares with the firmware under QEMU
  (:class:`~hil_mock.board_shell.BoardShell`): a :class:`~hil_mock.pty_throttle.ThrottledPty` (the UART at its
  baud rate), the virtual :class:`~hil_mock.plant.Plant` stepped at the physics rate in batches on the
  monotonic clock (scaled by ``time_scale``), the :class:`~hil_mock.sensors.SensorSuite` sampled for each
  Telemetry frame, a true-state trace file for the fleet runner, fault switches and a control socket. One
  thread, one ``selectors`` loop, no busy waiting: it wakes for input, for the next Telemetry frame and for
  the UART.

Fault switches (:class:`FaultSwitches`, settable from the command line and at run time through the control
socket, see docs/hil.md): drop or corrupt bytes in either direction (per-byte probabilities), ``silent`` (stop
answering: nothing is sent and nothing received is acted upon; the watchdog still runs), unplug the device
(optionally for a time), reset the MCU (reboot: disarmed, handshake forgotten, clock and counters restart; the
plant keeps moving).

Wiring faults (:class:`~hil_mock.board_shell.BoardWiring`, for ``onboard bringup``; command line and control
socket): a motor wired backwards (its torque reversed), an encoder counting backwards, the MPU6050 mounted
with other axes; and ``lifted``: the robot on a block, each wheel spinning freely under its own torque
(first order, ``LIFTED_WHEEL_TAU_S`` and ``LIFTED_WHEEL_RADPS_PER_NM``), the body still.

The plant starts at rest at the robot's initial pose (a robot on the floor is still before its start; the
daemon calibrates the gyro at standstill), whatever initial speed the fleet file gives for the paper's
simulation.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_protocol import (
    FAULT_NAMES,
    Decoder,
    Encoder,
    Message,
    TorqueCommand,
)
from firmware_protocol.mcu import McuStateMachine
from hil_mock.board_shell import (
    SWITCH_KEYS,
    WIRING_KEYS,
    BoardShell,
    BoardWiring,
    FaultSwitches,
    MockOptions,
    impair,
    install_signal_handlers,
    json_logger,
)
from hil_mock.sensors import SensorSuite
from onboard.core.config import FleetConfig
from onboard.core.model import RawSensorFrame, WheelTorques

__all__ = [
    "FIRMWARE_ID",
    "LIFTED_WHEEL_RADPS_PER_NM",
    "LIFTED_WHEEL_TAU_S",
    "BoardCounters",
    "BoardWiring",
    "FaultSwitches",
    "MockOptions",
    "MockStm32",
    "impair",
    "install_signal_handlers",
    "json_logger",
]

FIRMWARE_ID = 0x4D4F434B  # "MOCK"
_U32 = 0xFFFF_FFFF
LIFTED_WHEEL_TAU_S = 0.1
"""A lifted wheel's speed follows its torque with this time constant (rotor and gearbox inertia over loss)."""
LIFTED_WHEEL_RADPS_PER_NM = 50.0
"""A lifted wheel's steady speed per N·m of torque (the gearbox's viscous loss)."""


LATE_WAKEUPS_KEPT = 20
"""How many times the loop was not run for more than 20 ms (woken late, or preempted within or between two
passes) the board keeps (``late_wakeups``) and logs."""
COMMAND_GAP_NOTED_S = 0.05
"""A gap between two torque commands longer than this (five periods at 100 Hz) is noted (``command_gaps``)."""
COMMAND_GAPS_KEPT = 20
"""How many of those gaps the board keeps and logs."""
_COMMAND_FRAME_BYTES = len(Encoder().encode(TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=False)))
"""A torque command's frame on the wire (its length does not depend on its values)."""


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
    wakeups_late_over_20ms: int = 0  # not run for more than 20 ms: woken late or preempted (_note_held_off)
    max_wakeup_late_ms: float = 0.0
    # the first LATE_WAKEUPS_KEPT of those: [wall clock at its end (s), how long (ms)], to lay against the
    # fleet's other journals (the boot's, before the start, are among them)
    late_wakeups: list[list[float]] = dataclasses.field(default_factory=list)
    first_torque_wall_s: float | None = None  # first time a non-zero torque reached the wheels
    command_gaps_over_50ms: int = 0
    # the first COMMAND_GAPS_KEPT of those: [wall clock at the command that ended it (s), the gap (ms), the
    # commands that arrived with it (the daemon sends one a control period: many means that the daemon sent
    # them during the gap and they waited on the way), the longest time this loop was not run in it (ms)]
    command_gaps: list[list[float]] = dataclasses.field(default_factory=list)


_FAULT_BITS = {name: bit for bit, name in FAULT_NAMES.items()}
_CONTROL_KEYS = (
    *SWITCH_KEYS,
    *WIRING_KEYS,
    "unplug",
    "plug",
    "reset",
    "fault",
    "clear_fault",
    "status",
    "stop",
)


class MockStm32(BoardShell):
    """One mock motor board (see the module docstring). ``run()`` blocks until :meth:`stop` or a signal.

    The firmware's session logic is :class:`firmware_protocol.mcu.McuStateMachine`, the Python mirror of the C
    module the real board runs (``c/fp_mcu.c``): this class only gives it a clock, a UART and a plant (the
    UART, the plant's stepping, the switches and the control socket are the shell's, :class:`BoardShell`).
    """

    counters: BoardCounters

    def __init__(
        self, cfg: FleetConfig, opts: MockOptions, log: Callable[[dict[str, Any]], None] | None = None
    ) -> None:
        if not opts.time_scale > 0.0:
            raise ValueError(f"time_scale must be > 0, got {opts.time_scale}")
        super().__init__(cfg, opts, log, fault_seed="stm32-faults")
        self.counters = BoardCounters()
        self.wiring: BoardWiring = opts.wiring
        self._lift_radps = [0.0, 0.0, 0.0, 0.0]  # the lifted wheels' speeds
        self._lift_rad = [0.0, 0.0, 0.0, 0.0]  # what the lifted wheels turned (added to the plant's angles)
        self._lift_nm = [0.0, 0.0, 0.0, 0.0]
        self._lift_sim_s = 0.0
        if opts.wiring.lifted:
            self.plant.set_torques(WheelTorques.zero())
        self._boot(self._mono0)
        self._open()

    # -- time ----------------------------------------------------------------------------------------------
    def _mcu_us(self, mono: float) -> int:
        return round((mono - self._boot_mono) * self.opts.time_scale * 1e6) & _U32

    def _mono_at_us(self, mcu_us: int, mono: float) -> float:
        """The monotonic time at which the MCU clock reads ``mcu_us`` (the next such time from ``mono``)."""
        ahead = (mcu_us - self._mcu_us(mono)) & _U32
        if ahead >= 0x8000_0000:
            ahead = 0
        return mono + ahead / 1e6 / self.opts.time_scale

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
        self._last_cmd_mono: float | None = None  # when the last torque command arrived (since this boot)
        self._held_off_ms = 0.0  # the longest time the loop was not run since then (_note_held_off)
        self._pass_end: float | None = None  # when the last pass of the loop ended
        self._spin_lifted(mono)
        self._lift_nm = [0.0, 0.0, 0.0, 0.0]
        self.plant.set_torques(WheelTorques.zero())

    def _restart(self, mono: float) -> None:
        """Reboot the MCU (as its reset pin would): everything but the plant starts over."""
        self._boot(mono)

    def _is_armed(self) -> bool:
        return self.mcu.armed

    # -- the wheels -----------------------------------------------------------------------------------------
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
        self._set_wheels(mono)
        if self.counters.first_torque_wall_s is None and any(t):
            self.counters.first_torque_wall_s = self._wall(mono)

    def _set_wheels(self, mono: float) -> None:
        """The MCU's torques through the motors' wiring, to the ground or (lifted) to the free wheels."""
        t = self._applied_mnm
        nm = [t[k] / (-1000.0 if k in self.wiring.flip_motor else 1000.0) for k in range(4)]
        self._spin_lifted(mono)
        if self.wiring.lifted:
            self._lift_nm = nm
            self.plant.set_torques(WheelTorques.zero())
        else:
            self._lift_nm = [0.0, 0.0, 0.0, 0.0]
            self._lift_radps = [0.0, 0.0, 0.0, 0.0]
            self.plant.set_torques(WheelTorques(nm[0], nm[1], nm[2], nm[3]))

    def _spin_lifted(self, mono: float) -> None:
        """Bring the lifted wheels up to ``mono`` (their torques held since the last call: exact solution)."""
        now = self._sim_s(mono)
        dt = now - self._lift_sim_s
        self._lift_sim_s = now
        if dt <= 0.0 or not self.wiring.lifted:
            return
        tau = LIFTED_WHEEL_TAU_S
        decay = math.exp(-dt / tau)
        for k in range(4):
            w_ss = self._lift_nm[k] * LIFTED_WHEEL_RADPS_PER_NM
            w0 = self._lift_radps[k]
            self._lift_rad[k] += w_ss * dt + (w0 - w_ss) * tau * (1.0 - decay)
            self._lift_radps[k] = w_ss + (w0 - w_ss) * decay

    def _wired_sample(self, t_s: float, mono: float) -> RawSensorFrame:
        """The sensors as the board's wiring delivers them."""
        self._spin_lifted(mono)
        state = self.plant.state
        if any(self._lift_rad):
            a = state.wheel_angles_rad
            lifted = tuple(a[k] + self._lift_rad[k] for k in range(4))
            state = dataclasses.replace(state, wheel_angles_rad=lifted)  # type: ignore[arg-type]
        s = self.sensors.sample(t_s, state)
        w = self.wiring
        if not (w.flip_encoder or w.flip_motor) and w.imu_axes == "+x+y+z":
            return s
        c = [
            ((-n + 0x8000_0000) & _U32) - 0x8000_0000 if k in w.flip_encoder else n
            for k, n in enumerate(s.encoder_counts)
        ]
        g = [max(-32768, min(32767, sg * s.gyro_raw[a])) for sg, a in w.axes]
        ac = [max(-32768, min(32767, sg * s.accel_raw[a])) for sg, a in w.axes]
        return RawSensorFrame(
            s.mcu_time_us, (c[0], c[1], c[2], c[3]), (g[0], g[1], g[2]), (ac[0], ac[1], ac[2])
        )

    # -- serial -------------------------------------------------------------------------------------------
    def _emit(self, msgs: list[Message]) -> None:
        if not msgs or not self._link_up:
            return
        data = b"".join(self.encoder.encode(m) for m in msgs)
        self.counters.frames_tx += len(msgs)
        self._to_host(data)

    def _on_host(self, data: bytes, mono: float) -> None:
        received = self._from_host(data)
        if received is None:
            return
        now_us = self._mcu_us(mono)
        msgs = self.decoder.feed(received)
        if self._last_cmd_mono is not None and mono - self._last_cmd_mono > COMMAND_GAP_NOTED_S:
            self._note_command_gap(msgs, mono)
        for msg in msgs:
            if isinstance(msg, TorqueCommand):
                self.counters.commands += 1
                self.last_cmd, self.last_cmd_wall_s = msg, self._wall(mono)
                self._last_cmd_mono, self._held_off_ms = mono, 0.0
            self._emit(self.mcu.on_message(msg, now_us))
            if isinstance(msg, TorqueCommand) and self.mcu.enabled:
                self.counters.commands_applied += 1
        self._apply_torque(mono)

    def _note_command_gap(self, msgs: list[Message], mono: float) -> None:
        """A gap of more than ``COMMAND_GAP_NOTED_S`` since the last torque command ends, if ``msgs`` has one:
        counted, and the first ``COMMAND_GAPS_KEPT`` kept with the commands that came with it (those decoded
        now and those the UART still holds) and the longest time this loop was not run during the gap, to
        tell who held the commands: the daemon (one command), the pseudo-terminal's kernel path (many, this
        loop run) or this loop (many, this loop not run)."""
        decoded = sum(isinstance(m, TorqueCommand) for m in msgs)
        if not decoded:
            return
        assert self._last_cmd_mono is not None
        c = self.counters
        c.command_gaps_over_50ms += 1
        if len(c.command_gaps) >= COMMAND_GAPS_KEPT:
            return
        came = decoded + self.pty.rx_pending // _COMMAND_FRAME_BYTES
        gap = [round(self._wall(mono), 3), round((mono - self._last_cmd_mono) * 1e3, 1), came]
        c.command_gaps.append([*gap, round(self._held_off_ms, 1)])
        self._log({"event": "command_gap", "gap_ms": gap[1], "commands_at_once": came, "wall_s": gap[0]})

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
        switches = {k: v for k, v in cmd.items() if k in SWITCH_KEYS}
        wiring = {k: v for k, v in cmd.items() if k in WIRING_KEYS}
        if wiring:
            self._spin_lifted(mono)  # the lifted wheels up to now, with the wiring until now
            self.wiring.update(wiring)  # validated before anything changes
        if switches:
            self.faults.update(switches)
            self._log({"event": "switches", **dataclasses.asdict(self.faults)})
        if wiring:
            self._set_wheels(mono)
            self._log({"event": "wiring", **dataclasses.asdict(self.wiring)})
        if "fault" in cmd:  # a fault condition appears: latched, reported, and it keeps Arm refused
            bit = _FAULT_BITS[cmd["fault"]]
            self.mcu.active_faults |= bit
            report = self.mcu.raise_fault(bit, 0, self._mcu_us(mono))
            self._emit([report] if report else [])
        if "clear_fault" in cmd:
            self.mcu.active_faults &= ~_FAULT_BITS[cmd["clear_fault"]]
        self._control_shell(cmd, mono, unplug_s)
        self._apply_torque(mono)
        return self.status()

    def status(self) -> dict[str, Any]:
        mcu = self.mcu
        return {
            "robot_id": self.robot_id,
            **self._link_status(),
            "armed": mcu.armed,
            "hello_ok": mcu.hello_ok,
            "faults": [n for b, n in FAULT_NAMES.items() if mcu.faults & b],
            "config": {
                "watchdog_ms": mcu.watchdog_ms,
                "torque_limit_mnm": mcu.torque_limit_mnm,
                "telemetry_hz": mcu.telemetry_hz,
            },
            "torque_mnm": list(mcu.torque_mnm),
            "last_command": self._last_command_status(),
            "watchdog_trips": mcu.watchdog_trips,
            "switches": dataclasses.asdict(self.faults),
            "wiring": dataclasses.asdict(self.wiring),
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
        wake_at = self._wait(now, deadlines)
        self.counters.loop_wakeups += 1
        mono = time.monotonic()
        self._wake_late_ms = max(0.0, (mono - wake_at) * 1e3)
        between_ms = 0.0 if self._pass_end is None else (now - self._pass_end) * 1e3
        self._note_held_off(max(self._wake_late_ms, between_ms), mono)
        self.counters.max_wakeup_late_ms = max(self.counters.max_wakeup_late_ms, round(self._wake_late_ms, 1))
        self._catch_up(mono)
        now_us = self._mcu_us(mono)
        tick = self.mcu.tick(now_us)
        out: list[Message] = []
        if tick.fault_report is not None:
            out.append(tick.fault_report)
        if tick.telemetry:
            t_s = (mono - self._boot_mono) * self.opts.time_scale
            s = self._wired_sample(t_s, mono)
            out.append(self.mcu.telemetry(s.mcu_time_us, s.encoder_counts, s.gyro_raw, s.accel_raw))
            self.counters.telemetry += 1
        if tick.stats:
            out.append(self.mcu.stats(self.decoder.counters))
        self._emit(out)
        self._apply_torque(mono)
        self.pty.pump(mono)
        self._pass_end = time.monotonic()
        self._note_held_off((self._pass_end - mono) * 1e3, self._pass_end)  # preempted within the pass

    def _note_held_off(self, ms: float, mono: float) -> None:
        """The loop was not run for ``ms``: woken late, or preempted within or between passes (a pass takes
        well under a millisecond). Over 20 ms: counted, the first ``LATE_WAKEUPS_KEPT`` kept and logged."""
        self._held_off_ms = max(self._held_off_ms, ms)
        if ms <= 20.0:
            return
        self.counters.wakeups_late_over_20ms += 1
        if self.counters.wakeups_late_over_20ms <= LATE_WAKEUPS_KEPT:  # to lay against other journals
            self.counters.late_wakeups.append([round(self._wall(mono), 3), round(ms, 1)])
            self._log({"event": "late_wakeup", "late_ms": round(ms, 1), "wall_s": self._wall(mono)})
