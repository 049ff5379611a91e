"""An impaired network between a robot and the router: a userspace TCP proxy with delay, jitter, loss and
outages as TCP would show them (docs/hil.md, "The impaired network").

The daemon's Zenoh session talks TCP to the router, so the impairment must be one a byte stream can have:

- **latency**: every chunk of bytes read on one direction of a connection is forwarded ``delay_s +
  jitter_s·U`` (U uniform in [0, 1), a seeded stream per connection and direction, as hil_mock/network.py)
  after it arrived, but never before the previous chunk of that direction: a byte stream cannot reorder,
  so a chunk that drew a long latency holds back the ones behind it.
- **loss**: ``loss`` is the probability that a TCP segment (``mss_bytes`` of a chunk) is lost. TCP does
  not lose data: the sender retransmits it after the retransmission timeout, ``rto_s`` = 200 ms by default,
  Linux's minimum (TCP_RTO_MIN; on a LAN-like path the RTO is that minimum), doubling for every further
  loss of the same segment (exponential backoff), and the receiver hands nothing behind the hole to the
  application until it is filled (head-of-line blocking). So a lost segment holds its chunk and everything
  behind it by one RTO. Fast retransmit (three duplicate ACKs) and the tail-loss probe can repair a loss
  sooner when enough data follows; with one small state message every 10 ms they often cannot, and the RTO
  is the case that matters. The segments of a chunk are lost independently and retransmitted together
  (SACK): the chunk waits for the last of them. Lost ACKs are not modelled (cumulative ACKs repair them).
- **outages** ``(at_s, duration_s)`` after the start (:meth:`DirectionSchedule.set_start`): nothing is
  forwarded in the window. A transmission that would be in the network during the window is lost and
  retransmitted with the same backoff (RTO, 2·RTO, 4·RTO, ... after the first transmission), so data held
  by an outage arrives at the first retransmission after its end, not at the end itself: a 1 s outage
  delivers data sent at its beginning 1.4 s later (0.2 + 0.4 + 0.8 s). Connections are not cut: in TCP
  nothing ends a connection for minutes (tcp_retries2); what ends it is the endpoints' own liveness, Zenoh's
  lease (``zenoh.lease_ms``, 1 s in the fleet file, 10 s Zenoh's default): after an outage longer than the
  lease both ends close the session and the client opens a new one through the proxy when the outage is over
  (a connection accepted in an outage is connected upstream at its end). ``cut_after_s`` models the other
  kind of outage, a radio link that re-attaches with a new address (the carrier's NAT forgets the
  connection): every connection open that long into an outage is reset.

:class:`Impairment` and :class:`DirectionSchedule` are the pure core (no I/O; time is the caller's, any clock
consistent with the start time). :class:`NetProxy` is the shell: a TCP proxy on one selector thread
forwarding both directions of every accepted connection through its own schedules. ``hil-mock netproxy``
(hil_mock/netproxy_cli.py) runs one.
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import math
import random
import selectors
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

__all__ = [
    "MSS_BYTES",
    "RTO_MAX_S",
    "RTO_MIN_S",
    "DirectionSchedule",
    "DirectionStats",
    "Impairment",
    "ImpairmentError",
    "NetProxy",
    "ScheduleFactory",
]

RTO_MIN_S = 0.2
"""Linux's minimum retransmission timeout (TCP_RTO_MIN, include/net/tcp.h)."""
RTO_MAX_S = 120.0
"""Linux's maximum retransmission timeout (TCP_RTO_MAX): the exponential backoff stops doubling there."""
MSS_BYTES = 1448
"""A TCP segment's payload on Ethernet: MTU 1500 - 20 (IP) - 20 (TCP) - 12 (timestamps option)."""
_MAX_TRANSMISSIONS = 64  # a bound on the backoff loop (TCP itself gives up after tcp_retries2 = 15)

Direction = Literal["up", "down"]
"""``up``: from the accepted client to the upstream server (robot -> router); ``down``: back."""


