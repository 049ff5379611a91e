"""The distribution's metadata: the licence as an SPDX expression with its text shipped (PEP 639; setuptools
stops accepting the ``license = {text = ...}`` table after 2027-02-18)."""

import importlib.metadata
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_licence_is_an_spdx_expression_and_its_text_is_shipped() -> None:
    md = importlib.metadata.metadata("formation-onboard")
    assert md["License-Expression"] == "Apache-2.0"
    assert md.get_all("License-File") == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    for line in ("Apache License", "Version 2.0, January 2004", "END OF TERMS AND CONDITIONS"):
        assert line in text, line


@pytest.mark.slow
def test_an_installed_wheel_renders_the_fleet_without_a_checkout(tmp_path: Path) -> None:
    """Before: the unit files and the example inventory were read from the repository, so ``onboard-deploy
    render`` from an installed wheel failed. Now they are package data: build the wheel, install it into a
    directory of its own and render the paper's fleet from there, in a directory outside the checkout."""
    pytest.importorskip("cryptography")
    from test_render import fleet_pki

    dist, target = tmp_path / "dist", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(dist), str(ROOT)], check=True, timeout=300)
    (wheel,) = dist.glob("formation_onboard-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"deploy/units/onboard@.service", "deploy/inventory.example.yaml"} <= names
    subprocess.run(
        [*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True, timeout=300
    )
    pki = fleet_pki(tmp_path / "pki")
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import deploy.provision as p; "
        "print(p.__file__, file=sys.stderr); sys.exit(p.main(sys.argv[2:]))"
    )
    example = target / "deploy" / "inventory.example.yaml"
    r = subprocess.run(
        [sys.executable, "-I", "-c", code, str(target), "render", "--fleet", "paper-experiment",
         "--inventory", str(example), "--pki", str(pki.directory), "--root", str(tmp_path / "stage")],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith(str(target)), r.stderr  # the installed copy, not the checkout
    unit = (tmp_path / "stage" / "robot-1" / "etc/systemd/system/onboard@.service").read_text()
    assert unit == (ROOT / "systemd" / "onboard@.service").read_text()
