"""onboard.link.ports: listing the serial ports and marking the motor board's bridge (pure over
ListPortInfo-like values), and ``onboard --list-ports``."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from onboard.link import ports
from onboard.link.ports import KNOWN_BRIDGES, STM32_BRIDGE, Port, UsbId, bridge_of, port_lines


@dataclass
class FakeListPortInfo:
    """The attributes of pyserial's ListPortInfo that the listing reads (and one it must not need)."""

    device: str
    vid: int | None
    pid: int | None
    serial_number: str | None
    description: str
    hwid: str = "n/a"


FTDI = FakeListPortInfo("/dev/ttyUSB1", 0x0403, 0x6001, "A10K0002", "FT232R USB UART")
OTHER_USB = FakeListPortInfo("/dev/ttyACM0", 0x2341, 0x0043, None, "Arduino Uno")
UART = FakeListPortInfo("/dev/ttyTHS1", None, None, None, "n/a")


def test_the_bridge_is_matched_by_vendor_and_product_only() -> None:
    assert bridge_of(FTDI) is STM32_BRIDGE
    assert bridge_of(OTHER_USB) is None
    assert bridge_of(UART) is None
    same_vendor = FakeListPortInfo("/dev/ttyUSB2", 0x0403, 0x6015, None, "FT231X")
    assert bridge_of(same_vendor) is None
    assert bridge_of(OTHER_USB, [UsbId("2341", "0043", "an Uno")]) is not None


def test_lines_name_each_port_with_its_ids_and_mark_the_bridge() -> None:
    lines = port_lines([UART, FTDI, OTHER_USB])
    header, acm, ths, usb, total = lines  # sorted by device
    assert header.split() == ["DEVICE", "VID:PID", "SERIAL", "DESCRIPTION"]
    assert acm.split()[:3] == ["/dev/ttyACM0", "2341:0043", "-"] and "<-" not in acm
    assert usb.split()[:4] == ["/dev/ttyUSB1", "0403:6001", "A10K0002", "FT232R"]
    assert usb.endswith(f"<- {STM32_BRIDGE.name}")
    assert ths.split() == ["/dev/ttyTHS1", "-", "-", "-"]
    assert total == "1 of 3 port(s) match a known STM32 bridge (0403:6001)"
    # the columns line up: every VID:PID starts where the header's does
    col = header.index("VID:PID")
    assert all(line[col:].split()[0] in ("2341:0043", "0403:6001", "-") for line in (acm, usb, ths))


def test_no_port_is_one_line() -> None:
    assert port_lines([]) == ["no serial ports found"]


def test_deploy_inventory_defaults_to_a_known_bridge() -> None:
    # the udev rule that names /dev/stm32 defaults to the inventory's bridge: it must be one onboard knows
    from deploy.inventory import Bridge

    b = Bridge()
    assert any(k.matches(int(b.vendor, 16), int(b.product, 16)) for k in KNOWN_BRIDGES)


def test_list_ports_flag_prints_the_listing_and_exits_0(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from onboard.cli import main

    monkeypatch.setattr(ports, "list_ports", lambda: [Port(FTDI.device, 0x0403, 0x6001, "A1", "FT232R")])
    assert main(["--list-ports"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].startswith("/dev/ttyUSB1") and out[1].endswith(STM32_BRIDGE.name)
    assert out[-1].startswith("1 of 1 port(s)")


def test_list_ports_reads_pyserial() -> None:
    # whatever this machine has: every entry is a Port with a device path
    listed = ports.list_ports()
    assert all(isinstance(p, Port) and p.device.startswith("/") for p in listed)
    assert len(port_lines(listed)) == (len(listed) + 2 if listed else 1)