class ImpairmentError(ValueError):
    """An impairment parameter out of range; ``field`` names it (``loss``, ``outages[1]``, ...)."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class Impairment:
    """One robot's link: see the module's description. Times in seconds; outages relative to the start."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    outages: tuple[tuple[float, float], ...] = ()
    """(at_s, duration_s) windows, at_s after the start."""
    rto_s: float = RTO_MIN_S
    mss_bytes: int = MSS_BYTES
    cut_after_s: float | None = None
    """Reset every open connection this long into an outage lasting longer (None: never)."""
    seed: int = 0
    robot_id: int = 0
    """Part of the random streams' key, so that the robots of one fleet get different ones."""

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            _check(name, getattr(self, name), lambda x: x >= 0.0, "a finite value >= 0")
        _check("loss", self.loss, lambda x: 0.0 <= x < 1.0, "a probability with 0 <= loss < 1")
        _check("rto_s", self.rto_s, lambda x: x > 0.0, "a finite value > 0")
        if self.mss_bytes <= 0:
            raise ImpairmentError("mss_bytes", f"expected a positive integer, got {self.mss_bytes}")
        if self.cut_after_s is not None:
            _check("cut_after_s", self.cut_after_s, lambda x: x > 0.0, "a finite value > 0")
        for k, (at_s, duration_s) in enumerate(self.outages):
            _check(f"outages[{k}]", at_s, lambda x: x >= 0.0, "a start at_s >= 0")
            _check(f"outages[{k}]", duration_s, lambda x: x > 0.0, "a duration_s > 0")

    def schedule(self, connection: int, direction: Direction) -> DirectionSchedule:
        """One direction of the ``connection``-th accepted connection (this is a :data:`ScheduleFactory`)."""
        return DirectionSchedule(self, f"netproxy:{self.seed}:{self.robot_id}:{connection}:{direction}")


def _check(name: str, value: float, ok: Callable[[float], bool], expect: str) -> None:
    if not (math.isfinite(value) and ok(value)):
        raise ImpairmentError(name, f"expected {expect}, got {value!r}")


@dataclass
class DirectionStats:
    """Counters of one direction of one connection (or their sum)."""

    chunks: int = 0
    bytes: int = 0
    held_by_loss: int = 0
    """Chunks with a segment lost at random, so retransmitted after the RTO."""
    held_by_outage: int = 0
    """Chunks whose transmission fell into an outage."""
    held_by_order: int = 0
    """Chunks forwarded later than their own latency because an earlier one was held (head of line)."""
    retransmissions: int = 0
    latency_sum_s: float = 0.0
    """Sum over chunks of forwarded - arrived."""
    latency_max_s: float = 0.0
    hold_max_s: float = 0.0
    """The largest hold beyond a chunk's own drawn latency (by loss, outage or the chunk ahead)."""

    def add(self, other: DirectionStats) -> None:
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            setattr(self, f.name, max(a, b) if f.name.endswith("_max_s") else a + b)

    def to_data(self) -> dict[str, Any]:
        out = asdict(self)
        out["latency_mean_s"] = self.latency_sum_s / self.chunks if self.chunks else 0.0
        return out


class _OutageWindows:
    """The outage windows of one direction's schedule (TCP chunks or datagrams): the impairment's, placed by
    :meth:`set_start`, and any added at run time. Before :meth:`set_start` none applies (their times are
    relative to the start)."""

    def __init__(self, impairment: Impairment) -> None:
        self.impairment = impairment
        self._start_windows: tuple[tuple[float, float], ...] = ()
        self._extra_windows: list[tuple[float, float]] = []
        self.windows: tuple[tuple[float, float], ...] = ()
        """Outage windows [begin_s, end_s), absolute (the clock of the start time), sorted."""

    def set_start(self, start_s: float) -> None:
        """Place the impairment's outages: ``at_s`` after ``start_s``."""
        self._start_windows = tuple((start_s + a, start_s + a + d) for a, d in self.impairment.outages)
        self._update()

    def add_window(self, begin_s: float, duration_s: float) -> None:
        """An extra outage [begin_s, begin_s + duration_s), absolute (e.g. one asked for at run time)."""
        self._extra_windows.append((begin_s, begin_s + duration_s))
        self._update()

    def _update(self) -> None:
        self.windows = tuple(sorted(self._start_windows + tuple(self._extra_windows)))

    def _in_outage(self, begin_s: float, end_s: float) -> bool:
        """Whether [begin_s, end_s] (one transmission in the network) meets an outage window."""
        return any(b <= end_s and begin_s < e for b, e in self.windows)


