"""``onboard-deploy doctor`` (deploy/doctor.py): each check passing and failing on facts of a staging root
rendered by onboard-deploy with the test PKI, the mTLS check against a real TLS server on 127.0.0.1, the
probes of the ssh collector run here by sh, and the command's lines and exit codes."""

from __future__ import annotations

import dataclasses
import datetime as dt
import platform
import select
import socket
import ssl
import subprocess
import sys
import threading
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

pytest.importorskip("cryptography")

from test_inventory import EXAMPLE, FLEET, FLEET_FILE, inventory

from deploy import doctor
from deploy.certs import Pki, ensure_pki, robot_cn
from deploy.doctor import FAIL, PASS, WARN, Facts, Tls, Venv
from deploy.render import Sources, render
from deploy.stage import apply

REPO = Path(__file__).resolve().parents[1]
ROBOT = 1
TRACKING_OK = """Reference ID    : C0000201 (192.0.2.1)
Stratum         : 3
Leap status     : Normal
System time     : 0.000012345 seconds fast of NTP time
"""
GOOD_FACTS = {
    "glibc": "2.27",
    "systemd": 237,
    "arch": "aarch64",
    "stm32": {"present": True, "group": "dialout"},
    "chronyc_tracking": TRACKING_OK,
}


class TlsServer:
    """A TLS server on 127.0.0.1 that asks for a client certificate of ``client_ca`` and then waits for the
    client to talk (as a Zenoh router does), in a thread."""

    def __init__(self, cert: Path, key: Path, client_ca: Path) -> None:
        self.ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        self.ctx.load_cert_chain(cert, key)
        self.ctx.load_verify_locations(client_ca)
        self.ctx.verify_mode = ssl.CERT_REQUIRED
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.stop = False
        self.handshakes_ok = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop:
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            conn, _ = self.sock.accept()
            threading.Thread(target=self._one, args=(conn,), daemon=True).start()

    def _one(self, conn: socket.socket) -> None:
        conn.settimeout(5)
        try:
            with self.ctx.wrap_socket(conn, server_side=True) as s:
                self.handshakes_ok += 1
                s.recv(1)  # until the client goes
        except OSError:
            pass

    def close(self) -> None:
        self.stop = True
        self.thread.join(2)
        self.sock.close()


@dataclasses.dataclass
class World:
    pki: Pki
    other: Pki  # another fleet's PKI
    server: TlsServer
    stage: Path  # the staging root of every host
    root: Path  # robot 1's tree


def _venv(where: Path, paths: list[str]) -> None:
    """A real venv (no pip) whose site-packages see ``paths`` (the checkout and its .venv's packages)."""
    venv.create(where, with_pip=False, symlinks=True)
    site = next(where.glob("lib/python*/site-packages"))
    (site / "doctor-test.pth").write_text("".join(f"{p}\n" for p in paths))


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    base = tmp_path_factory.mktemp("doctor")
    ids = [r.id for r in FLEET.robots]
    ensure_pki(base / "pki", ids, fleet_name=FLEET.name, router_names=("127.0.0.1", "localhost"))
    ensure_pki(base / "other", ids, fleet_name="other", router_names=("127.0.0.1", "localhost"))
    pki, other = Pki(base / "pki"), Pki(base / "other")
    server = TlsServer(pki.cert("router"), pki.key("router"), pki.ca_cert)
    example = yaml.safe_load(EXAMPLE.read_text())
    router = dict(example["router"], address="127.0.0.1", port=server.port)  # the example's, dialled here
    inv = inventory(router=router, time=dict(example["time"], source="127.0.0.1"))
    stage = base / "stage"
    apply(stage, render(FLEET, inv, Sources(FLEET_FILE.read_bytes(), pki)))
    root = stage / robot_cn(ROBOT)
    (root / "etc" / "os-release").write_text('NAME="Ubuntu"\nPRETTY_NAME="Ubuntu 18.04.6 LTS"\n')
    (root / doctor.FACTS_FILE).write_text(yaml.safe_dump(GOOD_FACTS))
    site_packages = [str(p) for p in (REPO / ".venv").glob("lib/python*/site-packages")] or [
        p for p in sys.path if p.endswith("site-packages")
    ]
    _venv(root / "opt" / "onboard" / "venv", [str(REPO), *site_packages])
    wheel = next((root / "opt" / "onboard" / "venv").glob("lib/python*/site-packages")) / (
        "eclipse_zenoh-1.10.2.dist-info"
    )
    wheel.mkdir()
    (wheel / "WHEEL").write_text("Wheel-Version: 1.0\nRoot-Is-Purelib: false\nTag: cp39-abi3-linux_aarch64\n")
    try:
        yield World(pki, other, server, stage, root)
    finally:
        server.close()


