"""Latest-value cache of the in-neighbours' states, with age, sequence and validity (docs/design.md §3, §5.2).

Pure: the caller passes the clocks in. Two ages are tracked per neighbour:

- the *sender age* ``now_unix_s - sent_unix_s``: the one-way delay plus how long the value has been held, from
  the sender's wall time in the message (robots' clocks are disciplined by chrony);
- the *reception age* ``now_mono_s - recv_mono_s``: how long ago this host received it, on its own monotonic
  clock, so that a neighbour whose clock runs ahead still goes stale when it stops sending.

A neighbour is *fresh* when it has a value, its liveliness token has not been withdrawn, and both ages are
within the timeout. A sender age below ``-timeout`` means the two wall clocks disagree by more than the
timeout: the value is not used (clock skew).

Messages that fail decoding are rejected by the caller (onboard/wire.py) and counted here with :meth:`reject`;
duplicates and messages older than the held one are counted and dropped by :meth:`accept`.

Ordering (docs/daemon.md, "Which state is newer"): a message is *newer* than the held one when

1. its sender time lies within ``timeout`` of this host's wall clock (a message from further in the future
   is rejected as ``clock_skew``, one older than the timeout is counted as ``late`` and dropped: neither can
   ever be held, so neither can make later genuine states look old);
2. and, while the held value is live (received less than ``timeout`` ago on this host's monotonic clock):
   from the same sender boot (``boot_id``), its seq is ahead in serial-number arithmetic (RFC 1982, modulo
   2^32: a wrap is not a restart); from another boot, its sender time is later than the held one's.
   Once the held value has expired, any message that passes 1 is taken.

So no single message, forged or from a sender whose clock ran ahead, locks a neighbour out for longer than
``timeout``: a held message that later ones cannot replace ages on the sender-time clock, and the neighbour
turns stale (the robot stops: the safe side) when it expires. What an authenticated sender can still do by
lying is in docs/daemon.md.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from onboard.core.model import RobotState
from onboard.core.values import fast_frozen


@fast_frozen
@dataclass(frozen=True)
class NeighbourState:
    """One robot's published state as carried on the bus (the decoded form of onboard/wire.py's layout).

    status: the sender's state-machine state (onboard.core.statemachine.State, as an int).
    """

    robot_id: int
    seq: int
    sent_unix_ns: int
    state: RobotState
    status: int
    boot_id: int = 0  # random per start of the sender's daemon: tells a restart from a seq wrap

    @property
    def sent_unix_s(self) -> float:
        return self.sent_unix_ns * 1e-9


@dataclass
class _Entry:
    robot_id: int
    last: NeighbourState | None = None
    recv_mono_s: float = 0.0
    alive: bool | None = None  # None: no liveliness news yet
    accepted: int = 0
    old: int = 0  # duplicates or older than the held value
    late: int = 0  # sender time older than the timeout on arrival
    reboots: int = 0  # accepted from a new sender boot while the held value was live
    rejected: Counter[str] = field(default_factory=Counter)


@fast_frozen
@dataclass(frozen=True)
class NeighbourView:
    """What the control tick gets for one in-neighbour."""

    robot_id: int
    state: RobotState
    status: int
    seq: int
    age_s: float  # sender age (wall clocks)
    recv_age_s: float  # reception age (this host's monotonic clock)


SEQ_MODULUS = 1 << 32


def seq_newer(a: int, b: int) -> bool:
    """Whether u32 seq ``a`` is ahead of ``b`` in serial-number arithmetic (RFC 1982): 0 < (a - b) mod 2^32
    < 2^31. A wrap from 2^32 - 1 to 0 is a step forward."""
    d = (a - b) % SEQ_MODULUS
    return 0 < d < SEQ_MODULUS // 2


class NeighbourCache:
    """The latest valid state of each watched robot. Only the ids given at construction are kept.

    ``kinds`` names each robot's relation in the problem strings (default ``in-neighbour``; the daemon also
    watches its out-neighbours, as ``out-neighbour``).
    """

    def __init__(
        self,
        ids: tuple[int, ...] | list[int],
        timeout_s: float,
        kinds: dict[int, str] | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._entries: dict[int, _Entry] = {i: _Entry(i) for i in ids}
        self._kinds = {i: (kinds or {}).get(i, "in-neighbour") for i in ids}

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(self._entries)

    def __contains__(self, robot_id: object) -> bool:
        return robot_id in self._entries

    def accept(self, msg: NeighbourState, now_unix_s: float, now_mono_s: float) -> bool:
        """Store ``msg`` if it is newer than the held value (the module's ordering rule). Returns whether."""
        e = self._entries.get(msg.robot_id)
        if e is None:
            return False
        age_s = now_unix_s - msg.sent_unix_s
        if age_s < -self.timeout_s:
            e.rejected["clock_skew"] += 1
            return False
        if age_s > self.timeout_s:
            e.late += 1
            return False
        last = e.last
        if last is not None and now_mono_s - e.recv_mono_s <= self.timeout_s:
            if msg.boot_id == last.boot_id:
                if not seq_newer(msg.seq, last.seq):
                    e.old += 1
                    return False
            elif msg.sent_unix_ns <= last.sent_unix_ns:
                e.old += 1
                return False
            else:
                e.reboots += 1
        e.last = msg
        e.recv_mono_s = now_mono_s
        e.accepted += 1
        return True

    def reject(self, robot_id: int, reason: str) -> None:
        """Count a message from ``robot_id`` that failed validation (reason: WireError.reason)."""
        e = self._entries.get(robot_id)
        if e is not None:
            e.rejected[reason] += 1

    def set_alive(self, robot_id: int, alive: bool) -> None:
        """Liveliness news: a token appeared (True) or was withdrawn / its session's lease expired (False)."""
        e = self._entries.get(robot_id)
        if e is not None:
            e.alive = alive

    def view(self, robot_id: int, now_unix_s: float, now_mono_s: float) -> NeighbourView | None:
        e = self._entries[robot_id]
        last = e.last
        if last is None:
            return None
        return NeighbourView(
            robot_id,
            last.state,
            last.status,
            last.seq,
            now_unix_s - last.sent_unix_s,
            now_mono_s - e.recv_mono_s,
        )

    def problem(self, robot_id: int, now_unix_s: float, now_mono_s: float) -> str | None:
        """Why ``robot_id`` is not fresh, or None when it is."""
        e = self._entries[robot_id]
        if e.alive is False:
            return f"{self._who(robot_id)} lost (liveliness token withdrawn)"
        last = e.last
        if last is None:
            rej = ", ".join(f"{k}: {n}" for k, n in sorted(e.rejected.items()))
            rej = f" ({rej} rejected)" if rej else ""
            return f"{self._who(robot_id)}: no valid state received yet{rej}"
        age_s = now_unix_s - last.sent_unix_s  # the ages of view(), without building one
        recv_age_s = now_mono_s - e.recv_mono_s
        timeout = self.timeout_s
        if age_s > timeout:
            return f"{self._who(robot_id)} stale: age {age_s:.3f} s > {timeout:g} s"
        if recv_age_s > timeout:
            return f"{self._who(robot_id)} stale: last received {recv_age_s:.3f} s ago > {timeout:g} s"
        if age_s < -timeout:
            return f"{self._who(robot_id)}: clock skew, its state is {-age_s:.3f} s in the future"
        return None

    def _who(self, robot_id: int) -> str:
        return f"{self._kinds[robot_id]} {robot_id}"

    def problem_of(self, ids: tuple[int, ...], now_unix_s: float, now_mono_s: float) -> str | None:
        """The first problem among ``ids`` (all of them known to the cache), or None."""
        for i in ids:
            p = self.problem(i, now_unix_s, now_mono_s)
            if p is not None:
                return p
        return None

    def first_problem(self, now_unix_s: float, now_mono_s: float) -> str | None:
        """Why the first in-neighbour that is not fresh is not (a cause string); None when all are fresh."""
        return self.problem_of(self.ids, now_unix_s, now_mono_s)

    def fresh_views(
        self, now_unix_s: float, now_mono_s: float, ids: tuple[int, ...] | None = None
    ) -> dict[int, NeighbourView]:
        """Views of the fresh ones among ``ids`` (default: every watched robot)."""
        out: dict[int, NeighbourView] = {}
        for i in self._entries if ids is None else ids:
            if self.problem(i, now_unix_s, now_mono_s) is None:
                v = self.view(i, now_unix_s, now_mono_s)
                if v is not None:  # always: a fresh neighbour has a value
                    out[i] = v
        return out

    def counters(self) -> dict[int, dict[str, object]]:
        """Per neighbour: accepted, old, rejected (by reason), alive."""
        return {
            i: {
                "accepted": e.accepted,
                "old": e.old,
                "late": e.late,
                "reboots": e.reboots,
                "rejected": dict(e.rejected),
                "rejected_total": sum(e.rejected.values()),
                "alive": e.alive,
            }
            for i, e in self._entries.items()
        }

    def rejected_total(self) -> int:
        return sum(sum(e.rejected.values()) for e in self._entries.values())
