"""``onboard-deploy doctor``: is a robot ready for its first run?

    onboard-deploy doctor HOST [--inventory INV.yaml] [--prefix DIR] [--timeout S]
    onboard-deploy doctor --root DIR [--inventory INV.yaml] [--prefix DIR] [--timeout S]

One line per check, ``PASS|FAIL|WARN <check>: <detail>``, and after a FAIL the line ``  fix: ...``; exit code
1 if any check failed, 0 otherwise, 2 for a usage error (one line). The checks: glibc (and whether the
eclipse-zenoh wheel installed in the venv, or staged in ``dist/``, was built for a glibc that old), systemd,
the venv at the install prefix (its Python, and that ``onboard``, ``zenoh`` and ``serial`` import in it),
``/dev/stm32`` (there, group dialout), chrony (synchronised, offset below 10 ms), the robot's certificate
(its CN and SAN name the robot of ``/etc/onboard/robot.env``, it chains to the fleet CA, its key matches, it
is valid for 30 more days) and the router (a TLS handshake with the robot's certificate, from the robot, to
the router's address: the inventory's ``router.address``/``port`` with ``--inventory``, otherwise the
endpoint of the robot's ``/etc/onboard/zenoh.json5``).

Design: the checks are pure functions of a :class:`Facts` value (their clock is ``Facts.now``); a collector
gathers the facts. ``--root DIR`` reads a staging root (a tree like the robot's file system: what
``onboard-deploy render`` writes, plus what a test or a review adds) and the file ``DIR/.doctor-facts.yaml``
for what cannot be a file there (all keys optional; a missing one fails its check)::

    glibc: "2.27"                  # ldd --version
    systemd: 237                   # systemctl --version
    arch: aarch64                  # uname -m
    stm32: {present: true, group: dialout}
    chronyc_tracking: |            # chronyc tracking's output
      Leap status     : Normal
      System time     : 0.000012 seconds fast of NTP time

The venv is ``DIR/<prefix>/venv`` and is run (the import check) when it is there. The TLS handshake is made
from this machine with ``DIR/etc/onboard/certs/``. ``HOST`` (``user@host``, ssh with BatchMode) runs the
probes on the robot: the same commands, the venv's Python, and the handshake from the robot with
``sudo -n`` (the key is readable by root and the onboard group only) through ``python -m deploy.doctor
probe-tls`` in the robot's venv.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import shlex
import socket
import ssl
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_PREFIX = "/opt/onboard"
FACTS_FILE = ".doctor-facts.yaml"
CERTS = "/etc/onboard/certs"
MIN_GLIBC = (2, 17)  # manylinux2014's floor (JetPack 4 has 2.27)
MIN_SYSTEMD = 237  # stock JetPack 4 (Ubuntu 18.04), the oldest the units are rendered for
MIN_PYTHON = (3, 10)  # pyproject.toml's requires-python
MAX_OFFSET_S = 0.010  # what onboard-timesync.service waits for before the daemon starts
RENEW_BEFORE = dt.timedelta(days=30)
IMPORT_CHECK = "import onboard, zenoh, serial, sys; print(onboard.__version__, sys.version.split()[0])"

PASS, FAIL, WARN = "PASS", "FAIL", "WARN"


class DoctorError(ValueError):
    """A usage error (bad --root, unreadable facts file): one line, exit code 2."""


@dataclass(frozen=True)
class Result:
    status: str  # PASS | FAIL | WARN
    check: str
    detail: str
    fix: str = ""

    def lines(self) -> list[str]:
        out = [f"{self.status} {self.check}: {self.detail}"]
        if self.fix and self.status == FAIL:
            out.append(f"  fix: {self.fix}")
        return out


@dataclass(frozen=True)
class Venv:
    """The venv at the install prefix: ``python`` exists; ``imported``: the import check's output (onboard's
    version and Python's) or None with ``error`` saying why."""

    path: str
    python: bool
    imported: str | None = None
    error: str = ""


@dataclass(frozen=True)
class Tls:
    """The outcome of the TLS handshake to the router with the robot's certificate."""

    endpoint: str  # host:port
    ok: bool
    detail: str


