"""A progress line on a terminal: ``\\r``-updated, on stderr, nothing at all when it is not a terminal.

``hil-mock sim`` shows the simulated time against the total, ``hil-mock matrix`` the cases done against the
total; both with the percentage, the wall time elapsed and the estimated time left (elapsed × left / done)::

    hil-mock sim: 12.3/70.0 s simulated  18%  elapsed 0:02  ETA 0:09
    hil-mock matrix: 5/24 cases  21%  elapsed 0:41  ETA 2:36

Updates are written at most every ``min_interval_s`` of wall time (the caller may report far more often);
:meth:`Progress.finish` writes the last state and ends the line, so that what follows starts on its own.
The stream and the clock are parameters (tests pass a fake terminal and a fake clock).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["Progress", "format_duration"]


class Stream(Protocol):
    def write(self, text: str, /) -> object: ...
    def flush(self) -> object: ...
    def isatty(self) -> bool: ...


def format_duration(seconds: float) -> str:
    """``m:ss`` (``h:mm:ss`` from an hour on); ``-:--`` when not known."""
    if not (math.isfinite(seconds) and seconds >= 0.0):
        return "-:--"
    s = round(seconds)
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class Progress:
    """The progress of ``total`` units of work (``unit``: e.g. ``"s simulated"``, ``"cases"``).

    Inactive (writes nothing, ever) unless ``stream.isatty()``. Call :meth:`update` with the work done so
    far, then :meth:`finish` once.
    """

    def __init__(
        self,
        stream: Stream,
        label: str,
        total: float,
        unit: str,
        *,
        decimals: int = 0,
        min_interval_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream
        self.active = bool(stream.isatty())
        self.label = label
        self.total = total
        self.unit = unit
        self.decimals = decimals
        self.min_interval_s = min_interval_s
        self.clock = clock
        self.t0 = clock()
        self._last_write = -math.inf
        self._width = 0
        self.done = 0.0

    def line(self, done: float) -> str:
        """The text of the line for ``done`` units done now (no ``\\r``)."""
        elapsed = self.clock() - self.t0
        frac = done / self.total if self.total > 0 else 1.0
        eta = elapsed * (self.total - done) / done if done > 0 else math.nan
        d = self.decimals
        return (
            f"{self.label}: {done:.{d}f}/{self.total:.{d}f} {self.unit}  {100.0 * frac:3.0f}%  "
            f"elapsed {format_duration(elapsed)}  ETA {format_duration(eta)}"
        )

    def update(self, done: float, total: float | None = None) -> None:
        """Record ``done`` units done (of ``total``, if given: a total known only once the work runs);
        rewrite the line if the last write is ``min_interval_s`` old."""
        self.done = done
        if total is not None:
            self.total = total
        if not self.active:
            return
        now = self.clock()
        if now - self._last_write < self.min_interval_s:
            return
        self._last_write = now
        self._write(self.line(done))

    def finish(self) -> None:
        """Write the final state and end the line (nothing when inactive or nothing was written yet, e.g.
        the work failed before it started; again: nothing)."""
        if not self.active or self._last_write == -math.inf:
            self.active = False
            return
        self._write(self.line(self.done))
        self.stream.write("\n")
        self.stream.flush()
        self.active = False

    def _write(self, text: str) -> None:
        pad = max(0, self._width - len(text))  # blank out what a longer previous line left
        self._width = len(text)
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
