"""The heading fusions: how the gyro's and the encoders' headings become one, behind :class:`HeadingFusion`.

The odometry (:mod:`.odometry`) integrates both sensors' headings every accepted frame: θ_g (the gyro's
trapezoid on the calibrated rate; it drifts with the residual bias) and θ_e (the encoders' geometric track;
it is wrong in every turn by the skid-steer slip). A fusion turns them into the fused heading θ̂, yaw rate ω̂
and tracked bias β̂; ``sensors.fusion`` picks one by name from :data:`FUSIONS` (the choice is measured in
docs/sensing.md):

- ``kalman`` (default, :class:`KalmanHeading`): a 4-state linear Kalman filter on the two headings' errors,
  x = [B, β, S, s]: B = θ_g - θ (the gyro heading's accumulated bias error), β = the gyro's residual bias
  (random walk), S = θ_e - θ (the encoder heading's slip error) and s = the skid-steer slip (S grows by s
  times the turn). The measurement, every ``kalman_update_s``, is z = θ_g - θ_e = B - S; the true heading
  cancels. Straight driving and standstill observe β; turns observe s. θ̂ = θ_g - B̂, ω̂ = gyro - β̂.
- ``complementary`` (:class:`ComplementaryHeading`): re-estimates β from the drift of z over 1 s windows in
  which the gyro says the robot did not turn (a fixed-gain first-order filter).
- ``encoders`` and ``gyro`` (:class:`EncoderHeading`, :class:`GyroHeading`): the single-sensor baselines.

Adding a fusion is its class here (constructed from the :class:`.params.EstimatorParams` and the
:class:`.calibration.CalibrationResult`, with the methods of :class:`HeadingFusion`), its name in
the fleet file's schema (``onboard.core.config.Fusion``), and one entry of :data:`FUSIONS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Protocol

from onboard.core.estimator.calibration import CalibrationResult
from onboard.core.estimator.params import EstimatorParams, Fusion

__all__ = [
    "FUSIONS",
    "ComplementaryHeading",
    "EncoderHeading",
    "GyroHeading",
    "HeadingFusion",
    "KalmanHeading",
    "heading_fusion",
]


class HeadingFusion(Protocol):
    """What the estimator asks of a heading fusion: its slip estimate, and one fused heading per frame."""

    @property
    def slip(self) -> float:
        """The estimated skid-steer slip s: the encoders' differential turns 1 + s times the true turn (0.0
        for a fusion that does not estimate it). The odometry divides the encoders' yaw increment by 1 + s
        where it stands in for the gyro's (long gaps, saturation)."""
        ...

    def fuse(
        self,
        dt_us: int,
        dt_s: float,
        g_rate: float,
        d_th_g: float,
        d_th_e: float,
        th_g: float,
        th_e: float,
        fallback: bool,
        /,
    ) -> tuple[float, float, float]:
        """One accepted frame, dt_us (= dt_s) after the previous one: the calibrated gyro rate g_rate, the
        increments of the gyro and the encoder headings and the headings θ_g, θ_e after them; fallback: the
        gyro's increment came from the encoders. Returns (θ̂, ω̂, β̂): the fused heading and yaw rate and the
        tracked yaw-rate bias (on top of the calibrated one)."""
        ...


