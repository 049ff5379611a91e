"""Byte links: the smallest interface the serial transport needs, and three implementations.

A :class:`ByteLink` is an opened, full-duplex byte stream with asyncio reads and non-blocking writes:

- ``await open()``: raises :class:`LinkUnavailable` if the device is not there (yet);
- ``await read() -> bytes``: waits for at least one byte; raises :class:`LinkClosed` when the device vanished
  (EOF or EIO, as a USB unplug or a closed pseudo-terminal looks) or the link was closed, after delivering the
  bytes that arrived before;
- ``write(data)``: queues the bytes without blocking (a bounded buffer drained by the event loop); raises
  :class:`LinkClosed` when the device vanished (EIO) or the link is closed;
- ``await close()``: idempotent; a pending ``read()`` raises :class:`LinkClosed`.

The descriptor links (:class:`SerialByteLink`, :class:`PtyByteLink`) can also be *polled*
(:class:`PolledReads`): ``set_reading_paused(True)`` stops reading on every arrival (no event-loop wake-up per
frame), and ``read_nowait()`` returns what has arrived, from the caller's own schedule (the daemon's tick);
a vanished device is still latched, and the pending ``read()`` then raises :class:`LinkClosed`.

Implementations: :class:`SerialByteLink` (any tty device: a USB-UART bridge, the Jetson's UART, or the slave
side of a pseudo-terminal; opened and configured by pyserial, read on its descriptor with
``loop.add_reader``), :class:`PtyByteLink` (the master side of a pseudo-terminal it creates: what an MCU
simulator holds), :class:`MemoryByteLink` (an in-process pair) and :class:`MemoryDevice` (a pluggable
in-memory device for reconnect tests). All pass the same contract tests (tests/test_link_bytelink.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import os
import select
import stat
import termios
from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import serial


class LinkError(OSError):
    """Base of the link's errors (an OSError, as device failures are)."""


class LinkUnavailable(LinkError):
    """The device cannot be opened (absent, busy, not a tty, unsupported baud)."""


class LinkClosed(LinkError):
    """The device vanished (EOF/EIO) or the link was closed."""


DEFAULT_MAX_WRITE_BUFFER = 64 * 1024


class ByteLink(ABC):
    """An opened byte stream (see the module docstring for the contract)."""

    @abstractmethod
    async def open(self) -> None: ...

    @abstractmethod
    async def read(self) -> bytes: ...

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    @abstractmethod
    async def close(self) -> None: ...

    @property
    @abstractmethod
    def is_open(self) -> bool: ...


@runtime_checkable
class PolledReads(Protocol):
    """A byte link that can be read on the caller's schedule instead of on every arrival."""

    def set_reading_paused(self, paused: bool) -> None: ...

    def read_nowait(self) -> bytes: ...


