"""Neighbour-exchange impairment: per-link delay, jitter and loss, seeded.

A :class:`Network` carries messages from a sender to each of its out-neighbours (one independent directed
link per graph edge (j, i)). Every message sent at time t on a link is either lost (probability ``loss``,
independently per message and per link) or delivered at t + latency with

    latency = delay_s + jitter_s · U,  U ~ uniform[0, 1)

so the latency lies in [delay_s, delay_s + jitter_s) with mean delay_s + jitter_s / 2. Jitter can reorder
messages; the receiver keeps the newest one by sequence number (a late older message never overwrites a
newer one), like the daemon's latest-value cache. Each link has its own random stream, seeded from
(seed, sender, receiver), so the impairment of one link does not depend on the traffic of another or on the
order of calls.

Outages (``network.outages``): in the window [at_s, at_s + duration_s) of robot k, every message from or to k
is lost: one sent in it, and one in flight that would arrive in it (counted as ``lost`` and ``outage_lost``).
That is the datagram view; the HIL fleet's TCP links hold the data instead and deliver it after the outage
(hil_mock/netproxy.py). For a newest-wins receiver the difference is only when the first state after the
outage arrives.

With delay = jitter = 0 a message is available at the very instant it is sent (``deliver(t)`` with the same
t): the lockstep simulator then publishes in topological order, so a follower sees its in-neighbours' states
of the same tick.
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from onboard.core.config import NetworkConfig, Outage
from onboard.core.values import fast_frozen

__all__ = ["Delivered", "LinkStats", "Network"]

M = TypeVar("M")
_EPS_S = 1e-9


@fast_frozen
@dataclass(frozen=True)
class Delivered(Generic[M]):
    """A message as the receiver holds it: payload, sender's sequence number, send and arrival times."""

    message: M
    seq: int
    sent_s: float
    arrived_s: float


@dataclass
class LinkStats:
    """Counters of one directed link."""

    sent: int = 0
    lost: int = 0
    delivered: int = 0
    stale_dropped: int = 0  # arrived after a newer message (reordered by jitter)
    outage_lost: int = 0  # of ``lost``: sent in, or arriving in, an outage of either end
    latency_sum_s: float = 0.0

    @property
    def loss_ratio(self) -> float:
        return self.lost / self.sent if self.sent else 0.0

    @property
    def mean_latency_s(self) -> float:
        return self.latency_sum_s / self.delivered if self.delivered else 0.0


class Network(Generic[M]):
    """Directed links between robots with delay, jitter and loss; latest-value holding at the receiver."""

    def __init__(
        self,
        links: list[tuple[int, int]] | tuple[tuple[int, int], ...],
        delay_s: float = 0.0,
        jitter_s: float = 0.0,
        loss: float = 0.0,
        seed: int = 0,
        outages: Sequence[Outage] = (),
    ) -> None:
        if not (delay_s >= 0.0 and math.isfinite(delay_s)):
            raise ValueError(f"delay must be finite and >= 0, got {delay_s}")
        if not (jitter_s >= 0.0 and math.isfinite(jitter_s)):
            raise ValueError(f"jitter must be finite and >= 0, got {jitter_s}")
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {loss}")
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.loss = loss
        self.seed = seed
        self._out: dict[int, list[int]] = {}
        self._rng: dict[tuple[int, int], random.Random] = {}
        self.stats: dict[tuple[int, int], LinkStats] = {}
        for j, i in links:
            if (j, i) in self._rng:
                continue
            self._out.setdefault(j, []).append(i)
            self._rng[(j, i)] = random.Random(f"network:{seed}:{j}->{i}")
            self.stats[(j, i)] = LinkStats()
        self._seq: dict[int, int] = {}
        self._queue: list[tuple[float, int, int, int, int, float, M]] = []
        self._count = 0  # tie-breaker keeping the heap stable
        self._latest: dict[tuple[int, int], Delivered[M]] = {}
        self._ideal = delay_s == 0.0 and jitter_s == 0.0 and loss == 0.0
        self._outages: dict[int, list[tuple[float, float]]] = {}
        for o in outages:
            if not (o.at_s >= 0.0 and o.duration_s > 0.0 and math.isfinite(o.at_s + o.duration_s)):
                raise ValueError(f"outage of robot {o.robot_id}: expected at_s >= 0, duration_s > 0, got {o}")
            self._outages.setdefault(o.robot_id, []).append((o.at_s, o.at_s + o.duration_s))

    @staticmethod
    def from_config(edges: tuple[tuple[int, int], ...], cfg: NetworkConfig) -> Network[M]:
        """A network over the graph's edges with the fleet file's impairment (``network`` section)."""
        return Network(
            edges,
            delay_s=cfg.delay_s,
            jitter_s=cfg.jitter_s,
            loss=cfg.loss,
            seed=cfg.seed,
            outages=cfg.outages,
        )

    def cut_off(self, robot: int, t_s: float) -> bool:
        """Whether robot ``robot`` is in one of its outages at t_s."""
        return any(begin <= t_s < end for begin, end in self._outages.get(robot, ()))

    def prime(self, sender: int, message: M, t_s: float = 0.0) -> None:
        """Give every out-neighbour of ``sender`` an initial value (seq 0) without traffic or statistics:
        what every robot knows of the others before the start (e.g. the initial states)."""
        for dst in self._out.get(sender, ()):
            self._latest[(sender, dst)] = Delivered(message, 0, t_s, t_s)

    def send(self, t_s: float, sender: int, message: M) -> int:
        """Publish ``message`` from ``sender`` at t_s to all its out-neighbours; returns its seq number."""
        seq = self._seq.get(sender, 0) + 1
        self._seq[sender] = seq
        sender_cut = bool(self._outages) and self.cut_off(sender, t_s)
        now = Delivered(message, seq, t_s, t_s) if self._ideal else None  # frozen: one for every link
        for dst in self._out.get(sender, ()):
            link = (sender, dst)
            st = self.stats[link]
            st.sent += 1
            if sender_cut or (self._outages and self.cut_off(dst, t_s)):
                st.lost += 1
                st.outage_lost += 1
                continue
            if now is not None:
                st.delivered += 1
                self._latest[link] = now
                continue
            rng = self._rng[link]
            if self.loss and rng.random() < self.loss:
                st.lost += 1
                continue
            latency = self.delay_s + (self.jitter_s * rng.random() if self.jitter_s else 0.0)
            self._count += 1
            heapq.heappush(self._queue, (t_s + latency, self._count, sender, dst, seq, t_s, message))
        return seq

    def deliver(self, t_s: float) -> None:
        """Hand over everything that has arrived by t_s (inclusive, within 1 ns of float rounding)."""
        q = self._queue
        t_s += _EPS_S
        while q and q[0][0] <= t_s:
            arrived, _, src, dst, seq, sent, message = heapq.heappop(q)
            link = (src, dst)
            st = self.stats[link]
            if self._outages and (self.cut_off(src, arrived) or self.cut_off(dst, arrived)):
                st.lost += 1
                st.outage_lost += 1
                continue
            held = self._latest.get(link)
            if held is not None and held.seq > seq:
                st.stale_dropped += 1
                continue
            st.delivered += 1
            st.latency_sum_s += arrived - sent
            self._latest[link] = Delivered(message, seq, sent, arrived)

    def latest(self, receiver: int, sender: int) -> Delivered[M] | None:
        """The newest message from ``sender`` that ``receiver`` has, or None if nothing has arrived yet."""
        return self._latest.get((sender, receiver))

    def in_flight(self) -> int:
        return len(self._queue)
