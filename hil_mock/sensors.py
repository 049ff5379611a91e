"""Sensor models of the virtual plant: four quadrature encoders and an MPU6050, driven by the true state.

``SensorSuite(cfg.sensors, vehicle, seed).sample(t_s, plant_state)`` returns what the STM32 would put in one
Telemetry frame (firmware_protocol): the MCU's µs clock (uint32, wrapping), cumulative encoder counts
(fl, rl, fr, rr; int32, wrapping) and the raw gyro and accelerometer registers (int16). Call it at the
telemetry rate with increasing t_s; between calls the MPU6050 runs at its own sample rate (the true rates and
accelerations are interpolated linearly between two calls). It takes a :class:`hil_mock.plant.PlantState` or
anything with the same fields (only t_s-independent fields are read: yaw_rad, omega_radps, wheel_angles_rad,
accel_long_mps2, accel_lat_mps2), so it is testable without the plant.

Encoders: count = floor(wheel angle · cpr / 2π) + start, forward positive on every wheel (the MCU normalises
the signs). Skid-steer turning slip ``wheel_slip`` = s: a skid-steer vehicle turns only by dragging its wheels
sideways, so its wheels' differential is larger than the yaw rate needs (an effective track 2l(1 + s) instead
of 2l). Modelled exactly from the true heading change: the left wheels turn an extra -s·l·Δθ/r, the right
ones +s·l·Δθ/r. The mean (the distance travelled) is unaffected.

MPU6050, per channel at the internal sample rate ``sample_hz`` (SMPLRT): true value + bias + white noise of
one-sided density ND (σ = ND·√(fs/2) per sample, so the output's low-frequency PSD is ND²), then the DLPF
(a first-order low-pass at the datasheet bandwidth plus a pure delay that brings the total group delay to
the datasheet delay; for DLPF 5 and 6 a first-order filter at 10 and 5 Hz would lag more than the chip, so
there the delay sets the filter: 11.9 and 8.6 Hz), then int16 quantisation at the configured full scale
(saturating). The gyro bias is
``gyro_bias_dps`` plus a random walk of ``gyro_bias_walk_dps_per_sqrt_s``; the accelerometer has a constant
``accel_bias_mg`` and reads +1 g on z at rest (specific force). The telemetry frame carries the latest sample.
Scales and the DLPF table: onboard.core.imu.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from hil_mock.plant import Plant, PlantState
from onboard.core.config import FleetConfig, SensorsConfig
from onboard.core.estimator import Calibrator, Estimator, EstimatorParams
from onboard.core.imu import GRAVITY_MPS2, ImuScale, dlpf_setting
from onboard.core.model import Pose, RawSensorFrame, RobotState, VehicleParams, WheelTorques

__all__ = ["FleetSensing", "SensorSuite", "TrueState", "kinematic_states"]

_UINT32 = 1 << 32
_INT32_HALF = 1 << 31
_NOISE_BLOCK = 6 * 2048
_N_CH = 6  # gyro x, y, z, accel x, y, z


class TrueState(Protocol):
    """What the sensors read of the true state (hil_mock.plant.PlantState has these fields)."""

    @property
    def yaw_rad(self) -> float: ...
    @property
    def omega_radps(self) -> float: ...
    @property
    def wheel_angles_rad(self) -> tuple[float, float, float, float]: ...
    @property
    def accel_long_mps2(self) -> float: ...
    @property
    def accel_lat_mps2(self) -> float: ...


def _wrap_int32(n: int) -> int:
    return ((n + _INT32_HALF) % _UINT32) - _INT32_HALF


class SensorSuite:
    """Encoders + MPU6050 of one robot, seeded (``cfg.seed`` and ``seed`` together pick the noise).

    mcu_time_start_us, encoder_count_start: the MCU clock and the counters at t_s = 0 (to exercise wraps).
    """

    def __init__(
        self,
        cfg: SensorsConfig,
        vehicle: VehicleParams,
        seed: int,
        *,
        mcu_time_start_us: int = 0,
        encoder_count_start: tuple[int, int, int, int] = (0, 0, 0, 0),
    ) -> None:
        if cfg.encoder_counts_per_rev <= 0:
            raise ValueError(f"encoder_counts_per_rev must be > 0, got {cfg.encoder_counts_per_rev}")
        dl = dlpf_setting(cfg.dlpf)
        if not 0.0 < cfg.sample_hz <= dl.gyro_output_hz:
            raise ValueError(
                f"sample_hz must be in (0, {dl.gyro_output_hz:g}] with dlpf {cfg.dlpf}, got {cfg.sample_hz}"
            )
        if not (math.isfinite(cfg.wheel_slip) and cfg.wheel_slip > -1.0):
            raise ValueError(f"wheel_slip must be finite and > -1, got {cfg.wheel_slip}")
        for name in (
            "gyro_noise_dps_per_sqrt_hz",
            "accel_noise_ug_per_sqrt_hz",
            "gyro_bias_walk_dps_per_sqrt_s",
        ):
            val = getattr(cfg, name)
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        self.cfg = cfg
        self.scale = ImuScale(cfg.gyro_full_scale_dps, cfg.accel_full_scale_g)
        self._rng = np.random.default_rng([abs(int(cfg.seed)), abs(int(seed)), 0x5E50])
        self._noise: list[float] = []
        self._noise_i = 0
        self._counts_per_rad = cfg.encoder_counts_per_rev / (2.0 * math.pi)
        self._slip_wheel_per_yaw = cfg.wheel_slip * vehicle.half_track_m / vehicle.wheel_radius_m
        self._count_start = tuple(int(c) for c in encoder_count_start)
        self._time_start_us = int(mcu_time_start_us)
        fs = cfg.sample_hz
        self._ts = 1.0 / fs
        d2r = math.pi / 180.0
        # Per channel: noise σ per sample, bias, DLPF α; gyro channels 0-2 (rad/s), accel 3-5 (m/s²).
        sg = cfg.gyro_noise_dps_per_sqrt_hz * d2r * math.sqrt(fs / 2.0)
        sa = cfg.accel_noise_ug_per_sqrt_hz * 1e-6 * GRAVITY_MPS2 * math.sqrt(fs / 2.0)
        self._sigma = [sg, sg, sg, sa, sa, sa]
        self._bias = [b * d2r for b in cfg.gyro_bias_dps] + [
            b * 1e-3 * GRAVITY_MPS2 for b in cfg.accel_bias_mg
        ]
        self._walk = cfg.gyro_bias_walk_dps_per_sqrt_s * d2r * math.sqrt(self._ts)

        # DLPF model: a first-order low-pass at the datasheet bandwidth, plus a pure delay so that the group
        # delay (1 - α)/α·Ts + delay equals the datasheet's. Where a first-order filter at that bandwidth
        # would already lag more (DLPF 5, 6: the chip's filter is of higher order), the delay wins: α is set
        # from it.
        def lowpass(bw_hz: float, delay_s: float) -> tuple[float, int]:
            a = 1.0 - math.exp(-2.0 * math.pi * bw_hz * self._ts)
            lag = (1.0 - a) / a * self._ts
            if lag > delay_s:
                return self._ts / (delay_s + self._ts), 0
            return a, round((delay_s - lag) * fs)

        ag, self._delay_g = lowpass(dl.gyro_bandwidth_hz, dl.gyro_delay_s)
        aa, self._delay_a = lowpass(dl.accel_bandwidth_hz, dl.accel_delay_s)
        self._alpha = [ag, ag, ag, aa, aa, aa]
        self._lines: list[deque[float]] = []
        self._filt = [0.0] * _N_CH
        self._out = [0.0] * _N_CH
        self._started = False
        self._k = 0  # index of the next internal sample (at k·Ts)
        self._t_prev = 0.0
        self._in_prev = (0.0, 0.0, 0.0)  # ω, a_long, a_lat at the previous call
        self._yaw0 = 0.0

    # ------------------------------------------------------------------ introspection (tests)

    @property
    def gyro_bias_radps(self) -> tuple[float, float, float]:
        """The gyro's current true bias (constant part plus the walk so far)."""
        return (self._bias[0], self._bias[1], self._bias[2])

    # ------------------------------------------------------------------ sampling

    def _normals(self, n: int) -> list[float]:
        i = self._noise_i
        if i + n > len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            i = 0
        self._noise_i = i + n
        return self._noise[i : i + n]

    def _mpu_sample(self, w: float, a_long: float, a_lat: float) -> None:
        """One internal MPU6050 sample with the true yaw rate and body accelerations."""
        truth = (0.0, 0.0, w, a_long, a_lat, GRAVITY_MPS2)
        nz = self._normals(_N_CH + 3)
        bias, sigma, alpha, filt, out, lines = (
            self._bias,
            self._sigma,
            self._alpha,
            self._filt,
            self._out,
            self._lines,
        )
        walk = self._walk
        if walk:
            bias[0] += walk * nz[6]
            bias[1] += walk * nz[7]
            bias[2] += walk * nz[8]
        for c in range(_N_CH):
            y = filt[c] + alpha[c] * (truth[c] + bias[c] + sigma[c] * nz[c] - filt[c])
            filt[c] = y
            line = lines[c]
            line.append(y)
            out[c] = line.popleft()

    def _start(self, t_s: float, w: float, a_long: float, a_lat: float) -> None:
        truth = (0.0, 0.0, w, a_long, a_lat, GRAVITY_MPS2)
        self._filt = [truth[c] + self._bias[c] for c in range(_N_CH)]
        self._out = list(self._filt)
        self._lines = [
            deque([self._filt[c]] * (self._delay_g if c < 3 else self._delay_a)) for c in range(_N_CH)
        ]
        self._k = math.floor(t_s / self._ts + 1e-9) + 1
        self._started = True

    def sample(self, t_s: float, state: TrueState) -> RawSensorFrame:
        """The telemetry content at time t_s (non-decreasing between calls) for the true ``state``."""
        w, a_long, a_lat = state.omega_radps, state.accel_long_mps2, state.accel_lat_mps2
        if not self._started:
            self._start(t_s, w, a_long, a_lat)
            self._yaw0 = state.yaw_rad
        else:
            t0 = self._t_prev
            if t_s < t0:
                raise ValueError(f"sensor time went backwards: {t_s} < {t0}")
            w0, al0, at0 = self._in_prev
            span = t_s - t0
            ts = self._ts
            while self._k * ts <= t_s + 1e-12:
                f = (self._k * ts - t0) / span if span > 0.0 else 1.0
                self._mpu_sample(w0 + f * (w - w0), al0 + f * (a_long - al0), at0 + f * (a_lat - at0))
                self._k += 1
        self._t_prev = t_s
        self._in_prev = (w, a_long, a_lat)

        extra = self._slip_wheel_per_yaw * (state.yaw_rad - self._yaw0)
        fl, rl, fr, rr = state.wheel_angles_rad
        cpr = self._counts_per_rad
        s = self._count_start
        counts = (
            _wrap_int32(math.floor((fl - extra) * cpr) + s[0]),
            _wrap_int32(math.floor((rl - extra) * cpr) + s[1]),
            _wrap_int32(math.floor((fr + extra) * cpr) + s[2]),
            _wrap_int32(math.floor((rr + extra) * cpr) + s[3]),
        )
        sc = self.scale
        out = self._out
        return RawSensorFrame(
            mcu_time_us=(self._time_start_us + round(t_s * 1e6)) % _UINT32,
            encoder_counts=counts,
            gyro_raw=(sc.gyro_to_raw(out[0]), sc.gyro_to_raw(out[1]), sc.gyro_to_raw(out[2])),
            accel_raw=(sc.accel_to_raw(out[3]), sc.accel_to_raw(out[4]), sc.accel_to_raw(out[5])),
        )


