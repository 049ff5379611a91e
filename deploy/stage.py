"""Writing the staging tree: each host's files under ``<root>/<host name>/``, laid out like that host's file
system. Idempotent: :func:`plan` lists what differs (content, mode or link target) and :func:`apply` writes
only that (atomically, by rename), or nothing with ``dry_run``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from deploy.render import Host, StagedFile


@dataclass(frozen=True)
class Change:
    action: str  # create | update | mode
    path: Path


def _target(root: Path, host: Host, f: StagedFile) -> Path:
    return root / host.name / f.path.lstrip("/")


def plan(root: Path, hosts: Sequence[Host]) -> list[Change]:
    """What :func:`apply` would change under ``root``."""
    out: list[Change] = []
    for h in hosts:
        for f in h.files:
            p = _target(root, h, f)
            if f.link is not None:
                if not p.is_symlink():
                    out.append(Change("create", p))
                elif os.readlink(p) != f.link:
                    out.append(Change("update", p))
            elif p.is_symlink() or not p.exists():
                out.append(Change("create", p))
            elif p.read_bytes() != f.content:
                out.append(Change("update", p))
            elif p.stat().st_mode & 0o7777 != f.mode:
                out.append(Change("mode", p))
    return out


def apply(root: Path, hosts: Sequence[Host], *, dry_run: bool = False) -> list[Change]:
    changes = plan(root, hosts)
    if dry_run:
        return changes
    todo = {c.path for c in changes}
    for h in hosts:
        for f in h.files:
            p = _target(root, h, f)
            if p not in todo:
                continue
            p.parent.mkdir(parents=True, exist_ok=True)
            if p.is_symlink() or (f.link is not None and p.exists()):
                p.unlink()
            if f.link is not None:
                p.symlink_to(f.link)
                continue
            tmp = p.with_name(f".{p.name}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, f.mode)
            with os.fdopen(fd, "wb") as fh:
                fh.write(f.content)
            os.chmod(tmp, f.mode)
            os.replace(tmp, p)
    return changes
