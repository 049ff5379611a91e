"""The fleet file's validation: plain data (parsed YAML or JSON: dicts, lists, scalars) to a
:class:`onboard.core.config.schema.FleetConfig`, or one :class:`FleetConfigError` (docs/design.md §5.3).

Sections are parsed generically from the schema's dataclass fields (so a field added to a dataclass with a
default is accepted in the file at once, type-checked by its annotation); the per-field ranges are the
:data:`_CHECKS` table, the cross-field rules the ``_check_*`` functions. An error names the field path and
what was expected, e.g. ``robots[2].initial_pose: expected 3 numbers, got 2``, and nothing else: the data is
untrusted (integers beyond ±(2^63 - 1) are refused wherever they appear). Pure: the file and its YAML are
:mod:`onboard.fleetfile`'s.

The motor board's ranges (``controller.torque_limit_nm``, ``serial.watchdog_ms``, ``rates.telemetry_hz``) are
the wire's, from :mod:`firmware_protocol.messages`, after the rounding the daemon applies to build its Config.
"""

from __future__ import annotations

import math
import re
import types
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields, is_dataclass
from typing import Any, Literal, NoReturn, TypeVar, Union, get_args, get_origin, get_type_hints

from firmware_protocol.messages import (
    TELEMETRY_HZ_MAX,
    TELEMETRY_HZ_MIN,
    TORQUE_LIMIT_MNM_MAX,
    WATCHDOG_MS_MAX,
    WATCHDOG_MS_MIN,
)
from onboard.core.config.schema import (
    ControllerConfig,
    FailsafeConfig,
    FleetConfig,
    FunnelConfig,
    LeaderConfig,
    NetworkConfig,
    Outage,
    PlantConfig,
    ProfileSegment,
    RatesConfig,
    RecordingConfig,
    RobotConfig,
    SensorsConfig,
    SerialConfig,
    ShapeConfig,
    WiringConfig,
    ZenohConfig,
    parse_imu_axes,
)
from onboard.core.model import Pose, VehicleParams

_T = TypeVar("_T")


class FleetConfigError(ValueError):
    """A fleet file that does not describe a valid fleet. The message names the field path and what was
    expected, in one line.

    field_path: the offending field's path (``robots[2].initial_pose``; "" when the error is not one
    field's); problem: the message without its source (``<field path>: <what was expected>``), for a reader
    that knows more of where the field is (onboard.fleetfile adds the YAML line)."""

    def __init__(
        self,
        message: str,
        field_path: str = "",
        problem: str = "",
        problems: tuple[tuple[str, str], ...] = (),
    ) -> None:
        super().__init__(message)
        self.field_path = field_path
        self.problem = problem or message
        self.problems = problems or ((field_path, self.problem),)
        """Every problem found, ``(field path, "<field path>: <what was expected>")``: the first is the one
        above; a file with several bad fields reports them all at once."""


_MAX_INT = 2**63 - 1
"""Integers beyond ±(2^63 - 1) are refused wherever they appear (no field means one; they overflow floats)."""
SERIAL_BAUD_MIN, SERIAL_BAUD_MAX = 50, 4_000_000
"""Line rates a serial port takes (Linux termios: B50 ... B4000000)."""


@dataclass(frozen=True)
class _Check:
    """A per-field range rule: ``ok(value)`` must hold; ``expect`` completes "expected ..."."""

    ok: Callable[[Any], bool]
    expect: str


_POSITIVE = _Check(lambda x: x > 0, "a value > 0")
_NON_NEGATIVE = _Check(lambda x: x >= 0, "a value >= 0")
_UNIT_OPEN = _Check(lambda x: 0 < x < 1, "a value with 0 < value < 1")
_UNIT_HALF_OPEN = _Check(lambda x: 0 <= x < 1, "a value with 0 <= value < 1")
_ODD = _Check(lambda x: x > 0 and x % 2 == 1, "a positive odd integer")
_SIGNS = _Check(lambda x: all(v in (-1, 1) for v in x), "4 signs, each 1 or -1")
_NON_EMPTY = _Check(lambda x: len(x) > 0, "a non-empty string")


def _one_of(*choices: int) -> _Check:
    return _Check(lambda x: x in choices, "one of " + ", ".join(str(c) for c in choices))


