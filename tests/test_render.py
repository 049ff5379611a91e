"""Rendering (deploy/render.py): every host's files for the paper's fleet, the Zenoh configurations they
hold, the real-time drop-in, the units with their install prefix, and what the render refuses."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("cryptography")

from test_inventory import FLEET, FLEET_FILE, inventory

from deploy import acl
from deploy.certs import Pki, common_name, ensure_pki, load_cert
from deploy.render import Sources, render
from deploy.stage import apply

ROBOT_FILES = {
    "etc/onboard/fleet.yaml",
    "etc/onboard/robot.env",
    "etc/onboard/zenoh.json5",
    "etc/onboard/certs/ca.pem",
    "etc/onboard/certs/robot.pem",
    "etc/onboard/certs/robot.key",
    "etc/udev/rules.d/90-onboard-stm32.rules",
    "etc/chrony/chrony.conf",
    "etc/systemd/system/onboard@.service",
    "etc/systemd/system/onboard-timesync.service",
    "etc/systemd/system/multi-user.target.wants/onboard-timesync.service",
    "opt/onboard/deploy/bootstrap.sh",
    "opt/onboard/deploy/constraints.txt",
    "opt/onboard/deploy/host.env",
    "opt/onboard/deploy/manifest.tsv",
    "opt/onboard/share/docs/deploy.md",
    "opt/onboard/share/docs/daemon.md",
}
ROUTER_FILES = {
    "etc/onboard/fleet.yaml",
    "etc/onboard/router.json5",
    "etc/onboard/certs/ca.pem",
    "etc/onboard/certs/router.pem",
    "etc/onboard/certs/router.key",
    "etc/chrony/chrony.conf",
    "etc/systemd/system/onboard-router.service",
    "etc/systemd/system/onboard-timesync.service",
    "etc/systemd/system/multi-user.target.wants/onboard-router.service",
    "etc/systemd/system/multi-user.target.wants/onboard-timesync.service",
    "opt/onboard/deploy/bootstrap.sh",
    "opt/onboard/deploy/constraints.txt",
    "opt/onboard/deploy/host.env",
    "opt/onboard/deploy/manifest.tsv",
    "opt/onboard/share/docs/deploy.md",
    # the example's router has systemd 249: the hardening drop-ins (tests/test_systemd_versions.py)
    *(f"etc/systemd/system/onboard-router.service.d/50-hardening-v{v}.conf" for v in (241, 242, 244, 245)),
}


def fleet_pki(d: Path) -> Pki:
    """The paper fleet's PKI in ``d``, the router named as the example inventory dials it (shared by the
    other deploy tests)."""
    ensure_pki(
        d, [r.id for r in FLEET.robots], fleet_name=FLEET.name, router_names=("192.0.2.1", "localhost")
    )
    return Pki(d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return fleet_pki(tmp_path_factory.mktemp("pki"))


def tree(root: Path) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for host in sorted(p for p in root.iterdir() if p.is_dir()):
        out[host.name] = {str(p.relative_to(host)) for p in host.rglob("*") if p.is_file() or p.is_symlink()}
    return out


def test_render_of_the_paper_fleet_produces_the_expected_files(tmp_path: Path, pki: Pki) -> None:
    hosts = render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
    changes = apply(tmp_path, hosts)
    assert changes and all(c.action == "create" for c in changes)
    got = tree(tmp_path)
    assert set(got) == {"robot-0", "robot-1", "robot-2", "robot-3", "router", "operator"}
    for r in FLEET.robots:
        assert got[f"robot-{r.id}"] == ROBOT_FILES | {
            f"etc/systemd/system/multi-user.target.wants/onboard@{r.id}.service"
        }
    assert got["router"] == ROUTER_FILES
    assert got["operator"] == {"zenoh.json5"}

    r1 = tmp_path / "robot-1"
    assert (r1 / "etc/onboard/fleet.yaml").read_bytes() == FLEET_FILE.read_bytes()
    env = (r1 / "etc/onboard/robot.env").read_text()
    assert "ONBOARD_ID=1\n" in env and "ONBOARD_ROLE=follower\n" in env
    assert "ONBOARD_ROLE=leader\n" in (tmp_path / "robot-0/etc/onboard/robot.env").read_text()
    assert common_name(load_cert(r1 / "etc/onboard/certs/robot.pem")) == "robot-1"
    assert (r1 / "etc/onboard/certs/ca.pem").read_bytes() == pki.ca_cert.read_bytes()
    assert stat.S_IMODE((r1 / "etc/onboard/certs/robot.key").stat().st_mode) == 0o640
    link = r1 / "etc/systemd/system/multi-user.target.wants/onboard@1.service"
    assert os.readlink(link) == "/etc/systemd/system/onboard@.service"
    manifest = (r1 / "opt/onboard/deploy/manifest.tsv").read_text()
    assert "file 0640 onboard /etc/onboard/certs/robot.key\n" in manifest

    rule = (tmp_path / "robot-0/etc/udev/rules.d/90-onboard-stm32.rules").read_text()
    assert 'ATTRS{idVendor}=="0403", ATTRS{idProduct}=="6001", ATTRS{serial}=="A10K0000"' in rule
    assert 'SYMLINK+="stm32"' in rule and 'GROUP="dialout"' in rule and 'ENV{ID_MM_DEVICE_IGNORE}="1"' in rule
    assert 'ATTR{latency_timer}="1"' in rule
    uart = (tmp_path / "robot-3/etc/udev/rules.d/90-onboard-stm32.rules").read_text()
    assert 'KERNEL=="ttyTHS1"' in uart and "latency_timer" not in uart.replace(
        "# A Jetson UART: no USB bridge, no latency timer.", ""
    )
    assert "nvgetty.service" in (tmp_path / "robot-3/opt/onboard/deploy/host.env").read_text()
    assert "nvgetty" not in (r1 / "opt/onboard/deploy/host.env").read_text()

    assert "server 192.0.2.1 iburst" in (r1 / "etc/chrony/chrony.conf").read_text()
    server = (tmp_path / "router/etc/chrony/chrony.conf").read_text()
    assert (
        "pool pool.ntp.org iburst" in server and "allow 192.0.2.0/24" in server and "local stratum" in server
    )


def test_rendered_zenoh_configs_load_and_are_mutual_tls(tmp_path: Path, pki: Pki) -> None:
    zenoh = pytest.importorskip("zenoh")
    import json

    apply(tmp_path, render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki)))
    client = json.loads((tmp_path / "robot-2/etc/onboard/zenoh.json5").read_text())
    assert client["mode"] == "client"
    assert client["connect"]["endpoints"] == ["tls/192.0.2.1:7447"]
    tls = client["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["connect_certificate"] == "/etc/onboard/certs/robot.pem"
    router = json.loads((tmp_path / "router/etc/onboard/router.json5").read_text())
    assert router["access_control"] == acl.render_acl(FLEET)
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    operator = json.loads((tmp_path / "operator/zenoh.json5").read_text())
    assert operator["transport"]["link"]["tls"]["connect_certificate"] == str(pki.cert("operator").resolve())
    for path in (
        "robot-2/etc/onboard/zenoh.json5",
        "router/etc/onboard/router.json5",
        "operator/zenoh.json5",
    ):
        zenoh.Config.from_file(str(tmp_path / path))  # zenoh accepts every key


def test_the_robots_and_the_hil_fleet_run_one_zenoh_client_configuration(tmp_path: Path, pki: Pki) -> None:
    """Before: deploy, the daemon and the HIL runner each built the client configuration, and the rendered
    one lacked ``connect/timeout_ms: -1``, so the HIL tests did not run what the robots run. Now all three
    come from onboard.bus.config.client_config_data and differ only in the endpoints and the TLS files."""
    import json

    from hil_mock.fleet import zenoh_client_config
    from onboard.bus.config import client_config_data, session_config

    apply(tmp_path, render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki)))
    robot = json.loads((tmp_path / "robot-2/etc/onboard/zenoh.json5").read_text())
    hil = zenoh_client_config(FLEET, "tcp/127.0.0.1:7999")

    def without_site(c: dict[str, Any]) -> dict[str, Any]:
        c = json.loads(json.dumps(c))
        c["connect"]["endpoints"] = ["*"]
        c["transport"]["link"].pop("tls", None)
        return c

    assert robot["connect"]["timeout_ms"] == -1 and hil["connect"]["timeout_ms"] == -1
    assert without_site(robot) == without_site(hil) == without_site(client_config_data(FLEET.zenoh))
    assert "tls" in robot["transport"]["link"] and "tls" not in hil["transport"]["link"]
    daemon = session_config(FLEET.zenoh)  # what the daemon opens without --zenoh-config
    for key in ("mode", "connect/timeout_ms", "listen/endpoints", "scouting/multicast/enabled"):
        assert json.loads(daemon.get_json(key)) == json.loads(json.dumps(_get(hil, key))), key


def _get(data: dict[str, Any], key: str) -> Any:
    for part in key.split("/"):
        data = data[part]
    return data


def test_realtime_adds_the_drop_in(tmp_path: Path, pki: Pki) -> None:
    hosts = render(FLEET, inventory(realtime=True), Sources(FLEET_FILE.read_bytes(), pki))
    apply(tmp_path, hosts)
    dropin = tmp_path / "robot-0/etc/systemd/system/onboard@.service.d/realtime.conf"
    assert "CPUSchedulingPolicy=fifo" in dropin.read_text()


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None and not os.environ.get("CI"), reason="no systemd-analyze"
)
def test_rendered_units_verify_with_their_install_prefix(tmp_path: Path, pki: Pki) -> None:
    prefix = tmp_path / "opt" / "fleet"
    for exe in ("onboard", "onboard-router"):
        p = prefix / "venv" / "bin" / exe
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("#!/bin/sh\n")
        p.chmod(0o755)
    root = tmp_path / "stage"
    apply(
        root,
        render(FLEET, inventory(prefix=str(prefix), realtime=True), Sources(FLEET_FILE.read_bytes(), pki)),
    )
    for unit in (
        "robot-1/etc/systemd/system/onboard@.service",
        "router/etc/systemd/system/onboard-router.service",
    ):
        text = (root / unit).read_text()
        assert f"{prefix}/venv/bin/" in text and "/opt/onboard/venv" not in text
        out = subprocess.run(
            ["systemd-analyze", "verify", "--man=no", str(root / unit)], capture_output=True, text=True
        )
        assert out.returncode == 0 and out.stderr.strip() == "", out.stderr
    assert (
        f"PREFIX={prefix}\n" in (root / "robot-1" / str(prefix).lstrip("/") / "deploy/host.env").read_text()
    )


def test_router_certificate_must_name_the_router_address(tmp_path: Path, pki: Pki) -> None:
    inv = inventory(router={"host": "edge", "address": "edge.example.net"})
    with pytest.raises(ValueError, match=r"--router-name edge\.example\.net"):
        render(FLEET, inv, Sources(FLEET_FILE.read_bytes(), pki))


def test_recording_must_go_where_the_unit_may_write(pki: Pki) -> None:
    import dataclasses

    rec = dataclasses.replace(FLEET.recording, enabled=True)
    ok = dataclasses.replace(FLEET, recording=rec)
    hosts = render(ok, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
    env = next(f for f in hosts[0].files if f.path == "/etc/onboard/robot.env").content.decode()
    assert 'ONBOARD_EXTRA_ARGS=""' in env  # the daemon picks its own file in recording.directory
    bad = dataclasses.replace(FLEET, recording=dataclasses.replace(rec, directory="/home/jetson/runs"))
    with pytest.raises(ValueError, match="/var/lib/onboard/recordings"):
        render(bad, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
