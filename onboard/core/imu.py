"""MPU6050 register scales and filter tables: the one place where raw LSB become SI units.

Shared by the sensor model of the virtual plant (hil_mock.sensors: SI -> raw) and the estimator
(onboard.core.estimator: raw -> SI), so both sides always agree on the scaling.

Numbers from the MPU-6000/6050 product specification (rev. 3.4) and register map (rev. 4.2):

- GYRO_CONFIG FS_SEL: ±250/500/1000/2000 °/s at 131/65.5/32.8/16.4 LSB per °/s.
- ACCEL_CONFIG AFS_SEL: ±2/4/8/16 g at 16384/8192/4096/2048 LSB per g.
- CONFIG DLPF_CFG 0..6: bandwidth and delay of the accelerometer and the gyro, and the gyro output
  rate (8 kHz with DLPF_CFG 0, else 1 kHz). The sample rate is that rate / (1 + SMPLRT_DIV).

Axes: body frame x forward, y left, z up (the board mounted flat at the centroid). The gyro's z axis is the
yaw rate; the accelerometer measures specific force, so at rest on level ground it reads +1 g on z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "ACCEL_LSB_PER_G",
    "DLPF",
    "GRAVITY_MPS2",
    "GYRO_LSB_PER_DPS",
    "INT16_MAX",
    "INT16_MIN",
    "DlpfSetting",
    "ImuScale",
    "clamp_int16",
    "dlpf_setting",
]

GRAVITY_MPS2 = 9.80665
INT16_MIN = -32768
INT16_MAX = 32767

GYRO_LSB_PER_DPS: dict[int, float] = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
ACCEL_LSB_PER_G: dict[int, float] = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}


@dataclass(frozen=True)
class DlpfSetting:
    """One DLPF_CFG row: bandwidths (Hz) and delays (s) of accelerometer and gyro, gyro output rate (Hz)."""

    accel_bandwidth_hz: float
    accel_delay_s: float
    gyro_bandwidth_hz: float
    gyro_delay_s: float
    gyro_output_hz: float


DLPF: dict[int, DlpfSetting] = {
    0: DlpfSetting(260.0, 0.0, 256.0, 0.98e-3, 8000.0),
    1: DlpfSetting(184.0, 2.0e-3, 188.0, 1.9e-3, 1000.0),
    2: DlpfSetting(94.0, 3.0e-3, 98.0, 2.8e-3, 1000.0),
    3: DlpfSetting(44.0, 4.9e-3, 42.0, 4.8e-3, 1000.0),
    4: DlpfSetting(21.0, 8.5e-3, 20.0, 8.3e-3, 1000.0),
    5: DlpfSetting(10.0, 13.8e-3, 10.0, 13.4e-3, 1000.0),
    6: DlpfSetting(5.0, 19.0e-3, 5.0, 18.6e-3, 1000.0),
}


def clamp_int16(x: float) -> int:
    """Round to the nearest LSB and saturate like the MPU6050's output registers."""
    if x != x:  # NaN: the model never produces it; keep the register well-defined anyway
        return 0
    if x >= INT16_MAX:
        return INT16_MAX
    if x <= INT16_MIN:
        return INT16_MIN
    return round(x)


@dataclass(frozen=True)
class ImuScale:
    """The configured full scales and their conversions (gyro in rad/s, accelerometer in m/s²)."""

    gyro_full_scale_dps: int
    accel_full_scale_g: int

    def __post_init__(self) -> None:
        if self.gyro_full_scale_dps not in GYRO_LSB_PER_DPS:
            raise ValueError(
                f"gyro full scale must be one of {sorted(GYRO_LSB_PER_DPS)} °/s, "
                f"got {self.gyro_full_scale_dps}"
            )
        if self.accel_full_scale_g not in ACCEL_LSB_PER_G:
            raise ValueError(
                f"accel full scale must be one of {sorted(ACCEL_LSB_PER_G)} g, got {self.accel_full_scale_g}"
            )

    @property
    def gyro_lsb_per_radps(self) -> float:
        return GYRO_LSB_PER_DPS[self.gyro_full_scale_dps] * (180.0 / math.pi)

    @property
    def gyro_radps_per_lsb(self) -> float:
        return 1.0 / self.gyro_lsb_per_radps

    @property
    def accel_lsb_per_mps2(self) -> float:
        return ACCEL_LSB_PER_G[self.accel_full_scale_g] / GRAVITY_MPS2

    @property
    def accel_mps2_per_lsb(self) -> float:
        return 1.0 / self.accel_lsb_per_mps2

    def gyro_to_raw(self, radps: float) -> int:
        return clamp_int16(radps * self.gyro_lsb_per_radps)

    def accel_to_raw(self, mps2: float) -> int:
        return clamp_int16(mps2 * self.accel_lsb_per_mps2)

    def gyro_from_raw(self, raw: int) -> float:
        return raw * self.gyro_radps_per_lsb

    def accel_from_raw(self, raw: int) -> float:
        return raw * self.accel_mps2_per_lsb


def dlpf_setting(dlpf: int) -> DlpfSetting:
    """The DLPF_CFG row, or ValueError naming the valid settings (7 is reserved)."""
    try:
        return DLPF[dlpf]
    except KeyError:
        raise ValueError(f"dlpf must be one of {sorted(DLPF)}, got {dlpf}") from None
