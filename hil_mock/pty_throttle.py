"""A pseudo-terminal that behaves like a UART: raw, throttled to its baud rate, and unpluggable.

A pseudo-terminal moves bytes as fast as the kernel copies them and ignores the baud rate the other side sets.
:class:`ThrottledPty` keeps the MCU side (the master descriptor) and limits both directions to ``baud / 10``
bytes per second (8N1: one start bit, eight data bits, one stop bit) with a token bucket, so that a frame
spends on the "wire" the time it would on a real serial line and a too-high telemetry rate shows up as
queueing.

It also keeps its own slave descriptor open: the daemon may close and reopen the device (as after a USB
replug) without the master seeing EIO. :meth:`unplug` closes both ends (the other side then reads EOF/EIO,
exactly as on a USB unplug) and :meth:`plug` opens a fresh pseudo-terminal; since the kernel may give it
another ``/dev/pts/N``, a stable symbolic link (``link_path``) is re-pointed at the current one, atomically.

No I/O multiplexing happens here: the owner's event loop calls :meth:`read_ready` when :attr:`fd` is readable
and :meth:`pump` at :meth:`next_deadline`. Times are monotonic seconds passed in by the caller.
"""

from __future__ import annotations

import contextlib
import errno
import os
import termios
import tty
from collections import deque
from dataclasses import dataclass


def bytes_per_second(baud: int) -> float:
    """8N1 framing: 10 bit times per byte."""
    return baud / 10.0


class TokenBucket:
    """Releases at most ``rate`` bytes per second, with at most ``burst`` bytes saved up while idle."""

    def __init__(self, rate_bps: float, burst: int) -> None:
        if rate_bps <= 0:
            raise ValueError(f"rate must be positive, got {rate_bps}")
        self.rate = rate_bps
        self.burst = max(1, burst)
        self._tokens = float(self.burst)
        self._t: float | None = None

    def _refill(self, now: float) -> None:
        if self._t is None:
            self._t = now
        elif now > self._t:
            self._tokens = min(float(self.burst), self._tokens + (now - self._t) * self.rate)
            self._t = now

    def available(self, now: float) -> int:
        self._refill(now)
        return int(self._tokens)

    def take(self, n: int) -> None:
        self._tokens -= n

    def time_until(self, n: int, now: float) -> float:
        """Seconds from ``now`` until ``n`` bytes (capped at the burst) may go."""
        self._refill(now)
        missing = min(n, self.burst) - self._tokens
        return 0.0 if missing <= 0 else missing / self.rate


@dataclass
class PtyCounters:
    bytes_in: int = 0
    bytes_out: int = 0
    bytes_discarded_tx: int = 0  # written while nobody read the device (a UART's bytes go into the void)
    plugs: int = 0
    unplugs: int = 0


