"""The ranges of the ``hil-mock`` commands' numeric options: finite, and within what the mock supports.

A :class:`Range` is an argparse ``type=`` (``--rate 1e9``: ``argument --rate: expected a number with
1 <= value <= 1000 (Hz: the control loop's rates), got '1e9'``) and a check of a value already parsed
(:meth:`Range.problem`). ``inf``, ``nan`` and integers beyond the range never get through.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from onboard.core.config import SERIAL_BAUD_MAX, SERIAL_BAUD_MIN


@dataclass(frozen=True)
class Range:
    """``lo <= value <= hi`` (``<`` where open); ``integer``: the value must be written as an integer."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False

    def contains(self, value: float) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        above = self.lo < value if self.lo_open else self.lo <= value
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def expected(self) -> str:
        kind = "an integer" if self.integer else "a number"
        lo, hi = _num(self.lo), _num(self.hi)
        text = f"{kind} with {lo} {'<' if self.lo_open else '<='} value {'<' if self.hi_open else '<='} {hi}"
        return f"{text} ({self.unit})" if self.unit else text

    def __call__(self, text: str) -> float:
        """argparse ``type=``: the value, or ArgumentTypeError naming the range."""
        value: float | None
        try:
            value = int(text) if self.integer else float(text)
        except ValueError:  # not a number, or an integer of more than 4300 digits
            value = None
        if value is None or not self.contains(value):
            shown = text if len(text) <= 24 else text[:21] + "..."
            raise argparse.ArgumentTypeError(f"expected {self.expected()}, got {shown!r}")
        return value

    def problem(self, option: str, value: float | None) -> str | None:
        """For a value parsed already (None: not given): ``None`` if it is fine, else the one-line error."""
        if value is None or (self.contains(value) and (not self.integer or isinstance(value, int))):
            return None
        return f"{option}: expected {self.expected()}, got {value!r}"


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


CONTROL_HZ = Range(1, 1000, "Hz: the control loop's rates")
PHYSICS_HZ = Range(1000, 100_000, "Hz: a plant step of at most 1 ms")
DURATION_S = Range(0, 100_000, "s", lo_open=True)
DELAY_S = Range(0, 10, "s")
LOSS = Range(0, 1, "a probability", hi_open=True)
SEED = Range(0, 2**63 - 1, integer=True)
DISTURBANCE_NM = Range(0, 1000, "N·m per side")
WORKERS = Range(1, 256, "processes", integer=True)
READY_TIMEOUT_S = Range(0, 3600, "s", lo_open=True)
BAUD = Range(SERIAL_BAUD_MIN, SERIAL_BAUD_MAX, "bit/s", integer=True)
TRACE_HZ = Range(0, 10_000, "Hz", lo_open=True)
TIME_SCALE = Range(0, 1000, "simulated seconds per wall second", lo_open=True)
