"""The distribution's metadata: the licence as an SPDX expression with its text shipped (PEP 639; setuptools
stops accepting the ``license = {text = ...}`` table after 2027-02-18); the package data an installed
``onboard-deploy`` needs; the constraints file that CI, the robots and the router install with."""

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
    assert {"deploy/units/onboard@.service", "deploy/inventory.example.yaml", "deploy/constraints.txt",
            "deploy/docs/deploy.md", "deploy/docs/daemon.md"} <= names  # fmt: skip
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


def _pins() -> dict[str, str]:
    from deploy.dist import pins

    return pins((ROOT / "deploy" / "constraints.txt").read_text(encoding="utf-8"))


def test_the_constraints_pin_every_runtime_dependency_within_pyproject() -> None:
    """Every runtime dependency of pyproject.toml has one exact pin in deploy/constraints.txt, allowed by
    its specifier there (the file may pin what they pull in, too). The zenoh pin is the version this
    environment runs (installed with the constraints, as CI and the README do)."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    requirements = pytest.importorskip("packaging.requirements")
    from deploy.dist import normalize

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"]
    allowed = {normalize(r.name): r.specifier for r in map(requirements.Requirement, deps)}
    pins = _pins()
    assert set(allowed) <= set(pins), set(allowed) - set(pins)
    for name, spec in allowed.items():
        assert spec.contains(pins[name]), (name, pins[name], str(spec))
    assert importlib.metadata.version("eclipse-zenoh") == pins["eclipse-zenoh"]


def test_ci_and_the_readme_install_with_the_constraints() -> None:
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "pip install -q -c deploy/constraints.txt -e '.[dev,plot]'" in ci
    assert readme.count("pip install -q -c deploy/constraints.txt -e '.[dev,plot]'") == 2
    assert "pip install -q -e '.[dev,plot]'" not in ci + readme


def test_the_rendered_install_uses_the_constraints(tmp_path: Path) -> None:
    """bootstrap.sh, as rendered for robot 1 and run into a DESTDIR with the system's tools stubbed
    (tests/test_remote.py's stubs): uv installs with ``-c`` the staged constraints file, which is
    deploy/constraints.txt; a changed constraints file reinstalls."""
    import os

    pytest.importorskip("cryptography")
    from test_inventory import FLEET, FLEET_FILE, inventory
    from test_remote import STUB, UV_STUB
    from test_render import fleet_pki

    from deploy.render import Sources, render
    from deploy.stage import apply

    apply(
        tmp_path / "stage",
        render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), fleet_pki(tmp_path / "pki"))),
    )
    stage = tmp_path / "stage" / "robot-1"
    staged = stage / "opt/onboard/deploy/constraints.txt"
    assert staged.read_bytes() == (ROOT / "deploy" / "constraints.txt").read_bytes()
    (stage / "dist").mkdir()
    (stage / "dist" / "uv").write_text(UV_STUB)
    (stage / "dist" / "uv").chmod(0o755)
    (stage / "dist" / "formation_onboard-0.1.0-py3-none-any.whl").write_bytes(b"wheel")
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    for tool in ("systemctl", "udevadm", "useradd", "groupadd", "usermod", "getent", "id", "chgrp", "chown",
                 "chronyd", "apt-get", "curl"):  # fmt: skip
        (stubs / tool).write_text(STUB)
        (stubs / tool).chmod(0o755)
    log = tmp_path / "calls.log"
    env = {**os.environ, "PATH": f"{stubs}:{os.environ['PATH']}", "DESTDIR": str(tmp_path / "dest"),
           "STUB_LOG": str(log)}  # fmt: skip

    def pip_calls() -> list[str]:
        log.write_text("")
        out = subprocess.run(["sh", str(stage / "opt/onboard/deploy/bootstrap.sh"), str(stage)],
                             capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
        return [c for c in log.read_text().splitlines() if c.startswith("uv pip install")]

    (first,) = pip_calls()
    assert f" -c {staged} " in first
    assert pip_calls() == []  # nothing changed
    staged.write_text(staged.read_text() + "# a new pin\n")
    assert len(pip_calls()) == 1
