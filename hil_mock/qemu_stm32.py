"""The motor board as the real firmware under QEMU: the processor in the loop.

:class:`QemuStm32` runs ``qemu-system-arm -M stm32vldiscovery -kernel ELF`` with the firmware's ``qemu`` board
(firmware_protocol/stm32) and puts the Python mock's plant and sensor models behind its plant bridge:

- **USART1** (the link) goes to a UNIX socket of ours and on to a
  :class:`~hil_mock.pty_throttle.ThrottledPty`: the same pseudo-terminal, at the configured baud rate, as
  :class:`hil_mock.stm32.MockStm32` gives the daemon (QEMU's USARTs have no baud rate). The fault switches
  (drop, corrupt, silent, unplug) act on this path.
- **USART2** (the plant bridge, :mod:`hil_mock.bridge`): the firmware asks for a sample (Sample) and gets the
  encoder counters (16-bit, as wired) and the MPU6050's register image from
  :class:`~hil_mock.sensors.SensorSuite` on the true state at that instant, plus the supply voltage; it sends
  its PWM duties (Drive). The wheels get ``MotorModel.torque_nm(duty, supply, true wheel speed)`` with the
  motor constants the firmware reports at boot (Boot), recomputed at every physics step: the daemon's torque
  reaches the wheels only through the firmware's duty and the motor model. No Drive for 50 ms, drivers
  disabled, or no Boot yet: zero torque.

Routes (docs/firmware.md): once the firmware has booted, the plant's Route moves the Sensors frames
(``sensors.bin``) and the host's bytes (``link.bin``) to files the firmware reads by semihosting, and the
firmware's own bytes to FIFOs (``link_tx.fifo``, ``bridge_tx.fifo``), one semihosting write per frame: QEMU's
USARTs cost a chardev operation per byte. ``--sensors-by``, ``--link-by``, ``--tx-by uart`` keep the USARTs.

``reset`` restarts QEMU (a power cycle of the MCU: clock, session and counters start over; the plant keeps
moving with its wheels unpowered). The summary and status mirror the Python mock's, read from the firmware's
own frames on the link (Telemetry status and faults, McuStats), plus QEMU's CPU time.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import fcntl
import math
import os
import selectors
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import termios
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_protocol import (
    FAULT_NAMES,
    STATUS_ARMED,
    STATUS_ENABLED,
    STATUS_HELLO_OK,
    Decoder,
    McuStats,
    Telemetry,
    TorqueCommand,
)
from hil_mock import bridge as br
from hil_mock.board_shell import SWITCH_KEYS, BoardShell, MockOptions
from hil_mock.sensors import SensorSuite
from onboard.core.config import FleetConfig
from onboard.core.model import WheelTorques

__all__ = ["DRIVE_TIMEOUT_S", "QemuCounters", "QemuError", "QemuStm32", "qemu_missing"]

QEMU = "qemu-system-arm"
DRIVE_TIMEOUT_S = 0.05
"""No Drive frame for this long (QEMU stopped, the firmware hung): the wheels get no torque."""
TORQUE_HOLD_STEPS = 4
"""The wheel torque (back-EMF included) is recomputed every this many physics steps (4 ms at 1 kHz; the
back-EMF's mechanical time constant is ~0.2 s)."""
LAZY_PLANT_S = 0.01
"""The lean shell (SHELL_ENV) steps the plant up to the instants a Sample or a Drive needs it, and at a pass
of the loop only when it lags by this much (for the trace and the status while the firmware asks nothing)."""
SUPPLY_MV = 12000
UNDERVOLTAGE_MV = 9000
_ENCODER_GLITCH = 20000  # counts added per sample while the "encoder" fault is on: an implausible edge rate
_MPU_CONFIG = {
    0x19: "SMPLRT_DIV",
    0x1A: "CONFIG",
    0x1B: "GYRO_CONFIG",
    0x1C: "ACCEL_CONFIG",
    0x6B: "PWR_MGMT_1",
}
_GYRO_FS = {250: 0, 500: 1, 1000: 2, 2000: 3}
_ACCEL_FS = {2: 0, 4: 1, 8: 2, 16: 3}
_QEMU_FAULTS = ("imu", "undervoltage", "encoder")
_CONTROL_KEYS = (*SWITCH_KEYS, "unplug", "plug", "reset")
_CONTROL_KEYS_ALL = (*_CONTROL_KEYS, "fault", "clear_fault", "status", "stop")


SHELL_ENV = "HIL_QEMU_SHELL"
"""``HIL_QEMU_SHELL=legacy`` in the environment: the board shell's loop as before its cuts (an empty socket
read before every FIFO read, the firmware's frames CRC-checked as they are observed, a second UART pump per
pass), for bench/bench_pil.py's before/after in one run."""


class _FirmwareObserver(Decoder):
    """The firmware's own frames as the board observes them (status, faults, McuStats): they come from QEMU's
    FIFO or socket, which lose and corrupt nothing (the tx fault switches act after), so their frame check is
    not computed (a CRC-32C in Python per Telemetry frame). Framing, lengths and types are still checked."""

    @staticmethod
    def _check_ok(raw: bytes, n_check: int) -> bool:
        return True


class QemuError(RuntimeError):
    """QEMU could not be started or did not connect (one line)."""


def qemu_missing(binary: str = QEMU) -> str | None:
    """A one-line reason when QEMU is not installed, else None."""
    if shutil.which(binary) is None:
        return f"{binary} not found: apt-get install --no-install-recommends qemu-system-arm"
    return None


QEMU_NICE = -10
"""The emulated MCU stands for hardware of its own: QEMU and the plant bridge run at this nice value where the
host permits it, so that the machine's other work does not stall the firmware. In a fleet whose daemons run
real-time, the runner starts the mock at SCHED_FIFO 48 instead and QEMU inherits it (hil_mock/fleet/
processes.py, ``EMULATOR_RT_PRIORITY``: at nice -10, one busy process beside the two-board fleet tripped the
firmware's watchdog). Four boards that way would not fit two cores: four QEMUs at FIFO, ~20 % of a core
each, starved the router and the daemons' Zenoh threads (measured: neighbours stale for 0.5 s right after the
start, 160-200 overruns per daemon in 70 s)."""


def _raise_priority() -> None:
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, QEMU_NICE)


