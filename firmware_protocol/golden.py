"""Edge-value messages and the golden vectors built from them (``vectors/*.json``; SPEC.md §11).

``python -m firmware_protocol vectors DIR`` rewrites the files; the tests check that the committed files still
match the codec byte for byte and that the C codec agrees with them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from firmware_protocol.codec import (
    MAX_ENCODED,
    Decoder,
    cobs_encode,
    crc16,
    crc32c,
    encode,
    encode_raw,
    frame_check,
)
from firmware_protocol.messages import (
    _RANGES,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Hello,
    Message,
    Telemetry,
    TorqueCommand,
)

VECTOR_DIR = Path(__file__).parent / "vectors"


def _values(cls: type[Message], pick: str) -> dict[str, Any]:
    """Field values at ``pick`` = "min", "max", "zero" or "mixed" (alternating min/max/0/1 per element)."""
    out: dict[str, Any] = {}
    k = 0
    for f in cls.SCHEMA:
        lo, hi = _RANGES[f.code]
        elems = []
        for _ in range(f.count):
            if f.kind == "bool":
                v: Any = pick in ("max", "mixed")
            elif pick == "min":
                v = lo
            elif pick == "max":
                v = hi
            elif pick == "zero":
                v = 0
            else:
                v = (lo, hi, 0, 1, -1 if lo < 0 else 0x5A)[k % 5]
            k += 1
            elems.append(v)
        out[f.name] = tuple(elems) if f.count > 1 else elems[0]
    return out


def edge_messages() -> list[Message]:
    """Every message type at min, max, zero and mixed values, with seq 0, 1, 0x7FFF, 0xFFFF."""
    seqs = (0, 1, 0x7FFF, 0xFFFF)
    out: list[Message] = []
    for cls in MESSAGE_TYPES:
        for i, pick in enumerate(("min", "max", "zero", "mixed")):
            out.append(cls(seq=seqs[i], **_values(cls, pick)))  # type: ignore[call-arg]
    out.append(
        Hello(protocol_version=PROTOCOL_VERSION, firmware_id=0x1234ABCD, schema_hash=SCHEMA_HASH, seq=42)
    )
    out.append(TorqueCommand(torque_mnm=(2000, -2000, 1500, -1500), enable=True, seq=258))
    out.append(
        Telemetry(
            mcu_time_us=0xFFFF_FFF0,
            encoder_counts=(1320, -1560, 0x7FFF_FFFF, -0x8000_0000),
            gyro_raw=(131, -131, 0),
            accel_raw=(0, 0, 16384),
            status=0b111,
            faults=0,
            last_cmd_seq=258,
            seq=0x1234,
        )
    )
    return out


def _hex(b: bytes) -> str:
    return b.hex()


def build_vectors() -> dict[str, Any]:
    """The contents of every vector file, by file name."""
    messages = [{"message": m.to_json(), "frame_hex": _hex(encode(m))} for m in edge_messages()]

    good_t = encode(edge_messages()[-1])
    good_c = encode(edge_messages()[-2])
    body = good_t[1:-1]
    flipped = bytearray(good_t)
    flipped[10] ^= 0x01
    raw_bad_crc = bytes((PROTOCOL_VERSION, 0x10, 0x09, 0x05, 0x00)) + bytes(9)
    bad_check = bytearray(frame_check(raw_bad_crc))
    bad_check[0] ^= 0x01
    bad_crc_frame = b"\x00" + cobs_encode(raw_bad_crc + bytes(bad_check)) + b"\x00"
    # a TorqueCommand and a Hello framed as in protocol version 1 (CRC-16 on every frame)
    v1_body = bytes((1, 0x10, 0x09, 0x06, 0x00)) + bytes(9)
    v1_torque = b"\x00" + cobs_encode(v1_body + crc16(v1_body).to_bytes(2, "little")) + b"\x00"
    hello_body = bytes((PROTOCOL_VERSION, Hello.TYPE, 9, 8, 0)) + bytes([PROTOCOL_VERSION]) + bytes(8)
    hello_crc32c = b"\x00" + cobs_encode(hello_body + crc32c(hello_body).to_bytes(4, "little")) + b"\x00"

    def case(name: str, stream: bytes, note: str) -> dict[str, Any]:
        d = Decoder()
        msgs = d.feed(stream)
        return {
            "name": name,
            "note": note,
            "stream_hex": _hex(stream),
            "messages": [m.to_json() for m in msgs],
            "counters": d.counters.as_dict(),
        }

    streams = [
        case("two_frames", good_c + good_t, "back to back: both decode"),
        case("idle_delimiters", b"\x00" * 5 + good_c + b"\x00" * 3, "extra 0x00 are idle fill, not errors"),
        case(
            "missing_leading_delimiter", good_c[1:] + good_t, "the first frame decodes from the stream start"
        ),
        case(
            "noise_then_frame",
            bytes([0x55, 0xAA, 0x7E, 0xFF, 0x01]) + good_t,
            "noise is dropped, frame decodes",
        ),
        case("bit_flip", bytes(flipped) + good_c, "one flipped bit: CRC error, the next frame decodes"),
        case("bad_crc", bad_crc_frame + good_c, "valid COBS, wrong CRC-32C"),
        case(
            "v1_frame_check",
            v1_torque + good_c,
            "a TorqueCommand with the CRC-16 of protocol version 1 fails the CRC-32C check",
        ),
        case(
            "hello_with_crc32c",
            hello_crc32c + good_c,
            "a Hello is checked with CRC-16 (frozen): one with a CRC-32C fails the check",
        ),
        case(
            "lost_byte",
            good_t[:20] + good_t[21:] + good_c,
            "a byte lost inside a frame costs that frame only",
        ),
        case("truncated", good_t[:25] + good_c, "a frame cut short and followed by a delimiter"),
        case(
            "split_delimiter", good_t[:30] + b"\x00" + good_t[30:] + good_c, "a 0x00 inside a frame splits it"
        ),
        case("cobs_invalid", b"\x00\x09\x01\x02\x00" + good_c, "a code byte pointing past the delimiter"),
        case("too_short", b"\x00\x03\x01\x10\x00" + good_c, "fewer than 7 bytes after COBS"),
        case(
            "oversize",
            b"\x00" + b"\x01" * (MAX_ENCODED + 40) + good_c,
            "longer than 72 bytes without delimiter",
        ),
        case(
            "wrong_version",
            encode_raw(0x10, bytes(9), 5, version=PROTOCOL_VERSION + 1) + good_c,
            "a frame of another protocol version is dropped (Hello excepted)",
        ),
        case(
            "hello_other_version",
            encode_raw(Hello.TYPE, bytes([1]) + bytes(8), 7, version=1),
            "a Hello from another version (here 1, CRC-16 as every Hello) is decoded so the mismatch can be "
            "reported",
        ),
        case("unknown_type", encode_raw(0x7F, b"\x01\x02", 1) + good_c, "an unknown type id"),
        case(
            "length_mismatch_type",
            encode_raw(TorqueCommand.TYPE, bytes(8), 3) + good_c,
            "a TorqueCommand with 8 payload bytes instead of 9",
        ),
        case(
            "length_byte_wrong",
            _frame_with_len_byte(good_c, 10) + good_t,
            "the length byte does not match the bytes received",
        ),
        case(
            "seq_gap",
            encode(TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=False, seq=10))
            + encode(TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=False, seq=13)),
            "seq 10 then 13: two frames counted lost",
        ),
        case(
            "reserved_bits",
            encode_raw(TorqueCommand.TYPE, bytes(8) + b"\xfe", 4),
            "reserved bits of enable are ignored: enable = bit 0 = false",
        ),
    ]
    return {
        "messages.json": {
            "description": "Every message type at edge values. frame_hex: the exact wire bytes including "
            "both 0x00 delimiters. Encoders must produce them; decoders must return the message.",
            "protocol_version": PROTOCOL_VERSION,
            "schema_hash": SCHEMA_HASH,
            "vectors": messages,
        },
        "streams.json": {
            "description": "Byte streams (valid and corrupted): a decoder fed stream_hex in one piece must "
            "return exactly `messages` and end with `counters`.",
            "cases": streams,
        },
        "crc.json": {
            "description": "Check values: `cases` CRC-16/CCITT-FALSE (the check of Hello frames), "
            "`crc32c_cases` CRC-32C (the check of every other frame).",
            "cases": [
                {"data_hex": b"123456789".hex(), "crc": 0x29B1},
                {"data_hex": "", "crc": 0xFFFF},
                {"data_hex": body.hex(), "crc": crc16(body), "note": "a COBS-encoded Telemetry (just bytes)"},
            ],
            "crc32c_cases": [
                {"data_hex": b"123456789".hex(), "crc": crc32c(b"123456789")},
                {"data_hex": "", "crc": crc32c(b"")},
                {"data_hex": "00" * 32, "crc": crc32c(bytes(32))},
                {"data_hex": "ff" * 32, "crc": crc32c(b"\xff" * 32)},
                {
                    "data_hex": body.hex(),
                    "crc": crc32c(body),
                    "note": "a COBS-encoded Telemetry (just bytes)",
                },
            ],
        },
    }


def _frame_with_len_byte(frame: bytes, length: int) -> bytes:
    from firmware_protocol.codec import cobs_decode

    raw = bytearray(cobs_decode(frame[1:-1]) or b"")
    n_check = len(frame_check(bytes(raw[:5])))
    raw[2] = length
    body = bytes(raw[:-n_check])
    return b"\x00" + cobs_encode(body + frame_check(body)) + b"\x00"


def write_vectors(directory: Path = VECTOR_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, content in build_vectors().items():
        p = directory / name
        p.write_text(json.dumps(content, indent=1) + "\n")
        paths.append(p)
    return paths
