"""The Python codec: round trips at edge values, splits, noise, bit errors, misuse (SPEC.md)."""

from __future__ import annotations

import itertools
import json
import random
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import codec
from firmware_protocol.codec import check_len, crc32c, crc32c_python
from firmware_protocol.golden import VECTOR_DIR, build_vectors, edge_messages

EDGE = edge_messages()
STREAM = b"".join(fp.encode(m) for m in EDGE)


def test_crc_check_value() -> None:
    assert fp.crc16(b"123456789") == 0x29B1
    assert fp.crc16(b"") == 0xFFFF
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(b"") == 0
    assert crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(b"6789", crc32c(b"12345")) == 0xE3069283


def _crc32c_bytewise(data: bytes) -> int:
    """The reference: the byte loop of the table-driven CRC-32C (what the codec had before slicing-by-8)."""
    c = 0xFFFF_FFFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = (c >> 1) ^ (0x82F63B78 if c & 1 else 0)
    return c ^ 0xFFFF_FFFF


def _cobs_decode_blockwise(data: bytes) -> bytes | None:
    """The reference: COBS decoded block by block (what the codec had before the in-place decoder)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0 or i + code > n or 0 in data[i + 1 : i + code]:
            return None
        out += data[i + 1 : i + code]
        i += code
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _cobs_encode_windowed(data: bytes) -> bytes:
    """The reference: COBS encoded by 254-byte search windows (what the codec had before split runs)."""
    out = bytearray()
    start, n = 0, len(data)
    while True:
        end = data.find(0, start, min(n, start + 254))
        if end < 0:
            end = min(n, start + 254)
            block = data[start:end]
            if len(block) == 254:
                out += b"\xff" + block
                start = end
                if start == n:
                    return bytes(out)
                continue
            return bytes(out + bytes((len(block) + 1,)) + block)
        out += bytes((end - start + 1,)) + data[start:end]
        start = end + 1


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(max_size=800),
        st.lists(st.sampled_from([0, 1, 0x11]), max_size=800).map(bytes),
        st.tuples(st.sampled_from([253, 254, 255, 508]), st.sampled_from([b"", b"\x00", b"\x00\x05"])).map(
            lambda t: b"\x07" * t[0] + t[1]
        ),
    )
)
def test_cobs_encode_equals_the_windowed_reference(data: bytes) -> None:
    assert fp.cobs_encode(data) == _cobs_encode_windowed(data)
    assert fp.cobs_decode(fp.cobs_encode(data)) == data


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300), st.integers(0, 0xFFFF_FFFF))
def test_crc32c_equals_the_bytewise_reference(data: bytes, start: int) -> None:
    for crc in (crc32c, crc32c_python):  # the one the codec runs (C, installed here) and the fallback
        assert crc(data) == _crc32c_bytewise(data)
        assert crc(data[5:], crc(data[:5])) == _crc32c_bytewise(data)
        assert crc(bytearray(data), start) == crc(memoryview(data), start) == crc32c_python(data, start)


def test_crc32c_runs_the_c_extension_where_the_runtime_dependencies_are_installed() -> None:
    """google-crc32c is a runtime dependency: an environment installed from pyproject.toml (CI's, the
    robots') computes the frame check in C, not in the Python fallback that is 20-70x slower a frame."""
    assert codec.CRC32C_IMPLEMENTATION == "google-crc32c"


def _python(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter (what it imports is its own), from the tests' directory."""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parent
    )


def test_the_codec_falls_back_to_its_own_crc32c_without_the_c_extension() -> None:
    """Without google-crc32c (its extension blocked from importing) the package still imports, with the
    standard library only, computes the same checks, and says which CRC it runs (no warning printed)."""
    code = (
        "import sys; sys.modules['google_crc32c.cext'] = None;"
        "import warnings; warnings.simplefilter('error');"
        "import firmware_protocol as fp; from firmware_protocol import codec;"
        "m = fp.TorqueCommand(torque_mnm=(1, -2, 3, -4), enable=True);"
        "assert fp.Decoder().feed(fp.encode(m)) == [m];"
        "print(codec.CRC32C_IMPLEMENTATION, hex(codec.crc32c(b'123456789')))"
    )
    r = _python(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["python", "0xe3069283"]


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(max_size=600),
        st.lists(st.sampled_from([0, 1, 2, 3, 0xFE, 0xFF, 0x11]), max_size=600).map(bytes),
        st.binary(max_size=600).map(lambda b: fp.cobs_encode(b)),
        st.binary(min_size=250, max_size=600).map(lambda b: fp.cobs_encode(b.replace(b"\x00", b"\x01"))),
    )
)
def test_cobs_decode_equals_the_blockwise_reference(data: bytes) -> None:
    """Valid and invalid COBS alike (a 0x00, a truncated block, 0xFF codes): the same bytes or None."""
    assert fp.cobs_decode(data) == _cobs_decode_blockwise(data)


