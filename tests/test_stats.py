"""onboard.core.stats: quantiles within the bucket resolution of exact ones, in fixed memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.core.stats import LogHistogram, percentile


def test_quantiles_match_exact_nearest_rank_within_the_bucket_resolution() -> None:
    rng = np.random.default_rng(7)
    xs = rng.lognormal(mean=math.log(2e-3), sigma=0.8, size=20_000)  # ages around 2 ms
    h = LogHistogram(ratio=1.01)
    h.extend(float(x) for x in xs)
    exact = sorted(float(x) for x in xs)
    for q in (0.0, 0.01, 0.5, 0.9, 0.99, 1.0):
        got = h.quantile(q)
        assert got is not None
        assert got == pytest.approx(percentile(exact, q), rel=0.006), q
    assert h.count == 20_000 and h.max == exact[-1] and h.min == exact[0]


def test_underflow_overflow_negative_and_non_finite_values() -> None:
    h = LogHistogram(lo=1e-3, hi=1.0)
    for x in (-0.002, 0.0, 5e-4, 0.01, 3.0, math.nan, math.inf):
        h.add(x)
    assert (h.count, h.rejected) == (5, 2)
    assert h.quantile(0.0) == -0.002  # the smallest value seen, not a bucket edge
    assert h.quantile(1.0) == 3.0  # the largest
    assert h.quantile(0.75) == pytest.approx(0.01, rel=0.01)
    assert LogHistogram().quantile(0.5) is None


@pytest.mark.parametrize("bad", [{"lo": 0.0}, {"lo": 2.0, "hi": 1.0}, {"ratio": 1.0}])
def test_bad_parameters_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="expected 0 < lo < hi"):
        LogHistogram(**bad)
    with pytest.raises(ValueError, match="q must be"):
        LogHistogram().quantile(1.5)


def test_memory_does_not_grow_with_the_number_of_values() -> None:
    h = LogHistogram()
    h.extend([1e-3] * 10)
    buckets = len(h._counts)
    h.extend(float(x) for x in np.linspace(1e-4, 1e-1, 200_000))
    assert len(h._counts) == buckets  # fixed memory (and query work) whatever the run's length
    assert h.count == 200_010 and h.quantile(0.5) == pytest.approx(0.05, rel=0.01)