_VEHICLE_CHECKS = {
    "mass_kg": _POSITIVE,
    "inertia_kgm2": _POSITIVE,
    "half_track_m": _POSITIVE,
    "head_offset_m": _POSITIVE,  # h > 0: J (eq. 7) is singular at h = 0
    "wheel_radius_m": _POSITIVE,
}

# Per-dataclass range rules, applied wherever the dataclass appears (VehicleParams: vehicle, plant.vehicle).
_CHECKS: dict[type, dict[str, _Check]] = {
    VehicleParams: _VEHICLE_CHECKS,
    RobotConfig: {},
    WiringConfig: {
        "motor_sign": _SIGNS,
        "encoder_sign": _SIGNS,
        "imu_axes": _Check(
            lambda x: parse_imu_axes(x) is not None,
            'a signed permutation of x, y, z such as "+x+y+z" or "-y+x+z"',
        ),
    },
    ControllerConfig: {
        "m_s": _ODD,
        "n_s": _ODD,
        "p_s": _ODD,
        "q_s": _ODD,
        "alpha": _POSITIVE,
        "beta": _POSITIVE,
        "k_xi": _POSITIVE,
        "k_s": _UNIT_OPEN,
        "kappa1": _NON_NEGATIVE,
        "kappa2": _NON_NEGATIVE,
        "sigma": _POSITIVE,
        "k_sat": _POSITIVE,
        "delta_hat0": _NON_NEGATIVE,
        "xi0_target": _UNIT_OPEN,
        "torque_limit_nm": _POSITIVE,
        "ft_alpha": _POSITIVE,
        "ft_beta": _POSITIVE,
        "ft_alpha_f": _POSITIVE,
        "ft_beta_f": _POSITIVE,
        "ft_m_f": _ODD,
        "ft_n_f": _ODD,
        "ft_p_f": _ODD,
        "ft_q_f": _ODD,
        "leakage_per_s": _NON_NEGATIVE,
        "delta_hat_max": _POSITIVE,
        "dead_zone_xi": _UNIT_HALF_OPEN,
        "extrapolation_horizon_s": _POSITIVE,
    },
    FunnelConfig: {
        "rho0_m": _POSITIVE,
        "rho_inf_m": _POSITIVE,
        "k_rho_per_s": _POSITIVE,
        "k_eta": _POSITIVE,
    },
    ProfileSegment: {"t_start_s": _NON_NEGATIVE},
    LeaderConfig: {
        "k_v_per_s": _POSITIVE,
        "k_omega_per_s": _POSITIVE,
        "shaping_budget": _Check(lambda x: 0 < x <= 1, "a value with 0 < value <= 1"),
    },
    RatesConfig: {
        "control_hz": _POSITIVE,
        "telemetry_hz": _POSITIVE,
        "physics_hz": _POSITIVE,
        "phase_step_s": _NON_NEGATIVE,
        "neighbour_wait_s": _NON_NEGATIVE,
        "tick_spin_s": _NON_NEGATIVE,
        "prepare_lead_s": _NON_NEGATIVE,
    },
    SerialConfig: {
        "device": _NON_EMPTY,
        "baud": _Check(
            lambda x: SERIAL_BAUD_MIN <= x <= SERIAL_BAUD_MAX,
            f"an integer in [{SERIAL_BAUD_MIN}, {SERIAL_BAUD_MAX}] (bit/s)",
        ),
        "watchdog_ms": _POSITIVE,
    },
    ZenohConfig: {"lease_ms": _POSITIVE},
    FailsafeConfig: {
        "neighbour_timeout_s": _POSITIVE,
        "link_timeout_s": _POSITIVE,
        "funnel_margin": _NON_NEGATIVE,
        "start_delay_s": _NON_NEGATIVE,
        "max_start_ahead_s": _POSITIVE,
        "start_grace_s": _POSITIVE,
        "arm_lead_s": _POSITIVE,
    },
    RecordingConfig: {"directory": _NON_EMPTY, "max_bytes": _NON_NEGATIVE},
    SensorsConfig: {
        "encoder_counts_per_rev": _POSITIVE,
        "wheel_slip": _NON_NEGATIVE,
        "gyro_full_scale_dps": _one_of(250, 500, 1000, 2000),
        "accel_full_scale_g": _one_of(2, 4, 8, 16),
        "gyro_noise_dps_per_sqrt_hz": _NON_NEGATIVE,
        "accel_noise_ug_per_sqrt_hz": _NON_NEGATIVE,
        "gyro_bias_walk_dps_per_sqrt_s": _NON_NEGATIVE,
        "dlpf": _one_of(0, 1, 2, 3, 4, 5, 6),
        "sample_hz": _POSITIVE,
        "seed": _NON_NEGATIVE,
        "calibration_s": _POSITIVE,
    },
    PlantConfig: {
        "rolling_resistance": _NON_NEGATIVE,
        "drag_n_per_mps": _NON_NEGATIVE,
        "yaw_drag_nm_per_radps": _NON_NEGATIVE,
        "disturbance_nm": _NON_NEGATIVE,
        "disturbance_hz": _NON_NEGATIVE,
        "seed": _NON_NEGATIVE,
    },
    NetworkConfig: {
        "delay_s": _NON_NEGATIVE,
        "jitter_s": _NON_NEGATIVE,
        "loss": _UNIT_HALF_OPEN,
        "seed": _NON_NEGATIVE,
    },
    Outage: {"at_s": _NON_NEGATIVE, "duration_s": _POSITIVE},
    FleetConfig: {"duration_s": _POSITIVE},
}