def test_cobs_round_trip_and_no_zero() -> None:
    rng = random.Random(1)
    for n in [*range(0, 600, 7), 253, 254, 255, 508]:
        data = bytes(rng.choice((0, 0, 1, 0xFF, rng.randrange(256))) for _ in range(n))
        enc = fp.cobs_encode(data)
        assert 0 not in enc
        assert fp.cobs_decode(enc) == data
        assert len(enc) <= n + 1 + n // 254
    assert fp.cobs_encode(b"") == b"\x01"
    assert fp.cobs_encode(b"\x00") == b"\x01\x01"
    assert fp.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert fp.cobs_decode(b"\x05\x01") is None


def test_every_type_has_edge_vectors_and_distinct_ids() -> None:
    assert {type(m) for m in EDGE} == set(fp.MESSAGE_TYPES)
    assert len(fp.BY_TYPE) == len(fp.MESSAGE_TYPES)
    for cls in fp.MESSAGE_TYPES:
        assert cls.PAYLOAD_LEN <= fp.MAX_PAYLOAD


@pytest.mark.parametrize("msg", EDGE, ids=lambda m: f"{type(m).__name__}-{m.seq}")
def test_round_trip_edge(msg: fp.Message) -> None:
    frame = fp.encode(msg)
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    assert len(frame) == msg.PAYLOAD_LEN + 5 + check_len(msg.TYPE) + 3  # header, check, COBS, delimiters
    assert len(frame) == msg.PAYLOAD_LEN + (10 if isinstance(msg, fp.Hello) else 12)
    assert len(frame) <= fp.MAX_ENCODED + 2
    assert fp.decode_frame(frame) == msg
    assert fp.message_from_json(json.loads(json.dumps(msg.to_json()))) == msg


def _check_stream(chunks: list[bytes]) -> None:
    d = fp.Decoder()
    out: list[fp.Message] = []
    for c in chunks:
        out += d.feed(c)
    assert out == EDGE
    assert d.counters.frames == len(EDGE)
    assert d.counters.bytes_dropped == 0 and d.counters.resyncs == 0
    assert d.counters.bytes_in == len(STREAM)


def test_stream_whole_byte_at_a_time_and_random_splits() -> None:
    _check_stream([STREAM])
    _check_stream([STREAM[i : i + 1] for i in range(len(STREAM))])
    rng = random.Random(7)
    for _ in range(50):
        cuts = sorted(rng.sample(range(1, len(STREAM)), rng.randrange(1, 40)))
        _check_stream([STREAM[a:b] for a, b in itertools.pairwise([0, *cuts, len(STREAM)])])


@settings(deadline=None)
@given(st.lists(st.integers(1, len(STREAM) - 1), max_size=60))
def test_hypothesis_splits(cuts: list[int]) -> None:
    cuts = sorted(set(cuts))
    _check_stream([STREAM[a:b] for a, b in itertools.pairwise([0, *cuts, len(STREAM)])])


_noise_byte = st.one_of(
    st.just(0),
    st.just(1),
    st.just(fp.PROTOCOL_VERSION),
    st.sampled_from([0x10, 0x20, 0x01, 0x26, 0x09, 0xFF]),
    st.integers(0, 255),
)
noise = st.lists(_noise_byte, max_size=400).map(bytes)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(noise, st.lists(st.integers(1, 399), max_size=10))
def test_noise_never_raises(data: bytes, cuts: list[int]) -> None:
    d = fp.Decoder()
    cuts = sorted({c for c in cuts if c < len(data)})
    for a, b in itertools.pairwise([0, *cuts, len(data)]):
        for m in d.feed(data[a:b]):
            assert isinstance(m, fp.Message)
    c = d.counters
    assert c.bytes_in == len(data)
    assert c.bytes_dropped <= len(data)


