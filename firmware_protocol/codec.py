"""Framing (SPEC.md §3-4): header, frame check (CRC-32C; CRC-16 for Hello), COBS, 0x00 delimiters; the encoder
and the decoder.

Sans-I/O: :func:`encode` turns a message into the bytes to write; :class:`Decoder` takes whatever bytes the
line delivered and returns the messages it could verify. The decoder never raises on input; what it drops is
counted in :attr:`Decoder.counters`.
"""

from __future__ import annotations

import binascii
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from firmware_protocol.messages import BY_TYPE, PROTOCOL_VERSION, Hello, Message, ProtocolValueError

HEADER_LEN = 5
"""version u8, type u8, payload length u8, seq u16."""
CRC_LEN = 4
"""Frame check bytes of every frame but Hello: CRC-32C (SPEC.md §3.1)."""
HELLO_CRC_LEN = 2
"""Frame check bytes of a Hello frame: CRC-16/CCITT-FALSE, frozen with Hello's layout (SPEC.md §3.1, §8)."""
MAX_PAYLOAD = 64
"""No payload is longer (the longest, Telemetry, has 38 bytes)."""
MAX_RAW = HEADER_LEN + MAX_PAYLOAD + CRC_LEN
"""73: longest frame before COBS."""
MAX_ENCODED = MAX_RAW + 1
"""74: longest COBS-encoded frame (one code byte per 254 raw bytes, MAX_RAW < 254)."""
MIN_RAW = HEADER_LEN + HELLO_CRC_LEN
"""7: the shortest raw frame that can pass the frame check (a Hello check is 2 bytes; any other, 4)."""


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR (the check of Hello frames).

    Check value: crc16(b"123456789") == 0x29B1."""
    return binascii.crc_hqx(data, crc)


def _crc32c_tables() -> tuple[tuple[int, ...], ...]:
    """The byte-wise table of CRC-32C (``[0]``) and the seven tables of slicing-by-8 (``[k]``: a byte's
    contribution k bytes before the end of an 8-byte word)."""
    t0 = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ (0x82F63B78 if c & 1 else 0)
        t0.append(c)
    tables = [tuple(t0)]
    for _ in range(7):
        prev = tables[-1]
        tables.append(tuple((prev[n] >> 8) ^ t0[prev[n] & 0xFF] for n in range(256)))
    return tuple(tables)


_CRC32C_TABLES = _crc32c_tables()
_CRC32C_TABLE = _CRC32C_TABLES[0]
_WORDS = struct.Struct("<II")


def crc32c_python(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """:func:`crc32c` in the standard library only: eight bytes a step (slicing-by-8: eight table look-ups
    instead of eight rounds of the byte loop), the rest byte by byte. The codec's CRC-32C where the C
    implementation is not installed."""
    t0, t1, t2, t3, t4, t5, t6, t7 = _CRC32C_TABLES
    data = bytes(data)
    c = crc ^ 0xFFFF_FFFF
    m = len(data) & ~7
    if m:
        for lo, hi in _WORDS.iter_unpack(data[:m]):
            lo ^= c
            c = (
                t7[lo & 0xFF]
                ^ t6[(lo >> 8) & 0xFF]
                ^ t5[(lo >> 16) & 0xFF]
                ^ t4[lo >> 24]
                ^ t3[hi & 0xFF]
                ^ t2[(hi >> 8) & 0xFF]
                ^ t1[(hi >> 16) & 0xFF]
                ^ t0[hi >> 24]
            )
        data = data[m:]
    for b in data:
        c = t0[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFF_FFFF


def _c_crc32c() -> Callable[[int, bytes | bytearray | memoryview], int] | None:
    """google-crc32c's C extension's ``extend(crc, data)`` (SSE4.2 or ARMv8's CRC32 instructions where the
    CPU has them), or None when it is not installed. Its package falls back to a pure-Python CRC with a
    RuntimeWarning when its extension does not load; that one is slower than :func:`crc32c_python`, so only
    the extension itself is taken, and the warning is not shown."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            from google_crc32c.cext import extend
        except ImportError:
            return None
    return extend  # type: ignore[no-any-return]


_C_EXTEND = _c_crc32c()
CRC32C_IMPLEMENTATION = "google-crc32c" if _C_EXTEND is not None else "python"
"""Which CRC-32C :func:`crc32c` runs: ``google-crc32c`` (C) or ``python`` (:func:`crc32c_python`)."""