# A fleet name is one Zenoh key chunk; the prefix is one or more chunks (no wildcards, no $, ?, #).
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_PREFIX_RE = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")
_ENDPOINT_RE = re.compile(r"[a-z0-9]+/\S+")
_MAX_ROBOT_ID = 65535
_MIN_SLOT_DISTANCE_M = 1e-6


class _FieldError(Exception):
    """Internal: a validation failure at a field path; parse_fleet turns it into a FleetConfigError.
    ``more``: further failures found beside it (the fields of one mapping are all checked)."""

    def __init__(self, path: str, what: str, more: tuple[_FieldError, ...] = ()) -> None:
        super().__init__(f"{path}: {what}" if path else what)
        self.path = path
        self.what = what
        self.more = more

    def all(self) -> list[_FieldError]:
        """This failure and every one beside it, each once, in the order found."""
        return [_FieldError(self.path, self.what), *(leaf for e in self.more for leaf in e.all())]


def _raise_all(errors: list[_FieldError]) -> None:
    """Raise the first of ``errors`` carrying the others (nothing if there are none)."""
    if errors:
        first, *rest = [leaf for e in errors for leaf in e.all()]
        raise _FieldError(first.path, first.what, tuple(rest))


def _fail(path: str, what: str) -> NoReturn:
    raise _FieldError(path, what)


