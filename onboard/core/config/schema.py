"""The fleet file's schema: one frozen dataclass per section (docs/design.md §5.3; the reference is
docs/fleet-file.md).

Every robot gets the same file and picks its part by ``--id``. The defaults here are the only ones (the
parameter objects of the laws and the estimator are derived from these, with none of their own; a test keeps
it so). :mod:`onboard.core.config.validation` turns plain data into a :class:`FleetConfig` (types from these
annotations, ranges, cross-field rules); :mod:`onboard.fleetfile` reads the YAML file. ``fleet_to_data`` is
the way back to plain data.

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

from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Literal

from onboard.core.model import Pose, VehicleParams

Role = Literal["leader", "follower"]
Fusion = Literal["kalman", "complementary", "encoders", "gyro"]
"""The estimator's heading sources (``sensors.fusion``; each has its class in onboard.core.estimator)."""


WHEELS = ("front-left", "rear-left", "front-right", "rear-right")
"""The wheels in the protocol's order (TorqueCommand, Telemetry's encoder counts)."""


def parse_imu_axes(text: str) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]] | None:
    """``imu_axes`` as (sign, raw axis index) for the robot's x, y, z; None unless a signed permutation of
    x, y, z (``"xyz"``, ``"+x+y+z"``, ``"-y+x+z"``: a letter without a sign is +)."""
    out: list[tuple[int, int]] = []
    k = 0
    while k < len(text):
        sign = 1
        if text[k] in "+-":
            sign = -1 if text[k] == "-" else 1
            k += 1
        if k >= len(text) or text[k] not in "xyz":
            return None
        out.append((sign, "xyz".index(text[k])))
        k += 1
    if len(out) != 3 or sorted(a for _, a in out) != [0, 1, 2]:
        return None
    return (out[0], out[1], out[2])


def format_imu_axes(axes: tuple[tuple[int, int], ...]) -> str:
    """The inverse of :func:`parse_imu_axes` (always with signs: ``"+x+y+z"``)."""
    return "".join(("+" if s > 0 else "-") + "xyz"[a] for s, a in axes)


@dataclass(frozen=True)
class WiringConfig:
    """How this robot's motor board is wired (``robots[k].wiring``; docs/bringup.md finds the values).

    motor_sign, encoder_sign: per wheel in the protocol's order (front-left, rear-left, front-right,
    rear-right), 1 or -1: -1 reverses that wheel's torque (a motor wired backwards) or its encoder counts.
    imu_axes: which MPU6050 axis, with which sign, is the robot's x (forward), y (left) and z (up), e.g.
    ``"-y+x+z"``: robot x = -raw y, robot y = +raw x, robot z = +raw z (gyro and accelerometer alike).
    The defaults are the board as the protocol describes it (nothing reversed)."""

    motor_sign: tuple[int, int, int, int] = (1, 1, 1, 1)
    encoder_sign: tuple[int, int, int, int] = (1, 1, 1, 1)
    imu_axes: str = "+x+y+z"

    @property
    def imu_map(self) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
        """(sign, raw axis) for the robot's x, y, z (the identity if ``imu_axes`` is invalid: the
        validation refuses such a file before anything uses it)."""
        return parse_imu_axes(self.imu_axes) or ((1, 0), (1, 1), (1, 2))


@dataclass(frozen=True)
class RobotConfig:
    id: int
    role: Role
    initial_pose: Pose
    initial_v_mps: float = 0.0
    initial_omega_radps: float = 0.0
    wiring: WiringConfig = field(default_factory=WiringConfig)