@pytest.fixture(scope="module")
def good(world: World) -> Facts:
    return doctor.collect_root(world.root)


def by_name(results: list[doctor.Result]) -> dict[str, doctor.Result]:
    return {r.check: r for r in results}


def test_a_good_staging_root_passes_every_check(world: World, good: Facts) -> None:
    results = doctor.diagnose(good)
    assert [r.status for r in results] == [PASS] * len(doctor.CHECKS), [r.lines() for r in results]
    r = by_name(results)
    assert r["glibc"].detail == "2.27 (Ubuntu 18.04.6 LTS)"
    assert r["venv"].detail.startswith("/opt/onboard/venv: Python ")
    assert r["router mTLS"].detail.startswith(f"127.0.0.1:{world.server.port}: TLS")
    assert good.robot_id == ROBOT and good.robot_key_pem is not None


# -- one check at a time, passing and failing


@pytest.mark.parametrize(("glibc", "status"), [("2.27", PASS), ("2.35", PASS), ("2.12", FAIL), (None, FAIL)])
def test_glibc(good: Facts, glibc: str | None, status: str) -> None:
    assert doctor.check_glibc(dataclasses.replace(good, glibc=glibc)).status == status


@pytest.mark.parametrize(
    ("tags", "glibc", "status", "says"),
    [
        (("cp39-abi3-manylinux_2_17_aarch64",), "2.27", PASS, "glibc <= 2.27"),
        (("cp39-abi3-linux_aarch64",), "2.27", PASS, "built for the glibc it was built on"),
        (("cp39-abi3-manylinux_2_28_aarch64",), "2.27", FAIL, "needs glibc 2.28, the target has 2.27"),
        (("cp39-abi3-manylinux_2_28_aarch64",), "2.35", PASS, "glibc <= 2.35"),
        (("cp39-abi3-manylinux2014_aarch64",), "2.27", PASS, "glibc <= 2.27"),
        (("cp39-abi3-manylinux_2_17_x86_64",), "2.27", FAIL, "is for x86_64, not aarch64"),
    ],
)
def test_zenoh_wheel_tag_against_the_glibc(
    good: Facts, tags: tuple[str, ...], glibc: str, status: str, says: str
) -> None:
    r = doctor.check_zenoh_wheel(dataclasses.replace(good, glibc=glibc, zenoh_wheels=(("installed", tags),)))
    assert r.status == status and says in r.detail, r
    if status == FAIL:
        assert "--wheelhouse" in r.fix


def test_zenoh_wheel_missing_is_a_warning(good: Facts) -> None:
    assert doctor.check_zenoh_wheel(dataclasses.replace(good, zenoh_wheels=())).status == WARN


def test_a_staged_wheelhouse_wheel_is_judged_too(world: World, tmp_path: Path) -> None:
    dist = world.root / "dist"
    dist.mkdir()
    try:
        (dist / "eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_28_aarch64.whl").write_bytes(b"")
        r = doctor.check_zenoh_wheel(doctor.collect_root(world.root))
    finally:
        for p in dist.iterdir():
            p.unlink()
        dist.rmdir()
    assert r.status == FAIL and "staged eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_28_aarch64.whl" in r.detail


@pytest.mark.parametrize(("version", "status"), [(237, PASS), (249, PASS), (229, FAIL), (None, FAIL)])
def test_systemd(good: Facts, version: int | None, status: str) -> None:
    assert doctor.check_systemd(dataclasses.replace(good, systemd=version)).status == status