def _describe(value: object) -> str:
    """A short, one-line, escaped description of a parsed value for an error message."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and abs(value) > _MAX_INT:
        return f"an integer of about {int(abs(value).bit_length() * math.log10(2)) + 1} digits"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return repr(value) if len(value) <= 40 else repr(value[:37] + "...")
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, tuple) and len(value) <= 8 and all(type(v) in (int, float) for v in value):
        return "[" + ", ".join(repr(v) for v in value) + "]"  # a parsed list of numbers (wiring signs)
    return type(value).__name__


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


_PLAIN_KEY_RE = re.compile(r"[A-Za-z0-9_-]{1,40}")


def _key_text(key: object) -> str:
    """A mapping key as a path element: plain keys as they are, anything else escaped and shortened (a key
    is untrusted text: no control characters reach a terminal)."""
    if isinstance(key, str) and _PLAIN_KEY_RE.fullmatch(key):
        return key
    if isinstance(key, int) and not isinstance(key, bool) and abs(key) <= _MAX_INT:
        return str(key)
    return _describe(key)


def _parse_float(value: object, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(path, f"expected a number, got {_describe(value)}")
    try:
        x = float(value)
    except OverflowError:  # an int beyond the float range
        x = math.inf
    if not math.isfinite(x):
        _fail(path, f"expected a finite number, got {_describe(value)}")
    return x


def _parse_int(value: object, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(path, f"expected an integer, got {_describe(value)}")
    if abs(value) > _MAX_INT:
        _fail(path, f"expected an integer within ±(2^63 - 1), got {_describe(value)}")
    return value


def _parse_key(key: object, hint: object, path: str) -> Any:
    """Mapping keys: YAML gives ints for ``0:``; accept decimal strings too (JSON-born data)."""
    if hint is int and isinstance(key, str) and re.fullmatch(r"-?[0-9]{1,18}", key.strip()):
        return int(key)
    return _parse_value(hint, key, path)


def _parse_value(hint: Any, value: object, path: str) -> Any:
    origin = get_origin(hint)
    args = get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = (a for a in args if a is not type(None))
        return _parse_value(inner, value, path)
    if origin is Literal:
        if value not in args or isinstance(value, bool):
            _fail(path, f"expected one of {', '.join(repr(a) for a in args)}, got {_describe(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            _fail(path, f"expected a list, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(args[0], v, _join(path, k)) for k, v in enumerate(value))
        if len(value) != len(args):
            noun = "numbers" if all(a is float for a in args) else "items"
            _fail(path, f"expected {len(args)} {noun}, got {len(value)}")
        return tuple(
            _parse_value(a, v, _join(path, k)) for k, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        if not isinstance(value, dict):
            _fail(path, f"expected a mapping, got {_describe(value)}")
        out: dict[Any, Any] = {}
        for k, v in value.items():
            key = _parse_key(k, args[0], _join(path, _key_text(k)))
            if key in out:
                _fail(_join(path, _key_text(key)), "duplicate key")
            out[key] = _parse_value(args[1], v, _join(path, _key_text(key)))
        return out
    if hint is Pose:
        x_m, y_m, yaw_rad = _parse_value(tuple[float, float, float], value, path)
        return Pose(x_m, y_m, yaw_rad)
    if is_dataclass(hint) and isinstance(hint, type):
        return _parse_dataclass(hint, value, path)
    if hint is float:
        return _parse_float(value, path)
    if hint is bool:
        if not isinstance(value, bool):
            _fail(path, f"expected true or false, got {_describe(value)}")
        return value
    if hint is int:
        return _parse_int(value, path)
    if hint is str:
        if not isinstance(value, str):
            _fail(path, f"expected a string, got {_describe(value)}")
        return value
    raise TypeError(f"{path}: the loader has no rule for the type {hint!r}")  # a schema bug, not a user error


def _parse_dataclass(cls: type[_T], value: object, path: str) -> _T:
    if not isinstance(value, dict):
        _fail(path, f"expected a mapping, got {_describe(value)}")
    hints = get_type_hints(cls)
    names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
    for key in value:
        if key not in names:
            _fail(_join(path, _key_text(key)), f"unknown key (expected one of {', '.join(names)})")
    kwargs: dict[str, Any] = {}
    errors: list[_FieldError] = []
    for f in fields(cls):  # type: ignore[arg-type]
        try:
            if f.name in value:
                kwargs[f.name] = _parse_value(hints[f.name], value[f.name], _join(path, f.name))
            elif f.default is MISSING and f.default_factory is MISSING:
                _fail(_join(path, f.name), "required")
        except _FieldError as e:  # every field of the mapping is checked: all its problems at once
            errors.append(e)
    checks = _CHECKS.get(cls, {})
    for name, check in checks.items():
        if name in kwargs and kwargs[name] is not None and not check.ok(kwargs[name]):
            errors.append(
                _FieldError(_join(path, name), f"expected {check.expect}, got {_describe(kwargs[name])}")
            )
    _raise_all(errors)
    return cls(**kwargs)


def _check_controller(c: ControllerConfig) -> None:
    m, n, p, q = c.m_s, c.n_s, c.p_s, c.q_s
    if not p < q < 2 * p:
        _fail("controller.q_s", f"expected p_s < q_s < 2·p_s (eq. 15), got p_s={p}, q_s={q}")
    if not m > n:
        _fail("controller.m_s", f"expected m_s > n_s (eq. 15), got m_s={m}, n_s={n}")
    if not m * q - p * n > n * q:  # m/n - p/q > 1, in integers
        _fail(
            "controller.m_s",
            f"expected m_s/n_s - p_s/q_s > 1 (eq. 15), got {m}/{n} - {p}/{q} = {m / n - p / q:.4g}",
        )
    if not c.ft_m_f > c.ft_n_f:
        _fail(
            "controller.ft_m_f", f"expected ft_m_f > ft_n_f (m_f/n_f > 1, eq. 47), got {c.ft_m_f}/{c.ft_n_f}"
        )
    if not c.ft_p_f < c.ft_q_f:
        _fail(
            "controller.ft_p_f", f"expected ft_p_f < ft_q_f (p_f/q_f < 1, eq. 47), got {c.ft_p_f}/{c.ft_q_f}"
        )


def _check_funnel(f: FunnelConfig) -> None:
    if not f.rho_inf_m < f.rho0_m:
        _fail(
            "funnel.rho_inf_m",
            f"expected 0 < rho_inf_m < rho0_m (eq. 10), got {f.rho_inf_m} with rho0_m={f.rho0_m}",
        )


def _check_leader(lead: LeaderConfig) -> None:
    segs = lead.segments
    if lead.profile == "piecewise":
        if not segs:
            _fail("leader.segments", "expected at least one segment for profile 'piecewise'")
        if segs[0].t_start_s != 0.0:
            _fail(
                "leader.segments[0].t_start_s",
                f"expected 0 (the first segment starts at t = 0), got {segs[0].t_start_s}",
            )
        for k in range(1, len(segs)):
            prev, here = segs[k - 1].t_start_s, segs[k].t_start_s
            if not here > prev:
                _fail(
                    f"leader.segments[{k}].t_start_s", f"expected > {prev} (the previous start), got {here}"
                )
    elif segs:
        _fail("leader.segments", f"only used with profile 'piecewise' (profile is {lead.profile!r})")


def _check_zenoh(z: ZenohConfig) -> None:
    for key in ("connect", "listen", "router_listen"):
        for k, endpoint in enumerate(getattr(z, key)):
            if not _ENDPOINT_RE.fullmatch(endpoint):
                _fail(
                    f"zenoh.{key}[{k}]", f"expected an endpoint like 'tcp/127.0.0.1:7447', got {endpoint!r}"
                )
    if z.mode == "client" and not z.connect:
        _fail("zenoh.connect", "expected at least one router endpoint in client mode")
    if not _PREFIX_RE.fullmatch(z.key_prefix):
        _fail(
            "zenoh.key_prefix",
            f"expected key chunks of letters, digits, '_', '-', '.' joined by '/', got {z.key_prefix!r}",
        )
    if (z.tls_certificate is None) != (z.tls_private_key is None):
        _fail("zenoh.tls_private_key", "expected tls_certificate and tls_private_key together (or neither)")


def _check_motor_board(cfg: FleetConfig) -> None:
    """The values the daemon sends the motor board in its Config (onboard/daemon.py: torque limit
    ``round(nm * 1000)`` mN·m, ``round(telemetry_hz)``) must be in the ranges the board accepts
    (firmware_protocol.messages, SPEC.md): a Config the board would refuse does not pass the fleet check."""
    nm = cfg.controller.torque_limit_nm
    mnm = round(nm * 1000) if abs(nm) <= TORQUE_LIMIT_MNM_MAX else None  # (x 1000 may overflow)
    if mnm is None or not 1 <= mnm <= TORQUE_LIMIT_MNM_MAX:
        _fail(
            "controller.torque_limit_nm",
            f"expected 0.001..{TORQUE_LIMIT_MNM_MAX / 1000:g} N·m (the motor board's Config takes "
            f"round(value·1000) in 1..{TORQUE_LIMIT_MNM_MAX} mN·m), got {_describe(nm)}",
        )
    wd = cfg.serial.watchdog_ms
    if not WATCHDOG_MS_MIN <= wd <= WATCHDOG_MS_MAX:
        _fail(
            "serial.watchdog_ms",
            f"expected {WATCHDOG_MS_MIN}..{WATCHDOG_MS_MAX} ms (the motor board's Config range), got {wd}",
        )
    hz = cfg.rates.telemetry_hz
    if not TELEMETRY_HZ_MIN <= round(hz) <= TELEMETRY_HZ_MAX:
        _fail(
            "rates.telemetry_hz",
            f"expected {TELEMETRY_HZ_MIN}..{TELEMETRY_HZ_MAX} Hz (the motor board's Config takes "
            f"round(value) in {TELEMETRY_HZ_MIN}..{TELEMETRY_HZ_MAX}), got {_describe(hz)}",
        )


def _check_rates(cfg: FleetConfig) -> None:
    r = cfg.rates
    if r.physics_hz < r.control_hz:
        _fail("rates.physics_hz", f"expected >= control_hz ({r.control_hz}), got {r.physics_hz}")
    if r.physics_hz < r.telemetry_hz:
        _fail("rates.physics_hz", f"expected >= telemetry_hz ({r.telemetry_hz}), got {r.physics_hz}")
    period_ms = 1000.0 / r.control_hz
    if r.neighbour_wait_s is not None and r.neighbour_wait_s * 1000.0 >= period_ms:
        _fail(
            "rates.neighbour_wait_s",
            f"expected less than one control period ({period_ms:g} ms), got {r.neighbour_wait_s}",
        )
    for name in ("tick_spin_s", "prepare_lead_s"):
        value = getattr(r, name)
        if value is not None and value >= min(0.01, 0.5 / r.control_hz):
            _fail(
                f"rates.{name}",
                f"expected less than half a control period and 10 ms ({min(10.0, period_ms / 2):g} ms), "
                f"got {value}",
            )
    if cfg.serial.watchdog_ms <= period_ms:
        _fail(
            "serial.watchdog_ms",
            f"expected more than one control period ({period_ms:g} ms), got {cfg.serial.watchdog_ms}",
        )


def _check_robots(robots: tuple[RobotConfig, ...]) -> int:
    """Ids unique and in range, exactly one leader. Returns the leader's id."""
    if not robots:
        _fail("robots", "expected at least one robot (the leader)")
    seen: dict[int, int] = {}
    for k, r in enumerate(robots):
        if not 0 <= r.id <= _MAX_ROBOT_ID:
            _fail(f"robots[{k}].id", f"expected an integer in [0, {_MAX_ROBOT_ID}], got {r.id}")
        if r.id in seen:
            _fail(f"robots[{k}].id", f"duplicate id {r.id} (also robots[{seen[r.id]}])")
        seen[r.id] = k
    leaders = [k for k, r in enumerate(robots) if r.role == "leader"]
    if len(leaders) != 1:
        where = ", ".join(f"robots[{k}]" for k in leaders) or "none"
        _fail("robots", f"expected exactly one robot with role 'leader', got {len(leaders)} ({where})")
    return robots[leaders[0]].id