class ThrottledPty:
    """The MCU's end of a virtual serial line.

    ``write(data)`` queues bytes; ``pump(now)`` moves what the baud rate allows to the master and returns the
    bytes that have "arrived" from the host (also rate-limited); ``read_ready()`` drains the master into the
    input queue. ``throttle=False`` passes everything through at once (a plain pseudo-terminal).
    """

    def __init__(
        self, baud: int, link_path: str | None = None, throttle: bool = True, burst_s: float = 0.002
    ) -> None:
        self.baud = baud
        self.link_path = link_path
        self.throttle = throttle
        rate = bytes_per_second(baud)
        burst = max(64, int(rate * burst_s))
        self._tx_bucket = TokenBucket(rate, burst)
        self._rx_bucket = TokenBucket(rate, burst)
        self._tx: deque[bytes] = deque()
        self._tx_len = 0
        self._rx = bytearray()
        self.counters = PtyCounters()
        self.master_fd: int | None = None
        self._slave_fd: int | None = None
        self.device: str | None = None
        self.plug()

    # -- lifecycle -----------------------------------------------------------------------------------------
    @property
    def plugged(self) -> bool:
        return self.master_fd is not None

    @property
    def fd(self) -> int | None:
        """The descriptor to watch for readability (None while unplugged)."""
        return self.master_fd

    @property
    def path(self) -> str:
        """What the host should open: the stable link if there is one, else the current /dev/pts/N."""
        assert self.device is not None or self.link_path is not None
        return self.link_path or self.device or ""

    def plug(self) -> str:
        """Open a fresh pseudo-terminal in raw mode; point the link at it. Returns the slave's path."""
        if self.master_fd is not None:
            return self.device or ""
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self.master_fd, self._slave_fd = master, slave
        self.device = os.ttyname(slave)
        if self.link_path:
            tmp = f"{self.link_path}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.device, tmp)
            os.replace(tmp, self.link_path)
        self.counters.plugs += 1
        return self.device

    def unplug(self) -> None:
        """Close both ends, like pulling the USB cable: the host reads EOF/EIO, its writes fail."""
        if self.master_fd is None:
            return
        for fd in (self._slave_fd, self.master_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master_fd = self._slave_fd = None
        self._tx.clear()
        self._tx_len = 0
        self._rx.clear()
        self.counters.unplugs += 1

    def close(self) -> None:
        self.unplug()
        if self.link_path:
            with contextlib.suppress(OSError):
                if os.path.islink(self.link_path):
                    os.unlink(self.link_path)

    # -- data ----------------------------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Queue bytes for the host. Dropped while unplugged (nobody is on the line)."""
        if self.master_fd is None or not data:
            return
        self._tx.append(bytes(data))
        self._tx_len += len(data)

    @property
    def tx_queued(self) -> int:
        return self._tx_len

    def read_ready(self) -> bool:
        """Drain the master into the input queue. False when the descriptor reported an error."""
        if self.master_fd is None:
            return False
        try:
            while True:
                chunk = os.read(self.master_fd, 65536)
                if not chunk:
                    return True
                self._rx += chunk
                if len(chunk) < 65536:
                    return True
        except BlockingIOError:
            return True
        except OSError as e:  # EIO: no slave open anywhere; cannot happen while we hold ours, but be safe
            return e.errno == errno.EIO

    @property
    def rx_pending(self) -> int:
        """The host's bytes read from the device that the line has not delivered yet."""
        return len(self._rx)

    def pump(self, now: float) -> bytes:
        """Send what the line allows now; return the host's bytes that have arrived by now."""
        self._send(now)
        if not self._rx:
            return b""
        if not self.throttle:
            out = bytes(self._rx)
            self._rx.clear()
        else:
            n = min(len(self._rx), self._rx_bucket.available(now))
            if n <= 0:
                return b""
            self._rx_bucket.take(n)
            out = bytes(self._rx[:n])
            del self._rx[:n]
        self.counters.bytes_in += len(out)
        return out

    def _send(self, now: float) -> None:
        if self.master_fd is None:
            return
        while self._tx:
            head = self._tx[0]
            n = len(head) if not self.throttle else min(len(head), self._tx_bucket.available(now))
            if n <= 0:
                return
            try:
                written = os.write(self.master_fd, head[:n])
            except BlockingIOError:
                written = 0
            except OSError:
                written = -1
            if written <= 0:
                # The kernel's buffer is full: nobody is reading the device. A real UART's bytes would just
                # leave the pin; drop what is queued and the stale input of our own slave end.
                self.counters.bytes_discarded_tx += self._tx_len
                self._tx.clear()
                self._tx_len = 0
                if self._slave_fd is not None:
                    with contextlib.suppress(OSError):
                        termios.tcflush(self._slave_fd, termios.TCIFLUSH)
                return
            if self.throttle:
                self._tx_bucket.take(written)
            self.counters.bytes_out += written
            self._tx_len -= written
            if written == len(head):
                self._tx.popleft()
            else:
                self._tx[0] = head[written:]

    def next_deadline(self, now: float) -> float | None:
        """When :meth:`pump` next has something to do (None: nothing queued)."""
        t: float | None = None
        if self._tx and self.master_fd is not None:
            t = now + (self._tx_bucket.time_until(len(self._tx[0]), now) if self.throttle else 0.0)
        if self._rx:
            r = now + (self._rx_bucket.time_until(len(self._rx), now) if self.throttle else 0.0)
            t = r if t is None else min(t, r)
        return t
