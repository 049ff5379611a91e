"""The MCU's session logic in Python (SPEC.md §7), a line-for-line mirror of ``c/fp_mcu.c``.

The mock STM32 can run exactly the firmware's behaviour with it; the test suite checks that both produce the
same frames for the same input script. Sans-I/O: the caller passes the MCU clock (µs, uint32, wrapping).

    mcu = McuStateMachine(firmware_id=0xC0FFEE, now_us=0)
    for msg in decoder.feed(data):
        for reply in mcu.on_message(msg, now_us):
            write(encoder.encode(reply))
    ev = mcu.tick(now_us)
    if ev.fault_report: write(encoder.encode(ev.fault_report))
    if ev.telemetry: write(encoder.encode(mcu.telemetry(now_us, encoder_counts, gyro_raw, accel_raw)))
    if ev.stats: write(encoder.encode(mcu.stats(decoder.counters)))
    apply mcu.torque_mnm (zero unless armed and enabled)
"""

from __future__ import annotations

from typing import NamedTuple

from firmware_protocol.codec import DecoderCounters
from firmware_protocol.messages import (
    ACK_OK,
    ACK_OUT_OF_RANGE,
    ACK_REFUSED_ARMED,
    ACK_REFUSED_FAULT,
    ACK_REFUSED_NO_HELLO,
    ACK_REFUSED_VERSION,
    FAULT_RX_OVERRUN,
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
    Disarm,
    FaultReport,
    Hello,
    McuStats,
    Message,
    Ping,
    Pong,
    Telemetry,
    TorqueCommand,
)

FAULTS_DISARMING = 0x7F & ~FAULT_RX_OVERRUN
"""Every fault bit but RX_OVERRUN disarms."""

_M32 = 0xFFFF_FFFF


def _reached(now: int, when: int) -> bool:
    return ((now - when) & _M32) < 0x8000_0000


class McuTick(NamedTuple):
    telemetry: bool
    stats: bool
    fault_report: FaultReport | None


