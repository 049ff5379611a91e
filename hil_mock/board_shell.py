"""The shell both motor boards share: the UART, the plant's clock and trace, the fault switches, the control.

A board is an MCU inside a :class:`BoardShell`: :class:`hil_mock.stm32.MockStm32` (the firmware's session
logic in Python) and :class:`hil_mock.qemu_stm32.QemuStm32` (the real firmware under QEMU). The shell is what
the daemon and the fault-injection work see of either, in one place each:

- the link: a :class:`~hil_mock.pty_throttle.ThrottledPty` (the UART at its baud rate) behind a stable
  ``--link`` path, pulled out and put back (``unplug``, ``plug``, a timed re-plug; a daemon that closes the
  device is an unplug too), with the :class:`FaultSwitches` (drop, corrupt, silent) acting on both directions;
- the plant: the robot's :class:`~hil_mock.plant.Plant`, at rest at its initial pose, stepped at the physics
  rate on the monotonic clock (scaled by ``time_scale``) in batches that end at each true-state trace sample;
- the control socket (:class:`~hil_mock.control_socket.ControlSocket`), the scheduled commands, the signals
  and the summary written at exit;
- the loop's skeleton: :meth:`BoardShell._wait` (one ``selectors`` wait for input or the earliest deadline)
  and :meth:`BoardShell._catch_up` (the plant, the commands due, the UART), which each board's ``run_once``
  wraps around its MCU.

What differs stays in the boards: the MCU, how the wheels get their torque, the control commands of their own
(``fault``, ``clear_fault``) and the status fields of the MCU.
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

from firmware_protocol import TorqueCommand
from hil_mock.control_socket import ControlSocket
from hil_mock.plant import Plant
from hil_mock.pty_throttle import ThrottledPty
from onboard.core.config import FleetConfig, parse_imu_axes

__all__ = [
    "SWITCH_KEYS",
    "WIRING_KEYS",
    "BoardShell",
    "BoardWiring",
    "FaultSwitches",
    "MockOptions",
    "ShellCounters",
    "impair",
    "install_signal_handlers",
    "json_logger",
]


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


SWITCH_KEYS = ("tx_drop", "tx_corrupt", "rx_drop", "rx_corrupt", "silent")
"""The control commands that set a :class:`FaultSwitches` field."""


@dataclass
class BoardWiring:
    """Wiring faults of the virtual board, and whether its wheels are off the ground (for bring-up).

    flip_motor, flip_encoder: the wheels (0 front-left, 1 rear-left, 2 front-right, 3 rear-right) whose
    motor is wired backwards (its torque reversed) or whose encoder counts backwards. imu_axes: what the
    MPU6050's registers read, as a signed permutation of the robot's true axes (``"-y+x+z"``: the x register
    reads the true -y, y the true +x, z the true +z; gyro and accelerometer alike). lifted: the robot stands
    on a block, its wheels spin freely (each on its own: torque against the gearbox's viscous loss,
    ``LIFTED_WHEEL_*``) and the body does not move.
    """

    flip_motor: tuple[int, ...] = ()
    flip_encoder: tuple[int, ...] = ()
    imu_axes: str = "+x+y+z"
    lifted: bool = False

    def update(self, values: dict[str, Any]) -> None:
        """Set some of the fields; nothing changes if any value is invalid."""
        new: dict[str, Any] = {}
        for k, v in values.items():
            if k in ("flip_motor", "flip_encoder"):
                ok = isinstance(v, list) and all(type(i) is int and 0 <= i <= 3 for i in v)
                if not ok:
                    raise ValueError(f"{k}: expected a list of wheel indices 0-3, got {v!r}")
                new[k] = tuple(sorted(set(v)))
            elif k == "imu_axes":
                if not isinstance(v, str) or parse_imu_axes(v) is None:
                    raise ValueError(f'imu_axes: expected a signed permutation like "-y+x+z", got {v!r}')
                new[k] = v
            elif k == "lifted":
                if not isinstance(v, bool):
                    raise ValueError(f"lifted: expected true or false, got {v!r}")
                new[k] = v
            else:
                raise ValueError(f"unknown wiring switch {k!r}")
        for k, v in new.items():
            setattr(self, k, v)

    @property
    def axes(self) -> tuple[tuple[int, int], ...]:
        return parse_imu_axes(self.imu_axes) or ((1, 0), (1, 1), (1, 2))


WIRING_KEYS = ("flip_motor", "flip_encoder", "imu_axes", "lifted")
"""The control commands that set a :class:`BoardWiring` field (the Python mock only)."""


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
# The shell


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
    wiring: BoardWiring = field(default_factory=BoardWiring)  # the Python mock only (not under QEMU)
    schedule: tuple[tuple[float, dict[str, Any]], ...] = ()  # (seconds after start, control command)


class ShellCounters(Protocol):
    """The counters the shell keeps in a board's own counters (each board reports them in ``board``)."""

    bytes_dropped_tx: int
    bytes_corrupted_tx: int
    bytes_dropped_rx: int
    bytes_corrupted_rx: int
    bytes_ignored_silent: int
    resets: int
    physics_steps: int