def _check_shape(shape: ShapeConfig, ids: list[int], leader: int) -> None:
    """Every robot has a slot, slots distinct; edges known, no self-loops or duplicates, a DAG rooted at the
    leader."""
    known = set(ids)
    for rid in shape.slots:
        if rid not in known:
            _fail(f"shape.slots.{rid}", f"no robot with id {rid} (ids: {ids})")
    for rid in ids:
        if rid not in shape.slots:
            _fail("shape.slots", f"robot {rid} has no slot")
    # Slots closer than _MIN_SLOT_DISTANCE_M are in the same or adjacent grid cells of that size: linear time.
    cells: dict[tuple[int, int], list[int]] = {}
    for ib in sorted(shape.slots):
        xb, yb = shape.slots[ib]
        cx, cy = _cell(xb), _cell(yb)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for ia in cells.get((cx + dx, cy + dy), ()):
                    xa, ya = shape.slots[ia]
                    if math.hypot(xa - xb, ya - yb) < _MIN_SLOT_DISTANCE_M:
                        _fail(
                            f"shape.slots.{ib}",
                            f"coincides with the slot of robot {ia} (slots must be distinct)",
                        )
        cells.setdefault((cx, cy), []).append(ib)
    seen: set[tuple[int, int]] = set()
    for k, (j, i) in enumerate(shape.edges):
        for end in (j, i):
            if end not in known:
                _fail(f"shape.edges[{k}]", f"no robot with id {end} (ids: {ids})")
        if j == i:
            _fail(f"shape.edges[{k}]", f"self-loop ({j}, {i})")
        if (j, i) in seen:
            _fail(f"shape.edges[{k}]", f"duplicate edge ({j}, {i})")
        seen.add((j, i))
        if i == leader:
            _fail(f"shape.edges[{k}]", f"edge ({j}, {i}) into the leader (the leader reads nobody)")
    in_nb: dict[int, list[int]] = {rid: [] for rid in ids}
    out_nb: dict[int, list[int]] = {rid: [] for rid in ids}
    for j, i in shape.edges:
        in_nb[i].append(j)
        out_nb[j].append(i)
    for rid in ids:
        if rid != leader and not in_nb[rid]:
            _fail(
                "shape.edges", f"follower {rid} has no in-neighbour (every follower needs an edge (j, {rid}))"
            )
    cycle = _find_cycle(ids, out_nb)
    if cycle:
        _fail("shape.edges", f"cycle {' -> '.join(str(c) for c in cycle)} (the graph must be acyclic)")
    # Now every follower is reachable from the leader: walking in-edges backwards from any robot cannot
    # revisit a robot (acyclic) and can only stop at one without in-neighbours, which is the leader.


