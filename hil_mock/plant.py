"""The virtual plant: one skid-steer vehicle, eq. (1) and (3) of the paper, at a fixed physics step.

Model (the paper's Section II-A, with the nonholonomic constraint eliminated):

    ẋ_c = v cos θ,  ẏ_c = v sin θ,  θ̇ = ω                                 (1)
    m v̇  = (τ_L + τ_R) / r            + (d_L + d_R) / r                    (3), first row
    I_z ω̇ = l (τ_R - τ_L) / r          + l (d_R - d_L) / r                 (3), second row

τ_L = τ_fl + τ_rl and τ_R = τ_fr + τ_rr are the side totals of the four wheel torques, each wheel
saturated at ``torque_limit_nm`` first. The disturbance τ_d of eq. (3) is modelled as an extra
torque per side, τ_d = B [d_L, d_R]ᵀ, so it has the units of a wheel torque and is bounded: |d_L|,
|d_R| ≤ ``disturbance_nm`` at every instant (a sum of three sinusoids around ``disturbance_hz`` with
seeded phases; smooth, so the integrator stays accurate).

There is no lateral velocity at any time (the state has no lateral component: A(q) q̇ = 0 holds by
construction), no wheel slip (slip belongs to the sensor models), and C = 0 as in the paper.

Integrator: within one physics sub-step h (at most ``max_step_s``, default 1 ms) the accelerations
are held at their value at the sub-step's midpoint, so v(t) and ω(t) are exactly linear and θ(t)
exactly quadratic in t; the position integral ∫ v cos θ dt is taken with Simpson's rule on those
exact v(t), θ(t) (local error O(h⁵) with constant torques). Wheel angles (v ∓ l ω)/r integrate
exactly. ``step(dt_s, torques)`` splits dt into ceil(dt / max_step_s) equal sub-steps; plain floats
throughout (this is the simulator's inner loop).

True parameters: the plant has its own :class:`VehicleParams` (default the nominal ones); passing
different ones is how model mismatch is tested.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from onboard.core.config import FleetConfig
from onboard.core.model import Pose, RobotState, VehicleParams, WheelTorques

__all__ = ["DEFAULT_MAX_STEP_S", "Disturbance", "Plant", "PlantState"]

DEFAULT_MAX_STEP_S = 1e-3
_TWO_PI = 2.0 * math.pi
# Relative weights and frequencies of the disturbance's three sinusoids (weights sum to 1: |d| ≤ amplitude).
_DIST_WEIGHTS = (0.5, 0.3, 0.2)
_DIST_FREQ_FACTORS = (1.0, 2.3, 0.37)


@dataclass(frozen=True)
class PlantState:
    """The true state of one vehicle at time ``t_s``.

    Centroid pose (x_m, y_m, yaw_rad) of eq. (1); v_mps = v_c, omega_radps = ω (the yaw rate a gyro sees).
    wheel_angles_rad: cumulative wheel angles (fl, rl, fr, rr), from (v - l ω)/r on the left and (v + l ω)/r
    on the right (no slip: front and rear of a side turn alike). accel_long_mps2 = v̇ and
    accel_lat_mps2 = v·ω: the centroid's acceleration in the body frame (x forward, y left);
    alpha_radps2 = ω̇.
    wheel_torques: what the wheels actually applied (after saturation); disturbance_nm: (d_L, d_R) at t_s.
    """

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    wheel_angles_rad: tuple[float, float, float, float]
    accel_long_mps2: float
    accel_lat_mps2: float
    alpha_radps2: float
    wheel_torques: WheelTorques
    disturbance_nm: tuple[float, float]

    @property
    def pose(self) -> Pose:
        """The centroid pose q_c."""
        return Pose(self.x_m, self.y_m, self.yaw_rad)

    @property
    def yaw_rate_radps(self) -> float:
        return self.omega_radps

    def robot_state(self, head_offset_m: float) -> RobotState:
        """The head-point state (frame = own heading and yaw rate)."""
        return RobotState.from_centroid(self.pose, self.v_mps, self.omega_radps, head_offset_m)


class Disturbance:
    """Bounded, smooth per-side disturbance torques (d_L, d_R), |d| ≤ amplitude_nm, seeded."""

    def __init__(self, amplitude_nm: float = 0.0, freq_hz: float = 0.5, seed: int = 0) -> None:
        if amplitude_nm < 0.0 or not math.isfinite(amplitude_nm):
            raise ValueError(f"disturbance amplitude must be finite and >= 0, got {amplitude_nm}")
        if freq_hz <= 0.0 or not math.isfinite(freq_hz):
            raise ValueError(f"disturbance frequency must be finite and > 0, got {freq_hz}")
        self.amplitude_nm = amplitude_nm
        self.freq_hz = freq_hz
        rng = random.Random(f"plant-disturbance:{seed}")
        # (amplitude, angular frequency, phase) per component, per side.
        self._terms = tuple(
            tuple(
                (amplitude_nm * w, _TWO_PI * freq_hz * f, rng.uniform(0.0, _TWO_PI))
                for w, f in zip(_DIST_WEIGHTS, _DIST_FREQ_FACTORS, strict=True)
            )
            for _side in range(2)
        )

    @property
    def active(self) -> bool:
        return self.amplitude_nm > 0.0

    def __call__(self, t_s: float) -> tuple[float, float]:
        if self.amplitude_nm == 0.0:
            return (0.0, 0.0)
        left, right = self._terms
        dl = sum(a * math.sin(w * t_s + p) for a, w, p in left)
        dr = sum(a * math.sin(w * t_s + p) for a, w, p in right)
        return (dl, dr)


class Plant:
    """One vehicle: true parameters, state, saturating wheels, optional disturbance.

    ``step(dt_s, wheel_torques)`` holds the torques for dt (zero-order hold) and integrates; for the fast
    simulator, ``set_torques`` once per control tick then ``advance(h)`` per physics step does the same with
    less overhead.
    """

    def __init__(
        self,
        params: VehicleParams,
        pose: Pose,
        v0_mps: float = 0.0,
        omega0_radps: float = 0.0,
        torque_limit_nm: float = math.inf,
        disturbance_nm: float = 0.0,
        disturbance_hz: float = 0.5,
        seed: int = 0,
        max_step_s: float = DEFAULT_MAX_STEP_S,
        t0_s: float = 0.0,
    ) -> None:
        if not torque_limit_nm > 0.0:
            raise ValueError(f"torque limit must be > 0, got {torque_limit_nm}")
        if not 0.0 < max_step_s <= DEFAULT_MAX_STEP_S:
            raise ValueError(f"physics step must be in (0, {DEFAULT_MAX_STEP_S}] s, got {max_step_s}")
        self.params = params
        self.torque_limit_nm = torque_limit_nm
        self.max_step_s = max_step_s
        self.disturbance = Disturbance(disturbance_nm, disturbance_hz, seed)
        m, iz, ll, r = params.mass_kg, params.inertia_kgm2, params.half_track_m, params.wheel_radius_m
        # v̇ = kv (τ_L + τ_R), ω̇ = kw (τ_R - τ_L): eq. (3) with M = diag(m, I_z), B = [[1, 1], [-l, l]] / r.
        self._kv = 1.0 / (m * r)
        self._kw = ll / (iz * r)
        self._l_over_r = ll / r
        self._inv_r = 1.0 / r
        self.t_s = t0_s
        self._x = pose.x_m
        self._y = pose.y_m
        self._th = pose.yaw_rad
        self._v = v0_mps
        self._w = omega0_radps
        self._phi_l = 0.0
        self._phi_r = 0.0
        self._cos = math.cos(self._th)
        self._sin = math.sin(self._th)
        self._applied = WheelTorques.zero()
        self._sum_lr = 0.0  # τ_L + τ_R after saturation
        self._diff_rl = 0.0  # τ_R - τ_L after saturation
        self._av = 0.0
        self._aw = 0.0

    @staticmethod
    def from_config(cfg: FleetConfig, robot_id: int, params: VehicleParams | None = None) -> Plant:
        """The plant of robot ``robot_id``.

        True parameters from ``params``, else ``cfg.plant.vehicle``, else the nominal ``cfg.vehicle``; initial
        pose and velocities, torque limit and disturbance from the fleet file.
        """
        rc = cfg.robot(robot_id)
        true = params or cfg.plant.vehicle or cfg.vehicle
        return Plant(
            true,
            rc.initial_pose,
            v0_mps=rc.initial_v_mps,
            omega0_radps=rc.initial_omega_radps,
            torque_limit_nm=cfg.controller.torque_limit_nm,
            disturbance_nm=cfg.plant.disturbance_nm,
            disturbance_hz=cfg.plant.disturbance_hz,
            seed=cfg.plant.seed * 1000 + robot_id,
            max_step_s=min(DEFAULT_MAX_STEP_S, 1.0 / cfg.rates.physics_hz),
        )

    # ------------------------------------------------------------------ inputs and integration

    def set_torques(self, wheel_torques: WheelTorques) -> WheelTorques:
        """Saturate each wheel at ±torque_limit_nm and hold the result; returns what is applied."""
        lim = self.torque_limit_nm
        fl, rl, fr, rr = wheel_torques.fl_nm, wheel_torques.rl_nm, wheel_torques.fr_nm, wheel_torques.rr_nm
        if not math.isfinite(fl + rl + fr + rr):
            raise ValueError(f"wheel torques must be finite, got {wheel_torques}")
        if max(abs(fl), abs(rl), abs(fr), abs(rr)) <= lim:
            self._applied = wheel_torques  # frozen: safe to hold as given
        else:
            fl = min(lim, max(-lim, fl))
            rl = min(lim, max(-lim, rl))
            fr = min(lim, max(-lim, fr))
            rr = min(lim, max(-lim, rr))
            self._applied = WheelTorques(fl, rl, fr, rr)
        tl, tr = fl + rl, fr + rr
        self._sum_lr = tl + tr
        self._diff_rl = tr - tl
        self._av = self._kv * self._sum_lr
        self._aw = self._kw * self._diff_rl
        return self._applied

    def advance(self, h: float) -> None:
        """Integrate one physics sub-step of h seconds (h ≤ max_step_s) with the held torques."""
        self.advance_n(1, h)

    def advance_n(self, n: int, h: float, record: bool = False) -> tuple[list[float], ...]:
        """Integrate n physics sub-steps of h seconds each with the held torques (the simulator's inner loop).

        With ``record``, returns the head point and heading after every sub-step as four lists
        (x_m, y_m, cos θ, sin θ); otherwise empty lists.
        """
        if h > self.max_step_s * (1.0 + 1e-9):
            raise ValueError(f"sub-step {h} s exceeds the physics step {self.max_step_s} s")
        x, y, th, v, w = self._x, self._y, self._th, self._v, self._w
        c0, s0 = self._cos, self._sin
        phi_l, phi_r = self._phi_l, self._phi_r
        av, aw = self._av, self._aw
        hh = 0.5 * h
        k6 = h / 6.0
        inv_r_h = self._inv_r * h
        l_r_h = self._l_over_r * h
        head = self.params.head_offset_m
        dist = self.disturbance if self.disturbance.amplitude_nm else None
        t = self.t_s
        xs: list[float] = []
        ys: list[float] = []
        cs: list[float] = []
        ss: list[float] = []
        cos, sin = math.cos, math.sin
        for _ in range(n):
            if dist is not None:
                dl, dr = dist(t + hh)
                av = self._kv * (self._sum_lr + dl + dr)
                aw = self._kw * (self._diff_rl + dr - dl)
            vm = v + av * hh
            v1 = v + av * h
            wm = w + aw * hh
            thm = th + (w + 0.25 * aw * h) * hh  # θ(t + h/2) = θ + ω h/2 + ω̇ h²/8
            th = th + wm * h  # θ(t + h) = θ + ω h + ω̇ h²/2
            cm, sm = cos(thm), sin(thm)
            c1, s1 = cos(th), sin(th)
            x += k6 * (v * c0 + 4.0 * vm * cm + v1 * c1)
            y += k6 * (v * s0 + 4.0 * vm * sm + v1 * s1)
            # ∫v dt and ∫ω dt are exact for linear v, ω.
            dv = vm * inv_r_h
            dw = wm * l_r_h
            phi_l += dv - dw
            phi_r += dv + dw
            v = v1
            w = w + aw * h
            c0, s0 = c1, s1
            t += h
            if record:
                xs.append(x + head * c1)
                ys.append(y + head * s1)
                cs.append(c1)
                ss.append(s1)
        self._x, self._y, self._th, self._v, self._w = x, y, th, v, w
        self._cos, self._sin = c0, s0
        self._phi_l, self._phi_r = phi_l, phi_r
        self.t_s = t
        return xs, ys, cs, ss

    def step(self, dt_s: float, wheel_torques: WheelTorques) -> PlantState:
        """Hold ``wheel_torques`` (saturated) for dt_s; integrate in equal sub-steps of at most max_step_s."""
        if not dt_s >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt_s}")
        self.set_torques(wheel_torques)
        n = max(1, math.ceil(dt_s / self.max_step_s - 1e-9)) if dt_s > 0.0 else 0
        if n:
            self.advance_n(n, dt_s / n)
        return self.state

    # ------------------------------------------------------------------ true-state accessors

    @property
    def pose(self) -> Pose:
        """Centroid pose q_c (yaw unwrapped: it accumulates over turns)."""
        return Pose(self._x, self._y, self._th)

    @property
    def v_mps(self) -> float:
        return self._v

    @property
    def omega_radps(self) -> float:
        return self._w

    def head_xy(self) -> tuple[float, float]:
        """The head point p = p_c + h [cos θ, sin θ] (fast path for the simulator)."""
        h = self.params.head_offset_m
        return (self._x + h * self._cos, self._y + h * self._sin)

    def robot_state(self) -> RobotState:
        """Head-point RobotState of the true state (formation frame = own heading and yaw rate)."""
        h, th, w = self.params.head_offset_m, self._th, self._w
        # RobotState.from_centroid with the cached cos θ, sin θ (this runs every tick for every robot)
        return RobotState(self._x + h * self._cos, self._y + h * self._sin, th, self._v, w, th, w)

    @property
    def applied_torques(self) -> WheelTorques:
        return self._applied

    @property
    def state(self) -> PlantState:
        """A frozen snapshot of the true state."""
        if self.disturbance.amplitude_nm:
            dist = self.disturbance(self.t_s)
            av = self._kv * (self._sum_lr + dist[0] + dist[1])
            aw = self._kw * (self._diff_rl + dist[1] - dist[0])
        else:
            dist = (0.0, 0.0)
            av, aw = self._av, self._aw
        return PlantState(
            t_s=self.t_s,
            x_m=self._x,
            y_m=self._y,
            yaw_rad=self._th,
            v_mps=self._v,
            omega_radps=self._w,
            wheel_angles_rad=(self._phi_l, self._phi_l, self._phi_r, self._phi_r),
            accel_long_mps2=av,
            accel_lat_mps2=self._v * self._w,
            alpha_radps2=aw,
            wheel_torques=self._applied,
            disturbance_nm=dist,
        )
