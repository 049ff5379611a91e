"""The fleet file: one YAML document describing the whole fleet (DESIGN.md §5).

Every robot gets the same file and picks its part by ``--id``. This module holds the schema as frozen
dataclasses and the loader/validator. Invalid input raises :class:`FleetConfigError` with the field path and
what was expected, e.g. ``robots[2].initial_pose: expected 3 numbers, got 2``.

YAML layout (every section but ``robots`` and ``shape`` is optional and has the defaults below)::

    name: paper-experiment            # fleet name, used in Zenoh keys formation/<name>/...
    duration_s: 70
    robots:
      - {id: 0, role: leader,   initial_pose: [0.52, -0.3, 0.0], initial_v_mps: 0.1, initial_omega_radps: 0}
      - {id: 1, role: follower, initial_pose: [0.14, 0.45, 0.0], initial_v_mps: 0.1}
    shape:
      slots: {0: [0, 0], 1: [-0.779, 0.45], ...}   # head-point slots in the leader's frame (x fwd, y left)
      edges: [[0, 1], [0, 2], [1, 3], [2, 3]]     # directed (j, i): i reads j
    vehicle: {mass_kg: 11.8, inertia_kgm2: 0.153, half_track_m: 0.1, head_offset_m: 0.15, wheel_radius_m: 0.075}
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

from dataclasses import dataclass, field
from typing import Literal

from onboard.core.model import Pose, VehicleParams

Role = Literal["leader", "follower"]


class FleetConfigError(ValueError):
    """A fleet file that does not describe a valid fleet. The message names the field path and what was expected."""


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
    m_s, n_s, p_s, q_s: odd integers of the manifold (15). alpha, beta: α, β of ψ (15). k_xi: k_ξ; k_s: k_s (17).
    kappa1, kappa2: κ₁, κ₂ of (20); sigma: σ of (18); k_sat: k_sat of Lemma 3 (DESIGN.md §4.5).
    delta_hat0: δ̂(0). xi0_target: where Remark 5 puts ξ(0) when k_s must be enlarged (DESIGN.md §4.6).
    strict_initial: refuse instead of enlarging k_s. torque_limit_nm: per-wheel torque limit.
    ft_alpha, ft_beta: α, β of the comparison law (47).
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


@dataclass(frozen=True)
class FunnelConfig:
    """ρ(t) = (rho0 - rho_inf) e^(-k_rho t) + rho_inf (eq. 10); η ∈ [-k_eta ρ, ρ] (eq. 9)."""

    rho0_m: float = 0.7
    rho_inf_m: float = 0.07
    k_rho_per_s: float = 0.06
    k_eta: float = 1.2


@dataclass(frozen=True)
class ProfileSegment:
    """One piece of a piecewise leader profile: from t_start_s, v = v0 + dv·(t - t_start), ω = ω0 + dω·(t - t_start)."""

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
    """

    profile: Literal["paper-experiment", "paper-simulation", "piecewise"] = "paper-experiment"
    v_mps: float = 0.1
    segments: tuple[ProfileSegment, ...] = ()
    k_v_per_s: float = 5.0
    k_omega_per_s: float = 10.0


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
    neighbour_timeout_s: float = 0.5
    link_timeout_s: float = 0.2
    funnel_margin: float = 0.05
    start_delay_s: float = 2.0


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = False
    directory: str = "/var/lib/onboard/recordings"


@dataclass(frozen=True)
class SensorsConfig:
    """Sensor models of the virtual plant and the estimator's knowledge of them (issue: sensing)."""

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


# The loader (load_fleet, load_scenario, parse_fleet) is implemented below by the config work.