def _cell(x: float) -> int:
    """The grid cell of a slot coordinate (finite; beyond ±1e300 m all in one cell, compared exactly)."""
    return math.floor(max(-1e300, min(1e300, x / _MIN_SLOT_DISTANCE_M)))


def _find_cycle(ids: list[int], out_nb: dict[int, list[int]]) -> list[int]:
    """A directed cycle as a closed walk [a, b, ..., a], or [] if the graph is acyclic."""
    state = dict.fromkeys(ids, 0)  # 0 new, 1 on the stack, 2 done
    for root in ids:
        if state[root]:
            continue
        path = [root]
        iters = [iter(out_nb[root])]
        state[root] = 1
        while iters:
            nxt = next(iters[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                iters.pop()
            elif state[nxt] == 1:
                return [*path[path.index(nxt) :], nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                path.append(nxt)
                iters.append(iter(out_nb[nxt]))
    return []


def parse_fleet(data: object, source: str = "<fleet>") -> FleetConfig:
    """Validate parsed YAML (plain dicts, lists, scalars) into a :class:`FleetConfig`. Pure.

    Raises :class:`FleetConfigError` with one message ``<source>: <field path>: <what was expected>``.
    """
    try:
        return _validate(data)
    except _FieldError as e:
        found = e.all()
        problems = tuple((x.path, str(x)) for x in found)
        more = (
            f" (and {len(found) - 1} more: {'; '.join(str(x) for x in found[1:])})" if len(found) > 1 else ""
        )
        raise FleetConfigError(f"{source}: {e}{more}", e.path, str(e), problems) from None


def _validate(data: object) -> FleetConfig:
    if not isinstance(data, dict):
        _fail(
            "",
            f"expected a mapping of sections (name, robots, shape, ...), got {_describe(data)}",
        )
    cfg = _parse_dataclass(FleetConfig, data, "")
    if not _NAME_RE.fullmatch(cfg.name):
        _fail("name", f"expected letters, digits, '_', '-', '.' (one Zenoh key chunk), got {cfg.name!r}")
    leader = _check_robots(cfg.robots)
    ids = [r.id for r in cfg.robots]
    errors: list[_FieldError] = []
    checks: tuple[Callable[[], object], ...] = (
        lambda: _check_shape(cfg.shape, ids, leader),
        lambda: _check_controller(cfg.controller),
        lambda: _check_funnel(cfg.funnel),
        lambda: _check_leader(cfg.leader),
        lambda: _check_zenoh(cfg.zenoh),
        lambda: _check_motor_board(cfg),
        lambda: _check_rates(cfg),
        lambda: _check_failsafe(cfg.failsafe),
        lambda: _check_outages(cfg.network.outages, ids),
    )
    for check in checks:  # independent sections: every one's problem at once
        try:
            check()
        except _FieldError as e:
            errors.append(e)
    _raise_all(errors)
    return cfg


def _check_failsafe(fs: FailsafeConfig) -> None:
    if fs.start_delay_s > fs.max_start_ahead_s:
        _fail(
            "failsafe.max_start_ahead_s",
            f"expected at least start_delay_s = {fs.start_delay_s:g} s (a default start would be refused), "
            f"got {fs.max_start_ahead_s:g}",
        )


def _check_outages(outages: tuple[Outage, ...], ids: list[int]) -> None:
    """Every outage names a robot of the fleet, and no two outages of one robot overlap (an overlap is one
    longer outage written as two, most likely a mistake: write it as one)."""
    known = set(ids)
    for k, o in enumerate(outages):
        if o.robot_id not in known:
            _fail(f"network.outages[{k}].robot_id", f"no robot with id {o.robot_id} (ids: {ids})")
    last: dict[int, int] = {}
    for k in sorted(range(len(outages)), key=lambda k: (outages[k].robot_id, outages[k].at_s)):
        o = outages[k]
        prev = last.get(o.robot_id)
        if prev is not None:
            p = outages[prev]
            if o.at_s < p.at_s + p.duration_s:
                _fail(
                    f"network.outages[{k}].at_s",
                    f"expected >= {p.at_s + p.duration_s:g} (the end of network.outages[{prev}] of the same "
                    f"robot {o.robot_id}: outages of one robot must not overlap), got {o.at_s:g}",
                )
        last[o.robot_id] = k
