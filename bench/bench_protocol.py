"""Benchmark of the serial protocol (prints numbers; not a test).

    python bench/bench_protocol.py [--frames N] [--quick]

1. Python encode and decode rates (frames/s) for TorqueCommand and Telemetry.
2. Wire bytes per frame against payload bytes, for every message type.
3. Line load at 1 Mbaud for 500 Hz telemetry plus 100 Hz commands (and the defaults).
4. Resynchronisation after lost bytes, simulated on the same random payloads for this protocol (COBS, 0x00
   before and after), MAVLink 2 framing (0xFD start byte; a parser that does not re-scan after a CRC failure,
   as the reference C parser, and one that does) and HDLC-style byte stuffing (0x7E flags, 0x7D escape):
   frames lost per dropped byte, and wire overhead.
5. onboard.link over a pseudo-terminal: how fast an unplug is noticed and a replug reconnected.
"""

from __future__ import annotations

import argparse
import binascii
import random
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import firmware_protocol as fp
from firmware_protocol.golden import edge_messages


def rate(fn: Callable[[], object], n: int) -> float:
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = max(best, n / (time.perf_counter() - t0))
    return best


def bench_codec(n: int) -> None:
    cmd = fp.TorqueCommand((1200, -1200, 1500, -1500), True, seq=7)
    tel = fp.Telemetry(123456789, (1320, -1560, 99999, -5), (131, -2, 7), (10, -20, 16384), 7, 0, 6, seq=8)
    enc = fp.Encoder()
    print(f"1. Python codec (CPython {sys.version.split()[0]}, best of 3)")
    print(
        f"   {'message':<14} {'encode/s':>10} {'Encoder.encode/s':>17} {'decode/s':>10} {'µs/frame dec':>13}"
    )
    for msg in (cmd, tel):
        e = rate(lambda m=msg: fp.encode(m), n)
        es = rate(lambda m=msg: enc.encode(m), n)
        stream = fp.encode(msg) * 1000
        chunks = [stream[i : i + 4096] for i in range(0, len(stream), 4096)]

        def dec(chunks: list[bytes] = chunks) -> None:
            d = fp.Decoder()
            for c in chunks:
                d.feed(c)

        d = rate(dec, max(1, n // 1000)) * 1000
        print(f"   {type(msg).__name__:<14} {e:>10.0f} {es:>17.0f} {d:>10.0f} {1e6 / d:>13.1f}")
    # byte-at-a-time feeding, the worst case for a Python reader
    stream = fp.encode(tel) * 200

    def dec_bytes() -> None:
        d = fp.Decoder()
        for i in range(len(stream)):
            d.feed(stream[i : i + 1])

    d1 = rate(dec_bytes, 3) * 200
    print(f"   Telemetry fed one byte per feed(): {d1:.0f} frames/s")


def bench_sizes() -> None:
    print(
        "\n2. Wire bytes per frame (header 5 + CRC-32C 4 + COBS 1 + two 0x00 delimiters = 12 bytes of"
        "\n   overhead; Hello: CRC-16, 10)"
    )
    print(f"   {'message':<14} {'payload':>7} {'wire':>5} {'overhead %':>10}")
    seen = set()
    for m in edge_messages():
        if type(m) in seen:
            continue
        seen.add(type(m))
        w = len(fp.encode(m))
        ov = 100.0 * (w - m.PAYLOAD_LEN) / w
        print(f"   {type(m).__name__:<14} {m.PAYLOAD_LEN:>7} {w:>5} {ov:>10.1f}")


def bench_load() -> None:
    tel = len(fp.encode(edge_messages()[-1]))
    cmd = len(fp.encode(edge_messages()[-2]))
    stats = len(fp.encode(fp.McuStats(0, 0, 0, 0, 0, 0, 0, 0, 0)))
    ping = len(fp.encode(fp.Ping(0)))
    cap = 1_000_000 / 10
    print("\n3. Line load at 1 Mbaud, 8N1 = 100 000 bytes/s each way")
    for tel_hz, cmd_hz in ((500, 100), (200, 100)):
        up = tel * tel_hz + stats * 1
        down = cmd * cmd_hz + ping * 10
        up_pct, down_pct = 100 * up / cap, 100 * down / cap
        print(f"   telemetry {tel_hz} Hz x {tel} B + stats 1 Hz: MCU->host {up:>6} B/s = {up_pct:5.1f} %")
        print(f"   commands {cmd_hz} Hz x {cmd} B + ping 10 Hz:  host->MCU {down:>6} B/s = {down_pct:5.1f} %")
    print(f"   one Telemetry frame occupies the line for {tel * 10 / 1e6 * 1e3:.2f} ms at 1 Mbaud")
    print(f"   at 115200 baud, 500 Hz telemetry would need {100 * tel * 500 / 11520:.0f} % of the line")


# ---- 4. resynchronisation simulation ---------------------------------------------------------------------


def crc_x25(data: bytes, seed: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX as MAVLink uses it."""
    crc = seed
    for b in data:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def mav_frame(seq: int, payload: bytes) -> bytes:
    hdr = bytes((len(payload), 0, 0, seq & 0xFF, 1, 1, 0x21, 0, 0))
    crc = crc_x25(hdr + payload + bytes((42,)))  # CRC_EXTRA
    return b"\xfd" + hdr + payload + bytes((crc & 0xFF, crc >> 8))


def mav_parse(stream: bytes, rescan: bool) -> list[bytes]:
    """A MAVLink 2 parser: hunt for 0xFD, read the 9 header bytes, the payload and the CRC. Without rescan
    (as the reference C parser) the bytes of a failed frame are consumed; with rescan the hunt restarts at
    the byte after the false start."""
    out = []
    i = 0
    n = len(stream)
    while i < n:
        if stream[i] != 0xFD:
            i += 1
            continue
        if i + 10 > n:
            break
        length = stream[i + 1]
        end = i + 10 + length + 2
        if end > n:
            break
        hdr_payload = stream[i + 1 : i + 10 + length]
        crc = stream[end - 2] | (stream[end - 1] << 8)
        if crc_x25(hdr_payload + bytes((42,))) == crc:
            out.append(stream[i + 10 : i + 10 + length])
            i = end
        else:
            i = i + 1 if rescan else end
    return out


def hdlc_frame(seq: int, payload: bytes) -> bytes:
    body = bytes((1, 0x20, len(payload), seq & 0xFF, seq >> 8)) + payload
    crc = binascii.crc_hqx(body, 0xFFFF)
    body += bytes((crc & 0xFF, crc >> 8))
    out = bytearray(b"\x7e")
    for b in body:
        if b in (0x7E, 0x7D):
            out += bytes((0x7D, b ^ 0x20))
        else:
            out.append(b)
    out.append(0x7E)
    return bytes(out)


def hdlc_parse(stream: bytes) -> list[bytes]:
    out = []
    for chunk in stream.split(b"\x7e"):
        if not chunk:
            continue
        body = bytearray()
        esc = False
        for b in chunk:
            if esc:
                body.append(b ^ 0x20)
                esc = False
            elif b == 0x7D:
                esc = True
            else:
                body.append(b)
        if len(body) >= 7 and body[2] == len(body) - 7:
            crc = binascii.crc_hqx(bytes(body[:-2]), 0xFFFF)
            if crc == body[-2] | (body[-1] << 8):
                out.append(bytes(body[5:-2]))
    return out


def bench_resync(frames: int, drop_every: int, seed: int = 1) -> None:
    rng = random.Random(seed)
    payloads = [bytes(rng.randrange(256) for _ in range(38)) for _ in range(frames)]
    ours_frames = [fp.encode_raw(fp.Telemetry.TYPE, p, i & 0xFFFF) for i, p in enumerate(payloads)]
    mav_frames = [mav_frame(i, p) for i, p in enumerate(payloads)]
    hdlc_frames = [hdlc_frame(i, p) for i, p in enumerate(payloads)]

    def damage(frame_list: list[bytes]) -> tuple[bytes, int]:
        r = random.Random(seed + 1)
        out = bytearray()
        drops = 0
        for k, f in enumerate(frame_list):
            if k % drop_every == drop_every // 2:
                j = r.randrange(len(f))
                f = f[:j] + f[j + 1 :]
                drops += 1
            out += f
        return bytes(out), drops

    def ours_parse(stream: bytes) -> list[bytes]:
        d = fp.Decoder()
        return [m.pack_payload() for m in d.feed(stream)]

    def hdlc_parse_ok(stream: bytes) -> list[bytes]:
        return hdlc_parse(stream)

    rows = [
        ("this protocol (COBS, 0x00 both ends)", ours_frames, ours_parse),
        ("MAVLink 2, parser without re-scan", mav_frames, lambda s: mav_parse(s, rescan=False)),
        ("MAVLink 2, parser with re-scan", mav_frames, lambda s: mav_parse(s, rescan=True)),
        ("HDLC-style stuffing (0x7E both ends)", hdlc_frames, hdlc_parse_ok),
    ]
    print(
        f"\n4. Resynchronisation: {frames} frames of a 38-byte random payload, one byte dropped in every "
        f"{drop_every}th frame"
    )
    print(f"   {'framing':<40} {'wire B/frame':>12} {'max B/frame':>11} {'frames lost/dropped byte':>25}")
    for name, flist, parse in rows:
        clean = parse(b"".join(flist))
        assert clean == payloads, name
        stream, drops = damage(flist)
        got = parse(stream)
        lost = frames - len(got)
        wrong = len(set(got) - set(payloads))
        avg = sum(map(len, flist)) / len(flist)
        mx = max(map(len, flist))
        extra = f" ({wrong} corrupted frames accepted)" if wrong else ""
        print(f"   {name:<40} {avg:>12.2f} {mx:>11} {lost / drops:>25.2f}{extra}")


# ---- 5. the link over a pseudo-terminal ------------------------------------------------------------------


def bench_link(cycles: int) -> None:
    """Unplug detection and reconnect times of onboard.link.SerialLink over a real pseudo-terminal, with the
    device path a symlink (as udev's /dev/stm32) that is removed on unplug and recreated on plug."""
    import asyncio
    import logging
    import os
    import statistics
    import tempfile

    from onboard.link import PtyByteLink, SerialLink

    async def run() -> tuple[list[float], list[float], list[float]]:
        path = Path(tempfile.mkdtemp()) / "stm32"
        events: list[tuple[float, bool]] = []
        link = SerialLink(
            str(path), 1_000_000, on_state=lambda up, why: events.append((time.monotonic(), up))
        )
        task = asyncio.create_task(link.run())
        detect, reconnect, rtt = [], [], []
        for _ in range(cycles):
            pty = PtyByteLink()
            await pty.open()
            tmp = path.with_suffix(".tmp")
            tmp.symlink_to(pty.slave_path)
            os.replace(tmp, path)
            t_plug = time.monotonic()
            await link.wait_connected(5)
            reconnect.append(events[-1][0] - t_plug)
            for _ in range(20):  # host -> pty -> host round trip of a TorqueCommand-sized frame
                t0 = time.perf_counter()
                link.send(fp.TorqueCommand((0, 0, 0, 0), False))
                data = await pty.read()
                rtt.append(time.perf_counter() - t0)
                assert data
            t_unplug = time.monotonic()
            path.unlink()
            await pty.close()
            while link.connected:
                await asyncio.sleep(0.0005)
            detect.append(events[-1][0] - t_unplug)
            await asyncio.sleep(0.05)
        await link.close()
        await task
        return detect, reconnect, rtt

    logging.getLogger("onboard.link").setLevel(logging.ERROR)
    detect, reconnect, rtt = asyncio.run(run())
    ms = 1e3
    print(f"\n5. onboard.link over a pseudo-terminal ({cycles} unplug/plug cycles, backoff 50 ms to 1 s)")
    med, mx = statistics.median(detect) * ms, max(detect) * ms
    print(f"   unplug noticed after: median {med:.2f} ms, max {mx:.2f} ms")
    print(
        f"   reconnected after the device reappeared: median {statistics.median(reconnect) * ms:.1f} ms, "
        f"max {max(reconnect) * ms:.1f} ms"
    )
    print(f"   send() -> bytes at the pty master: median {statistics.median(rtt) * 1e6:.0f} µs")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10_000, help="frames in the resynchronisation simulation")
    ap.add_argument("--quick", action="store_true", help="fewer iterations")
    a = ap.parse_args()
    bench_codec(3_000 if a.quick else 30_000)
    bench_sizes()
    bench_load()
    bench_resync(a.frames, 20)
    bench_link(5 if a.quick else 20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
