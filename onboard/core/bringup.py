"""Bring-up of a new robot, the pure part: what the recorded sensor frames say about the robot's wiring.

The shell (onboard/bringup.py, ``onboard bringup``) drives the motor board and records the frames, as the
hardware component delivers them (the fleet file's current ``robots[k].wiring`` already applied):

- ``rest``: the robot still (wheels lifted, disarmed): the accelerometer must read +1 g on z (up);
- ``lifted[w]``: a short forward torque pulse on wheel w alone, the wheels off the ground: its encoder must
  count up and no other wheel may move. This sees only the product of the motor's and the encoder's signs;
- ``floor[w]``: the same pulse with the robot on the floor: a left wheel pushing forward turns the robot
  clockwise (yaw rate down), a right one counter-clockwise (eq. 3: ω̇ ∝ τ_R - τ_L). The gyro, whose yaw axis
  the gravity check has fixed, tells which way the motor really pushed, which splits the lifted product into
  the motor's sign and the encoder's;
- ``turn``: an in-place turn (left wheels back, right forward): the gyro's yaw rate must rise (positive,
  counter-clockwise) and the encoders' differential must say the same.

:func:`analyse` returns the table's rows (:class:`Check`) and the wiring that fixes what is flipped
(:class:`Analysis`); :func:`snippet` the fleet-file lines for it, :func:`table` the table as text. Rates are
compared as changes (end of the pulse minus before it), so a gyro offset or a robot still rolling from the
previous step does not count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.core.config import WHEELS, WiringConfig, format_imu_axes
from onboard.core.imu import GRAVITY_MPS2, ImuScale
from onboard.core.model import RawSensorFrame

__all__ = [
    "Analysis",
    "BringupThresholds",
    "Check",
    "Recording",
    "Window",
    "analyse",
    "snippet",
    "table",
]

_SHORT = ("FL", "RL", "FR", "RR")
_Axes = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class Window:
    """The frames of one step: before it (the baseline), during the pulse, and after it (the wheels
    coasting to a stop, still counted as the step's motion)."""

    before: tuple[RawSensorFrame, ...]
    during: tuple[RawSensorFrame, ...]
    after: tuple[RawSensorFrame, ...] = ()


@dataclass(frozen=True)
class Recording:
    """Everything one bring-up run recorded. ``floor`` and ``turn`` are None when the floor steps were
    skipped (``--no-floor``)."""

    rest: tuple[RawSensorFrame, ...]
    lifted: tuple[Window, Window, Window, Window]
    floor: tuple[Window, Window, Window, Window] | None = None
    turn: Window | None = None


@dataclass(frozen=True)
class BringupThresholds:
    """What counts as motion. min_counts: a wheel turned (or moved when it should not); min_yaw_radps: the
    robot turned; gravity_tol_g: how far from 1 g the up axis may read; rate_frames: frames averaged for a
    rate at the end of a pulse."""

    min_counts: int
    min_yaw_radps: float = 0.05
    gravity_tol_g: float = 0.15
    rate_frames: int = 10

    @staticmethod
    def for_encoders(counts_per_rev: int, telemetry_hz: float) -> BringupThresholds:
        """A wheel moved: 1/50 of a turn (7.2°); rates over the last 50 ms of a pulse."""
        return BringupThresholds(
            min_counts=max(2, counts_per_rev // 50), rate_frames=max(2, round(0.05 * telemetry_hz))
        )


@dataclass(frozen=True)
class Check:
    """One row of the table; ``ok`` None: not run (skipped)."""

    check: str
    expected: str
    measured: str
    ok: bool | None


@dataclass(frozen=True)
class Analysis:
    """The rows, the wiring that fixes what was found flipped (``wiring``; the current one if nothing
    was), and what no fleet-file field can fix or this run could not decide (``unresolved``)."""

    checks: tuple[Check, ...]
    wiring: WiringConfig
    unresolved: tuple[str, ...]

    @property
    def passed(self) -> bool:
        return all(c.ok is not False for c in self.checks)


# ------------------------------------------------------------------------------------------------ helpers


def _wrap32(d: int) -> int:
    return ((d + (1 << 31)) % (1 << 32)) - (1 << 31)


def _counts_delta(a: RawSensorFrame, b: RawSensorFrame) -> tuple[int, int, int, int]:
    ca, cb = a.encoder_counts, b.encoder_counts
    d = [_wrap32(cb[k] - ca[k]) for k in range(4)]
    return (d[0], d[1], d[2], d[3])


def _dt_s(a: RawSensorFrame, b: RawSensorFrame) -> float:
    return ((b.mcu_time_us - a.mcu_time_us) % (1 << 32)) / 1e6


def _sign(x: float) -> int:
    return 1 if x > 0 else -1 if x < 0 else 0


def _vec(axis: tuple[int, int]) -> tuple[int, int, int]:
    s, a = axis
    return (s if a == 0 else 0, s if a == 1 else 0, s if a == 2 else 0)


def _axis(v: tuple[int, int, int]) -> tuple[int, int]:
    for a in range(3):
        if v[a]:
            return (v[a], a)
    raise ValueError(f"not a signed basis vector: {v}")


def _cross(u: tuple[int, int, int], v: tuple[int, int, int]) -> tuple[int, int, int]:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _up_correction(up: tuple[int, int]) -> _Axes:
    """A right-handed signed permutation whose z is ``up`` (of the current axes) and whose x is the current
    x where it can be (else the first axis left)."""
    x_axis = 0 if up[1] != 0 else 1
    x = (1, x_axis)
    y = _axis(_cross(_vec(up), _vec(x)))
    return (x, y, up)


def _compose(corr: _Axes, current: _Axes) -> _Axes:
    """robot_new[i] = c_i · robot_cur[a_i] and robot_cur[a] = s_a · raw[b_a]: robot_new in raw terms."""
    out = [(c * current[a][0], current[a][1]) for c, a in corr]
    return (out[0], out[1], out[2])


# ------------------------------------------------------------------------------------------------ analysis


@dataclass(frozen=True)
class _Units:
    scale: ImuScale
    counts_per_rev: int
    wheel_radius_m: float
    half_track_m: float


def _gyro_z(f: RawSensorFrame, u: _Units, up: tuple[int, int]) -> float:
    s, a = up
    return s * u.scale.gyro_from_raw(f.gyro_raw[a])


def _yaw_rate_change(w: Window, u: _Units, th: BringupThresholds, up: tuple[int, int]) -> float:
    """Gyro yaw rate over the last ``rate_frames`` of the pulse minus over the baseline (rad/s)."""
    end = w.during[-th.rate_frames :]
    base = w.before or w.during[:1]
    return sum(_gyro_z(f, u, up) for f in end) / len(end) - sum(_gyro_z(f, u, up) for f in base) / len(base)


def _wheel_speeds(frames: tuple[RawSensorFrame, ...], u: _Units) -> tuple[float, ...]:
    """The wheels' ground speeds (m/s) over these frames (0 for fewer than two)."""
    if len(frames) < 2 or _dt_s(frames[0], frames[-1]) <= 0.0:
        return (0.0, 0.0, 0.0, 0.0)
    d, dt = _counts_delta(frames[0], frames[-1]), _dt_s(frames[0], frames[-1])
    m_per_count = 2.0 * math.pi * u.wheel_radius_m / u.counts_per_rev
    return tuple(c * m_per_count / dt for c in d)


def _encoder_yaw_rate_change(
    w: Window, u: _Units, th: BringupThresholds, enc: tuple[int, int, int, int]
) -> float:
    """The encoders' differential, (v_R - v_L) / 2l, at the end of the pulse minus before it (rad/s);
    ``enc``: sign corrections on top of the recorded counts."""

    def yaw(frames: tuple[RawSensorFrame, ...]) -> float:
        v = [s * e for s, e in zip(_wheel_speeds(frames, u), enc, strict=True)]
        return ((v[2] + v[3]) - (v[0] + v[1])) / 2.0 / (2.0 * u.half_track_m)

    return yaw(w.during[-th.rate_frames :]) - yaw(w.before)


def _gravity(
    rest: tuple[RawSensorFrame, ...], u: _Units, th: BringupThresholds
) -> tuple[Check, tuple[int, int] | None, str | None]:
    """The gravity row and the current axis (sign, index) that reads up (None: no axis reads about 1 g)."""
    n = len(rest)
    mean = [sum(u.scale.accel_from_raw(f.accel_raw[a]) for f in rest) / n / GRAVITY_MPS2 for a in range(3)]
    measured = "x {:+.2f} g, y {:+.2f} g, z {:+.2f} g".format(*mean)
    ok = abs(mean[2] - 1.0) <= th.gravity_tol_g
    row = Check("IMU at rest: gravity", "+1 g on z (up)", measured, ok)
    if ok:
        return row, (1, 2), None
    k = max(range(3), key=lambda a: abs(mean[a]))
    if abs(abs(mean[k]) - 1.0) <= th.gravity_tol_g:
        return row, (_sign(mean[k]), k), None
    return row, None, "no IMU axis reads 1 g at rest: is the robot level and still, is the IMU's scale right?"


def analyse(
    rec: Recording,
    current: WiringConfig,
    *,
    scale: ImuScale,
    counts_per_rev: int,
    wheel_radius_m: float,
    half_track_m: float,
    thresholds: BringupThresholds,
) -> Analysis:
    """The table's rows and the fix (see the module docstring). ``current``: the wiring the frames were
    recorded with; the fix is given in the same terms (the fleet file's new ``wiring``)."""
    u = _Units(scale, counts_per_rev, wheel_radius_m, half_track_m)
    th = thresholds
    rows: list[Check] = []
    unresolved: list[str] = []
    lim = th.min_counts

    # Lifted: the product of motor and encoder signs, and that the pulse moved this wheel only.
    product: list[int] = []
    for k, w in enumerate(rec.lifted):
        end = (w.after or w.during)[-1]
        start = w.before[-1] if w.before else w.during[0]
        d = _counts_delta(start, end)
        name = _SHORT[k]
        turned = abs(d[k]) >= lim
        product.append(_sign(d[k]) if turned else 0)
        rows.append(
            Check(
                f"{name} forward pulse, lifted: its encoder",
                f"counts up (>= {lim})",
                f"{d[k]:+d} counts",
                turned and d[k] > 0,
            )
        )
        others = [j for j in range(4) if j != k]
        moved = [j for j in others if abs(d[j]) >= lim]
        rows.append(
            Check(
                f"{name} forward pulse, lifted: other wheels",
                f"still (|counts| < {lim})",
                ", ".join(f"{_SHORT[j]} {d[j]:+d}" for j in others),
                not moved,
            )
        )
        if not turned:
            unresolved.append(
                f"wheel {name} ({WHEELS[k]}): its encoder did not count on its own pulse: motor not driven, "
                "encoder not connected, or the cables of two wheels swapped"
            )
        if moved:
            unresolved.append(
                f"wheel {name}'s pulse moved {', '.join(_SHORT[j] for j in moved)}: the motor or encoder "
                "cables of two wheels are swapped (fix the cabling; no fleet-file field for that)"
            )

    # Gravity: which of the current axes is up.
    row, up, problem = _gravity(rec.rest, u, th)
    rows.append(row)
    if problem:
        unresolved.append(problem)
    imu_map = current.imu_map
    if up is not None and up != (1, 2):
        imu_map = _compose(_up_correction(up), current.imu_map)
    up_now = up if up is not None else (1, 2)

    # Floor: the true direction of each motor, from the gyro's yaw (its axis as gravity says).
    motor: list[int | None] = [None, None, None, None]
    if rec.floor is None:
        for k in range(4):
            rows.append(
                Check(f"{_SHORT[k]} forward pulse, on the floor: yaw", "(floor steps skipped)", "-", None)
            )
    else:
        for k, w in enumerate(rec.floor):
            want = -1 if k < 2 else 1
            dw_now = _yaw_rate_change(w, u, th, (1, 2))
            dw_true = _yaw_rate_change(w, u, th, up_now)
            rows.append(
                Check(
                    f"{_SHORT[k]} forward pulse, on the floor: yaw",
                    "clockwise (yaw rate down)" if want < 0 else "counter-clockwise (yaw rate up)",
                    f"{dw_now:+.3f} rad/s",
                    _sign(dw_now) == want and abs(dw_now) >= th.min_yaw_radps,
                )
            )
            if abs(dw_true) >= th.min_yaw_radps:
                motor[k] = 1 if _sign(dw_true) == want else -1
            else:
                unresolved.append(
                    f"wheel {_SHORT[k]}: the robot did not turn on its floor pulse (raise --torque?)"
                )

    # The fix: motor signs from the floor, encoder signs from the lifted product.
    motor_sign = list(current.motor_sign)
    encoder_sign = list(current.encoder_sign)
    for k in range(4):
        p, m = product[k], motor[k]
        if p == 0:
            continue
        if m is None:
            if p < 0:
                unresolved.append(
                    f"wheel {_SHORT[k]}: its motor or its encoder is reversed; the floor steps tell which "
                    "(or watch the wheel during its lifted pulse: it should turn forward)"
                )
            continue
        motor_sign[k] *= m
        encoder_sign[k] *= p * m
    enc_fix = (
        encoder_sign[0] * current.encoder_sign[0],
        encoder_sign[1] * current.encoder_sign[1],
        encoder_sign[2] * current.encoder_sign[2],
        encoder_sign[3] * current.encoder_sign[3],
    )

    # The in-place turn: the gyro and the encoders' differential must both say counter-clockwise.
    if rec.turn is None:
        rows.append(Check("in-place turn: gyro yaw rate", "(floor steps skipped)", "-", None))
        rows.append(Check("in-place turn: encoders' differential", "(floor steps skipped)", "-", None))
    else:
        g = _yaw_rate_change(rec.turn, u, th, (1, 2))
        e = _encoder_yaw_rate_change(rec.turn, u, th, (1, 1, 1, 1))
        rows.append(
            Check(
                "in-place turn (left back, right forward): gyro yaw rate",
                f"up, counter-clockwise (>= +{th.min_yaw_radps:g} rad/s)",
                f"{g:+.3f} rad/s",
                g >= th.min_yaw_radps,
            )
        )
        rows.append(
            Check(
                "in-place turn: encoders' differential",
                "up too, like the gyro",
                f"{e:+.3f} rad/s",
                e >= th.min_yaw_radps,
            )
        )
        if up is not None and motor.count(None) == 0:
            e_fixed = _encoder_yaw_rate_change(rec.turn, u, th, enc_fix)
            g_fixed = _yaw_rate_change(rec.turn, u, th, up_now)
            if _sign(e_fixed) != _sign(g_fixed) and min(abs(e_fixed), abs(g_fixed)) >= th.min_yaw_radps:
                unresolved.append(
                    "the gyro's yaw and the encoders' differential still disagree after the fix: the IMU "
                    "may be mirrored (its x and y swapped), check how it is mounted"
                )

    wiring = WiringConfig(
        motor_sign=(motor_sign[0], motor_sign[1], motor_sign[2], motor_sign[3]),
        encoder_sign=(encoder_sign[0], encoder_sign[1], encoder_sign[2], encoder_sign[3]),
        imu_axes=current.imu_axes if imu_map == current.imu_map else format_imu_axes(imu_map),
    )
    return Analysis(tuple(rows), wiring, tuple(unresolved))


# ------------------------------------------------------------------------------------------------ output


def snippet(robot_id: int, wiring: WiringConfig) -> str:
    """The fleet-file lines that give robot ``robot_id`` this wiring (merge into its ``robots`` entry)."""

    def signs(v: tuple[int, int, int, int]) -> str:
        return "[" + ", ".join(str(s) for s in v) + "]"

    return (
        "robots:\n"
        f"  - id: {robot_id}\n"
        f"    wiring: {{motor_sign: {signs(wiring.motor_sign)}, encoder_sign: {signs(wiring.encoder_sign)}, "
        f'imu_axes: "{wiring.imu_axes}"}}\n'
    )


def table(checks: tuple[Check, ...]) -> str:
    """The rows as an aligned text table: check | expected | measured | PASS/FAIL/SKIP."""
    head = ("check", "expected", "measured", "result")
    body = [
        (c.check, c.expected, c.measured, "SKIP" if c.ok is None else "PASS" if c.ok else "FAIL")
        for c in checks
    ]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(4)]
    lines = [" | ".join(v.ljust(widths[i]) for i, v in enumerate(r)).rstrip() for r in [head, *body]]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)