def kinematic_states(
    v_mps: Callable[[float], float],
    omega_radps: Callable[[float], float],
    duration_s: float,
    rate_hz: float,
    vehicle: VehicleParams,
    pose: Pose,
    substeps: int = 10,
) -> Iterator[PlantState]:
    """True states of a vehicle that follows (v(t), ω(t)) exactly, at ``rate_hz`` from t = 0 to duration_s.

    For testing the sensors and the estimator without the dynamics: position by the midpoint rule on
    ``substeps`` sub-steps per sample, wheel angles (v ∓ l ω)/r, accelerations by central differences.
    """
    dt = 1.0 / rate_hz
    h = dt / substeps
    x, y, th = pose.x_m, pose.y_m, pose.yaw_rad
    phl = phr = 0.0
    l_r, inv_r = vehicle.half_track_m / vehicle.wheel_radius_m, 1.0 / vehicle.wheel_radius_m
    n = round(duration_s * rate_hz)
    eps = 1e-4
    for k in range(n + 1):
        t = k * dt
        v, w = v_mps(t), omega_radps(t)
        vdot = (v_mps(t + eps) - v_mps(max(0.0, t - eps))) / (t + eps - max(0.0, t - eps))
        wdot = (omega_radps(t + eps) - omega_radps(max(0.0, t - eps))) / (t + eps - max(0.0, t - eps))
        yield PlantState(
            t, x, y, th, v, w, (phl, phl, phr, phr), vdot, v * w, wdot, WheelTorques.zero(), (0.0, 0.0)
        )
        for j in range(substeps):
            tm = t + (j + 0.5) * h
            vm, wm = v_mps(tm), omega_radps(tm)
            thm = th + 0.5 * h * wm
            x += h * vm * math.cos(thm)
            y += h * vm * math.sin(thm)
            th += h * wm
            phl += h * (vm * inv_r - wm * l_r)
            phr += h * (vm * inv_r + wm * l_r)


