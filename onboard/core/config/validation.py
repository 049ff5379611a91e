"""The fleet file: one YAML document describing the whole fleet (DESIGN.md §5).

Every robot gets the same file and picks its part by ``--id``. This module holds the schema as frozen
dataclasses and the loader/validator. Invalid input raises :class:`FleetConfigError` with the field path and
what was expected, e.g. ``robots[2].initial_pose: expected 3 numbers, got 2``, and nothing else: the file is
untrusted input (at most :data:`MAX_FLEET_FILE_BYTES`, a regular file, YAML nested at most
:data:`MAX_YAML_DEPTH` deep and of at most :data:`MAX_YAML_NODES` nodes with aliases expanded).

The motor board's ranges (``controller.torque_limit_nm``, ``serial.watchdog_ms``, ``rates.telemetry_hz``) are
the wire's, from :mod:`firmware_protocol.messages`, after the rounding the daemon applies to build its Config.

YAML layout (every section but ``robots`` and ``shape`` is optional and has the defaults below)::

    name: paper-experiment            # fleet name, used in Zenoh keys formation/<name>/...
    duration_s: 70
    robots:
      - {id: 0, role: leader,   initial_pose: [0.52, -0.3, 0.0], initial_v_mps: 0.1, initial_omega_radps: 0}
      - {id: 1, role: follower, initial_pose: [0.14, 0.45, 0.0], initial_v_mps: 0.1}
    shape:
      slots: {0: [0, 0], 1: [-0.779, 0.45], ...}   # head-point slots in the leader's frame (x fwd, y left)
      edges: [[0, 1], [0, 2], [1, 3], [2, 3]]     # directed (j, i): i reads j
    vehicle: {mass_kg: 11.8, inertia_kgm2: 0.153, half_track_m: 0.1, head_offset_m: 0.15,
              wheel_radius_m: 0.075}
    controller: {...}   # ControllerConfig
    funnel: {...}       # FunnelConfig
    leader: {...}       # LeaderConfig
    rates: {control_hz: 100, telemetry_hz: 200, physics_hz: 1000}
    serial: {device: /dev/stm32, baud: 1000000, watchdog_ms: 100}
    zenoh: {...}
    failsafe: {...}
    recording: {...}
    sensors: {...}
    plant: {...}
    network: {...}

Initial poses are centroid poses q_c = [x_c, y_c, θ] (eq. 1); the head point follows from h.
"""

from __future__ import annotations

import importlib.resources
import math
import os
import re
import stat
import types
from collections.abc import Callable, Hashable
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, Literal, NoReturn, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from firmware_protocol.messages import (
    TELEMETRY_HZ_MAX,
    TELEMETRY_HZ_MIN,
    TORQUE_LIMIT_MNM_MAX,
    WATCHDOG_MS_MAX,
    WATCHDOG_MS_MIN,
)
from onboard.core.model import Pose, VehicleParams

Role = Literal["leader", "follower"]
_T = TypeVar("_T")


class FleetConfigError(ValueError):
    """A fleet file that does not describe a valid fleet. The message names the field path and what was
    expected."""


@dataclass(frozen=True)
class RobotConfig:
    id: int
    role: Role
    initial_pose: Pose
    initial_v_mps: float = 0.0
    initial_omega_radps: float = 0.0


