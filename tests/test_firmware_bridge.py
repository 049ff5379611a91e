"""The plant bridge's codec: the firmware's (core/bridge.c) and hil_mock/bridge.py produce the same frames and
accept each other's."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hil_mock import bridge as br
from hil_mock.firmware import SOURCE_DIR

CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")
_LEN = {
    br.Sensors.TYPE: 25,
    br.Drive.TYPE: 9,
    br.I2cWrite.TYPE: 3,
    br.Boot.TYPE: 20,
    br.Sample.TYPE: 0,
    br.Route.TYPE: 1,
}


@pytest.fixture(scope="module")
def tool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    assert CC is not None
    out = tmp_path_factory.mktemp("fw") / "bridge_vectors"
    r = subprocess.run(
        [
            CC,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            f"-I{SOURCE_DIR / 'core'}",
            f"-I{SOURCE_DIR.parent / 'c'}",
            "-o",
            str(out),
            str(SOURCE_DIR / "test" / "bridge_vectors.c"),
            str(SOURCE_DIR / "core" / "bridge.c"),
            str(SOURCE_DIR.parent / "c" / "fp_protocol.c"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return out


def _payload(type_id: int) -> bytes:
    p = bytearray((k * 37 + 1) & 0xFF for k in range(32))
    p[24] = 1  # the Sensors flags
    if type_id != br.Sensors.TYPE:
        p[0] = 0
        p[8] = 1  # the Drive flags
    if type_id == br.Route.TYPE:
        p[0] = 1
    return bytes(p[: _LEN[type_id]])


def _message(type_id: int) -> br.BridgeMessage:
    p = _payload(type_id)
    kinds: dict[int, br._Kind] = {
        br.Sensors.TYPE: br.Sensors,
        br.Drive.TYPE: br.Drive,
        br.I2cWrite.TYPE: br.I2cWrite,
        br.Boot.TYPE: br.Boot,
        br.Sample.TYPE: br.Sample,
        br.Route.TYPE: br.Route,
    }
    return kinds[type_id].unpack(p)


def test_c_frames_equal_python_frames(tool: Path) -> None:
    out = subprocess.run([str(tool)], capture_output=True, text=True, check=True).stdout.split("\n")
    lines = [ln.split() for ln in out if ln]
    assert {int(t) for t, _, _ in lines} == set(_LEN)
    for t, seq, hexframe in lines:
        msg = _message(int(t))
        assert msg.pack() == _payload(int(t))
        assert br.encode(msg, int(seq)).hex() == hexframe
        assert br.BridgeDecoder().feed(bytes.fromhex(hexframe)) == [msg]


def test_c_decodes_python_frames_and_drops_bad_ones(tool: Path) -> None:
    frames = [br.encode(_message(t), 40000 + t) for t in _LEN]
    bad = bytearray(frames[0])
    bad[5] ^= 0x10
    stdin = "\n".join(f.hex() for f in [*frames, bytes(bad)]) + "\n"
    out = subprocess.run(
        [str(tool), "decode"], input=stdin, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    for line, t in zip(out, _LEN, strict=False):
        assert line.split() == ["ok", str(t), str(40000 + t), *([_payload(t).hex()] if _LEN[t] else [])]
    assert out[-1] == "bad"


def test_sensors_frame_has_a_fixed_length() -> None:
    """The firmware reads the file route with one fixed-length read."""
    for cnt in ((0, 0, 0, 0), (0xFFFF, 1, 0x100, 0xFF00)):
        m = br.Sensors(cnt, bytes(14), 0, False)
        assert len(br.encode(m, 0)) == br.SENSORS_FRAME_LEN


def test_python_decoder_survives_noise() -> None:
    d = br.BridgeDecoder()
    good = br.encode(br.Drive((100, -100, 0, 9800), True), 3)
    assert d.feed(b"\x01\x02\xff" * 40 + good[:5]) == []
    assert d.feed(good[5:] + good) == [br.Drive((100, -100, 0, 9800), True)] * 2  # the noise costs nothing
    assert d.errors >= 1


def test_route_flags_round_trip() -> None:
    """Bit 0: Sensors by file; bit 1: the host's bytes by link.bin; bit 2: the firmware's bytes by FIFOs (the
    firmware answers with the same flags)."""
    for flags in range(8):
        m = br.Route(by_file=bool(flags & 1), link_by_file=bool(flags & 2), tx_by_fifo=bool(flags & 4))
        assert m.pack() == bytes((flags,))
        assert br.Route.unpack(m.pack()) == m
        assert br.BridgeDecoder().feed(br.encode(m, 9)) == [m]
    old = br.Route.unpack(bytes((1,)))  # a plant of before link.bin
    assert old == br.Route(by_file=True) and not old.link_by_file and not old.tx_by_fifo


def test_encode_sensors_gives_the_bytes_of_encode() -> None:
    """The board's one-pack Sensors frame is the generic encoder's, byte for byte (counts masked to 16 bits,
    the seq's both bytes, the flags), and decodes to the same message."""
    mpu = bytes(range(1, 15))
    cases = (
        ((0, 0, 0, 0), 0, True, 0),
        ((-1, 70000, 0x100, -0x8000), 9000, False, 0x1234),
        ((0xFFFF, 1, 2, 3), 12000, True, 0xFFFF),
    )
    for cnt, supply, ok, seq in cases:
        fast = br.encode_sensors(cnt, mpu, supply, ok, seq)
        assert fast == br.encode(br.Sensors(cnt, mpu, supply, ok), seq)
        assert len(fast) == br.SENSORS_FRAME_LEN
        [(got_seq, got)] = br.BridgeDecoder().feed_with_seq(fast)
        assert got_seq == seq
        assert got == br.Sensors(tuple(c & 0xFFFF for c in cnt), mpu, supply, ok)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mpu"):
        br.encode_sensors((0, 0, 0, 0), bytes(13), 0, True, 0)