class KalmanHeading:
    """``kalman``: the 4-state filter x = [B, β, S, s] on the errors of θ_g and θ_e (module docstring)."""

    def __init__(self, params: EstimatorParams, calibration: CalibrationResult) -> None:
        p = params
        self.params = params
        nd = p.gyro_noise_radps_per_sqrt_hz
        t_cal = max(calibration.duration_s, 1e-3)
        lsb = p.scale.gyro_radps_per_lsb
        # x = [B, β, S, s], P symmetric (10 entries).
        self._x = [0.0, 0.0, 0.0, 0.0]
        self._P = {
            "BB": 0.0, "Bb": 0.0, "BS": 0.0, "Bs": 0.0,
            "bb": nd * nd / (2.0 * t_cal) + lsb * lsb / (12.0 * max(calibration.n_samples, 1)),
            "bS": 0.0, "bs": 0.0, "SS": 0.0, "Ss": 0.0, "ss": p.tuning.slip_prior ** 2,
        }  # fmt: skip
        self._q_arw = nd * nd / 2.0  # heading variance per second from white rate noise
        self._q_walk = p.gyro_bias_walk_radps_per_sqrt_s**2
        # θ_e's quantisation: within ±1 count of one side over 2l (each side is the mean of two floors).
        rad_per_count = 2.0 * math.pi / p.counts_per_rev
        q_th = p.wheel_radius_m * rad_per_count / (2.0 * p.half_track_m)
        self._r_quant = q_th * q_th / 3.0
        self._k_dt = self._k_u = self._k_au = self._k_qB = 0.0  # accumulated since the last update
        self._turn_gate = p.tuning.turn_gate_radps  # read on every frame: kept as plain attributes
        self._slip_prior = p.tuning.slip_prior
        self._update_s = p.tuning.kalman_update_s

    @property
    def slip(self) -> float:
        return self._x[3]

    def fuse(
        self,
        dt_us: int,
        dt_s: float,
        g_rate: float,
        d_th_g: float,
        d_th_e: float,
        th_g: float,
        th_e: float,
        fallback: bool,
        /,
    ) -> tuple[float, float, float]:
        """θ̂ = θ_g - B̂ (B̂ propagated by β̂ over the time since the last update), ω̂ = gyro - β̂."""
        self._step(dt_s, d_th_g, abs(g_rate), fallback, th_g, th_e)
        beta = self._x[1]
        return th_g - (self._x[0] + beta * self._k_dt), g_rate - beta, beta

    def _step(self, dt: float, u: float, abs_w: float, fallback: bool, th_g: float, th_e: float) -> None:
        """Accumulate one frame (dt, the gyro's yaw increment u); every ``kalman_update_s`` predict
        x = [B, β, S, s] over the accumulated interval and update with z = θ_g - θ_e.

        S grows by s times the turn, the turn being the gyro's increment where the gyro says the robot turns
        (|ω| ≥ turn_gate_radps) and 0 elsewhere. Three traps met on the way (docs/sensing.md): the gyro's
        increment everywhere contains the bias drift itself, and s = -1 then explains any drift (on a 470 s
        simulation the filter did worse than the gyro alone); the encoders' increment carries their
        quantisation, a slow sawtooth of ±1 count (1.6 mrad of yaw here) that correlates with z and biased s;
        and a per-frame update takes that sawtooth for a yaw rate. Hence the gate and the decimated update.
        """
        self._k_dt += dt
        if abs_w >= self._turn_gate:
            self._k_u += u
            self._k_au += abs(u)
        if fallback:  # the increment came from the encoders: the gyro heading inherits their slip uncertainty
            self._k_qB += (self._slip_prior * u) ** 2
        if self._k_dt < self._update_s:
            return
        p = self.params
        dt, u, au = self._k_dt, self._k_u, self._k_au
        P = self._P
        x = self._x
        bb, Bb, Bs, bS, bs = P["bb"], P["Bb"], P["Bs"], P["bS"], P["bs"]
        Ss, ss = P["Ss"], P["ss"]
        # P' = F P Fᵀ + Q with F = [[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, u], [0, 0, 0, 1]] (frames compose
        # additively in dt and u; their Q add up).
        P["BB"] = P["BB"] + 2.0 * dt * Bb + dt * dt * bb + self._q_arw * dt + self._k_qB
        P["BS"] = P["BS"] + u * Bs + dt * (bS + u * bs)
        P["Bb"] = Bb + dt * bb
        P["Bs"] = Bs + dt * bs
        P["bS"] = bS + u * bs
        P["bb"] = bb + self._q_walk * dt
        P["SS"] = P["SS"] + 2.0 * u * Ss + u * u * ss + (p.tuning.slip_random * au) ** 2
        P["Ss"] = Ss + u * ss
        P["ss"] = ss + p.tuning.slip_change**2 * au
        x[0] += dt * x[1]
        x[2] += u * x[3]
        self._k_dt = self._k_u = self._k_au = self._k_qB = 0.0
        if au > p.tuning.update_gate_radps * dt:
            # Turning: z = B - S cannot tell the bias from the slip, and in a long turn the filter walked
            # off along that direction (1.3 rad in 470 s with a 10x bias walk, against 0.15-0.42 for the
            # gyro alone). Predict only; the turn's z is used when the robot drives straight again.
            return
        # Update with H = [1, 0, -1, 0].
        lag = abs_w * p.gyro_delay_s
        r = self._r_quant + lag * lag
        hB = P["BB"] - P["BS"]
        hb = P["Bb"] - P["bS"]
        hS = P["BS"] - P["SS"]
        hs = P["Bs"] - P["Ss"]
        s_inn = hB - hS + r
        y = (th_g - th_e) - (x[0] - x[2])
        kB, kb, kS, ks = hB / s_inn, hb / s_inn, hS / s_inn, hs / s_inn
        x[0] += kB * y
        x[1] += kb * y
        x[2] += kS * y
        x[3] += ks * y
        P["BB"] -= kB * hB
        P["Bb"] -= kB * hb
        P["BS"] -= kB * hS
        P["Bs"] -= kB * hs
        P["bb"] -= kb * hb
        P["bS"] -= kb * hS
        P["bs"] -= kb * hs
        P["SS"] -= kS * hS
        P["Ss"] -= kS * hs
        P["ss"] -= ks * hs
        # Projection onto the physical range: a skid-steer's encoders over-count turns (s >= 0, a little
        # below for a track slightly wider than nominal). Without it, in an endless turn s and β drift
        # together along the direction the turn cannot observe.
        if not p.tuning.slip_min <= x[3] <= p.tuning.slip_max:
            x[3] = min(max(x[3], p.tuning.slip_min), p.tuning.slip_max)