def test_venv_missing_fails(good: Facts) -> None:
    r = doctor.check_venv(dataclasses.replace(good, venv=Venv("/opt/onboard/venv", False)))
    assert r.status == FAIL and "no /opt/onboard/venv/bin/python" in r.detail and r.fix


def test_venv_whose_imports_fail_is_found_by_running_it(tmp_path: Path) -> None:
    # a real venv that sees the checkout but not zenoh or pyserial
    _venv(tmp_path / "opt" / "onboard" / "venv", [str(REPO)])
    facts = doctor.collect_root(tmp_path)
    assert facts.venv is not None and facts.venv.python and facts.venv.imported is None
    r = doctor.check_venv(facts)
    assert r.status == FAIL and "No module named" in r.detail, r


def test_venv_with_an_old_python_fails(good: Facts) -> None:
    old = Venv("/opt/onboard/venv", True, "0.1.0 3.6.9")
    assert doctor.check_venv(dataclasses.replace(good, venv=old)).status == FAIL


@pytest.mark.parametrize(
    ("present", "group", "status"),
    [(True, "dialout", PASS), (False, None, FAIL), (True, "root", FAIL), (None, None, FAIL)],
)
def test_stm32(good: Facts, present: bool | None, group: str | None, status: str) -> None:
    r = doctor.check_stm32(dataclasses.replace(good, stm32_present=present, stm32_group=group))
    assert r.status == status


@pytest.mark.parametrize(
    ("tracking", "status", "says"),
    [
        (TRACKING_OK, PASS, "0.012 ms fast"),
        (TRACKING_OK.replace("Normal", "Not synchronised"), FAIL, "not synchronised"),
        (TRACKING_OK.replace("0.000012345 seconds fast", "0.052000000 seconds slow"), FAIL, "52.000 ms slow"),
        ("506 Cannot talk to daemon\n", FAIL, "no leap status"),
        (None, FAIL, "no chronyc tracking output"),
    ],
)
def test_chrony(good: Facts, tracking: str | None, status: str, says: str) -> None:
    r = doctor.check_chrony(dataclasses.replace(good, chrony_tracking=tracking))
    assert r.status == status and says in r.detail, r


def test_certificate_passes_for_its_robot(good: Facts) -> None:
    r = doctor.check_certificate(good)
    assert r.status == PASS and r.detail.startswith(f"{robot_cn(ROBOT)}, signed by ")


def test_certificate_of_another_robot_fails(good: Facts) -> None:
    r = doctor.check_certificate(dataclasses.replace(good, robot_id=ROBOT + 1))
    assert r.status == FAIL and f"this is {robot_cn(ROBOT + 1)}" in r.detail


def test_certificate_not_of_the_fleet_ca_fails(world: World, good: Facts) -> None:
    r = doctor.check_certificate(dataclasses.replace(good, ca_pem=world.other.ca_cert.read_bytes()))
    assert r.status == FAIL and "not signed by the fleet CA" in r.detail


def test_certificate_with_the_wrong_key_fails(world: World, good: Facts) -> None:
    key = world.pki.key(robot_cn(ROBOT + 1)).read_bytes()
    r = doctor.check_certificate(dataclasses.replace(good, robot_key_pem=key))
    assert r.status == FAIL and "not the key of robot.pem" in r.detail


@pytest.mark.parametrize(("days", "says"), [(810, "expires in"), (900, "expired"), (-1, "not valid before")])
def test_certificate_expiring_expired_or_not_yet_valid_fails(good: Facts, days: int, says: str) -> None:
    # the leaf certificates are issued for 825 days (deploy/certs.py DEFAULT_DAYS); the clock is a fact
    later = dataclasses.replace(good, now=good.now + dt.timedelta(days=days))
    r = doctor.check_certificate(later)
    assert r.status == FAIL and says in r.detail, r


def test_certificate_missing_fails(good: Facts) -> None:
    r = doctor.check_certificate(dataclasses.replace(good, robot_pem=None))
    assert r.status == FAIL and "robot.pem" in r.detail