@dataclass(frozen=True)
class ShapeConfig:
    """Slots are head-point positions in the leader's frame; edges are directed (j, i): i uses j's state."""

    slots: dict[int, tuple[float, float]]
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the FT-PPC law (eq. 15-20) and of the comparison law (eq. 47).

    kind: ``ftppc`` (the paper's) or ``ft`` (comparison, eq. 47).
    mode: ``robust`` (default; docs/design.md §4.8, §4.10) or ``paper`` (the law as printed plus
    docs/design.md §4). frame: ``formation`` (docs/design.md §4.1, default) or ``literal`` (eq. 5 read with
    the neighbour's own θ_j).
    m_s, n_s, p_s, q_s: odd integers of the manifold (15). alpha, beta: α, β of ψ (15).
    k_xi: k_ξ; k_s: k_s (17).
    kappa1, kappa2: κ₁, κ₂ of (20); sigma: σ of (18); k_sat: k_sat of Lemma 3 (docs/design.md §4.5).
    delta_hat0: δ̂(0). xi0_target: where Remark 5 puts ξ(0) when k_s must be enlarged (docs/design.md §4.6).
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
    """The leader's reference motion and its velocity tracker (docs/design.md §4.9).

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


DEFAULT_NEIGHBOUR_WAIT_S = 0.004
"""The arrival gate's window when ``rates.neighbour_wait_s`` is not given (at most 0.4 of the control
period)."""


DEFAULT_PREPARE_LEAD_S = 0.0005
"""The prepare pass's lead when ``rates.prepare_lead_s`` is not given (at most a twentieth of the control
period): the pass's work on a cold cache (telemetry, estimator, neighbour states: 218 µs of CPU a tick in
``bench/bench_daemon.py --tick-cpu --pace-ms 9``) plus the wake-up's latency; in a 30 s fleet 20-51 of about
3050 passes per robot ended after their deadline (``loop.prepares_late``)."""


@dataclass(frozen=True)
class RatesConfig:
    """Rates, and the daemon's tick timing (docs/daemon.md, "The tick's timing").

    ``phase_step_s``: the wall-clock phase per graph hop. A robot at depth d ticks at d · phase_step_s of the
    control period, so that its in-neighbours' states of this period (published ~1 ms after their tick,
    delivered in ~0.5 ms) are already there: neighbour ages of ~2 ms instead of anywhere in one period.
    ``neighbour_wait_s``: how long past its phase a follower's tick waits for the last in-neighbour's state
    of the period (:class:`onboard.loop.ArrivalGate`): a state that misses the phase is used on arrival
    instead of a period later; a neighbour that sent nothing costs the tick at most this much. 0: no gate (the
    tick runs at its phase with what has arrived); None: :meth:`neighbour_wait` picks it.
    ``tick_spin_s``: how long before each deadline the timerfd wakes the loop, which then spins on the clock
    up to it (:class:`onboard.timer.TimerFdSleeper`): hides a wake-up latency up to that long, at up to that
    much CPU a tick. 0 (the default): no spin; on this project's VM the fleet's lateness p99 without it was
    12-160 µs on a quiet host and 208-383 µs on a slower one (26-122 µs with 0.0002 there), and the spin
    cost 1.0-2.5 points of a core per follower (docs/daemon.md, "The tick's timing").
    ``prepare_lead_s``: how long before each deadline the daemon decodes the telemetry and the neighbours'
    states received so far and updates the estimate with them (:class:`onboard.loop.FixedRateLoop`'s
    ``prepare``); the tick then folds in only what arrived since, and publishes the own state sooner after its
    start (the stamp is still the tick's start): the senders' put delay 0.39-0.48 -> 0.22-0.24 ms and the
    arrival age 1.36-1.61x -> 0.91-1.07x raw Zenoh in the fleet, at the same CPU. 0: no such pass; None:
    :meth:`prepare_lead` picks it (docs/daemon.md, "The tick's timing")."""

    control_hz: float = 100.0
    telemetry_hz: float = 200.0
    physics_hz: float = 1000.0
    phase_step_s: float = 0.002
    neighbour_wait_s: float | None = None
    tick_spin_s: float = 0.0
    prepare_lead_s: float | None = None

    def prepare_lead(self) -> float:
        """The prepare pass's lead (s): ``prepare_lead_s``, or if unset :data:`DEFAULT_PREPARE_LEAD_S` but at
        most a twentieth of the control period (the lead of a 100 Hz fleet)."""
        if self.prepare_lead_s is not None:
            return self.prepare_lead_s
        return min(DEFAULT_PREPARE_LEAD_S, 0.05 / self.control_hz)

    def neighbour_wait(self) -> float:
        """The gate's window (s): ``neighbour_wait_s``, or if unset :data:`DEFAULT_NEIGHBOUR_WAIT_S` but at
        most 0.4 of the control period (a window must end well before the next tick is due)."""
        if self.neighbour_wait_s is not None:
            return self.neighbour_wait_s
        return min(DEFAULT_NEIGHBOUR_WAIT_S, 0.4 / self.control_hz)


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
    """enabled: record every tick; directory: where; max_bytes: an MCAP recording continues in the next file
    (``<stem>-0001.mcap`` ...) once this large (0: never)."""

    enabled: bool = False
    directory: str = "/var/lib/onboard/recordings"
    max_bytes: int = 100_000_000


@dataclass(frozen=True)
class SensorsConfig:
    """Sensor models of the virtual plant and the estimator's knowledge of them (docs/sensing.md).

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
    fusion: Fusion = "kalman"
    calibration_s: float = 2.0


@dataclass(frozen=True)
class PlantConfig:
    """The virtual plant's own true parameters (default: the nominal ones), its friction and its disturbances.

    Friction (hil_mock/plant.py; the controllers do not model it, to them it is part of τ_d of eq. 3):
    rolling_resistance: c_rr, a Coulomb force c_rr m g / 2 per side against that side's wheel-ground speed,
    with stiction at zero speed; drag_n_per_mps: b, the viscous force b v; yaw_drag_nm_per_radps: b_w, the
    viscous moment b_w ω. The defaults are a lab floor's (docs/fleet-file.md): a robot at 0.1 m/s given zero
    torque stops in half a second.
    """

    vehicle: VehicleParams | None = None
    rolling_resistance: float = 0.02
    drag_n_per_mps: float = 1.0
    yaw_drag_nm_per_radps: float = 0.01
    disturbance_nm: float = 0.0
    disturbance_hz: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class Outage:
    """A window in which robot ``robot_id`` is cut off from the network: from ``at_s`` after the fleet's start
    (t = 0, the start command's time) for ``duration_s``. Nothing from or to the robot gets through in it."""

    robot_id: int
    at_s: float
    duration_s: float


@dataclass(frozen=True)
class NetworkConfig:
    """Neighbour-exchange impairment used by the simulator and the fleet runner.

    delay_s, jitter_s: latency delay_s + jitter_s·U, U uniform in [0, 1); loss: per-message probability (the
    simulator; on the HIL fleet's TCP links a lost segment is retransmitted: docs/hil.md, "The impaired
    network"); outages: per-robot windows without any traffic, no two of one robot overlapping.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0
    outages: tuple[Outage, ...] = ()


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
        """The robot of this id; FleetConfigError if there is none."""
        for r in self.robots:
            if r.id == robot_id:
                return r
        from onboard.core.config.validation import FleetConfigError  # (validation imports this module)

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
