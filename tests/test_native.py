"""hil_mock.native: the simulator compiled with mypyc (`sim --native`, `matrix --native`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil_mock import native
from hil_mock.fleetgen import grid_fleet_data

ROOT = Path(__file__).resolve().parent.parent
TIMING = {"wall_s", "speed_x"}


def _tree(tmp: Path) -> Path:
    """A copy of the three packages (what a build is made from)."""
    for pkg in native.PACKAGES:
        shutil.copytree(ROOT / pkg, tmp / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    return tmp


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil_mock.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        check=False,
    )


def _without_timing(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _without_timing(v) for k, v in x.items() if k not in TIMING}
    if isinstance(x, list):
        return [_without_timing(v) for v in x]
    return x


def test_the_build_key_follows_every_copied_file_and_nothing_else(tmp_path: Path) -> None:
    """A build is named by its sources and data: equal trees, equal keys; an edited source, an edited
    scenario or a new module, another key; caches and stale extensions in the tree do not count."""
    a = _tree(tmp_path / "a")
    key = native.build_key(a)
    assert native.build_key(_tree(tmp_path / "b")) == key
    (a / "hil_mock" / "__pycache__").mkdir(exist_ok=True)
    (a / "hil_mock" / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"junk")
    (a / "onboard" / "core" / "ftppc.cpython-311-x86_64-linux-gnu.so").write_bytes(b"stale")
    assert native.build_key(a) == key
    scenario = a / "onboard" / "scenarios" / "paper-experiment.yaml"
    scenario.write_text(scenario.read_text() + "\n# edited\n")
    edited = native.build_key(a)
    assert edited != key
    (a / "hil_mock" / "extra.py").write_text("X = 1\n")
    added = native.build_key(a)
    assert added not in (key, edited)
    sim = a / "hil_mock" / "sim.py"
    sim.write_bytes(sim.read_bytes() + b"\n")
    assert native.build_key(a) not in (key, edited, added)


def test_the_cache_is_under_xdg_or_the_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("HIL_NATIVE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert native.cache_root() == tmp_path / "xdg" / "formation-onboard" / "native"
    monkeypatch.setenv("HIL_NATIVE_CACHE", str(tmp_path / "mine"))
    assert native.cache_root() == tmp_path / "mine"


def test_pure_python_modules_are_not_taken_for_the_build(tmp_path: Path) -> None:
    """This process runs the pure-Python modules: check_loaded names the first one and where it came from."""
    with pytest.raises(native.NativeBuildError, match=r"onboard\.core\.powers was loaded from .*powers\.py"):
        native.check_loaded(tmp_path)


def test_a_process_told_to_run_a_build_that_it_does_not_load_exits_2(tmp_path: Path) -> None:
    """A child started for --native whose path does not give it the build (e.g. a PYTHONPATH entry before
    it) refuses to run pure Python under the build's name."""
    env = dict(os.environ, **{native.NATIVE_ENV: str(tmp_path)})
    out = _run("sim", "--scenario", "paper-experiment", "--duration", "1", "--quiet", env=env)
    assert out.returncode == 2
    assert "not from the compiled build" in out.stderr and "Traceback" not in out.stderr


def test_without_mypy_the_error_says_what_to_install(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['mypy'] = None\n"  # import mypy fails as if it were not installed
        "from hil_mock.cli import main\n"
        "sys.exit(main(['sim', '--native', '--scenario', 'paper-experiment', '--quiet']))\n"
    )
    env = dict(os.environ, HIL_NATIVE_CACHE=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False)
    assert out.returncode == 2
    assert "needs mypy" in out.stderr and "pip install" in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing built, nothing left


@pytest.mark.slow
def test_a_failed_compile_leaves_nothing_and_shows_the_compiler(tmp_path: Path) -> None:
    env = dict(os.environ, HIL_NATIVE_CACHE=str(tmp_path), CC="/nonexistent/cc")
    out = _run("sim", "--native", "--scenario", "paper-experiment", "--quiet", env=env)
    assert out.returncode == 2
    assert "mypyc failed to build the simulator" in out.stderr and "/nonexistent/cc" in out.stderr
    assert list(tmp_path.iterdir()) == []  # the temporary build directory is removed


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("native-cache")