class FleetSensing:
    """Closes the simulator's loop on estimates (``hil-mock sim --sensors``): per robot a SensorSuite on its
    plant, a standstill calibration of ``cfg.sensors.calibration_s`` before t = 0, and an Estimator fed at
    ``cfg.rates.telemetry_hz`` (at the first physics step at or after each telemetry instant).

    The MCU clock runs from the start of the calibration. The estimator starts from the robot's initial pose
    and speed (the fleet file's), with the nominal vehicle; the plants keep their true parameters. Errors of
    the head point and the heading against the truth are tracked at every telemetry frame (:meth:`report`).
    """

    def __init__(self, cfg: FleetConfig, plants: Mapping[int, Plant]) -> None:
        self.cfg = cfg
        self.params = EstimatorParams.from_config(cfg)
        self.period_s = 1.0 / cfg.rates.telemetry_hz
        self.t_cal_s = cfg.sensors.calibration_s
        self.suites: dict[int, SensorSuite] = {}
        self.estimators: dict[int, Estimator] = {}
        self._err: dict[int, list[float]] = {}  # final |Δp|, worst |Δp|, final |Δθ|, worst |Δθ|
        h = cfg.vehicle.head_offset_m
        self._h = h
        n_cal = max(1, round(self.t_cal_s / self.period_s))
        for k, plant in plants.items():
            suite = SensorSuite(cfg.sensors, plant.params, seed=cfg.plant.seed * 1000 + k)
            still = replace(plant.state, v_mps=0.0, omega_radps=0.0, accel_long_mps2=0.0, accel_lat_mps2=0.0)
            cal = Calibrator(self.params)
            for j in range(n_cal):
                s = suite.sample(j * self.period_s, still)
                cal.add(s)
            self.suites[k] = suite
            est = Estimator(self.params, plant.pose, cal.result(), initial_v_mps=plant.v_mps)
            self.estimators[k] = est
            self._err[k] = [0.0, 0.0, 0.0, 0.0]
            self._sample(k, plant, 0.0)
        self._next_k = 1  # next telemetry instant: k · period after t = 0

    def _sample(self, k: int, plant: Plant, t_s: float) -> None:
        s = self.suites[k].sample(self.t_cal_s + t_s, plant.state)
        o = self.estimators[k].update(s)
        hx, hy = plant.head_xy()
        ep = math.hypot(o.x_m - hx, o.y_m - hy)
        eth = abs(math.remainder(o.yaw_rad - plant.pose.yaw_rad, 2.0 * math.pi))
        e = self._err[k]
        e[0], e[2] = ep, eth
        e[1], e[3] = max(e[1], ep), max(e[3], eth)

    def own_state(self, robot_id: int) -> RobotState:
        """The robot's estimate (head point; formation frame = own heading, the simulator sets its own)."""
        return self.estimators[robot_id].last.state

    def advance_n(
        self, plants: Mapping[int, Plant], n: int, h: float, t0_s: float
    ) -> dict[int, tuple[list[float], ...]]:
        """Plant.advance_n(n, h, record=True) for every plant, split at the telemetry instants in
        (t0, t0 + n h] where the sensors are sampled and the estimators updated; returns the concatenated
        records."""
        out: dict[int, tuple[list[float], ...]] = {k: ([], [], [], []) for k in plants}
        done = 0
        while done < n:
            t_next = self._next_k * self.period_s
            steps = max(1, min(n - done, math.ceil((t_next - t0_s) / h - done - 1e-9)))
            for k, p in plants.items():
                rec = p.advance_n(steps, h, record=True)
                for acc, part in zip(out[k], rec, strict=True):
                    acc.extend(part)
            done += steps
            t = t0_s + done * h
            if t >= t_next - 1e-9:
                for k, p in plants.items():
                    self._sample(k, p, t)
                self._next_k += 1
        return out

    def report(self) -> dict[str, Any]:
        """Estimator errors against the truth (head point, heading), final and worst, and its counters."""
        robots: dict[str, Any] = {}
        for k, est in self.estimators.items():
            e = self._err[k]
            c = est.counters
            robots[str(k)] = {
                "final_position_error_m": e[0],
                "worst_position_error_m": e[1],
                "final_heading_error_rad": e[2],
                "worst_heading_error_rad": e[3],
                "gyro_bias_radps": est.last.gyro_bias_radps,
                "slip": est.last.slip,
                "rejected": c.rejected,
                "gaps": c.gaps,
            }
        return {
            "fusion": self.params.fusion,
            "telemetry_hz": self.cfg.rates.telemetry_hz,
            "calibration_s": self.t_cal_s,
            "worst_position_error_m": max(r["worst_position_error_m"] for r in robots.values()),
            "worst_heading_error_rad": max(r["worst_heading_error_rad"] for r in robots.values()),
            "robots": robots,
        }