@dataclass(frozen=True)
class Facts:
    source: str  # what was examined (the root directory or the ssh target)
    now: dt.datetime  # UTC; the certificates' validity is judged at this time
    os_name: str = ""  # os-release's PRETTY_NAME
    glibc: str | None = None
    systemd: int | None = None
    arch: str | None = None
    venv: Venv | None = None
    zenoh_wheels: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (where, wheel tags)
    stm32_present: bool | None = None
    stm32_group: str | None = None
    chrony_tracking: str | None = None
    robot_id: int | None = None
    ca_pem: bytes | None = None
    robot_pem: bytes | None = None
    robot_key_pem: bytes | None = None  # None: not readable here (over ssh the key stays on the robot)
    tls: Tls | None = None


# -- the checks (pure)


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


def _glibc_of_tag(tag: str) -> tuple[tuple[int, int] | None, str]:
    """(the glibc a wheel tag needs, its architecture); (None, "") for a tag that says nothing of glibc."""
    platform = tag.split("-")[-1]
    for legacy, glibc in (("manylinux2014_", (2, 17)), ("manylinux2010_", (2, 12)), ("manylinux1_", (2, 5))):
        if platform.startswith(legacy):
            return glibc, platform.removeprefix(legacy)
    m = re.fullmatch(r"manylinux_(\d+)_(\d+)_(\w+)", platform)
    if m:
        return (int(m[1]), int(m[2])), m[3]
    m = re.fullmatch(r"linux_(\w+)", platform)
    return None, m[1] if m else ""


def check_glibc(f: Facts) -> Result:
    if f.glibc is None:
        return Result(FAIL, "glibc", "unknown", "give glibc in the facts file, or check `ldd --version`")
    have = _version(f.glibc)
    os_name = f" ({f.os_name})" if f.os_name else ""
    if have[:2] < MIN_GLIBC:
        need = ".".join(map(str, MIN_GLIBC))
        return Result(FAIL, "glibc", f"{f.glibc}{os_name}, older than {need}", "a JetPack 4 or newer")
    return Result(PASS, "glibc", f"{f.glibc}{os_name}")


def check_zenoh_wheel(f: Facts) -> Result:
    name = "zenoh wheel"
    fix = (
        "build eclipse-zenoh for this glibc once (docs/deploy.md, 'Before the first run') and install with "
        "onboard-deploy install --wheelhouse DIR"
    )
    if not f.zenoh_wheels:
        return Result(WARN, name, "no eclipse-zenoh wheel installed in the venv nor staged in dist/")
    if f.glibc is None:
        return Result(FAIL, name, "glibc unknown: cannot tell whether the wheel fits", fix)
    have = _version(f.glibc)[:2]
    problems, fits = [], []
    for where, tags in f.zenoh_wheels:
        needs = [_glibc_of_tag(t) for t in tags]
        arch_ok = f.arch is None or any(a in (f.arch, "") for _, a in needs)
        known = [g for g, _ in needs if g is not None]
        if not arch_ok:
            problems.append(f"{where} is for {', '.join(sorted({a for _, a in needs}))}, not {f.arch}")
        elif known and min(known) > have:
            need = ".".join(map(str, min(known)))
            problems.append(f"{where} needs glibc {need}, the target has {f.glibc}")
        elif not known:
            fits.append(f"{where} ({' '.join(tags)}: built for the glibc it was built on)")
        else:
            fits.append(f"{where} (glibc <= {f.glibc})")
    if problems:
        return Result(FAIL, name, "; ".join(problems), fix)
    return Result(PASS, name, "; ".join(fits))


def check_systemd(f: Facts) -> Result:
    if f.systemd is None:
        return Result(
            FAIL, "systemd", "unknown", "give systemd in the facts file, or check systemctl --version"
        )
    if f.systemd < MIN_SYSTEMD:
        return Result(
            FAIL, "systemd", f"{f.systemd}, older than {MIN_SYSTEMD}", "a JetPack 4 (systemd 237) or newer"
        )
    return Result(PASS, "systemd", str(f.systemd))