class McuStateMachine:
    """Arming, version check, command watchdog, torque limit, telemetry/stats scheduling (SPEC.md §7)."""

    def __init__(self, firmware_id: int = 0, now_us: int = 0) -> None:
        self.firmware_id = firmware_id
        self.armed = False
        self.hello_ok = False
        self.version_bad = False
        self.enabled = False
        self.limited = False
        self.faults = 0
        self.active_faults = 0
        """Set by the firmware (or the mock's fault switches): conditions still present; Arm is refused."""
        self.watchdog_ms = WATCHDOG_MS_DEFAULT
        self.torque_limit_mnm = TORQUE_LIMIT_MNM_DEFAULT
        self.telemetry_hz = TELEMETRY_HZ_DEFAULT
        self.have_cmd = False
        self.last_cmd_us = 0
        self.last_cmd_seq = 0
        self.torque_mnm: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.next_telemetry_us = now_us & _M32
        self.next_stats_us = (now_us + STATS_PERIOD_MS * 1000) & _M32
        self.watchdog_trips = 0
        self.tx_overflows = 0

    # -- helpers mirroring fp_mcu.c
    def _zero_output(self) -> None:
        self.torque_mnm = (0, 0, 0, 0)
        self.enabled = False
        self.limited = False

    def _disarm(self) -> None:
        self.armed = False
        self._zero_output()

    def _since_cmd(self, now_us: int) -> int:
        return (now_us - self.last_cmd_us) & _M32

    def timed_out(self, now_us: int) -> bool:
        return not self.have_cmd or self._since_cmd(now_us) > self.watchdog_ms * 1000

    def raise_fault(self, fault: int, detail: int, now_us: int) -> FaultReport | None:
        """Latch ``fault`` (disarms unless RX_OVERRUN); the FaultReport to send if it was not latched yet."""
        newly = (self.faults & fault) != fault
        self.faults |= fault
        if fault & FAULTS_DISARMING:
            self._disarm()
        if not newly:
            return None
        return FaultReport(fault=fault, faults=self.faults, mcu_time_us=now_us & _M32, detail=detail & _M32)

    def on_message(self, msg: Message, now_us: int) -> list[Message]:
        """Handle one decoded message; the replies to send (seq 0: stamp them with an Encoder)."""
        now_us &= _M32
        if isinstance(msg, Hello):
            replies: list[Message] = [Hello(PROTOCOL_VERSION, self.firmware_id, SCHEMA_HASH)]
            if msg.protocol_version == PROTOCOL_VERSION and msg.schema_hash == SCHEMA_HASH:
                self.hello_ok, self.version_bad = True, False
                return replies
            self.hello_ok, self.version_bad = False, True
            report = self.raise_fault(FAULT_VERSION, msg.schema_hash, now_us)
            return replies + ([report] if report else [])
        if isinstance(msg, Arm):
            if not self.hello_ok:
                status = ACK_REFUSED_VERSION if self.version_bad else ACK_REFUSED_NO_HELLO
            elif self.active_faults & FAULTS_DISARMING:
                status = ACK_REFUSED_FAULT
            else:
                status = ACK_OK
                self.armed = True
                self.faults = self.active_faults
                self.have_cmd = True
                self.last_cmd_us = now_us
                self._zero_output()
            return [Ack(msg.TYPE, msg.seq, status)]
        if isinstance(msg, Disarm):
            self._disarm()
            return [Ack(msg.TYPE, msg.seq, ACK_OK)]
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
                self.next_telemetry_us = now_us
            return [Ack(msg.TYPE, msg.seq, status)]
        if isinstance(msg, Ping):
            return [Pong(msg.host_time_us, now_us, now_us)]
        if isinstance(msg, TorqueCommand):
            self.last_cmd_seq = msg.seq
            self.have_cmd = True
            self.last_cmd_us = now_us
            self._zero_output()
            if self.armed and msg.enable:
                lim = self.torque_limit_mnm
                clipped = tuple(max(-lim, min(lim, t)) for t in msg.torque_mnm)
                self.enabled = True
                self.limited = clipped != msg.torque_mnm
                self.torque_mnm = clipped  # type: ignore[assignment]
            return []
        return []

    def _due(self, attr: str, period: int, now_us: int) -> bool:
        nxt = getattr(self, attr)
        if not _reached(now_us, nxt):
            return False
        nxt = (nxt + period) & _M32
        if _reached(now_us, nxt):
            nxt = (now_us + period) & _M32
        setattr(self, attr, nxt)
        return True

    def tick(self, now_us: int) -> McuTick:
        """Call periodically (≥ 1 kHz on the MCU): the watchdog, and what is due to be sent."""
        now_us &= _M32
        report = None
        if self.armed and self.timed_out(now_us):
            elapsed = self._since_cmd(now_us)
            self.watchdog_trips = min(0xFFFF, self.watchdog_trips + 1)
            report = self.raise_fault(FAULT_WATCHDOG, elapsed, now_us)
        tel = self._due("next_telemetry_us", 1_000_000 // self.telemetry_hz, now_us)
        stats = self._due("next_stats_us", STATS_PERIOD_MS * 1000, now_us)
        return McuTick(tel, stats, report)

    def status(self, now_us: int) -> int:
        s = 0
        if self.armed:
            s |= STATUS_ARMED
        if self.enabled:
            s |= STATUS_ENABLED
        if self.hello_ok:
            s |= STATUS_HELLO_OK
        if self.faults:
            s |= STATUS_FAULT
        if self.timed_out(now_us & _M32):
            s |= STATUS_CMD_TIMEOUT
        if self.limited:
            s |= STATUS_TORQUE_LIMITED
        return s

    def telemetry(
        self,
        now_us: int,
        encoder_counts: tuple[int, int, int, int] = (0, 0, 0, 0),
        gyro_raw: tuple[int, int, int] = (0, 0, 0),
        accel_raw: tuple[int, int, int] = (0, 0, 0),
    ) -> Telemetry:
        """A Telemetry with this state; encoder counts are wrapped to int32 for you."""
        enc = tuple(((c + 0x8000_0000) & _M32) - 0x8000_0000 for c in encoder_counts)
        return Telemetry(
            mcu_time_us=now_us & _M32,
            encoder_counts=enc,  # type: ignore[arg-type]
            gyro_raw=gyro_raw,
            accel_raw=accel_raw,
            status=self.status(now_us),
            faults=self.faults,
            last_cmd_seq=self.last_cmd_seq,
        )

    def stats(self, rx: DecoderCounters) -> McuStats:
        def sat(v: int) -> int:
            return min(v, 0xFFFF)

        return McuStats(
            rx_frames=rx.frames & _M32,
            crc_errors=sat(rx.crc_errors),
            framing_errors=sat(rx.framing_errors),
            length_errors=sat(rx.length_errors),
            version_errors=sat(rx.version_errors),
            unknown_type=sat(rx.unknown_type),
            seq_lost=sat(rx.seq_lost),
            tx_overflows=sat(self.tx_overflows),
            watchdog_trips=self.watchdog_trips,
        )