def test_router_refusing_the_robots_certificate_fails(world: World, good: Facts) -> None:
    # a router that trusts another fleet's CA for its clients: the handshake's end is the refusal
    strict = TlsServer(world.pki.cert("router"), world.pki.key("router"), world.other.ca_cert)
    try:
        certs = world.root / "etc" / "onboard" / "certs"
        tls = doctor.tls_probe(
            "127.0.0.1", strict.port, str(certs / "robot.pem"), str(certs / "robot.key"),
            str(certs / "ca.pem"), 2.0,
        )  # fmt: skip
    finally:
        strict.close()
    r = doctor.check_router(dataclasses.replace(good, tls=tls))
    assert not tls.ok and r.status == FAIL and "refused" in r.detail, r


def test_router_of_another_fleet_fails(world: World, good: Facts) -> None:
    foreign = TlsServer(world.other.cert("router"), world.other.key("router"), world.other.ca_cert)
    try:
        certs = world.root / "etc" / "onboard" / "certs"
        tls = doctor.tls_probe(
            "127.0.0.1", foreign.port, str(certs / "robot.pem"), str(certs / "robot.key"),
            str(certs / "ca.pem"), 2.0,
        )  # fmt: skip
    finally:
        foreign.close()
    assert not tls.ok and "router's certificate" in tls.detail, tls


def test_router_not_listening_fails_within_the_timeout(world: World, good: Facts) -> None:
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]  # closed when the probe runs
    certs = world.root / "etc" / "onboard" / "certs"
    tls = doctor.tls_probe(
        "127.0.0.1", port, str(certs / "robot.pem"), str(certs / "robot.key"), str(certs / "ca.pem"), 2.0
    )
    r = doctor.check_router(dataclasses.replace(good, tls=tls))
    assert r.status == FAIL and f"127.0.0.1:{port}" in r.detail and r.fix


def test_router_unknown_fails(good: Facts) -> None:
    assert doctor.check_router(dataclasses.replace(good, tls=None)).status == FAIL


def test_router_address_from_the_inventory(world: World, tmp_path: Path) -> None:
    inv = yaml.safe_load(EXAMPLE.read_text())
    inv["router"] = {"address": "127.0.0.1", "port": world.server.port}
    path = tmp_path / "inv.yaml"
    path.write_text(yaml.safe_dump(inv))
    facts = doctor.collect_root(world.root, inventory=str(path))
    assert facts.tls == Tls(f"127.0.0.1:{world.server.port}", True, facts.tls.detail if facts.tls else "")
    inv["router"]["port"] = 1  # nobody there
    path.write_text(yaml.safe_dump(inv))
    assert doctor.check_router(doctor.collect_root(world.root, inventory=str(path))).status == FAIL


# -- the ssh collector's probes, run here by sh; the robot's TLS probe as the robot runs it


def test_the_remote_probes_run_by_sh_give_this_machines_facts() -> None:
    out = subprocess.run(
        ["sh", "-c", doctor._remote_script("/nonexistent")], capture_output=True, text=True, timeout=60
    ).stdout
    facts = doctor.facts_from_remote("here", out, dt.datetime.now(dt.timezone.utc), "/nonexistent")
    libc, version = platform.libc_ver()
    if libc == "glibc":
        assert facts.glibc == version
    assert facts.arch == platform.machine()
    assert facts.venv == Venv("/nonexistent/venv", False)
    assert facts.stm32_present is Path("/dev/stm32").exists()
    assert facts.robot_id is None and facts.robot_pem is None  # no /etc/onboard here