@dataclass(frozen=True)
class ShapeConfig:
    """Slots are head-point positions in the leader's frame; edges are directed (j, i): i uses j's state."""

    slots: dict[int, tuple[float, float]]
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the FT-PPC law (eq. 15-20) and of the comparison law (eq. 47).

    kind: ``ftppc`` (the paper's) or ``ft`` (comparison, eq. 47).
    mode: ``robust`` (default; DESIGN.md §4.8, §4.10) or ``paper`` (the law as printed plus DESIGN.md §4).
    frame: ``formation`` (DESIGN.md §4.1, default) or ``literal`` (eq. 5 read with the neighbour's own θ_j).
    m_s, n_s, p_s, q_s: odd integers of the manifold (15). alpha, beta: α, β of ψ (15).
    k_xi: k_ξ; k_s: k_s (17).
    kappa1, kappa2: κ₁, κ₂ of (20); sigma: σ of (18); k_sat: k_sat of Lemma 3 (DESIGN.md §4.5).
    delta_hat0: δ̂(0). xi0_target: where Remark 5 puts ξ(0) when k_s must be enlarged (DESIGN.md §4.6).
    strict_initial: refuse instead of enlarging k_s. torque_limit_nm: per-wheel torque limit.
    ft_alpha, ft_beta: α, β of the comparison law's ψ (47). ft_alpha_f, ft_beta_f, ft_m_f/ft_n_f,
    ft_p_f/ft_q_f: α_f, β_f and the odd-integer exponents m_f/n_f > 1 > p_f/q_f of its fixed-time reaching law
    Ṡ = -α_f S^(m_f/n_f) - β_f S^(p_f/q_f) (not given by the paper; onboard.core.ft).
    Mode ``robust`` only (onboard.core.robust, docs/robustness.md): leakage_per_s: λ of the adaptive law;
    delta_hat_max: projection bound of δ̂; dead_zone_xi: dead-zone of the adaptation on |ξ|;
    extrapolation_horizon_s: neighbour states are extrapolated by their age up to this, older ones are stale.
    """

    kind: Literal["ftppc", "ft"] = "ftppc"
    mode: Literal["robust", "paper"] = "robust"
    frame: Literal["formation", "literal"] = "formation"
    m_s: int = 9
    n_s: int = 5
    p_s: int = 7
    q_s: int = 9
    alpha: float = 0.1
    beta: float = 0.15
    k_xi: float = 0.2
    k_s: float = 0.8
    kappa1: float = 0.1
    kappa2: float = 0.05
    sigma: float = 0.01
    k_sat: float = 1.0
    delta_hat0: float = 0.0
    xi0_target: float = 0.9
    strict_initial: bool = False
    torque_limit_nm: float = 2.0
    ft_alpha: float = 0.07
    ft_beta: float = 0.2
    ft_alpha_f: float = 0.3
    ft_beta_f: float = 0.3
    ft_m_f: int = 9
    ft_n_f: int = 7
    ft_p_f: int = 5
    ft_q_f: int = 7
    leakage_per_s: float = 0.1
    delta_hat_max: float = 0.1
    dead_zone_xi: float = 0.3
    extrapolation_horizon_s: float = 0.2


@dataclass(frozen=True)
class FunnelConfig:
    """ρ(t) = (rho0 - rho_inf) e^(-k_rho t) + rho_inf (eq. 10); η ∈ [-k_eta ρ, ρ] (eq. 9)."""

    rho0_m: float = 0.7
    rho_inf_m: float = 0.07
    k_rho_per_s: float = 0.06
    k_eta: float = 1.2


@dataclass(frozen=True)
class ProfileSegment:
    """One piece of a piecewise leader profile.

    From t_start_s on: v = v_mps + dv_mps2·(t - t_start_s), ω = omega_radps + domega_radps2·(t - t_start_s).
    """

    t_start_s: float
    v_mps: float
    omega_radps: float
    dv_mps2: float = 0.0
    domega_radps2: float = 0.0


@dataclass(frozen=True)
class LeaderConfig:
    """The leader's reference motion and its velocity tracker (DESIGN.md §4.9).

    profile: ``paper-experiment`` (eq. 45), ``paper-simulation`` (eq. 43) or ``piecewise`` (``segments``).
    v_mps: constant speed of the paper profiles. k_v_per_s, k_omega_per_s: first-order tracker gains.
    shaping_budget: mode ``robust`` shapes the reference (onboard.core.shaping) so that every slot's required
    wheel torque stays within this fraction of the torque limit (the rest is left to the feedback).
    """

    profile: Literal["paper-experiment", "paper-simulation", "piecewise"] = "paper-experiment"
    v_mps: float = 0.1
    segments: tuple[ProfileSegment, ...] = ()
    k_v_per_s: float = 5.0
    k_omega_per_s: float = 10.0
    shaping_budget: float = 0.5


@dataclass(frozen=True)
class RatesConfig:
    control_hz: float = 100.0
    telemetry_hz: float = 200.0
    physics_hz: float = 1000.0


@dataclass(frozen=True)
class SerialConfig:
    device: str = "/dev/stm32"
    baud: int = 1_000_000
    watchdog_ms: int = 100


@dataclass(frozen=True)
class ZenohConfig:
    """mode: client (default, to a router) or peer. connect/listen: endpoints like ``tcp/127.0.0.1:7447``."""

    mode: Literal["client", "peer"] = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    router_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    lease_ms: int = 1000
    key_prefix: str = "formation"
    tls_root_ca: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None


@dataclass(frozen=True)
class FailsafeConfig:
    """Timeouts and the fleet's failure policy (docs/daemon.md, "Failure policy").

    stop_policy: ``fleet`` (default): a robot that stops for a fault of its own tells the fleet (a halt),
    and every robot also watches its out-neighbours, so the whole rigid formation stops; ``downstream``:
    only the robots that depend on it (its out-neighbours, transitively) stop.
    max_start_ahead_s: a start command further ahead is refused (a start in the past always is).
    start_grace_s: a robot not RUNNING this long after the start time has missed the start.
    arm_lead_s: the motor board is armed this long before the start time, not earlier.
    """

    neighbour_timeout_s: float = 0.5
    link_timeout_s: float = 0.2
    funnel_margin: float = 0.05
    start_delay_s: float = 2.0
    stop_policy: Literal["fleet", "downstream"] = "fleet"
    max_start_ahead_s: float = 60.0
    start_grace_s: float = 1.0
    arm_lead_s: float = 0.5


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = False
    directory: str = "/var/lib/onboard/recordings"


@dataclass(frozen=True)
class SensorsConfig:
    """Sensor models of the virtual plant and the estimator's knowledge of them (issue: sensing).

    See docs/sensing.md. wheel_slip: skid-steer turning slip s, the wheels' differential turns (1 + s) times
    what the yaw rate needs (effective track 2l(1 + s)).
    accel_bias_mg: constant accelerometer offsets (x, y, z).
    fusion: the estimator's heading source: ``kalman`` (default), ``complementary``, or the baselines
    ``encoders`` / ``gyro``. calibration_s: the standstill gyro calibration before the start.
    """

    encoder_counts_per_rev: int = 1440
    wheel_slip: float = 0.0
    gyro_full_scale_dps: int = 250
    accel_full_scale_g: int = 2
    gyro_noise_dps_per_sqrt_hz: float = 0.005
    accel_noise_ug_per_sqrt_hz: float = 400.0
    gyro_bias_dps: tuple[float, float, float] = (0.5, -0.3, 0.8)
    gyro_bias_walk_dps_per_sqrt_s: float = 0.0005
    dlpf: int = 3
    sample_hz: float = 1000.0
    seed: int = 0
    accel_bias_mg: tuple[float, float, float] = (20.0, -15.0, 30.0)
    fusion: Literal["kalman", "complementary", "encoders", "gyro"] = "kalman"
    calibration_s: float = 2.0


@dataclass(frozen=True)
class PlantConfig:
    """The virtual plant's own true parameters (default: the nominal ones) and its disturbances."""

    vehicle: VehicleParams | None = None
    disturbance_nm: float = 0.0
    disturbance_hz: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class NetworkConfig:
    """Neighbour-exchange impairment used by the simulator and the fleet runner."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class FleetConfig:
    name: str
    robots: tuple[RobotConfig, ...]
    shape: ShapeConfig
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    funnel: FunnelConfig = field(default_factory=FunnelConfig)
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    rates: RatesConfig = field(default_factory=RatesConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    duration_s: float = 70.0

    def robot(self, robot_id: int) -> RobotConfig:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise FleetConfigError(f"robots: no robot with id {robot_id} (ids: {[r.id for r in self.robots]})")

    @property
    def leader_id(self) -> int:
        return next(r.id for r in self.robots if r.role == "leader")

    def in_neighbours(self, robot_id: int) -> tuple[int, ...]:
        """The j of every edge (j, i) with i = robot_id, in file order."""
        return tuple(j for (j, i) in self.shape.edges if i == robot_id)

    def out_neighbours(self, robot_id: int) -> tuple[int, ...]:
        """The i of every edge (j, i) with j = robot_id, in file order: the robots that read this one."""
        return tuple(i for (j, i) in self.shape.edges if j == robot_id)


# ----------------------------------------------------------------------------------------------------
# The loader. Sections are parsed generically from the dataclass fields above (so a field added to a
# dataclass with a default is accepted in the file at once, type-checked by its annotation); ranges and
# cross-field rules follow.


_MAX_INT = 2**63 - 1
"""Integers beyond ±(2^63 - 1) are refused wherever they appear (no field means one; they overflow floats)."""
SERIAL_BAUD_MIN, SERIAL_BAUD_MAX = 50, 4_000_000
"""Line rates a serial port takes (Linux termios: B50 ... B4000000)."""

MAX_FLEET_FILE_BYTES = 256 * 1024
"""A fleet file is a few kB (1000 robots: ~110 kB); larger files are refused by their size, before reading.
(PyYAML reads ~60 k values a second here: 1 MiB of them took 18 s.)"""
MAX_YAML_DEPTH = 32
"""Nesting depth of the YAML (a fleet file needs 6)."""
MAX_YAML_NODES = 50_000
"""YAML values (nodes) with aliases expanded: a four-robot fleet has about 200, 1000 robots about 15 000."""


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
    RatesConfig: {"control_hz": _POSITIVE, "telemetry_hz": _POSITIVE, "physics_hz": _POSITIVE},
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
    RecordingConfig: {"directory": _NON_EMPTY},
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
    PlantConfig: {"disturbance_nm": _NON_NEGATIVE, "disturbance_hz": _NON_NEGATIVE, "seed": _NON_NEGATIVE},
    NetworkConfig: {
        "delay_s": _NON_NEGATIVE,
        "jitter_s": _NON_NEGATIVE,
        "loss": _UNIT_HALF_OPEN,
        "seed": _NON_NEGATIVE,
    },
    FleetConfig: {"duration_s": _POSITIVE},
}

# A fleet name is one Zenoh key chunk; the prefix is one or more chunks (no wildcards, no $, ?, #).
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_PREFIX_RE = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")
_ENDPOINT_RE = re.compile(r"[a-z0-9]+/\S+")
_MAX_ROBOT_ID = 65535
_MIN_SLOT_DISTANCE_M = 1e-6


class _FieldError(Exception):
    """Internal: a validation failure at a field path; parse_fleet turns it into a FleetConfigError."""

    def __init__(self, path: str, what: str) -> None:
        super().__init__(f"{path}: {what}" if path else what)
        self.path = path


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
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name in value:
            kwargs[f.name] = _parse_value(hints[f.name], value[f.name], _join(path, f.name))
        elif f.default is MISSING and f.default_factory is MISSING:
            _fail(_join(path, f.name), "required")
    checks = _CHECKS.get(cls, {})
    for name, check in checks.items():
        if name in kwargs and kwargs[name] is not None and not check.ok(kwargs[name]):
            _fail(_join(path, name), f"expected {check.expect}, got {_describe(kwargs[name])}")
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
        raise FleetConfigError(f"{source}: {e}") from None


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
    _check_shape(cfg.shape, [r.id for r in cfg.robots], leader)
    _check_controller(cfg.controller)
    _check_funnel(cfg.funnel)
    _check_leader(cfg.leader)
    _check_zenoh(cfg.zenoh)
    _check_motor_board(cfg)
    _check_rates(cfg)
    _check_failsafe(cfg.failsafe)
    return cfg


def _check_failsafe(fs: FailsafeConfig) -> None:
    if fs.start_delay_s > fs.max_start_ahead_s:
        _fail(
            "failsafe.max_start_ahead_s",
            f"expected at least start_delay_s = {fs.start_delay_s:g} s (a default start would be refused), "
            f"got {fs.max_start_ahead_s:g}",
        )


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader (no object construction) that rejects duplicate keys and reads ``1e-3`` as a float
    (YAML 1.1, and so PyYAML, wants ``1.0e-3``).

    Untrusted text: nesting deeper than :data:`MAX_YAML_DEPTH` (PyYAML's composer recurses: RecursionError)
    and more than :data:`MAX_YAML_NODES` nodes with aliases expanded ("billion laughs") are refused while
    composing; a scalar that does not convert (an integer of 5000 digits, the date 2024-13-45) is a marked
    error, not a ValueError."""

    _depth: int = 0
    _total: int = 0  # nodes so far, aliases expanded
    _sizes: dict[int, int] | None = None  # id(node) -> its size, aliases expanded

    def compose_node(self, parent: yaml.Node | None, index: int) -> yaml.Node | None:
        if self._depth >= MAX_YAML_DEPTH:
            raise yaml.composer.ComposerError(
                None,
                None,
                f"nested deeper than {MAX_YAML_DEPTH} levels (a fleet file needs 6)",
                self.peek_event().start_mark,  # type: ignore[no-untyped-call]
            )
        self._depth += 1
        try:
            node = super().compose_node(parent, index)  # type: ignore[no-untyped-call]
        finally:
            self._depth -= 1
        if node is None:
            return None
        sizes = self._sizes if self._sizes is not None else {}
        self._sizes = sizes
        if id(node) in sizes:  # an alias: its anchor's node once more, all of it
            self._total += sizes[id(node)]
        else:  # a new node (its children are counted already)
            size = 1
            if isinstance(node, yaml.SequenceNode):
                size += sum(sizes.get(id(c), 1) for c in node.value)
            elif isinstance(node, yaml.MappingNode):
                size += sum(sizes.get(id(k), 1) + sizes.get(id(v), 1) for k, v in node.value)
            sizes[id(node)] = size
            self._total += 1
        if self._total > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(
                None,
                None,
                f"more than {MAX_YAML_NODES} values, aliases expanded (a fleet file has hundreds)",
                node.start_mark,
            )
        return node

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, OverflowError) as e:
            what = " ".join(str(e).split(";")[0].split())[:120]  # (not the advice to raise the limit)
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read the value: {what}", node.start_mark
            ) from None

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        keys: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, Hashable) and key in keys:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark
                )
            keys.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _parse_yaml(text: str, source: str) -> tuple[object, yaml.Node | None]:
    """The data and its node tree (for the lines of errors), composed once."""
    loader: _Loader | None = None
    try:
        loader = _Loader(text)  # a SafeLoader subclass; it checks the characters at once
        node: yaml.Node | None = loader.get_single_node()  # type: ignore[no-untyped-call]
        data = None if node is None else loader.construct_document(node)  # type: ignore[no-untyped-call]
        return data, node
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        what = " ".join(" ".join(str(s).split()) for s in (e.context, e.problem) if s)
        raise FleetConfigError(f"{where}: YAML syntax error: {what}") from None
    except yaml.YAMLError as e:  # e.g. a ReaderError: a control character
        raise FleetConfigError(f"{source}: YAML error: {' '.join(str(e).split())}") from None
    except RecursionError:  # not expected (the depth is bounded): a last line of defence
        raise FleetConfigError(f"{source}: YAML nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()  # type: ignore[no-untyped-call]


_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a pipe"),
    (stat.S_ISSOCK, "a socket"),
)


