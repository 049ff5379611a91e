"""Side totals to wheels: equal front/rear split, per-wheel saturation preserving the direction."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard.core.allocation import saturate, split_sides


def test_split_is_equal_front_rear() -> None:
    w = split_sides(1.2, -0.6)
    assert (w.fl_nm, w.rl_nm, w.fr_nm, w.rr_nm) == (0.6, 0.6, -0.3, -0.3)
    assert (w.left_nm, w.right_nm) == (1.2, -0.6)


def test_within_limits_is_untouched() -> None:
    assert saturate(3.9, -4.0, 2.0) == (3.9, -4.0, False)


def test_scaling_keeps_the_ratio() -> None:
    tl, tr, s = saturate(8.0, -2.0, 2.0)
    assert s and (tl, tr) == pytest.approx((4.0, -1.0))
    tl, tr, s = saturate(-1.0, -16.0, 1.0)
    assert s and (tl, tr) == pytest.approx((-0.125, -2.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_gives_zero(bad: float) -> None:
    assert saturate(bad, 1.0, 2.0) == (0.0, 0.0, True)
    assert saturate(1.0, bad, 2.0) == (0.0, 0.0, True)


@given(st.floats(-1e12, 1e12), st.floats(-1e12, 1e12), st.floats(0.01, 10.0))
def test_every_wheel_within_the_limit_and_direction_kept(tl: float, tr: float, lim: float) -> None:
    sl, sr, s = saturate(tl, tr, lim)
    w = split_sides(sl, sr)
    assert max(abs(w.fl_nm), abs(w.rl_nm), abs(w.fr_nm), abs(w.rr_nm)) <= lim * (1 + 1e-12)
    assert s == (max(abs(tl), abs(tr)) > 2 * lim)
    # same direction: the cross product vanishes and the dot product is non-negative
    assert abs(sl * tr - sr * tl) <= 1e-9 * (abs(tl) + abs(tr)) * (abs(sl) + abs(sr)) + 1e-300
    assert sl * tl + sr * tr >= 0.0
