"""The inventory: which host each robot of the fleet is, how its STM32 is attached, the router host and the
time source. :func:`load_inventory` reads the YAML and :func:`parse_inventory` checks it against the fleet
file (every robot has a host, and no other); the format is in :mod:`deploy.provision` and docs/deploy.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from deploy.systemd_versions import BASELINE
from onboard.core.config import FleetConfig
from onboard.link.ports import STM32_BRIDGE

# The install prefix on the hosts (venv, uv, Python); the unit files in systemd/ name this one.
DEFAULT_PREFIX = "/opt/onboard"
FTDI_VENDOR = "0403"
ARCHITECTURES = ("aarch64", "x86_64")
"""What ``uname -m`` says on the hosts: the robots' Jetsons (aarch64), the edge server (x86_64)."""
ROBOT_ARCH, ROUTER_ARCH = "aarch64", "x86_64"


class InventoryError(ValueError):
    """An inventory that does not describe the fleet's hosts; the message names the field."""


@dataclass(frozen=True)
class Bridge:
    """How the STM32 is attached: a USB-UART bridge (vendor/product/serial) or a Jetson UART (``ttyTHS1``)."""

    vendor: str = STM32_BRIDGE.vendor  # the robot's software knows the bridge IDs (onboard --list-ports)
    product: str = STM32_BRIDGE.product
    serial: str | None = None
    uart: str | None = None


@dataclass(frozen=True)
class RobotHost:
    id: int
    host: str
    user: str
    bridge: Bridge
    arch: str = ROBOT_ARCH
    systemd: int | None = None  # None: probed over ssh (systemctl --version) before rendering


@dataclass(frozen=True)
class RouterHost:
    host: str | None
    user: str
    address: str
    port: int = 7447
    arch: str = ROUTER_ARCH
    systemd: int | None = None  # None: probed over ssh, or BASELINE without a host


@dataclass(frozen=True)
class Inventory:
    robots: dict[int, RobotHost]
    router: RouterHost
    time_source: str
    time_upstream: tuple[str, ...] = ("pool.ntp.org",)
    time_allow: tuple[str, ...] = ("all",)
    python: str = "3.11"
    prefix: str = DEFAULT_PREFIX
    realtime: bool = False


