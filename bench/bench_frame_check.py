"""Undetected-frame rate of the wire framing at bit error rates 1e-4 .. 1e-7 (prints numbers; not a test).

    python bench/bench_frame_check.py [--quick] [--seed N]

An *undetected frame* is a sent frame whose wire bytes, corrupted by bit errors, make the receiver deliver a
valid message that differs from the one sent. Three framings are compared, each with the real Python codec
(``firmware_protocol.codec``: COBS, the decoder's chunking at 0x00 and its checks in the order of SPEC.md
§4.1; only the frame check differs):

- ``v1 CRC-16``: protocol version 1 as it was: CRC-16/CCITT-FALSE over header + payload on every frame;
- ``CRC-32C``: protocol version 2 (``fp.encode``/``fp.Decoder`` as they are now): CRC-32C over header +
  payload, Hello frames keep CRC-16;
- ``v1 + wire CRC-16``: version 1 plus a second CRC-16 computed over the COBS-encoded bytes, sent after them
  as 3 bytes with bit 7 set (7 + 7 + 2 bits) so that they contain no 0x00.

Method. For every representative wire frame (both 0x00 delimiters included, n = 8 * bytes bits) and every
k, the fraction f_k of k-bit error patterns that give an undetected frame is counted: exhaustively for k <= 3
(k = 3 sampled in --quick), sampled for k = 4 .. K. Each pattern is first classified by a vectorised (numpy)
model of the decoder (split at 0x00, COBS, length, check, version, type, length per type); every pattern the
model lets through is then fed to the real decoder (the corrupted frame between two clean frames, as on the
line) which decides, and a random sample of all patterns is fed to the real decoder as well to check that
the model lets nothing through that the decoder would deliver. With P(k) = C(n, k) p^k (1-p)^(n-k) the rate
per frame at bit error rate p is sum_k P(k) f_k; the upper bound adds, for sampled k, the 95 % Poisson upper
limit of f_k and, for k > K, P(k > K) in full. A Monte-Carlo run at p = 1e-3 and 1e-4 (streams of the same
frames, real decoder, 4 KiB reads) is compared with the same model frame by frame.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import firmware_protocol as fp
from firmware_protocol import codec

NDArray = Any  # numpy arrays (kept loose: numpy's generic types add nothing here)

# ---- the framings ------------------------------------------------------------------------------------------


def _body(msg: fp.Message, version: int) -> bytes:
    return bytes((version, msg.TYPE, msg.PAYLOAD_LEN, msg.seq & 0xFF, msg.seq >> 8)) + msg.pack_payload()


def encode_v1(msg: fp.Message) -> bytes:
    """Protocol version 1: 0x00 COBS(header payload crc16_le) 0x00."""
    body = _body(msg, 1)
    return b"\x00" + fp.cobs_encode(body + fp.crc16(body).to_bytes(2, "little")) + b"\x00"


class V1Decoder(codec.Decoder):
    """The real decoder with the check of protocol version 1 (CRC-16 on every frame)."""

    MAX_ENCODED = 72

    def __init__(self) -> None:
        super().__init__(accept_versions=(1,))

    @staticmethod
    def _check_len(raw: bytes) -> int:
        return 2

    @staticmethod
    def _check_ok(raw: bytes, n_check: int) -> bool:
        return fp.crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")


def _wire_trailer(cobs: bytes) -> bytes:
    w = fp.crc16(cobs)
    return bytes((0x80 | (w & 0x7F), 0x80 | ((w >> 7) & 0x7F), 0x80 | (w >> 14)))


def encode_wire2(msg: fp.Message) -> bytes:
    """Version 1 plus a CRC-16 of the COBS bytes in 3 zero-free bytes: 0x00 COBS(...) t0 t1 t2 0x00."""
    enc = encode_v1(msg)[1:-1]
    return b"\x00" + enc + _wire_trailer(enc) + b"\x00"


class Wire2Decoder(V1Decoder):
    """Checks the trailer over the COBS bytes, then decodes them as version 1."""

    MAX_ENCODED = 72 + 3

    def _decode_chunk(self, chunk: bytes) -> fp.Message | None:
        if len(chunk) < 4 or chunk[-3:] != _wire_trailer(chunk[:-3]):
            self.counters.crc_errors += 1
            self._drop(len(chunk))
            return None
        return super()._decode_chunk(chunk[:-3])


@dataclass(frozen=True)
class Framing:
    name: str
    encode: Callable[[fp.Message], bytes]
    decoder: Callable[[], codec.Decoder]
    kind: str  # for the numpy model: "v1", "crc32c", "wire2"


FRAMINGS = (
    Framing("v1 CRC-16 (today)", encode_v1, V1Decoder, "v1"),
    Framing("CRC-32C (v2)", fp.encode, fp.Decoder, "crc32c"),
    Framing("v1 + wire CRC-16", encode_wire2, Wire2Decoder, "wire2"),
)


def representative_messages() -> list[tuple[str, fp.Message]]:
    tel_typ = fp.Telemetry(
        mcu_time_us=123_456_789,
        encoder_counts=(1320, -1560, 99_999, -5),
        gyro_raw=(131, -2, 7),
        accel_raw=(10, -20, 16384),
        status=0b10111,
        faults=0,
        last_cmd_seq=258,
        seq=0x1234,
    )
    tel_min = fp.Telemetry(0, (-(2**31),) * 4, (-32768,) * 3, (-32768,) * 3, 0, 0, 0, seq=0)  # type: ignore[arg-type]
    return [
        ("TorqueCommand typical", fp.TorqueCommand((2000, -2000, 1500, -1500), True, seq=258)),
        ("TorqueCommand 4 x -32768", fp.TorqueCommand((-32768,) * 4, True, seq=0x8000)),  # type: ignore[arg-type]
        ("Telemetry typical", tel_typ),
        ("Telemetry min values", tel_min),
        ("Hello", fp.Hello(fp.PROTOCOL_VERSION, 0x1234ABCD, fp.SCHEMA_HASH, seq=0)),
    ]


# ---- the vectorised model of the decoder -------------------------------------------------------------------


def _crc16_table() -> NDArray:
    t = np.zeros(256, dtype=np.uint32)
    for n in range(256):
        c = n << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        t[n] = c & 0xFFFF
    return t


T16 = _crc16_table()
T32 = np.array(codec._CRC32C_TABLE, dtype=np.uint32)
PLEN = np.full(256, -1, dtype=np.int64)
for _cls in fp.MESSAGE_TYPES:
    PLEN[_cls.TYPE] = _cls.PAYLOAD_LEN


def _crc16_cols(d: NDArray, n: NDArray) -> NDArray:
    """CRC-16/CCITT-FALSE of column r of d ([bytes, rows]) over its first n[r] bytes."""
    crc = np.full(d.shape[1], 0xFFFF, dtype=np.uint32)
    nmax = int(n.max(initial=0))
    uniform = int(n.min(initial=0)) == nmax
    for i in range(nmax):
        new = ((crc << 8) & 0xFFFF) ^ T16[(crc >> 8) ^ d[i]]
        crc = new if uniform else np.where(i < n, new, crc)
    return crc


def _crc32c_cols(d: NDArray, n: NDArray) -> NDArray:
    crc = np.full(d.shape[1], 0xFFFFFFFF, dtype=np.uint32)
    nmax = int(n.max(initial=0))
    uniform = int(n.min(initial=0)) == nmax
    for i in range(nmax):
        new = T32[(crc ^ d[i]) & 0xFF] ^ (crc >> 8)
        crc = new if uniform else np.where(i < n, new, crc)
    return crc ^ np.uint32(0xFFFFFFFF)


def _le_cols(d: NDArray, start: NDArray, nbytes: int) -> NDArray:
    cols = np.arange(d.shape[1])
    v = np.zeros(d.shape[1], dtype=np.uint32)
    for b in range(nbytes):
        v |= d[np.minimum(start + b, d.shape[0] - 1), cols].astype(np.uint32) << np.uint32(8 * b)
    return v


def _cobs_walk(ch: NDArray, n: NDArray) -> tuple[NDArray, NDArray]:
    """(is_code [bytes, chunks], valid): the code bytes of each chunk, as the C decoder walks them (a code
    byte at j announces the next one at j + code), and whether the last block ends exactly at n."""
    width, m = ch.shape
    is_code = np.zeros((width, m), dtype=bool)
    next_code = np.zeros(m, dtype=np.int64)
    for j in range(width):
        here = (next_code == j) & (j < n)
        is_code[j] = here
        next_code = np.where(here, j + ch[j].astype(np.int64), next_code)
    return is_code, next_code == n


def _code_positions(chunk: bytes) -> list[int]:
    pos, j = [], 0
    while j < len(chunk):
        pos.append(j)
        j += chunk[j]
    return pos


def _chunks_valid(ch: NDArray, n: NDArray, kind: str, ref: bytes | None = None) -> NDArray:
    """Would the decoder deliver the chunk in column r of ch ([bytes, chunks], first n[r] bytes, no 0x00)?
    The model of SPEC.md §4.1 steps 1-8 for the framing ``kind``. ``ref``: the uncorrupted chunk, if every
    column is a corruption of it with the same length (then a column whose code bytes are unchanged has
    the same COBS structure, and only the others are walked)."""
    width, m = ch.shape
    valid = (n >= 1) & (n <= (75 if kind == "wire2" else 74 if kind == "crc32c" else 72))
    if kind == "wire2":
        t0, t1, t2 = (_le_cols(ch, n - 3 + i, 1) for i in range(3))
        w = (t0 & 0x7F) | ((t1 & 0x7F) << 7) | ((t2 & 0x7F) << 14)
        n = n - 3
        valid &= (n >= 1) & ((t0 & t1 & t2 & 0x80) != 0)
        sel = np.nonzero(valid)[0]
        valid[sel] &= w[sel] == _crc16_cols(ch[:, sel], n[sel])
    # COBS
    if ref is None:
        is_code, cobs_ok = _cobs_walk(ch, n)
        valid &= cobs_ok
    else:
        inner = ref[:-3] if kind == "wire2" else ref
        cp = _code_positions(inner)
        same = (ch[cp] == np.frombuffer(inner, dtype=np.uint8)[cp][:, None]).all(axis=0)
        is_code = np.zeros((width, m), dtype=bool)
        is_code[np.ix_(np.array(cp), np.nonzero(same)[0])] = True
        todo = np.nonzero(~same)[0]
        if len(todo):
            ic, ok_ = _cobs_walk(ch[:, todo], n[todo])
            is_code[:, todo] = ic
            valid[todo] &= ok_
    # raw = chunk[1:] with each code byte (an implied 0x00) replaced by 0; length n - 1
    sel = np.nonzero(valid)[0]
    raw = np.where(is_code[1:, sel], 0, ch[1:, sel]).astype(np.uint8)
    rl = n[sel] - 1
    ok = rl >= 7
    typ = raw[1]
    clen = np.where(typ == fp.Hello.TYPE, 2, 4) if kind == "crc32c" else np.full(len(sel), 2)
    ok &= rl >= 5 + clen
    body_n = np.where(ok, rl - clen, 0)
    stored = _le_cols(raw, body_n, 4)
    good = np.zeros(len(sel), dtype=bool)
    for c, fn in ((2, _crc16_cols), (4, _crc32c_cols)):
        s2 = np.nonzero(ok & (clen == c))[0]
        if len(s2):
            mask = 0xFFFF if c == 2 else 0xFFFFFFFF
            good[s2] = fn(raw[:, s2], body_n[s2]) == (stored[s2] & mask)
    ok &= good
    ok &= raw[2].astype(np.int64) == rl - 5 - clen
    version_ok = raw[0] == (fp.PROTOCOL_VERSION if kind == "crc32c" else 1)
    ok &= version_ok | (typ == fp.Hello.TYPE)
    plen = PLEN[typ]
    ok &= (plen >= 0) & (plen == raw[2])
    out = np.zeros(m, dtype=bool)
    out[sel[ok]] = True
    return out


def model_delivers(frames: NDArray, kind: str, clean: bytes | None = None) -> NDArray:
    """For each corrupted wire frame (row; both of its delimiters included, clean delimiters of the
    neighbouring frames around it), whether any chunk the decoder cuts from it would be delivered.
    ``clean``: the uncorrupted frame (a shortcut, see :func:`_chunks_valid`)."""
    ref = clean[1:-1] if clean is not None else None
    b, w = frames.shape
    out = np.zeros(b, dtype=bool)
    # most rows: both delimiters intact and no 0x00 inside, one chunk of w - 2 bytes
    simple = (frames[:, 0] == 0) & (frames[:, -1] == 0) & (frames[:, 1:-1] != 0).all(axis=1)
    rs = np.nonzero(simple)[0]
    if len(rs):
        ch = np.ascontiguousarray(frames[rs, 1:-1].T)
        out[rs] = _chunks_valid(ch, np.full(len(rs), w - 2), kind, ref)
    rest = np.nonzero(~simple)[0]
    if len(rest) == 0:
        return out
    fr = frames[rest]
    z = fr == 0
    idx = np.where(z, np.arange(w), w)
    next_zero = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
    prev_z = np.ones(fr.shape, dtype=bool)
    prev_z[:, 1:] = z[:, :-1]
    r, c = np.nonzero(~z & prev_z)  # chunk starts
    n = next_zero[r, c] - c
    ch = fr[r[:, None], np.minimum(c[:, None] + np.arange(w), w - 1)]
    ch = np.where(np.arange(w) < n[:, None], ch, 0).astype(np.uint8)
    ok = _chunks_valid(np.ascontiguousarray(ch.T), n, kind)
    out[rest[r[ok]]] = True
    return out


# ---- error patterns ----------------------------------------------------------------------------------------


def exhaustive(nbits: int, k: int, batch: int) -> Iterator[NDArray]:
    """All k-subsets of range(nbits) (k <= 3), in batches of about ``batch`` rows."""
    if k == 1:
        yield np.arange(nbits)[:, None]
        return
    if k == 2:
        i, j = np.triu_indices(nbits, 1)
        for s in range(0, len(i), batch):
            yield np.stack((i[s : s + batch], j[s : s + batch]), axis=1)
        return
    assert k == 3
    acc: list[NDArray] = []
    size = 0
    for a in range(nbits - 2):
        j, l2 = np.triu_indices(nbits - a - 1, 1)
        acc.append(np.stack((np.full(len(j), a), j + a + 1, l2 + a + 1), axis=1))
        size += len(j)
        if size >= batch:
            yield np.concatenate(acc)
            acc, size = [], 0
    if acc:
        yield np.concatenate(acc)


def sampled(nbits: int, k: int, count: int, batch: int, rng: np.random.Generator) -> Iterator[NDArray]:
    """``count`` uniformly random k-subsets of range(nbits) (with replacement between rows)."""
    left = count
    while left > 0:
        m = min(batch, left)
        bits = rng.integers(0, nbits, size=(m, k))
        bits.sort(axis=1)
        dup = (np.diff(bits, axis=1) == 0).any(axis=1)
        while dup.any():
            redo = rng.integers(0, nbits, size=(int(dup.sum()), k))
            redo.sort(axis=1)
            bits[dup] = redo
            dup = (np.diff(bits, axis=1) == 0).any(axis=1)
        left -= m
        yield bits


def corrupt(frame: bytes, bits: NDArray) -> NDArray:
    f = np.frombuffer(frame, dtype=np.uint8)
    out = np.tile(f, (bits.shape[0], 1))
    rows = np.arange(bits.shape[0])
    for col in range(bits.shape[1]):
        out[rows, bits[:, col] >> 3] ^= (1 << (bits[:, col] & 7)).astype(np.uint8)
    return out


def real_outcome(fr: Framing, frame: bytes, corrupted: bytes, msg: fp.Message) -> str:
    """What the real decoder makes of the corrupted frame between two clean copies: "lost", "same" (the
    sent message delivered, e.g. a reserved bit flipped) or "different" (an undetected frame)."""
    d = fr.decoder()
    out = d.feed(frame + corrupted + frame)
    assert out[:1] == [msg] and out[-1:] == [msg], "a neighbouring frame was disturbed"
    middle = out[1:-1]
    if not middle:
        return "lost"
    return "same" if middle == [msg] else "different"


# ---- counting ----------------------------------------------------------------------------------------------


@dataclass
class KCount:
    k: int
    tried: int = 0
    undetected: int = 0
    exhaustive: bool = False
    examples: list[tuple[int, ...]] = field(default_factory=list)


def count_k(
    fr: Framing,
    frame: bytes,
    msg: fp.Message,
    k: int,
    patterns: Iterator[NDArray],
    exhaustive_: bool,
    check_rng: np.random.Generator,
    check_per_batch: int,
    stats: dict[str, int],
) -> KCount:
    kc = KCount(k, exhaustive=exhaustive_)
    for bits in patterns:
        cf = corrupt(frame, bits)
        hit = model_delivers(cf, fr.kind, frame)
        kc.tried += len(bits)
        for r in np.nonzero(hit)[0]:
            outcome = real_outcome(fr, frame, cf[r].tobytes(), msg)
            stats["candidates"] += 1
            if outcome == "different":
                kc.undetected += 1
                if len(kc.examples) < 3:
                    kc.examples.append(tuple(int(x) for x in bits[r]))
            elif outcome == "lost":
                stats["model_false_alarm"] += 1
        # the model must not miss anything the decoder delivers
        for r in check_rng.choice(len(bits), size=min(check_per_batch, len(bits)), replace=False):
            outcome = real_outcome(fr, frame, cf[r].tobytes(), msg)
            stats["checked"] += 1
            if (outcome != "lost") != bool(hit[r]):
                stats["model_mismatch"] += 1
    return kc


def poisson_upper(x: int, conf: float = 0.95) -> float:
    """Upper confidence limit of a Poisson mean after observing x events."""
    lo, hi = 0.0, 10.0 + 10.0 * x
    for _ in range(100):
        mid = (lo + hi) / 2
        cdf = sum(math.exp(-mid) * mid**i / math.factorial(i) for i in range(x + 1))
        lo, hi = (mid, hi) if cdf > 1 - conf else (lo, mid)
    return hi


def p_k(n: int, k: int, p: float) -> float:
    return math.comb(n, k) * p**k * (1 - p) ** (n - k)


def rates(n: int, counts: list[KCount], p: float) -> tuple[float, float]:
    """(estimate, 95 % upper bound) of the undetected-frame rate per frame at bit error rate p."""
    est = up = 0.0
    for kc in counts:
        f = kc.undetected / kc.tried
        pk = p_k(n, kc.k, p)
        est += pk * f
        up += pk * (f if kc.exhaustive else poisson_upper(kc.undetected) / kc.tried)
    kmax = max(kc.k for kc in counts)
    tail = 1.0 - sum(p_k(n, k, p) for k in range(kmax + 1))
    # 1 - sum underflows at small p: bound the tail by its first terms instead
    tail = max(tail, 0.0) if tail > 1e-9 else sum(p_k(n, k, p) for k in range(kmax + 1, kmax + 6))
    return est, up + tail


# ---- Monte-Carlo -------------------------------------------------------------------------------------------


def monte_carlo(
    fr: Framing, msgs: list[fp.Message], p: float, n_frames: int, rng: np.random.Generator
) -> dict[str, float]:
    """A stream of the frames in turn, bits flipped at rate p, decoded in 4 KiB reads by the real decoder;
    the model's verdict on each frame's own error pattern is summed for comparison."""
    frames = [fr.encode(m) for m in msgs]
    seq = [frames[i % len(frames)] for i in range(n_frames)]
    stream = np.frombuffer(b"".join(seq), dtype=np.uint8).copy()
    nbits = stream.size * 8
    nerr = rng.binomial(nbits, p)
    pos = np.unique(rng.integers(0, nbits, size=nerr))
    np.bitwise_xor.at(stream, pos >> 3, (1 << (pos & 7)).astype(np.uint8))
    data = stream.tobytes()
    d = fr.decoder()
    out: list[fp.Message] = []
    for i in range(0, len(data), 4096):
        out += d.feed(data[i : i + 4096])
    sent = set(msgs)
    good = sum(m in sent for m in out)
    different = len(out) - good
    # the model, frame by frame
    starts = np.cumsum([0] + [len(f) for f in seq])
    frame_of = np.searchsorted(starts, pos >> 3, side="right") - 1
    hit_frames = np.unique(frame_of)
    model_lost = model_diff = 0
    for j in range(len(frames)):
        idx = hit_frames[hit_frames % len(frames) == j]
        if len(idx) == 0:
            continue
        width = len(frames[j])
        cf = np.frombuffer(data, dtype=np.uint8)[starts[idx][:, None] + np.arange(width)]
        delivered = model_delivers(cf, fr.kind)
        model_lost += int((~delivered).sum())
        for r in np.nonzero(delivered)[0]:
            if real_outcome(fr, frames[j], cf[r].tobytes(), msgs[j]) == "different":
                model_diff += 1
            # "same" (reserved bit) counts as delivered
    n_bits_frame = np.array([len(f) * 8 for f in seq])
    expected_lost = float(np.sum(1 - (1 - p) ** n_bits_frame))
    return {
        "frames": n_frames,
        "bit_errors": len(pos),
        "frames_hit": len(hit_frames),
        "lost": n_frames - good,
        "different": different,
        "model_lost": model_lost,
        "model_different": model_diff,
        "expected_hit": expected_lost,
    }


def raw_min_weight(crc: Callable[[bytes], int], width: int, data_len: int) -> int:
    """Smallest weight of an error pattern in a raw frame (data_len bytes + check) that the check misses, or
    6 if there is none of 5 bits or fewer: by linearity, w single-bit syndromes XOR-ing to zero."""
    zero = crc(bytes(data_len))
    syn = []
    for p in range(data_len * 8):
        e = bytearray(data_len)
        e[p // 8] = 0x80 >> (p % 8)
        syn.append(crc(bytes(e)) ^ zero)
    syn += [1 << b for b in range(width)]
    s = np.array(syn, dtype=np.uint64)
    if (s == 0).any():
        return 1
    if len(np.unique(s)) < len(s):
        return 2
    i, j = np.triu_indices(len(s), 1)
    px = s[i] ^ s[j]
    if np.isin(px, s).any():
        return 3
    if len(np.unique(px)) < len(px):
        return 4
    srt = np.sort(px)
    for a in range(len(s) - 2):
        x = s[a] ^ px[i > a]
        pos = np.minimum(np.searchsorted(srt, x), len(srt) - 1)
        if (srt[pos] == x).any():
            return 5
    return 6


# ---- main --------------------------------------------------------------------------------------------------


def line_load(fr: Framing) -> dict[str, float]:
    tel = len(fr.encode(fp.Telemetry(0, (0,) * 4, (0,) * 3, (0,) * 3, 0, 0, 0)))  # type: ignore[arg-type]
    cmd = len(fr.encode(fp.TorqueCommand((0,) * 4, True)))  # type: ignore[arg-type]
    stats = len(fr.encode(fp.McuStats(0, 0, 0, 0, 0, 0, 0, 0, 0)))
    ping = len(fr.encode(fp.Ping(0)))
    hello = len(fr.encode(fp.Hello(1, 0, 0)))
    cap = 100_000.0
    return {
        "tel": tel,
        "cmd": cmd,
        "hello": hello,
        "up": 100 * (tel * 500 + stats) / cap,
        "down": 100 * (cmd * 100 + ping * 10) / cap,
    }


def fmt(x: float) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few seconds: k = 3 sampled, small samples")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    t_start = time.perf_counter()
    # the version 1 framing here is the one SPEC.md version 1 specified (its §4 example, Arm seq 1)
    assert encode_v1(fp.Arm(seq=1)).hex() == "00030106020103f5af00"
    rng = np.random.default_rng(a.seed)
    batch = 200_000
    kmax = 5 if a.quick else 6
    samples = 40_000 if a.quick else 500_000
    s3 = 100_000 if a.quick else 0  # 0: exhaustive
    check_per_batch = 40 if a.quick else 150
    bers = (1e-4, 1e-5, 1e-6, 1e-7)
    reps = representative_messages()
    if a.quick:
        reps = [r for r in reps if r[0] != "Hello"]

    print(
        f"Undetected frames on the wire, {'quick' if a.quick else 'full'} run (seed {a.seed}, numpy "
        f"{np.__version__})"
    )
    print("\n1. Line load at 1 Mbaud (100 000 B/s each way): 500 Hz Telemetry + 1 Hz McuStats up, 100 Hz")
    print("   TorqueCommand + 10 Hz Ping down")
    print(
        f"   {'framing':<20} {'Tel B':>5} {'Cmd B':>5} {'Hello B':>7} {'MCU->host':>9} {'host->MCU':>9}"
        f" {'ratio up/down vs v1':>20}"
    )
    loads = {fr.name: line_load(fr) for fr in FRAMINGS}
    base = loads[FRAMINGS[0].name]
    for fr in FRAMINGS:
        ld = loads[fr.name]
        print(
            f"   {fr.name:<20} {ld['tel']:>5.0f} {ld['cmd']:>5.0f} {ld['hello']:>7.0f} {ld['up']:>8.2f}%"
            f" {ld['down']:>8.2f}% {ld['up'] / base['up']:>11.3f} / {ld['down'] / base['down']:.3f}"
        )

    if not a.quick:
        print(
            "\n   Hamming distance on the raw frame (before COBS; header + payload bytes covered), computed:"
        )
        for name, crc, width in (("CRC-16", fp.crc16, 16), ("CRC-32C", codec.crc32c, 32)):
            hd = {n: raw_min_weight(crc, width, n) for n in (5 + 9, 5 + 38, 5 + 64)}
            print(f"   {name:<8} " + ", ".join(f"{n} B: {'>= 6' if d == 6 else d}" for n, d in hd.items()))

    print(
        f"\n2. Undetected k-bit error patterns per wire frame (k <= 2 exhaustive, k = 3 "
        f"{'sampled ' + str(s3) if s3 else 'exhaustive'}, k = 4..{kmax} sampled {samples})"
    )
    stats = {"candidates": 0, "model_false_alarm": 0, "checked": 0, "model_mismatch": 0}
    results: dict[tuple[str, str], tuple[int, list[KCount]]] = {}
    for label, msg in reps:
        for fr in FRAMINGS:
            frame = fr.encode(msg)
            nbits = len(frame) * 8
            counts = []
            for k in range(1, kmax + 1):
                if k <= 2 or (k == 3 and not s3):
                    pats, exh = exhaustive(nbits, k, batch), True
                else:
                    pats, exh = sampled(nbits, k, s3 if k == 3 else samples, batch, rng), False
                counts.append(count_k(fr, frame, msg, k, pats, exh, rng, check_per_batch, stats))
            results[(label, fr.name)] = (nbits, counts)
            line = "  ".join(
                f"k={kc.k}: {kc.undetected}/{kc.tried}{'' if kc.exhaustive else '~'}" for kc in counts
            )
            print(f"   {label:<26} {fr.name:<20} {len(frame):>3} B  {line}")
            for kc in counts:
                for ex in kc.examples[:1]:
                    bad = bytearray(frame)
                    for bit in ex:
                        bad[bit >> 3] ^= 1 << (bit & 7)
                    got = fr.decoder().feed(frame + bytes(bad) + frame)[1:-1]
                    print(f"      e.g. k={kc.k} bits {ex}: delivered {[m.to_json() for m in got]}")
    print(
        f"   (~: sampled. Real-decoder checks: {stats['candidates']} patterns the model let through "
        f"({stats['model_false_alarm']} then dropped by the decoder), {stats['checked']} random patterns: "
        f"{stats['model_mismatch']} where model and decoder disagree)"
    )

    print("\n3. Undetected-frame rate per frame sent = sum_k P(k errors) f_k  (estimate; 95 % upper bound)")
    head = "".join(f" {'BER ' + format(p, '.0e'):>22}" for p in bers)
    print(f"   {'frame':<26} {'framing':<20}{head}")
    for label, _ in reps:
        for fr in FRAMINGS:
            nbits, counts = results[(label, fr.name)]
            cells: list[str] = []
            for p in bers:
                est, up = rates(nbits, counts, p)
                cells.append(f"{fmt(est):>9} ({fmt(up):>8})")
            print(f"   {label:<26} {fr.name:<20} " + " ".join(f"{c:>22}" for c in cells))
    print(
        "\n   Undetected frames per hour at 500 Hz Telemetry + 100 Hz TorqueCommand (the worst frame of each"
    )
    print("   kind): estimate (95 % upper bound), and the upper bound over v1's estimate")
    print(f"   {'framing':<20}" + "".join(f" {'BER ' + format(p, '.0e'):>27}" for p in bers))
    per_hour: dict[str, list[tuple[float, float]]] = {}
    for fr in FRAMINGS:
        row = []
        for p in bers:
            tot_e = tot_u = 0.0
            for kind, hz in (("Telemetry", 500), ("TorqueCommand", 100)):
                worst = [rates(*results[(lab, fr.name)], p) for lab, _ in reps if lab.startswith(kind)]
                tot_e += hz * 3600 * max(e for e, _ in worst)
                tot_u += hz * 3600 * max(u for _, u in worst)
            row.append((tot_e, tot_u))
        per_hour[fr.name] = row
    v1row = per_hour[FRAMINGS[0].name]
    for fr in FRAMINGS:
        cells = []
        for (e, u), (e1, _) in zip(per_hour[fr.name], v1row, strict=True):
            ratio = f"x{u / e1:.0e}" if fr is not FRAMINGS[0] and e1 else ""
            cells.append(f"{fmt(e)} ({fmt(u)}) {ratio:>6}")
        print(f"   {fr.name:<20}" + "".join(f" {c:>27}" for c in cells))

    print("\n4. Monte-Carlo cross-check: the frames above in turn, bits flipped at rate p, real decoder on")
    print("   4 KiB reads; 'model' = the same model applied to each frame's own error pattern")
    mc_frames = {1e-3: 3_000 if a.quick else 60_000, 1e-4: 3_000 if a.quick else 60_000}
    msgs = [m for _, m in reps]
    for p, nf in mc_frames.items():
        for fr in FRAMINGS:
            r = monte_carlo(fr, msgs, p, nf, rng)
            pred = 0.0
            for label, _ in reps:
                pred += rates(*results[(label, fr.name)], p)[0] * nf / len(reps)
            print(
                f"   p={p:.0e} {fr.name:<20} frames {r['frames']:>6}, bit errors {r['bit_errors']:>5}, "
                f"frames hit {r['frames_hit']:>5} (binomial {r['expected_hit']:.0f}); lost {r['lost']:>5} "
                f"(model {r['model_lost']}); undetected {r['different']} (model {r['model_different']}, "
                f"analytic {pred:.1e})"
            )
    print(f"\n   run time {time.perf_counter() - t_start:.0f} s")
    if stats["model_mismatch"]:
        print("   the model and the real decoder disagreed: the counts above are not trustworthy")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
