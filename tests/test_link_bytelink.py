"""One contract for every ByteLink: a real pseudo-terminal (SerialByteLink on the slave, PtyByteLink on the
master) and the in-memory pair run through the same tests."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import asynccontextmanager
from typing import Any

import pytest

from onboard.link import (
    ByteLink,
    LinkClosed,
    LinkUnavailable,
    MemoryByteLink,
    MemoryDevice,
    PolledReads,
    PtyByteLink,
    SerialByteLink,
)

KINDS = ["pty", "memory"]


@asynccontextmanager
async def make_pair(kind: str) -> AsyncIterator[tuple[ByteLink, ByteLink]]:
    """(link under test, its peer), both open."""
    if kind == "pty":
        peer: ByteLink = PtyByteLink()
        await peer.open()
        assert isinstance(peer, PtyByteLink)
        link: ByteLink = SerialByteLink(peer.slave_path, 1_000_000)
        await link.open()
    else:
        link, peer = MemoryByteLink.pair()
        await link.open()
        await peer.open()
    try:
        yield link, peer
    finally:
        await link.close()
        await peer.close()


def unavailable(kind: str) -> ByteLink:
    if kind == "pty":
        return SerialByteLink("/nonexistent/tty", 1_000_000)
    return MemoryDevice().factory()  # never plugged


def run(coro: Callable[[], Coroutine[Any, Any, None]]) -> None:
    asyncio.run(asyncio.wait_for(coro(), 10))


async def read_exactly(link: ByteLink, n: int, timeout: float = 2.0) -> bytes:
    buf = bytearray()
    deadline = time.monotonic() + timeout
    while len(buf) < n:
        buf += await asyncio.wait_for(link.read(), max(0.0, deadline - time.monotonic()))
    return bytes(buf)


@pytest.mark.parametrize("kind", KINDS)
def test_bytes_flow_both_ways_unchanged(kind: str) -> None:
    async def body() -> None:
        async with make_pair(kind) as (link, peer):
            assert link.is_open and peer.is_open
            every = bytes(range(256)) * 4
            link.write(every)
            assert await read_exactly(peer, len(every)) == every
            peer.write(every[::-1])
            assert await read_exactly(link, len(every)) == every[::-1]

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_bulk_transfer_with_write_buffering(kind: str) -> None:
    async def body() -> None:
        async with make_pair(kind) as (link, peer):
            data = os.urandom(48 * 1000)  # 1000 telemetry frames' worth, faster than a pty drains at once
            reader = asyncio.create_task(read_exactly(peer, len(data), timeout=5))
            for i in range(0, len(data), 4800):
                link.write(data[i : i + 4800])
                await asyncio.sleep(0)
            assert await reader == data

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_peer_vanishing_is_reported_within_100ms(kind: str) -> None:
    async def body() -> None:
        async with make_pair(kind) as (link, peer):
            pending = asyncio.create_task(link.read())
            await asyncio.sleep(0.02)
            t0 = time.monotonic()
            await peer.close()  # a USB unplug / the other end closing the pseudo-terminal
            with pytest.raises(LinkClosed):
                await asyncio.wait_for(pending, 1.0)
            assert time.monotonic() - t0 < 0.1
            assert not link.is_open
            with pytest.raises(LinkClosed):
                link.write(b"\x00after\x00")

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_write_to_vanished_peer_raises_link_closed(kind: str) -> None:
    async def body() -> None:
        async with make_pair(kind) as (link, peer):
            await peer.close()
            await asyncio.sleep(0.01)
            with pytest.raises(LinkClosed):
                link.write(b"\x00x\x00")
                await asyncio.sleep(0.01)
                link.write(b"\x00x\x00")  # the first write may only have been buffered

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_close_wakes_pending_read_and_is_idempotent(kind: str) -> None:
    async def body() -> None:
        async with make_pair(kind) as (link, _peer):
            pending = asyncio.create_task(link.read())
            await asyncio.sleep(0.01)
            await link.close()
            with pytest.raises(LinkClosed):
                await asyncio.wait_for(pending, 1.0)
            await link.close()
            assert not link.is_open
            with pytest.raises(LinkClosed):
                link.write(b"x")
            with pytest.raises(LinkClosed):
                await link.read()

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_open_of_absent_device_raises_unavailable(kind: str) -> None:
    async def body() -> None:
        link = unavailable(kind)
        with pytest.raises(LinkUnavailable):
            await link.open()
        assert not link.is_open
        with pytest.raises(LinkClosed):
            link.write(b"x")

    run(body)


@pytest.mark.parametrize("kind", KINDS)
def test_errors_are_oserrors(kind: str) -> None:
    assert issubclass(LinkClosed, OSError) and issubclass(LinkUnavailable, OSError)


def test_serial_link_refuses_non_tty_and_bad_baud(tmp_path: Any) -> None:
    async def body() -> None:
        f = tmp_path / "plain"
        f.write_bytes(b"")
        with pytest.raises(LinkUnavailable, match="not a tty"):
            await SerialByteLink(str(f)).open()
        pty = PtyByteLink()
        await pty.open()
        with pytest.raises(LinkUnavailable, match="baud"):
            await SerialByteLink(pty.slave_path, 1_234_567).open()
        await pty.close()

    run(body)


def test_pty_survives_daemon_reopening() -> None:
    # PtyByteLink keeps its own slave descriptor: the host closing and reopening does not end the pty
    async def body() -> None:
        pty = PtyByteLink()
        await pty.open()
        for _ in range(3):
            host = SerialByteLink(pty.slave_path)
            await host.open()
            host.write(b"ping")
            assert await read_exactly(pty, 4) == b"ping"
            pty.write(b"pong")
            assert await read_exactly(host, 4) == b"pong"
            await host.close()
            await asyncio.sleep(0.01)
            assert pty.is_open
        await pty.close()

    run(body)


# ----------------------------------------------------------------------------- polled reads (fd links)


def test_polled_link_reads_only_when_asked_and_still_latches_a_vanished_device() -> None:
    async def body() -> None:
        async with make_pair("pty") as (link, peer):
            assert isinstance(link, PolledReads) and isinstance(peer, PolledReads)
            link.set_reading_paused(True)
            assert link.read_nowait() == b""
            peer.write(b"\x00abc\x00")
            pending = asyncio.create_task(link.read())
            await asyncio.sleep(0.05)
            assert not pending.done()  # paused: the arrival did not wake the reader
            assert link.read_nowait() == b"\x00abc\x00"  # the bytes waited in the kernel
            assert link.read_nowait() == b""
            peer.write(b"more")
            await asyncio.sleep(0.02)
            assert link.read_nowait() == b"more"
            await peer.close()  # unplug: noticed by the next poll
            await asyncio.sleep(0.02)
            assert link.is_open  # nobody has looked yet
            assert link.read_nowait() == b""
            assert not link.is_open
            with pytest.raises(LinkClosed):
                await asyncio.wait_for(pending, 1.0)

    run(body)


def test_resumed_reading_delivers_on_arrival_again() -> None:
    async def body() -> None:
        async with make_pair("pty") as (link, peer):
            assert isinstance(link, PolledReads)
            link.set_reading_paused(True)
            peer.write(b"one")
            await asyncio.sleep(0.02)
            link.set_reading_paused(False)
            assert await read_exactly(link, 3) == b"one"
            peer.write(b"two")
            assert await read_exactly(link, 3) == b"two"

    run(body)