class BoardShell:
    """The part of a motor board that is not its MCU (see the module docstring).

    A board calls ``super().__init__`` (the plant, the pseudo-terminal, the trace file, the clocks), sets up
    its MCU, then :meth:`_open` (the control socket, the trace's header). It provides :meth:`_on_host` (the
    daemon's bytes, to pass through :meth:`_from_host`), :meth:`_restart` (a reset), :meth:`_is_armed` (for
    the trace), :meth:`control`, :meth:`status` and ``run_once``; :meth:`_hold_torques` and
    :meth:`_before_steps` when its wheels' torques change between physics steps, :meth:`_on_ready` when it
    registers sources of its own.
    """

    counters: ShellCounters

    def __init__(
        self,
        cfg: FleetConfig,
        opts: MockOptions,
        log: Callable[[dict[str, Any]], None] | None,
        fault_seed: str,
    ) -> None:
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
        self.faults: FaultSwitches = opts.faults
        self.last_cmd: TorqueCommand | None = None  # the daemon's last, as the board received it
        self.last_cmd_wall_s: float | None = None
        self._log = log or (lambda rec: None)
        self._rng = random.Random(f"{fault_seed}:{opts.seed}:{opts.robot_id}")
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
        self._registered_pty: int | None = None
        self._ctl: ControlSocket | None = None

    def _open(self, **trace_header: Any) -> None:
        """Listen on the control socket, watch the pty, start the trace (these fields added to its header)."""
        if self.opts.control:
            self._ctl = ControlSocket(self.opts.control)
            self._sel.register(self._ctl.sock, selectors.EVENT_READ, "ctl")  # type: ignore[arg-type]
        self._watch_pty()
        if self._trace_file:
            header = {
                "robot_id": self.robot_id,
                "head_offset_m": self.vehicle.head_offset_m,
                "physics_hz": self.cfg.rates.physics_hz,
                "trace_hz": self.cfg.rates.physics_hz / max(1, self._trace_every),
                "wall0_s": self._wall0,
                "time_scale": self.opts.time_scale,
                "fields": ["wall_s", "x_m", "y_m", "yaw_rad", "v_mps", "omega_radps", "tau_nm", "armed"],
                **trace_header,
            }
            self._trace_file.write(json.dumps(header) + "\n")
            self._trace_sample()

    # -- what a board provides ------------------------------------------------------------------------------
    def control(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Apply one control command (see docs/hil.md) and return the board's status."""
        raise NotImplementedError

    def status(self) -> dict[str, Any]:
        """The board's status: the control socket's reply and the summary written at exit."""
        raise NotImplementedError

    def run_once(self, timeout_s: float = 0.05) -> None:
        """One pass of the loop: :meth:`_wait`, :meth:`_catch_up` and the MCU's own work."""
        raise NotImplementedError

    def _on_host(self, data: bytes, mono: float) -> None:
        """The daemon's bytes have reached the board (before the rx switches: see :meth:`_from_host`)."""
        raise NotImplementedError

    def _restart(self, mono: float) -> None:
        """The MCU starts over (a reset); the plant keeps its state."""
        raise NotImplementedError

    def _is_armed(self) -> bool:
        """Whether the MCU is armed (the trace's last field)."""
        raise NotImplementedError

    def _before_steps(self, mono: float) -> None:
        """Called once before the plant steps up to ``mono``."""

    def _hold_torques(self, steps: int) -> int:
        """Set the wheels' torques for the next physics steps (at most ``steps``); returns how many they hold.
        Default: the torques set since the last change hold for all of them."""
        return steps

    def _on_ready(self, tag: str) -> None:
        """A source the board registered in ``self._sel`` with this tag is ready."""

    def _catch_up_plant(self, mono: float) -> None:
        """The plant at each pass of the loop (:meth:`_catch_up`). Default: brought up to ``mono``; a board
        that brings it up to each instant its MCU needs it may do less."""
        self._advance(mono)

    # -- time -----------------------------------------------------------------------------------------------
    def _sim_s(self, mono: float) -> float:
        return (mono - self._mono0) * self.opts.time_scale

    def _wall(self, mono: float) -> float:
        return self._wall0 + (mono - self._mono0)

    def stop(self) -> None:
        self._stop = True

    def request(self, cmd: dict[str, Any]) -> None:
        """Run a control command on the loop's next pass (safe from a signal handler)."""
        self._schedule.insert(0, (0.0, cmd))

    def reset(self, mono: float | None = None) -> None:
        """Reset the MCU (:meth:`_restart`): the plant is brought up to now first and keeps moving."""
        mono = time.monotonic() if mono is None else mono
        self._advance(mono)
        self.counters.resets += 1
        self._restart(mono)
        self._log({"event": "reset", "wall_s": self._wall(mono)})

    # -- physics --------------------------------------------------------------------------------------------
    def _advance(self, mono: float) -> None:
        """Step the plant up to ``mono`` at the physics rate, in batches that end at each trace sample and
        within which the board's torques hold (:meth:`_hold_torques`)."""
        target = int(self._sim_s(mono) / self._dt)
        if target <= self._steps:
            return
        self._before_steps(mono)
        self.counters.physics_steps += target - self._steps
        every = self._trace_every
        while self._steps < target:
            batch = self._hold_torques(target - self._steps)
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
            f"[{tau.fl_nm:.4f},{tau.rl_nm:.4f},{tau.fr_nm:.4f},{tau.rr_nm:.4f}],{int(self._is_armed())}]\n"
        )

    # -- the link -------------------------------------------------------------------------------------------
    @property
    def _link_up(self) -> bool:
        """Whether the daemon hears the MCU: plugged in and not silent."""
        return not self.faults.silent and self.pty.plugged

    def _to_host(self, data: bytes) -> None:
        """The MCU's bytes to the daemon, through the tx switches (nothing while silent or unplugged)."""
        if not self._link_up:
            return
        data, d, c = impair(data, self.faults.tx_drop, self.faults.tx_corrupt, self._rng)
        self.counters.bytes_dropped_tx += d
        self.counters.bytes_corrupted_tx += c
        self.pty.write(data)

    def _from_host(self, data: bytes) -> bytes | None:
        """The daemon's bytes through the rx switches: what reaches the MCU, None while silent."""
        if self.faults.silent:
            self.counters.bytes_ignored_silent += len(data)
            return None
        data, d, c = impair(data, self.faults.rx_drop, self.faults.rx_corrupt, self._rng)
        self.counters.bytes_dropped_rx += d
        self.counters.bytes_corrupted_rx += c
        return data

    def _watch_pty(self) -> None:
        fd = self.pty.fd
        if fd == self._registered_pty:
            return
        if self._registered_pty is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self._registered_pty)
        self._registered_pty = fd
        if fd is not None:
            self._sel.register(fd, selectors.EVENT_READ, "pty")

    def _unplug(self, mono: float, for_s: Any) -> None:
        """Pull the device out: for ``for_s`` seconds, or until ``plug`` if it is None, 0 or false."""
        self.pty.unplug()
        self._watch_pty()
        self._replug_at = None if not for_s else mono + float(for_s)
        self._log({"event": "unplugged", "for_s": for_s})

    def _plug(self) -> None:
        self._replug_at = None
        dev = self.pty.plug()
        self._watch_pty()
        self._log({"event": "plugged", "device": dev})

    # -- control --------------------------------------------------------------------------------------------
    def _control_shell(self, cmd: dict[str, Any], mono: float, unplug_s: Any) -> None:
        """The commands both boards take alike, in this order: unplug (``unplug_s``), plug, reset, stop."""
        if "unplug" in cmd:
            self._unplug(mono, unplug_s)
        if cmd.get("plug"):
            self._plug()
        if cmd.get("reset"):
            self.reset(mono)
        if cmd.get("stop"):
            self.stop()

    def _link_status(self) -> dict[str, Any]:
        return {
            "device": self.pty.device if self.pty.plugged else None,
            "link": self.opts.link,
            "plugged": self.pty.plugged,
        }

    def _last_command_status(self) -> dict[str, Any] | None:
        last = self.last_cmd
        if last is None:
            return None
        return {
            "seq": last.seq,
            "torque_mnm": list(last.torque_mnm),
            "enable": last.enable,
            "wall_s": self.last_cmd_wall_s,
        }

    # -- the loop -------------------------------------------------------------------------------------------
    def _next_command_mono(self) -> float:
        return self._mono0 + self._schedule[0][0] / self.opts.time_scale

    def _wait(self, now: float, deadlines: list[float]) -> float:
        """Wait for input or the earliest deadline (the board's, the UART's, a re-plug's, the next scheduled
        command's); serve the pty and the control socket, hand the board's own sources to :meth:`_on_ready`.
        Returns the time it meant to wake at."""
        d = self.pty.next_deadline(now)
        if d is not None:
            deadlines.append(d)
        if self._replug_at is not None:
            deadlines.append(self._replug_at)
        if self._schedule:
            deadlines.append(self._next_command_mono())
        wake_at = min(deadlines)
        for key, _ in self._sel.select(max(0.0, wake_at - now)):
            if key.data == "pty":
                self._read_pty()
            elif key.data == "ctl":
                if self._ctl is not None:
                    self._ctl.serve(self.control)
            else:
                self._on_ready(key.data)
        return wake_at

    def _read_pty(self) -> None:
        """Take what the daemon has written to the device by now (a read that does not block)."""
        if self.pty.plugged and not self.pty.read_ready():  # the descriptor failed: unplugged
            self.pty.unplug()
            self._watch_pty()

    def _catch_up(self, mono: float) -> None:
        """Bring the shell up to ``mono``: the plant, the scheduled commands due, a timed re-plug, then the
        UART (the daemon's bytes that have arrived go to :meth:`_on_host`).

        The device is read again here, after the pass took its time ``mono``: a pass woken by its deadline
        (the firmware's watchdog's, say) and then not run for a while must not act at ``mono`` without the
        commands that reached the device meanwhile. A UART receives while its MCU's loop is busy; on one
        host, the stand-in for that MCU waited up to 91 ms for a CPU behind the real-time daemons
        (docs/hil.md)."""
        self._catch_up_plant(mono)
        while self._schedule and mono >= self._next_command_mono():
            _, cmd = self._schedule.pop(0)
            self._log({"event": "command", "command": cmd})
            self.control(cmd)
        if self._replug_at is not None and mono >= self._replug_at:
            self._plug()
        self._read_pty()
        data = self.pty.pump(mono)
        if data:
            self._on_host(data, mono)

    def run(self) -> None:
        """The loop, until :meth:`stop` (a ``stop`` command, a signal); then :meth:`close`."""
        try:
            while not self._stop:
                self.run_once()
        finally:
            self.close()

    def _final_status(self) -> dict[str, Any]:
        """The summary written at exit (the plant brought up to now)."""
        return self.status()

    def close(self) -> None:
        self._advance(time.monotonic())
        summary = self._final_status()
        if self._trace_file is not None:
            self._trace_sample()
            self._trace_file.close()
            self._trace_file = None
        if self.opts.summary:
            tmp = self.opts.summary + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(summary, f, indent=1)
            os.replace(tmp, self.opts.summary)
        self.pty.close()
        if self._ctl is not None:
            self._ctl.close()
            self._ctl = None
        self._sel.close()


# ------------------------------------------------------------------------------------------------------------
# The process around a board


def install_signal_handlers(board: BoardShell) -> None:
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