def _read_fleet_file(p: Path) -> str:
    """The text of a regular file of at most MAX_FLEET_FILE_BYTES, UTF-8; else a FleetConfigError. Opened
    without blocking (a FIFO would wait for a writer) and checked before reading (/dev/zero never ends)."""
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise FleetConfigError(f"{p}: cannot read the fleet file: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _FILE_KINDS if test(st.st_mode)), "not a file")
            raise FleetConfigError(f"{p}: expected a regular file (a fleet file), got {kind}")
        if st.st_size > MAX_FLEET_FILE_BYTES:
            raise FleetConfigError(
                f"{p}: expected a fleet file of at most {MAX_FLEET_FILE_BYTES} bytes, got {st.st_size} bytes"
            )
        chunks: list[bytes] = []
        left = MAX_FLEET_FILE_BYTES + 1
        while left > 0:
            chunk = os.read(fd, left)
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as e:
        raise FleetConfigError(f"{p}: cannot read the fleet file: {e.strerror or e}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > MAX_FLEET_FILE_BYTES:  # it grew while being read
        raise FleetConfigError(f"{p}: expected a fleet file of at most {MAX_FLEET_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FleetConfigError(
            f"{p}: cannot read the fleet file: not UTF-8 text ({e.reason} at byte {e.start})"
        ) from None


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and validate a fleet file (untrusted: only :class:`FleetConfigError` is raised)."""
    p = Path(path)
    return _load_text(_read_fleet_file(p), str(p))


def _load_text(text: str, source: str) -> FleetConfig:
    """YAML text to a fleet; errors as parse_fleet's, with the line of the offending field when it is found:
    ``<source>:<line>: <field path>: <what was expected>``."""
    data, root = _parse_yaml(text, source)
    try:
        return _validate(data)
    except _FieldError as e:
        line = _line_of(root, e.path)
        where = f"{source}:{line}" if line else source
        raise FleetConfigError(f"{where}: {e}") from None


def _line_of(root: yaml.Node | None, path: str) -> int | None:
    """The 1-based line of the YAML node at a field path like ``robots[2].initial_pose`` (or of the deepest
    node on the way there: a missing key is reported at its parent)."""
    if not path:
        return None
    node = root
    line = None
    for token in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        if isinstance(node, yaml.SequenceNode) and token.startswith("["):
            k = int(token[1:-1])
            if k >= len(node.value):
                break
            node = node.value[k]
            line = node.start_mark.line + 1
        elif isinstance(node, yaml.MappingNode):
            found = [
                (kn, vn) for kn, vn in node.value if isinstance(kn, yaml.ScalarNode) and kn.value == token
            ]
            if not found:
                break
            key_node, node = found[0]
            line = key_node.start_mark.line + 1
        else:
            break
    return line


def _scenario_dir() -> Traversable:
    return importlib.resources.files("onboard") / "scenarios"


def scenario_names() -> list[str]:
    """The scenarios shipped with the package (``onboard/scenarios/*.yaml``), sorted."""
    return sorted(e.name[: -len(".yaml")] for e in _scenario_dir().iterdir() if e.name.endswith(".yaml"))


def load_scenario(name_or_path: str) -> FleetConfig:
    """A shipped scenario by name (e.g. ``paper-experiment``), else a fleet file path."""
    if name_or_path in scenario_names():
        res = _scenario_dir() / f"{name_or_path}.yaml"
        source = f"scenario {name_or_path}"
        return _load_text(res.read_text(encoding="utf-8"), source)
    if Path(name_or_path).is_file():
        return load_fleet(name_or_path)
    raise FleetConfigError(
        f"{name_or_path}: neither a shipped scenario ({', '.join(scenario_names())}) nor a fleet file"
    )


def fleet_to_data(cfg: FleetConfig) -> dict[str, Any]:
    """The plain-data (YAML-ready) form of a fleet; ``parse_fleet(fleet_to_data(cfg)) == cfg``.

    To write a modified copy of a fleet file (e.g. other endpoints): ``yaml.safe_dump(fleet_to_data(cfg))``.
    """
    out = _to_data(cfg)
    assert isinstance(out, dict)
    return out


def _to_data(value: object) -> object:
    if isinstance(value, Pose):
        return [value.x_m, value.y_m, value.yaw_rad]
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_data(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple):
        return [_to_data(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_data(v) for k, v in value.items()}
    return value
