"""Writing the staging tree (deploy/stage.py): a second render changes nothing, and the dry run writes nothing
and reports exactly what differs."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from test_inventory import FLEET, FLEET_FILE, inventory
from test_render import fleet_pki

from deploy.certs import Pki
from deploy.render import Sources, render
from deploy.stage import apply, plan


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return fleet_pki(tmp_path_factory.mktemp("pki"))


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p): (p.lstat().st_mtime_ns, p.lstat().st_mode)
        for p in root.rglob("*")
        if p.is_file() or p.is_symlink()
    }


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
