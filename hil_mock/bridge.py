"""The plant bridge of the emulated motor board (firmware_protocol/stm32/core/bridge.h): sensors in, duty out.

The firmware's ``qemu`` board talks to the plant on its USART2 with frames of the host protocol's header and
framing (SPEC.md §3-§4: version, type, length, seq, payload, check, COBS between 0x00 delimiters), checked
with CRC-16/CCITT-FALSE (the check of Hello frames) whatever the host protocol's check is. Types 0x30-0x3F are
not host-protocol messages; they never travel on the link to the daemon.

    Sensors  0x30 plant -> MCU  u16 encoder_cnt[4], u8 mpu[14] (big-endian words, ACCEL_XOUT_H..GYRO_ZOUT_L),
                                u16 supply_mv, u8 flags (bit 0: the MPU6050 answers)
    Drive    0x31 MCU -> plant  i16 duty[4] (1/10000, sign = direction), u8 flags (bit 0: drivers enabled)
    I2cWrite 0x32 MCU -> plant  u8 device, u8 register, u8 value
    Sample   0x34 MCU -> plant  no payload: sample the sensors now, answer with Sensors (with this seq)
    Route    0x35 plant -> MCU  u8 flags: bit 0 Sensors go into the file sensors.bin, bit 1 the host's bytes
                                are appended to link.bin, both read by semihosting; MCU -> plant: the flags
                                in effect (the answer to every Route); bit 2 the firmware's bytes leave
                                by the FIFOs link_tx.fifo and bridge_tx.fifo
    Boot     0x33 MCU -> plant  u32 firmware_id, u32 kt (µN·m/A), u32 resistance (mΩ), u16 gear x100,
                                u16 encoder counts per wheel revolution, u16 duty_max, u8 motor_neg,
                                u8 encoder_neg (bit k set: wheel k's motor / encoder is wired reversed)

:class:`MotorModel` is the inverse of the firmware's torque-to-duty mapping (core/motor.h): the torque a wheel
gets from a duty at a wheel speed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from firmware_protocol import PROTOCOL_VERSION, cobs_decode, cobs_encode, crc16

__all__ = [
    "DUTY_FULL",
    "SENSORS_FRAME_LEN",
    "Boot",
    "BridgeDecoder",
    "BridgeMessage",
    "Drive",
    "I2cWrite",
    "MotorModel",
    "Route",
    "Sample",
    "Sensors",
    "encode",
    "encode_sensors",
    "mpu_registers",
]

DUTY_FULL = 10000
_HEADER = 5
_CHECK = 2


@dataclass(frozen=True)
class Sensors:
    TYPE = 0x30
    encoder_cnt: tuple[int, int, int, int]
    mpu: bytes  # 14 bytes as the chip sends them
    supply_mv: int
    imu_ok: bool = True

    def pack(self) -> bytes:
        if len(self.mpu) != 14:
            raise ValueError(f"mpu: expected 14 bytes, got {len(self.mpu)}")
        cnt = tuple(c & 0xFFFF for c in self.encoder_cnt)
        return struct.pack("<4H", *cnt) + self.mpu + struct.pack("<HB", self.supply_mv, int(self.imu_ok))

    @classmethod
    def unpack(cls, p: bytes) -> Sensors:
        cnt = struct.unpack_from("<4H", p, 0)
        supply, flags = struct.unpack_from("<HB", p, 22)
        return cls((cnt[0], cnt[1], cnt[2], cnt[3]), bytes(p[8:22]), supply, bool(flags & 1))


@dataclass(frozen=True)
class Drive:
    TYPE = 0x31
    duty: tuple[int, int, int, int]  # 1/10000 of the period, signed
    enabled: bool

    def pack(self) -> bytes:
        return struct.pack("<4hB", *self.duty, int(self.enabled))

    @classmethod
    def unpack(cls, p: bytes) -> Drive:
        d = struct.unpack_from("<4hB", p, 0)
        return cls((d[0], d[1], d[2], d[3]), bool(d[4] & 1))


@dataclass(frozen=True)
class I2cWrite:
    TYPE = 0x32
    device: int
    register: int
    value: int

    def pack(self) -> bytes:
        return bytes((self.device, self.register, self.value))

    @classmethod
    def unpack(cls, p: bytes) -> I2cWrite:
        return cls(p[0], p[1], p[2])


@dataclass(frozen=True)
class Boot:
    TYPE = 0x33
    firmware_id: int
    kt_unm_per_a: int
    resistance_mohm: int
    gear_x100: int
    counts_per_rev: int
    duty_max: int
    motor_neg: int = 0
    encoder_neg: int = 0

    def pack(self) -> bytes:
        return struct.pack(
            "<IIIHHHBB",
            self.firmware_id,
            self.kt_unm_per_a,
            self.resistance_mohm,
            self.gear_x100,
            self.counts_per_rev,
            self.duty_max,
            self.motor_neg,
            self.encoder_neg,
        )

    @classmethod
    def unpack(cls, p: bytes) -> Boot:
        return cls(*struct.unpack_from("<IIIHHHBB", p, 0))

    def motor_sign(self, k: int) -> int:
        return -1 if self.motor_neg >> k & 1 else 1

    def encoder_sign(self, k: int) -> int:
        return -1 if self.encoder_neg >> k & 1 else 1

    def motor(self) -> MotorModel:
        return MotorModel(
            kt_nm_per_a=self.kt_unm_per_a * 1e-6,
            resistance_ohm=self.resistance_mohm * 1e-3,
            gear_ratio=self.gear_x100 / 100.0,
        )


@dataclass(frozen=True)
class Sample:
    """MCU -> plant: sample the sensors now and answer with :class:`Sensors`."""

    TYPE = 0x34

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, p: bytes) -> Sample:
        return cls()


@dataclass(frozen=True)
class Route:
    """Plant -> MCU: ``by_file`` set: the plant writes each Sensors frame into the file ``sensors.bin`` of
    QEMU's working directory and the firmware reads it by semihosting (QEMU's USART takes one byte per
    main-loop iteration: 35 bytes of Sensors 200 times a second cost more of a core than the firmware);
    ``link_by_file`` set: the plant appends the host's bytes to ``link.bin`` instead of USART1 (the
    daemon's commands were half of QEMU's CPU, bench/bench_pil.py); ``tx_by_fifo`` set: the firmware writes
    each of its frames in one semihosting call into the FIFOs ``link_tx.fifo`` and ``bridge_tx.fifo``
    instead of one USART write per byte. MCU -> plant: the routes in effect."""

    TYPE = 0x35
    by_file: bool
    link_by_file: bool = False
    tx_by_fifo: bool = False

    def pack(self) -> bytes:
        return bytes((int(self.by_file) | int(self.link_by_file) << 1 | int(self.tx_by_fifo) << 2,))

    @classmethod
    def unpack(cls, p: bytes) -> Route:
        return cls(bool(p[0] & 1), bool(p[0] & 2), bool(p[0] & 4))


BridgeMessage = Sensors | Drive | I2cWrite | Boot | Sample | Route
_Kind = type[Sensors] | type[Drive] | type[I2cWrite] | type[Boot] | type[Sample] | type[Route]
_TYPES: dict[int, tuple[_Kind, int]] = {
    Sensors.TYPE: (Sensors, 25),
    Drive.TYPE: (Drive, 9),
    I2cWrite.TYPE: (I2cWrite, 3),
    Boot.TYPE: (Boot, 20),
    Sample.TYPE: (Sample, 0),
    Route.TYPE: (Route, 1),
}
SENSORS_FRAME_LEN = 35
"""A Sensors frame on the wire (fixed: COBS adds one byte below 254)."""


def encode(msg: BridgeMessage, seq: int) -> bytes:
    """One frame with both delimiters."""
    payload = msg.pack()
    body = bytes((PROTOCOL_VERSION, msg.TYPE, len(payload), seq & 0xFF, (seq >> 8) & 0xFF)) + payload
    return b"\x00" + cobs_encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"


_SENSORS_BODY = struct.Struct("<BBBH4H14sHB")  # header (seq little-endian) and Sensors payload


def encode_sensors(
    encoder_cnt: tuple[int, int, int, int], mpu: bytes, supply_mv: int, imu_ok: bool, seq: int
) -> bytes:
    """``encode(Sensors(encoder_cnt, mpu, supply_mv, imu_ok), seq)``, the same bytes in one struct pack: the
    board answers every Sample with one (hundreds a second)."""
    if len(mpu) != 14:
        raise ValueError(f"mpu: expected 14 bytes, got {len(mpu)}")
    c0, c1, c2, c3 = encoder_cnt
    body = _SENSORS_BODY.pack(
        PROTOCOL_VERSION,
        Sensors.TYPE,
        25,
        seq & 0xFFFF,
        c0 & 0xFFFF,
        c1 & 0xFFFF,
        c2 & 0xFFFF,
        c3 & 0xFFFF,
        mpu,
        supply_mv,
        int(imu_ok),
    )
    return b"\x00" + cobs_encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"


class BridgeDecoder:
    """Bytes in, bridge messages out; bad chunks are counted in ``errors`` and dropped (never raises)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.errors = 0

    def feed(self, data: bytes) -> list[BridgeMessage]:
        return [m for _, m in self.feed_with_seq(data)]

    def feed_with_seq(self, data: bytes) -> list[tuple[int, BridgeMessage]]:
        """As :meth:`feed`, each message with the sender's seq."""
        out: list[tuple[int, BridgeMessage]] = []
        parts = (bytes(self._buf) + data).split(b"\x00")
        self._buf = bytearray(parts.pop())
        if len(self._buf) > 64:
            self._buf.clear()
            self.errors += 1
        for chunk in parts:
            if not chunk:
                continue
            got = self._decode(chunk)
            if got is None:
                self.errors += 1
            else:
                self.frames += 1
                out.append(got)
        return out

    @staticmethod
    def _decode(chunk: bytes) -> tuple[int, BridgeMessage] | None:
        raw = cobs_decode(chunk)
        if raw is None or len(raw) < _HEADER + _CHECK:
            return None
        kind = _TYPES.get(raw[1])
        if kind is None or raw[2] != kind[1] or len(raw) != _HEADER + kind[1] + _CHECK:
            return None
        body = raw[:-_CHECK]
        if crc16(body) != int.from_bytes(raw[-_CHECK:], "little"):
            return None
        return raw[3] | raw[4] << 8, kind[0].unpack(raw[_HEADER:-_CHECK])


