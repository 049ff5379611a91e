"""SerialLink: the daemon's transport, against an MCU played by a second thread over a real pseudo-terminal
(unplug/replug through a udev-like symlink) and against the in-memory device."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import queue
import select
import threading
import time
import tty
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any

import pytest

import firmware_protocol as fp
from firmware_protocol.mcu import McuStateMachine
from onboard.link import LinkCounters, MemoryDevice, SerialLink

HOST_HELLO = fp.Hello(fp.PROTOCOL_VERSION, 0xABCD, fp.SCHEMA_HASH)


def run(coro: Callable[[], Coroutine[Any, Any, None]], timeout: float = 20) -> None:
    asyncio.run(asyncio.wait_for(coro(), timeout))


class McuSession:
    """The MCU's protocol logic (firmware_protocol.mcu) with its own decoder and encoder."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.reset()

    def reset(self) -> None:
        self.dec = fp.Decoder()
        self.enc = fp.Encoder()
        self.mcu = McuStateMachine(firmware_id=0x51, now_us=self.now_us())
        self.received: list[fp.Message] = []

    def now_us(self) -> int:
        return int((time.monotonic() - self.t0) * 1e6) & 0xFFFF_FFFF

    def on_bytes(self, data: bytes) -> bytes:
        out = bytearray()
        now = self.now_us()
        for msg in self.dec.feed(data):
            self.received.append(msg)
            for reply in self.mcu.on_message(msg, now):
                out += self.enc.encode(reply)
        return bytes(out)

    def tick(self) -> bytes:
        now = self.now_us()
        ev = self.mcu.tick(now)
        out = bytearray()
        if ev.fault_report:
            out += self.enc.encode(ev.fault_report)
        if ev.telemetry:
            out += self.enc.encode(self.mcu.telemetry(now, (1, 2, 3, 4), (5, 6, 7), (8, 9, 16384)))
        return bytes(out)


