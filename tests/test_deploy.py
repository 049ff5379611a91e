"""The command ``onboard-deploy`` (deploy/provision.py): render twice, the install's dry run (its commands
printed, never run here), and one-line errors with exit code 2."""

from __future__ import annotations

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
    uv = tmp_path / "uv"
    uv.write_bytes(b"an aarch64 uv binary")
    (tmp_path / "wheelhouse").mkdir()
    (tmp_path / "wheelhouse" / "eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl").write_bytes(b"zenoh")
    dry = deploy_cli(
        "install",
        *common,
        "--dry-run",
        "--wheel",
        str(wheel),
        "--uv",
        str(uv),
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