class ComplementaryHeading:
    """``complementary``: β̂ from the drift of θ_g - θ_e over windows without turning; ∫β̂ corrects θ_g."""

    def __init__(self, params: EstimatorParams, calibration: CalibrationResult) -> None:
        self.params = params
        self._cb = 0.0  # β̂
        self._cB = 0.0  # ∫β̂ dt
        self._cw_t = 0
        self._cw_z0 = 0.0
        self._cw_maxg = 0.0

    @property
    def slip(self) -> float:
        return 0.0

    def fuse(
        self,
        dt_us: int,
        dt_s: float,
        g_rate: float,
        d_th_g: float,
        d_th_e: float,
        th_g: float,
        th_e: float,
        fallback: bool,
        /,
    ) -> tuple[float, float, float]:
        """θ̂ = θ_g - ∫β̂ dt, ω̂ = gyro - β̂; β̂ moves at the end of each window without turning."""
        p = self.params
        self._cB += self._cb * dt_us * 1e-6
        self._cw_t += dt_us
        self._cw_maxg = max(self._cw_maxg, abs(g_rate - self._cb))
        if self._cw_t >= p.tuning.complementary_window_s * 1e6:
            z = th_g - th_e
            w_s = self._cw_t * 1e-6
            if self._cw_maxg < p.tuning.complementary_gate_radps:
                beta_meas = (z - self._cw_z0) / w_s
                self._cb += min(1.0, w_s / p.tuning.complementary_tau_s) * (beta_meas - self._cb)
            self._cw_t = 0
            self._cw_z0 = z
            self._cw_maxg = 0.0
        return th_g - self._cB, g_rate - self._cb, self._cb


class GyroHeading:
    """``gyro``: the gyro alone (calibrated bias only): θ̂ = θ_g, ω̂ = gyro."""

    def __init__(self, params: EstimatorParams, calibration: CalibrationResult) -> None:
        pass

    @property
    def slip(self) -> float:
        return 0.0

    def fuse(
        self,
        dt_us: int,
        dt_s: float,
        g_rate: float,
        d_th_g: float,
        d_th_e: float,
        th_g: float,
        th_e: float,
        fallback: bool,
        /,
    ) -> tuple[float, float, float]:
        return th_g, g_rate, 0.0


class EncoderHeading:
    """``encoders``: the encoders alone: θ̂ = θ_e, ω̂ = its increment over the frame's time."""

    def __init__(self, params: EstimatorParams, calibration: CalibrationResult) -> None:
        pass

    @property
    def slip(self) -> float:
        return 0.0

    def fuse(
        self,
        dt_us: int,
        dt_s: float,
        g_rate: float,
        d_th_g: float,
        d_th_e: float,
        th_g: float,
        th_e: float,
        fallback: bool,
        /,
    ) -> tuple[float, float, float]:
        return th_e, d_th_e / dt_s, 0.0


FUSIONS: Mapping[Fusion, Callable[[EstimatorParams, CalibrationResult], HeadingFusion]] = MappingProxyType(
    {
        "kalman": KalmanHeading,
        "complementary": ComplementaryHeading,
        "encoders": EncoderHeading,
        "gyro": GyroHeading,
    }
)
"""Each ``sensors.fusion`` name's class (read-only; the names are the schema's ``Fusion``)."""


def heading_fusion(params: EstimatorParams, calibration: CalibrationResult) -> HeadingFusion:
    """A new fusion of the kind ``params.fusion`` names; ValueError naming the known ones if none is."""
    make = FUSIONS.get(params.fusion)
    if make is None:
        raise ValueError(
            f"sensors.fusion: unknown heading fusion {params.fusion!r}; known: {', '.join(FUSIONS)}"
        )
    return make(params, calibration)
