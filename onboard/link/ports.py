"""The serial ports of this machine, and which of them is the motor board's USB-UART bridge.

    onboard --list-ports

:data:`KNOWN_BRIDGES` are the USB vendor:product IDs of the bridges the STM32 motor boards are wired
through; the robot's udev rule (rendered by ``onboard-deploy``) names the matching tty ``/dev/stm32``, and
deploy's inventory defaults to :data:`STM32_BRIDGE` (the robot's software never imports deploy, so the IDs
live here). :func:`port_lines` is pure over anything shaped like pyserial's ``ListPortInfo`` (tested with
plain values); :func:`list_ports` asks ``serial.tools.list_ports``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class UsbId:
    """A USB vendor:product pair as udev writes them (4 lower-case hex digits each), and what it is."""

    vendor: str
    product: str
    name: str

    def matches(self, vid: int | None, pid: int | None) -> bool:
        return (
            vid is not None and pid is not None and f"{vid:04x}:{pid:04x}" == f"{self.vendor}:{self.product}"
        )


STM32_BRIDGE = UsbId("0403", "6001", "FTDI FT232R, the STM32 motor board's bridge")
"""The bridge of the motor boards (deploy's inventory default, ``bridge: {vendor, product}``)."""

KNOWN_BRIDGES: tuple[UsbId, ...] = (STM32_BRIDGE,)


class PortLike(Protocol):
    """What :func:`port_lines` reads of a port (pyserial's ``ListPortInfo`` has it all)."""

    @property
    def device(self) -> str: ...
    @property
    def vid(self) -> int | None: ...
    @property
    def pid(self) -> int | None: ...
    @property
    def serial_number(self) -> str | None: ...
    @property
    def description(self) -> str: ...


@dataclass(frozen=True)
class Port:
    """One serial port, as listed (a plain value: what tests give :func:`port_lines`)."""

    device: str
    vid: int | None = None
    pid: int | None = None
    serial_number: str | None = None
    description: str = ""


def bridge_of(port: PortLike, bridges: Sequence[UsbId] = KNOWN_BRIDGES) -> UsbId | None:
    """The known bridge this port is (by its USB vendor:product), or None."""
    return next((b for b in bridges if b.matches(port.vid, port.pid)), None)


def port_lines(ports: Sequence[PortLike], bridges: Sequence[UsbId] = KNOWN_BRIDGES) -> list[str]:
    """A header, then one line per port, sorted by device: device, VID:PID, serial number, description, and
    ``<- NAME`` for a known bridge; a last line counting the bridges found. No port: one line saying so."""
    if not ports:
        return ["no serial ports found"]
    rows = [("DEVICE", "VID:PID", "SERIAL", "DESCRIPTION", "")]
    found = 0
    for p in sorted(ports, key=lambda p: p.device):
        usb = f"{p.vid:04x}:{p.pid:04x}" if p.vid is not None and p.pid is not None else "-"
        bridge = bridge_of(p, bridges)
        found += bridge is not None
        desc = p.description if p.description and p.description != "n/a" else "-"
        mark = f"<- {bridge.name}" if bridge is not None else ""
        rows.append((p.device, usb, p.serial_number or "-", desc, mark))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(r[:4], widths, strict=True)) + ("  " + r[4] if r[4] else "")
        for r in rows
    ]
    lines = [line.rstrip() for line in lines]
    known = ", ".join(f"{b.vendor}:{b.product}" for b in bridges)
    lines.append(f"{found} of {len(rows) - 1} port(s) match a known STM32 bridge ({known})")
    return lines


def list_ports() -> list[Port]:
    """This machine's serial ports (``serial.tools.list_ports.comports()``)."""
    from serial.tools import list_ports as lp

    return [
        Port(i.device, i.vid, i.pid, i.serial_number, i.description or "")
        for i in lp.comports(include_links=False)
    ]
