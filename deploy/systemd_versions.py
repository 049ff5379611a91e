"""In which systemd version each unit setting and each system-call group of our units (``systemd/``) appeared,
as systemd's own NEWS file says (``CHANGES WITH <version>`` sections; docs/deploy.md, "systemd versions",
has the same table). Pure: no I/O.

Each row is a :class:`Since`: the version, how NEWS establishes it, and where:

- ``added``: the section of that version announces the setting (or group) as new: its first version.
- ``named``: NEWS never announces it, and that section is the first to name it, as something that already
  exists: an upper bound (it is at least that old), used only where that is enough.
- ``unannounced``: NEWS never announces it and names it, if at all, as long established; version
  :data:`UNANNOUNCED` (0): taken to be in every supported systemd, which only ``systemd-analyze verify`` on
  a real systemd 237 confirms (docs/deploy.md lists it among what is not checked here).

The base units keep to settings whose version is at most :data:`BASELINE` (JetPack 4's systemd);
:mod:`deploy.hardening` renders the newer ones as drop-ins for the targets that understand them.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

BASELINE = 237
"""The oldest systemd the deployment supports: JetPack 4 (Ubuntu 18.04)."""
UNANNOUNCED = 0


class UnknownSettingError(KeyError):
    """A unit names a setting or system-call group that the table does not have (add its row first)."""


@dataclass(frozen=True)
class Since:
    version: int
    how: str  # added | named | unannounced
    news: str  # the NEWS section and what it says


def _added(v: int, says: str) -> Since:
    return Since(v, "added", f"NEWS, CHANGES WITH {v}: {says}")


def _named(v: int, says: str) -> Since:
    return Since(v, "named", f"NEWS, CHANGES WITH {v} (first to name it): {says}")


def _old(note: str) -> Since:
    return Since(UNANNOUNCED, "unannounced", f"not announced in NEWS; {note}")


DIRECTIVES: Mapping[str, Since] = MappingProxyType(
    {
        # [Unit], [Install]
        "Description": _old("not named as a setting in NEWS"),
        "Documentation": _added(183, '"We introduced the Documentation= field for units"'),
        "Wants": _old("first named in 242 as an existing dependency type"),
        "After": _named(233, '"dependencies of type BindsTo= (when used in combination with After=)"'),
        "Before": _old("not named as a setting in NEWS"),
        "Conflicts": _named(216, "Conflicts=systemd-timesyncd.service in a unit"),
        "DefaultDependencies": _old("not named in NEWS"),
        "StartLimitBurst": _named(229, '"StartLimitBurst=, StartLimitInterval=, ... moved to [Unit]"'),
        "StartLimitIntervalSec": _old(
            "229 names StartLimitInterval= (moved to [Unit]); the Sec spelling is not"
        ),
        "WantedBy": _old("first named in 249 (template units in WantedBy=) as long established"),
        # [Service]: the process
        "Type": _named(183, '"A new service type Type=idle"'),
        "NotifyAccess": _named(233, '"NotifyAccess= gained a new supported value exec"'),
        "EnvironmentFile": _named(
            197, '"The EnvironmentFile= setting in unit files now supports file globbing"'
        ),
        "Environment": _named(198, "Environment=FOO=BAR as an existing setting"),
        "ExecStart": _named(38, "ExecStart= lines as existing"),
        "RemainAfterExit": _old("first named in 245 as long established (Type=oneshot services)"),
        "TimeoutStartSec": _added(
            188, '"TimeoutSec= ... is now split into TimeoutStartSec= and TimeoutStopSec="'
        ),
        "TimeoutStopSec": _added(
            188, '"TimeoutSec= ... is now split into TimeoutStartSec= and TimeoutStopSec="'
        ),
        "WatchdogSec": _named(207, '"(as configured with WatchdogSec=)"'),
        "Restart": _named(
            207, '"The Restart= option for services now understands a new on-watchdog setting"'
        ),
        "RestartSec": _old("not named in NEWS"),
        "KillSignal": _old(
            '240\'s "new KillSignal= setting" is the last step\'s signal, which "Previously it was '
            'hard-coded to SIGKILL" (FinalKillSignal=), not the SIGTERM one'
        ),
        "KillMode": _named(209, '"The KillMode= switch in service units gained a new possible value mixed"'),
        "StandardOutput": _named(
            236, '"StandardInput=, StandardOutput= and StandardError= may now be used to ..."'
        ),
        "StandardError": _named(
            236, '"StandardInput=, StandardOutput= and StandardError= may now be used to ..."'
        ),
        "SyslogIdentifier": _named(
            228, "SyslogIdentifier= among the settings systemd-run --property= now sets"
        ),
        # [Service]: credentials and sandboxing
        "User": _named(209, '"When the User= switch is used in a unit file, also initialize $SHELL="'),
        "Group": _named(211, '"services that drop privileges using the User= or Group= setting"'),
        "SupplementaryGroups": _old("not named in NEWS"),
        "UMask": _old("not named in NEWS"),
        "NoNewPrivileges": _named(227, "NoNewPrivileges= among the properties transient units may now set"),
        "ProtectSystem": _added(214, '"Two new service settings, ProtectHome= and ProtectSystem="'),
        "ProtectHome": _added(214, '"Two new service settings, ProtectHome= and ProtectSystem="'),
        "PrivateTmp": _named(183, '"PrivateTmp= now affects both /tmp and /var/tmp"'),
        "PrivateDevices": _added(209, '"A new PrivateDevices= switch has been added to service units"'),
        "ProtectKernelTunables": _added(232, '"The new ProtectKernelTunables= option"'),
        "ProtectKernelModules": _added(232, '"The new ProtectKernelModules= option"'),
        "ProtectControlGroups": _added(232, '"The new ProtectControlGroups= option"'),
        "RemoveIPC": _added(232, '"The new RemoveIPC= option can be used to remove IPC objects"'),
        "RestrictNamespaces": _added(233, '"A new unit file option RestrictNamespaces= has been added"'),
        "RestrictRealtime": _added(231, '"A new RestrictRealtime= service setting has been added"'),
        "LockPersonality": _added(235, '"A new unit file setting LockPersonality= has been added"'),
        "CapabilityBoundingSet": _named(183, '"There\'s now a system-wide CapabilityBoundingSet= option"'),
        "AmbientCapabilities": _added(229, '"A new service setting AmbientCapabilities= has been added"'),
        "RestrictAddressFamilies": _added(
            211, '"A new unit file setting RestrictAddressFamilies= has been added"'
        ),
        "SystemCallArchitectures": _added(209, '"SystemCallArchitectures= has been added"'),
        "SystemCallFilter": _named(
            209, '"For usage together with SystemCallFilter=, a new SystemCallErrorNumber="'
        ),
        "DevicePolicy": _named(212, '"imply DevicePolicy=closed"'),
        "DeviceAllow": _named(
            210, '"The DeviceAllow= setting in unit files now supports a syntax to allow-list"'
        ),
        "StateDirectory": _added(235, '"Units gained new options StateDirectory=, CacheDirectory=, ..."'),
        "StateDirectoryMode": _added(235, '"there\'s also StateDirectoryMode=, CacheDirectoryMode=, ..."'),
        "ReadOnlyPaths": _added(
            231, '"... have been renamed to InaccessablePaths=, ReadOnlyPaths= and ReadWritePaths="'
        ),
        # newer than BASELINE: only in the drop-ins of deploy.hardening
        "ProtectHostname": _added(
            242,
            '"A new unit setting ProtectHostname= may be used to prevent services from '
            'modifying hostname information"',
        ),
        "RestrictSUIDSGID": _added(242, '"A new boolean sandboxing option RestrictSUIDSGID= has been added"'),
        "ProtectKernelLogs": _added(244, '"Service units gained a new sandboxing option ProtectKernelLogs="'),
        "ProtectClock": _added(245, '"A new per-service sandboxing option ProtectClock= has been added"'),
        # onboard-realtime.conf
        "CPUSchedulingPolicy": _old("not named in NEWS"),
        "CPUSchedulingPriority": _old("not named in NEWS"),
        "CPUSchedulingResetOnFork": _old("not named in NEWS"),
        "LimitRTPRIO": _old("not named in NEWS"),
        "LimitMEMLOCK": _old("not named in NEWS"),
        "CPUAffinity": _old("not named as a unit setting in NEWS"),
    }
)
"""Unit setting -> the systemd version that has it."""

SYSCALL_GROUPS: Mapping[str, Since] = MappingProxyType(
    {
        "@clock": _added(
            231,
            '"SystemCallFilter=@clock is now an effective way to make all clock changing-related '
            'system calls unavailable"',
        ),
        "@reboot": _added(
            233, '"Group @reboot has been added, covering reboot, kexec and shutdown related calls"'
        ),
        "@swap": _added(233, '"group @swap has been added covering swap configuration related calls"'),
        "@system-service": _named(
            241,
            '"The mincore() system call has been dropped from the @system-service system call filter group"',
        ),
    }
)
"""System-call group of ``SystemCallFilter=`` -> the systemd version that has it."""

_SETTING = re.compile(r"^\s*#?\s*([A-Z][A-Za-z]+)=(.*)$")


def settings(text: str) -> list[tuple[str, str]]:
    """The ``Key=value`` lines of a unit file or drop-in, in order (commented-out ones too: uncommenting one
    must not make the unit newer than its target)."""
    out = []
    for line in text.splitlines():
        m = _SETTING.match(line)
        if m and (not line.lstrip().startswith("#") or m.group(1) in DIRECTIVES):
            out.append((m.group(1), m.group(2).strip()))
    return out


def requirements(text: str) -> dict[str, Since]:
    """Every setting and system-call group a unit file (or drop-in) uses -> its row of the table."""
    need: dict[str, Since] = {}
    for key, value in settings(text):
        if key not in DIRECTIVES:
            raise UnknownSettingError(f"{key}=: not in deploy/systemd_versions.py's table")
        need[key] = DIRECTIVES[key]
        if key == "SystemCallFilter":
            for group in re.findall(r"@[a-z-]+", value):
                if group not in SYSCALL_GROUPS:
                    raise UnknownSettingError(
                        f"SystemCallFilter={group}: not in deploy/systemd_versions.py's table"
                    )
                need[group] = SYSCALL_GROUPS[group]
    return need


def newest(text: str) -> int:
    """The systemd version a unit file (or drop-in) needs: the newest of its settings and groups."""
    return max((s.version for s in requirements(text).values()), default=UNANNOUNCED)


def parse_systemctl_version(output: str) -> int:
    """``systemctl --version``'s first line, e.g. ``systemd 237`` or ``systemd 245 (245.4-4ubuntu3)``."""
    m = re.match(r"\s*systemd (\d+)\b", output)
    if m is None:
        first = output.strip().splitlines()[0] if output.strip() else ""
        raise ValueError(f"not the output of systemctl --version: {first!r}")
    return int(m.group(1))
