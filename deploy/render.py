"""Every host's files, as values: what a robot, the router host and the operator need (:class:`Host`, one
:class:`StagedFile` per file or link at its absolute path on that host), rendered from the fleet file, the
inventory, the PKI and the unit files (:class:`Sources`): the Zenoh configurations, the udev rule, chrony's
configuration, the robot's identity, the units with the hardening drop-ins for the host's systemd version
(:mod:`deploy.hardening`), the documentation the units name, the constraints file, bootstrap.sh's settings and
manifest. Nothing is written here (:mod:`deploy.stage` does that).
"""

from __future__ import annotations

import importlib.resources
import re
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from string import Template

from deploy import acl
from deploy.certs import OPERATOR_CN, ROUTER_CN, Pki, load_cert, robot_cn, san_names, signed_by
from deploy.hardening import drop_ins
from deploy.inventory import DEFAULT_PREFIX, FTDI_VENDOR, ROBOT_ARCH, Bridge, Inventory
from onboard.core.config import FleetConfig

REPO = Path(__file__).resolve().parents[1]
UNITS_DIR = Path(str(importlib.resources.files("deploy") / "units"))
"""The unit files: the repository's ``systemd/`` (``deploy/units`` links to it), shipped in the wheel as the
package data ``deploy/units/`` so that an installed ``onboard-deploy`` renders without a checkout."""
DOCS_DIR = Path(str(importlib.resources.files("deploy") / "docs"))
"""The documentation the units name (``Documentation=``): the repository's ``docs/`` (``deploy/docs`` links to
it), package data like the units."""
CONSTRAINTS = Path(str(importlib.resources.files("deploy") / "constraints.txt"))
"""The one constraints file of CI, the robots and the router (package data)."""
SYSTEMD = "/etc/systemd/system"
ETC = "/etc/onboard"
CERTS = f"{ETC}/certs"
RECORDINGS = "/var/lib/onboard/recordings"  # the unit's one writable place (StateDirectory=)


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
    arch: str = ROBOT_ARCH  # the uv binary and the wheels it gets are of this architecture


@dataclass(frozen=True)
class Sources:
    """What the render reads: the fleet file's text, the PKI, the unit files."""

    fleet_text: bytes
    pki: Pki
    units_dir: Path = UNITS_DIR
    docs_dir: Path = DOCS_DIR
    constraints: Path = CONSTRAINTS

    def pki_file(self, path: Path) -> bytes:
        if not path.exists():
            raise FileNotFoundError(
                f"{path}: missing; run onboard-certs --fleet FLEET --out {self.pki.directory}"
            )
        return path.read_bytes()

    def unit(self, name: str, prefix: str) -> bytes:
        """A unit file of systemd/, with the install prefix ``/opt/onboard`` replaced by ``prefix``."""
        return (self.units_dir / name).read_text().replace(DEFAULT_PREFIX, prefix).encode()


def _docs(src: Sources, inv: Inventory, files: Sequence[StagedFile]) -> list[StagedFile]:
    """The documentation the host's units name (``Documentation=file://<prefix>/share/docs/<name>``)."""
    share = f"{inv.prefix}/share/docs/"
    names: set[str] = set()
    for f in files:
        if f.path.startswith(f"{SYSTEMD}/") and f.link is None:
            for line in re.findall(r"^Documentation=(.*)$", f.content.decode(), flags=re.MULTILINE):
                for uri in line.split():
                    path = uri.removeprefix("file://")
                    if uri.startswith("file://") and not path.startswith(share):
                        raise ValueError(f"{f.path}: Documentation={uri}: only {share}* is installed")
                    if uri.startswith("file://"):
                        names.add(path.removeprefix(share))
    return [StagedFile(f"{share}{n}", (src.docs_dir / n).read_bytes()) for n in sorted(names)]


def _unit_with_drop_ins(
    src: Sources, inv: Inventory, unit: str, systemd: int | None, where: str
) -> list[StagedFile]:
    """A unit and its hardening drop-ins for the host's systemd version."""
    if systemd is None:
        raise ValueError(
            f"{where}.systemd: unknown; give it in the inventory or let onboard-deploy ask the host"
        )
    return [
        StagedFile(f"{SYSTEMD}/{unit}", src.unit(unit, inv.prefix)),
        *(StagedFile(f"{SYSTEMD}/{unit}.d/{d.name}", d.text.encode()) for d in drop_ins(unit, systemd)),
    ]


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
    src: Sources, inv: Inventory, files: list[StagedFile], units: Sequence[str], disable: Sequence[str]
) -> tuple[StagedFile, ...]:
    d = f"{inv.prefix}/deploy"
    files.extend(_docs(src, inv, files))
    files.append(StagedFile(f"{d}/constraints.txt", src.constraints.read_bytes()))
    files.append(StagedFile(f"{d}/host.env", host_env(inv, units, disable).encode()))
    bootstrap = (importlib.resources.files("deploy") / "templates" / "bootstrap.sh").read_bytes()
    files.append(StagedFile(f"{d}/bootstrap.sh", bootstrap, mode=0o755))
    files.append(StagedFile(f"{d}/manifest.tsv", _manifest(files).encode()))
    return tuple(files)


def _systemd_common(src: Sources, inv: Inventory) -> list[StagedFile]:
    sysd = SYSTEMD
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
    sysd = SYSTEMD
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
            *_unit_with_drop_ins(src, inv, "onboard@.service", rh.systemd, f"robots.{rid}"),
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
        target = f"{rh.user}@{rh.host}"
        hosts.append(Host(name, target, _with_deploy_files(src, inv, files, units, disable), rh.arch))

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
        *_unit_with_drop_ins(src, inv, "onboard-router.service", inv.router.systemd, "router"),
        StagedFile(
            f"{sysd}/multi-user.target.wants/onboard-router.service", link=f"{sysd}/onboard-router.service"
        ),
        *_systemd_common(src, inv),
    ]
    units = ("onboard-timesync.service", "onboard-router.service")
    ssh = f"{inv.router.user}@{inv.router.host}" if inv.router.host else None
    files_r = _with_deploy_files(src, inv, files, units, ["systemd-timesyncd.service"])
    hosts.append(Host("router", ssh, files_r, inv.router.arch))

    op = acl.client_config(
        fleet,
        connect=connect,
        root_ca=str(pki.ca_cert.resolve()),
        certificate=str(pki.cert(OPERATOR_CN).resolve()),
        private_key=str(pki.key(OPERATOR_CN).resolve()),
    )
    hosts.append(Host("operator", None, (StagedFile("/zenoh.json5", acl.dumps(op).encode()),)))
    return hosts
