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
  is the case that matters. Lost ACKs are not modelled (cumulative ACKs repair them).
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
consistent with the start time). :class:`NetProxy` is the shell: an asyncio TCP proxy forwarding both
directions of every accepted connection through its own schedules. ``hil-mock netproxy``
(hil_mock/netproxy_cli.py) runs one.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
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


class DirectionSchedule:
    """When each chunk of one direction of one TCP connection is forwarded. Pure: time is the caller's.

    Before :meth:`set_start` no outage applies (their times are relative to the start); delay, jitter and
    loss do from the first chunk."""

    def __init__(self, impairment: Impairment, key: str) -> None:
        self.impairment = impairment
        self.stats = DirectionStats()
        self._rng = random.Random(key)
        self._last_s = -math.inf
        self._start_windows: tuple[tuple[float, float], ...] = ()
        self._extra_windows: list[tuple[float, float]] = []
        self.windows: tuple[tuple[float, float], ...] = ()
        """Outage windows [begin_s, end_s), absolute (the clock of the start time), sorted."""
        self._segment_ok = 1.0 - impairment.loss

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

    def _in_outage(self, begin_s: float, end_s: float) -> bool:
        """Whether [begin_s, end_s] (one transmission in the network) meets an outage window."""
        return any(b <= end_s and begin_s < e for b, e in self.windows)

    def forward_at(self, t_s: float, nbytes: int) -> float:
        """The time a chunk of ``nbytes`` arriving at ``t_s`` is forwarded (>= every earlier chunk's).

        ``nbytes`` 0 is the end of the stream (a FIN): it cannot be lost at random but waits like data."""
        imp = self.impairment
        st = self.stats
        rng = self._rng
        latency = imp.delay_s + (imp.jitter_s * rng.random() if imp.jitter_s else 0.0)
        tx = t_s
        if imp.loss or self.windows:
            p_ok = self._segment_ok ** (-(-nbytes // imp.mss_bytes)) if imp.loss else 1.0
            rto = imp.rto_s
            by_loss = by_outage = False
            for _ in range(_MAX_TRANSMISSIONS):
                if self.windows and self._in_outage(tx, tx + latency):
                    by_outage = True
                elif p_ok < 1.0 and rng.random() >= p_ok:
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

_HIGH_WATER_BYTES = 1 << 20  # held bytes of one direction beyond which its source is not read (TCP's window)
_LOW_WATER_BYTES = 1 << 18
_SLACK_S = 0.0005  # chunks due within this are written together


class _Side(asyncio.Protocol):
    """One socket of a proxied connection (the accepted client's or the upstream's)."""

    def __init__(self, conn: _Connection, name: Direction) -> None:
        self.conn = conn
        self.name = name  # the direction this side's data goes: client "up", upstream "down"
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.conn.side_made(self)

    def data_received(self, data: bytes) -> None:
        self.conn.pipes[self.name].push(data)

    def eof_received(self) -> bool:
        self.conn.pipes[self.name].push(None)
        return True  # half-closed: the other direction goes on

    def connection_lost(self, exc: Exception | None) -> None:
        self.conn.side_lost(self)

    def pause_writing(self) -> None:  # this socket's send buffer is full: stop reading what is sent to it
        self.conn.pipes[_other(self.name)].peer_backpressure(True)

    def resume_writing(self) -> None:
        self.conn.pipes[_other(self.name)].peer_backpressure(False)


def _other(d: Direction) -> Direction:
    return "down" if d == "up" else "up"


class _Pipe:
    """One direction: chunks from ``src`` held until their forward time, then written to ``dst``."""

    def __init__(self, conn: _Connection, schedule: DirectionSchedule) -> None:
        self.conn = conn
        self.schedule = schedule
        self.queue: deque[tuple[float, bytes | None]] = deque()
        self.queued_bytes = 0
        self.timer: asyncio.TimerHandle | None = None
        self.src: asyncio.Transport | None = None
        self.dst: asyncio.Transport | None = None
        self.eof_in = False  # the source ended (FIN or gone)
        self.done = False  # the end was forwarded, or nothing more can be
        self._paused_for_queue = False
        self._paused_for_peer = False

    def push(self, data: bytes | None) -> None:
        if self.eof_in:
            return
        clock = self.conn.proxy.clock
        now = clock()
        t = self.schedule.forward_at(now, len(data) if data is not None else 0)
        if data is None:
            self.eof_in = True
        elif not self.queue and t <= now and self.dst is not None:
            self.dst.write(data)  # nothing held and nothing to wait for: at once
            return
        self.queue.append((t, data))
        if data is not None:
            self.queued_bytes += len(data)
            if self.queued_bytes > _HIGH_WATER_BYTES and not self._paused_for_queue:
                self._paused_for_queue = True
                self._update_reading()
        if self.timer is None:
            self._arm(t - now)

    def _arm(self, delay_s: float) -> None:
        self.timer = self.conn.proxy.loop.call_later(max(0.0, delay_s), self._flush)

    def _flush(self) -> None:
        self.timer = None
        now = self.conn.proxy.clock()
        out: list[bytes] = []
        eof = False
        q = self.queue
        while q and q[0][0] <= now + _SLACK_S:
            _, data = q.popleft()
            if data is None:
                eof = True
                break
            out.append(data)
        dst = self.dst
        if out:
            n = sum(len(b) for b in out)
            self.queued_bytes -= n
            if dst is not None:
                dst.write(out[0] if len(out) == 1 else b"".join(out))
        if eof:
            self.done = True
            if dst is not None and dst.can_write_eof():
                with contextlib.suppress(OSError, RuntimeError):
                    dst.write_eof()
            self.conn.maybe_close()
            return
        if q:
            self._arm(q[0][0] - now)
        if self._paused_for_queue and self.queued_bytes < _LOW_WATER_BYTES:
            self._paused_for_queue = False
            self._update_reading()

    def peer_backpressure(self, paused: bool) -> None:
        """The destination's send buffer is full (or has room again): stop (resume) reading the source."""
        self._paused_for_peer = paused
        self._update_reading()

    def _update_reading(self) -> None:
        src = self.src
        if src is None or src.is_closing():
            return
        with contextlib.suppress(RuntimeError):
            if self._paused_for_queue or self._paused_for_peer:
                src.pause_reading()
            elif self.conn.reading:
                src.resume_reading()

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

    def __init__(self, proxy: NetProxy, index: int) -> None:
        self.proxy = proxy
        self.index = index
        self.opened_s = proxy.clock()
        self.closed_s: float | None = None
        self.pipes: dict[Direction, _Pipe] = {
            d: _Pipe(self, proxy.schedule_factory(index, d)) for d in ("up", "down")
        }
        if proxy.start_s is not None:
            for p in self.pipes.values():
                p.schedule.set_start(proxy.start_s)
        for begin, duration in proxy.extra_outages:
            for p in self.pipes.values():
                p.schedule.add_window(begin, duration)
        self.client: _Side | None = None
        self.upstream: _Side | None = None
        self.reading = False  # the client is read once upstream is connected
        self.cut = False
        self._cut_timers: list[asyncio.TimerHandle] = []
        self._connect_task: asyncio.Task[None] | None = None
        self._defer: asyncio.TimerHandle | None = None
        self.closed = False

    def side_made(self, side: _Side) -> None:
        if side.name == "up":
            self.client = side
            assert side.transport is not None
            side.transport.pause_reading()
            self.pipes["up"].src = side.transport
            self.pipes["down"].dst = side.transport
            self.arm_cuts()
            now = self.proxy.clock()
            end = self.pipes["up"].schedule.outage_end(now)
            if end is None:
                self._connect()
            else:  # the SYN would be lost: connect upstream once the outage is over
                self.proxy.counts["deferred"] += 1
                self._defer = self.proxy.loop.call_later(end - now, self._connect)
        else:
            self.upstream = side
            assert side.transport is not None
            self.pipes["down"].src = side.transport
            self.pipes["up"].dst = side.transport
            self.reading = True
            for p in self.pipes.values():
                p._update_reading()

    def _connect(self) -> None:
        self._defer = None
        if self.closed:
            return
        self._connect_task = self.proxy.loop.create_task(self._open_upstream())

    async def _open_upstream(self) -> None:
        proxy = self.proxy
        try:
            await proxy.loop.create_connection(
                lambda: _Side(self, "down"), proxy.upstream_host, proxy.upstream_port
            )
        except OSError:
            proxy.counts["upstream_failed"] += 1
            self.abort()

    def side_lost(self, side: _Side) -> None:
        if self.closed:
            return
        mine = self.pipes[side.name]  # what this side sent: its end goes through like a FIN
        theirs = self.pipes[_other(side.name)]
        theirs.dst = None
        theirs.drop()  # nothing can reach a closed socket
        if not mine.eof_in:
            mine.push(None)
        self.maybe_close()

    def maybe_close(self) -> None:
        if all(p.done for p in self.pipes.values()):
            self.close()

    def arm_cuts(self) -> None:
        for h in self._cut_timers:
            h.cancel()
        now = self.proxy.clock()
        loop = self.proxy.loop
        times = self.pipes["up"].schedule.cut_times()
        self._cut_timers = [loop.call_later(t - now, self.reset) for t in times if t > now]

    def reset(self) -> None:
        """Cut: both sockets reset (RST), whatever is held is lost."""
        if self.closed:
            return
        self.cut = True
        self.proxy.counts["cut"] += 1
        self.abort()

    def abort(self) -> None:
        for side in (self.client, self.upstream):
            if side is not None and side.transport is not None:
                side.transport.abort()
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.closed_s = self.proxy.clock()
        for p in self.pipes.values():
            p.drop()
        for h in self._cut_timers:
            h.cancel()
        if self._defer is not None:
            self._defer.cancel()
        if self._connect_task is not None and not self._connect_task.done():
            self._connect_task.cancel()
        for side in (self.client, self.upstream):
            if side is not None and side.transport is not None and not side.transport.is_closing():
                side.transport.close()
        self.proxy.connection_closed(self)

    def to_data(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "opened_unix_s": self.opened_s,
            "closed_unix_s": self.closed_s,
            "cut": self.cut,
            **{d: p.schedule.stats.to_data() for d, p in self.pipes.items()},
        }


class NetProxy:
    """A TCP proxy: every connection accepted on ``listen_host:listen_port`` is connected to
    ``upstream_host:upstream_port``, both directions forwarded through schedules of ``schedule_factory``
    (``Impairment(...).schedule``). ``clock``: the time of the schedules and of :meth:`set_start` (unix
    seconds by default). Run it on an asyncio loop: ``await start()``, ..., ``await close()``.

    ``listen_port`` 0 picks a free port (:attr:`port` once started). Outages need the start time:
    :meth:`set_start` (the fleet's start, often known only once the run is under way) or a ``start_at``
    :meth:`control` command; :meth:`add_outage` adds one at run time."""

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
        self._open: dict[int, _Connection] = {}
        self._closed: deque[_Connection] = deque(maxlen=100)
        self._totals: dict[Direction, DirectionStats] = {"up": DirectionStats(), "down": DirectionStats()}
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        assert self._loop is not None, "NetProxy.start() first"
        return self._loop

    async def start(self) -> None:
        """Listen (OSError if the address cannot be bound)."""
        self._loop = asyncio.get_running_loop()
        self._server = await self._loop.create_server(
            self._accept, self.listen_host, self.port, reuse_address=True
        )
        self.port = self._server.sockets[0].getsockname()[1]

    def _accept(self) -> _Side:
        index = self.counts["accepted"]
        self.counts["accepted"] += 1
        conn = _Connection(self, index)
        self._open[index] = conn
        return _Side(conn, "up")

    def connection_closed(self, conn: _Connection) -> None:
        if self._open.pop(conn.index, None) is None:
            return
        self.counts["closed"] += 1
        for d, p in conn.pipes.items():
            self._totals[d].add(p.schedule.stats)
        self._closed.append(conn)

    def set_start(self, unix_s: float) -> None:
        """The start time the outages are relative to (also for the connections open now)."""
        self.start_s = unix_s
        for conn in self._open.values():
            for p in conn.pipes.values():
                p.schedule.set_start(unix_s)
            conn.arm_cuts()

    def add_outage(self, begin_s: float, duration_s: float) -> None:
        """An outage [begin_s, begin_s + duration_s) on the clock (for every connection, also later ones)."""
        if not (math.isfinite(begin_s) and math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"expected a finite begin and a duration > 0, got {begin_s}, {duration_s}")
        self.extra_outages.append((begin_s, duration_s))
        for conn in self._open.values():
            for p in conn.pipes.values():
                p.schedule.add_window(begin_s, duration_s)
            conn.arm_cuts()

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
        }

    async def close(self) -> None:
        """Stop listening and reset every open connection (what is held is lost)."""
        if self._server is not None:
            self._server.close()
        for conn in list(self._open.values()):
            conn.abort()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        await asyncio.sleep(0)

    async def __aenter__(self) -> NetProxy:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()
