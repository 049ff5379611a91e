"""Hardware components of the robot, seen by the daemon through one interface each (docs/daemon.md).

:class:`MotorBoard` is the STM32 motor board behind its serial link: configure, activate, deactivate, read
raw sensor frames, write wheel torques. The daemon never speaks the serial protocol itself.
"""

from onboard.hardware.motor_board import (
    BoardEvent,
    BoardLimits,
    BoardState,
    LinkFactory,
    McuLink,
    MotorBoard,
    fault_names,
    raw_frame,
    serial_link,
)

__all__ = [
    "BoardEvent",
    "BoardLimits",
    "BoardState",
    "LinkFactory",
    "McuLink",
    "MotorBoard",
    "fault_names",
    "raw_frame",
    "serial_link",
]
