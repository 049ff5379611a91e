"""Provisioning (deploy/provision.py, ``onboard-deploy``): the staging-root render of the paper's fleet, its
idempotence, the dry run, and the install commands (printed, never run here)."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

pytest.importorskip("cryptography")

from deploy import acl
from deploy.certs import Pki, common_name, ensure_pki, load_cert
from deploy.provision import (
    Inventory,
    InventoryError,
    Sources,
    apply,
    load_inventory,
    parse_inventory,
    plan,
    render,
)
from onboard.core.config import load_scenario

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "inventory.example.yaml"
FLEET_FILE = REPO / "onboard" / "scenarios" / "paper-experiment.yaml"
FLEET = load_scenario("paper-experiment")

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
    "opt/onboard/deploy/host.env",
    "opt/onboard/deploy/manifest.tsv",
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
    "opt/onboard/deploy/host.env",
    "opt/onboard/deploy/manifest.tsv",
}


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    ensure_pki(
        d, [r.id for r in FLEET.robots], fleet_name=FLEET.name, router_names=("192.0.2.1", "localhost")
    )
    return Pki(d)


def inventory(**overrides: object) -> Inventory:
    data = yaml.safe_load(EXAMPLE.read_text())
    data.update(overrides)
    return parse_inventory(data, FLEET)


def tree(root: Path) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for host in sorted(p for p in root.iterdir() if p.is_dir()):
        out[host.name] = {str(p.relative_to(host)) for p in host.rglob("*") if p.is_file() or p.is_symlink()}
    return out


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p): (p.lstat().st_mtime_ns, p.lstat().st_mode)
        for p in root.rglob("*")
        if p.is_file() or p.is_symlink()
    }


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


def test_second_render_changes_nothing(tmp_path: Path, pki: Pki) -> None:
    hosts = render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
    apply(tmp_path, hosts)
    before = snapshot(tmp_path)
    hosts_again = render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
    assert apply(tmp_path, hosts_again) == []
    assert snapshot(tmp_path) == before


def test_dry_run_writes_nothing_and_reports_exactly_what_differs(tmp_path: Path, pki: Pki) -> None:
    hosts = render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki))
    would = apply(tmp_path / "fresh", hosts, dry_run=True)
    assert len(would) == sum(len(h.files) for h in hosts)
    assert not (tmp_path / "fresh").exists()
    apply(tmp_path, hosts)
    chrony = tmp_path / "robot-2/etc/chrony/chrony.conf"
    chrony.write_text("server somewhere.else\n")
    key = tmp_path / "robot-1/etc/onboard/certs/robot.key"
    key.chmod(0o644)
    changes = apply(tmp_path, hosts, dry_run=True)
    assert {(c.action, c.path) for c in changes} == {("update", chrony), ("mode", key)}
    assert chrony.read_text() == "server somewhere.else\n"
    apply(tmp_path, hosts)
    assert plan(tmp_path, hosts) == []
    assert stat.S_IMODE(key.stat().st_mode) == 0o640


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


def test_bootstrap_script_is_valid_posix_sh(tmp_path: Path) -> None:
    script = REPO / "deploy" / "templates" / "bootstrap.sh"
    out = subprocess.run(["sh", "-n", str(script)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    if shutil.which("shellcheck"):
        out = subprocess.run(["shellcheck", "-s", "sh", str(script)], capture_output=True, text=True)
        assert out.returncode == 0, out.stdout


def test_inventory_errors_name_the_field() -> None:
    with pytest.raises(InventoryError, match=r"robots: .*missing \[3\]"):
        inventory(robots={0: "a", 1: "b", 2: "c"})
    with pytest.raises(InventoryError, match=r"not in the fleet \[7\]"):
        inventory(robots={0: "a", 1: "b", 2: "c", 3: "d", 7: "e"})
    with pytest.raises(InventoryError, match=r"robots\.1\.bridge\.vendor: expected 4 hex digits"):
        inventory(robots={0: "a", 1: {"host": "b", "bridge": {"vendor": "xyz"}}, 2: "c", 3: "d"})
    with pytest.raises(InventoryError, match=r"router\.address"):
        inventory(router={"port": 7447})
    with pytest.raises(InventoryError, match=r"unknown key\(s\) \['robts'\]"):
        inventory(robts={})
    inv = inventory(robots={0: "a", 1: "b", 2: "c", 3: {"host": "d", "user": "root"}})
    assert inv.robots[0].host == "a" and inv.robots[0].user == "jetson" and inv.robots[3].user == "root"
    assert inv.time_source == "192.0.2.1"


def test_router_certificate_must_name_the_router_address(tmp_path: Path, pki: Pki) -> None:
    inv = inventory(router={"host": "edge", "address": "edge.example.net"})
    with pytest.raises(ValueError, match=r"--router-name edge\.example\.net"):
        render(FLEET, inv, Sources(FLEET_FILE.read_bytes(), pki))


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
    n_files = len(FLEET.robots) * (len(ROBOT_FILES) + 1) + len(ROUTER_FILES) + 1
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


def test_load_inventory_reports_yaml_errors(tmp_path: Path) -> None:
    p = tmp_path / "inv.yaml"
    p.write_text("robots: [unclosed\n")
    with pytest.raises(InventoryError, match="YAML error"):
        load_inventory(p, FLEET)


STUB = """#!/bin/sh
echo "$(basename "$0") $*" >> "$STUB_LOG"
case "$(basename "$0") $1" in
  "systemctl is-enabled"|"systemctl is-active") exit 1 ;;
  "id -nG") echo "onboard dialout" ;;
