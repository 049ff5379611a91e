"""The C99 codec and MCU logic: built with the system compiler (warning-free), its unit tests, and the
Python-C cross-check (same vectors, same decoding with counters, each accepts the other's frames, the same MCU
behaviour for the same input script)."""

from __future__ import annotations

import json
import random
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import firmware_protocol as fp
from firmware_protocol.golden import VECTOR_DIR, edge_messages
from firmware_protocol.mcu import McuStateMachine

C_DIR = Path(fp.__file__).parent / "c"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2"]

_SOFT_FLOAT = re.compile(r"^__(add|sub|mul|div|fix|float|extend|trunc)\w*[sdt]f\w*$|^__aeabi_[fd]")

pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")


def _build(out: Path, *sources: str) -> Path:
    assert CC is not None
    r = subprocess.run(
        [CC, *CFLAGS, "-o", str(out), *(str(C_DIR / s) for s in sources)], capture_output=True, text=True
    )
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    return out


@pytest.fixture(scope="module")
def tool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build(tmp_path_factory.mktemp("c") / "fp_tool", "fp_tool.c", "fp_protocol.c", "fp_mcu.c")


def _run(tool: Path, mode: str, data: bytes) -> list[str]:
    r = subprocess.run([str(tool), mode], input=data, capture_output=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.decode().splitlines()


def test_codec_compiles_warning_free_with_extra_warnings(tmp_path: Path) -> None:
    assert CC is not None
    for src in ("fp_protocol.c", "fp_mcu.c"):
        r = subprocess.run(
            [
                CC,
                *CFLAGS,
                "-Wconversion",
                "-Wshadow",
                "-Wcast-qual",
                "-c",
                str(C_DIR / src),
                "-o",
                str(tmp_path / "x.o"),
            ],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def test_c_unit_tests(tmp_path: Path) -> None:
    exe = _build(tmp_path / "test_fp", "test_fp.c", "fp_protocol.c", "fp_mcu.c")
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert " 0 failures" in r.stdout


def test_codec_uses_no_malloc_or_float(tmp_path: Path) -> None:
    assert CC is not None
    for src in ("fp_protocol.c", "fp_mcu.c", "fp_protocol.h", "fp_mcu.h"):
        code = re.sub(r"/\*.*?\*/", "", (C_DIR / src).read_text(), flags=re.S)
        for word in ("malloc", "free", "float", "double", "printf"):
            assert not re.search(rf"\b{word}\b", code), f"{src} uses {word}"
    nm = shutil.which("nm")
    if nm is None:
        return
    for src in ("fp_protocol.c", "fp_mcu.c"):
        obj = tmp_path / (src + ".o")
        subprocess.run([CC, *CFLAGS, "-c", str(C_DIR / src), "-o", str(obj)], check=True)
        undefined = set(
            subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True).stdout.split()
        ) - {"U"}
        forbidden = {
            sym
            for sym in undefined
            if sym in {"malloc", "calloc", "realloc", "free"} or "printf" in sym or _SOFT_FLOAT.match(sym)
        }
        assert not forbidden, f"{src} needs {forbidden}"


def test_schema_hash_and_version_match(tool: Path) -> None:
    (line,) = _run(tool, "schema", b"")
    assert line == f"{fp.PROTOCOL_VERSION} 0x{fp.SCHEMA_HASH:08x}"


def _py_decode(data: bytes) -> list[dict[str, object]]:
    d = fp.Decoder()
    out: list[dict[str, object]] = [m.to_json() for m in d.feed(data)]
    out.append({"summary": d.counters.as_dict()})
    return out


def _c_decode(tool: Path, data: bytes) -> list[dict[str, object]]:
    return [json.loads(line) for line in _run(tool, "decode", data)]


def test_message_vectors_decode_identically_and_reencode(tool: Path) -> None:
    vectors = json.loads((VECTOR_DIR / "messages.json").read_text())["vectors"]
    stream = b"".join(bytes.fromhex(v["frame_hex"]) for v in vectors)
    got = _c_decode(tool, stream)
    assert got[:-1] == [v["message"] for v in vectors]
    assert got == _py_decode(stream)
    assert _run(tool, "reencode", stream) == [v["frame_hex"] for v in vectors]


def test_stream_vectors_identical(tool: Path) -> None:
    for case in json.loads((VECTOR_DIR / "streams.json").read_text())["cases"]:
        got = _c_decode(tool, bytes.fromhex(case["stream_hex"]))
        assert got[:-1] == case["messages"], case["name"]
        assert got[-1] == {"summary": case["counters"]}, case["name"]


def _noisy_stream(rng: random.Random) -> bytes:
    frames = [fp.encode(m) for m in edge_messages()]
    out = bytearray()
    for _ in range(300):
        r = rng.random()
        f = bytearray(rng.choice(frames))
        if r < 0.4:
            out += f
        elif r < 0.55:  # bit errors
            for _ in range(rng.randrange(1, 4)):
                f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
            out += f
        elif r < 0.65:  # lost byte
            del f[rng.randrange(len(f))]
            out += f
        elif r < 0.75:  # truncated, no trailing delimiter
            out += f[: rng.randrange(1, len(f))]
        elif r < 0.85:  # noise biased to delimiters and header bytes
            out += bytes(
                rng.choice((0, 0, 1, 1, 0x10, 0x20, 0xFF, rng.randrange(256)))
                for _ in range(rng.randrange(50))
            )
        else:  # a long run without delimiters
            out += bytes(rng.randrange(1, 256) for _ in range(rng.randrange(60, 200)))
    return bytes(out)


@pytest.mark.parametrize("seed", range(12))
def test_noisy_streams_decode_identically(tool: Path, seed: int) -> None:
    data = _noisy_stream(random.Random(seed))
    c = _c_decode(tool, data)
    py = _py_decode(data)
    assert c == py
    assert py[-1]["summary"]["frames"] > 50  # type: ignore[index]


def test_wire_bit_errors_decode_identically(tool: Path) -> None:
    # the frame check on corrupted wire frames: every 1- and 2-bit error of a worst-case TorqueCommand (many
    # COBS code bytes), random 3-bit errors of it and of a Telemetry, and the 3-bit errors protocol version 1
    # missed: C and Python deliver and count the same, and neither delivers another frame
    tc = fp.TorqueCommand((-32768, -32768, -32768, -32768), True, seq=0x8000)
    tel = edge_messages()[-1]
    rng = random.Random(3)
    stream = bytearray()
    for msg in (tc, tel):
        frame = fp.encode(msg)
        nbits = len(frame) * 8
        patterns: list[tuple[int, ...]] = [(a,) for a in range(nbits)]
        if msg is tc:
            patterns += [(a, b) for a in range(nbits) for b in range(a + 1, nbits)]
            patterns += [(42, 69, 78), (58, 85, 94), (58, 125, 129)]
        patterns += [tuple(rng.sample(range(nbits), 3)) for _ in range(3000)]
        for bits in patterns:
            f = bytearray(frame)
            for bit in bits:
                f[bit // 8] ^= 1 << (bit % 8)
            stream += b"\x00" + f
        stream += frame
    data = bytes(stream)
    c = _c_decode(tool, data)
    assert c == _py_decode(data)
    assert all(m in (tc.to_json(), tel.to_json()) for m in c[:-1])
    assert c[-1]["summary"]["crc_errors"] > 5000  # type: ignore[index]


# -- the MCU logic: the same script through C (fp_tool mcu) and Python (McuStateMachine) ---


def _py_mcu(script: list[tuple[int, bytes]]) -> list[str]:
    dec = fp.Decoder()
    enc = fp.Encoder()
    mcu = McuStateMachine(firmware_id=0xC0FFEE, now_us=0)
    lines: list[str] = []
    for now, data in script:
        for msg in dec.feed(data):
            for reply in mcu.on_message(msg, now):
                lines.append(f"{now} tx {enc.encode(reply).hex()}")
        ev = mcu.tick(now)
        if ev.fault_report:
            lines.append(f"{now} tx {enc.encode(ev.fault_report).hex()}")
        if ev.telemetry:
            lines.append(f"{now} tx {enc.encode(mcu.telemetry(now)).hex()}")
        if ev.stats:
            lines.append(f"{now} tx {enc.encode(mcu.stats(dec.counters)).hex()}")
        t = mcu.torque_mnm
        lines.append(f"{now} out {int(mcu.armed)} {t[0]} {t[1]} {t[2]} {t[3]}")
    return lines


def _script(seed: int, t0: int) -> list[tuple[int, bytes]]:
    rng = random.Random(seed)
    host = fp.Encoder(first_seq=rng.randrange(65536))
    good_hello = fp.Hello(fp.PROTOCOL_VERSION, 1, fp.SCHEMA_HASH)
    bad_hello = fp.Hello(fp.PROTOCOL_VERSION + 1, 1, fp.SCHEMA_HASH)
    script: list[tuple[int, bytes]] = []
    t = t0
    choices = ["cmd"] * 12 + [
        "silence",
        "arm",
        "arm",
        "disarm",
        "hello",
        "bad_hello",
        "config",
        "ping",
        "noise",
    ]
    script.append((t & 0xFFFF_FFFF, host.encode(good_hello)))
    for _ in range(600):
        t += rng.choice((500, 1000, 1000, 2000, 5000))
        what = rng.choice(choices)
        data = b""
        if what == "cmd":
            tq = tuple(rng.choice((0, 1, -1, 1999, 2000, 2001, -2001, 32767, -32768)) for _ in range(4))
            data = host.encode(fp.TorqueCommand(tq, rng.random() < 0.8))  # type: ignore[arg-type]
        elif what == "silence":
            t += rng.choice((50_000, 100_000, 120_000, 300_000))
        elif what == "arm":
            data = host.encode(fp.Arm())
        elif what == "disarm":
            data = host.encode(fp.Disarm())
        elif what == "hello":
            data = host.encode(good_hello)
        elif what == "bad_hello":
            data = host.encode(bad_hello)
        elif what == "config":
            data = host.encode(
                fp.Config(
                    rng.choice((5, 10, 50, 100, 1000, 1001)),
                    rng.choice((0, 1500, 40000)),
                    rng.choice((0, 1, 200, 500, 1000, 1001)),
                )
            )
        elif what == "ping":
            data = host.encode(fp.Ping(rng.randrange(1 << 64)))
        else:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(30)))
        if data and rng.random() < 0.05:  # a corrupted frame
            b = bytearray(data)
            b[rng.randrange(1, len(b) - 1)] ^= 0x10
            data = bytes(b)
        script.append((t & 0xFFFF_FFFF, data))
    return script