def _qemu_child() -> None:
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG: QEMU ends with us
    _raise_priority()


def _proc_cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _unsent(sock: socket.socket) -> int:
    """Bytes written to the socket that its peer (QEMU) has not read yet (SIOCOUTQ)."""
    try:
        raw = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
    except OSError:
        return 0
    return int(struct.unpack("i", raw)[0])


LOOP_GAPS_KEPT = 32
"""How many of the mock's late loop passes (:class:`QemuCounters` ``loop_gaps``) its status keeps."""


@dataclasses.dataclass
class QemuCounters:
    starts: int = 0
    resets: int = 0
    frames_tx: int = 0  # firmware frames seen on the link
    telemetry: int = 0
    commands: int = 0
    samples: int = 0  # Sensors frames answered
    drives: int = 0
    bridge_errors: int = 0
    drive_timeouts: int = 0
    passes: int = 0  # the loop's wake-ups
    loop_gaps_over_50ms: int = 0  # this process was not run for that long (a loaded host)
    max_loop_gap_ms: float = 0.0
    # the first LOOP_GAPS_KEPT of those gaps: [wall clock at the gap's end (s), its length (ms)], to set
    # against the daemons' journals and the run's start (a gap before the start costs nothing)
    loop_gaps: list[list[float]] = dataclasses.field(default_factory=list)
    physics_steps: int = 0
    bytes_dropped_tx: int = 0
    bytes_corrupted_tx: int = 0
    bytes_dropped_rx: int = 0
    bytes_corrupted_rx: int = 0
    bytes_ignored_silent: int = 0
    first_torque_wall_s: float | None = None


