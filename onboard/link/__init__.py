"""Serial link to the STM32 motor board (imperative shell).

``SerialLink(device, baud, on_message, ...)``: the asyncio transport (``await run()``, ``send(msg)``,
``await request(msg)``, ``counters``), reconnecting by itself when the device vanishes and comes back.
``ByteLink`` is the byte-stream interface underneath, with ``SerialByteLink`` (a tty: USB-UART, UART, or a
pseudo-terminal's slave), ``PtyByteLink`` (a pseudo-terminal's master, for MCU simulators), ``MemoryByteLink``
and ``MemoryDevice`` (in-process, for tests). The wire format is ``firmware_protocol``'s (SPEC.md).
"""

from onboard.link.bytelink import (
    ByteLink,
    LinkClosed,
    LinkError,
    LinkUnavailable,
    MemoryByteLink,
    MemoryDevice,
    PolledReads,
    PtyByteLink,
    SerialByteLink,
    configure_raw,
)
from onboard.link.serial_link import LinkCounters, SerialLink

__all__ = [
    "ByteLink",
    "LinkClosed",
    "LinkCounters",
    "LinkError",
    "LinkUnavailable",
    "MemoryByteLink",
    "MemoryDevice",
    "PolledReads",
    "PtyByteLink",
    "SerialByteLink",
    "SerialLink",
    "configure_raw",
]
