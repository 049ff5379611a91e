"""``onboard-deploy``: from the fleet file and an inventory to running robots.

    onboard-deploy render  --fleet FLEET --inventory INV.yaml --pki DIR --root DIR [--dry-run]
    onboard-deploy install --fleet FLEET --inventory INV.yaml --pki DIR --root DIR [--dry-run]
                           [--only NAME ...] [--wheel FILE] [--uv FILE] [--wheelhouse DIR]

``render`` writes, under ``--root``, one staging tree per host, laid out like that host's filesystem:
``<root>/robot-<id>/...`` for each robot, ``<root>/router/...`` for the router host, and ``<root>/operator/``
(the ground station's Zenoh client configuration). A robot's tree holds ``/etc/onboard/`` (the fleet file, its
identity ``robot.env``, its Zenoh client configuration, the CA and its own certificate and key), the udev rule
naming its STM32 bridge ``/dev/stm32``, chrony's configuration pointing at the fleet's time source, the
systemd units and their enablement links, and ``/opt/onboard/deploy/`` (the manifest of owners and modes, the
host's settings and ``bootstrap.sh``, which installs all of it as root). Rendering is idempotent: a file is
only written when its content, mode or link target differs; ``--dry-run`` prints what would change and writes
nothing.

``install`` renders, builds the project's wheel, then for each host: ``rsync`` its tree (and the wheel) to
``/tmp/onboard-stage/`` and runs ``bootstrap.sh`` over ``ssh`` with sudo. bootstrap.sh creates the ``onboard``
user (group dialout), installs chrony if missing, a uv-managed Python (3.11 by default; stock JetPack 4 has
3.6) and the project in its own virtual environment ``/opt/onboard/venv``, copies the files, reloads udev,
chrony and systemd, enables the units and (re)starts what changed. With ``--dry-run`` it prints the commands.

The inventory (YAML)::

    ssh_user: jetson                 # default ssh user (passwordless sudo, or root)
    python: "3.11"                   # the Python uv installs on the robots
    prefix: /opt/onboard             # install prefix (venv, uv, python)
    realtime: false                  # SCHED_FIFO drop-in for the daemon (systemd/onboard-realtime.conf)
    bridge: {vendor: "0403", product: "6001"}   # default STM32 bridge (FTDI FT232R); or {uart: ttyTHS1}
    router: {host: edge.example.net, user: ubuntu, address: edge.example.net, port: 7447}
    time: {source: edge.example.net, upstream: [pool.ntp.org], allow: [all]}
    robots:                          # robot id -> host, as a string or a mapping
      0: {host: 192.0.2.10, bridge: {serial: A10KXYZ1}}
      1: jetson-1.local

``router.host`` is the ssh target of the router host (omit it to manage the router yourself); ``address`` is
the name or IP the robots dial (it must be in the router certificate: ``onboard-certs --router-name``).
``time.source`` defaults to the router's address; the router host then serves time with chrony.
"""

from __future__ import annotations

import argparse
import importlib.resources
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from string import Template
from typing import Any

import yaml

from deploy import acl
from deploy.certs import OPERATOR_CN, ROUTER_CN, Pki, load_cert, robot_cn, san_names, signed_by
from onboard.core.config import FleetConfig, load_scenario

REPO = Path(__file__).resolve().parents[1]
UNITS_DIR = REPO / "systemd"
DEFAULT_PREFIX = "/opt/onboard"
STAGE_REMOTE = "/tmp/onboard-stage"
ETC = "/etc/onboard"
CERTS = f"{ETC}/certs"
FTDI_VENDOR = "0403"


class InventoryError(ValueError):
    """An inventory that does not describe the fleet's hosts; the message names the field."""


# --------------------------------------------------------------------------------------------- inventory


@dataclass(frozen=True)
class Bridge:
    """How the STM32 is attached: a USB-UART bridge (vendor/product/serial) or a Jetson UART (``ttyTHS1``)."""

    vendor: str = FTDI_VENDOR
    product: str = "6001"
    serial: str | None = None
    uart: str | None = None