class QemuStm32(BoardShell):
    """One emulated motor board (see the module docstring): ``run()`` blocks until stopped.

    QEMU and the plant bridge are this class; the pseudo-terminal, the fault switches, the plant's stepping
    and the control socket are the shell's (:class:`~hil_mock.board_shell.BoardShell`), as for the Python
    mock."""

    counters: QemuCounters

    def __init__(
        self,
        cfg: FleetConfig,
        opts: MockOptions,
        firmware: Path,
        qemu: str = QEMU,
        log: Callable[[dict[str, Any]], None] | None = None,
        sensors_by_file: bool = True,
        link_by_file: bool = True,
        tx_by_fifo: bool = True,
        lean: bool | None = None,
    ) -> None:
        if not opts.time_scale == 1.0:
            raise ValueError("the firmware runs on QEMU's clock: --time-scale must be 1")
        if not firmware.is_file():
            raise FileNotFoundError(f"firmware {firmware}: no such file")
        missing = qemu_missing(qemu)
        if missing is not None:
            raise QemuError(missing)
        super().__init__(cfg, opts, log, fault_seed="qemu-faults")
        # the shell's cuts (SHELL_ENV); None: on unless the environment asks for the legacy loop
        self.lean = os.environ.get(SHELL_ENV) != "legacy" if lean is None else lean
        self._fifo_only: set[str] = set()  # sides whose socket was drained once the FIFO route was confirmed
        self._fifo_news: set[str] = set()  # the sides whose FIFO had bytes in this pass of the loop
        self.firmware, self.qemu_bin = firmware.resolve(), qemu  # QEMU runs in its own directory
        self.sensors_by_file = sensors_by_file
        self.link_by_file = link_by_file
        self._link_fd: int | None = None  # link.bin, the host's bytes for the firmware (the file route)
        self.tx_by_fifo = tx_by_fifo
        self._fifos: dict[
            str, int
        ] = {}  # "link" / "bridge": the read end of the firmware's FIFO for that side
        self.hw_faults: set[str] = set()
        self.counters = QemuCounters()
        self._tmp = Path(tempfile.mkdtemp(prefix="hil-qemu-"))
        self._sensors_fd = os.open(self._tmp / "sensors.bin", os.O_RDWR | os.O_CREAT, 0o600)
        self._proc: subprocess.Popen[bytes] | None = None
        self._link: socket.socket | None = None
        self._bridge: socket.socket | None = None
        self._link_out = bytearray()  # host bytes QEMU has not taken yet
        self._bridge_out = bytearray()
        self._qemu_cpu_done_s = 0.0
        self._qemu_started_mono = 0.0
        self._qemu_wall_s = 0.0
        self.telemetry: Telemetry | None = None
        self.stats: McuStats | None = None
        self.mpu_config: dict[str, int] = {}
        self.mpu_config_errors: list[str] = []
        self._seen_status = 0
        self._seen_faults = 0
        self._open(time_scale=1.0, mcu="qemu", firmware=str(firmware))
        _raise_priority()
        self._start_qemu(self._mono0)
        self._last_pass = time.monotonic()

    # -- QEMU ---------------------------------------------------------------------------------------------
    def _start_qemu(self, mono: float) -> None:
        """Power-on (or a reset): a fresh QEMU; the plant keeps its state, its wheels unpowered."""
        listeners = []
        paths = []
        for name in ("link", "bridge"):
            path = self._tmp / f"{name}{self.counters.starts}.sock"
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(str(path))
            s.listen(1)
            s.settimeout(10.0)
            listeners.append(s)
            paths.append(path)
        argv = [
            self.qemu_bin,
            "-M",
            "stm32vldiscovery",
            "-kernel",
            str(self.firmware),
            "-nographic",
            "-monitor",
            "none",
            "-serial",
            f"unix:{paths[0]}",
            "-serial",
            f"unix:{paths[1]}",
            "-semihosting-config",
            "enable=on,target=native",
        ]
        if self.tx_by_fifo:
            for side in ("link", "bridge"):
                fifo = self._tmp / f"{side}_tx.fifo"
                with contextlib.suppress(FileNotFoundError):
                    fifo.unlink()
                os.mkfifo(fifo, 0o600)
                # read and write: never an end of file while QEMU has not opened it or has closed it
                self._fifos[side] = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)
                self._sel.register(self._fifos[side], selectors.EVENT_READ, f"{side}_fifo")
        log_path = self._tmp / "qemu.log"
        with open(log_path, "ab") as qlog:
            self._proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=qlog,
                stderr=qlog,
                cwd=self._tmp,
                preexec_fn=_qemu_child,
            )
        try:
            conns = [s.accept()[0] for s in listeners]
        except OSError as e:
            self._kill_qemu()
            tail = log_path.read_text(errors="replace").strip().splitlines()[-1:] if log_path.exists() else []
            raise QemuError(f"QEMU did not connect its serial ports ({e}): {' '.join(tail)}") from None
        finally:
            for s in listeners:
                s.close()
            for p in paths:
                with contextlib.suppress(OSError):
                    p.unlink()
        self._link, self._bridge = conns
        for c in conns:
            c.setblocking(False)
        self._sel.register(self._link, selectors.EVENT_READ, "link")
        self._sel.register(self._bridge, selectors.EVENT_READ, "bridge")
        self._qemu_started_mono = mono
        self.counters.starts += 1
        self._boot_mono = mono
        self._link_out.clear()
        self._bridge_out.clear()
        self._link_route = False  # the firmware said it reads link.bin (its Route answer)
        self._tx_route = False  # the firmware said it writes into the FIFOs
        self._link_via_file = False  # the host's bytes go to link.bin from now on (never back: their order)
        if self._link_fd is not None:
            os.close(self._link_fd)
        self._link_fd = os.open(
            self._tmp / "link.bin", os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o600
        )
        self._bridge_dec = br.BridgeDecoder()
        self._bridge_seq = 0
        self._host_dec = Decoder()  # what the daemon sends (observed)
        self._mcu_dec = _FirmwareObserver() if self.lean else Decoder()  # what the firmware sends (observed)
        self._fifo_only.clear()
        seed = self.opts.seed * 1000 + self.robot_id + 7919 * self.counters.resets
        self.sensors = SensorSuite(self.cfg.sensors, self.vehicle, seed=seed)
        self.boot: br.Boot | None = None
        self.motor: br.MotorModel | None = None
        self.drive = br.Drive((0, 0, 0, 0), False)
        self._drive_mono = -math.inf
        self._encoder_glitch = 0
        self._applied: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.plant.set_torques(WheelTorques.zero())

    def _kill_qemu(self) -> None:
        for c in (self._link, self._bridge):
            if c is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._sel.unregister(c)
                c.close()
        self._link = self._bridge = None
        for fd in self._fifos.values():
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(fd)
            os.close(fd)
        self._fifos.clear()
        p = self._proc
        if p is None:
            return
        cpu = _proc_cpu_s(p.pid)
        if cpu is not None:
            self._qemu_cpu_done_s += cpu
            self._qemu_wall_s += time.monotonic() - self._qemu_started_mono
        p.terminate()
        try:
            p.wait(2.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(2.0)
        self._proc = None

    @property
    def qemu_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def qemu_cpu_percent(self) -> float | None:
        """QEMU's user + system time over its wall time, over every start (100 = one core)."""
        cpu, wall = self._qemu_cpu_done_s, self._qemu_wall_s
        if self._proc is not None:
            now_cpu = _proc_cpu_s(self._proc.pid)
            if now_cpu is not None:
                cpu += now_cpu
                wall += time.monotonic() - self._qemu_started_mono
        return 100.0 * cpu / wall if wall > 0 else None

    def _restart(self, mono: float) -> None:
        """Power-cycle the MCU: QEMU is restarted with the same firmware."""
        self._kill_qemu()
        self._start_qemu(time.monotonic())
        self._last_pass = time.monotonic()  # QEMU's start is not a late pass

    def _is_armed(self) -> bool:
        return bool(self._seen_status & STATUS_ARMED)

    # -- physics: duty -> torque through the motor model, per physics step ---------------------------------
    def _torques(self, mono: float) -> tuple[float, float, float, float]:
        d, m, b = self.drive, self.motor, self.boot
        if m is None or b is None or not d.enabled or mono - self._drive_mono > DRIVE_TIMEOUT_S:
            return (0.0, 0.0, 0.0, 0.0)
        p = self.plant
        v, w = p.v_mps, p.omega_radps
        r, ll = self.plant.params.wheel_radius_m, self.plant.params.half_track_m
        wl, wr = (v - ll * w) / r, (v + ll * w) / r
        supply_v = self._supply_mv() / 1000.0
        speeds = (wl, wl, wr, wr)
        return (
            m.torque_nm(b.motor_sign(0) * d.duty[0] / br.DUTY_FULL, supply_v, speeds[0]),
            m.torque_nm(b.motor_sign(1) * d.duty[1] / br.DUTY_FULL, supply_v, speeds[1]),
            m.torque_nm(b.motor_sign(2) * d.duty[2] / br.DUTY_FULL, supply_v, speeds[2]),
            m.torque_nm(b.motor_sign(3) * d.duty[3] / br.DUTY_FULL, supply_v, speeds[3]),
        )

    def _before_steps(self, mono: float) -> None:
        if self.drive.enabled and mono - self._drive_mono > DRIVE_TIMEOUT_S:
            self.counters.drive_timeouts += 1
            self.drive = br.Drive((0, 0, 0, 0), False)

    def _hold_torques(self, steps: int) -> int:
        """The motor model's torques at the next step, held for at most TORQUE_HOLD_STEPS."""
        step_mono = self._mono0 + self._steps * self._dt
        t = self._torques(step_mono)
        if t != self._applied:
            self._applied = t
            self.plant.set_torques(WheelTorques(*t))
            if self.counters.first_torque_wall_s is None and any(t):
                self.counters.first_torque_wall_s = self._wall(step_mono)
        return min(steps, TORQUE_HOLD_STEPS)

    def _catch_up_plant(self, mono: float) -> None:
        if not self.lean or mono - (self._mono0 + self._steps * self._dt) >= LAZY_PLANT_S:
            self._advance(mono)

    def _supply_mv(self) -> int:
        return UNDERVOLTAGE_MV if "undervoltage" in self.hw_faults else SUPPLY_MV

    # -- the plant bridge -----------------------------------------------------------------------------------
    def _bridge_send(self, msg: br.BridgeMessage) -> None:
        self._bridge_out += br.encode(msg, self._bridge_seq)
        self._bridge_seq = (self._bridge_seq + 1) & 0xFFFF
        self._flush(self._bridge, self._bridge_out)

    def _on_bridge(self, data: bytes, mono: float) -> None:
        before = self._bridge_dec.errors
        for seq, msg in self._bridge_dec.feed_with_seq(data):
            if isinstance(msg, br.Sample):
                if self.lean:
                    self._answer_sample_lean(mono, seq)
                else:
                    self._answer_sample(mono, seq)
            elif isinstance(msg, br.Drive):
                self._advance(mono)
                self.drive = msg
                self._drive_mono = mono
                self.counters.drives += 1
            elif isinstance(msg, br.Boot):
                if self.boot != msg:
                    self._check_boot(msg)
                self.boot, self.motor = msg, msg.motor()
                if self.sensors_by_file or self.link_by_file or self.tx_by_fifo:
                    route = br.Route(self.sensors_by_file, self.link_by_file, self.tx_by_fifo)
                    self._bridge_send(route)
            elif isinstance(msg, br.Route):  # the firmware's answer: the routes it has taken
                self._link_route = msg.link_by_file
                self._tx_route = msg.tx_by_fifo
            elif isinstance(msg, br.I2cWrite):
                self._on_i2c(msg)
        self.counters.bridge_errors += self._bridge_dec.errors - before

    def _answer_sample(self, mono: float, seq: int) -> None:
        self._advance(mono)
        s = self.sensors.sample(mono - self._boot_mono, self.plant.state)
        b = self.boot
        if "encoder" in self.hw_faults:
            self._encoder_glitch += _ENCODER_GLITCH
        raw = tuple(
            ((b.encoder_sign(k) if b else 1) * (c + self._encoder_glitch)) & 0xFFFF
            for k, c in enumerate(s.encoder_counts)
        )
        msg = br.Sensors(
            (raw[0], raw[1], raw[2], raw[3]),
            br.mpu_registers(s.gyro_raw, s.accel_raw),
            self._supply_mv(),
            imu_ok="imu" not in self.hw_faults,
        )
        if self.sensors_by_file:  # the firmware reads it at its next wake-up (it asked for the route)
            os.pwrite(self._sensors_fd, br.encode(msg, seq), 0)
            self._doorbell()
        else:
            self._bridge_out += br.encode(msg, seq)
            self._flush(self._bridge, self._bridge_out)
        self.counters.samples += 1

    def _answer_sample_lean(self, mono: float, seq: int) -> None:
        """:meth:`_answer_sample` in fewer steps (the lean shell): the same Sensors frame."""
        self._advance(mono)
        s = self.sensors.sample(mono - self._boot_mono, self.plant.state)
        faults = self.hw_faults
        if faults and "encoder" in faults:
            self._encoder_glitch += _ENCODER_GLITCH
        g = self._encoder_glitch
        c0, c1, c2, c3 = s.encoder_counts
        b = self.boot
        if b is not None and b.encoder_neg:
            n = b.encoder_neg
            c0, c1, c2, c3 = (
                -(c0 + g) if n & 1 else c0 + g,
                -(c1 + g) if n & 2 else c1 + g,
                -(c2 + g) if n & 4 else c2 + g,
                -(c3 + g) if n & 8 else c3 + g,
            )
        else:
            c0, c1, c2, c3 = c0 + g, c1 + g, c2 + g, c3 + g
        frame = br.encode_sensors(
            (c0, c1, c2, c3),
            br.mpu_registers(s.gyro_raw, s.accel_raw),
            UNDERVOLTAGE_MV if faults and "undervoltage" in faults else SUPPLY_MV,
            not (faults and "imu" in faults),
            seq,
        )
        if self.sensors_by_file:
            os.pwrite(self._sensors_fd, frame, 0)
            self._doorbell()
        else:
            self._bridge_out += frame
            self._flush(self._bridge, self._bridge_out)
        self.counters.samples += 1

    def _check_boot(self, b: br.Boot) -> None:
        self._log({"event": "firmware_boot", "firmware_id": f"{b.firmware_id:08x}", **dataclasses.asdict(b)})
        cpr = self.cfg.sensors.encoder_counts_per_rev
        if b.counts_per_rev != cpr:
            self._log(
                {
                    "event": "config_mismatch",
                    "what": f"firmware encoder counts per rev {b.counts_per_rev}, fleet file {cpr}",
                }
            )

    def _on_i2c(self, w: br.I2cWrite) -> None:
        name = _MPU_CONFIG.get(w.register, f"0x{w.register:02x}")
        self.mpu_config[name] = w.value
        s = self.cfg.sensors
        want = {
            "CONFIG": s.dlpf,
            "GYRO_CONFIG": _GYRO_FS.get(int(s.gyro_full_scale_dps), -1) << 3,
            "ACCEL_CONFIG": _ACCEL_FS.get(int(s.accel_full_scale_g), -1) << 3,
        }
        if name in want and want[name] != w.value:
            what = (
                f"firmware writes MPU6050 {name} = 0x{w.value:02x}, "
                f"the fleet file's sensors need 0x{want[name]:02x}"
            )
            self.mpu_config_errors.append(what)
            self._log({"event": "config_mismatch", "what": what})

    # -- the link -------------------------------------------------------------------------------------------
    def _flush(self, sock: socket.socket | None, buf: bytearray) -> None:
        if sock is None or not buf:
            return
        try:
            n = sock.send(buf)
        except BlockingIOError:
            return
        except OSError:
            buf.clear()
            return
        del buf[:n]

    def _on_link(self, data: bytes, mono: float) -> None:
        """Firmware -> host."""
        msgs = self._mcu_dec.feed(data)
        self.counters.frames_tx += len(msgs)
        for m in msgs:
            if isinstance(m, Telemetry):
                self.telemetry = m
                self.counters.telemetry += 1
                self._note_status(m.status, m.faults, mono)
            elif isinstance(m, McuStats):
                self.stats = m
        self._to_host(data)

    def _note_status(self, status: int, faults: int, mono: float) -> None:
        if (status ^ self._seen_status) & STATUS_ARMED:
            self._log({"event": "armed" if status & STATUS_ARMED else "disarmed", "wall_s": self._wall(mono)})
        raised = faults & ~self._seen_faults
        if raised:
            names = [n for b, n in FAULT_NAMES.items() if raised & b]
            self._log({"event": "fault", "faults": names, "wall_s": self._wall(mono)})
        self._seen_status, self._seen_faults = status, faults

    def _on_host(self, data: bytes, mono: float) -> None:
        """Host -> firmware."""
        received = self._from_host(data)
        if received is None:
            return
        for m in self._host_dec.feed(received):
            if isinstance(m, TorqueCommand):
                self.counters.commands += 1
                self.last_cmd, self.last_cmd_wall_s = m, self._wall(mono)
        self._link_out += received
        self._flush_link()

    def _flush_link(self) -> None:
        """The host's bytes to the firmware: on USART1 until the firmware reads link.bin and every byte sent
        on USART1 has been taken by QEMU (so none overtakes another), then appended to link.bin."""
        if not self._link_via_file and self._link_route and self._link is not None:
            self._link_via_file = _unsent(self._link) == 0
        if not self._link_via_file:
            self._flush(self._link, self._link_out)
        elif self._link_out and self._link_fd is not None:
            os.write(self._link_fd, self._link_out)
            self._link_out.clear()
            self._doorbell()

    def _doorbell(self) -> None:
        """A file the firmware reads has news: one 0x00 on USART2 (an empty frame to the bridge's decoder)
        wakes the firmware, which sleeps between its own events once tickless."""
        self._bridge_out += b"\x00"
        self._flush(self._bridge, self._bridge_out)

    # -- control --------------------------------------------------------------------------------------------
    def control(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Fault switches (as hil_mock.stm32) plus ``fault``/``clear_fault`` of ``imu``, ``undervoltage`` and
        ``encoder`` (the sensors misbehave; the firmware detects it) and ``reset`` (QEMU restarted)."""
        unknown = [k for k in cmd if k not in _CONTROL_KEYS_ALL]
        if unknown:
            raise ValueError(f"unknown command key(s) {unknown}; known: {', '.join(_CONTROL_KEYS_ALL)}")
        self.faults.update({k: v for k, v in cmd.items() if k in SWITCH_KEYS})
        for key in ("fault", "clear_fault"):
            if key in cmd and cmd[key] not in _QEMU_FAULTS:
                raise ValueError(f"{key}: expected one of {', '.join(_QEMU_FAULTS)}, got {cmd[key]!r}")
        mono = time.monotonic()
        if "fault" in cmd:
            self.hw_faults.add(cmd["fault"])
        if "clear_fault" in cmd:
            self.hw_faults.discard(cmd["clear_fault"])
            if cmd["clear_fault"] == "encoder":
                self._encoder_glitch = 0
        self._control_shell(cmd, mono, cmd.get("unplug"))
        return self.status()

    def status(self) -> dict[str, Any]:
        self._advance(time.monotonic())  # the lean shell's plant may lag (LAZY_PLANT_S): torques as of now
        t, st = self.telemetry, self.stats
        status = t.status if t else 0
        return {
            "robot_id": self.robot_id,
            "mcu": "qemu",
            "firmware": str(self.firmware),
            "firmware_id": None if self.boot is None else f"{self.boot.firmware_id:08x}",
            **self._link_status(),
            "armed": bool(status & STATUS_ARMED),
            "enabled": bool(status & STATUS_ENABLED),
            "hello_ok": bool(status & STATUS_HELLO_OK),
            "faults": [n for b, n in FAULT_NAMES.items() if (t.faults if t else 0) & b],
            "hw_faults": sorted(self.hw_faults),
            "duty": list(self.drive.duty),
            "drivers_enabled": self.drive.enabled,
            "wheel_torque_nm": list(self._applied),
            "last_command": self._last_command_status(),
            "watchdog_trips": None if st is None else st.watchdog_trips,
            "mcu_stats": None if st is None else dataclasses.asdict(st),
            "decoder": self._mcu_dec.counters.as_dict(),
            "mpu_config": self.mpu_config,
            "mpu_config_errors": self.mpu_config_errors,
            "switches": dataclasses.asdict(self.faults),
            "sim_s": self._steps * self._dt,
            # the routes in use: the host's bytes to the firmware, the firmware's bytes out
            "link_by": "file" if self._link_via_file else "uart",
            "tx_by": "fifo" if self._tx_route else "uart",
            "qemu_pid": self.qemu_pid,
            "qemu_cpu_percent": self.qemu_cpu_percent(),
            "board": dataclasses.asdict(self.counters),
            "pty": dataclasses.asdict(self.pty.counters),
        }

    # -- the loop -------------------------------------------------------------------------------------------
    def run_once(self, timeout_s: float = 0.02) -> None:
        now = time.monotonic()
        gap_ms = (now - self._last_pass) * 1e3
        self._last_pass = now
        self.counters.passes += 1
        if gap_ms > timeout_s * 1e3 + 50.0:  # the wait itself is at most timeout_s
            self.counters.loop_gaps_over_50ms += 1
            if len(self.counters.loop_gaps) < LOOP_GAPS_KEPT:
                self.counters.loop_gaps.append([round(time.time(), 3), round(gap_ms, 1)])
        self.counters.max_loop_gap_ms = max(self.counters.max_loop_gap_ms, round(gap_ms, 1))
        self._fifo_news.clear()
        self._wait(now, [now + timeout_s])
        if self._fifo_news and self.lean:
            self._sweep_fifos()
        mono = time.monotonic()
        self._catch_up(mono)
        self._flush_link()
        self._flush(self._bridge, self._bridge_out)
        if not self.lean:
            self.pty.pump(mono)  # _catch_up pumped at this same instant already

    def _on_ready(self, tag: str) -> None:
        """QEMU's side of USART1 (the link) or USART2 (the plant bridge) has bytes, or has closed (QEMU ended:
        it is started again); or the firmware's FIFO for that side has bytes (tags ``*_fifo``): what the USART
        had sent before is taken first, so that no byte overtakes another."""
        side = tag.removesuffix("_fifo")
        fifo = tag.endswith("_fifo")
        if not (fifo and side in self._fifo_only) and not self._recv_socket(side):
            return
        fd = self._fifos.get(side) if fifo else None
        if fd is None:
            return
        if self.lean and self._tx_route:
            # The firmware writes into the FIFOs only now; what its USART sent before was in the socket when
            # it wrote to the FIFO (QEMU's USART writes in the vCPU's thread, in program order) and has just
            # been read: no socket read before this side's FIFO reads from now on (the socket stays watched,
            # for QEMU's end).
            self._fifo_only.add(side)
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return
        if data:
            self._fifo_news.add(side)
            self._on_side(side, data, time.monotonic())

    def _sweep_fifos(self) -> None:
        """After a FIFO's news, what the other FIFO has too, in the same pass: the firmware writes its
        Telemetry (link) and its Drive (bridge) at the same wake-up, microseconds apart, and the second would
        otherwise wake this process again. Only the sides read from their FIFO alone (``_fifo_only``: the
        order of their bytes is the FIFO's)."""
        for side in tuple(self._fifo_only - self._fifo_news):  # the one read: epoll tells if it has more
            fd = self._fifos.get(side)
            if fd is None:
                continue
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                continue
            if data:
                self._on_side(side, data, time.monotonic())

    def _recv_socket(self, side: str) -> bool:
        """What QEMU's USART of this side has sent; False if QEMU ended (it is started again)."""
        sock = self._link if side == "link" else self._bridge
        while sock is not None:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                return True
            except OSError:
                data = b""
            if not data:
                self._log({"event": "qemu_exited", "code": None if self._proc is None else self._proc.poll()})
                self._kill_qemu()
                self._start_qemu(time.monotonic())
                return False
            self._on_side(side, data, time.monotonic())
        return True

    def _on_side(self, side: str, data: bytes, mono: float) -> None:
        if side == "link":
            self._on_link(data, mono)
        else:
            self._on_bridge(data, mono)

    def _final_status(self) -> dict[str, Any]:
        summary = self.status()
        self._kill_qemu()
        summary["qemu_cpu_percent"] = self.qemu_cpu_percent()
        summary["qemu_pid"] = None
        return summary

    def close(self) -> None:
        super().close()
        os.close(self._sensors_fd)
        if self._link_fd is not None:
            os.close(self._link_fd)
        shutil.rmtree(self._tmp, ignore_errors=True)