def check_venv(f: Facts) -> Result:
    fix = "run onboard-deploy install for this robot (bootstrap.sh makes the venv and installs the wheels)"
    v = f.venv
    if v is None or not v.python:
        return Result(FAIL, "venv", f"no {v.path if v else 'venv'}/bin/python", fix)
    if v.imported is None:
        return Result(FAIL, "venv", f"{v.path}: import onboard, zenoh, serial failed: {v.error}", fix)
    parts = v.imported.split()
    if len(parts) != 2:
        return Result(FAIL, "venv", f"{v.path}: unexpected output of the import check: {v.imported!r}", fix)
    version, python = parts
    if _version(python)[:2] < MIN_PYTHON:
        need = ".".join(map(str, MIN_PYTHON))
        return Result(FAIL, "venv", f"{v.path}: Python {python}, older than {need}", fix)
    return Result(PASS, "venv", f"{v.path}: Python {python}, onboard {version}, zenoh and serial import")


def check_stm32(f: Facts) -> Result:
    fix = (
        "plug the motor board in; check the udev rule's vendor/product/serial (onboard --list-ports, "
        "udevadm info -a -n /dev/ttyUSB0)"
    )
    if f.stm32_present is None:
        return Result(FAIL, "/dev/stm32", "unknown (give stm32 in the facts file)", fix)
    if not f.stm32_present:
        return Result(FAIL, "/dev/stm32", "absent", fix)
    if f.stm32_group != "dialout":
        return Result(
            FAIL,
            "/dev/stm32",
            f"group {f.stm32_group}, not dialout: the onboard user cannot open it",
            "the udev rule sets GROUP=dialout: re-run onboard-deploy install, then udevadm trigger",
        )
    return Result(PASS, "/dev/stm32", "present, group dialout")


def check_chrony(f: Facts) -> Result:
    fix = "chronyc sources -v (the time source must be reachable: docs/deploy.md, Clock sync)"
    text = f.chrony_tracking
    if text is None:
        return Result(FAIL, "chrony", "no chronyc tracking output (is chrony installed and running?)", fix)
    leap = re.search(r"^Leap status\s*:\s*(.+?)\s*$", text, re.MULTILINE)
    offset = re.search(r"^System time\s*:\s*([0-9.]+) seconds (fast|slow)", text, re.MULTILINE)
    if leap is None or offset is None:
        return Result(FAIL, "chrony", "chronyc tracking gave no leap status or system time", fix)
    off_s = float(offset[1])
    detail = f"leap status {leap[1]}, {off_s * 1e3:.3f} ms {offset[2]}"
    if leap[1] != "Normal":
        return Result(FAIL, "chrony", f"not synchronised ({detail})", fix)
    if off_s > MAX_OFFSET_S:
        return Result(FAIL, "chrony", f"{detail}: more than {MAX_OFFSET_S * 1e3:g} ms", fix)
    return Result(PASS, "chrony", f"synchronised, {detail}")


