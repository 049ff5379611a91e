"""The raw telemetry frame as the estimator takes it: the range checks every field passes before use.

The fields are the raw Telemetry fields (firmware_protocol): the MCU's µs clock (uint32, wraps every
71.6 min), cumulative counts of the four wheels fl, rl, fr, rr (int32, wrapping), raw gyro and accelerometer
registers (int16); raw -> SI conversions live in :mod:`onboard.core.imu`. A frame from the wire always fits;
one built by hand may not, and is rejected (counted, never used; the estimate is held) for a non-integer or
non-finite value (``"nonfinite"``) or a value outside its register's range (``"range"``). The checks of time
and motion between frames are the odometry's (:mod:`.odometry`).
"""

from __future__ import annotations

import math

from onboard.core.imu import INT16_MAX, INT16_MIN
from onboard.core.model import RawSensorFrame

__all__ = ["HALF32", "INT32_MAX", "INT32_MIN", "UINT32", "CheckedFrame", "as_ints", "check_frame"]

UINT32 = 1 << 32
"""The modulus of the MCU clock and of the encoder counters' differences."""
HALF32 = 1 << 31
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1

CheckedFrame = tuple[int, tuple[int, ...], tuple[int, ...], tuple[int, ...]]
"""A frame's fields as ints within their ranges: (MCU time, counts, gyro, accelerometer)."""


def as_ints(values: tuple[object, ...], lo: int, hi: int) -> tuple[int, ...] | str:
    """The values as ints within [lo, hi], or the rejection reason ("nonfinite" or "range")."""
    out = []
    for v in values:
        if type(v) is not int:
            if isinstance(v, float):
                if not math.isfinite(v):
                    return "nonfinite"
                if not v.is_integer():
                    return "range"
                v = int(v)
            elif isinstance(v, int) and not isinstance(v, bool):
                v = int(v)
            else:
                return "range"
        if v < lo or v > hi:
            return "range"
        out.append(v)
    return tuple(out)


def _ints_within(values: tuple[object, ...], lo: int, hi: int) -> bool:
    """Every value a plain int within [lo, hi] (what a frame from the wire has)."""
    for v in values:  # noqa: SIM110 (a plain loop: all() over a generator costs more per frame)
        if type(v) is not int or v < lo or v > hi:
            return False
    return True


def check_frame(f: RawSensorFrame) -> CheckedFrame | str:
    """The frame's fields range-checked (a frame from the wire always fits; one built by hand may not)."""
    mcu_time_us, encoder_counts, gyro_raw, accel_raw = (
        f.mcu_time_us,
        f.encoder_counts,
        f.gyro_raw,
        f.accel_raw,
    )
    if (  # the wire's frame: plain ints in tuples, all within range; taken as they are
        type(mcu_time_us) is int
        and 0 <= mcu_time_us < UINT32
        and type(encoder_counts) is tuple
        and type(gyro_raw) is tuple
        and type(accel_raw) is tuple
        and len(encoder_counts) == 4
        and len(gyro_raw) == 3
        and len(accel_raw) == 3
        and _ints_within(encoder_counts, INT32_MIN, INT32_MAX)
        and _ints_within(gyro_raw, INT16_MIN, INT16_MAX)
        and _ints_within(accel_raw, INT16_MIN, INT16_MAX)
    ):
        return (mcu_time_us, encoder_counts, gyro_raw, accel_raw)
    if len(encoder_counts) != 4 or len(gyro_raw) != 3 or len(accel_raw) != 3:
        return "range"
    t = as_ints((mcu_time_us,), 0, UINT32 - 1)
    if isinstance(t, str):
        return t
    c = as_ints(encoder_counts, INT32_MIN, INT32_MAX)
    if isinstance(c, str):
        return c
    g = as_ints(gyro_raw, INT16_MIN, INT16_MAX)
    if isinstance(g, str):
        return g
    a = as_ints(accel_raw, INT16_MIN, INT16_MAX)
    if isinstance(a, str):
        return a
    return (t[0], c, g, a)
