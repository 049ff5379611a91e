"""Putting the staging trees on the hosts: building the project's wheel from this checkout, asking a host for
its systemd version, and the ``rsync`` and ``ssh`` commands that copy each host's tree (and the wheels and uv
of its architecture) to ``/tmp/onboard-stage/`` and run bootstrap.sh there as root.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from deploy.render import REPO, Host
from deploy.systemd_versions import parse_systemctl_version

STAGE_REMOTE = "/tmp/onboard-stage"
SSH = ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10"]


class ProbeError(OSError):
    """A host that could not be asked for its systemd version."""


def probe_systemd(target: str, where: str) -> int:
    """``systemctl --version`` on ``target`` (user@host) over ssh: its systemd version. ``where`` names the
    inventory field that would have spared the question (for the error)."""
    cmd = [*SSH, target, "systemctl", "--version"]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ProbeError(f"{where}: not in the inventory, and {shlex.join(cmd)} failed: {e}") from None
    if out.returncode != 0:
        err = " ".join(out.stderr.split()) or f"exit code {out.returncode}"
        raise ProbeError(f"{where}: not in the inventory, and {shlex.join(cmd)} failed: {err}")
    try:
        return parse_systemctl_version(out.stdout)
    except ValueError as e:
        raise ProbeError(f"{where}: {target}: {e}") from None


def install_commands(
    root: Path, hosts: Sequence[Host], wheel_dir: Path, prefix: str, only: Sequence[str] = ()
) -> list[list[str]]:
    """The rsync and ssh commands that put each host's tree and ``wheel_dir/<its architecture>/`` (the wheels,
    and uv if given: :mod:`deploy.dist`) on it and run bootstrap.sh there."""
    cmds: list[list[str]] = []
    for h in hosts:
        if h.ssh is None or (only and h.name not in only):
            continue
        sudo = [] if h.ssh.split("@", 1)[0] == "root" else ["sudo", "-n"]
        ssh = SSH
        rsync = ["rsync", "-e", shlex.join(ssh), "--delete"]
        # the staged copy is private to the ssh user (keys); bootstrap.sh installs with the manifest's modes
        tree = [
            "-rlptz",
            "--chmod=go-rwx",
            "--exclude",
            "/dist/",
            f"{root / h.name}/",
            f"{h.ssh}:{STAGE_REMOTE}/",
        ]
        cmds.append([*rsync, *tree])
        cmds.append([*rsync, "-rtz", f"{wheel_dir / h.arch}/", f"{h.ssh}:{STAGE_REMOTE}/dist/"])
        cmds.append([*ssh, h.ssh, *sudo, "sh", f"{STAGE_REMOTE}{prefix}/deploy/bootstrap.sh", STAGE_REMOTE])
    return cmds


def build_wheel(out: Path, run: Callable[[list[str]], None]) -> None:
    """Build the project's wheel from this checkout into ``out`` (``run`` may only print the command)."""
    if not (REPO / "pyproject.toml").exists():
        raise FileNotFoundError(f"{REPO}: no pyproject.toml to build the wheel from; pass --wheel FILE")
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(REPO)])