def check_certificate(f: Facts) -> Result:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    from deploy.certs import common_name, robot_cn, san_names, signed_by

    name = "certificate"
    fix = "onboard-certs --fleet FLEET --out PKI, then onboard-deploy install for this robot"
    if f.robot_id is None:
        return Result(FAIL, name, "no ONBOARD_ID in /etc/onboard/robot.env: which robot is this?", fix)
    if f.ca_pem is None or f.robot_pem is None:
        missing = [n for n, v in (("ca.pem", f.ca_pem), ("robot.pem", f.robot_pem)) if v is None]
        return Result(FAIL, name, f"missing {', '.join(f'{CERTS}/{m}' for m in missing)}", fix)
    try:
        ca = x509.load_pem_x509_certificate(f.ca_pem)
        cert = x509.load_pem_x509_certificate(f.robot_pem)
    except ValueError as e:
        return Result(FAIL, name, f"unreadable certificate: {e}", fix)
    want = robot_cn(f.robot_id)
    cn, sans = common_name(cert), san_names(cert)
    if cn != want or want not in sans:
        return Result(FAIL, name, f"names {cn!r} (SAN {sorted(sans)}), this is {want}", fix)
    if not signed_by(cert, ca):
        return Result(FAIL, name, f"{want} is not signed by the fleet CA {common_name(ca)!r}", fix)
    if f.robot_key_pem is not None:
        try:
            key = serialization.load_pem_private_key(f.robot_key_pem, password=None)
        except (ValueError, TypeError) as e:
            return Result(FAIL, name, f"robot.key unreadable: {e}", fix)
        if key.public_key() != cert.public_key():
            return Result(FAIL, name, "robot.key is not the key of robot.pem", fix)
    for c, what in ((cert, want), (ca, "the fleet CA")):
        if c.not_valid_before_utc > f.now:
            return Result(
                FAIL, name, f"{what} is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
                "(is the clock right?)", "set the clock (chrony), or re-issue",
            )  # fmt: skip
        left = c.not_valid_after_utc - f.now
        if left < RENEW_BEFORE:
            state = "expired" if left.total_seconds() <= 0 else f"expires in {left.days} day(s)"
            return Result(FAIL, name, f"{what} {state} ({c.not_valid_after_utc:%Y-%m-%d} UTC)", fix)
    key_note = "" if f.robot_key_pem is not None else " (key not read here)"
    return Result(
        PASS,
        name,
        f"{want}, signed by {common_name(ca)!r}, valid until {cert.not_valid_after_utc:%Y-%m-%d}{key_note}",
    )


def check_router(f: Facts) -> Result:
    fix = (
        "is onboard-router running (journalctl -u onboard-router)? The router certificate must name the "
        "address dialled and both must chain to the same CA (docs/deploy.md, Troubleshooting)"
    )
    if f.tls is None:
        return Result(FAIL, "router mTLS", "not probed: no router address (zenoh.json5 or --inventory)", fix)
    if not f.tls.ok:
        return Result(FAIL, "router mTLS", f"{f.tls.endpoint}: {f.tls.detail}", fix)
    return Result(PASS, "router mTLS", f"{f.tls.endpoint}: {f.tls.detail}")


CHECKS: tuple[Callable[[Facts], Result], ...] = (
    check_glibc,
    check_zenoh_wheel,
    check_systemd,
    check_venv,
    check_stm32,
    check_chrony,
    check_certificate,
    check_router,
)


def diagnose(f: Facts) -> list[Result]:
    return [check(f) for check in CHECKS]


# -- the TLS probe (also run on the robot: python -m deploy.doctor probe-tls)


def tls_probe(host: str, port: int, cert: str, key: str, ca: str, timeout_s: float) -> Tls:
    """A TLS handshake to ``host:port`` as the robot makes it: the fleet CA's server certificate naming
    ``host``, our certificate presented. With TLS 1.3 the server judges ours after the handshake: its
    refusal is an alert on the first read, so we read once, briefly (a Zenoh router waits for us to talk)."""
    endpoint = f"{host}:{port}"
    try:
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        ctx.load_verify_locations(ca)
        ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as e:
        return Tls(endpoint, False, f"cannot load the robot's certificates: {e}")
    try:
        with (
            socket.create_connection((host, port), timeout=timeout_s) as raw,
            ctx.wrap_socket(raw, server_hostname=host) as s,
        ):
            version = s.version() or "TLS"
            s.settimeout(min(timeout_s, 0.5))
            try:
                data = s.recv(1)
            except TimeoutError:
                data = None
            if data == b"":
                return Tls(endpoint, False, "the router closed the connection after the handshake")
            return Tls(endpoint, True, f"{version} handshake with the robot's certificate accepted")
    except ssl.SSLCertVerificationError as e:
        return Tls(endpoint, False, f"the router's certificate: {e.verify_message}")
    except ssl.SSLError as e:
        return Tls(endpoint, False, f"handshake refused: {e.reason or e}")
    except TimeoutError:
        return Tls(endpoint, False, f"no answer within {timeout_s:g} s")
    except OSError as e:
        return Tls(endpoint, False, e.strerror or str(e))


# -- collectors


def parse_robot_env(text: str) -> int | None:
    m = re.search(r"^ONBOARD_ID=(\d+)\s*$", text, re.MULTILINE)
    return int(m[1]) if m else None


