"""The daemon's health message on ``<prefix>/robot/<id>/health`` (docs/live-view.md). Pure: no I/O.

Every :data:`HEALTH_EVERY_S` (10 Hz), compact JSON, for the ground station's live view (``onboard-ctl
foxglove``): what the 2 Hz status carries only as aggregates, at a rate a plot can show.

    {"robot": 1, "unix_s": 1797281002.815, "state": "RUNNING", "t_s": 10.0,
     "eta_m": [0.0289, 0.0196], "rho_m": 0.416, "margin": 0.9304,
     "late_max_ms": 0.91, "overruns": 0, "ages_ms": {"0": 2.1}}

- ``eta_m``, ``rho_m``, ``margin``: the follower's formation error η (x, y; m), the funnel ρ (m) and its
  normalised margin from the last control step; null for the leader, outside RUNNING and when not finite.
- ``late_max_ms``: the largest loop lateness over the ticks since the previous health message (ms).
- ``overruns``: the loop's overrun counter (from the RUNNING transition on, as in the status).
- ``ages_ms``: each in-neighbour's age as the tick saw it (ms; null when unknown).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping

HEALTH_EVERY_S = 0.1
"""Period of the health message (10 Hz)."""
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
"""json.dumps with these arguments builds a new encoder for every call: one, built once."""


def _r(x: float | None, digits: int) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(x, digits)


def health_payload(
    *,
    robot_id: int,
    unix_s: float,
    state: str,
    t_s: float | None,
    eta_m: tuple[float, float] | None,
    rho_m: float | None,
    margin: float | None,
    late_max_s: float,
    overruns: int,
    ages_s: Mapping[int, float | None],
) -> bytes:
    """One health message (compact JSON, no NaN: a non-finite number is null)."""
    eta = None
    if eta_m is not None and all(math.isfinite(e) for e in eta_m):
        eta = [round(eta_m[0], 5), round(eta_m[1], 5)]
    body = {
        "robot": robot_id,
        "unix_s": round(unix_s, 4),
        "state": state,
        "t_s": _r(t_s, 3),
        "eta_m": eta,
        "rho_m": _r(rho_m, 5) if eta is not None else None,
        "margin": _r(margin, 4) if eta is not None else None,
        "late_max_ms": _r(late_max_s * 1e3, 3),
        "overruns": overruns,
        "ages_ms": {str(j): None if a is None else _r(a * 1e3, 2) for j, a in ages_s.items()},
    }
    return _ENCODE(body).encode()
