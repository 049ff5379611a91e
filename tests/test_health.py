"""The daemon's 10 Hz health message (onboard/health.py): its fields, its rounding, no NaN on the wire."""

from __future__ import annotations

import json
import math

from onboard.health import health_payload


def _payload(**over: object) -> dict[str, object]:
    args: dict[str, object] = {
        "robot_id": 1,
        "unix_s": 1797281002.81541,
        "state": "RUNNING",
        "t_s": 10.000933,
        "eta_m": (0.028912345, -0.0196),
        "rho_m": 0.41612345,
        "margin": 0.930412,
        "late_max_s": 0.00091234,
        "overruns": 2,
        "ages_s": {0: 0.0021234, 2: None},
    }
    args.update(over)
    raw = health_payload(**args)  # type: ignore[arg-type]
    assert b" " not in raw  # compact: every byte is on the link ten times a second
    out = json.loads(raw)
    assert isinstance(out, dict)
    return out


def test_a_followers_health() -> None:
    h = _payload()
    assert h == {
        "robot": 1,
        "unix_s": 1797281002.8154,
        "state": "RUNNING",
        "t_s": 10.001,
        "eta_m": [0.02891, -0.0196],
        "rho_m": 0.41612,
        "margin": 0.9304,
        "late_max_ms": 0.912,
        "overruns": 2,
        "ages_ms": {"0": 2.12, "2": None},
    }


def test_no_formation_error_is_null_and_so_are_its_funnel_and_margin() -> None:
    h = _payload(eta_m=None, rho_m=0.4, margin=0.9, t_s=None, ages_s={})
    assert h["eta_m"] is None and h["rho_m"] is None and h["margin"] is None and h["t_s"] is None
    assert h["ages_ms"] == {}


def test_a_non_finite_value_is_null_never_nan() -> None:
    raw = health_payload(
        robot_id=3, unix_s=1.0, state="RUNNING", t_s=math.inf, eta_m=(math.nan, 0.1), rho_m=math.nan,
        margin=math.nan, late_max_s=math.nan, overruns=0, ages_s={1: math.inf},
    )  # fmt: skip
    assert b"NaN" not in raw and b"Infinity" not in raw
    h = json.loads(raw)
    assert (
        h["eta_m"] is None and h["t_s"] is None and h["late_max_ms"] is None and h["ages_ms"] == {"1": None}
    )