def test_remote_facts_parse_a_robots_answers() -> None:
    sections = {
        "os": (0, 'PRETTY_NAME="Ubuntu 18.04.6 LTS"\n'),
        "glibc": (0, "glibc 2.27\n"),
        "systemd": (0, "systemd 237\n"),
        "arch": (0, "aarch64\n"),
        "stm32": (0, "character special file dialout\n"),
        "chrony": (0, TRACKING_OK),
        "env": (0, "ONBOARD_ID=3\nONBOARD_ROLE=follower\n"),
        "venv": (0, "0.1.0 3.11.9\n"),
        "wheels": (0, "Tag: cp39-abi3-linux_aarch64\neclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl\n"),
        "ca": (1, "cat: /etc/onboard/certs/ca.pem: No such file or directory\n"),
    }
    out = "".join(f"@@doctor {n}\n{t}@@rc {rc}\n" for n, (rc, t) in sections.items())
    f = doctor.facts_from_remote("jetson@robot-3", out, dt.datetime.now(dt.timezone.utc))
    assert (f.glibc, f.systemd, f.arch, f.robot_id) == ("2.27", 237, "aarch64", 3)
    assert f.stm32_present and f.stm32_group == "dialout" and f.ca_pem is None
    assert f.venv == Venv("/opt/onboard/venv", True, "0.1.0 3.11.9")
    assert [w for w, _ in f.zenoh_wheels] == [
        "installed eclipse-zenoh",
        "staged eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl",
    ]
    assert doctor.check_venv(f).status == PASS and doctor.check_chrony(f).status == PASS


def test_the_robots_tls_probe_command(world: World) -> None:
    certs = world.root / "etc" / "onboard" / "certs"
    args = [
        "127.0.0.1",
        str(world.server.port),
        *(str(certs / n) for n in ("robot.pem", "robot.key", "ca.pem")),
    ]
    ok = subprocess.run(
        [sys.executable, "-m", "deploy.doctor", "probe-tls", *args, "2"], capture_output=True, text=True
    )
    assert ok.returncode == 0 and ok.stdout.startswith("ok TLS"), ok
    args[1] = "1"
    bad = subprocess.run(
        [sys.executable, "-m", "deploy.doctor", "probe-tls", *args, "2"], capture_output=True, text=True
    )
    assert bad.returncode == 1 and bad.stdout.startswith("fail "), bad


# -- the command


def deploy_doctor(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.provision", "doctor", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_command_on_a_good_root_prints_one_line_per_check_and_exits_0(world: World) -> None:
    res = deploy_doctor("--root", str(world.root))
    assert res.returncode == 0, res.stdout + res.stderr
    lines = res.stdout.splitlines()
    checks = [line for line in lines if line.split(" ", 1)[0] in (PASS, FAIL, WARN)]
    assert len(checks) == len(doctor.CHECKS) and all(line.startswith("PASS ") for line in checks)
    assert lines[-1] == "ready for the first run"


def test_command_exits_1_on_a_failure_and_says_the_fix(world: World, tmp_path: Path) -> None:
    facts = dict(GOOD_FACTS, chronyc_tracking=TRACKING_OK.replace("Normal", "Not synchronised"))
    (world.root / doctor.FACTS_FILE).write_text(yaml.safe_dump(facts))
    try:
        res = deploy_doctor("--root", str(world.root))
    finally:
        (world.root / doctor.FACTS_FILE).write_text(yaml.safe_dump(GOOD_FACTS))
    assert res.returncode == 1, res.stdout
    lines = res.stdout.splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith("FAIL chrony: not synchronised"))
    assert lines[i + 1].startswith("  fix: chronyc sources")
    assert lines[-1] == "1 check(s) failed"


@pytest.mark.parametrize(
    ("args", "says"),
    [
        ((), "give either HOST or --root DIR"),
        (("--root", "/nonexistent/stage"), "--root /nonexistent/stage: no such directory"),
        (("robot", "--root", "/tmp"), "give either HOST or --root DIR"),
    ],
)
def test_command_usage_errors_are_one_line_exit_2(args: tuple[str, ...], says: str) -> None:
    res = deploy_doctor(*args)
    assert res.returncode == 2 and res.stderr.strip() == f"onboard-deploy doctor: {says}", res.stderr


def test_a_bad_facts_file_is_one_line_exit_2(tmp_path: Path) -> None:
    (tmp_path / doctor.FACTS_FILE).write_text("glibc: 2.27\nsytemd: 237\n")
    res = deploy_doctor("--root", str(tmp_path))
    assert res.returncode == 2 and "unknown key(s) ['sytemd']" in res.stderr and res.stderr.count("\n") == 1
