"""Putting the trees on the hosts (deploy/remote.py): the rsync and ssh commands (built, never run here),
the wheel build, and what they run there: bootstrap.sh, into a DESTDIR with the system's tools stubbed."""

from __future__ import annotations

import os
import shlex
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from test_inventory import FLEET, FLEET_FILE, inventory
from test_render import fleet_pki

from deploy.certs import Pki
from deploy.remote import build_wheel, install_commands
from deploy.render import Host, Sources, render
from deploy.stage import apply

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return fleet_pki(tmp_path_factory.mktemp("pki"))


def test_install_commands_are_the_documented_ones() -> None:
    """The commands docs/deploy.md shows for robot 1; no sudo for root; ``only`` selects hosts; a host
    without ssh (the operator) gets none."""
    hosts = [
        Host("robot-1", "jetson@192.0.2.11", ()),
        Host("router", "root@192.0.2.1", (), "x86_64"),
        Host("operator", None, ()),
    ]
    cmds = install_commands(Path("stage"), hosts, Path("/tmp/tmpXXXX/dist"), "/opt/onboard")
    assert [shlex.join(c) for c in cmds[:3]] == [
        "rsync -e 'ssh -o BatchMode=yes -o ConnectTimeout=10' --delete -rlptz --chmod=go-rwx "
        "--exclude /dist/ stage/robot-1/ jetson@192.0.2.11:/tmp/onboard-stage/",
        "rsync -e 'ssh -o BatchMode=yes -o ConnectTimeout=10' --delete -rtz /tmp/tmpXXXX/dist/aarch64/ "
        "jetson@192.0.2.11:/tmp/onboard-stage/dist/",
        "ssh -o BatchMode=yes -o ConnectTimeout=10 jetson@192.0.2.11 sudo -n sh "
        "/tmp/onboard-stage/opt/onboard/deploy/bootstrap.sh /tmp/onboard-stage",
    ]
    assert len(cmds) == 6
    assert cmds[4][-2:] == ["/tmp/tmpXXXX/dist/x86_64/", "root@192.0.2.1:/tmp/onboard-stage/dist/"]
    assert cmds[5][-4:] == ["root@192.0.2.1", "sh", "/tmp/onboard-stage/opt/onboard/deploy/bootstrap.sh",
                            "/tmp/onboard-stage"]  # fmt: skip
    only = install_commands(Path("stage"), hosts, Path("/tmp/tmpXXXX/dist"), "/opt/onboard", ["router"])
    assert only == cmds[3:]
    prefixed = install_commands(Path("stage"), hosts[:1], Path("/d"), "/opt/fleet")
    assert prefixed[2][-2] == "/tmp/onboard-stage/opt/fleet/deploy/bootstrap.sh"


def test_build_wheel_builds_this_checkout_without_its_dependencies(tmp_path: Path) -> None:
    ran: list[list[str]] = []
    build_wheel(tmp_path, ran.append)
    assert ran == [
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(REPO)]
    ]


def test_bootstrap_script_is_valid_posix_sh(tmp_path: Path) -> None:
    script = REPO / "deploy" / "templates" / "bootstrap.sh"
    out = subprocess.run(["sh", "-n", str(script)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    if shutil.which("shellcheck"):
        out = subprocess.run(["shellcheck", "-s", "sh", str(script)], capture_output=True, text=True)
        assert out.returncode == 0, out.stdout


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
