"""The simulator compiled with mypyc: the same source, built into C extension modules, for faster sweeps.

    hil-mock sim --native --scenario paper-experiment     # builds once (about 60 s on 2 cores), then runs

mypyc (part of mypy) compiles type-annotated Python modules into C extensions with the same behaviour: the
lockstep loop (``hil_mock.sim``), the plants, the sensors, the simulated network and the trace, and the
core they run (the formation maths, the FT-PPC and its comparison law, the leader, the shaper, allocation,
the values, the estimator's odometry and heading).
On this project's 2-vCPU VM that took the paper experiment's loop from 1.34 to 0.56 s of CPU (82c35c4's:
2.02 s) with a bit-identical report (``bench/bench_sim.py --native``; docs/simulator.md, "Compiled").

The build is a private copy: the packages ``onboard``, ``firmware_protocol`` and ``hil_mock`` are copied,
the modules of :data:`NATIVE_MODULES` compiled in the copy, and the copy kept under
``$HIL_NATIVE_CACHE`` (default ``$XDG_CACHE_HOME/formation-onboard/native``, i.e. ``~/.cache/...``) in a
directory named by a hash of every file of the three packages (sources and data), the Python version and
mypy's version. So a build is never stale: an edited source, another interpreter or another mypy is another
directory, built on first use. The checkout itself is never touched (no ``.so`` next to the ``.py`` that
could shadow an edit). A run with ``--native`` re-executes ``hil-mock`` with the copy first on ``sys.path``
and checks that the compiled modules are the ones loaded.

Needs mypy (the ``dev`` extra) and a C compiler with the interpreter's headers (``python3-dev`` on Debian);
without them :class:`NativeBuildError` says which is missing. The pure-Python simulator stays the default:
it is what the tests check line by line, and it needs neither.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Callable, Iterator, Sequence
from fnmatch import fnmatch
from pathlib import Path

__all__ = [
    "NATIVE_ENV",
    "NATIVE_MODULES",
    "NativeBuildError",
    "build_key",
    "cache_root",
    "check_loaded",
    "ensure_built",
    "entry",
    "reexec_argv",
]

PACKAGES = ("onboard", "firmware_protocol", "hil_mock")
"""Copied whole into the build (the compiled modules import the rest as Python)."""

NATIVE_MODULES = (
    "onboard/core/powers.py",
    "onboard/core/adaptation.py",
    "onboard/core/allocation.py",
    "onboard/core/model.py",
    "onboard/core/formation.py",
    "onboard/core/extrapolate.py",
    "onboard/core/ftppc.py",
    "onboard/core/ft.py",
    "onboard/core/laws.py",
    "onboard/core/leader.py",
    "onboard/core/shaping.py",
    "onboard/core/robot.py",
    "onboard/core/estimator/heading.py",
    "onboard/core/estimator/odometry.py",
    "hil_mock/network.py",
    "hil_mock/plant.py",
    "hil_mock/sensors.py",
    "hil_mock/report.py",
    "hil_mock/sim.py",
)
"""The simulator's loop and what it runs each tick, compiled (the profile of a pure-Python run: the robots'
decisions and the physics). The rest stays Python in the copy: the configuration and the CLI, and three
modules that pass values against their annotations on purpose, which the compiled code would refuse
(mypyc checks declared types at run time): the estimator's calibration and ``onboard/core/imu.py`` (float
means where the scale declares raw int words) and the frame checks of ``estimator/frames.py`` (their tests
pass wrong types to see the messages)."""

SETUP_NAME = "_native_setup.py"
SETUP_SCRIPT = """\
import os
from concurrent.futures import ThreadPoolExecutor

import setuptools  # noqa: F401  (first: it provides distutils)
from distutils.ccompiler import CCompiler
from mypyc.build import mypycify

_compile = CCompiler.compile


def compile_in_parallel(self, sources, *args, **kwargs):
    if len(sources) < 2:
        return _compile(self, sources, *args, **kwargs)
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        runs = pool.map(lambda source: _compile(self, [source], *args, **kwargs), sources)
        return [obj for objs in runs for obj in objs]


