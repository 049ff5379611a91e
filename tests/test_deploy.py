"""The command ``onboard-deploy`` (deploy/provision.py): render twice, the install's dry run (its commands
printed, never run here) with per-architecture uv binaries and wheelhouse, and one-line errors with exit
code 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from test_inventory import EXAMPLE, FLEET, FLEET_FILE, inventory
from test_render import fleet_pki

from deploy.certs import Pki
from deploy.render import Sources, render


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return fleet_pki(tmp_path_factory.mktemp("pki"))


def elf(machine: int) -> bytes:
    """The start of a little-endian 64-bit ELF executable for ``machine`` (183: aarch64, 62: x86_64)."""
    return b"\x7fELF\x02\x01\x01" + bytes(9) + (2).to_bytes(2, "little") + machine.to_bytes(2, "little")


def deploy_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.provision", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_render_twice_and_install_dry_run(tmp_path: Path, pki: Pki) -> None:
    common = [
        "--fleet",
        "paper-experiment",
        "--inventory",
        str(EXAMPLE),
        "--pki",
        str(pki.directory),
        "--root",
        str(tmp_path / "stage"),
    ]
    first = deploy_cli("render", *common)
    assert first.returncode == 0, first.stderr
    n_files = sum(len(h.files) for h in render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki)))
    assert f"{n_files} file(s) changed" in first.stdout
    second = deploy_cli("render", *common)
    assert second.returncode == 0 and second.stdout.strip().endswith("0 file(s) changed"), second.stdout
    wheel = tmp_path / "formation_onboard-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"not really a wheel")
    uv_arm, uv_x86 = tmp_path / "uv-aarch64", tmp_path / "uv-x86_64"
    uv_arm.write_bytes(elf(183) + b"an aarch64 uv binary")
    uv_x86.write_bytes(elf(62) + b"an x86_64 uv binary")
    house = tmp_path / "wheelhouse"
    house.mkdir()
    arm = "eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl"
    x86 = "eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl"
    pure = "structlog-26.1.0-py3-none-any.whl"
    for name in (arm, x86, pure):
        (house / name).write_bytes(b"a wheel")
    dry = deploy_cli(
        "install",
        *common,
        "--dry-run",
        "--wheel",
        str(wheel),
        "--uv",
        f"aarch64={uv_arm}",
        "--uv",
        f"x86_64={uv_x86}",
        "--wheelhouse",
        str(tmp_path / "wheelhouse"),
        "--only",
        "robot-2",
        "--only",
        "router",
    )
    assert dry.returncode == 0, dry.stderr
    runs = [line for line in dry.stdout.splitlines() if line.startswith("would run: ")]
    assert len(runs) == 6  # per host: rsync tree, rsync wheel, ssh bootstrap
    assert any("rsync" in r and "jetson@192.0.2.12:/tmp/onboard-stage/" in r for r in runs)
    assert any(
        r.endswith(
            "ubuntu@192.0.2.1 sudo -n sh /tmp/onboard-stage/opt/onboard/deploy/bootstrap.sh "
            "/tmp/onboard-stage"
        )
        for r in runs
    )
    assert not any("192.0.2.10" in r for r in runs)
    # each architecture's hosts get its uv and wheels, and the pure ones (robot-2: aarch64, router: x86_64)
    dists = dict(line.split(": ", 1) for line in dry.stdout.splitlines() if line.startswith("dist/"))
    assert dists == {
        "dist/aarch64": " ".join(sorted([arm, wheel.name, pure, "uv"])),
        "dist/x86_64": " ".join(sorted([x86, wheel.name, pure, "uv"])),
    }
    assert any("/dist/aarch64/ jetson@192.0.2.12:/tmp/onboard-stage/dist/" in r for r in runs)
    assert any("/dist/x86_64/ ubuntu@192.0.2.1:/tmp/onboard-stage/dist/" in r for r in runs)


def test_cli_errors_are_one_line_exit_2(tmp_path: Path, pki: Pki) -> None:
    bad = tmp_path / "inv.yaml"
    bad.write_text("robots: {0: a}\nrouter: {address: 192.0.2.1}\n")
    out = deploy_cli(
        "render",
        "--fleet",
        "paper-experiment",
        "--inventory",
        str(bad),
        "--pki",
        str(pki.directory),
        "--root",
        str(tmp_path / "stage"),
    )
    assert (
        out.returncode == 2
        and len(out.stderr.strip().splitlines()) == 1
        and "missing [1, 2, 3]" in out.stderr
    )
    out = deploy_cli(
        "render",
        "--fleet",
        "paper-experiment",
        "--inventory",
        str(EXAMPLE),
        "--pki",
        str(tmp_path / "nopki"),
        "--root",
        str(tmp_path / "stage"),
    )
    assert out.returncode == 2 and "onboard-certs" in out.stderr
    assert not (tmp_path / "stage").exists()


def test_cli_refuses_inputs_of_another_architecture_or_version(tmp_path: Path, pki: Pki) -> None:
    """A uv binary for the wrong architecture, a wheel for no architecture of the fleet, and a wheelhouse
    wheel of a version the constraints file does not pin: one line naming the flag and the file, exit 2."""
    wheel = tmp_path / "formation_onboard-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"wheel")
    common = ["--fleet", "paper-experiment", "--inventory", str(EXAMPLE), "--pki", str(pki.directory),
              "--root", str(tmp_path / "stage"), "--dry-run", "--wheel", str(wheel)]  # fmt: skip
    uv = tmp_path / "uv"
    uv.write_bytes(elf(62))
    out = deploy_cli("install", *common, "--uv", f"aarch64={uv}")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert f"--uv aarch64={uv}: an executable for x86_64, not for aarch64" in out.stderr
    assert not (tmp_path / "stage").exists()  # refused before rendering anything
    out = deploy_cli("install", *common, "--uv", str(uv))
    assert out.returncode == 2 and "--uv: expected ARCH=FILE" in out.stderr
    for name, says in (
        ("numpy-2.2.6-cp311-cp311-win_amd64.whl", "platform tag 'win_amd64' is for none of aarch64, x86_64"),
        ("eclipse_zenoh-1.9.0-cp39-abi3-linux_aarch64.whl", "pins eclipse-zenoh==1.10.2, not 1.9.0"),
    ):
        house = tmp_path / name.split("-")[0]
        house.mkdir()
        (house / name).write_bytes(b"wheel")
        out = deploy_cli("install", *common, "--wheelhouse", str(house))
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert f"--wheelhouse: {name}: " in out.stderr and says in out.stderr, out.stderr


def test_cli_asks_the_hosts_for_their_systemd_version(tmp_path: Path, pki: Pki) -> None:
    """An inventory without ``systemd``: each host is asked over ssh (a stub ssh here: the robots answer
    systemd 245, the router 249) and gets the drop-ins of its version; a host that cannot be asked is an
    error naming the field."""
    import yaml

    data = yaml.safe_load(EXAMPLE.read_text())
    del data["systemd"], data["router"]["systemd"]
    inv = tmp_path / "inv.yaml"
    inv.write_text(yaml.safe_dump(data))
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "ssh").write_text(
        '#!/bin/sh\ncase "$*" in\n  *ubuntu@192.0.2.1*) echo "systemd 249 (249.11-0ubuntu3)" ;;\n'
        '  *192.0.2.13*) echo "ssh: connect to host 192.0.2.13 port 22: No route to host" >&2; exit 255 ;;\n'
        '  *) echo "systemd 245 (245.4-4ubuntu3.22)"; echo "+PAM +AUDIT" ;;\nesac\n'
    )
    (bindir / "ssh").chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
    args = ["--fleet", "paper-experiment", "--inventory", str(inv), "--pki", str(pki.directory)]
    out = subprocess.run(
        [sys.executable, "-m", "deploy.provision", "render", *args, "--root", str(tmp_path / "stage")],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert (
        "robots.3.systemd: not in the inventory, and ssh" in out.stderr and "No route to host" in out.stderr
    )
    assert not (tmp_path / "stage").exists()
    data["robots"][3] = {**data["robots"][3], "systemd": 237}
    inv.write_text(yaml.safe_dump(data))
    out = subprocess.run(
        [sys.executable, "-m", "deploy.provision", "render", *args, "--root", str(tmp_path / "stage")],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    stage = tmp_path / "stage"
    assert (stage / "robot-1/etc/systemd/system/onboard@.service.d/50-hardening-v245.conf").exists()
    assert not (stage / "robot-3/etc/systemd/system/onboard@.service.d").exists()  # 237: the base only
    assert (stage / "router/etc/systemd/system/onboard-router.service.d/50-hardening-v245.conf").exists()