def parse_os_release(text: str) -> str:
    m = re.search(r'^PRETTY_NAME="?([^"\n]*)"?\s*$', text, re.MULTILINE)
    return m[1] if m else ""


def router_from_zenoh(text: str) -> tuple[str, int] | None:
    """The first ``tls/HOST:PORT`` endpoint the robot's Zenoh configuration connects to."""
    try:
        cfg = json.loads(text)
    except ValueError:
        return None
    endpoints = cfg.get("connect", {}).get("endpoints", []) if isinstance(cfg, dict) else []
    for e in endpoints if isinstance(endpoints, list) else []:
        m = re.fullmatch(r"tls/(.+):(\d+)", str(e))
        if m:
            return m[1].strip("[]"), int(m[2])
    return None


def router_from_inventory(path: str, fleet_yaml: bytes | None) -> tuple[str, int]:
    """``router.address`` and ``router.port`` of an inventory (checked against the robot's fleet file)."""
    import tempfile

    import yaml

    from deploy.inventory import parse_inventory
    from onboard.fleetfile import load_fleet

    if fleet_yaml is None:
        raise DoctorError("--inventory: the robot has no /etc/onboard/fleet.yaml to check the inventory with")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "fleet.yaml").write_bytes(fleet_yaml)
            fleet = load_fleet(Path(tmp) / "fleet.yaml")
        inv = parse_inventory(yaml.safe_load(Path(path).read_text()), fleet, path)
    except OSError as e:
        raise DoctorError(f"--inventory {path}: {e.strerror or e}") from None
    except (ValueError, yaml.YAMLError) as e:
        raise DoctorError(f"--inventory {path}: {' '.join(str(e).split())}") from None
    return inv.router.address, inv.router.port


def _wheel_tags(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in re.findall(r"^Tag:\s*(\S+)", text, re.MULTILINE))


def _tags_of_filename(name: str) -> tuple[str, ...]:
    """The tags of a wheel's file name (``NAME-VER-cp39-abi3-manylinux_2_28_aarch64.whl``), sets expanded."""
    parts = name.removesuffix(".whl").split("-")
    if len(parts) < 5:
        return ()
    py, abi, plat = parts[-3:]
    return tuple(f"{a}-{b}-{c}" for a in py.split(".") for b in abi.split(".") for c in plat.split("."))


