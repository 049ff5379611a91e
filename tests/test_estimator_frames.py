"""The raw frame's range checks (onboard.core.estimator.frames): what passes, and the rejection reasons."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from onboard.core.estimator.frames import INT32_MAX, INT32_MIN, UINT32, as_ints, check_frame
from onboard.core.model import RawSensorFrame

GOOD = RawSensorFrame(123_456, (1, -2, 3, -4), (10, -20, 30), (-100, 200, 16384))


def test_a_frame_from_the_wire_passes_as_ints() -> None:
    assert check_frame(GOOD) == (123_456, (1, -2, 3, -4), (10, -20, 30), (-100, 200, 16384))
    edges = RawSensorFrame(UINT32 - 1, (INT32_MIN, INT32_MAX, 0, 0), (-32768, 32767, 0), (32767, -32768, 0))
    assert check_frame(edges) == (
        UINT32 - 1,
        (INT32_MIN, INT32_MAX, 0, 0),
        (-32768, 32767, 0),
        (32767, -32768, 0),
    )


def test_integral_floats_pass_as_ints() -> None:
    chk = check_frame(RawSensorFrame(5000.0, (1.0, 2, 3, 4), (0, 0, -7.0), (0, 0, 0)))  # type: ignore[arg-type]
    assert chk == (5000, (1, 2, 3, 4), (0, 0, -7), (0, 0, 0))
    assert not isinstance(chk, str) and type(chk[0]) is int and type(chk[2][2]) is int


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("mcu_time_us", math.nan, "nonfinite"),
        ("gyro_raw", (0, math.inf, 0), "nonfinite"),
        ("mcu_time_us", UINT32, "range"),
        ("mcu_time_us", -1, "range"),
        ("encoder_counts", (INT32_MAX + 1, 0, 0, 0), "range"),
        ("encoder_counts", (0, INT32_MIN - 1, 0, 0), "range"),
        ("gyro_raw", (0, 0, 32768), "range"),
        ("accel_raw", (0, -32769, 0), "range"),
        ("accel_raw", (0.5, 0, 0), "range"),  # not an integer
        ("gyro_raw", (True, 0, 0), "range"),  # a bool is not a register value
        ("gyro_raw", ("1", 0, 0), "range"),
        ("encoder_counts", (0, 0, 0), "range"),  # three wheels
        ("accel_raw", (0, 0, 0, 0), "range"),
    ],
)
def test_a_bad_field_names_the_reason(field: str, value: object, reason: str) -> None:
    assert check_frame(replace(GOOD, **{field: value})) == reason  # type: ignore[arg-type]


def test_as_ints_checks_every_value_against_the_bounds() -> None:
    assert as_ints((0, 5.0, 10), 0, 10) == (0, 5, 10)
    assert as_ints((0, 11), 0, 10) == "range"
    assert as_ints((-math.inf,), 0, 10) == "nonfinite"
    assert as_ints((), 0, 10) == ()


def _by_as_ints(f: RawSensorFrame) -> object:
    """The reference: every field through as_ints (check_frame before its fast path)."""
    if len(f.encoder_counts) != 4 or len(f.gyro_raw) != 3 or len(f.accel_raw) != 3:
        return "range"
    parts = [
        as_ints((f.mcu_time_us,), 0, UINT32 - 1),
        as_ints(f.encoder_counts, INT32_MIN, INT32_MAX),
        as_ints(f.gyro_raw, -32768, 32767),
        as_ints(f.accel_raw, -32768, 32767),
    ]
    for p in parts:
        if isinstance(p, str):
            return p
    t, c, g, a = parts
    return (t[0], c, g, a)  # type: ignore[index]


class _Int(int):
    pass


@pytest.mark.parametrize(
    "frame",
    [
        GOOD,
        RawSensorFrame(UINT32, (0, 0, 0, 0), (0, 0, 0), (0, 0, 0)),
        RawSensorFrame(-1, (0, 0, 0, 0), (0, 0, 0), (0, 0, 0)),
        RawSensorFrame(0, (INT32_MAX + 1, 0, 0, 0), (0, 0, 0), (0, 0, 0)),
        RawSensorFrame(0, (0, 0, 0, INT32_MIN - 1), (0, 0, 0), (0, 0, 0)),
        RawSensorFrame(0, (0, 0, 0, 0), (0, 0, 32768), (0, 0, 0)),
        RawSensorFrame(0, (0, 0, 0, 0), (0, 0, 0), (-32769, 0, 0)),
        RawSensorFrame(0, [1, 2, 3, 4], (0, 0, 0), (0, 0, 0)),  # type: ignore[arg-type]
        RawSensorFrame(0, (True, 2, 3, 4), (0, 0, 0), (0, 0, 0)),  # type: ignore[arg-type]
        RawSensorFrame(_Int(7), (_Int(1), 2, 3, 4), (0, 0, 0), (0, 0, 0)),
        RawSensorFrame(0, (1, 2, 3), (0, 0, 0), (0, 0, 0)),  # type: ignore[arg-type]
        RawSensorFrame(0.5, (1, 2, 3, 4), (0, 0, 0), (0, 0, 0)),  # type: ignore[arg-type]
        RawSensorFrame(0, (1, 2, 3, 4), (0, 0, math.inf), (0, 0, 0)),  # type: ignore[arg-type]
    ],
)
def test_the_wire_fast_path_gives_what_as_ints_gives(frame: RawSensorFrame) -> None:
    """Plain ints in tuples within range are taken as they are; anything else goes through as_ints, so the
    result (values, reason) is the same either way, and the ints are plain ints."""
    got = check_frame(frame)
    assert got == _by_as_ints(frame)
    if not isinstance(got, str):
        assert type(got[0]) is int and all(type(v) is int for part in got[1:] for v in part)  # type: ignore[union-attr]