@dataclass(frozen=True)
class MotorModel:
    """Brushed DC gear motor, the inverse of the firmware's core/motor.c: the wheel torque from a duty.

    tau = N k_t (d V - k_e N omega) / R, with k_e = k_t (SI units); duty d in [-1, 1]. Gearbox losses and the
    winding inductance are neglected, as in the firmware.
    """

    kt_nm_per_a: float
    resistance_ohm: float
    gear_ratio: float

    def torque_nm(self, duty: float, supply_v: float, wheel_radps: float) -> float:
        n, kt = self.gear_ratio, self.kt_nm_per_a
        return n * kt * (duty * supply_v - kt * n * wheel_radps) / self.resistance_ohm

    def duty(self, torque_nm: float, supply_v: float, wheel_radps: float) -> float:
        """What the firmware computes (unclipped)."""
        n, kt = self.gear_ratio, self.kt_nm_per_a
        return (torque_nm / (n * kt) * self.resistance_ohm + kt * n * wheel_radps) / supply_v


def mpu_registers(
    gyro_raw: tuple[int, int, int], accel_raw: tuple[int, int, int], temp_raw: int = 0
) -> bytes:
    """The 14-byte burst from ACCEL_XOUT_H (0x3B) as the MPU6050 sends it: big-endian int16 words."""
    return struct.pack(">7h", *accel_raw, temp_raw, *gyro_raw)
