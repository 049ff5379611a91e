"""Per-architecture staging of uv and the wheels (deploy/dist.py): the platform tag and ELF header checks,
and that with the install commands no host gets a uv binary or wheel of another architecture."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy.dist import DistError, assemble, elf_arch, parse_uv, pins, wheel_arch
from deploy.remote import install_commands
from deploy.render import Host

CONSTRAINTS = Path(__file__).resolve().parents[1] / "deploy" / "constraints.txt"


def elf(machine: int, klass: int = 2, endian: int = 1) -> bytes:
    order = "little" if endian == 1 else "big"
    return (
        b"\x7fELF"
        + bytes([klass, endian, 1])
        + bytes(9)
        + (2).to_bytes(2, order)
        + machine.to_bytes(2, order)
    )


def test_wheel_arch_from_the_platform_tag() -> None:
    assert wheel_arch("eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_28_aarch64.whl") == "aarch64"
    assert wheel_arch("numpy-2.2.6-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl") == "x86_64"
    assert wheel_arch("eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl") == "aarch64"
    assert wheel_arch("structlog-26.1.0-py3-none-any.whl") is None
    assert wheel_arch("pkg-1.0-1build-py3-none-any.whl") is None  # with a build tag
    with pytest.raises(DistError, match=r"platform tag 'macosx_11_0_arm64' is for none of aarch64, x86_64"):
        wheel_arch("numpy-2.2.6-cp311-cp311-macosx_11_0_arm64.whl")
    with pytest.raises(DistError, match=r"--wheelhouse: notes.whl: not a wheel's file name"):
        wheel_arch("notes.whl")


def test_elf_arch_and_uv_flags() -> None:
    assert elf_arch(elf(183)) == "aarch64" and elf_arch(elf(62)) == "x86_64"
    assert elf_arch(elf(62, klass=1, endian=2)) == "x86_64"  # big-endian header read as such
    assert elf_arch(elf(40)) == "ELF machine 40"  # 32-bit ARM
    assert elf_arch(b"#!/bin/sh\nexec uv\n" + bytes(8)) is None
    assert parse_uv(["aarch64=a/uv", "x86_64=b/uv"]) == {"aarch64": Path("a/uv"), "x86_64": Path("b/uv")}
    for bad, match in ((["uv"], "expected ARCH=FILE"), (["arm64=uv"], "expected ARCH=FILE"),
                       (["aarch64=a", "aarch64=b"], "aarch64 given twice")):  # fmt: skip
        with pytest.raises(DistError, match=match):
            parse_uv(bad)


def test_no_host_gets_a_uv_or_wheel_of_another_architecture(tmp_path: Path) -> None:
    house = tmp_path / "house"
    house.mkdir()
    names = {
        "eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_28_aarch64.whl": "aarch64",
        "eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl": "x86_64",
        "numpy-2.2.6-cp311-cp311-manylinux_2_17_aarch64.manylinux2014_aarch64.whl": "aarch64",
        "structlog-26.1.0-py3-none-any.whl": None,
    }
    for n in names:
        (house / n).write_bytes(n.encode())
    uvs = {}
    for arch, machine in (("aarch64", 183), ("x86_64", 62)):
        uvs[arch] = tmp_path / f"uv-{arch}"
        uvs[arch].write_bytes(elf(machine) + arch.encode())
    wheel = tmp_path / "formation_onboard-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"project")
    hosts = [Host("robot-0", "jetson@r0", (), "aarch64"), Host("robot-1", "jetson@r1", (), "aarch64"),
             Host("router", "ubuntu@edge", (), "x86_64"), Host("operator", None, ())]  # fmt: skip
    dist = tmp_path / "dist"
    staged = assemble(dist, {h.arch for h in hosts if h.ssh}, [wheel], uvs, house, CONSTRAINTS.read_text())
    assert set(staged) == {"aarch64", "x86_64"}
    cmds = install_commands(tmp_path / "stage", hosts, dist, "/opt/onboard")
    for h in hosts[:3]:
        (src,) = [c[-2] for c in cmds if c[-1] == f"{h.ssh}:/tmp/onboard-stage/dist/"]
        got = sorted(p.name for p in Path(src).iterdir())
        assert wheel.name in got and "uv" in got
        assert (Path(src) / "uv").read_bytes().endswith(h.arch.encode())
        for n in got:
            if n.endswith(".whl"):
                assert wheel_arch(n) in (None, h.arch), (h.name, n)
        assert {n for n, a in names.items() if a in (None, h.arch)} <= set(got)


def test_assemble_refuses_what_does_not_fit(tmp_path: Path) -> None:
    wheel = tmp_path / "formation_onboard-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"project")
    uv = tmp_path / "uv"
    uv.write_bytes(elf(62))
    text = CONSTRAINTS.read_text()
    with pytest.raises(DistError, match=r"^--uv aarch64=.*: an executable for x86_64, not for aarch64$"):
        assemble(tmp_path / "d", ["aarch64"], [wheel], {"aarch64": uv}, None, text)
    uv.write_text("#!/bin/sh\n")
    with pytest.raises(DistError, match=r"not an ELF executable"):
        assemble(tmp_path / "d", ["x86_64"], [wheel], {"x86_64": uv}, None, text)
    native = tmp_path / "formation_onboard-0.1.0-cp311-cp311-linux_aarch64.whl"
    native.write_bytes(b"")
    with pytest.raises(DistError, match=r"must be pure Python"):
        assemble(tmp_path / "d", ["aarch64"], [native], {}, None, text)
    house = tmp_path / "house"
    house.mkdir()
    (house / "PyYAML-6.0.1-cp311-cp311-manylinux_2_17_aarch64.whl").write_bytes(b"")
    with pytest.raises(DistError, match=r"pins pyyaml==6\.0\.5, not 6\.0\.1"):
        assemble(tmp_path / "d", ["aarch64"], [wheel], {}, house, text)


def test_pins_of_the_constraints_file() -> None:
    got = pins(CONSTRAINTS.read_text())
    assert {"eclipse-zenoh", "numpy", "pyserial", "pyyaml", "structlog"} <= set(got)
    assert pins("# c\nFoo_Bar == 1.2 ; python_version < '3.12'\nbaz>=2\n") == {"foo-bar": "1.2"}