@pytest.mark.slow
def test_the_compiled_simulator_gives_the_same_report(cache: Path, tmp_path: Path) -> None:
    """Built once (the second run finds it), loaded (the child checks its modules are the build's
    extensions), and bit for bit the pure-Python simulator's report for the paper experiment."""
    env = dict(os.environ, HIL_NATIVE_CACHE=str(cache))
    args = ["sim", "--scenario", "paper-experiment", "--duration", "20", "--quiet", "--check"]
    first = _run(*args, "--native", "--json", str(tmp_path / "n1.json"), env=env)
    assert first.returncode == 0, first.stderr
    assert "building the compiled simulator" in first.stderr
    builds = [d for d in cache.iterdir() if (d / "BUILT").exists()]
    assert len(builds) == 1 and list(builds[0].rglob("sim.*.so"))
    again = _run(*args, "--native", "--json", str(tmp_path / "n2.json"), env=env)
    assert again.returncode == 0 and "building" not in again.stderr
    pure = _run(*args, "--json", str(tmp_path / "p.json"))
    assert pure.returncode == 0, pure.stderr
    reports = [json.loads((tmp_path / f).read_text()) for f in ("n1.json", "n2.json", "p.json")]
    assert reports[0]["sim_s"] == pytest.approx(20.0)
    assert _without_timing(reports[0]) == _without_timing(reports[2])
    assert _without_timing(reports[1]) == _without_timing(reports[2])


def _variant_files(tmp: Path) -> dict[str, Path]:
    base = yaml.safe_load((ROOT / "onboard" / "scenarios" / "paper-experiment.yaml").read_text())
    friction = dict(base, plant={"disturbance_nm": 0.05})  # the schema's default friction, and a disturbance
    files = {"friction": tmp / "friction.yaml", "grid-40": tmp / "grid-40.yaml"}
    files["friction"].write_text(yaml.safe_dump(friction, sort_keys=False))
    files["grid-40"].write_text(yaml.safe_dump(grid_fleet_data(base, 40), sort_keys=False))
    return files


@pytest.mark.slow
def test_every_path_of_the_simulator_gives_the_same_report_compiled(cache: Path, tmp_path: Path) -> None:
    """The paths the paper experiment does not take: sensing (the estimators), an impaired network, the
    robust mode, the comparison law, friction with a disturbance, and 40 robots (the vectorised physics)."""
    files = _variant_files(tmp_path)
    variants = {
        "sensors": ["--sensors"],
        "network": ["--delay", "0.03", "--jitter", "0.01", "--loss", "0.02", "--seed", "3"],
        "robust": ["--mode", "robust", "--sensors", "--delay", "0.03", "--loss", "0.02"],
        "ft": ["--controller", "ft", "--disturbance", "0.05"],
        "friction": ["--scenario", str(files["friction"])],
        "grid-40": ["--scenario", str(files["grid-40"]), "--duration", "3"],
    }
    env = dict(os.environ, HIL_NATIVE_CACHE=str(cache))
    for name, extra in variants.items():
        args = ["sim", "--scenario", "paper-experiment", "--duration", "10", "--quiet", *extra]
        nat = _run(*args, "--native", "--json", str(tmp_path / f"{name}-n.json"), env=env)
        pure = _run(*args, "--json", str(tmp_path / f"{name}-p.json"))
        assert (nat.returncode, pure.returncode) == (0, 0), (name, nat.stderr, pure.stderr)
        n, p = (json.loads((tmp_path / f"{name}-{k}.json").read_text()) for k in ("n", "p"))
        assert _without_timing(n) == _without_timing(p), name


@pytest.mark.slow
def test_the_matrix_runs_on_the_compiled_simulator(cache: Path, tmp_path: Path) -> None:
    """``matrix --native``: its worker processes run the build too (same cells, same figures)."""
    env = dict(os.environ, HIL_NATIVE_CACHE=str(cache))
    args = ["matrix", "--scenarios", "paper-experiment", "--modes", "paper", "--conditions", "ideal"]
    args += ["--duration", "10", "--workers", "2", "--seeds", "0,1"]
    nat = _run(*args, "--native", "--json", str(tmp_path / "n.json"), env=env)
    assert nat.returncode == 0, nat.stderr
    pure = _run(*args, "--json", str(tmp_path / "p.json"))
    assert pure.returncode == 0, pure.stderr
    n, p = (json.loads((tmp_path / f).read_text()) for f in ("n.json", "p.json"))
    assert _without_timing(n) == _without_timing(p)
