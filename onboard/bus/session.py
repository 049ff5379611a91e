"""The robot's Zenoh session: state publisher, in-neighbour subscribers, liveliness, fleet commands.

Rules (docs/facts.md §1):
- Zenoh callbacks run on a Zenoh-owned thread; a slow one stalls the whole session. Ours only copy the payload
  and hand it over; decoding and validation run on the loop. Neighbour states and heartbeats (~100 a second
  per in-neighbour) go into a queue, stamped with their arrival time, which the loop drains at its tick
  (:meth:`Bus.deliver_states`): waking the loop for each cost more than the tick's own work. The rare
  samples (liveliness, commands, halts) wake the loop at once with ``call_soon_threadsafe``.
- ``zenoh.open`` of a client blocks until the router answers: it runs on a daemon thread, so the loop never
  waits for it, and a process told to exit meanwhile is not held by it.
- The session is always closed on the way out (a callback subscriber left declared hangs the interpreter).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from onboard.bus.config import ZENOH_RUNTIME_ENV
from onboard.bus.keys import COMMANDS, Keys

OnState = Callable[[int, bytes, float, float], None]  # (robot id from the key, payload, arrival wall, mono)
OnAlive = Callable[[int, bool], None]  # (robot id, alive)
OnCommand = Callable[[str, bytes], None]  # (command name, payload)
OnHalt = Callable[[int, bytes], None]  # (robot id from the key, payload)

MAX_QUEUED_STATES = 4096
"""States waiting for the loop's next drain beyond this are dropped (oldest first) and counted: at ~300 a
second, a loop stalled for 13 s (the systemd watchdog ends it long before)."""


class ZenohPanicError(RuntimeError):
    """Zenoh's Rust side panicked while opening the session (pyo3 raises that as a ``BaseException``, which
    ``except Exception`` does not see). The one panic met in practice: an unparsable ``ZENOH_RUNTIME``."""


def _panic_error(e: BaseException) -> ZenohPanicError:
    """The panic as one line, naming ``ZENOH_RUNTIME`` when it is set (the usual cause)."""
    text = " ".join(str(e).split())
    runtime = os.environ.get(ZENOH_RUNTIME_ENV)
    if runtime is not None:
        text += f" ({ZENOH_RUNTIME_ENV}={runtime!r}: expected Zenoh's RON form, e.g. '(rx: (handover: app))')"
    return ZenohPanicError(f"zenoh panicked while opening the session: {text}")


class Bus:
    def __init__(
        self,
        config: Any,
        keys: Keys,
        robot_id: int,
        in_neighbours: tuple[int, ...],
        *,
        on_state: OnState,
        on_alive: OnAlive,
        on_command: OnCommand,
        on_halt: OnHalt | None = None,
        watched: tuple[int, ...] = (),
        wall: Callable[[], float] = time.time,
        mono: Callable[[], float] = time.monotonic,
        on_arrival: Callable[[int, float], None] | None = None,
    ) -> None:
        """``in_neighbours``: the robots whose states and liveliness this robot reads. ``watched``: robots it
        only watches (its out-neighbours): their heartbeats (the state at ~10 Hz) and liveliness, handed to
        ``on_state`` and ``on_alive`` like the others. ``on_state`` is called from :meth:`deliver_states`,
        with the wall-clock and monotonic times (``wall``, ``mono``) at which the sample arrived. ``on_halt``:
        the fleet's halt notices (``<prefix>/robot/*/halt``, the own one excluded); None: not subscribed.
        ``on_arrival(robot_id, mono)``: told on Zenoh's thread of each state as it is queued (the loop's tick
        gate, :class:`onboard.loop.ArrivalGate`); it must be thread-safe and quick."""
        self._config = config
        self.keys = keys
        self.robot_id = robot_id
        self.in_neighbours = tuple(in_neighbours)
        self._on_state = on_state
        self._on_alive = on_alive
        self._on_command = on_command
        self._on_halt = on_halt
        self._halt_pub: Any = None
        self._beat_pub: Any = None
        self.watched = tuple(j for j in watched if j not in self.in_neighbours)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: Any = None
        self._declared: list[Any] = []
        self._state_pub: Any = None
        self._status_pub: Any = None
        self._health_pub: Any = None
        self._lock = threading.Lock()
        self._closed = False
        self.published = 0
        self.publish_errors = 0
        self.received = 0
        self.states_dropped = 0  # queued beyond MAX_QUEUED_STATES before the loop drained them
        self._wall = wall
        self._mono = mono
        self._states: deque[tuple[int, bytes, float, float]] = deque()
        self._on_arrival = on_arrival

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._closed

    # -- callbacks (Zenoh thread): hand over, nothing else ---------------------------------------------------
    def _post(self, fn: Callable[..., None], *args: object) -> None:
        loop = self._loop
        if loop is None or self._closed:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(fn, *args)

    def _state_cb(self, rid: int) -> Callable[[Any], None]:
        states, wall, mono, arrival = self._states, self._wall, self._mono, self._on_arrival

        def cb(sample: Any) -> None:
            if self._closed:
                return
            if len(states) >= MAX_QUEUED_STATES:
                with contextlib.suppress(IndexError):
                    states.popleft()
                    self.states_dropped += 1
            t = mono()
            states.append((rid, sample.payload.to_bytes(), wall(), t))
            if arrival is not None:
                arrival(rid, t)

        return cb

    def _alive_cb(self, rid: int) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            self._post(self._on_alive, rid, sample.kind == zenoh.SampleKind.PUT)

        return cb

    def _cmd_cb(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        self._post(self._on_command, name, sample.payload.to_bytes())

    def _halt_cb(self, sample: Any) -> None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        if rid is None or rid == self.robot_id or self._on_halt is None:
            return
        self._post(self._on_halt, rid, sample.payload.to_bytes())

    @property
    def queued_states(self) -> int:
        """States received and not yet handed to ``on_state`` (drained by :meth:`deliver_states`)."""
        return len(self._states)

    def deliver_states(self) -> int:
        """On the loop: hand every state queued since the last call to ``on_state``, oldest first. Returns how
        many."""
        states, n = self._states, 0
        while states:
            try:
                rid, payload, wall, mono = states.popleft()
            except IndexError:
                break
            n += 1
            self._on_state(rid, payload, wall, mono)
        self.received += n
        return n

    # -- life cycle ------------------------------------------------------------------------------------------
    def _declare(self, session: Any) -> None:
        """Declare everything on a freshly opened session (runs on the opener thread)."""
        k = self.keys
        d = self._declared
        # States and heartbeats are best effort (docs/hil.md, "TCP or best effort for the states"): a late
        # state is worth less than the next one 10 ms later, and a retransmitted one holds up the newer ones
        # behind it. On a session with a best-effort link (UDP beside TCP, or QUIC with mixed reliability)
        # they take it; on one reliable link (TCP) they go over it as before.
        self._state_pub = session.declare_publisher(
            k.state(self.robot_id),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            reliability=zenoh.Reliability.BEST_EFFORT,
        )
        self._status_pub = session.declare_publisher(k.status(self.robot_id))
        self._health_pub = session.declare_publisher(k.health(self.robot_id))
        self._beat_pub = session.declare_publisher(
            k.heartbeat(self.robot_id),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            reliability=zenoh.Reliability.BEST_EFFORT,
        )
        self._halt_pub = session.declare_publisher(
            k.halt(self.robot_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        d += [self._state_pub, self._status_pub, self._health_pub, self._beat_pub, self._halt_pub]
        d.append(session.liveliness().declare_token(k.alive(self.robot_id)))
        for j in self.in_neighbours + self.watched:
            key = k.state(j) if j in self.in_neighbours else k.heartbeat(j)
            d.append(session.declare_subscriber(key, self._state_cb(j)))
            d.append(session.liveliness().declare_subscriber(k.alive(j), self._alive_cb(j), history=True))
        for name in COMMANDS:
            d.append(session.declare_subscriber(k.cmd(name), self._cmd_cb))
        if self._on_halt is not None:
            d.append(session.declare_subscriber(k.halt_all, self._halt_cb))

    def _open_thread(self, fut: asyncio.Future[None]) -> None:
        try:
            session: Any = zenoh.open(self._config)
        except Exception as e:  # reported to the awaiting task
            self._post_result(fut, e)
            return
        except BaseException as e:  # a Rust panic (pyo3's PanicException): reported too, not a dead thread
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                raise
            self._post_result(fut, _panic_error(e))
            return
        with self._lock:
            if self._closed:  # told to close while opening
                session.close()
                return
            try:
                self._declare(session)
            except Exception as e:
                session.close()
                self._post_result(fut, e)
                return
            self._session = session
        self._post_result(fut, None)

    def _post_result(self, fut: asyncio.Future[None], err: BaseException | None) -> None:
        def settle() -> None:
            if fut.done():
                return
            if err is None:
                fut.set_result(None)
            else:
                fut.set_exception(err)

        if self._loop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(settle)

    async def open(self) -> None:
        """Open the session without blocking the loop; returns once it is open and everything is declared."""
        self._loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = self._loop.create_future()
        threading.Thread(target=self._open_thread, args=(fut,), name="zenoh-open", daemon=True).start()
        await fut

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent; safe while open() is still running."""
        with self._lock:
            self._closed = True
            session, self._session = self._session, None
            declared, self._declared = self._declared, []
        for obj in reversed(declared):
            with contextlib.suppress(Exception):
                obj.undeclare()
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    # -- publishing (loop thread) ----------------------------------------------------------------------------
    def publish_state(self, payload: bytes, heartbeat: bool = False) -> None:
        """The state, every tick; also on the heartbeat key when ``heartbeat`` (every HEARTBEAT_EVERY-th)."""
        pub = self._state_pub
        if pub is None or self._closed:
            return
        try:
            pub.put(payload)
            self.published += 1
            if heartbeat and self._beat_pub is not None:
                self._beat_pub.put(payload)
        except Exception:
            self.publish_errors += 1

    def publish_halt(self, payload: bytes) -> bool:
        """Tell the fleet this robot stopped for a fault of its own (JSON); False if it could not be sent."""
        pub = self._halt_pub
        if pub is None or self._closed:
            return False
        try:
            pub.put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:
            self.publish_errors += 1
            return False
        return True

    def publish_status(self, payload: bytes, health: bool = False) -> None:
        """The 2 Hz status, or (``health``) the 10 Hz health message (onboard/health.py); both JSON."""
        pub = self._health_pub if health else self._status_pub
        if pub is None or self._closed:
            return
        try:
            pub.put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:
            self.publish_errors += 1