def _mapping(value: object, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InventoryError(f"{where}: expected a mapping, got {type(value).__name__}")
    return value


def _str(value: object, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, (str, int)) or str(value) == "":
        raise InventoryError(f"{where}: expected a non-empty string, got {value!r}")
    return str(value)


def _hex4(value: object, where: str) -> str:
    s = _str(value, where).lower()
    if len(s) != 4 or any(c not in "0123456789abcdef" for c in s):
        raise InventoryError(f'{where}: expected 4 hex digits (a USB id, e.g. "0403"), got {value!r}')
    return s


def _arch(value: object, where: str) -> str:
    if value not in ARCHITECTURES:
        raise InventoryError(f"{where}: expected one of {', '.join(ARCHITECTURES)} (uname -m), got {value!r}")
    return str(value)


def _systemd(value: object, where: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < BASELINE:
        raise InventoryError(
            f"{where}: expected the host's systemd version, an integer >= {BASELINE} (the first number "
            f"`systemctl --version` prints), got {value!r}"
        )
    return value


def _bridge(data: dict[str, Any], base: Bridge, where: str) -> Bridge:
    unknown = set(data) - {"vendor", "product", "serial", "uart"}
    if unknown:
        raise InventoryError(f"{where}: unknown key(s) {sorted(unknown)} (vendor, product, serial, uart)")
    uart = data.get("uart", base.uart)
    if uart is not None and (not isinstance(uart, str) or "/" in uart or not uart):
        raise InventoryError(f"{where}.uart: expected a device name like ttyTHS1, got {uart!r}")
    serial = data.get("serial", base.serial)
    return Bridge(
        vendor=_hex4(data.get("vendor", base.vendor), f"{where}.vendor"),
        product=_hex4(data.get("product", base.product), f"{where}.product"),
        serial=None if serial is None else _str(serial, f"{where}.serial"),
        uart=uart,
    )


def parse_inventory(data: object, fleet: FleetConfig, source: str = "<inventory>") -> Inventory:
    """Validate the inventory against the fleet: every robot of the fleet has a host, and no other."""
    try:
        top = _mapping(data, "inventory")
        known = {"ssh_user", "python", "prefix", "realtime", "bridge", "systemd", "router", "time", "robots"}
        unknown = set(top) - known
        if unknown:
            raise InventoryError(f"unknown key(s) {sorted(unknown)} (expected some of {sorted(known)})")
        user = _str(top.get("ssh_user", "root"), "ssh_user")
        base = _bridge(_mapping(top.get("bridge"), "bridge"), Bridge(), "bridge")
        fleet_systemd = _systemd(top.get("systemd"), "systemd")
        robots_raw = _mapping(top.get("robots"), "robots")
        robots: dict[int, RobotHost] = {}
        for key, entry in robots_raw.items():
            where = f"robots.{key}"
            try:
                rid = int(key)
            except (TypeError, ValueError):
                raise InventoryError(f"{where}: robot ids are integers, got {key!r}") from None
            if isinstance(entry, (str, int)) and not isinstance(entry, bool):
                entry = {"host": entry}
            e = _mapping(entry, where)
            unknown = set(e) - {"host", "user", "bridge", "arch", "systemd"}
            if unknown:
                raise InventoryError(
                    f"{where}: unknown key(s) {sorted(unknown)} (host, user, bridge, arch, systemd)"
                )
            robots[rid] = RobotHost(
                id=rid,
                host=_str(e.get("host"), f"{where}.host"),
                user=_str(e.get("user", user), f"{where}.user"),
                bridge=_bridge(_mapping(e.get("bridge"), f"{where}.bridge"), base, f"{where}.bridge"),
                arch=_arch(e.get("arch", ROBOT_ARCH), f"{where}.arch"),
                systemd=_systemd(e.get("systemd", fleet_systemd), f"{where}.systemd"),
            )
        ids = {r.id for r in fleet.robots}
        if set(robots) != ids:
            missing, extra = sorted(ids - set(robots)), sorted(set(robots) - ids)
            raise InventoryError(
                f"robots: the fleet {fleet.name!r} has robots {sorted(ids)}"
                + (f"; missing {missing}" if missing else "")
                + (f"; not in the fleet {extra}" if extra else "")
            )
        r = _mapping(top.get("router"), "router")
        unknown = set(r) - {"host", "user", "address", "port", "arch", "systemd"}
        if unknown:
            raise InventoryError(
                f"router: unknown key(s) {sorted(unknown)} (host, user, address, port, arch, systemd)"
            )
        rhost = None if r.get("host") is None else _str(r["host"], "router.host")
        address = _str(r.get("address", rhost), "router.address") if (r.get("address") or rhost) else None
        if address is None:
            raise InventoryError("router.address: the name or IP address the robots dial is required")
        port = r.get("port", 7447)
        if not isinstance(port, int) or isinstance(port, bool) or not 0 < port < 65536:
            raise InventoryError(f"router.port: expected a TCP port, got {port!r}")
        router = RouterHost(
            host=rhost,
            user=_str(r.get("user", user), "router.user"),
            address=address,
            port=port,
            arch=_arch(r.get("arch", ROUTER_ARCH), "router.arch"),
            systemd=_systemd(r.get("systemd"), "router.systemd"),
        )
        t = _mapping(top.get("time"), "time")
        unknown = set(t) - {"source", "upstream", "allow"}
        if unknown:
            raise InventoryError(f"time: unknown key(s) {sorted(unknown)} (source, upstream, allow)")

        def strings(key: str, default: tuple[str, ...]) -> tuple[str, ...]:
            v = t.get(key, list(default))
            if not isinstance(v, list) or not v:
                raise InventoryError(f"time.{key}: expected a non-empty list of strings, got {v!r}")
            return tuple(_str(x, f"time.{key}") for x in v)

        realtime = top.get("realtime", False)
        if not isinstance(realtime, bool):
            raise InventoryError(f"realtime: expected true or false, got {realtime!r}")
        prefix = _str(top.get("prefix", DEFAULT_PREFIX), "prefix")
        if not prefix.startswith("/"):
            raise InventoryError(f"prefix: expected an absolute path, got {prefix!r}")
        return Inventory(
            robots=dict(sorted(robots.items())),
            router=router,
            time_source=_str(t.get("source", address), "time.source"),
            time_upstream=strings("upstream", ("pool.ntp.org",)),
            time_allow=strings("allow", ("all",)),
            python=_str(top.get("python", "3.11"), "python"),
            prefix=prefix.rstrip("/") or "/",
            realtime=realtime,
        )
    except InventoryError as e:
        raise InventoryError(f"{source}: {e}") from None


def load_inventory(path: str | Path, fleet: FleetConfig) -> Inventory:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise InventoryError(f"{p}: cannot read the inventory: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise InventoryError(f"{p}: YAML error: {' '.join(str(e).split())}") from None
    return parse_inventory(data, fleet, str(p))


def with_systemd_versions(inv: Inventory, probe: Callable[[str, str], int]) -> Inventory:
    """The inventory with every host's systemd version known: those it does not give are asked of the host
    with ``probe(user@host, field)`` (``systemctl --version`` over ssh: :func:`deploy.remote.probe_systemd`);
    a router without an ssh host (managed by hand) gets :data:`deploy.systemd_versions.BASELINE`'s units."""
    robots = {
        rid: rh
        if rh.systemd is not None
        else replace(rh, systemd=probe(f"{rh.user}@{rh.host}", f"robots.{rid}.systemd"))
        for rid, rh in inv.robots.items()
    }
    r = inv.router
    if r.systemd is None:
        r = replace(r, systemd=BASELINE if r.host is None else probe(f"{r.user}@{r.host}", "router.systemd"))
    return replace(inv, robots=robots, router=r)