class _FdByteLink(ByteLink):
    """Shared machinery of the file-descriptor links: reader callback, bounded write buffer, failure latch."""

    def __init__(self, name: str, max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER) -> None:
        self.name = name
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._rx = bytearray()
        self._rx_event = asyncio.Event()
        self._tx = bytearray()
        self._max_tx = max_write_buffer
        self._failure: str | None = None  # set once: why the link is unusable
        self._writer_registered = False
        self._paused = False  # polled: no reader callback (see set_reading_paused)
        self._poller: select.poll | None = None  # polled: readiness of the descriptor, without waiting

    @property
    def is_open(self) -> bool:
        return self._fd is not None and self._failure is None

    @property
    def failure(self) -> str | None:
        return self._failure

    def _attach(self, fd: int) -> None:
        self._loop = asyncio.get_running_loop()
        self._fd = fd
        self._failure = None
        self._rx_event = asyncio.Event()
        self._poller = None
        if not self._paused:
            self._loop.add_reader(fd, self._on_readable)

    def set_reading_paused(self, paused: bool) -> None:
        """Polled mode: True stops the reader callback (bytes wait in the kernel for :meth:`read_nowait`);
        False reads on every arrival again. Holds across reopen."""
        if paused == self._paused:
            return
        self._paused = paused
        if self._fd is None or self._failure is not None or self._loop is None or self._loop.is_closed():
            return
        if paused:
            self._loop.remove_reader(self._fd)
        else:
            self._loop.add_reader(self._fd, self._on_readable)

    def read_nowait(self) -> bytes:
        """What has arrived (bytes already buffered, then the descriptor's pending ones), without waiting;
        b"" if nothing. EOF or a read error latches the failure as :meth:`read` would (the bytes before it
        are returned, the pending :meth:`read` raises :class:`LinkClosed`)."""
        out = bytes(self._rx)
        self._rx.clear()
        fd = self._fd
        if fd is None or self._failure is not None:
            return out
        if self._poller is None:
            self._poller = select.poll()
            self._poller.register(fd, select.POLLIN | select.POLLERR | select.POLLHUP)
        # a tty in raw mode (VMIN 0) reads 0 bytes both when idle and at EOF: read only what poll calls ready
        if not self._poller.poll(0):
            return out
        try:
            data = os.read(fd, 65536)
        except (BlockingIOError, InterruptedError):
            return out
        except OSError as e:
            self._fail(f"read: {e.strerror or e}")
            return out
        if not data:
            self._fail("read: end of file")
            return out
        return out + data if out else data

    def _fail(self, why: str) -> None:
        if self._failure is None:
            self._failure = why
        self._detach_callbacks()
        self._rx_event.set()

    def _detach_callbacks(self) -> None:
        if self._fd is not None and self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self._fd)
            if self._writer_registered:
                self._loop.remove_writer(self._fd)
        self._writer_registered = False

    def _release(self, fd: int) -> None:
        """Close the descriptor (a link that opened it through a library closes it there)."""
        with contextlib.suppress(OSError):
            os.close(fd)

    def _on_readable(self) -> None:
        assert self._fd is not None
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._fail(f"read: {e.strerror or e}")
            return
        if not data:
            self._fail("read: end of file")
            return
        self._rx += data
        self._rx_event.set()

    async def read(self) -> bytes:
        while not self._rx:
            if self._failure is not None or self._fd is None:
                raise LinkClosed(f"{self.name}: {self._failure or 'not open'}")
            self._rx_event.clear()
            await self._rx_event.wait()
        data = bytes(self._rx)
        self._rx.clear()
        return data

    def write(self, data: bytes) -> None:
        if self._failure is not None or self._fd is None:
            raise LinkClosed(f"{self.name}: {self._failure or 'not open'}")
        if self._tx:
            if len(self._tx) + len(data) > self._max_tx:
                raise BufferError(f"{self.name}: write buffer full ({len(self._tx)} bytes)")
            self._tx += data
            return
        try:
            n = os.write(self._fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as e:
            self._fail(f"write: {e.strerror or e}")
            raise LinkClosed(f"{self.name}: write: {e.strerror or e}") from None
        if n < len(data):
            self._tx += data[n:]
            assert self._loop is not None
            self._loop.add_writer(self._fd, self._on_writable)
            self._writer_registered = True

    def _on_writable(self) -> None:
        assert self._fd is not None and self._loop is not None
        try:
            n = os.write(self._fd, self._tx)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._fail(f"write: {e.strerror or e}")
            return
        del self._tx[:n]
        if not self._tx:
            self._loop.remove_writer(self._fd)
            self._writer_registered = False

    async def close(self) -> None:
        if self._fd is None:
            return
        self._detach_callbacks()
        fd, self._fd = self._fd, None
        if self._tx and self._failure is None:  # best effort: a last Disarm must not die in our buffer
            with contextlib.suppress(OSError):
                os.write(fd, self._tx)
        self._tx.clear()
        self._release(fd)
        if self._failure is None:
            self._failure = "closed"
        self._rx_event.set()


_BAUDS = {
    int(name[1:]): getattr(termios, name) for name in dir(termios) if name[:1] == "B" and name[1:].isdigit()
}


def configure_raw(fd: int, baud: int) -> None:
    """8N1 raw mode at ``baud``, no flow control, no echo, no line discipline; flush stale bytes."""
    speed = _BAUDS.get(baud)
    if speed is None:
        raise LinkUnavailable(f"unsupported baud rate {baud} (termios has {sorted(_BAUDS)[-6:]}...)")
    attrs = termios.tcgetattr(fd)
    iflag, oflag, cflag, lflag = attrs[0], attrs[1], attrs[2], attrs[3]
    iflag &= ~(
        termios.IGNBRK
        | termios.BRKINT
        | termios.PARMRK
        | termios.ISTRIP
        | termios.INLCR
        | termios.IGNCR
        | termios.ICRNL
        | termios.IXON
        | termios.IXOFF
        | termios.IXANY
    )
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc = attrs[6]
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
    termios.tcflush(fd, termios.TCIOFLUSH)


class SerialByteLink(_FdByteLink):
    """A tty device (USB-UART bridge, on-board UART, or a pseudo-terminal's slave) opened and configured by
    pyserial (``serial.Serial``): ``baud`` (one termios knows), 8N1, no flow control, and ASYNC_LOW_LATENCY
    (TIOCSSERIAL) where the driver has it (ttyUSB/ttyACM; not a pseudo-terminal: then
    :attr:`low_latency_error` says why, and the link works without it). Read and written on the port's
    non-blocking file descriptor with ``loop.add_reader``, so that an unplug shows at once. ``exclusive``:
    pyserial's exclusive lock (flock; it holds against root too) and TIOCEXCL, so a second daemon, or a
    terminal program, cannot open the same port; the second open fails with :class:`LinkUnavailable`
    naming the port."""

    def __init__(
        self,
        device: str,
        baud: int = 1_000_000,
        *,
        exclusive: bool = True,
        low_latency: bool = True,
        max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER,
    ) -> None:
        super().__init__(device, max_write_buffer)
        self.device = device
        self.baud = baud
        self.exclusive = exclusive
        self.low_latency = low_latency
        self.low_latency_error: str | None = None
        """After :meth:`open`: why low-latency mode could not be set (None: set, or not asked for)."""
        self._port: serial.Serial | None = None

    async def open(self) -> None:
        if self._fd is not None:
            await self.close()
        if self.baud not in _BAUDS:
            raise LinkUnavailable(
                f"{self.device}: unsupported baud rate {self.baud} (termios has {sorted(_BAUDS)[-6:]}...)"
            )
        try:
            mode = os.stat(self.device).st_mode
        except OSError as e:
            raise LinkUnavailable(f"{self.device}: {e.strerror or e}") from None
        if not stat.S_ISCHR(mode):
            raise LinkUnavailable(f"{self.device}: not a tty (not a character device)")
        port = serial.Serial(
            None,  # not opened yet: configured first, then opened (and configured) by open()
            self.baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=0,
            xonxoff=False,
            rtscts=False,
            dsrdtr=False,
            exclusive=self.exclusive,
        )
        port.port = self.device
        try:
            port.open()
        except serial.SerialException as e:
            raise LinkUnavailable(_open_error(self.device, e)) from None
        try:
            fd = port.fileno()
            if not os.isatty(fd):
                raise LinkUnavailable(f"{self.device}: not a tty")
            os.set_blocking(fd, False)
            if self.exclusive:
                fcntl.ioctl(fd, termios.TIOCEXCL)
        except OSError as e:
            with contextlib.suppress(OSError):
                port.close()
            if isinstance(e, LinkUnavailable):
                raise
            raise LinkUnavailable(f"{self.device}: {e.strerror or e}") from None
        self.low_latency_error = None
        if self.low_latency:
            try:
                port.set_low_latency_mode(True)
            except ValueError as e:  # pyserial's report of a failed TIOCGSERIAL/TIOCSSERIAL
                self.low_latency_error = str(e)
        self._port = port
        self._attach(fd)

    def _release(self, fd: int) -> None:
        port, self._port = self._port, None
        if port is None:
            super()._release(fd)
            return
        with contextlib.suppress(OSError):
            port.close()


def _open_error(device: str, e: serial.SerialException) -> str:
    """One line for a failed pyserial open: the device, then what is wrong."""
    if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):  # the exclusive flock is held
        return f"{device}: in use: another process (a second daemon?) holds it exclusively"
    if e.errno == errno.EBUSY:  # TIOCEXCL of another process
        return f"{device}: busy: another process holds it exclusively (TIOCEXCL)"
    if e.errno is not None:
        return f"{device}: {os.strerror(e.errno)}"
    return f"{device}: {e}"


