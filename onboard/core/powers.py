"""Real-valued fractional powers of odd-root ratios (docs/design.md §4.4).

For an exponent a/b with b odd, x^(a/b) is real for every real x: x^(a/b) = sign(x)^a |x|^(a/b). With the
manifold's odd integers m_s, n_s, p_s, q_s (eq. 15) the parities are fixed by the construction:

- q_s/p_s (odd/odd): odd function, ``spow(x, q/p)`` (e.g. x^(9/7) = sign(x)|x|^(9/7));
- m_s/n_s - p_s/q_s = (m q - p n)/(n q): even numerator, ``abs(x) ** e`` (x^(46/45) = |x|^(46/45));
- m_s/n_s - p_s/q_s - 1: odd numerator, ``spow`` (x^(1/45) = sign(x)|x|^(1/45));
- q_s/p_s - 1 = (q - p)/p: even numerator, ``abs(x) ** e`` (x^(2/7) = |x|^(2/7)).

Only floats and :mod:`math` here: these run in the control tick.
"""

from __future__ import annotations

import math
from fractions import Fraction


def spow(x: float, e: float) -> float:
    """sign(x)|x|^e: x^(a/b) for an odd numerator a (and odd b). spow(0, e) = 0 for e > 0."""
    return math.copysign(abs(x) ** e, x)


def odd_ratio(num: int, den: int) -> Fraction:
    """num/den as a reduced fraction, checking that the real power x^(num/den) is defined for x < 0."""
    f = Fraction(num, den)
    if f.denominator % 2 == 0:
        raise ValueError(f"x^({num}/{den}) is not real for x < 0: the reduced denominator is even")
    return f


def is_odd_function(f: Fraction) -> bool:
    """Whether x -> x^f (f with an odd denominator) is odd (numerator odd) rather than even."""
    return f.numerator % 2 == 1
