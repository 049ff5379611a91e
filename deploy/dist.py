"""What each architecture's hosts get in ``dist/``: the project's wheel (pure Python, for all), the uv binary
given for that architecture (``--uv ARCH=FILE``, checked by its ELF header), and the wheels of the
wheelhouse (``--wheelhouse DIR``) whose platform tag is that architecture's or ``any``, selected by their
file names. A host gets ``dist/<its architecture>/`` only (:func:`deploy.remote.install_commands`), so it
never gets a wheel or a uv binary of another architecture. The wheelhouse's wheels must have the versions
the constraints file pins (``deploy/constraints.txt``), so that a fleet never mixes them.
"""

from __future__ import annotations

import re
import shutil
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from deploy.inventory import ARCHITECTURES

ELF_MACHINES = {183: "aarch64", 62: "x86_64"}
"""ELF ``e_machine`` -> architecture (EM_AARCH64, EM_X86_64)."""


class DistError(ValueError):
    """A ``--uv``, ``--wheel`` or ``--wheelhouse`` input that does not fit; the message names the flag."""


def parse_uv(values: Sequence[str]) -> dict[str, Path]:
    """``--uv ARCH=FILE`` (repeatable, one per architecture) -> {arch: file}."""
    out: dict[str, Path] = {}
    for v in values:
        arch, sep, file = v.partition("=")
        if not sep or arch not in ARCHITECTURES or not file:
            raise DistError(
                f"--uv: expected ARCH=FILE with ARCH one of {', '.join(ARCHITECTURES)}, got {v!r}"
            )
        if arch in out:
            raise DistError(f"--uv: {arch} given twice ({out[arch]} and {file})")
        out[arch] = Path(file)
    return out


def elf_arch(head: bytes) -> str | None:
    """The architecture an ELF file's header (its first 20 bytes) names; None: not an ELF file."""
    if len(head) < 20 or head[:4] != b"\x7fELF" or head[5] not in (1, 2):
        return None
    (machine,) = struct.unpack("<H" if head[5] == 1 else ">H", head[18:20])
    return ELF_MACHINES.get(machine, f"ELF machine {machine}")


def check_uv(arch: str, path: Path) -> None:
    try:
        with path.open("rb") as f:
            head = f.read(20)
    except OSError as e:
        raise DistError(f"--uv {arch}={path}: cannot read it: {e.strerror or e}") from None
    got = elf_arch(head)
    if got != arch:
        what = "not an ELF executable" if got is None else f"an executable for {got}"
        raise DistError(f"--uv {arch}={path}: {what}, not for {arch}")


def normalize(name: str) -> str:
    """A distribution's name as PEP 503 compares them."""
    return re.sub(r"[-_.]+", "-", name).lower()


def wheel_parts(name: str, flag: str) -> tuple[str, str, str]:
    """A wheel's file name -> (distribution, version, platform tag)."""
    parts = name.removesuffix(".whl").split("-")
    if not name.endswith(".whl") or len(parts) not in (5, 6):
        raise DistError(f"{flag}: {name}: not a wheel's file name (NAME-VERSION-PYTHON-ABI-PLATFORM.whl)")
    return normalize(parts[0]), parts[1], parts[-1]


def wheel_arch(name: str, flag: str = "--wheelhouse") -> str | None:
    """The architecture a wheel is for, from its platform tag(s); None: any (pure Python)."""
    _, _, platform = wheel_parts(name, flag)
    tags = platform.split(".")
    if tags == ["any"]:
        return None
    arches = {a for tag in tags for a in ARCHITECTURES if tag == a or tag.endswith(f"_{a}")}
    if len(arches) != 1:
        raise DistError(
            f"{flag}: {name}: platform tag {platform!r} is for none of {', '.join(ARCHITECTURES)}"
        )
    return arches.pop()


def pins(constraints: str) -> dict[str, str]:
    """The ``name==version`` lines of a constraints file -> {normalized name: version}."""
    out: dict[str, str] = {}
    for line in constraints.splitlines():
        m = re.match(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([^\s;#]+)", line)
        if m:
            out[normalize(m.group(1))] = m.group(2)
    return out


def assemble(
    out: Path,
    arches: Iterable[str],
    wheels: Sequence[Path],
    uvs: Mapping[str, Path],
    wheelhouse: Path | None,
    constraints: str,
) -> dict[str, list[str]]:
    """Write ``out/<arch>/`` for each architecture: the project's ``wheels``, ``uv`` (if given for it) and the
    wheelhouse's wheels of that architecture or pure. Returns {arch: the file names}."""
    for w in wheels:
        if wheel_arch(w.name, "--wheel") is not None:
            raise DistError(f"--wheel {w.name}: the project's wheel must be pure Python (platform tag any)")
    for arch, uv in uvs.items():
        check_uv(arch, uv)
    house: list[tuple[Path, str | None]] = []
    if wheelhouse is not None:
        if not wheelhouse.is_dir():
            raise DistError(f"--wheelhouse {wheelhouse}: not a directory")
        pinned = pins(constraints)
        for whl in sorted(wheelhouse.glob("*.whl")):
            dist, version, _ = wheel_parts(whl.name, "--wheelhouse")
            if dist in pinned and pinned[dist] != version:
                raise DistError(
                    f"--wheelhouse: {whl.name}: the constraints file pins "
                    f"{dist}=={pinned[dist]}, not {version}"
                )
            house.append((whl, wheel_arch(whl.name)))
    staged: dict[str, list[str]] = {}
    for arch in sorted(set(arches)):
        d = out / arch
        d.mkdir(parents=True, exist_ok=True)
        for w in wheels:
            shutil.copy2(w, d / w.name)
        if arch in uvs:
            shutil.copy2(uvs[arch], d / "uv")
        for whl, a in house:
            if a is None or a == arch:
                shutil.copy2(whl, d / whl.name)
        staged[arch] = sorted(p.name for p in d.iterdir())
    return staged