def crc32c(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-32C (Castagnoli): poly 0x1EDC6F41 reflected (0x82F63B78), init and final XOR 0xFFFFFFFF.

    ``crc`` is a previous result to continue from (as :func:`zlib.crc32`). Check value:
    crc32c(b"123456789") == 0xE3069283. Computed by google-crc32c's C extension when it is installed (a
    runtime dependency of the robot's software: three frames a tick; 0.15 µs a frame against 2.8-10.4 µs
    for 9-64 bytes in Python, timeit), otherwise by :func:`crc32c_python`; both give the same value
    (tests/test_firmware_protocol.py)."""
    if _C_EXTEND is not None:
        return _C_EXTEND(crc, data)
    return crc32c_python(data, crc)


def frame_check(body: bytes) -> bytes:
    """The check bytes appended to ``body`` (header + payload): CRC-32C little-endian, or for a Hello frame
    (``body[1]`` == 0x01) CRC-16/CCITT-FALSE little-endian (SPEC.md §3.1)."""
    if body[1] == Hello.TYPE:
        return binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "little")
    return crc32c(body).to_bytes(4, "little")


def check_len(type_id: int) -> int:
    """Frame check bytes of a frame of this type id: 2 for Hello, 4 for every other."""
    return HELLO_CRC_LEN if type_id == Hello.TYPE else CRC_LEN


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent overhead byte stuffing; the result contains no 0x00.

    Each run between zeros is one block (code = its length + 1); a run of 254 bytes or more is cut into
    blocks of 254 (code 0xFF, no zero after them), and a final full block has no extra code byte."""
    out = bytearray()
    parts = bytes(data).split(b"\x00")
    last = len(parts) - 1
    for k, part in enumerate(parts):
        n = len(part)
        i = 0
        while n - i >= 254:
            out.append(0xFF)
            out += part[i : i + 254]
            i += 254
        if k == last and i == n and n:
            return bytes(out)  # a full final block: standard COBS ends here without an extra code byte
        out.append(n - i + 1)
        out += part[i:]
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes | None:
    """Inverse of :func:`cobs_encode`; None if ``data`` is not valid COBS (a 0x00, or truncated).

    In place: each code byte after the first becomes the 0x00 it stands for (or is removed after a 0xFF
    code, which stands for none), and the first is dropped; only the code bytes are visited."""
    if 0 in data:
        return None
    out = bytearray(data)
    n = len(out)
    i = 0
    prev = 0
    removed: list[int] = []
    while i < n:
        code = out[i]
        if i:
            if prev == 0xFF:
                removed.append(i)
            else:
                out[i] = 0
        prev = code
        i += code
        if i > n:
            return None
    for k in reversed(removed):
        del out[k]
    return bytes(out[1:])


def encode_raw(type_id: int, payload: bytes, seq: int, version: int = PROTOCOL_VERSION) -> bytes:
    """Frame arbitrary header values and payload (for tests and vectors: no checks beyond the byte ranges)."""
    body = bytes((version, type_id, len(payload), seq & 0xFF, seq >> 8)) + payload
    return b"\x00" + cobs_encode(body + frame_check(body)) + b"\x00"


def encode(message: Message) -> bytes:
    """The wire bytes of one message: ``0x00 COBS(header payload check) 0x00`` with the check of
    :func:`frame_check`; seq = ``message.seq``."""
    if not isinstance(message, Message):
        raise ProtocolValueError(f"not a protocol message: {message!r}")
    return encode_raw(message.TYPE, message.pack_payload(), message.seq)


class Encoder:
    """Stamps consecutive sequence numbers (from ``first_seq``, wrapping at 2^16) and encodes."""

    def __init__(self, first_seq: int = 0) -> None:
        self.next_seq = first_seq & 0xFFFF
        self.frames = 0
        self.bytes = 0

    def stamp(self, message: Message) -> Message:
        """The message with the next sequence number (advances the counter)."""
        stamped = message.with_seq(self.next_seq)
        self.next_seq = (self.next_seq + 1) & 0xFFFF
        return stamped

    def encode(self, message: Message) -> bytes:
        frame = encode(self.stamp(message))
        self.frames += 1
        self.bytes += len(frame)
        return frame


@dataclass
class DecoderCounters:
    """What a decoder has seen (SPEC.md §9). Every dropped frame is counted under exactly one error counter.

    bytes_in: all bytes fed. frames: verified messages. crc_errors: CRC mismatch.
    framing_errors: invalid COBS.
    length_errors: frame too short or too long, or a length byte that does not match the bytes received or the
    type's fixed payload length. version_errors: header version differs (frames other than Hello).
    unknown_type: type id not in this protocol version. bytes_dropped: bytes of dropped frames and of noise
    (delimiters not counted). resyncs: dropped chunks, i.e. times the decoder threw bytes away and
    waited for the next delimiter. seq_lost: frames missing according to the sender's sequence numbers.
    """

    bytes_in: int = 0
    frames: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    length_errors: int = 0
    version_errors: int = 0
    unknown_type: int = 0
    bytes_dropped: int = 0
    resyncs: int = 0
    seq_lost: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)  # the fields (ints): dataclasses.asdict's result, without its deep copy


