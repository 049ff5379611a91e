"""The daemon's serial transport to the STM32: open, decode, send, notice a vanished device, reopen.

    link = SerialLink("/dev/stm32", 1_000_000, on_message=handle)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run())          # runs until link.close(); never raises for device trouble
        await link.wait_connected(2.0)
        ack = await link.request(Arm())     # SPEC.md §6: retransmitted until its Ack arrives
        link.send(TorqueCommand(...))       # False (and counted) while the device is away
    link.counters.as_dict()

Each received message is passed to ``on_message`` (a plain function, called on the event loop; keep it short).
``polled=True``: the device is read only when :meth:`SerialLink.poll` is called (the daemon's tick: telemetry
is consumed there anyway), not on every frame's arrival: one event-loop wake-up fewer per frame (200 a second
at the paper's telemetry rate; docs/daemon.md, "CPU"); a vanished device is then noticed at the next poll.
Links that cannot be polled (not :class:`~onboard.link.bytelink.PolledReads`) are read on arrival.
``on_state(connected: bool, reason: str)`` is called on every connect and disconnect. A vanished device
(EOF/EIO on read, EIO on write) is noticed as soon as the kernel reports it; the link then reopens the device
with exponential backoff (``backoff_min_s`` doubling up to ``backoff_max_s``) until it is back. Frames are
never queued while disconnected: a late torque command is worse than none.

The default device is a :class:`SerialByteLink`: opened by pyserial with an exclusive lock (a second daemon
on the same port gets ``cannot open: DEVICE: in use ...`` and keeps retrying), 8N1, no flow control, and the
driver's low-latency mode where it has one (said once in the log where it has not, as on a pseudo-terminal).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from firmware_protocol import Ack, Decoder, Encoder, Hello, Message, Ping, Pong, encode
from onboard.link.bytelink import ByteLink, LinkClosed, LinkUnavailable, PolledReads, SerialByteLink

log = logging.getLogger("onboard.link")


@dataclass
class LinkCounters:
    """Everything the link has counted since it was created (a snapshot; see :attr:`SerialLink.counters`).

    frames_in/out, bytes_in/out: delivered and sent. crc_errors ... seq_lost: the decoder's (SPEC.md §9).
    connects: successful opens; reconnects: opens after a lost connection; disconnects: connections lost;
    open_failures: failed open attempts; write_errors: writes that found the device gone; tx_dropped: sends
    refused because the link was down or its buffer full; callback_errors: exceptions raised by on_message.
    """

    frames_in: int = 0
    frames_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    length_errors: int = 0
    version_errors: int = 0
    unknown_type: int = 0
    bytes_dropped: int = 0
    resyncs: int = 0
    seq_lost: int = 0
    connects: int = 0
    reconnects: int = 0
    disconnects: int = 0
    open_failures: int = 0
    write_errors: int = 0
    tx_dropped: int = 0
    callback_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)  # the fields (ints): dataclasses.asdict's result, without its deep copy


_FROM_DECODER = {"frames": "frames_in"}
"""DecoderCounters names that LinkCounters spells differently; the others are the same."""


class SerialLink:
    """Asyncio transport to the MCU over a :class:`ByteLink` (by default a :class:`SerialByteLink`)."""

    def __init__(
        self,
        device: str,
        baud: int = 1_000_000,
        on_message: Callable[[Message], None] | None = None,
        *,
        on_state: Callable[[bool, str], None] | None = None,
        link_factory: Callable[[], ByteLink] | None = None,
        backoff_min_s: float = 0.05,
        backoff_max_s: float = 1.0,
        polled: bool = False,
    ) -> None:
        self.device = device
        self.baud = baud
        self.on_message = on_message
        self.on_state = on_state
        self._factory = link_factory or (lambda: SerialByteLink(device, baud))
        self.backoff_min_s = backoff_min_s
        self.backoff_max_s = backoff_max_s
        self._decoder = Decoder()
        self._encoder = Encoder()
        self._link: ByteLink | None = None
        self._c = LinkCounters()
        self._connected = asyncio.Event()
        self._closing = False
        self._wake = asyncio.Event()
        self._pending: list[tuple[Callable[[Message], bool], asyncio.Future[Message]]] = []
        self.last_rx_monotonic: float | None = None
        """time.monotonic() of the last frame received (None before the first)."""
        self.last_error = ""
        self._tasks: set[asyncio.Task[None]] = set()
        self._low_latency_noted = False
        self.polled = polled
        self._polled_link: PolledReads | None = None

    # -- state
    @property
    def connected(self) -> bool:
        return self._link is not None and self._link.is_open

    @property
    def counters(self) -> LinkCounters:
        c = self._c.as_dict()
        for name, value in self._decoder.counters.as_dict().items():
            c[_FROM_DECODER.get(name, name)] = value
        return LinkCounters(**c)

    async def wait_connected(self, timeout: float | None = None) -> bool:
        """True once connected (at once if already), False after ``timeout`` seconds."""
        try:
            await asyncio.wait_for(self._connected.wait(), timeout)
        except asyncio.TimeoutError:
            return False
        return True

    # -- sending
    def send(self, message: Message) -> int | None:
        """Stamp the next seq, encode and write. Returns the seq, or None if not sent (down, buffer full)."""
        link = self._link
        if link is None or not link.is_open:
            self._c.tx_dropped += 1
            return None
        stamped = self._encoder.stamp(message)
        frame = encode(stamped)
        try:
            link.write(frame)
        except LinkClosed as e:
            self._c.write_errors += 1
            self._c.tx_dropped += 1
            self._lost(link, str(e))
            return None
        except BufferError:
            self._c.tx_dropped += 1
            return None
        self._c.frames_out += 1
        self._c.bytes_out += len(frame)
        return stamped.seq

    async def request(self, message: Message, timeout_s: float = 0.05, retries: int = 5) -> Message | None:
        """Send and wait for the reply of SPEC.md §6 (Ack for Arm/Disarm/Config, Hello for Hello, Pong for
        Ping), retransmitting with a new seq up to ``retries`` times. None if no reply came."""
        loop = asyncio.get_running_loop()
        for _ in range(retries + 1):
            fut: asyncio.Future[Message] = loop.create_future()
            seq = self.send(message)
            if seq is not None:
                match = _reply_matcher(message, seq)
                entry = (match, fut)
                self._pending.append(entry)
                try:
                    return await asyncio.wait_for(fut, timeout_s)
                except asyncio.TimeoutError:
                    pass
                finally:
                    if entry in self._pending:
                        self._pending.remove(entry)
            else:
                await asyncio.sleep(timeout_s)
        return None

    # -- running
    async def run(self) -> None:
        """Open, read and reopen until :meth:`close`. Device trouble is logged and counted, never raised."""
        backoff = self.backoff_min_s
        was_connected = False
        self._closing = False
        try:
            while not self._closing:
                link = self._factory()
                try:
                    await link.open()
                except (LinkUnavailable, OSError) as e:
                    self._c.open_failures += 1
                    if self._c.open_failures == 1 or self.last_error != str(e):
                        log.warning("serial link: cannot open: %s (retrying)", e)
                    self.last_error = str(e)
                    await self._sleep(backoff)
                    backoff = min(backoff * 2, self.backoff_max_s)
                    continue
                backoff = self.backoff_min_s
                self._decoder.reset()
                self._polled_link = link if self.polled and isinstance(link, PolledReads) else None
                if self._polled_link is not None:
                    self._polled_link.set_reading_paused(True)
                self._link = link
                self._c.connects += 1
                if was_connected:
                    self._c.reconnects += 1
                was_connected = True
                self._connected.set()
                log.info("serial link: connected to %s at %d baud", self.device, self.baud)
                self._note_low_latency(link)
                self._notify(True, "opened")
                reason = await self._read_loop(link)
                await self._drop_link(link, reason)
        finally:  # close() or cancellation
            self._closing = True
            if self._link is not None:
                await self._drop_link(self._link, "closed")

    async def _read_loop(self, link: ByteLink) -> str:
        while not self._closing:
            try:
                data = await link.read()
            except LinkClosed as e:
                return str(e)
            except OSError as e:  # anything else the device throws at us
                return f"{type(e).__name__}: {e}"
            self._deliver(data)
        return "closed"

    def _deliver(self, data: bytes) -> int:
        n = 0
        for msg in self._decoder.feed(data):
            self.last_rx_monotonic = time.monotonic()
            self._dispatch(msg)
            n += 1
        return n

    def poll(self) -> int:
        """Polled mode: decode and dispatch whatever has arrived, now; the number of messages. 0 when not
        polled (the read loop delivers on arrival) or not connected."""
        link = self._polled_link  # checked once per link: a Protocol isinstance costs ~60 µs a call
        if link is None or self._link is None:  # not polled, or between connections
            return 0
        data = link.read_nowait()
        return self._deliver(data) if data else 0

    def _dispatch(self, msg: Message) -> None:
        for entry in list(self._pending):
            match, fut = entry
            if not fut.done() and match(msg):
                fut.set_result(msg)
                self._pending.remove(entry)
        if self.on_message is not None:
            try:
                self.on_message(msg)
            except Exception:
                self._c.callback_errors += 1
                log.exception("serial link: on_message raised (message %s)", type(msg).__name__)

    def _lost(self, link: ByteLink, reason: str) -> None:
        """A write found the device gone: close it so that the read loop ends and the link reopens."""
        if link is self._link:
            task = asyncio.get_running_loop().create_task(link.close())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _drop_link(self, link: ByteLink, reason: str) -> None:
        if self._link is link:
            self._link = None
            self._connected.clear()
            if not self._closing:
                self._c.disconnects += 1
                self.last_error = reason
                log.warning("serial link: connection lost: %s (reopening)", reason)
            self._notify(False, reason)
        with contextlib.suppress(OSError):
            await link.close()

    def _note_low_latency(self, link: ByteLink) -> None:
        """Say once per link (not on every reopen) that the device has no low-latency mode (a pty has not)."""
        why = link.low_latency_error if isinstance(link, SerialByteLink) else None
        if why is not None and not self._low_latency_noted:
            self._low_latency_noted = True
            log.info("serial link: %s: no low-latency mode (%s); running without it", self.device, why)

    def _notify(self, connected: bool, reason: str) -> None:
        if self.on_state is not None:
            try:
                self.on_state(connected, reason)
            except Exception:
                self._c.callback_errors += 1
                log.exception("serial link: on_state raised")

    async def _sleep(self, seconds: float) -> None:
        self._wake.clear()
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._wake.wait(), seconds)

    async def close(self) -> None:
        """Stop :meth:`run` (it returns) and close the device."""
        self._closing = True
        self._wake.set()
        link = self._link
        if link is not None:
            await link.close()


def _reply_matcher(request: Message, seq: int) -> Callable[[Message], bool]:
    if isinstance(request, Hello):
        return lambda m: isinstance(m, Hello)
    if isinstance(request, Ping):
        t = request.host_time_us
        return lambda m: isinstance(m, Pong) and m.host_time_us == t
    kind = request.TYPE
    return lambda m: isinstance(m, Ack) and m.acked_type == kind and m.acked_seq == seq
