"""``onboard-deploy``: from the fleet file and an inventory to running robots.

    onboard-deploy render  --fleet FLEET --inventory INV.yaml --pki DIR --root DIR [--dry-run]
    onboard-deploy install --fleet FLEET --inventory INV.yaml --pki DIR --root DIR [--dry-run]
                           [--only NAME ...] [--wheel FILE] [--uv ARCH=FILE ...] [--wheelhouse DIR]

Both first ask each host whose ``systemd`` version the inventory does not give for it (``ssh HOST
systemctl --version``): the units' hardening drop-ins depend on it. ``render`` writes, under ``--root``, one
staging tree per host, laid out like that host's filesystem: ``<root>/robot-<id>/...`` for each robot,
``<root>/router/...`` for the router host, and ``<root>/operator/`` (the ground station's Zenoh client
configuration). A robot's tree holds ``/etc/onboard/`` (the fleet file, its identity ``robot.env``, its Zenoh
client configuration, the CA and its own certificate and key), the udev rule naming its STM32 bridge
``/dev/stm32``, chrony's configuration pointing at the fleet's time source, the systemd units, their
hardening drop-ins for the host's systemd version and their enablement links, the documentation the units
name (``/opt/onboard/share/docs/``), and ``/opt/onboard/deploy/`` (the manifest of owners and modes, the
host's settings, the constraints file and ``bootstrap.sh``, which installs all of it as root). Rendering is
idempotent: a file is only written when its content, mode or link target differs; ``--dry-run`` prints what
would change and writes nothing.

``install`` renders, builds the project's wheel, then for each host: ``rsync`` its tree (and the wheels and
uv of its architecture: ``--uv aarch64=FILE --uv x86_64=FILE``, and the wheels of ``--wheelhouse DIR``
selected by their platform tag) to ``/tmp/onboard-stage/`` and runs ``bootstrap.sh`` over ``ssh`` with sudo.
bootstrap.sh creates the ``onboard`` user (group dialout), installs chrony if missing, a uv-managed Python
(3.11 by default; stock JetPack 4 has 3.6) and the project in its own virtual environment
``/opt/onboard/venv`` with the versions of the constraints file (``deploy/constraints.txt``), copies the
files, reloads udev, chrony and systemd, enables the units and (re)starts what changed. With ``--dry-run`` it
prints the commands.

The inventory (YAML)::

    ssh_user: jetson                 # default ssh user (passwordless sudo, or root)
    python: "3.11"                   # the Python uv installs on the robots
    prefix: /opt/onboard             # install prefix (venv, uv, python)
    realtime: false                  # SCHED_FIFO drop-in for the daemon (systemd/onboard-realtime.conf)
    bridge: {vendor: "0403", product: "6001"}   # default STM32 bridge (FTDI FT232R); or {uart: ttyTHS1}
    systemd: 237                     # the robots' systemd version (default: ask each over ssh)
    router: {host: edge.example.net, user: ubuntu, address: edge.example.net, port: 7447,
             arch: x86_64, systemd: 249}   # arch: x86_64 by default; systemd: asked over ssh by default
    time: {source: edge.example.net, upstream: [pool.ntp.org], allow: [all]}
    robots:                          # robot id -> host, as a string or a mapping
      0: {host: 192.0.2.10, bridge: {serial: A10KXYZ1}, arch: aarch64, systemd: 245}
      1: jetson-1.local

``router.host`` is the ssh target of the router host (omit it to manage the router yourself); ``address`` is
the name or IP the robots dial (it must be in the router certificate: ``onboard-certs --router-name``).
``time.source`` defaults to the router's address; the router host then serves time with chrony. ``arch``
(``uname -m``: aarch64 or x86_64) defaults to aarch64 for a robot and x86_64 for the router. ``systemd`` (the
first number of ``systemctl --version``, at least 237) is the robots' at the top, or a host's own.
"""

from __future__ import annotations

import argparse
import importlib.resources
import shlex
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from deploy import doctor
from deploy.certs import Pki
from deploy.dist import assemble, check_uv, parse_uv
from deploy.inventory import load_inventory, with_systemd_versions
from deploy.remote import build_wheel, install_commands, probe_systemd
from deploy.render import CONSTRAINTS, Sources, render
from deploy.stage import apply
from onboard import __version__
from onboard.fleetfile import load_scenario


def _fleet_text(spec: str) -> bytes:
    if Path(spec).is_file():
        return Path(spec).read_bytes()
    return (importlib.resources.files("onboard") / "scenarios" / f"{spec}.yaml").read_bytes()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="onboard-deploy", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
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
                "--uv",
                action="append",
                default=[],
                metavar="ARCH=FILE",
                help="a uv binary for the hosts of ARCH (aarch64: robots, x86_64: the router by default; "
                "repeatable; default: they download it)",
            )
            s.add_argument(
                "--wheelhouse",
                metavar="DIR",
                help="more wheels for the hosts, preferred over PyPI's (e.g. eclipse-zenoh for glibc 2.27); "
                "each host gets those whose platform tag is its architecture's, or any",
            )
    doctor.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "doctor":
        return doctor.run(args)
    try:
        fleet = load_scenario(args.fleet)
        inv = with_systemd_versions(load_inventory(args.inventory, fleet), probe_systemd)
        uvs = parse_uv(args.uv) if args.command == "install" else {}
        for arch, uv in uvs.items():
            check_uv(arch, uv)  # before anything is rendered or built
        hosts = render(fleet, inv, Sources(_fleet_text(args.fleet), Pki(Path(args.pki))))
    except (OSError, ValueError) as e:  # FleetConfigError, InventoryError, DistError: ValueErrors; ProbeError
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
            built, dist = Path(tmp) / "build", Path(tmp) / "dist"
            built.mkdir()
            if args.wheel:
                shutil.copy2(args.wheel, built)
            else:
                build_wheel(built, run)
            arches = {h.arch for h in hosts if h.ssh and (not args.only or h.name in args.only)}
            wheels = sorted(built.glob("*.whl"))
            wheelhouse = Path(args.wheelhouse) if args.wheelhouse else None
            constraints = CONSTRAINTS.read_text(encoding="utf-8")
            for arch, names in assemble(dist, arches, wheels, uvs, wheelhouse, constraints).items():
                print(f"dist/{arch}: {' '.join(names) or '(nothing)'}")
            for cmd in install_commands(root, hosts, dist, inv.prefix, args.only):
                run(cmd)
    except subprocess.CalledProcessError as e:
        print(f"onboard-deploy: failed ({e.returncode}): {shlex.join(e.cmd)}", file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as e:  # DistError is a ValueError
        print(f"onboard-deploy: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