CCompiler.compile = compile_in_parallel
setuptools.setup(
    name="formation-native",
    ext_modules=mypycify(
        {modules!r},
        opt_level=os.environ.get("MYPYC_OPT_LEVEL", "3"),
        debug_level=os.environ.get("MYPYC_DEBUG_LEVEL", "1"),
        multi_file=True,
    ),
)
"""
"""What the build runs (``python _native_setup.py build_ext --inplace`` in the copy): mypyc's own
``python -m mypyc`` with two changes. ``multi_file``: a C file per module, not one for all of them (8 MB of C
that gcc compiled in 123 s on one core of this 2-vCPU VM); and those files compiled in parallel, one gcc per
CPU (distutils compiles an extension's sources one after the other). The whole build went from 139.5 s to
60.3 s here; the compiled loop ran 0.9 % fewer instructions (valgrind's callgrind, 10 simulated seconds of the
paper experiment; docs/simulator.md, "Compiled"). Should distutils' ``CCompiler`` ever lose ``compile``, the
build fails with that error in its message."""

NATIVE_ENV = "HIL_NATIVE_BUILD"
"""Set in the re-executed process: the build directory it must run from (checked by :func:`check_loaded`)."""

_IGNORED = ("__pycache__", "*.pyc", "*.so", "*.o", "build")
_IGNORE = shutil.ignore_patterns(*_IGNORED)


class NativeBuildError(RuntimeError):
    """The compiled simulator could not be built or loaded; the message says why and what to install."""


def _copied(root: Path) -> Iterator[Path]:
    """Every file the build copies (sources and data: the shipped scenarios too), in a fixed order."""
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*")):
            rel = p.relative_to(root)
            if p.is_file() and not any(fnmatch(part, pat) for part in rel.parts for pat in _IGNORED):
                yield p


def _mypy_version() -> str:
    try:
        from mypy.version import __version__ as v
    except ImportError as e:
        raise NativeBuildError(
            "--native needs mypy (its mypyc compiles the simulator): pip install -e '.[dev]'"
        ) from e
    return str(v)


def build_key(root: Path) -> str:
    """The build's name: a hash of every file of :data:`PACKAGES` under ``root`` that the build copies (paths
    and bytes: the sources and the data, e.g. a scenario edited in the checkout), the module list, the
    interpreter's version and ABI, and mypy's version."""
    h = hashlib.sha256()
    h.update(f"{sys.version}|{sysconfig.get_config_var('SOABI')}|{_mypy_version()}\n".encode())
    h.update("\n".join(NATIVE_MODULES).encode())
    for p in _copied(root):
        h.update(b"\0" + p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:20]


def cache_root() -> Path:
    """Where builds are kept: ``$HIL_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/formation-onboard/native``."""
    env = os.environ.get("HIL_NATIVE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "formation-onboard" / "native"


def source_root() -> Path:
    """The directory holding the running ``hil_mock`` package (a checkout or site-packages)."""
    return Path(__file__).resolve().parent.parent


def ensure_built(
    root: Path | None = None, cache: Path | None = None, announce: Callable[[Path], None] | None = None
) -> Path:
    """The build directory of the sources under ``root`` (default: :func:`source_root`), built first if it
    does not exist (``announce(directory)`` is called then, before the build). The build runs in a
    temporary directory beside it and is renamed into place when complete, so an interrupted build leaves
    nothing half-made and two concurrent builds do not mix."""
    root = root or source_root()
    cache = cache or cache_root()
    dest = cache / build_key(root)
    if (dest / "BUILT").exists():
        return dest
    if announce is not None:
        announce(dest)
    header = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not header.exists():
        raise NativeBuildError(
            f"--native needs the interpreter's C headers ({header} is missing): e.g. apt-get install "
            "python3-dev"
        )
    cache.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".build-", dir=cache))
    try:
        for pkg in PACKAGES:
            shutil.copytree(root / pkg, work / pkg, ignore=_IGNORE)
        (work / SETUP_NAME).write_text(SETUP_SCRIPT.format(modules=list(NATIVE_MODULES)))
        out = subprocess.run(
            [sys.executable, SETUP_NAME, "build_ext", "--inplace"],
            cwd=work,
            capture_output=True,
            text=True,
            check=False,
        )
        if out.returncode != 0:
            tail = (out.stdout + out.stderr).strip().splitlines()[-15:]
            raise NativeBuildError("mypyc failed to build the simulator:\n  " + "\n  ".join(tail))
        (work / SETUP_NAME).unlink()
        for scratch in ("build", ".mypy_cache"):
            shutil.rmtree(work / scratch, ignore_errors=True)
        (work / "BUILT").write_text(" ".join(NATIVE_MODULES) + "\n")
        try:
            work.rename(dest)
        except OSError:  # another process finished the same build first: use it
            if not (dest / "BUILT").exists():
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return dest


_CHILD = (
    "import os, sys; sys.path.insert(0, os.environ[{env!r}]); sys.argv[0] = 'hil-mock'; "
    "from hil_mock.cli import entry; entry()"
)


def reexec_argv(argv: Sequence[str]) -> list[str]:
    """``hil-mock`` with the same arguments, ``--native`` removed, running from the build named in the
    environment (:func:`native_env`): the build goes first on ``sys.path``, ahead of the current directory
    that ``python -m`` and ``-c`` would put first (a checkout's own packages would win otherwise)."""
    return [sys.executable, "-c", _CHILD.format(env=NATIVE_ENV), *(a for a in argv if a != "--native")]


def native_env(build: Path) -> dict[str, str]:
    """The environment of the re-executed process: the build it runs from."""
    return dict(os.environ, **{NATIVE_ENV: str(build)})


def entry(prog: str, wanted: bool, argv: Sequence[str]) -> int | None:
    """``--native`` for a subcommand, called first in its run: in a process started by it (:data:`NATIVE_ENV`
    set), check that the build is what is loaded (None: go on; 2 and a message: it is not); otherwise, when
    ``wanted``, build if needed and run the same command (``argv``) in the build, returning its exit code (2
    and a message when the build fails); None when not wanted."""
    built = os.environ.get(NATIVE_ENV)
    try:
        if built:
            check_loaded(Path(built))
            return None
        if not wanted:
            return None

        def announce(build: Path) -> None:
            print(f"{prog}: building the compiled simulator into {build} (once per source version)",
                  file=sys.stderr, flush=True)  # fmt: skip

        build = ensure_built(announce=announce)
    except NativeBuildError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    return subprocess.call(reexec_argv(argv), env=native_env(build))


def check_loaded(build: Path) -> None:
    """Raise :class:`NativeBuildError` unless every module of :data:`NATIVE_MODULES` is the build's
    compiled extension (not a ``.py``: e.g. a ``PYTHONPATH`` entry before it)."""
    for rel in NATIVE_MODULES:
        name = rel.removesuffix(".py").replace("/", ".")
        mod = importlib.import_module(name)
        f = Path(getattr(mod, "__file__", "") or "")
        if f.suffix != ".so" or build.resolve() not in f.resolve().parents:
            raise NativeBuildError(f"{name} was loaded from {f}, not from the compiled build in {build}")