class PtyByteLink(_FdByteLink):
    """The master side of a new pseudo-terminal; :attr:`slave_path` is the device to give the daemon.

    ``keep_slave_open`` (default): hold a descriptor of the slave too, so that the daemon closing and
    reopening the device does not end the pseudo-terminal (reads on the master would otherwise fail with
    EIO). Closing this link is what a USB unplug looks like to the daemon: its reads fail with EIO at once.
    """

    def __init__(
        self, *, keep_slave_open: bool = True, max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER
    ) -> None:
        super().__init__("pty", max_write_buffer)
        self.keep_slave_open = keep_slave_open
        self.slave_path = ""
        self._slave_fd: int | None = None

    async def open(self) -> None:
        if self._fd is not None:
            await self.close()
        master, slave = os.openpty()
        try:
            configure_raw(slave, 1_000_000)
            os.set_blocking(master, False)
            self.slave_path = os.ttyname(slave)
        except (OSError, termios.error):
            os.close(master)
            os.close(slave)
            raise
        self.name = f"pty {self.slave_path}"
        if self.keep_slave_open:
            self._slave_fd = slave
        else:
            os.close(slave)
        self._attach(master)

    async def close(self) -> None:
        await super().close()
        if self._slave_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._slave_fd)
            self._slave_fd = None


