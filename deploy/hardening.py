"""The hardening newer than systemd 237, as drop-ins rendered for the target's systemd version. Pure.

The base units in ``systemd/`` keep to what systemd 237 (JetPack 4) understands: an older systemd logs a
line for a setting it does not know and ignores it, so a newer setting there would be silently missing on
the robot. Each setting newer than that lives here, and a host with systemd N gets one drop-in per version
V <= N that introduced some of them, ``/etc/systemd/system/<unit>.d/50-hardening-v<V>.conf``, holding
exactly those (the versions are :mod:`deploy.systemd_versions`'s).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from deploy.systemd_versions import newest

Step = tuple[tuple[str, str], ...]
"""Settings that go together (``SystemCallFilter=`` reset, then the allow-list)."""

_SERVICE: tuple[Step, ...] = (
    # Replaces the base unit's deny-list (~@clock @reboot @swap: the groups 237 has) by the allow-list
    # systemd recommends for services; the empty assignment resets the filter first.
    (("SystemCallFilter", ""), ("SystemCallFilter", "@system-service")),
    (("ProtectHostname", "yes"),),
    (("RestrictSUIDSGID", "yes"),),
    (("ProtectKernelLogs", "yes"),),
    (("ProtectClock", "yes"),),
)

NEWER: Mapping[str, tuple[Step, ...]] = MappingProxyType(
    {"onboard@.service": _SERVICE, "onboard-router.service": _SERVICE}
)
"""Unit -> its settings newer than the base (onboard-timesync.service runs chronyc as root: none)."""


@dataclass(frozen=True)
class DropIn:
    unit: str
    name: str  # 50-hardening-v<version>.conf
    version: int
    text: str


def _text(lines: Step) -> str:
    return "".join(f"{k}={v}\n" for k, v in lines)


def drop_ins(unit: str, systemd_version: int) -> list[DropIn]:
    """The hardening drop-ins of ``unit`` for a host running ``systemd_version``, oldest first."""
    by_version: dict[int, list[tuple[str, str]]] = {}
    for step in NEWER.get(unit, ()):
        v = newest(_text(step))
        if v <= systemd_version:
            by_version.setdefault(v, []).extend(step)
    out = []
    for v, lines in sorted(by_version.items()):
        text = (
            f"# Rendered by onboard-deploy: the hardening of {unit} that needs systemd >= {v}, for a host\n"
            '# that has it (docs/deploy.md, "systemd versions"; deploy/hardening.py).\n[Service]\n'
            + _text(tuple(lines))
        )
        out.append(DropIn(unit, f"50-hardening-v{v}.conf", v, text))
    return out
