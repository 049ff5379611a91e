"""Quantiles of latency figures: :func:`percentile` of sorted values, and :class:`LogHistogram`, a
log-bucketed histogram for quantiles over a whole run (O(1) to add, fixed memory). Pure: no I/O, no clocks.

Why not a sorted window: the daemon reported neighbour-age percentiles by sorting every age it had seen (up
to 50,000 per kind) on the loop thread every 0.5 s, for the status message. Late in a 70 s run that took
several milliseconds on this VM, and the follower with two in-neighbours woke 5-13 ms late every 0.51 s
(the stall probes showed the host was running; docs/hil.md). A bounded window would also have dropped the
run's early values silently.

Bucket k ≥ 1 holds values in [lo·r^(k-1), lo·r^k); bucket 0 everything below ``lo`` (negative values
included: a wall-clock age may be slightly negative between hosts); the last bucket everything from ``hi``
on. A quantile (nearest rank, as :func:`percentile`) is the geometric middle of its bucket,
clamped to the smallest and largest values seen, so its relative error is at most about (r - 1) / 2.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from itertools import accumulate


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """The q-quantile (nearest rank) of already sorted values; 0 for none."""
    if not sorted_values:
        return 0.0
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[k]


class LogHistogram:
    def __init__(self, lo: float = 1e-6, hi: float = 100.0, ratio: float = 1.01) -> None:
        if not (0 < lo < hi and ratio > 1):
            raise ValueError(f"expected 0 < lo < hi and ratio > 1, got lo={lo}, hi={hi}, ratio={ratio}")
        self.lo, self.hi, self.ratio = lo, hi, ratio
        self._log_lo = math.log(lo)
        self._log_ratio = math.log(ratio)
        self._inner = math.ceil((math.log(hi) - self._log_lo) / self._log_ratio)
        self._counts = [0] * (self._inner + 2)
        self.count = 0
        self.rejected = 0  # non-finite values, counted and left out
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            self.rejected += 1
            return
        if x < self.lo:
            k = 0
        elif x >= self.hi:
            k = self._inner + 1
        else:
            k = 1 + min(self._inner - 1, int((math.log(x) - self._log_lo) / self._log_ratio))
        self._counts[k] += 1
        self.count += 1
        self.min = min(self.min, x)
        self.max = max(self.max, x)

    def extend(self, xs: Iterable[float]) -> None:
        for x in xs:
            self.add(x)

    def quantile(self, q: float) -> float | None:
        """The q-quantile (nearest rank over the values added); None when empty."""
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"q must be in [0, 1], got {q}")
        if self.count == 0:
            return None
        rank = min(self.count - 1, max(0, round(q * (self.count - 1))))
        k = next(i for i, cum in enumerate(accumulate(self._counts)) if cum > rank)
        if k == 0:
            mid = self.min
        elif k == self._inner + 1:
            mid = self.max
        else:
            mid = math.exp(self._log_lo + (k - 0.5) * self._log_ratio)
        return min(self.max, max(self.min, mid))