@settings(max_examples=400, deadline=None)
@given(noise, st.sampled_from(EDGE))
def test_valid_frame_after_any_garbage(garbage: bytes, msg: fp.Message) -> None:
    d = fp.Decoder()
    out = d.feed(garbage + fp.encode(msg))
    assert out and out[-1] == msg
    # and a partial frame kept over from the garbage never merges with it
    out2 = d.feed(garbage[: len(garbage) // 2])
    out2 += d.feed(fp.encode(msg))
    assert out2 and out2[-1] == msg


def _flip(frame: bytes, bits: tuple[int, ...]) -> bytes:
    b = bytearray(frame)
    for bit in bits:
        b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


def _assert_detected(frame: bytes, bits: tuple[int, ...], msg: fp.Message) -> None:
    d = fp.Decoder()
    out = d.feed(_flip(frame, bits))
    assert out == [], f"undetected error at bits {bits}: {out}"


BIT_TARGETS = [
    EDGE[-1],
    EDGE[-2],
    next(m for m in EDGE if isinstance(m, fp.Arm)),
    next(m for m in EDGE if isinstance(m, fp.McuStats) and m.seq == 0xFFFF),
]


@pytest.mark.parametrize("msg", BIT_TARGETS, ids=lambda m: type(m).__name__)
def test_every_one_and_two_bit_error_detected(msg: fp.Message) -> None:
    frame = fp.encode(msg)
    nbits = len(frame) * 8
    for bits in itertools.chain(
        itertools.combinations(range(nbits), 1), itertools.combinations(range(nbits), 2)
    ):
        _assert_detected(frame, bits, msg)


@settings(max_examples=3000, deadline=None)
@given(st.sampled_from(EDGE), st.data())
def test_three_bit_errors_detected(msg: fp.Message, data: st.DataObject) -> None:
    frame = fp.encode(msg)
    bits = tuple(data.draw(st.lists(st.integers(0, len(frame) * 8 - 1), min_size=3, max_size=3, unique=True)))
    _assert_detected(frame, bits, msg)


def test_three_bit_errors_in_payload_exhaustive_sample() -> None:
    # all 3-bit patterns inside the first 12 bytes of a TorqueCommand frame (header, code bytes, torques)
    msg = EDGE[-2]
    frame = fp.encode(msg)
    for bits in itertools.combinations(range(12 * 8), 3):
        _assert_detected(frame, bits, msg)


# Worst cases on the wire: many zero bytes, so many COBS code bytes, whose corruption moves the implied zeros
WIRE_WORST = [
    fp.TorqueCommand((-32768, -32768, -32768, -32768), True, seq=0x8000),
    fp.Telemetry(0, (-(2**31),) * 4, (-32768,) * 3, (-32768,) * 3, 0, 0, 0, seq=0),  # type: ignore[arg-type]
]
# 3-bit errors (bit = 8 * byte + bit in byte, byte 0 the leading 0x00) that protocol version 1 (CRC-16) let
# through on the wire frame of WIRE_WORST[0]: each delivered another valid TorqueCommand, with torques
# (-24574, -32702, -32768, -32768), (-32768, -24574, -32702, -32768) and (-32768, -32766, -32766, -32768).
# Found exhaustively by bench/bench_frame_check.py: 3 of the frame's 573 800 3-bit patterns.
V1_UNDETECTED_3BIT = [(42, 69, 78), (58, 85, 94), (58, 125, 129)]


def _stream_of_corruptions(frame: bytes, patterns: list[tuple[int, ...]]) -> list[fp.Message]:
    """The corrupted copies, each after a clean 0x00 (the closing delimiter of a previous frame on the line),
    decoded as one byte stream in 4 KiB reads: the decoder cuts them out at 0x00 as on the line."""
    stream = b"".join(b"\x00" + _flip(frame, bits) for bits in patterns) + b"\x00" + frame
    d = fp.Decoder()
    out: list[fp.Message] = []
    for i in range(0, len(stream), 4096):
        out += d.feed(stream[i : i + 4096])
    return out


@pytest.mark.parametrize("msg", WIRE_WORST, ids=lambda m: type(m).__name__)
def test_wire_bit_errors_never_deliver_another_frame(msg: fp.Message) -> None:
    # every 1- and 2-bit error of the wire frame (delimiters included), 4000 random 3-bit errors, and the
    # 3-bit errors version 1 missed: the decoder delivers the sent message or nothing, never another one
    frame = fp.encode(msg)
    nbits = len(frame) * 8
    rng = random.Random(10)
    patterns: list[tuple[int, ...]] = [
        *itertools.combinations(range(nbits), 1),
        *itertools.combinations(range(nbits), 2),
        *(tuple(rng.sample(range(nbits), 3)) for _ in range(4000)),
    ]
    if isinstance(msg, fp.TorqueCommand):
        patterns += V1_UNDETECTED_3BIT
    out = _stream_of_corruptions(frame, patterns)
    assert out[-1:] == [msg]  # the clean frame at the end
    wrong = [m for m in out if m != msg]
    assert not wrong, f"{len(wrong)} other frames delivered, e.g. {wrong[0]}"


def test_counters_classify_drops() -> None:
    vec = build_vectors()["streams.json"]["cases"]
    for case in vec:
        d = fp.Decoder()
        out = d.feed(bytes.fromhex(case["stream_hex"]))
        assert [m.to_json() for m in out] == case["messages"], case["name"]
        assert d.counters.as_dict() == case["counters"], case["name"]
    by = {c["name"]: c for c in vec}
    assert by["bit_flip"]["counters"]["crc_errors"] == 1
    assert by["bad_crc"]["counters"]["crc_errors"] == 1
    assert by["cobs_invalid"]["counters"]["framing_errors"] == 1
    assert by["oversize"]["counters"]["length_errors"] == 1
    assert by["wrong_version"]["counters"]["version_errors"] == 1
    assert by["unknown_type"]["counters"]["unknown_type"] == 1
    assert by["length_mismatch_type"]["counters"]["length_errors"] == 1
    assert by["length_byte_wrong"]["counters"]["length_errors"] == 1
    assert by["seq_gap"]["counters"]["seq_lost"] == 2
    assert by["hello_other_version"]["messages"][0]["protocol_version"] == 1 != fp.PROTOCOL_VERSION
    assert by["v1_frame_check"]["counters"]["crc_errors"] == 1
    assert by["hello_with_crc32c"]["counters"]["crc_errors"] == 1
    assert len(by["v1_frame_check"]["messages"]) == len(by["hello_with_crc32c"]["messages"]) == 1
    assert by["reserved_bits"]["messages"][0]["enable"] is False
    assert len(by["lost_byte"]["messages"]) == 1 and len(by["two_frames"]["messages"]) == 2


def test_committed_vectors_match_codec() -> None:
    for name, content in build_vectors().items():
        committed = json.loads((VECTOR_DIR / name).read_text())
        assert committed == json.loads(json.dumps(content)), (
            f"{name} is stale: python -m firmware_protocol vectors"
        )
    for v in json.loads((VECTOR_DIR / "messages.json").read_text())["vectors"]:
        msg = fp.message_from_json(v["message"])
        assert fp.encode(msg).hex() == v["frame_hex"]
        assert fp.decode_frame(bytes.fromhex(v["frame_hex"])) == msg


def test_misuse_raises_protocol_value_error() -> None:
    bad = [
        lambda: fp.TorqueCommand(torque_mnm=(0, 0, 0, 40000), enable=True),
        lambda: fp.TorqueCommand(torque_mnm=(0, 0, 0), enable=True),  # type: ignore[arg-type]
        lambda: fp.TorqueCommand(torque_mnm=(0, 0, 0, 0), enable=1),  # type: ignore[arg-type]
        lambda: fp.TorqueCommand(torque_mnm=(0, 0, 0, 0.5), enable=True),  # type: ignore[arg-type]
        lambda: fp.TorqueCommand.from_nm((0, 0, 0, float("nan")), True),
        lambda: fp.TorqueCommand.from_nm((0, 0, 0, 33.0), True),
        lambda: fp.Telemetry(-1, (0, 0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0),
        lambda: fp.Config(watchdog_ms=70000, torque_limit_mnm=0, telemetry_hz=1),
        lambda: fp.Arm(seq=1 << 16),
        lambda: fp.Ping(host_time_us=True),  # type: ignore[arg-type]
        lambda: fp.encode("hello"),  # type: ignore[arg-type]
        lambda: fp.message_from_json({"type": "Nope"}),
        lambda: fp.message_from_json({"type": "Arm", "extra": 1}),
        lambda: fp.message_from_json({"type": "Ping"}),
        lambda: fp.message_from_json([1]),
    ]
    for f in bad:
        with pytest.raises(fp.ProtocolValueError):
            f()
    assert issubclass(fp.ProtocolValueError, ValueError)


def test_the_generated_packers_and_builders_match_the_schema() -> None:
    """Each type's pack and build are written out from its schema once: they must do what a loop over the
    schema does (values in order, tuples whole, a bool as bit 0), and a copy must equal the message."""
    for msg in EDGE:
        values: list[object] = []
        for f in msg.SCHEMA:
            v = getattr(msg, f.name)
            values += list(v) if f.count > 1 else [int(v) if f.kind == "bool" else v]
        assert msg.pack_payload() == msg.STRUCT.pack(*values)
        back = type(msg).unpack_payload(msg.pack_payload(), msg.seq)
        assert back == msg and type(back) is type(msg)
        again = msg.with_seq(7)
        assert again.seq == 7 and again == type(msg)(**{**vars(msg), "seq": 7})
    t = fp.Telemetry(1, (0, -1, 2, -3), (4, 5, 6), (7, 8, 9), 0x0102, 3, 4, seq=5)
    raw = fp.Telemetry.unpack_payload(t.pack_payload(), 5)
    assert isinstance(raw.encoder_counts, tuple) and raw == t  # type: ignore[attr-defined]
    flag = fp.TorqueCommand.unpack_payload(b"\x00" * 8 + b"\x03", 0)
    assert flag.enable is True  # type: ignore[attr-defined]  # reserved bits ignored: bit 0 only
    with pytest.raises(fp.ProtocolValueError):
        fp.Arm().with_seq(-1)


def test_torque_scaling_and_config_in_spec() -> None:
    t = fp.TorqueCommand.from_nm((1.2344, -0.0005, 32.767, -32.768), True)
    assert t.torque_mnm == (1234, 0, 32767, -32768)
    assert t.torques_nm == (1.234, 0.0, 32.767, -32.768)
    assert fp.Config(100, 2000, 200).in_spec()
    assert not fp.Config(5, 2000, 200).in_spec()
    assert not fp.Config(100, 2000, 0).in_spec()
    assert not fp.Config(100, 40000, 200).in_spec()


def test_encoder_stamps_and_wraps() -> None:
    enc = fp.Encoder(first_seq=0xFFFE)
    d = fp.Decoder()
    out = d.feed(b"".join(enc.encode(fp.Arm()) for _ in range(4)))
    assert [m.seq for m in out] == [0xFFFE, 0xFFFF, 0, 1]
    assert d.counters.seq_lost == 0
    assert enc.frames == 4 and enc.bytes == 48


def test_decoder_reset_drops_partial() -> None:
    d = fp.Decoder()
    frame = fp.encode(EDGE[-1])
    assert d.feed(frame[:20]) == []
    d.reset()
    assert d.feed(frame[20:]) == []
    assert d.feed(frame) == [EDGE[-1]]
    assert d.counters.resyncs >= 1


def test_schema_hash_is_crc32_of_schema_text() -> None:
    import zlib

    assert zlib.crc32(fp.schema_text().encode()) == fp.SCHEMA_HASH
    assert "0x20 Telemetry mcu_time_us:I1 encoder_counts:i4" in fp.schema_text()


def test_package_imports_no_io_modules() -> None:
    code = (
        "import sys, firmware_protocol, firmware_protocol.golden, firmware_protocol.mcu;"
        "import firmware_protocol.__main__;"
        "bad=[m for m in ('asyncio','serial','onboard','hil_mock') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = _python(code)
    assert r.returncode == 0, r.stdout + r.stderr


def _crc_min_undetected_weight(data_len: int, crc: Callable[[bytes], int], width: int) -> int:
    """Smallest number of bit errors in a raw frame of data_len bytes + its check that the check cannot
    detect, or 5 if there is none of 4 bits or fewer.

    By linearity, an error pattern e is undetected iff the CRC's change for e_data equals e_crc; so with s(p)
    the syndrome of a single error at bit p, weight w is undetected iff w syndromes XOR to zero."""
    zero = crc(bytes(data_len))
    syn = []
    for p in range(data_len * 8):
        e = bytearray(data_len)
        e[p // 8] = 0x80 >> (p % 8)
        syn.append(crc(bytes(e)) ^ zero)
    syn += [1 << b for b in range(width)]
    if 0 in syn:
        return 1
    if len(set(syn)) < len(syn):
        return 2
    single = set(syn)
    pairs: set[int] = set()
    weight4 = False
    for i, j in itertools.combinations(range(len(syn)), 2):
        x = syn[i] ^ syn[j]
        if x in single:  # s_i ^ s_j == s_k with k distinct (x != s_i, s_j since no syndrome is 0)
            return 3
        weight4 = weight4 or x in pairs
        pairs.add(x)
    return 4 if weight4 else 5


def test_crc_hamming_distance_on_the_raw_frame() -> None:
    # Before COBS only (on the wire see the tests above and bench/bench_frame_check.py). CRC-32C: header (5)
    # + the shortest and the longest payload of this protocol, and MAX_PAYLOAD: no error of 4 bits or fewer
    # is undetected (HD >= 5; 6 at these lengths, SPEC.md §3.1). CRC-16 of a Hello frame: HD 4.
    longest = max(c.PAYLOAD_LEN for c in fp.MESSAGE_TYPES)
    for data_len in (5, 5 + 9, 5 + longest, 5 + fp.MAX_PAYLOAD):
        assert _crc_min_undetected_weight(data_len, crc32c, 32) == 5, data_len
    assert _crc_min_undetected_weight(5 + fp.Hello.PAYLOAD_LEN, fp.crc16, 16) == 4
