"""Message types of the serial protocol (SPEC.md §5): frozen dataclasses with fixed little-endian layouts.

Every message carries ``seq``, the sender's 16-bit frame counter (SPEC.md §6); it is part of the frame header,
not of the payload, and defaults to 0 (:class:`firmware_protocol.Encoder` stamps it for you).

Field values are the raw wire integers (torques in mN·m, counts, LSB). Constructing a message with a value
that does not fit its wire field raises :class:`ProtocolValueError`; decoded messages always fit.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, ClassVar

PROTOCOL_VERSION = 2
"""Header byte 0 of every frame and the ``protocol_version`` of :class:`Hello`. Version 2: CRC-32C frame check
(SPEC.md §3.1); version 1 had CRC-16 on every frame."""


class ProtocolValueError(ValueError):
    """Local misuse of the codec: a value outside its wire range, a wrong type, an unknown message name."""


# struct code -> (min, max) of the wire integer
_RANGES: dict[str, tuple[int, int]] = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "I": (0, 0xFFFF_FFFF),
    "Q": (0, 0xFFFF_FFFF_FFFF_FFFF),
    "h": (-0x8000, 0x7FFF),
    "i": (-0x8000_0000, 0x7FFF_FFFF),
}


@dataclass(frozen=True)
class FieldSpec:
    """One payload field: its name, struct code, element count (1: scalar, n: tuple of n) and kind."""

    name: str
    code: str
    count: int = 1
    kind: str = (
        "int"  # "int" or "bool" (bool: one byte, bit 0; reserved bits 1-7 sent as 0, ignored on receive)
    )


class Message:
    """Base of every message type. Subclasses are frozen dataclasses with a class-level schema."""

    TYPE: ClassVar[int]
    SCHEMA: ClassVar[tuple[FieldSpec, ...]]
    STRUCT: ClassVar[struct.Struct]
    PAYLOAD_LEN: ClassVar[int]
    seq: int

    _CHECKS: ClassVar[tuple[tuple[str, str, int, str, int, int], ...]]
    _PACK: ClassVar[Callable[[Message], bytes]]
    _BUILD: ClassVar[Callable[[tuple[Any, ...], int], Message]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        fmt = "<" + "".join(f"{f.count}{f.code}" if f.count > 1 else f.code for f in cls.SCHEMA)
        cls.STRUCT = struct.Struct(fmt)
        cls.PAYLOAD_LEN = cls.STRUCT.size
        cls._CHECKS = tuple((f.name, f.code, f.count, f.kind, *_RANGES[f.code]) for f in cls.SCHEMA)
        cls._PACK, cls._BUILD = _compile(cls)

    def __post_init__(self) -> None:
        owner = type(self).__name__
        d = self.__dict__
        seq = d["seq"]
        if type(seq) is not int or not 0 <= seq <= 0xFFFF:
            _check_int("seq", seq, "H", owner)
        for name, code, count, kind, lo, hi in self._CHECKS:
            value = d[name]
            if count > 1:
                if not isinstance(value, tuple) or len(value) != count:
                    raise ProtocolValueError(f"{owner}.{name}: expected {count} integers, got {value!r}")
                for k, v in enumerate(value):
                    if type(v) is not int or not lo <= v <= hi:  # else: the exact check and its message
                        _check_int(f"{name}[{k}]", v, code, owner)
            elif kind == "bool":
                if not isinstance(value, bool):
                    raise ProtocolValueError(f"{owner}.{name}: expected a bool, got {value!r}")
            elif type(value) is not int or not lo <= value <= hi:
                _check_int(name, value, code, owner)

    def pack_payload(self) -> bytes:
        return self._PACK()

    @classmethod
    def unpack_payload(cls, payload: bytes | memoryview, seq: int) -> Message:
        """Build the message from exactly ``PAYLOAD_LEN`` bytes (the caller checks the length)."""
        return cls._BUILD(cls.STRUCT.unpack(payload), seq)

    @classmethod
    def _trusted(cls, values: dict[str, Any]) -> Message:
        """Build without the range checks of ``__post_init__`` (values known to fit: decoded or copied)."""
        obj = object.__new__(cls)
        obj.__dict__.update(values)  # what a frozen dataclass's own __init__ stores, without its checks
        return obj

    def with_seq(self, seq: int) -> Message:
        """A copy with another sequence number (checked)."""
        if type(seq) is not int or not 0 <= seq <= 0xFFFF:
            _check_int("seq", seq, "H", type(self).__name__)
        obj = object.__new__(type(self))
        d = obj.__dict__
        d.update(self.__dict__)  # the fields and seq (a message holds nothing else)
        d["seq"] = seq
        return obj

    def to_json(self) -> dict[str, Any]:
        """``{"type": name, "seq": n, field: value, ...}``; tuples become lists."""
        out: dict[str, Any] = {"type": type(self).__name__, "seq": self.seq}
        for f in self.SCHEMA:
            value = getattr(self, f.name)
            out[f.name] = list(value) if f.count > 1 else value
        return out


def _compile(
    cls: type[Message],
) -> tuple[Callable[[Message], bytes], Callable[[tuple[Any, ...], int], Message]]:
    """The class's payload packer and its builder from the unpacked values, written out for its schema (as
    dataclasses writes ``__init__``): the loop over the schema is done once here, not for every frame."""
    args: list[str] = []
    store: list[str] = []
    i = 0
    for f in cls.SCHEMA:
        if f.count > 1:
            args.append(f"*d[{f.name!r}]")
            store.append(f"{f.name!r}: v[{i}:{i + f.count}]")
            i += f.count
        elif f.kind == "bool":
            args.append(f"1 if d[{f.name!r}] else 0")
            store.append(f"{f.name!r}: bool(v[{i}] & 1)")
            i += 1
        else:
            args.append(f"d[{f.name!r}]")
            store.append(f"{f.name!r}: v[{i}]")
            i += 1
    store.append("'seq': seq")
    src = (
        "def pack(self):\n"
        "    d = self.__dict__\n"
        f"    return _pack({', '.join(args)})\n"
        "def build(v, seq):\n"
        "    obj = _new(cls)\n"
        f"    obj.__dict__.update({{{', '.join(store)}}})\n"
        "    return obj\n"
    )
    ns: dict[str, Any] = {"_pack": cls.STRUCT.pack, "_new": object.__new__, "cls": cls}
    exec(src, ns)  # written from the class's own schema, as dataclasses writes __init__
    return ns["pack"], ns["build"]


def _check_int(name: str, value: Any, code: str, owner: str) -> None:
    lo, hi = _RANGES[code]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolValueError(f"{owner}.{name}: expected an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ProtocolValueError(f"{owner}.{name}: {value} outside [{lo}, {hi}]")


# ----------------------------------------------------------------------------------------------------
# Enumerations and bit assignments (SPEC.md §5, §7)

STATUS_ARMED = 1 << 0
"""Telemetry.status: the MCU is armed."""
STATUS_ENABLED = 1 << 1
"""Telemetry.status: armed and the last command had enable set: torque is being applied."""
STATUS_HELLO_OK = 1 << 2
"""Telemetry.status: a Hello with a matching protocol version and schema hash has been received."""
STATUS_FAULT = 1 << 3
"""Telemetry.status: at least one fault is latched (see Telemetry.faults)."""
STATUS_CMD_TIMEOUT = 1 << 4
"""Telemetry.status: no valid TorqueCommand within the watchdog timeout (also set while disarmed and idle)."""
STATUS_TORQUE_LIMITED = 1 << 5
"""Telemetry.status: the last applied command was clipped to the configured torque limit."""

FAULT_WATCHDOG = 1 << 0
"""No valid TorqueCommand within the watchdog timeout while armed: zero torque, disarmed, latched."""
FAULT_OVERCURRENT = 1 << 1
FAULT_IMU = 1 << 2
FAULT_ENCODER = 1 << 3
FAULT_UNDERVOLTAGE = 1 << 4
FAULT_RX_OVERRUN = 1 << 5
"""The UART receiver overran (bytes lost in hardware)."""
FAULT_VERSION = 1 << 6
"""A Hello with a different protocol version or schema hash was received: arming is refused."""

FAULT_NAMES = {
    FAULT_WATCHDOG: "watchdog",
    FAULT_OVERCURRENT: "overcurrent",
    FAULT_IMU: "imu",
    FAULT_ENCODER: "encoder",
    FAULT_UNDERVOLTAGE: "undervoltage",
    FAULT_RX_OVERRUN: "rx_overrun",
    FAULT_VERSION: "version",
}

ACK_OK = 0
ACK_REFUSED_NO_HELLO = 1
"""Arm refused: no Hello with a matching version and schema hash since boot."""
ACK_REFUSED_VERSION = 2
"""Arm refused: the last Hello had a different protocol version or schema hash."""
ACK_REFUSED_FAULT = 3
"""Arm refused: a fault condition is still active (the firmware reports it as active, not just latched)."""
ACK_REFUSED_ARMED = 4
"""Config refused: only accepted while disarmed."""
ACK_OUT_OF_RANGE = 5
"""Config refused: a value outside the ranges of SPEC.md §5.5."""

ACK_NAMES = {
    ACK_OK: "ok",
    ACK_REFUSED_NO_HELLO: "refused_no_hello",
    ACK_REFUSED_VERSION: "refused_version",
    ACK_REFUSED_FAULT: "refused_fault",
    ACK_REFUSED_ARMED: "refused_armed",
    ACK_OUT_OF_RANGE: "out_of_range",
}

# Config ranges accepted by the MCU (SPEC.md §5.5) and its power-on defaults.
WATCHDOG_MS_MIN, WATCHDOG_MS_MAX, WATCHDOG_MS_DEFAULT = 10, 1000, 100
TORQUE_LIMIT_MNM_MAX, TORQUE_LIMIT_MNM_DEFAULT = 32767, 2000
TELEMETRY_HZ_MIN, TELEMETRY_HZ_MAX, TELEMETRY_HZ_DEFAULT = 1, 1000, 200
STATS_PERIOD_MS = 1000
"""The MCU sends McuStats once per this period."""


# ----------------------------------------------------------------------------------------------------
# The messages. Type ids: 0x01-0x0F session/control, 0x10-0x1F commands, 0x20-0x2F MCU reports.


@dataclass(frozen=True)
class Hello(Message):
    """Version handshake (both directions; layout frozen across protocol versions, SPEC.md §8).

    The host sends Hello with its own identity; the MCU answers with its own. firmware_id: build identifier
    (e.g. the first 8 hex digits of the git hash); schema_hash: :data:`SCHEMA_HASH` of the sender.
    """

    TYPE: ClassVar[int] = 0x01
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("protocol_version", "B"),
        FieldSpec("firmware_id", "I"),
        FieldSpec("schema_hash", "I"),
    )
    protocol_version: int
    firmware_id: int
    schema_hash: int
    seq: int = 0


@dataclass(frozen=True)
class Ack(Message):
    """MCU -> host: the answer to Arm, Disarm and Config. status: one of the ``ACK_*`` codes."""

    TYPE: ClassVar[int] = 0x02
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("acked_type", "B"),
        FieldSpec("acked_seq", "H"),
        FieldSpec("status", "B"),
    )
    acked_type: int
    acked_seq: int
    status: int
    seq: int = 0


@dataclass(frozen=True)
class Ping(Message):
    """Host -> MCU: time-sync request. host_time_us: opaque to the MCU, echoed in the Pong."""

    TYPE: ClassVar[int] = 0x03
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (FieldSpec("host_time_us", "Q"),)
    host_time_us: int
    seq: int = 0


@dataclass(frozen=True)
class Pong(Message):
    """MCU -> host: the echo of a Ping with the MCU clock (µs, wrapping) at reception and at transmission."""

    TYPE: ClassVar[int] = 0x04
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("host_time_us", "Q"),
        FieldSpec("mcu_rx_us", "I"),
        FieldSpec("mcu_tx_us", "I"),
    )
    host_time_us: int
    mcu_rx_us: int
    mcu_tx_us: int
    seq: int = 0


@dataclass(frozen=True)
class Config(Message):
    """Host -> MCU, while disarmed: watchdog timeout (ms), per-wheel torque limit (mN·m), telemetry rate (Hz).

    Accepted ranges (else Ack ``ACK_OUT_OF_RANGE``): watchdog 10-1000 ms, torque limit 0-32767 mN·m,
    telemetry 1-1000 Hz. Use :meth:`in_spec` to check before sending.
    """

    TYPE: ClassVar[int] = 0x05
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("watchdog_ms", "H"),
        FieldSpec("torque_limit_mnm", "H"),
        FieldSpec("telemetry_hz", "H"),
    )
    watchdog_ms: int
    torque_limit_mnm: int
    telemetry_hz: int
    seq: int = 0

    def in_spec(self) -> bool:
        return (
            WATCHDOG_MS_MIN <= self.watchdog_ms <= WATCHDOG_MS_MAX
            and self.torque_limit_mnm <= TORQUE_LIMIT_MNM_MAX
            and TELEMETRY_HZ_MIN <= self.telemetry_hz <= TELEMETRY_HZ_MAX
        )


@dataclass(frozen=True)
class Arm(Message):
    """Host -> MCU: arm (clears latched faults whose condition is gone). Answered by an Ack."""

    TYPE: ClassVar[int] = 0x06
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = ()
    seq: int = 0


@dataclass(frozen=True)
class Disarm(Message):
    """Host -> MCU: disarm (zero torque at once). Always accepted; answered by an Ack."""

    TYPE: ClassVar[int] = 0x07
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = ()
    seq: int = 0


@dataclass(frozen=True)
class TorqueCommand(Message):
    """Host -> MCU: wheel torques in mN·m (int16, ±32.767 N·m), order (front-left, rear-left, front-right,
    rear-right), and enable (False: zero torque, but the command still feeds the watchdog)."""

    TYPE: ClassVar[int] = 0x10
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("torque_mnm", "h", 4),
        FieldSpec("enable", "B", kind="bool"),
    )
    torque_mnm: tuple[int, int, int, int]
    enable: bool
    seq: int = 0

    @classmethod
    def from_nm(
        cls, torques_nm: tuple[float, float, float, float], enable: bool, seq: int = 0
    ) -> TorqueCommand:
        """From torques in N·m, rounded to the nearest mN·m. Out of range raises (saturate before)."""
        try:
            t = tuple([round(x * 1000.0) for x in torques_nm])  # a list: faster than a generator
        except (TypeError, ValueError, OverflowError) as e:  # NaN, inf, not a number
            raise ProtocolValueError(
                f"TorqueCommand.torque_mnm: cannot convert {torques_nm!r}: {e}"
            ) from None
        return cls(torque_mnm=t, enable=enable, seq=seq)  # type: ignore[arg-type]

    @property
    def torques_nm(self) -> tuple[float, float, float, float]:
        a, b, c, d = self.torque_mnm
        return (a / 1000.0, b / 1000.0, c / 1000.0, d / 1000.0)


@dataclass(frozen=True)
class Telemetry(Message):
    """MCU -> host at the configured rate.

    mcu_time_us: MCU clock at sampling (µs, uint32, wraps every 71.6 min); encoder_counts: cumulative
    quadrature counts x4 (int32, wrapping, same wheel order as TorqueCommand); gyro_raw, accel_raw: MPU6050
    registers x, y, z (int16 LSB at the configured full scale); status: ``STATUS_*`` bits; faults: latched
    ``FAULT_*`` bits; last_cmd_seq: seq of the last valid TorqueCommand received (0 before the first).
    """

    TYPE: ClassVar[int] = 0x20
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("mcu_time_us", "I"),
        FieldSpec("encoder_counts", "i", 4),
        FieldSpec("gyro_raw", "h", 3),
        FieldSpec("accel_raw", "h", 3),
        FieldSpec("status", "H"),
        FieldSpec("faults", "H"),
        FieldSpec("last_cmd_seq", "H"),
    )
    mcu_time_us: int
    encoder_counts: tuple[int, int, int, int]
    gyro_raw: tuple[int, int, int]
    accel_raw: tuple[int, int, int]
    status: int
    faults: int
    last_cmd_seq: int
    seq: int = 0


@dataclass(frozen=True)
class FaultReport(Message):
    """MCU -> host, once per newly raised fault. fault: the ``FAULT_*`` bit just raised; faults: all latched;
    mcu_time_us: when; detail: fault-specific (watchdog: µs since the last valid command)."""

    TYPE: ClassVar[int] = 0x21
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("fault", "H"),
        FieldSpec("faults", "H"),
        FieldSpec("mcu_time_us", "I"),
        FieldSpec("detail", "I"),
    )
    fault: int
    faults: int
    mcu_time_us: int
    detail: int
    seq: int = 0


@dataclass(frozen=True)
class McuStats(Message):
    """MCU -> host every second: the MCU's receive-side error counters (SPEC.md §9), uint16 saturating except
    rx_frames (uint32 wrapping)."""

    TYPE: ClassVar[int] = 0x22
    SCHEMA: ClassVar[tuple[FieldSpec, ...]] = (
        FieldSpec("rx_frames", "I"),
        FieldSpec("crc_errors", "H"),
        FieldSpec("framing_errors", "H"),
        FieldSpec("length_errors", "H"),
        FieldSpec("version_errors", "H"),
        FieldSpec("unknown_type", "H"),
        FieldSpec("seq_lost", "H"),
        FieldSpec("tx_overflows", "H"),
        FieldSpec("watchdog_trips", "H"),
    )
    rx_frames: int
    crc_errors: int
    framing_errors: int
    length_errors: int
    version_errors: int
    unknown_type: int
    seq_lost: int
    tx_overflows: int
    watchdog_trips: int
    seq: int = 0


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Hello,
    Ack,
    Ping,
    Pong,
    Config,
    Arm,
    Disarm,
    TorqueCommand,
    Telemetry,
    FaultReport,
    McuStats,
)
BY_TYPE: dict[int, type[Message]] = {cls.TYPE: cls for cls in MESSAGE_TYPES}
BY_NAME: dict[str, type[Message]] = {cls.__name__: cls for cls in MESSAGE_TYPES}


def schema_text() -> str:
    """The canonical text of the schema that :data:`SCHEMA_HASH` hashes: one line per type,
    ``0xTT Name field:code[count] ...`` in type order."""
    lines = []
    for cls in sorted(MESSAGE_TYPES, key=lambda c: c.TYPE):
        parts = [f"0x{cls.TYPE:02x}", cls.__name__]
        parts += [f"{f.name}:{f.code}{f.count}" for f in cls.SCHEMA]
        lines.append(" ".join(parts))
    return f"v{PROTOCOL_VERSION}\n" + "\n".join(lines) + "\n"


SCHEMA_HASH = zlib.crc32(schema_text().encode("ascii"))
"""CRC-32 (zlib) of :func:`schema_text`: changes whenever a layout changes; carried in Hello."""


def message_from_json(obj: Any) -> Message:
    """The inverse of :meth:`Message.to_json`. Raises :class:`ProtocolValueError` on anything malformed."""
    if not isinstance(obj, dict):
        raise ProtocolValueError(f"expected a JSON object, got {obj!r}")
    name = obj.get("type")
    cls = BY_NAME.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ProtocolValueError(f"unknown message type {name!r}; known: {', '.join(BY_NAME)}")
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = set(obj) - names - {"type"}
    if unknown:
        raise ProtocolValueError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}")
    missing = {f.name for f in cls.SCHEMA} - set(obj)
    if missing:
        raise ProtocolValueError(f"{cls.__name__}: missing field(s) {', '.join(sorted(missing))}")
    kwargs: dict[str, Any] = {"seq": obj.get("seq", 0)}
    for f in cls.SCHEMA:
        value = obj[f.name]
        kwargs[f.name] = tuple(value) if f.count > 1 and isinstance(value, list) else value
    return cls(**kwargs)