class MemoryByteLink(ByteLink):
    """One end of an in-process byte pipe; make both ends with :meth:`pair`. Writes land in the peer's buffer
    at once. Closing either end (or :meth:`vanish`) makes both ends report :class:`LinkClosed`."""

    def __init__(self, name: str = "memory", max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER) -> None:
        self.name = name
        self.peer: MemoryByteLink | None = None
        self._rx = bytearray()
        self._event = asyncio.Event()
        self._opened = False
        self._failure: str | None = None
        self._max = max_write_buffer

    @classmethod
    def pair(cls, name: str = "memory") -> tuple[MemoryByteLink, MemoryByteLink]:
        a, b = cls(f"{name}:a"), cls(f"{name}:b")
        a.peer, b.peer = b, a
        return a, b

    @property
    def is_open(self) -> bool:
        return self._opened and self._failure is None

    async def open(self) -> None:
        if self._failure is not None or self.peer is None:
            raise LinkUnavailable(f"{self.name}: {self._failure or 'no peer'}")
        self._opened = True

    async def read(self) -> bytes:
        while not self._rx:
            if self._failure is not None or not self._opened:
                raise LinkClosed(f"{self.name}: {self._failure or 'not open'}")
            self._event.clear()
            await self._event.wait()
        data = bytes(self._rx)
        self._rx.clear()
        return data

    def write(self, data: bytes) -> None:
        if self._failure is not None or not self._opened or self.peer is None:
            raise LinkClosed(f"{self.name}: {self._failure or 'not open'}")
        peer = self.peer
        if peer._failure is not None:
            raise LinkClosed(f"{self.name}: peer gone")
        if len(peer._rx) + len(data) > self._max:
            raise BufferError(f"{self.name}: write buffer full ({len(peer._rx)} bytes)")
        peer._rx += data
        peer._event.set()

    def _gone(self, why: str) -> None:
        if self._failure is None:
            self._failure = why
        self._event.set()

    def vanish(self) -> None:
        """Both ends fail as after an unplug (EIO on the other side)."""
        self._gone("vanished")
        if self.peer is not None:
            self.peer._gone("read: peer vanished (EIO)")

    async def close(self) -> None:
        self._opened = False
        self._gone("closed")
        if self.peer is not None:
            self.peer._gone("read: end of file")


class MemoryDevice:
    """A pluggable in-memory device: :meth:`factory` gives the host's link (LinkUnavailable while unplugged),
    :attr:`mcu` the device side of the current connection."""

    def __init__(self, name: str = "memdev") -> None:
        self.name = name
        self.plugged = False
        self.mcu: MemoryByteLink | None = None
        self._host: MemoryByteLink | None = None
        self.opens = 0

    def plug(self) -> None:
        self.plugged = True

    def unplug(self) -> None:
        self.plugged = False
        if self.mcu is not None:
            self.mcu.vanish()

    def factory(self) -> ByteLink:
        return _MemoryHostLink(self)


class _MemoryHostLink(MemoryByteLink):
    def __init__(self, device: MemoryDevice) -> None:
        super().__init__(f"{device.name}:host")
        self._device = device

    async def open(self) -> None:
        dev = self._device
        if not dev.plugged:
            raise LinkUnavailable(f"{dev.name}: no such device (unplugged)")
        mcu = MemoryByteLink(f"{dev.name}:mcu")
        self.peer, mcu.peer = mcu, self
        self._failure = None
        mcu._opened = True
        dev.mcu = mcu
        dev.opens += 1
        await super().open()