@pytest.mark.parametrize(
    ("seed", "t0"), [(1, 0), (2, 0xFFFF_FFFF - 400_000), (3, 123_456_789), (4, 0xFFF0_0000)]
)
def test_mcu_logic_identical_in_c_and_python(tool: Path, seed: int, t0: int) -> None:
    script = _script(seed, t0)
    text = "".join(f"{now} {data.hex() or '-'}\n" for now, data in script).encode()
    c_lines = _run(tool, "mcu", text)
    py_lines = _py_mcu(script)
    assert c_lines == py_lines
    # and every frame the C side sent decodes in Python
    tx = b"".join(bytes.fromhex(line.split()[2]) for line in c_lines if " tx " in line)
    d = fp.Decoder()
    msgs = d.feed(tx)
    assert d.counters.frames == len(msgs) == sum(" tx " in line for line in c_lines)
    assert d.counters.bytes_dropped == 0
    kinds = {type(m).__name__ for m in msgs}
    assert {"Hello", "Ack", "Telemetry", "FaultReport", "McuStats"} <= kinds
    # the script exercised arming, torque and the watchdog
    assert any(line.split()[2] == "1" and line.split()[3] != "0" for line in c_lines if " out " in line)
    assert any(isinstance(m, fp.FaultReport) and m.fault == fp.FAULT_WATCHDOG for m in msgs)


def test_c_under_address_and_undefined_behaviour_sanitizers(tmp_path: Path) -> None:
    assert CC is not None
    san = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"]
    exe, tool_exe = tmp_path / "test_fp_san", tmp_path / "fp_tool_san"
    srcs = [str(C_DIR / s) for s in ("fp_protocol.c", "fp_mcu.c")]
    r = subprocess.run(
        [CC, "-std=c99", *san, "-o", str(exe), str(C_DIR / "test_fp.c"), *srcs],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"compiler without sanitizer runtime: {r.stderr.strip()[:200]}")
    subprocess.run([CC, "-std=c99", *san, "-o", str(tool_exe), str(C_DIR / "fp_tool.c"), *srcs], check=True)
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rng = random.Random(99)
    noise = bytes(rng.choice((0, 1, 0xFF, rng.randrange(256))) for _ in range(200_000)) + _noisy_stream(rng)
    out = _run(tool_exe, "decode", noise)
    assert json.loads(out[-1]) == _py_decode(noise)[-1]