esac
exit 0
"""
UV_STUB = """#!/bin/sh
echo "uv $*" >> "$STUB_LOG"
if [ "$1" = venv ]; then
  mkdir -p "$4/bin" && printf '#!/bin/sh\\n' > "$4/bin/python" && chmod +x "$4/bin/python"
fi
exit 0
"""


def test_bootstrap_installs_a_rendered_tree_and_a_second_run_changes_nothing(
    tmp_path: Path, pki: Pki
) -> None:
    """bootstrap.sh for real, into DESTDIR, with the system's tools (systemctl, udevadm, useradd, uv, ...)
    replaced by stubs that log their calls."""
    stage_root = tmp_path / "stage"
    apply(stage_root, render(FLEET, inventory(), Sources(FLEET_FILE.read_bytes(), pki)))
    stage = stage_root / "robot-1"
    (stage / "dist").mkdir()
    (stage / "dist" / "uv").write_text(UV_STUB)
    (stage / "dist" / "uv").chmod(0o755)
    (stage / "dist" / "formation_onboard-0.1.0-py3-none-any.whl").write_bytes(b"wheel v1")
    (stage / "dist" / "eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl").write_bytes(b"a wheelhouse's")
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    for tool in ("systemctl", "udevadm", "useradd", "groupadd", "usermod", "getent", "id", "chgrp", "chown",
                 "chronyd", "apt-get", "curl"):  # fmt: skip
        (stubs / tool).write_text(STUB)
        (stubs / tool).chmod(0o755)
    dest, log = tmp_path / "dest", tmp_path / "calls.log"
    env = {**os.environ, "PATH": f"{stubs}:{os.environ['PATH']}", "DESTDIR": str(dest), "STUB_LOG": str(log)}

    def run() -> tuple[str, list[str]]:
        log.write_text("")
        out = subprocess.run(
            ["sh", str(stage / "opt/onboard/deploy/bootstrap.sh"), str(stage)],
            capture_output=True, text=True, env=env, timeout=60,
        )  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
        return out.stdout, log.read_text().splitlines()

    stdout, calls = run()
    for line in (stage / "opt/onboard/deploy/manifest.tsv").read_text().splitlines()[1:]:
        kind, mode, _group, path, *target = line.split()
        if kind == "link":
            assert os.readlink(dest / path.lstrip("/")) == target[0]
        else:
            assert (dest / path.lstrip("/")).read_bytes() == (stage / path.lstrip("/")).read_bytes()
            assert stat.S_IMODE((dest / path.lstrip("/")).stat().st_mode) == int(mode, 8)
    assert "chgrp onboard " + str(dest / "etc/onboard/certs/robot.key") in calls
    assert (dest / "opt/onboard/venv/bin/python").exists()
    pip = [c for c in calls if c.startswith("uv pip install --python")]
    assert len(pip) == 1 and f"--no-build --find-links {stage}/dist" in pip[0]
    assert (
        "eclipse_zenoh-1.10.2-cp39-abi3-linux_aarch64.whl" in pip[0] and "formation_onboard-0.1.0" in pip[0]
    )
    for expected in (
        "uv python install 3.11",
        "udevadm control --reload-rules",
        "systemctl restart chrony",
        "systemctl daemon-reload",
        "systemctl enable onboard-timesync.service onboard@1.service",
        "systemctl restart --no-block onboard-timesync.service onboard@1.service",
    ):
        assert expected in calls, (expected, calls)

    stdout, calls = run()
    assert "nothing changed" in stdout
    assert "systemctl start --no-block onboard-timesync.service onboard@1.service" in calls
    for c in calls:
        assert not c.startswith(("uv ", "udevadm", "systemctl restart", "systemctl daemon-reload")), c

    (stage / "etc/chrony/chrony.conf").write_text("server elsewhere iburst\n")
    stdout, calls = run()
    assert "installed /etc/chrony/chrony.conf" in stdout
    assert "systemctl restart chrony" in calls and "systemctl daemon-reload" not in calls
    assert not any(c.startswith(("udevadm", "uv ")) for c in calls)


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