def _read(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except OSError:
        return None


def _facts_file(root: Path) -> dict[str, Any]:
    import yaml

    path = root / FACTS_FILE
    if not path.exists():
        return {}
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise DoctorError(f"{path}: {' '.join(str(e).split())}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise DoctorError(f"{path}: expected a mapping (glibc, systemd, arch, stm32, chronyc_tracking)")
    known = {"glibc", "systemd", "arch", "stm32", "chronyc_tracking"}
    if set(data) - known:
        raise DoctorError(f"{path}: unknown key(s) {sorted(set(data) - known)} (known: {sorted(known)})")
    return data


def _typed(data: Mapping[str, Any], key: str, kind: type, where: Path) -> Any:
    value = data.get(key)
    if value is not None and not isinstance(value, kind):
        raise DoctorError(f"{where}: {key}: expected {kind.__name__}, got {value!r}")
    return value


def collect_root(
    root: Path, *, prefix: str = DEFAULT_PREFIX, inventory: str | None = None, timeout_s: float = 5.0
) -> Facts:
    """The facts of a staging root (see the module docstring)."""
    if not root.is_dir():
        raise DoctorError(f"--root {root}: no such directory")
    data = _facts_file(root)
    where = root / FACTS_FILE
    stm32 = data.get("stm32") or {}
    if not isinstance(stm32, dict):
        raise DoctorError(f"{where}: stm32: expected a mapping {{present: true, group: dialout}}")
    glibc = data.get("glibc")
    etc = root / "etc" / "onboard"
    certs = root / CERTS.lstrip("/")
    env = _read(etc / "robot.env")
    venv_dir = root / prefix.lstrip("/") / "venv"
    venv = _run_venv(venv_dir, f"{prefix}/venv", timeout_s)
    wheels = [
        (f"installed {p.parent.name.removesuffix('.dist-info')}", _wheel_tags(p.read_text()))
        for p in sorted(venv_dir.glob("lib/python*/site-packages/eclipse_zenoh-*.dist-info/WHEEL"))
    ]
    wheels += [
        (f"staged {p.name}", _tags_of_filename(p.name)) for p in sorted(root.glob("dist/eclipse_zenoh-*.whl"))
    ]
    facts = Facts(
        source=f"--root {root}",
        now=dt.datetime.now(dt.timezone.utc),
        os_name=parse_os_release((_read(root / "etc" / "os-release") or b"").decode(errors="replace")),
        glibc=None if glibc is None else str(glibc),
        systemd=_typed(data, "systemd", int, where),
        arch=_typed(data, "arch", str, where),
        venv=venv,
        zenoh_wheels=tuple(wheels),
        stm32_present=stm32.get("present") if isinstance(stm32.get("present"), bool) else None,
        stm32_group=None if stm32.get("group") is None else str(stm32.get("group")),
        chrony_tracking=_typed(data, "chronyc_tracking", str, where),
        robot_id=None if env is None else parse_robot_env(env.decode(errors="replace")),
        ca_pem=_read(certs / "ca.pem"),
        robot_pem=_read(certs / "robot.pem"),
        robot_key_pem=_read(certs / "robot.key"),
    )
    router = _router(inventory, _read(etc / "fleet.yaml"), _read(etc / "zenoh.json5"))
    if router is None:
        return facts
    cert, key, ca = (str(certs / n) for n in ("robot.pem", "robot.key", "ca.pem"))
    return _with_tls(facts, tls_probe(router[0], router[1], cert, key, ca, timeout_s))


def _with_tls(f: Facts, tls: Tls) -> Facts:
    import dataclasses

    return dataclasses.replace(f, tls=tls)


def _router(inventory: str | None, fleet_yaml: bytes | None, zenoh: bytes | None) -> tuple[str, int] | None:
    if inventory is not None:
        return router_from_inventory(inventory, fleet_yaml)
    return None if zenoh is None else router_from_zenoh(zenoh.decode(errors="replace"))


def _run_venv(venv_dir: Path, shown: str, timeout_s: float) -> Venv:
    python = venv_dir / "bin" / "python"
    if not python.exists():
        return Venv(shown, False)
    try:
        out = subprocess.run(
            [str(python), "-c", IMPORT_CHECK], capture_output=True, text=True, timeout=max(timeout_s, 30)
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return Venv(shown, True, None, str(e))
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["exit code " + str(out.returncode)])[-1]
        return Venv(shown, True, None, last)
    return Venv(shown, True, out.stdout.strip())


# The probes over ssh: one shell script, each probe's output between marker lines with its exit code.
_SECTIONS = ("os", "glibc", "systemd", "arch", "stm32", "chrony", "env", "ca", "cert", "zenoh", "fleet")


def _remote_script(prefix: str) -> str:
    py = shlex.quote(f"{prefix}/venv/bin/python")
    site = f"{shlex.quote(prefix)}/venv/lib/python*/site-packages"
    probes = {
        "os": "cat /etc/os-release",
        "glibc": "getconf GNU_LIBC_VERSION 2>/dev/null || ldd --version | head -n 1",
        "systemd": "systemctl --version | head -n 1",
        "arch": "uname -m",
        "stm32": "stat -L -c '%F %G' /dev/stm32",
        "chrony": "chronyc tracking",
        "env": "cat /etc/onboard/robot.env",
        "ca": f"cat {CERTS}/ca.pem",
        "cert": f"cat {CERTS}/robot.pem",
        "zenoh": "cat /etc/onboard/zenoh.json5",
        "fleet": "cat /etc/onboard/fleet.yaml",
        "venv": f"test -x {py} || {{ echo no-venv; exit 3; }}; {py} -c {shlex.quote(IMPORT_CHECK)}",
        "wheels": f"cat {site}/eclipse_zenoh-*.dist-info/WHEEL; ls /tmp/onboard-stage/dist/",
    }
    return "".join(f"echo '@@doctor {n}'; ({cmd}) 2>&1; echo \"@@rc $?\"\n" for n, cmd in probes.items())


def _split_sections(out: str) -> dict[str, tuple[int, str]]:
    sections: dict[str, tuple[int, str]] = {}
    for m in re.finditer(r"^@@doctor (\w+)\n(.*?)^@@rc (\d+)$", out, re.MULTILINE | re.DOTALL):
        sections[m[1]] = (int(m[3]), m[2])
    return sections


def facts_from_remote(host: str, out: str, now: dt.datetime, prefix: str = DEFAULT_PREFIX) -> Facts:
    """The facts in the output of :func:`_remote_script` (pure: tested without a robot)."""
    s = _split_sections(out)

    def ok(name: str) -> str | None:
        rc, text = s.get(name, (1, ""))
        return text if rc == 0 else None

    glibc = re.search(r"(\d+\.\d+)", ok("glibc") or "")
    systemd = re.search(r"systemd (\d+)", ok("systemd") or "")
    stm32 = ok("stm32")
    venv_rc, venv_text = s.get("venv", (1, ""))
    venv_path = f"{prefix}/venv"
    last = (venv_text.strip().splitlines() or [f"exit code {venv_rc}"])[-1]
    if venv_rc == 0:
        venv = Venv(venv_path, True, last)
    elif venv_text.strip() == "no-venv":
        venv = Venv(venv_path, False)
    else:
        venv = Venv(venv_path, True, None, last)
    wheel_text = s.get("wheels", (1, ""))[1]
    tags = _wheel_tags(wheel_text)
    wheels = [("installed eclipse-zenoh", tags)] if tags else []
    wheels += [
        (f"staged {n}", _tags_of_filename(n))
        for n in wheel_text.split()
        if re.fullmatch(r"eclipse_zenoh-\S+\.whl", n)
    ]
    env = ok("env")
    return Facts(
        source=host,
        now=now,
        os_name=parse_os_release(ok("os") or ""),
        glibc=glibc[1] if glibc else None,
        systemd=int(systemd[1]) if systemd else None,
        arch=(ok("arch") or "").strip() or None,
        venv=venv,
        zenoh_wheels=tuple(wheels),
        stm32_present=stm32 is not None,
        stm32_group=stm32.split()[-1] if stm32 and stm32.split() else None,
        chrony_tracking=ok("chrony"),
        robot_id=None if env is None else parse_robot_env(env),
        ca_pem=(ok("ca") or "").encode() or None,
        robot_pem=(ok("cert") or "").encode() or None,
    )


def _ssh(host: str, timeout_s: float) -> list[str]:
    return ["ssh", "-o", "BatchMode=yes", "-o", f"ConnectTimeout={max(1, round(timeout_s))}", host]


def collect_remote(
    host: str,
    *,
    prefix: str = DEFAULT_PREFIX,
    inventory: str | None = None,
    timeout_s: float = 5.0,
    run: Callable[..., subprocess.CompletedProcess[str]] = subprocess.run,
) -> Facts:
    """The facts of a robot over ssh: the probes in one session, then the TLS probe from the robot."""
    try:
        out = run(
            [*_ssh(host, timeout_s), "sh", "-c", shlex.quote(_remote_script(prefix))],
            capture_output=True,
            text=True,
            timeout=60 + timeout_s,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        raise DoctorError(f"{host}: ssh failed: {e}") from None
    if out.returncode == 255:  # ssh's own failure: nothing was run
        raise DoctorError(f"{host}: ssh failed: {' '.join(out.stderr.split()) or 'exit code 255'}")
    facts = facts_from_remote(host, out.stdout, dt.datetime.now(dt.timezone.utc), prefix)
    sections = _split_sections(out.stdout)
    fleet = sections.get("fleet", (1, ""))
    zenoh = sections.get("zenoh", (1, ""))
    router = _router(
        inventory,
        fleet[1].encode() if fleet[0] == 0 else None,
        zenoh[1].encode() if zenoh[0] == 0 else None,
    )
    if router is None:
        return facts
    endpoint = f"{router[0]}:{router[1]}"
    if facts.venv is None or facts.venv.imported is None:
        return _with_tls(facts, Tls(endpoint, False, "not probed: needs the robot's venv (see venv)"))
    probe = [
        f"{prefix}/venv/bin/python", "-m", "deploy.doctor", "probe-tls", router[0], str(router[1]),
        f"{CERTS}/robot.pem", f"{CERTS}/robot.key", f"{CERTS}/ca.pem", str(timeout_s),
    ]  # fmt: skip
    try:
        res = run(
            [*_ssh(host, timeout_s), "sudo", "-n", shlex.join(probe)],
            capture_output=True,
            text=True,
            timeout=30 + timeout_s,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return _with_tls(facts, Tls(endpoint, False, f"probe failed: {e}"))
    line = (res.stdout.strip().splitlines() or [""])[-1]
    if res.returncode in (0, 1) and line.startswith(("ok ", "fail ")):
        return _with_tls(facts, Tls(endpoint, line.startswith("ok "), line.split(" ", 1)[1]))
    err = " ".join((res.stderr or res.stdout).split()) or f"exit code {res.returncode}"
    return _with_tls(facts, Tls(endpoint, False, f"probe failed on the robot: {err}"))


# -- the command


def add_parser(sub: Any) -> None:
    """Register ``doctor`` on ``onboard-deploy``'s subcommands."""
    s = sub.add_parser(
        "doctor",
        help="check a robot before its first run (one PASS/FAIL/WARN line per check)",
        description="check a robot before its first run: glibc and the zenoh wheel, systemd, the venv, "
        "/dev/stm32, chrony, the certificates, the router over mTLS (docs/deploy.md)",
    )
    s.add_argument("host", nargs="?", metavar="HOST", help="the robot's ssh target (user@host)")
    s.add_argument(
        "--root", metavar="DIR", help="a staging root instead of a host (facts in DIR/" + FACTS_FILE + ")"
    )
    s.add_argument("--inventory", metavar="INV.yaml", help="take the router's address from this inventory")
    s.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"install prefix (default: {DEFAULT_PREFIX})")
    s.add_argument("--timeout", type=float, default=5.0, metavar="S", help="network timeout (default 5 s)")


def run(args: argparse.Namespace) -> int:
    """``onboard-deploy doctor``: print the results; 1 if any failed, 2 for a usage error."""
    if (args.host is None) == (args.root is None):
        print("onboard-deploy doctor: give either HOST or --root DIR", file=sys.stderr)
        return 2
    if not args.timeout > 0:
        print(
            f"onboard-deploy doctor: --timeout: expected seconds > 0, got {args.timeout:g}", file=sys.stderr
        )
        return 2
    try:
        if args.root is not None:
            facts = collect_root(
                Path(args.root), prefix=args.prefix, inventory=args.inventory, timeout_s=args.timeout
            )
        else:
            facts = collect_remote(
                args.host, prefix=args.prefix, inventory=args.inventory, timeout_s=args.timeout
            )
    except DoctorError as e:
        print(f"onboard-deploy doctor: {e}", file=sys.stderr)
        return 2
    results = diagnose(facts)
    print(f"doctor: {facts.source}")
    for r in results:
        print("\n".join(r.lines()))
    failed = sum(r.status == FAIL for r in results)
    print(f"{failed} check(s) failed" if failed else "ready for the first run")
    return 1 if failed else 0


def _probe_main(argv: Sequence[str]) -> int:
    """``python -m deploy.doctor probe-tls HOST PORT CERT KEY CA TIMEOUT_S``: one line ``ok|fail DETAIL``."""
    if len(argv) != 7 or argv[0] != "probe-tls":
        print("usage: python -m deploy.doctor probe-tls HOST PORT CERT KEY CA TIMEOUT_S", file=sys.stderr)
        return 2
    _, host, port, cert, key, ca, timeout = argv
    t = tls_probe(host, int(port), cert, key, ca, float(timeout))
    print(f"{'ok' if t.ok else 'fail'} {t.detail}")
    return 0 if t.ok else 1


if __name__ == "__main__":
    raise SystemExit(_probe_main(sys.argv[1:]))