class DirectionSchedule(_OutageWindows):
    """When each chunk of one direction of one TCP connection is forwarded. Pure: time is the caller's.

    Before :meth:`set_start` no outage applies; delay, jitter and loss do from the first chunk."""

    def __init__(self, impairment: Impairment, key: str) -> None:
        super().__init__(impairment)
        self.stats = DirectionStats()
        self._rng = random.Random(key)
        self._last_s = -math.inf

    def outage_end(self, t_s: float) -> float | None:
        """The end of the outage t_s is in (of back-to-back ones, the last), or None."""
        end = None
        for begin, stop in self.windows:
            if begin <= t_s < stop or (end is not None and begin <= end < stop):
                end = stop
        return end

    def cut_times(self) -> tuple[float, ...]:
        """When open connections are reset: ``cut_after_s`` into every outage lasting longer."""
        cut = self.impairment.cut_after_s
        if cut is None:
            return ()
        return tuple(begin + cut for begin, end in self.windows if end - begin > cut)

    def _random_failures(self, nbytes: int) -> int:
        """How many transmissions of the chunk's worst segment are lost at random: its segments are lost
        independently and retransmitted together (SACK), and the chunk waits for the last of them. With n
        segments, P(at most j failures) = (1 - loss^(j+1))^n; one draw per chunk."""
        n = -(-nbytes // self.impairment.mss_bytes)
        if n == 0:
            return 0
        u, p = self._rng.random(), self.impairment.loss
        j = 0
        while j < _MAX_TRANSMISSIONS and u > (1.0 - p ** (j + 1)) ** n:
            j += 1
        return j

    def forward_at(self, t_s: float, nbytes: int) -> float:
        """The time a chunk of ``nbytes`` arriving at ``t_s`` is forwarded (>= every earlier chunk's).

        ``nbytes`` 0 is the end of the stream (a FIN): it cannot be lost at random but waits like data."""
        imp = self.impairment
        st = self.stats
        rng = self._rng
        latency = imp.delay_s + (imp.jitter_s * rng.random() if imp.jitter_s else 0.0)
        tx = t_s
        if imp.loss or self.windows:
            failures = self._random_failures(nbytes) if imp.loss else 0
            rto = imp.rto_s
            by_loss = by_outage = False
            for _ in range(_MAX_TRANSMISSIONS):
                if self.windows and self._in_outage(tx, tx + latency):
                    by_outage = True
                elif failures:
                    failures -= 1
                    by_loss = True
                else:
                    break
                st.retransmissions += 1
                tx += rto
                rto = min(2.0 * rto, RTO_MAX_S)
            st.held_by_loss += by_loss
            st.held_by_outage += by_outage
        own = tx + latency
        out = own
        if out < self._last_s:
            out = self._last_s
            st.held_by_order += 1
        self._last_s = out
        st.chunks += 1
        st.bytes += nbytes
        total = out - t_s
        st.latency_sum_s += total
        st.latency_max_s = max(st.latency_max_s, total)
        st.hold_max_s = max(st.hold_max_s, total - latency)
        return out


ScheduleFactory = Callable[[int, Direction], DirectionSchedule]
"""(connection index, direction) -> that direction's schedule; :meth:`Impairment.schedule` is one."""


# ------------------------------------------------------------------------------------------------ the shell

_HIGH_WATER_BYTES = 1 << 20  # held or unsent bytes of one direction beyond which its source is not read
_LOW_WATER_BYTES = 1 << 18
_SLACK_S = 0.0005  # timers due within this run together (chunks due together are written together)
_READ = selectors.EVENT_READ
_WRITE = selectors.EVENT_WRITE


class _Timer:
    __slots__ = ("cancelled", "fn")

    def __init__(self, fn: Callable[[], None]) -> None:
        self.fn = fn
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class _Side:
    """One socket of a proxied connection: the accepted client's (its data goes ``up``) or the upstream's
    (``down``); what is written to it and not yet taken by the kernel waits in ``out``."""

    def __init__(self, conn: _Connection, name: Direction, sock: socket.socket) -> None:
        self.conn = conn
        self.name = name
        self.sock = sock
        self.connected = False
        self.dead = False  # failed (reset): neither read nor written any more
        self.eof = False  # nothing more to read
        self.out = bytearray()
        self.shutdown_pending = False  # send a FIN once ``out`` is written
        self.mask = 0

    def on_event(self, mask: int) -> None:
        if mask & _WRITE:
            self.conn.writable(self)
        if mask & _READ and not self.conn.closed:
            self.conn.readable(self)


class _Pipe:
    """One direction: chunks read from ``src`` held until their forward time, then written to ``dst``."""

    def __init__(self, schedule: DirectionSchedule, src: _Side, dst: _Side) -> None:
        self.schedule = schedule
        self.src = src
        self.dst = dst
        self.queue: deque[tuple[float, bytes | None]] = deque()
        self.queued_bytes = 0
        self.timer: _Timer | None = None
        self.eof_in = False  # the source ended (FIN, or gone)
        self.done = False  # the end was forwarded, or nothing more can be
        self.full = False  # too much held or unsent: the source is not read

    def drop(self) -> None:
        """Nothing more can be delivered: forget what is held."""
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        self.queue.clear()
        self.queued_bytes = 0
        self.done = True


class _Connection:
    """A proxied connection: the accepted client, its upstream connection and the two pipes."""

    def __init__(self, proxy: NetProxy, index: int, client: socket.socket) -> None:
        self.proxy = proxy
        self.index = index
        self.opened_s = proxy.clock()
        self.closed_s: float | None = None
        self.closed = False
        self.cut = False
        self.client = _Side(self, "up", client)
        self.client.connected = True
        self.upstream = _Side(self, "down", socket.socket(proxy.upstream_family, socket.SOCK_STREAM))
        self.pipes: dict[Direction, _Pipe] = {
            "up": _Pipe(proxy.schedule_factory(index, "up"), self.client, self.upstream),
            "down": _Pipe(proxy.schedule_factory(index, "down"), self.upstream, self.client),
        }
        for p in self.pipes.values():
            if proxy.start_s is not None:
                p.schedule.set_start(proxy.start_s)
            for begin, duration in proxy.extra_outages:
                p.schedule.add_window(begin, duration)
        self._cut_timers: list[_Timer] = []
        self._defer: _Timer | None = None
        self.arm_cuts()
        now = proxy.clock()
        end = self.pipes["up"].schedule.outage_end(now)
        if end is None:
            self.connect()
        else:  # the SYN would be lost: connect upstream once the outage is over
            proxy.counts["deferred"] += 1
            self._defer = proxy.call_at(end, self.connect)

    # -- set-up
    def connect(self) -> None:
        self._defer = None
        if self.closed:
            return
        s = self.upstream.sock
        s.setblocking(False)
        err = s.connect_ex(self.proxy.upstream_address)
        if err not in (0, errno.EINPROGRESS):
            self.proxy.counts["upstream_failed"] += 1
            self.abort()
            return
        self.set_mask(self.upstream, _WRITE)  # writable: connected (or failed)

    def connected(self) -> None:
        up = self.upstream
        err = up.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self.proxy.counts["upstream_failed"] += 1
            self.abort()
            return
        up.connected = True
        _nodelay(up.sock)
        self.update(self.client)
        self.update(up)

    # -- events
    def readable(self, side: _Side) -> None:
        try:
            data = side.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # reset
            self.side_lost(side)
            return
        if data:
            self.push(self.pipes[side.name], data)
        else:
            side.eof = True
            self.push(self.pipes[side.name], None)
            self.update(side)

    def writable(self, side: _Side) -> None:
        if not side.connected:
            self.connected()
            return
        self.flush_out(side)

    def side_lost(self, side: _Side) -> None:
        """The socket failed: what it sent ends like a FIN; nothing more can be written to it."""
        if side.dead:
            return
        side.dead = side.eof = True
        theirs = self.pipes[_other(side.name)]
        theirs.drop()
        side.out.clear()
        mine = self.pipes[side.name]
        if not mine.eof_in:
            self.push(mine, None)
        self.update(side)
        self.maybe_close()

    # -- the pipes
    def push(self, pipe: _Pipe, data: bytes | None) -> None:
        if pipe.eof_in:
            return
        proxy = self.proxy
        now = proxy.clock()
        t = pipe.schedule.forward_at(now, len(data) if data is not None else 0)
        if data is None:
            pipe.eof_in = True
        elif not pipe.queue and t <= now + _SLACK_S:
            self.write(pipe.dst, data)  # nothing held and nothing to wait for: at once
            return
        pipe.queue.append((t, data))
        if data is not None:
            pipe.queued_bytes += len(data)
            if pipe.queued_bytes > _HIGH_WATER_BYTES and not pipe.full:
                pipe.full = True
                self.update(pipe.src)
        if pipe.timer is None:
            pipe.timer = proxy.call_at(t, lambda: self.release(pipe))

    def release(self, pipe: _Pipe) -> None:
        """Write what is due of ``pipe``; re-arm for the rest."""
        pipe.timer = None
        now = self.proxy.clock()
        q = pipe.queue
        out: list[bytes] = []
        eof = False
        while q and q[0][0] <= now + _SLACK_S:
            _, data = q.popleft()
            if data is None:
                eof = True
                break
            out.append(data)
        if out:
            pipe.queued_bytes -= sum(len(b) for b in out)
            self.write(pipe.dst, out[0] if len(out) == 1 else b"".join(out))
        if eof:
            pipe.done = True
            pipe.dst.shutdown_pending = True
            self.flush_out(pipe.dst)
            self.maybe_close()
            return
        if q:
            pipe.timer = self.proxy.call_at(q[0][0], lambda: self.release(pipe))
        if pipe.full and pipe.queued_bytes < _LOW_WATER_BYTES:
            pipe.full = False
            self.update(pipe.src)

    def write(self, side: _Side, data: bytes) -> None:
        if self.closed or side.dead or not side.connected:
            return
        if side.out:
            side.out += data
        else:
            try:
                n = side.sock.send(data)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self.side_lost(side)
                return
            if n < len(data):
                side.out += data[n:]
        if side.out:
            self.update(side)
            self.update(self.pipes[_other(side.name)].src)

    def flush_out(self, side: _Side) -> None:
        if self.closed or side.dead:
            return
        if side.out:
            try:
                n = side.sock.send(side.out)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self.side_lost(side)
                return
            del side.out[:n]
        if not side.out and side.shutdown_pending:
            side.shutdown_pending = False
            with contextlib.suppress(OSError):
                side.sock.shutdown(socket.SHUT_WR)
        self.update(side)
        self.update(self.pipes[_other(side.name)].src)
        if not side.out:
            self.maybe_close()

    def update(self, side: _Side) -> None:
        """Register the socket for what it is waiting for: reading (unless ended or its pipe is full) and
        writing (while something is unsent)."""
        if self.closed:
            return
        pipe = self.pipes[side.name]
        mask = 0
        if side.dead:
            pass
        elif not side.connected:
            if side is self.upstream and self._defer is None:
                mask = _WRITE  # connecting
        else:
            if self.upstream.connected and not side.eof and not pipe.full:
                mask |= _READ if len(pipe.dst.out) < _HIGH_WATER_BYTES else 0
            if side.out:
                mask |= _WRITE
        self.set_mask(side, mask)

    def set_mask(self, side: _Side, mask: int) -> None:
        sel = self.proxy.selector
        if mask == side.mask:
            return
        if side.mask == 0:
            sel.register(side.sock, mask, side)
        elif mask == 0:
            sel.unregister(side.sock)
        else:
            sel.modify(side.sock, mask, side)
        side.mask = mask

    # -- the end
    def maybe_close(self) -> None:
        if all(p.done for p in self.pipes.values()) and not self.client.out and not self.upstream.out:
            self.close()

    def arm_cuts(self) -> None:
        for h in self._cut_timers:
            h.cancel()
        now = self.proxy.clock()
        times = self.pipes["up"].schedule.cut_times()
        self._cut_timers = [self.proxy.call_at(t, self.reset) for t in times if t > now]

    def reset(self) -> None:
        """Cut: both sockets reset (RST), whatever is held is lost."""
        if self.closed:
            return
        self.cut = True
        self.proxy.counts["cut"] += 1
        self.abort()

    def abort(self) -> None:
        for side in (self.client, self.upstream):
            with contextlib.suppress(OSError):
                side.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        for side in (self.client, self.upstream):
            self.set_mask(side, 0)
            side.sock.close()
        self.closed = True
        self.closed_s = self.proxy.clock()
        for p in self.pipes.values():
            p.drop()
        for h in self._cut_timers:
            h.cancel()
        if self._defer is not None:
            self._defer.cancel()
        self.proxy.connection_closed(self)

    def to_data(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "opened_unix_s": self.opened_s,
            "closed_unix_s": self.closed_s,
            "cut": self.cut,
            **{d: p.schedule.stats.to_data() for d, p in self.pipes.items()},
        }


def _other(d: Direction) -> Direction:
    return "down" if d == "up" else "up"


def _nodelay(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class NetProxy:
    """A TCP proxy: every connection accepted on ``listen_host:listen_port`` is connected to
    ``upstream_host:upstream_port``, both directions forwarded through schedules of ``schedule_factory``
    (``Impairment(...).schedule``). ``clock``: the time of the schedules, the timers and :meth:`set_start`
    (unix seconds by default).

    One thread does all the I/O (a selector; the cheapest a Python proxy can be: one wake-up per chunk, two
    when it is held). :meth:`start` binds (``listen_port`` 0: a free port, :attr:`port`); then :meth:`run`
    in this thread until :meth:`stop`, or :meth:`start_thread`. :meth:`set_start`, :meth:`add_outage`,
    :meth:`control`, :meth:`stats` and :meth:`close` may be called from any thread. Outages need the start
    time (the fleet's start, often known only once the run is under way)."""

    def __init__(
        self,
        listen_port: int,
        upstream_host: str,
        upstream_port: int,
        schedule_factory: ScheduleFactory,
        clock: Callable[[], float] = time.time,
        *,
        listen_host: str = "127.0.0.1",
    ) -> None:
        self.listen_host = listen_host
        self.port = listen_port
        self.upstream_host = upstream_host
        self.upstream_port = upstream_port
        self.schedule_factory = schedule_factory
        self.clock = clock
        self.start_s: float | None = None
        self.extra_outages: list[tuple[float, float]] = []
        self.counts = {"accepted": 0, "closed": 0, "cut": 0, "deferred": 0, "upstream_failed": 0}
        self.selector = selectors.DefaultSelector()
        self.upstream_family = socket.AF_INET
        self.upstream_address: tuple[Any, ...] = (upstream_host, upstream_port)
        self._open: dict[int, _Connection] = {}
        self._closed: deque[_Connection] = deque(maxlen=100)
        self._totals: dict[Direction, DirectionStats] = {"up": DirectionStats(), "down": DirectionStats()}
        self._timers: list[tuple[float, int, _Timer]] = []
        self._timer_seq = 0
        self._lock = threading.RLock()
        self._listener: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._readers: dict[int, Callable[[], None]] = {}
        self.datagram_links: list[DatagramLink] = []  # the UDP side, when there is one

    # -- life cycle
    def start(self) -> None:
        """Resolve the upstream address and listen (OSError if either fails)."""
        family, _, _, _, addr = socket.getaddrinfo(
            self.upstream_host, self.upstream_port, type=socket.SOCK_STREAM
        )[0]
        self.upstream_family, self.upstream_address = family, addr
        lfamily, _, _, _, laddr = socket.getaddrinfo(self.listen_host, self.port, type=socket.SOCK_STREAM)[0]
        ls = socket.socket(lfamily, socket.SOCK_STREAM)
        try:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind(laddr)
            ls.listen(16)
        except OSError:
            ls.close()
            raise
        ls.setblocking(False)
        self._listener = ls
        self.port = ls.getsockname()[1]
        self.selector.register(ls, _READ, self._accept)
        self.selector.register(self._wake_r, _READ, self._drain_wake)

    def start_thread(self) -> threading.Thread:
        """:meth:`start`, then :meth:`run` in a daemon thread (stopped by :meth:`close`)."""
        self.start()
        self._thread = threading.Thread(target=self.run, name="netproxy", daemon=True)
        self._thread.start()
        return self._thread

    def add_reader(self, sock: socket.socket, callback: Callable[[], None]) -> None:
        """Call ``callback`` on the I/O thread whenever ``sock`` is readable (e.g. a control socket)."""
        with self._lock:
            self._readers[sock.fileno()] = callback
            self.selector.register(sock, _READ, callback)
        self._wake()

    def run(self) -> None:
        """Serve until :meth:`stop`; then reset every open connection (what is held is lost)."""
        sel = self.selector
        while not self._stopping:
            with self._lock:
                timeout = None
                if self._timers:
                    timeout = max(0.0, self._timers[0][0] - self.clock())
            events = sel.select(timeout)
            with self._lock:
                for key, mask in events:
                    cb = key.data
                    if isinstance(cb, _Side):
                        cb.on_event(mask)
                    else:
                        cb()
                self._run_timers()
        with self._lock:
            for conn in list(self._open.values()):
                conn.abort()
            for fd in list(self._readers):
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(fd)
            if self._listener is not None:
                sel.unregister(self._listener)
                self._listener.close()
                self._listener = None

    def stop(self) -> None:
        """Make :meth:`run` return (safe from a signal handler and from any thread)."""
        self._stopping = True
        self._wake()

    def close(self) -> None:
        """Stop, wait for the I/O thread, release everything."""
        self.stop()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        if self._listener is not None:  # never ran
            self._listener.close()
            self._listener = None
        self.selector.close()
        for link in self.datagram_links:
            link.close()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> NetProxy:
        self.start_thread()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- the I/O thread's helpers
    def call_at(self, t_s: float, fn: Callable[[], None]) -> _Timer:
        timer = _Timer(fn)
        self._timer_seq += 1
        heapq.heappush(self._timers, (t_s, self._timer_seq, timer))
        return timer

    def _run_timers(self) -> None:
        timers = self._timers
        if not timers:
            return
        now = self.clock() + _SLACK_S
        while timers and timers[0][0] <= now:
            _, _, timer = heapq.heappop(timers)
            if not timer.cancelled:
                timer.fn()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def _drain_wake(self) -> None:
        with contextlib.suppress(OSError):
            while self._wake_r.recv(4096):
                pass

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. out of file descriptors: the client is not answered
                return
            sock.setblocking(False)
            _nodelay(sock)
            index = self.counts["accepted"]
            self.counts["accepted"] += 1
            self._open[index] = _Connection(self, index, sock)

    def connection_closed(self, conn: _Connection) -> None:
        if self._open.pop(conn.index, None) is None:
            return
        self.counts["closed"] += 1
        for d, p in conn.pipes.items():
            self._totals[d].add(p.schedule.stats)
        self._closed.append(conn)

    # -- commands (any thread)
    def set_start(self, unix_s: float) -> None:
        """The start time the outages are relative to (also for the connections open now)."""
        with self._lock:
            self.start_s = unix_s
            for link in self.datagram_links:
                link.set_start(unix_s)
            for conn in self._open.values():
                for p in conn.pipes.values():
                    p.schedule.set_start(unix_s)
                conn.arm_cuts()
        self._wake()

    def add_outage(self, begin_s: float, duration_s: float) -> None:
        """An outage [begin_s, begin_s + duration_s) on the clock (for every connection, also later ones)."""
        if not (math.isfinite(begin_s) and math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"expected a finite begin and a duration > 0, got {begin_s}, {duration_s}")
        with self._lock:
            self.extra_outages.append((begin_s, duration_s))
            for link in self.datagram_links:
                link.add_window(begin_s, duration_s)
            for conn in self._open.values():
                for p in conn.pipes.values():
                    p.schedule.add_window(begin_s, duration_s)
                conn.arm_cuts()
        self._wake()

    def control(self, command: dict[str, Any]) -> dict[str, Any]:
        """A control command (hil_mock/control_socket.py): ``{"start_at": UNIX_S}``, ``{"outage_s": S}``
        (one starting now), ``{"status": true}``; every reply carries the :meth:`stats`. ValueError for
        anything else."""
        unknown = set(command) - {"start_at", "outage_s", "status"}
        if unknown:
            raise ValueError(f"unknown command key(s) {sorted(unknown)} (start_at, outage_s, status)")
        if "start_at" in command:
            t = command["start_at"]
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
                raise ValueError(f"start_at: expected unix seconds, got {t!r}")
            self.set_start(float(t))
        if "outage_s" in command:
            d = command["outage_s"]
            if isinstance(d, bool) or not isinstance(d, (int, float)):
                raise ValueError(f"outage_s: expected seconds, got {d!r}")
            self.add_outage(self.clock(), float(d))
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """Counters: connections, and per direction (``up``: client -> upstream) the sum over all."""
        with self._lock:
            totals: dict[Direction, DirectionStats] = {}
            for d in ("up", "down"):
                s = DirectionStats()
                s.add(self._totals[d])
                for conn in self._open.values():
                    s.add(conn.pipes[d].schedule.stats)
                totals[d] = s
            return {
                "listen": f"{self.listen_host}:{self.port}",
                "upstream": f"{self.upstream_host}:{self.upstream_port}",
                "start_unix_s": self.start_s,
                "connections": {**self.counts, "open": len(self._open)},
                "up": totals["up"].to_data(),
                "down": totals["down"].to_data(),
                "per_connection": [c.to_data() for c in [*self._closed, *self._open.values()]],
                "udp": [link.stats() for link in self.datagram_links],
            }


# -- the best-effort link: datagrams ---------------------------------------------------------------------


@dataclass
class DatagramStats:
    """Counters of one direction of the UDP link."""

    datagrams: int = 0
    bytes: int = 0
    lost_by_loss: int = 0
    lost_by_outage: int = 0
    forwarded: int = 0
    send_errors: int = 0
    latency_sum_s: float = 0.0

    def to_data(self) -> dict[str, Any]:
        out = asdict(self)
        out["latency_mean_s"] = self.latency_sum_s / self.forwarded if self.forwarded else 0.0
        return out


class DatagramSchedule(_OutageWindows):
    """Whether and when each datagram of one direction of the UDP link is forwarded. Pure: time is the
    caller's. The datagram view of the same :class:`Impairment` (as the simulator's hil_mock/network.py):
    lost with probability ``loss``, lost when it would be in the network during an outage, else forwarded
    ``delay_s + jitter_s·U`` after it arrived, but not before the datagram ahead of it: a radio link is a
    queue, its jitter delays, it does not reorder. (Reordering matters: Zenoh's best-effort transport drops
    a frame older than the last one received on the link, and a robot's heartbeats share that sequence with
    every state of the link: with independent 0-20 ms jitter per datagram, 10-25 % of the 10 Hz heartbeats
    were dropped as overtaken, and five in a row, a neighbour's timeout, within seconds.)"""

    def __init__(self, impairment: Impairment, key: str) -> None:
        super().__init__(impairment)
        self.stats = DatagramStats()
        self._rng = random.Random(key)
        self._last_s = -math.inf

    def forward_at(self, t_s: float, nbytes: int) -> float | None:
        """The time to forward a datagram of ``nbytes`` that arrived at ``t_s``, or None: it is lost."""
        imp, st = self.impairment, self.stats
        st.datagrams += 1
        st.bytes += nbytes
        u = self._rng.random()  # drawn for every datagram: the stream does not depend on the outages
        lost = imp.loss > 0.0 and self._rng.random() < imp.loss
        at = max(t_s + imp.delay_s + imp.jitter_s * u, self._last_s)
        if self._in_outage(t_s, at):
            st.lost_by_outage += 1
            return None
        if lost:
            st.lost_by_loss += 1
            return None
        st.forwarded += 1
        st.latency_sum_s += at - t_s
        self._last_s = at
        return at


class DatagramLink:
    """The UDP side of one robot's link, run by a :class:`NetProxy`'s I/O thread: datagrams from the one
    client (the robot's Zenoh UDP link) to ``upstream`` and back, through a :class:`DatagramSchedule` per
    direction. :meth:`NetProxy.set_start` and :meth:`NetProxy.add_outage` reach it as they reach the TCP
    connections."""

    def __init__(
        self,
        proxy: NetProxy,
        impairment: Impairment,
        upstream: tuple[str, int],
        *,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
    ) -> None:
        self.proxy = proxy
        self.listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen.bind((listen_host, listen_port))
        self.listen.setblocking(False)
        self.port = int(self.listen.getsockname()[1])
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.connect(upstream)
        self.up.setblocking(False)
        self.client: Any = None
        key = f"netproxy-udp:{impairment.seed}:{impairment.robot_id}"
        self.schedules: dict[Direction, DatagramSchedule] = {
            "up": DatagramSchedule(impairment, f"{key}:up"),
            "down": DatagramSchedule(impairment, f"{key}:down"),
        }
        proxy.datagram_links.append(self)
        if proxy.start_s is not None:
            self.set_start(proxy.start_s)
        proxy.add_reader(self.listen, self._from_client)
        proxy.add_reader(self.up, self._from_upstream)

    def set_start(self, start_s: float) -> None:
        for s in self.schedules.values():
            s.set_start(start_s)

    def add_window(self, begin_s: float, duration_s: float) -> None:
        for s in self.schedules.values():
            s.add_window(begin_s, duration_s)

    def _pass(self, direction: Direction, data: bytes) -> None:
        at = self.schedules[direction].forward_at(self.proxy.clock(), len(data))
        if at is not None:
            self.proxy.call_at(at, lambda: self._send(direction, data))

    def _send(self, direction: Direction, data: bytes) -> None:
        try:
            if direction == "up":
                self.up.send(data)
            elif self.client is not None:
                self.listen.sendto(data, self.client)
        except OSError:  # the router is restarting (ECONNREFUSED), a full buffer: a datagram lost
            self.schedules[direction].stats.send_errors += 1

    def _from_client(self) -> None:
        while True:
            try:
                data, addr = self.listen.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.client = addr
            self._pass("up", data)

    def _from_upstream(self) -> None:
        while True:
            try:
                data = self.up.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable while the router restarts
                continue
            self._pass("down", data)

    def stats(self) -> dict[str, Any]:
        return {
            "listen": f"{self.listen.getsockname()[0]}:{self.port}",
            "up": self.schedules["up"].stats.to_data(),
            "down": self.schedules["down"].stats.to_data(),
        }

    def close(self) -> None:
        self.listen.close()
        self.up.close()