@dataclass(frozen=True)
class RobotHost:
    id: int
    host: str
    user: str
    bridge: Bridge


@dataclass(frozen=True)
class RouterHost:
    host: str | None
    user: str
    address: str
    port: int = 7447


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
        known = {"ssh_user", "python", "prefix", "realtime", "bridge", "router", "time", "robots"}
        unknown = set(top) - known
        if unknown:
            raise InventoryError(f"unknown key(s) {sorted(unknown)} (expected some of {sorted(known)})")
        user = _str(top.get("ssh_user", "root"), "ssh_user")
        base = _bridge(_mapping(top.get("bridge"), "bridge"), Bridge(), "bridge")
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
            unknown = set(e) - {"host", "user", "bridge"}
            if unknown:
                raise InventoryError(f"{where}: unknown key(s) {sorted(unknown)} (host, user, bridge)")
            robots[rid] = RobotHost(
                id=rid,
                host=_str(e.get("host"), f"{where}.host"),
                user=_str(e.get("user", user), f"{where}.user"),
                bridge=_bridge(_mapping(e.get("bridge"), f"{where}.bridge"), base, f"{where}.bridge"),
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
        unknown = set(r) - {"host", "user", "address", "port"}
        if unknown:
            raise InventoryError(f"router: unknown key(s) {sorted(unknown)} (host, user, address, port)")
        rhost = None if r.get("host") is None else _str(r["host"], "router.host")
        address = _str(r.get("address", rhost), "router.address") if (r.get("address") or rhost) else None
        if address is None:
            raise InventoryError("router.address: the name or IP address the robots dial is required")
        port = r.get("port", 7447)
        if not isinstance(port, int) or isinstance(port, bool) or not 0 < port < 65536:
            raise InventoryError(f"router.port: expected a TCP port, got {port!r}")
        router = RouterHost(
            host=rhost, user=_str(r.get("user", user), "router.user"), address=address, port=port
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


# ------------------------------------------------------------------------------------------------ render


@dataclass(frozen=True)
class StagedFile:
    """One file (or symbolic link) a host needs, at its absolute path on that host."""

    path: str
    content: bytes = b""
    mode: int = 0o644
    group: str = "root"
    link: str | None = None


@dataclass(frozen=True)
class Host:
    name: str  # robot-<id> | router | operator
    ssh: str | None  # user@host, None: not installed over ssh
    files: tuple[StagedFile, ...]


@dataclass(frozen=True)
class Sources:
    """What the render reads: the fleet file's text, the PKI, the unit files."""

    fleet_text: bytes
    pki: Pki
    units_dir: Path = UNITS_DIR

    def pki_file(self, path: Path) -> bytes:
        if not path.exists():
            raise FileNotFoundError(
                f"{path}: missing; run onboard-certs --fleet FLEET --out {self.pki.directory}"
            )
        return path.read_bytes()

    def unit(self, name: str, prefix: str) -> bytes:
        """A unit file of systemd/, with the install prefix ``/opt/onboard`` replaced by ``prefix``."""
        return (self.units_dir / name).read_text().replace(DEFAULT_PREFIX, prefix).encode()


def _template(name: str) -> Template:
    return Template((importlib.resources.files("deploy") / "templates" / name).read_text(encoding="utf-8"))


def udev_rule(robot_id: int, bridge: Bridge) -> str:
    if bridge.uart:
        match = f'SUBSYSTEM=="tty", KERNEL=="{bridge.uart}"'
        latency = "# A Jetson UART: no USB bridge, no latency timer."
    else:
        match = (
            f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{bridge.vendor}", ATTRS{{idProduct}}=="{bridge.product}"'
        )
        if bridge.serial:
            match += f', ATTRS{{serial}}=="{bridge.serial}"'
        if bridge.vendor == FTDI_VENDOR:
            latency = (
                "# FTDI bridges hold received bytes up to 16 ms by default: 1 ms.\n"
                'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", '
                f'ATTRS{{idVendor}}=="{bridge.vendor}", ATTRS{{idProduct}}=="{bridge.product}", '
                'ATTR{latency_timer}="1"'
            )
        else:
            latency = "# This bridge has no latency timer to set (only FTDI bridges do)."
    return _template("90-onboard-stm32.rules").substitute(robot_id=robot_id, match=match, latency=latency)


def chrony_client(source: str) -> str:
    return _template("chrony-client.conf").substitute(server=source)


def chrony_server(inv: Inventory) -> str:
    upstream = "\n".join(f"pool {u} iburst" for u in inv.time_upstream)
    allow = "\n".join("allow" if a == "all" else f"allow {a}" for a in inv.time_allow)
    return _template("chrony-server.conf").substitute(upstream=upstream, allow=allow)


RECORDINGS = "/var/lib/onboard/recordings"  # the unit's one writable place (StateDirectory=)


def robot_env(fleet: FleetConfig, robot_id: int) -> str:
    """The robot's identity for onboard@.service. Recording needs no argument: with ``recording.enabled`` the
    daemon writes a time-stamped file into ``recording.directory``, which must be the unit's writable one."""
    if fleet.recording.enabled and fleet.recording.directory.rstrip("/") != RECORDINGS:
        raise ValueError(
            f"recording.directory {fleet.recording.directory!r}: on the robots it must be {RECORDINGS} "
            "(the only directory onboard@.service may write)"
        )
    return (
        "# Rendered by onboard-deploy from the fleet file: this robot's identity (for onboard@.service).\n"
        f"ONBOARD_ID={robot_id}\nONBOARD_ROLE={fleet.robot(robot_id).role}\nONBOARD_FLEET={fleet.name}\n"
        "# More daemon options, e.g. --log-level debug:\n"
        'ONBOARD_EXTRA_ARGS=""\n'
    )


def host_env(inv: Inventory, units: Sequence[str], disable: Sequence[str]) -> str:
    return (
        "# Rendered by onboard-deploy: settings of bootstrap.sh on this host.\n"
        f"PREFIX={shlex.quote(inv.prefix)}\nPYTHON_VERSION={shlex.quote(inv.python)}\n"
        f"UNITS={shlex.quote(' '.join(units))}\nDISABLE_UNITS={shlex.quote(' '.join(disable))}\n"
    )


def _manifest(files: Sequence[StagedFile]) -> str:
    lines = ["# kind mode group path [link target] -- installed by bootstrap.sh"]
    for f in sorted(files, key=lambda f: f.path):
        if f.link is not None:
            lines.append(f"link - - {f.path} {f.link}")
        else:
            lines.append(f"file {f.mode:04o} {f.group} {f.path}")
    return "\n".join(lines) + "\n"


def _with_deploy_files(
    inv: Inventory, files: list[StagedFile], units: Sequence[str], disable: Sequence[str]
) -> tuple[StagedFile, ...]:
    d = f"{inv.prefix}/deploy"
    files.append(StagedFile(f"{d}/host.env", host_env(inv, units, disable).encode()))
    bootstrap = (importlib.resources.files("deploy") / "templates" / "bootstrap.sh").read_bytes()
    files.append(StagedFile(f"{d}/bootstrap.sh", bootstrap, mode=0o755))
    files.append(StagedFile(f"{d}/manifest.tsv", _manifest(files).encode()))
    return tuple(files)


def _systemd_common(src: Sources, inv: Inventory) -> list[StagedFile]:
    sysd = "/etc/systemd/system"
    return [
        StagedFile(f"{sysd}/onboard-timesync.service", src.unit("onboard-timesync.service", inv.prefix)),
        StagedFile(
            f"{sysd}/multi-user.target.wants/onboard-timesync.service",
            link=f"{sysd}/onboard-timesync.service",
        ),
    ]


def _check_pki(src: Sources, stems: Sequence[str], router_address: str) -> None:
    """Every certificate is there and signed by the CA; the router's names the address the robots dial."""
    pki = src.pki
    src.pki_file(pki.ca_cert)
    ca = load_cert(pki.ca_cert)
    for stem in stems:
        src.pki_file(pki.cert(stem))
        src.pki_file(pki.key(stem))
        if not signed_by(load_cert(pki.cert(stem)), ca):
            raise ValueError(f"{pki.cert(stem)}: not signed by {pki.ca_cert}; re-run onboard-certs")
    names = san_names(load_cert(pki.cert(ROUTER_CN)))
    if router_address not in names:
        raise ValueError(
            f"{pki.cert(ROUTER_CN)}: the router certificate does not name {router_address!r} (it names "
            f"{sorted(names)}); re-run onboard-certs with --router-name {router_address}"
        )


def render(fleet: FleetConfig, inv: Inventory, src: Sources) -> list[Host]:
    """Every host's files (robots, router, operator). Pure apart from reading the sources."""
    pki = src.pki
    _check_pki(src, [ROUTER_CN, OPERATOR_CN, *(robot_cn(i) for i in inv.robots)], inv.router.address)
    ca = src.pki_file(pki.ca_cert)
    connect = [f"tls/{inv.router.address}:{inv.router.port}"]
    sysd = "/etc/systemd/system"
    hosts: list[Host] = []
    for rid, rh in inv.robots.items():
        name = robot_cn(rid)
        zcfg = acl.client_config(
            fleet,
            connect=connect,
            root_ca=f"{CERTS}/ca.pem",
            certificate=f"{CERTS}/robot.pem",
            private_key=f"{CERTS}/robot.key",
        )
        unit = f"onboard@{rid}.service"
        files = [
            StagedFile(f"{ETC}/fleet.yaml", src.fleet_text),
            StagedFile(f"{ETC}/robot.env", robot_env(fleet, rid).encode()),
            StagedFile(f"{ETC}/zenoh.json5", acl.dumps(zcfg).encode()),
            StagedFile(f"{CERTS}/ca.pem", ca),
            StagedFile(f"{CERTS}/robot.pem", src.pki_file(pki.cert(name))),
            StagedFile(f"{CERTS}/robot.key", src.pki_file(pki.key(name)), mode=0o640, group="onboard"),
            StagedFile("/etc/udev/rules.d/90-onboard-stm32.rules", udev_rule(rid, rh.bridge).encode()),
            StagedFile("/etc/chrony/chrony.conf", chrony_client(inv.time_source).encode()),
            StagedFile(f"{sysd}/onboard@.service", src.unit("onboard@.service", inv.prefix)),
            StagedFile(f"{sysd}/multi-user.target.wants/{unit}", link=f"{sysd}/onboard@.service"),
            *_systemd_common(src, inv),
        ]
        if inv.realtime:
            files.append(
                StagedFile(
                    f"{sysd}/onboard@.service.d/realtime.conf", src.unit("onboard-realtime.conf", inv.prefix)
                )
            )
        disable = ["systemd-timesyncd.service"] + (["nvgetty.service"] if rh.bridge.uart else [])
        units = ("onboard-timesync.service", unit)
        hosts.append(Host(name, f"{rh.user}@{rh.host}", _with_deploy_files(inv, files, units, disable)))

    rcfg = acl.router_config(
        fleet,
        root_ca=f"{CERTS}/ca.pem",
        certificate=f"{CERTS}/router.pem",
        private_key=f"{CERTS}/router.key",
        listen=[f"tls/0.0.0.0:{inv.router.port}"],
    )
    files = [
        StagedFile(f"{ETC}/fleet.yaml", src.fleet_text),
        StagedFile(f"{ETC}/router.json5", acl.dumps(rcfg).encode()),
        StagedFile(f"{CERTS}/ca.pem", ca),
        StagedFile(f"{CERTS}/router.pem", src.pki_file(pki.cert(ROUTER_CN))),
        StagedFile(f"{CERTS}/router.key", src.pki_file(pki.key(ROUTER_CN)), mode=0o640, group="onboard"),
        StagedFile("/etc/chrony/chrony.conf", chrony_server(inv).encode()),
        StagedFile(f"{sysd}/onboard-router.service", src.unit("onboard-router.service", inv.prefix)),
        StagedFile(
            f"{sysd}/multi-user.target.wants/onboard-router.service", link=f"{sysd}/onboard-router.service"
        ),
        *_systemd_common(src, inv),
    ]
    units = ("onboard-timesync.service", "onboard-router.service")
    ssh = f"{inv.router.user}@{inv.router.host}" if inv.router.host else None
    hosts.append(Host("router", ssh, _with_deploy_files(inv, files, units, ["systemd-timesyncd.service"])))

    op = acl.client_config(
        fleet,
        connect=connect,
        root_ca=str(pki.ca_cert.resolve()),
        certificate=str(pki.cert(OPERATOR_CN).resolve()),
        private_key=str(pki.key(OPERATOR_CN).resolve()),
    )
    hosts.append(Host("operator", None, (StagedFile("/zenoh.json5", acl.dumps(op).encode()),)))
    return hosts


# ------------------------------------------------------------------------------------------------- apply


@dataclass(frozen=True)
class Change:
    action: str  # create | update | mode
    path: Path


def _target(root: Path, host: Host, f: StagedFile) -> Path:
    return root / host.name / f.path.lstrip("/")


def plan(root: Path, hosts: Sequence[Host]) -> list[Change]:
    """What :func:`apply` would change under ``root``."""
    out: list[Change] = []
    for h in hosts:
        for f in h.files:
            p = _target(root, h, f)
            if f.link is not None:
                if not p.is_symlink():
                    out.append(Change("create", p))
                elif os.readlink(p) != f.link:
                    out.append(Change("update", p))
            elif p.is_symlink() or not p.exists():
                out.append(Change("create", p))
            elif p.read_bytes() != f.content:
                out.append(Change("update", p))
            elif p.stat().st_mode & 0o7777 != f.mode:
                out.append(Change("mode", p))
    return out


def apply(root: Path, hosts: Sequence[Host], *, dry_run: bool = False) -> list[Change]:
    changes = plan(root, hosts)
    if dry_run:
        return changes
    todo = {c.path for c in changes}
    for h in hosts:
        for f in h.files:
            p = _target(root, h, f)
            if p not in todo:
                continue
            p.parent.mkdir(parents=True, exist_ok=True)
            if p.is_symlink() or (f.link is not None and p.exists()):
                p.unlink()
            if f.link is not None:
                p.symlink_to(f.link)
                continue
            tmp = p.with_name(f".{p.name}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, f.mode)
            with os.fdopen(fd, "wb") as fh:
                fh.write(f.content)
            os.chmod(tmp, f.mode)
            os.replace(tmp, p)
    return changes


# ----------------------------------------------------------------------------------------------- install


def install_commands(
    root: Path, hosts: Sequence[Host], wheel_dir: Path, prefix: str, only: Sequence[str] = ()
) -> list[list[str]]:
    """The rsync and ssh commands that put each host's tree and the wheel (the only file in ``wheel_dir``) on
    it and run bootstrap.sh there."""
    cmds: list[list[str]] = []
    for h in hosts:
        if h.ssh is None or (only and h.name not in only):
            continue
        sudo = [] if h.ssh.split("@", 1)[0] == "root" else ["sudo", "-n"]
        ssh = ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10"]
        rsync = ["rsync", "-e", shlex.join(ssh), "--delete"]
        # the staged copy is private to the ssh user (keys); bootstrap.sh installs with the manifest's modes
        tree = [
            "-rlptz",
            "--chmod=go-rwx",
            "--exclude",
            "/dist/",
            f"{root / h.name}/",
            f"{h.ssh}:{STAGE_REMOTE}/",
        ]
        cmds.append([*rsync, *tree])
        cmds.append([*rsync, "-rtz", f"{wheel_dir}/", f"{h.ssh}:{STAGE_REMOTE}/dist/"])
        cmds.append([*ssh, h.ssh, *sudo, "sh", f"{STAGE_REMOTE}{prefix}/deploy/bootstrap.sh", STAGE_REMOTE])
    return cmds


def build_wheel(out: Path, run: Callable[[list[str]], None]) -> None:
    """Build the project's wheel from this checkout into ``out`` (``run`` may only print the command)."""
    if not (REPO / "pyproject.toml").exists():
        raise FileNotFoundError(f"{REPO}: no pyproject.toml to build the wheel from; pass --wheel FILE")
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(REPO)])


# ---------------------------------------------------------------------------------------------------- CLI


def _fleet_text(spec: str) -> bytes:
    if Path(spec).is_file():
        return Path(spec).read_bytes()
    return (importlib.resources.files("onboard") / "scenarios" / f"{spec}.yaml").read_bytes()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="onboard-deploy", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name, what in (
        ("render", "render every host's files into the staging root"),
        ("install", "render, then install on the hosts over ssh (rsync + bootstrap.sh)"),
    ):
        s = sub.add_parser(name, help=what, description=what)
        s.add_argument("--fleet", required=True, help="fleet file (or a shipped scenario name)")
        s.add_argument(
            "--inventory", required=True, help="inventory YAML: robot id -> host, router, time source"
        )
        s.add_argument("--pki", required=True, help="PKI directory made by onboard-certs")
        s.add_argument("--root", required=True, help="staging root (one tree per host)")
        s.add_argument("--dry-run", action="store_true", help="print what would change; change nothing")
        if name == "install":
            s.add_argument(
                "--only",
                action="append",
                default=[],
                metavar="NAME",
                help="only this host (robot-<id> or router; repeatable)",
            )
            s.add_argument("--wheel", help="the project wheel to install (default: built from this checkout)")
            s.add_argument(
                "--uv", metavar="FILE", help="a uv binary for the hosts (default: they download it)"
            )
            s.add_argument(
                "--wheelhouse",
                metavar="DIR",
                help="more wheels for the hosts, preferred over PyPI's (e.g. eclipse-zenoh for glibc 2.27)",
            )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        fleet = load_scenario(args.fleet)
        inv = load_inventory(args.inventory, fleet)
        hosts = render(fleet, inv, Sources(_fleet_text(args.fleet), Pki(Path(args.pki))))
    except (OSError, ValueError) as e:  # FleetConfigError and InventoryError are ValueErrors
        print(f"onboard-deploy: {e}", file=sys.stderr)
        return 2
    root = Path(args.root)
    changes = apply(root, hosts, dry_run=args.dry_run)
    verb = "would " if args.dry_run else ""
    for c in changes:
        print(f"{verb}{c.action} {c.path}")
    print(f"{root}: {len(changes)} file(s) " + ("would change (dry run)" if args.dry_run else "changed"))
    if args.command == "render":
        return 0

    def run(cmd: list[str]) -> None:
        print(("would run: " if args.dry_run else "+ ") + shlex.join(cmd), flush=True)
        if not args.dry_run:
            subprocess.run(cmd, check=True)

    try:
        with tempfile.TemporaryDirectory() as tmp:
            dist = Path(tmp) / "dist"
            dist.mkdir()
            if args.wheel:
                shutil.copy2(args.wheel, dist)
            else:
                build_wheel(dist, run)
            if args.uv:
                shutil.copy2(args.uv, dist / "uv")
            for whl in sorted(Path(args.wheelhouse).glob("*.whl")) if args.wheelhouse else ():
                shutil.copy2(whl, dist)
            for cmd in install_commands(root, hosts, dist, inv.prefix, args.only):
                run(cmd)
    except subprocess.CalledProcessError as e:
        print(f"onboard-deploy: failed ({e.returncode}): {shlex.join(e.cmd)}", file=sys.stderr)
        return 1
    except FileNotFoundError as e:
        print(f"onboard-deploy: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
