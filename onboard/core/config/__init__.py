"""The fleet file as data: its schema (:mod:`.schema`, frozen dataclasses with the only defaults) and its
validation (:mod:`.validation`: plain data to a :class:`FleetConfig`, or one :class:`FleetConfigError`).

Pure: reading the file and its YAML is the shell's (:mod:`onboard.fleetfile`: ``load_fleet``,
``load_scenario``), which calls :func:`parse_fleet` on the parsed data. The reference is docs/fleet-file.md.
"""

from onboard.core.config.schema import (
    WHEELS,
    ControllerConfig,
    FailsafeConfig,
    FleetConfig,
    FunnelConfig,
    Fusion,
    LeaderConfig,
    NetworkConfig,
    Outage,
    PlantConfig,
    ProfileSegment,
    RatesConfig,
    RecordingConfig,
    RobotConfig,
    Role,
    SensorsConfig,
    SerialConfig,
    ShapeConfig,
    WiringConfig,
    ZenohConfig,
    fleet_to_data,
    format_imu_axes,
    parse_imu_axes,
)
from onboard.core.config.validation import SERIAL_BAUD_MAX, SERIAL_BAUD_MIN, FleetConfigError, parse_fleet

__all__ = [
    "SERIAL_BAUD_MAX",
    "SERIAL_BAUD_MIN",
    "WHEELS",
    "ControllerConfig",
    "FailsafeConfig",
    "FleetConfig",
    "FleetConfigError",
    "FunnelConfig",
    "Fusion",
    "LeaderConfig",
    "NetworkConfig",
    "Outage",
    "PlantConfig",
    "ProfileSegment",
    "RatesConfig",
    "RecordingConfig",
    "RobotConfig",
    "Role",
    "SensorsConfig",
    "SerialConfig",
    "ShapeConfig",
    "WiringConfig",
    "ZenohConfig",
    "fleet_to_data",
    "format_imu_axes",
    "parse_fleet",
    "parse_imu_axes",
]
