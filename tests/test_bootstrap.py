"""bootstrap.sh (deploy/templates/bootstrap.sh) and the hardening drop-ins: run for real into a DESTDIR with
the system's tools stubbed (tests/test_remote.py's stubs), a host's drop-ins follow its systemd version when
the inventory's version is corrected, and nothing else in the unit's drop-in directory is touched."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from test_inventory import FLEET, FLEET_FILE, inventory
from test_remote import STUB, UV_STUB
from test_render import fleet_pki

from deploy.render import Sources, render
from deploy.stage import apply

DROP_INS = "etc/systemd/system/onboard@.service.d"


def test_drop_ins_of_another_systemd_version_are_removed(tmp_path: Path) -> None:
    pki = fleet_pki(tmp_path / "pki")
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    for tool in ("systemctl", "udevadm", "useradd", "groupadd", "usermod", "getent", "id", "chgrp", "chown",
                 "chronyd", "apt-get", "curl"):  # fmt: skip
        (stubs / tool).write_text(STUB)
        (stubs / tool).chmod(0o755)
    dest, log = tmp_path / "dest", tmp_path / "calls.log"
    env = {**os.environ, "PATH": f"{stubs}:{os.environ['PATH']}", "DESTDIR": str(dest), "STUB_LOG": str(log)}

    def install(systemd: int) -> tuple[str, list[str]]:
        root = tmp_path / f"stage-{systemd}"
        apply(root, render(FLEET, inventory(systemd=systemd), Sources(FLEET_FILE.read_bytes(), pki)))
        stage = root / "robot-1"
        (stage / "dist").mkdir()
        (stage / "dist" / "uv").write_text(UV_STUB)
        (stage / "dist" / "uv").chmod(0o755)
        log.write_text("")
        out = subprocess.run(["sh", str(stage / "opt/onboard/deploy/bootstrap.sh"), str(stage)],
                             capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
        return out.stdout, log.read_text().splitlines()

    install(249)
    names = [
        "50-hardening-v241.conf",
        "50-hardening-v242.conf",
        "50-hardening-v244.conf",
        "50-hardening-v245.conf",
    ]
    assert sorted(p.name for p in (dest / DROP_INS).iterdir()) == names
    (dest / DROP_INS / "90-local.conf").write_text("[Service]\nEnvironment=LOCAL=1\n")  # the operator's own
    stdout, calls = install(245)
    assert "removed" not in stdout and "systemctl daemon-reload" not in calls  # same drop-ins: nothing to do
    stdout, calls = install(237)
    assert sorted(p.name for p in (dest / DROP_INS).iterdir()) == ["90-local.conf"]
    for n in names:
        assert f"removed /{DROP_INS}/{n}" in stdout
    assert "systemctl daemon-reload" in calls