class Decoder:
    """Byte-stream decoder: ``feed(data) -> list[Message]``. Never raises on input; resynchronises at 0x00.

    ``accept_versions``: header versions accepted for every type (Hello is accepted from any version, so a
    mismatch can be reported).

    The frame check is :meth:`_check_len` and :meth:`_check_ok`; a subclass may replace them (and
    ``MAX_ENCODED``) to decode another framing with the same rules, as ``bench/bench_frame_check.py`` does.
    """

    MAX_ENCODED: ClassVar[int] = MAX_ENCODED

    def __init__(self, accept_versions: tuple[int, ...] = (PROTOCOL_VERSION,)) -> None:
        self.counters = DecoderCounters()
        self._accept = frozenset(accept_versions)
        self._buf = bytearray()
        self._overflow = False  # current chunk exceeded MAX_ENCODED: discard up to the next delimiter
        self._last_seq: int | None = None

    def reset(self) -> None:
        """Forget a partial frame and the seq history (e.g. after reopening the device), keep counters."""
        if self._buf:
            self._drop(len(self._buf))
        self._buf.clear()
        self._overflow = False
        self._last_seq = None

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        c = self.counters
        data = bytes(data)
        c.bytes_in += len(data)
        out: list[Message] = []
        parts = data.split(b"\x00")
        # every part but the last is terminated by a delimiter
        last = parts.pop()
        for part in parts:
            if self._overflow:
                c.bytes_dropped += len(part)
                self._overflow = False
                self._buf.clear()
                continue
            if self._buf:
                self._buf += part
                chunk = bytes(self._buf)
                self._buf.clear()
            else:
                chunk = part
            if not chunk:
                continue  # idle delimiters
            if len(chunk) > self.MAX_ENCODED:
                c.length_errors += 1
                self._drop(len(chunk))
                continue
            msg = self._decode_chunk(chunk)
            if msg is not None:
                out.append(msg)
        if last:
            if self._overflow:
                c.bytes_dropped += len(last)
            else:
                self._buf += last
                if len(self._buf) > self.MAX_ENCODED:
                    c.length_errors += 1
                    self._drop(len(self._buf))
                    self._buf.clear()
                    self._overflow = True
        return out

    def _drop(self, n: int) -> None:
        self.counters.bytes_dropped += n
        self.counters.resyncs += 1

    def _decode_chunk(self, chunk: bytes) -> Message | None:
        c = self.counters
        raw = cobs_decode(chunk)
        if raw is None:
            c.framing_errors += 1
            self._drop(len(chunk))
            return None
        if len(raw) < MIN_RAW or len(raw) > self.MAX_ENCODED - 1:
            c.length_errors += 1
            self._drop(len(chunk))
            return None
        n = len(raw)
        n_check = self._check_len(raw)
        if n < HEADER_LEN + n_check:
            c.length_errors += 1
            self._drop(len(chunk))
            return None
        if not self._check_ok(raw, n_check):
            c.crc_errors += 1
            self._drop(len(chunk))
            return None
        version, type_id, length = raw[0], raw[1], raw[2]
        if length != n - HEADER_LEN - n_check:
            c.length_errors += 1
            self._drop(len(chunk))
            return None
        cls = BY_TYPE.get(type_id)
        if version not in self._accept and cls is not Hello:
            c.version_errors += 1
            self._drop(len(chunk))
            return None
        if cls is None:
            c.unknown_type += 1
            self._drop(len(chunk))
            return None
        if length != cls.PAYLOAD_LEN:
            c.length_errors += 1
            self._drop(len(chunk))
            return None
        seq = raw[3] | (raw[4] << 8)
        msg = cls._BUILD(cls.STRUCT.unpack_from(raw, HEADER_LEN), seq)  # length checked above
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFF
            if gap < 0x8000:
                c.seq_lost += gap
            # else: the sender restarted or repeated a number: not a loss
        self._last_seq = seq
        c.frames += 1
        return msg

    @staticmethod
    def _check_len(raw: bytes) -> int:
        """Check bytes of a decoded raw frame (at least MIN_RAW bytes), chosen by its type byte."""
        return check_len(raw[1])

    @staticmethod
    def _check_ok(raw: bytes, n_check: int) -> bool:
        """The frame check over ``raw[:-n_check]`` equals the last ``n_check`` bytes."""
        body = raw[:-n_check]
        if n_check == HELLO_CRC_LEN:
            return crc16(body) == int.from_bytes(raw[-n_check:], "little")
        return crc32c(body) == int.from_bytes(raw[-n_check:], "little")


def decode_frame(frame: bytes) -> Message:
    """Decode exactly one complete frame (for tests and tools); ValueError if it is not one."""
    d = Decoder()
    msgs = d.feed(frame + b"\x00")
    if len(msgs) != 1:
        raise ValueError(f"not exactly one valid frame: {d.counters.as_dict()}")
    return msgs[0]