class ThreadMcu(threading.Thread):
    """Plays the MCU in a second thread on the master side of a pseudo-terminal. The device path is a symlink
    (as udev's /dev/stm32): unplug closes the pty and removes the link, plug makes a new pty and links it."""

    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True)
        self.path = path
        self.session = McuSession()
        self.cmds: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.master: int | None = None
        self.slave: int | None = None
        self.unplugged_at = 0.0
        self.stop = False
        self.noise = b""

    def plug(self) -> None:
        self.cmds.put(("plug", None))

    def unplug(self) -> None:
        self.cmds.put(("unplug", None))

    def inject(self, data: bytes) -> None:
        self.cmds.put(("raw", data))

    def _plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = self.path.with_suffix(".tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        os.replace(tmp, self.path)
        self.session.reset()

    def _unplug(self) -> None:
        self.unplugged_at = time.monotonic()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None

    def _write(self, data: bytes) -> None:
        if self.master is not None and data:
            with contextlib.suppress(BlockingIOError):
                os.write(self.master, data)

    def run(self) -> None:
        while not self.stop:
            while not self.cmds.empty():
                cmd, arg = self.cmds.get()
                if cmd == "plug":
                    self._plug()
                elif cmd == "unplug":
                    self._unplug()
                elif cmd == "raw":
                    self._write(arg)
            if self.master is None:
                time.sleep(0.001)
                continue
            r, _, _ = select.select([self.master], [], [], 0.001)
            if r:
                try:
                    data = os.read(self.master, 4096)
                except OSError:  # nobody has the slave open: fine, we keep ours
                    data = b""
                self._write(self.session.on_bytes(data))
            self._write(self.session.tick())
        if self.master is not None:
            self._unplug()


@pytest.fixture
def mcu(tmp_path: Path) -> Iterator[ThreadMcu]:
    """A simulated MCU thread at ``tmp_path/stm32``, not plugged yet; stopped after the test."""
    m = ThreadMcu(tmp_path / "stm32")
    m.start()
    try:
        yield m
    finally:
        m.stop = True
        m.join(2)


class HostRecorder:
    def __init__(self) -> None:
        self.messages: list[fp.Message] = []
        self.states: list[tuple[float, bool, str]] = []

    def on_message(self, msg: fp.Message) -> None:
        self.messages.append(msg)

    def on_state(self, up: bool, why: str) -> None:
        self.states.append((time.monotonic(), up, why))

    def of(self, cls: type[fp.Message]) -> list[Any]:
        return [m for m in self.messages if isinstance(m, cls)]


async def _until(cond: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(0.002)
    return cond()


async def _session_works(link: SerialLink, rec: HostRecorder) -> None:
    hello = await link.request(HOST_HELLO, timeout_s=0.2)
    assert isinstance(hello, fp.Hello) and hello.schema_hash == fp.SCHEMA_HASH and hello.firmware_id == 0x51
    ack = await link.request(fp.Arm())
    assert isinstance(ack, fp.Ack) and ack.status == fp.ACK_OK
    seq = link.send(fp.TorqueCommand((100, 200, -300, 400), True))
    assert seq is not None
    assert await _until(
        lambda: any(t.last_cmd_seq == seq and t.status & fp.STATUS_ENABLED for t in rec.of(fp.Telemetry)), 1.0
    )


def test_link_over_real_pty_detects_unplug_and_reconnects(mcu: ThreadMcu) -> None:
    dev = mcu.path

    async def body() -> None:
        rec = HostRecorder()
        link = SerialLink(str(dev), 1_000_000, rec.on_message, on_state=rec.on_state, backoff_max_s=0.2)
        task = asyncio.create_task(link.run())
        # the device is not there yet: the link keeps trying without raising
        await asyncio.sleep(0.3)
        assert not link.connected and link.counters.open_failures >= 2 and not task.done()
        mcu.plug()
        assert await link.wait_connected(2.0)
        await _session_works(link, rec)
        assert await _until(lambda: len(rec.of(fp.Telemetry)) > 5, 1.0)

        for cycle in range(2):
            mcu.unplug()
            assert await _until(lambda: not link.connected, 1.0)
            down = [t for t, up, _ in rec.states if not up][-1]
            assert down - mcu.unplugged_at < 0.1, (
                f"unplug noticed after {(down - mcu.unplugged_at) * 1e3:.1f} ms"
            )
            assert link.send(fp.TorqueCommand((0, 0, 0, 0), False)) is None  # nothing queued while away
            await asyncio.sleep(0.15)
            mcu.plug()
            assert await link.wait_connected(2.0)
            await _session_works(link, rec)
            assert link.counters.reconnects == cycle + 1

        c: LinkCounters = link.counters
        assert c.connects == 3 and c.disconnects == 2 and c.tx_dropped >= 2
        assert c.frames_in > 10 and c.frames_out >= 9 and c.crc_errors == 0
        await link.close()
        await asyncio.wait_for(task, 1.0)  # run() returns after close(), without raising

    run(body)


def test_link_counts_line_noise_and_keeps_decoding(mcu: ThreadMcu) -> None:
    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        rec = HostRecorder()
        link = SerialLink(str(dev), 1_000_000, rec.on_message, on_state=rec.on_state)
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(2.0)
        await _session_works(link, rec)
        good = fp.encode(fp.Telemetry(1, (0, 0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0, seq=999))
        corrupted = bytearray(good)
        corrupted[10] ^= 0x04
        mcu.inject(b"\x55\xaa\x00\x13\x37" + bytes(corrupted) + good[:20] + b"\x00")
        assert await _until(lambda: link.counters.crc_errors >= 1 and link.counters.resyncs >= 3, 1.0)
        n = len(rec.of(fp.Telemetry))
        assert await _until(lambda: len(rec.of(fp.Telemetry)) > n + 5, 1.0)  # still decoding afterwards
        assert link.counters.bytes_dropped > 40
        await link.close()
        await task

    run(body)


async def _memory_mcu(device: MemoryDevice, session: McuSession, stop: asyncio.Event) -> None:
    """The MCU on the device end of the in-memory link, as an asyncio task."""
    current = None
    reader: asyncio.Task[bytes] | None = None
    while not stop.is_set():
        if device.mcu is not current:
            current = device.mcu
            session.reset()
            reader = None
        if current is None or not current.is_open:
            await asyncio.sleep(0.001)
            continue
        if reader is None:
            reader = asyncio.ensure_future(current.read())
        done, _ = await asyncio.wait({reader}, timeout=0.001)
        try:
            if done:
                current.write(session.on_bytes(reader.result()))
                reader = None
            current.write(session.tick())
        except OSError:
            reader = None
    if reader is not None:
        reader.cancel()


def test_link_over_memory_device_reconnects_and_survives_callback_errors() -> None:
    async def body() -> None:
        device = MemoryDevice()
        session = McuSession()
        stop = asyncio.Event()
        mcu_task = asyncio.create_task(_memory_mcu(device, session, stop))
        rec = HostRecorder()
        calls = {"n": 0}

        def flaky(msg: fp.Message) -> None:
            calls["n"] += 1
            if calls["n"] % 7 == 0:
                raise RuntimeError("bug in the daemon's handler")
            rec.on_message(msg)

        link = SerialLink("mem", 1_000_000, flaky, on_state=rec.on_state, link_factory=device.factory)
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.1)
        assert not link.connected and link.counters.open_failures >= 1
        device.plug()
        assert await link.wait_connected(1.0)
        assert isinstance(await link.request(HOST_HELLO), fp.Hello)
        t0 = time.monotonic()
        device.unplug()
        assert await _until(lambda: not link.connected, 0.1)
        assert time.monotonic() - t0 < 0.1
        assert await link.request(fp.Arm(), timeout_s=0.01, retries=2) is None  # no answer while away
        device.plug()
        assert await link.wait_connected(1.0)
        ack = None
        for _ in range(3):  # the flaky handler may eat a reply, the request's matcher still sees it
            ack = await link.request(fp.Arm())
            if ack is not None:
                break
        assert isinstance(ack, fp.Ack) and ack.status == fp.ACK_REFUSED_NO_HELLO  # new session: Hello first
        await _until(lambda: link.counters.callback_errors > 0, 1.0)
        c = link.counters
        assert c.reconnects == 1 and c.callback_errors > 0 and not task.done()
        await link.close()
        await task
        stop.set()
        await mcu_task

    run(body)


def test_request_matches_ack_by_type_and_seq() -> None:
    async def body() -> None:
        device = MemoryDevice()
        device.plug()
        link = SerialLink("mem", link_factory=device.factory)
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(1.0)
        assert device.mcu is not None
        req = asyncio.create_task(link.request(fp.Config(100, 1000, 200), timeout_s=0.5, retries=0))
        await asyncio.sleep(0.01)
        enc = fp.Encoder()
        # a foreign Ack (wrong seq), then the right one
        device.mcu.write(enc.encode(fp.Ack(fp.Config.TYPE, 1234, fp.ACK_OK)))
        device.mcu.write(enc.encode(fp.Ack(fp.Config.TYPE, 0, fp.ACK_REFUSED_ARMED)))
        ack = await req
        assert isinstance(ack, fp.Ack) and ack.acked_seq == 0 and ack.status == fp.ACK_REFUSED_ARMED
        await link.close()
        await task

    run(body)


def test_run_cancellation_closes_device(mcu: ThreadMcu) -> None:
    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        link = SerialLink(str(dev))
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(2.0)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        assert not link.connected

    run(body)


def test_link_counters_include_every_decoder_counter() -> None:
    import dataclasses

    link = SerialLink("unused")
    frame = fp.encode(fp.Arm())
    link._decoder.feed(b"\x00\x01\x02\x00" + frame)
    c = link.counters.as_dict()
    assert set(c) == {f.name for f in dataclasses.fields(LinkCounters)}
    assert c["frames_in"] == 1 and c["framing_errors"] == 1 and c["resyncs"] == 1
    assert c["bytes_in"] == 4 + len(frame)  # the bad frame's 4 bytes and the good one
    assert c == dataclasses.asdict(link.counters) and list(c) == [
        f.name for f in dataclasses.fields(LinkCounters)
    ]
    assert link._decoder.counters.as_dict() == dataclasses.asdict(link._decoder.counters)


def test_second_link_on_the_same_port_is_refused_naming_it(mcu: ThreadMcu) -> None:
    # pyserial's exclusive open: a second daemon on the same port retries with one clear error, and gets
    # the port as soon as the first lets it go
    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        first = SerialLink(str(dev))
        second = SerialLink(str(dev), backoff_max_s=0.05)
        t1 = asyncio.create_task(first.run())
        assert await first.wait_connected(2.0)
        t2 = asyncio.create_task(second.run())
        assert await _until(lambda: second.counters.open_failures >= 2, 2.0)
        assert not second.connected and first.connected
        assert str(dev) in second.last_error
        assert "in use" in second.last_error or "busy" in second.last_error, second.last_error
        await first.close()
        await t1
        assert await second.wait_connected(2.0)  # the lock went with the first link
        await second.close()
        await t2

    run(body)


def test_link_configures_the_port_at_its_baud_8n1_without_flow_control(mcu: ThreadMcu) -> None:
    import termios

    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        assert await _until(lambda: mcu.slave is not None, 2.0)
        assert mcu.slave is not None
        before = termios.tcgetattr(mcu.slave)
        assert before[4] != termios.B115200  # a new pty's speed is not the one asked for
        link = SerialLink(str(dev), 115_200)
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(2.0)
        iflag, _oflag, cflag, lflag, ispeed, ospeed, _cc = termios.tcgetattr(mcu.slave)
        assert ispeed == ospeed == termios.B115200
        assert cflag & termios.CSIZE == termios.CS8
        assert not cflag & (termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
        assert not iflag & (termios.IXON | termios.IXOFF)
        assert not lflag & (termios.ICANON | termios.ECHO)
        await link.close()
        await task

    run(body)


def test_missing_low_latency_mode_is_logged_once_and_harmless(
    mcu: ThreadMcu, caplog: pytest.LogCaptureFixture
) -> None:
    # a pseudo-terminal has no ASYNC_LOW_LATENCY (TIOCGSERIAL fails): said once, however often it reopens
    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        rec = HostRecorder()
        link = SerialLink(str(dev), 1_000_000, rec.on_message, on_state=rec.on_state, backoff_max_s=0.05)
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(2.0)
        for _ in range(2):
            mcu.unplug()
            assert await _until(lambda: not link.connected, 1.0)
            mcu.plug()
            assert await link.wait_connected(2.0)
        await _session_works(link, rec)
        assert link.counters.reconnects == 2
        await link.close()
        await task

    caplog.set_level(logging.INFO, logger="onboard.link")
    run(body)
    notes = [r.getMessage() for r in caplog.records if "no low-latency mode" in r.getMessage()]
    assert len(notes) == 1 and str(dev) in notes[0], notes


def test_polled_link_delivers_only_at_poll_and_reconnects_polled(mcu: ThreadMcu) -> None:
    """polled=True (the daemon's board): nothing is decoded between polls; a 10 ms poller (the tick) runs the
    whole session; an unplug is noticed at a poll, and the reopened device is polled too."""
    dev = mcu.path
    mcu.plug()

    async def body() -> None:
        rec = HostRecorder()
        link = SerialLink(str(dev), 1_000_000, rec.on_message, on_state=rec.on_state, backoff_max_s=0.1,
                          polled=True)  # fmt: skip
        task = asyncio.create_task(link.run())
        assert await link.wait_connected(2.0)
        link.send(HOST_HELLO)
        await asyncio.sleep(0.1)
        assert rec.messages == []  # the Hello reply waits in the kernel until a poll
        assert link.poll() >= 1 and rec.of(fp.Hello)
        polls = 0

        async def ticker() -> None:
            nonlocal polls
            while True:
                link.poll()
                polls += 1
                await asyncio.sleep(0.01)

        tick = asyncio.create_task(ticker())
        await _session_works(link, rec)
        mcu.unplug()
        assert await _until(lambda: not link.connected, 1.0)
        await asyncio.sleep(0.05)
        mcu.plug()
        assert await link.wait_connected(2.0)
        await _session_works(link, rec)  # the reopened device is read by the polls as well
        assert link.counters.reconnects == 1 and link.counters.crc_errors == 0
        tick.cancel()
        await link.close()
        await asyncio.wait_for(task, 1.0)

    run(body)
