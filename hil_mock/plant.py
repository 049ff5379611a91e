"""The virtual plant: one skid-steer vehicle, eq. (1) and (3) of the paper with friction, fixed physics step.

Model (the paper's Section II-A, with the nonholonomic constraint eliminated):

    ẋ_c = v cos θ,  ẏ_c = v sin θ,  θ̇ = ω                                                  (1)
    m v̇   = (τ_L + τ_R) / r   + (d_L + d_R) / r   + F_L + F_R        - b v                  (3), first row
    I_z ω̇ = l (τ_R - τ_L) / r + l (d_R - d_L) / r + l (F_R - F_L)    - b_w ω                (3), second row

that is M v̇ = B τ + τ_d + τ_f: eq. (3) with C = 0 as in the paper, plus the friction τ_f (the last two
columns), which the controllers do not model: to them it is part of the unknown disturbance τ_d.

τ_L = τ_fl + τ_rl and τ_R = τ_fr + τ_rr are the side totals of the four wheel torques, each wheel saturated at
``torque_limit_nm`` first. The disturbance τ_d of eq. (3) is modelled as an extra torque per side,
τ_d = B [d_L, d_R]ᵀ, so it has the units of a wheel torque and is bounded: |d_L|, |d_R| ≤ ``disturbance_nm``
at every instant (a sum of three sinusoids around ``disturbance_hz`` with seeded phases; smooth, so the
integrator stays accurate).

Friction (``rolling_resistance`` c_rr, ``drag_n_per_mps`` b, ``yaw_drag_nm_per_radps`` b_w; all zero by
default here, the fleet file's ``plant`` section gives the mocks and the simulator theirs):

- Rolling resistance, a Coulomb force per side: each side carries half the weight, F_max = c_rr m g / 2
  (g = 9.80665 m/s²), against that side's wheel-ground speed v_L = v - l ω, v_R = v + l ω:
  F_s = -F_max sgn(v_s) while v_s ≠ 0; at v_s = 0 the side sticks (F_s is whatever holds v_s = 0) as long as
  that force is within ±F_max, and breaks away (F_s = ±F_max against the motion it starts) beyond.
  With f_s = (τ_s + d_s) / r + F_s, the side accelerations are
      v̇_L = A f_L + C f_R - β v + l γ ω,   v̇_R = C f_L + A f_R - β v - l γ ω,
      A = 1/m + l²/I_z,  C = 1/m - l²/I_z,  β = b/m,  γ = b_w/I_z;
  A > |C|, so the stick/slip problem of the two sides has exactly one solution, found by trying the four
  stick/slide cases (``_both_at_rest``).
- Viscous drag b v (N per m/s) and b_w ω (N·m per rad/s): the drivetrain's speed-proportional losses.

There is no lateral velocity at any time (the state has no lateral component: A(q) q̇ = 0 holds by
construction), hence no lateral scrub when turning, and no wheel slip (slip belongs to the sensor models).

Integrator: within one physics sub-step h (at most ``max_step_s``, default 1 ms) the torques, the disturbance
(at the sub-step's midpoint) and the Coulomb forces are held, so v̇ = a_v - β v and ω̇ = a_w - γ ω with
constant a_v, a_w, solved exactly:

    v(t) = v₀ e^(-βt) + a_v E_β(t),          E_β(t) = (1 - e^(-βt)) / β    (t for β = 0)
    θ(t) = θ₀ + ω₀ E_γ(t) + a_w F_γ(t),      F_γ(t) = (t - E_γ(t)) / γ     (t²/2 for γ = 0)

(ω like v; the coefficients are computed once per sub-step length, by series for small βh). The position
integral ∫ v cos θ dt is taken with Simpson's rule on those exact v(t), θ(t) (local error O(h⁵) with constant
inputs); wheel angles (v ∓ l ω)/r integrate exactly (∫ v dt = v₀ E_β + a_v F_β). When a rolling side's speed
reaches or crosses zero within a sub-step, the sub-step ends with that side at zero (the other side's speed
kept; first-order accurate for that one sub-step: a speed error below h c_rr g, 0.2 mm/s at 1 ms) and the side
sticks from there: a stuck side is held exactly at zero (both stuck: v = ω = 0 exactly and the pose does not
change at all), so a robot at rest under a drive below the breakaway stays at rest, without chatter. While one
side sticks (a pivot) its holding force is computed at the sub-step's start and held. ``step(dt_s, torques)``
splits dt into ceil(dt / max_step_s) equal sub-steps; plain floats throughout (this is the simulator's inner
loop).

True parameters: the plant has its own :class:`VehicleParams` (default the nominal ones); passing different
ones is how model mismatch is tested.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from math import cos, sin  # module names, not locals: the compiled build (hil_mock/native.py) calls C's cos
from typing import Any

import numpy as np

from onboard.core.config import FleetConfig
from onboard.core.imu import GRAVITY_MPS2
from onboard.core.model import Pose, RobotState, VehicleParams, WheelTorques

__all__ = ["DEFAULT_MAX_STEP_S", "Disturbance", "Plant", "PlantState", "advance_plants"]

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


def _decay_coefficients(k_per_s: float, t_s: float) -> tuple[float, float, float]:
    """(e^(-kt), E_k(t), F_k(t)) with E_k(t) = ∫₀ᵗ e^(-ks) ds and F_k(t) = ∫₀ᵗ E_k(s) ds (module docstring).

    x = v₀ e^(-kt) + a E_k(t) solves ẋ = a - k x, and ∫₀ᵗ x = v₀ E_k(t) + a F_k(t). By series for small kt
    (the closed forms lose digits there), exact to rounding either way.
    """
    z = k_per_s * t_s
    if z < 1e-2:
        # E = t Σ (-z)ⁿ/(n+1)!, F = t² Σ (-z)ⁿ/(n+2)!, n = 0..6 (the first term left out is below 1e-18)
        e_sum = f_sum = 0.0
        for n in range(6, -1, -1):
            e_sum = 1.0 / math.factorial(n + 1) - z * e_sum
            f_sum = 1.0 / math.factorial(n + 2) - z * f_sum
        return math.exp(-z), t_s * e_sum, t_s * t_s * f_sum
    e = -math.expm1(-z) / k_per_s
    return math.exp(-z), e, (t_s - e) / k_per_s


class Plant:
    """One vehicle: true parameters, state, saturating wheels, friction, optional disturbance.

    ``step(dt_s, wheel_torques)`` holds the torques for dt (zero-order hold) and integrates; for the fast
    simulator, ``set_torques`` once per control tick then ``advance(h)`` per physics step does the same with
    less overhead.

    rolling_resistance: c_rr (dimensionless); drag_n_per_mps: b; yaw_drag_nm_per_radps: b_w (module
    docstring). Their defaults here are zero (the paper's frictionless eq. (3)); :meth:`from_config` takes the
    fleet file's.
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
        rolling_resistance: float = 0.0,
        drag_n_per_mps: float = 0.0,
        yaw_drag_nm_per_radps: float = 0.0,
    ) -> None:
        if not torque_limit_nm > 0.0:
            raise ValueError(f"torque limit must be > 0, got {torque_limit_nm}")
        if not 0.0 < max_step_s <= DEFAULT_MAX_STEP_S:
            raise ValueError(f"physics step must be in (0, {DEFAULT_MAX_STEP_S}] s, got {max_step_s}")
        for name, value in (
            ("rolling_resistance", rolling_resistance),
            ("drag_n_per_mps", drag_n_per_mps),
            ("yaw_drag_nm_per_radps", yaw_drag_nm_per_radps),
        ):
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(v0_mps) and math.isfinite(omega0_radps)):
            raise ValueError(f"initial speeds must be finite, got v {v0_mps}, ω {omega0_radps}")
        self.params = params
        self.torque_limit_nm = torque_limit_nm
        self.max_step_s = max_step_s
        self.disturbance = Disturbance(disturbance_nm, disturbance_hz, seed)
        self.rolling_resistance = rolling_resistance
        self.drag_n_per_mps = drag_n_per_mps
        self.yaw_drag_nm_per_radps = yaw_drag_nm_per_radps
        m, iz, ll, r = params.mass_kg, params.inertia_kgm2, params.half_track_m, params.wheel_radius_m
        # v̇ = kv (τ_L + τ_R), ω̇ = kw (τ_R - τ_L): eq. (3) with M = diag(m, I_z), B = [[1, 1], [-l, l]] / r.
        self._kv = 1.0 / (m * r)
        self._kw = ll / (iz * r)
        self._l_over_r = ll / r
        self._inv_r = 1.0 / r
        self._half_track = ll
        # friction (module docstring): F_max per side, β, γ, and the side-acceleration matrix [[A, C], [C, A]]
        self._f_max = 0.5 * rolling_resistance * m * GRAVITY_MPS2
        self._beta = drag_n_per_mps / m
        self._gamma = yaw_drag_nm_per_radps / iz
        self._a_side = 1.0 / m + ll * ll / iz
        self._c_side = 1.0 / m - ll * ll / iz
        self._coef_h = math.nan  # the sub-step length _coef is for
        self._coef = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)
        self.t_s = t0_s
        self._x = pose.x_m
        self._y = pose.y_m
        self._th = pose.yaw_rad
        self._v = v0_mps
        self._w = omega0_radps
        # direction of each side's wheel-ground speed: +1, -1, or 0 when it sticks (only with c_rr > 0)
        self._sl = _sign(v0_mps - ll * omega0_radps) if self._f_max > 0.0 else 1
        self._sr = _sign(v0_mps + ll * omega0_radps) if self._f_max > 0.0 else 1
        if self._sl == 0 and self._sr == 0:
            self._v = self._w = 0.0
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
        pose and velocities, torque limit, friction and disturbance from the fleet file.
        """
        rc = cfg.robot(robot_id)
        true = params or cfg.plant.vehicle or cfg.vehicle
        pc = cfg.plant
        return Plant(
            true,
            rc.initial_pose,
            v0_mps=rc.initial_v_mps,
            omega0_radps=rc.initial_omega_radps,
            torque_limit_nm=cfg.controller.torque_limit_nm,
            disturbance_nm=pc.disturbance_nm,
            disturbance_hz=pc.disturbance_hz,
            seed=pc.seed * 1000 + robot_id,
            max_step_s=min(DEFAULT_MAX_STEP_S, 1.0 / cfg.rates.physics_hz),
            rolling_resistance=pc.rolling_resistance,
            drag_n_per_mps=pc.drag_n_per_mps,
            yaw_drag_nm_per_radps=pc.yaw_drag_nm_per_radps,
        )

    # ------------------------------------------------------------------ inputs and integration

    def set_torques(self, wheel_torques: WheelTorques) -> WheelTorques:
        """Saturate each wheel at ±torque_limit_nm and hold the result; returns what is applied."""
        lim = self.torque_limit_nm
        fl, rl, fr, rr = wheel_torques.fl_nm, wheel_torques.rl_nm, wheel_torques.fr_nm, wheel_torques.rr_nm
        if not math.isfinite(fl + rl + fr + rr):
            raise ValueError(f"wheel torques must be finite, got {wheel_torques}")
        if -lim <= fl <= lim and -lim <= rl <= lim and -lim <= fr <= lim and -lim <= rr <= lim:  # finite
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

    def _coulomb(
        self, av0: float, aw0: float, v: float, w: float, sl: int, sr: int
    ) -> tuple[float, float, int, int]:
        """The accelerations a_v, a_w (drive plus rolling resistance, viscous drag not included) to hold over
        the next sub-step, and the sides' directions (+1, -1; 0 sticks) over it.

        av0, aw0: the drive's accelerations (torques and disturbance); v, w: the state; sl, sr: the sides'
        directions so far. A rolling side keeps its Coulomb force; a side at zero sticks if the force that
        holds it (given the other side) is within ±F_max, otherwise it breaks away (module docstring).
        """
        fmax = self._f_max
        m, iz, ll = self.params.mass_kg, self.params.inertia_kgm2, self._half_track
        a, c = self._a_side, self._c_side
        # the drive as side forces g_s = (τ_s + d_s) / r
        common, differential = m * av0, iz * aw0 / ll  # g_L + g_R, g_R - g_L
        gl, gr = 0.5 * (common - differential), 0.5 * (common + differential)
        if sl and sr:
            fl, fr = -fmax * sl, -fmax * sr
        elif sr:  # the left side sticks: the force that keeps v̇_L = 0, with v̇_L of the module docstring
            fr = -fmax * sr
            hold = -gl - (c * (gr + fr) - self._beta * v + ll * self._gamma * w) / a
            fl, sl = _stick_or_break(hold, fmax)
        elif sl:
            fl = -fmax * sl
            hold = -gr - (c * (gl + fl) - self._beta * v - ll * self._gamma * w) / a
            fr, sr = _stick_or_break(hold, fmax)
        else:  # both stick: v = ω = 0, no drag; the four stick/slide cases, the one consistent one wins
            fl, fr, sl, sr = _both_at_rest(gl, gr, fmax, a, c)
        return av0 + (fl + fr) / m, aw0 + ll * (fr - fl) / iz, sl, sr

    def _set_step(self, h: float) -> None:
        ev1, pv1, qv1 = _decay_coefficients(self._beta, h)
        ev2, pv2, _ = _decay_coefficients(self._beta, 0.5 * h)
        ew1, pw1, qw1 = _decay_coefficients(self._gamma, h)
        _, pw2, qw2 = _decay_coefficients(self._gamma, 0.5 * h)
        self._coef = (ev1, pv1, qv1, ev2, pv2, ew1, pw1, qw1, pw2, qw2)
        self._coef_h = h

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
        if h != self._coef_h:
            self._set_step(h)
        ev1, pv1, qv1, ev2, pv2, ew1, pw1, qw1, pw2, qw2 = self._coef
        x, y, th, v, w = self._x, self._y, self._th, self._v, self._w
        c0, s0 = self._cos, self._sin
        phi_l, phi_r = self._phi_l, self._phi_r
        head = self.params.head_offset_m
        t = self.t_s
        xs: list[float] = []
        ys: list[float] = []
        cs: list[float] = []
        ss: list[float] = []
        # sl, sr: the sides' directions (always 1 without rolling resistance: no side ever sticks then)
        sl, sr = self._sl, self._sr
        kv, kw = self._kv, self._kw
        sum_lr, diff_rl = self._sum_lr, self._diff_rl
        av0, aw0 = self._av, self._aw  # the drive's accelerations
        dist = self.disturbance if self.disturbance.amplitude_nm else None
        if not (sl or sr) and dist is None and self._coulomb(av0, aw0, 0.0, 0.0, 0, 0)[2:] == (0, 0):
            # at rest under a constant drive below the breakaway: nothing moves for the n sub-steps
            for _ in range(n):
                t += h  # as the loop below would (batching changes nothing)
            self.t_s = t
            if record:
                hx, hy = x + head * c0, y + head * s0
                return [hx] * n, [hy] * n, [c0] * n, [s0] * n
            return xs, ys, cs, ss
        coulomb = self._f_max > 0.0
        # rolling resistance on two rolling sides, as accelerations
        fv, fw = self._f_max / self.params.mass_kg, self._half_track * self._f_max / self.params.inertia_kgm2
        fav, faw = -fv * (sl + sr), -fw * (sr - sl)
        av, aw = av0 + fav, aw0 + faw
        hh = 0.5 * h
        k6 = h / 6.0
        k4 = 4.0 * k6
        ll = self._half_track
        # The sub-step's solution (module docstring) is affine in the state, v(h) = e^(-βh) v + a_v E_β(h) and
        # so on; the a-terms are constant while the accelerations are (recomputed where those change).
        pv1r, l_r = pv1 * self._inv_r, self._l_over_r
        qv1r = qv1 * self._inv_r
        cvm, cv1, cw1, cthm, cth1, csv = av * pv2, av * pv1, aw * pw1, aw * qw2, aw * qw1, av * qv1r
        if not coulomb and dist is None and record:
            # frictionless, undisturbed (the shipped scenarios): the loop below without its branches
            xa, ya, ca, sa = xs.append, ys.append, cs.append, ss.append
            for _ in range(n):
                vm = v * ev2 + cvm
                v1 = v * ev1 + cv1
                w1 = w * ew1 + cw1
                thm = th + w * pw2 + cthm
                th1 = th + w * pw1 + cth1
                cm, sm = cos(thm), sin(thm)
                c1, s1 = cos(th1), sin(th1)
                vmk = k4 * vm
                x += k6 * (v * c0 + v1 * c1) + vmk * cm
                y += k6 * (v * s0 + v1 * s1) + vmk * sm
                dv = v * pv1r + csv
                dw = (th1 - th) * l_r
                phi_l += dv - dw
                phi_r += dv + dw
                v, w, th = v1, w1, th1
                c0, s0 = c1, s1
                t += h
                xa(x + head * c1)
                ya(y + head * s1)
                ca(c1)
                sa(s1)
            n = 0  # done: the general loop below has nothing left
        for _ in range(n):
            if dist is not None:
                dl, dr = dist(t + hh)
                av0 = kv * (sum_lr + dl + dr)
                aw0 = kw * (diff_rl + dr - dl)
                av, aw = av0 + fav, aw0 + faw
                cvm, cv1, cw1, cthm, cth1, csv = av * pv2, av * pv1, aw * pw1, aw * qw2, aw * qw1, av * qv1r
            if not (sl and sr):  # a side sticks: its holding force, or the breakaway
                av, aw, sl, sr = self._coulomb(av0, aw0, v, w, sl, sr)
                if sl and sr:  # both roll from here on
                    fav, faw = -fv * (sl + sr), -fw * (sr - sl)
                elif not (sl or sr):  # at rest and staying there: nothing moves
                    t += h
                    if record:
                        xs.append(x + head * c0)
                        ys.append(y + head * s0)
                        cs.append(c0)
                        ss.append(s0)
                    continue
                cvm, cv1, cw1, cthm, cth1, csv = av * pv2, av * pv1, aw * pw1, aw * qw2, aw * qw1, av * qv1r
            vm = v * ev2 + cvm
            v1 = v * ev1 + cv1
            w1 = w * ew1 + cw1
            thm = th + w * pw2 + cthm
            th1 = th + w * pw1 + cth1
            cm, sm = cos(thm), sin(thm)
            c1, s1 = cos(th1), sin(th1)
            vmk = k4 * vm
            x += k6 * (v * c0 + v1 * c1) + vmk * cm
            y += k6 * (v * s0 + v1 * s1) + vmk * sm
            # ∫ v dt and ∫ ω dt = θ(h) - θ are exact: the wheel angles ∫ (v ∓ l ω) dt / r
            dv = v * pv1r + csv
            dw = (th1 - th) * l_r
            phi_l += dv - dw
            phi_r += dv + dw
            if coulomb:
                lw = ll * w1
                if (v1 - lw) * sl <= 0.0 or (v1 + lw) * sr <= 0.0:
                    # a side reached or crossed zero (the sub-step ends with it there), or sticks (held there)
                    vl1, vr1 = v1 - lw, v1 + lw
                    if vl1 * sl <= 0.0:
                        sl, vl1 = 0, 0.0
                    if vr1 * sr <= 0.0:
                        sr, vr1 = 0, 0.0
                    v1 = 0.5 * (vl1 + vr1)
                    w1 = 0.5 * (vr1 - vl1) / ll
            v, w, th = v1, w1, th1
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
        self._sl, self._sr = sl, sr
        self.t_s = t
        return xs, ys, cs, ss

    def advance_closed_form(
        self, n: int, h: float
    ) -> tuple[list[float], list[float], list[float], list[float]]:
        """``advance_n(n, h, record=True)`` for a plant for which :meth:`closed_form` holds (the simulator's
        scalar physics): advance_n's frictionless loop with e^(-βh) = e^(-γh) = 1, so ``v e^(-βh) + c`` is
        ``v + c`` to the last bit, and nothing else changed (same operations, same order; tests/test_plant.py
        checks the bits). Raises ValueError if closed_form(h) does not hold."""
        if h > self.max_step_s * (1.0 + 1e-9):
            raise ValueError(f"sub-step {h} s exceeds the physics step {self.max_step_s} s")
        if not self.closed_form(h):
            raise ValueError("advance_closed_form: the plant has friction, drag or a disturbance")
        _, pv1, qv1, _, pv2, _, pw1, qw1, pw2, qw2 = self._coef
        x, y, th, v, w = self._x, self._y, self._th, self._v, self._w
        c0, s0 = self._cos, self._sin
        phi_l, phi_r = self._phi_l, self._phi_r
        head = self.params.head_offset_m
        t = self.t_s
        av, aw = self._av, self._aw
        k6 = h / 6.0
        k4 = 4.0 * k6
        pv1r, l_r = pv1 * self._inv_r, self._l_over_r
        cvm, cv1, cw1, cthm, cth1, csv = (
            av * pv2,
            av * pv1,
            aw * pw1,
            aw * qw2,
            aw * qw1,
            av * (qv1 * self._inv_r),
        )
        xs: list[float] = []
        ys: list[float] = []
        cs: list[float] = []
        ss: list[float] = []
        xa, ya, ca, sa = xs.append, ys.append, cs.append, ss.append
        for _ in range(n):
            v1 = v + cv1
            th1 = th + w * pw1 + cth1
            thm = th + w * pw2 + cthm
            c1, s1 = cos(th1), sin(th1)
            vmk = k4 * (v + cvm)
            x += k6 * (v * c0 + v1 * c1) + vmk * cos(thm)
            y += k6 * (v * s0 + v1 * s1) + vmk * sin(thm)
            dv = v * pv1r + csv
            dw = (th1 - th) * l_r
            phi_l += dv - dw
            phi_r += dv + dw
            v, w, th = v1, w + cw1, th1
            c0, s0 = c1, s1
            t += h
            xa(x + head * c1)
            ya(y + head * s1)
            ca(c1)
            sa(s1)
        self._x, self._y, self._th, self._v, self._w = x, y, th, v, w
        self._cos, self._sin = c0, s0
        self._phi_l, self._phi_r = phi_l, phi_r
        self.t_s = t
        return xs, ys, cs, ss

    def closed_form(self, h: float) -> bool:
        """Whether :func:`advance_plants` may integrate this plant over sub-steps of h in one vectorised
        pass: no rolling resistance, no drag (e^(-βh) = e^(-γh) = 1 exactly), no disturbance."""
        if h != self._coef_h:
            self._set_step(h)
        c = self._coef
        return self._f_max == 0.0 and not self.disturbance.amplitude_nm and c[0] == 1.0 and c[5] == 1.0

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
    def yaw_rad(self) -> float:
        """θ (unwrapped), as ``pose.yaw_rad`` without building the Pose."""
        return self._th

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

    def trace_values(self) -> tuple[float, float, float, float, float, float, float, float, float]:
        """The simulator's trace columns of this robot, in their order (hil_mock/report.py): head point x, y,
        θ, v, ω and the applied wheel torques fl, rl, fr, rr."""
        h, tq = self.params.head_offset_m, self._applied
        return (
            self._x + h * self._cos, self._y + h * self._sin, self._th, self._v, self._w,
            tq.fl_nm, tq.rl_nm, tq.fr_nm, tq.rr_nm,
        )  # fmt: skip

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
            av0 = self._kv * (self._sum_lr + dist[0] + dist[1])
            aw0 = self._kw * (self._diff_rl + dist[1] - dist[0])
        else:
            dist = (0.0, 0.0)
            av0, aw0 = self._av, self._aw
        av, aw = av0, aw0
        if self._f_max > 0.0:
            av, aw, _, _ = self._coulomb(av0, aw0, self._v, self._w, self._sl, self._sr)
        av -= self._beta * self._v
        aw -= self._gamma * self._w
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


def _sign(x: float) -> int:
    return 1 if x > 0.0 else -1 if x < 0.0 else 0


def _stick_or_break(hold_n: float, f_max_n: float) -> tuple[float, int]:
    """A side at zero speed that needs ``hold_n`` to stay there: (its friction force, its direction from now
    on): it sticks (0) within ±F_max; beyond, it breaks away against the holding force, friction ±F_max
    opposing that motion."""
    if -f_max_n <= hold_n <= f_max_n:
        return hold_n, 0
    return (f_max_n, -1) if hold_n > 0.0 else (-f_max_n, 1)


def _both_at_rest(gl: float, gr: float, f_max: float, a: float, c: float) -> tuple[float, float, int, int]:
    """Both sides at zero speed (v = ω = 0) under the side drive forces gl, gr: (F_L, F_R, dir_L, dir_R).

    With f_s = g_s + F_s the side accelerations are (A f_L + C f_R, C f_L + A f_R) (module docstring); a side
    sticks (zero acceleration, |F_s| ≤ F_max) or slides (F_s = -F_max dir_s, acceleration along dir_s). The
    four cases are tried in turn; A > |C| makes exactly one consistent.
    """
    if -f_max <= gl <= f_max and -f_max <= gr <= f_max:
        return -gl, -gr, 0, 0  # both stick: friction holds the drive
    if abs(gl) > f_max:  # the left side slides along its drive, the right one sticks?
        d = _sign(gl)
        fl = -f_max * d
        hold = -gr - c * (gl + fl) / a
        if -f_max <= hold <= f_max:
            return fl, hold, d, 0
    if abs(gr) > f_max:
        d = _sign(gr)
        fr = -f_max * d
        hold = -gl - c * (gr + fr) / a
        if -f_max <= hold <= f_max:
            return hold, fr, 0, d
    for dl in (1, -1):  # both slide
        for dr in (1, -1):
            fl, fr = gl - f_max * dl, gr - f_max * dr  # the net side forces
            if (a * fl + c * fr) * dl >= 0.0 and (c * fl + a * fr) * dr >= 0.0:
                return -f_max * dl, -f_max * dr, dl, dr
    return max(-f_max, min(f_max, -gl)), max(-f_max, min(f_max, -gr)), 0, 0  # not reached (rounding)


Records = tuple["np.ndarray[Any, np.dtype[np.float64]]", ...]


def advance_plants(plants: Sequence[Plant], n: int, h: float) -> Records:
    """``Plant.advance_n(n, h, record=True)`` for every plant, the records as four arrays of shape
    (len(plants), n): head point x, y, cos θ, sin θ after every sub-step (the simulator's physics).

    The plants for which :meth:`Plant.closed_form` holds (frictionless, no drag, no disturbance: the shipped
    scenarios) are integrated together, vectorised over plants and sub-steps, with the very operations of
    ``advance_n`` in the same order, so that the result is the same to the last bit: with e^(-βh) = 1,
    v_(k+1) = v_k + a_v h and ω_(k+1) = ω_k + a_ω h are running sums (``np.add.accumulate`` adds in
    sequence, like the loop), θ_(k+1) = (θ_k + ω_k h) + a_ω h²/2 a running sum over the interleaved terms,
    and x, y and the wheel angles running sums of their per-step increments (Simpson's rule on the exact
    v(t), θ(t), as in ``advance_n``; numpy's cos and sin are the C library's, as :mod:`math`'s). The other
    plants run their own ``advance_n``.
    """
    for p in plants:
        if h > p.max_step_s * (1.0 + 1e-9):
            raise ValueError(f"sub-step {h} s exceeds the physics step {p.max_step_s} s")
    fast = [k for k, p in enumerate(plants) if p.closed_form(h)]
    if len(fast) < len(plants) or n == 0:
        out = tuple(np.empty((len(plants), n)) for _ in range(4))
        slow = set(range(len(plants))) - set(fast)
        for k in sorted(slow):
            for arr, lst in zip(out, plants[k].advance_n(n, h, record=True), strict=True):
                arr[k] = lst
        if fast and n:
            recs = advance_plants([plants[k] for k in fast], n, h)
            for arr, block in zip(out, recs, strict=True):
                arr[fast] = block
        return out
    ps = list(plants)
    # per plant: state, held accelerations, coefficients (the names of advance_n)
    st = np.array([(p._x, p._y, p._th, p._v, p._w, p._cos, p._sin, p._phi_l, p._phi_r) for p in ps])
    x0, y0, th0, v0, w0, c00, s00, phl0, phr0 = (st[:, c : c + 1] for c in range(9))
    co = np.array([p._coef for p in ps])
    pv1, qv1, pv2, pw1, qw1, pw2, qw2 = (co[:, c : c + 1] for c in (1, 2, 4, 6, 7, 8, 9))
    kk = np.array([(p._av, p._aw, p._inv_r, p._l_over_r, p.params.head_offset_m) for p in ps])
    av, aw, inv_r, l_r, head = (kk[:, c : c + 1] for c in range(5))
    cvm, cv1, cw1, cthm, cth1 = av * pv2, av * pv1, aw * pw1, aw * qw2, aw * qw1
    csv = av * (qv1 * inv_r)
    m = len(ps)
    acc = np.add.accumulate
    # v_k, ω_k for k = 0..n: v*1.0 + c = v + c, in sequence
    v = acc(np.concatenate([v0, np.broadcast_to(cv1, (m, n))], axis=1), axis=1)
    w = acc(np.concatenate([w0, np.broadcast_to(cw1, (m, n))], axis=1), axis=1)
    # θ_k: (θ + ω_k pω1) + cθ1, in sequence: a running sum over [θ0, ω_0 pω1, cθ1, ω_1 pω1, cθ1, ...]
    terms = np.empty((m, 2 * n + 1))
    terms[:, :1] = th0
    terms[:, 1::2] = w[:, :n] * pw1
    terms[:, 2::2] = cth1
    th = acc(terms, axis=1)[:, ::2]
    vs, ws, ths = v[:, :n], w[:, :n], th[:, :n]  # at the sub-steps' starts
    v1, th1 = v[:, 1:], th[:, 1:]
    vm = vs * 1.0 + cvm  # v e^(-βh/2) + ..., e^(-βh/2) = 1
    thm = ths + ws * pw2 + cthm
    c1, s1 = np.cos(th1), np.sin(th1)
    cm, sm = np.cos(thm), np.sin(thm)
    c0 = np.concatenate([c00, c1[:, :-1]], axis=1)
    s0 = np.concatenate([s00, s1[:, :-1]], axis=1)
    k6 = h / 6.0
    vmk = (4.0 * k6) * vm
    x = acc(np.concatenate([x0, k6 * (vs * c0 + v1 * c1) + vmk * cm], axis=1), axis=1)[:, 1:]
    y = acc(np.concatenate([y0, k6 * (vs * s0 + v1 * s1) + vmk * sm], axis=1), axis=1)[:, 1:]
    dv = vs * (pv1 * inv_r) + csv
    dw = (th1 - ths) * l_r
    phl = acc(np.concatenate([phl0, dv - dw], axis=1), axis=1)
    phr = acc(np.concatenate([phr0, dv + dw], axis=1), axis=1)
    last = np.stack([x[:, -1], y[:, -1], th1[:, -1], v1[:, -1], w[:, -1], c1[:, -1], s1[:, -1],
                     phl[:, -1], phr[:, -1]], axis=1).tolist()  # fmt: skip
    t_end: dict[float, float] = {}  # t + h + h ... (n times), as advance_n adds it, per start time
    for p, (px, py, pth, pv, pw, pc, psn, pl, pr) in zip(ps, last, strict=True):
        p._x, p._y, p._th, p._v, p._w, p._cos, p._sin = px, py, pth, pv, pw, pc, psn
        p._phi_l, p._phi_r = pl, pr
        t = t_end.get(p.t_s)
        if t is None:
            t = p.t_s
            for _ in range(n):
                t += h
            t_end[p.t_s] = t
        p.t_s = t
    return x + head * c1, y + head * s1, c1, s1
