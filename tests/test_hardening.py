"""The hardening drop-ins (deploy/hardening.py): which a systemd version gets, what each holds, and that
each needs no newer systemd than its name says."""

from __future__ import annotations

from deploy.hardening import NEWER, drop_ins
from deploy.systemd_versions import BASELINE, newest, settings


def test_a_target_gets_the_drop_ins_of_its_version_and_older() -> None:
    assert drop_ins("onboard@.service", BASELINE) == []
    assert [d.name for d in drop_ins("onboard@.service", 241)] == ["50-hardening-v241.conf"]
    assert [d.version for d in drop_ins("onboard@.service", 244)] == [241, 242, 244]
    assert [d.version for d in drop_ins("onboard-router.service", 249)] == [241, 242, 244, 245]
    assert drop_ins("onboard-timesync.service", 249) == []


def test_each_drop_in_holds_what_its_version_introduced() -> None:
    by_name = {d.name: d for d in drop_ins("onboard@.service", 252)}
    assert settings(by_name["50-hardening-v241.conf"].text) == [
        ("SystemCallFilter", ""),  # reset the base's deny-list first
        ("SystemCallFilter", "@system-service"),
    ]
    assert settings(by_name["50-hardening-v242.conf"].text) == [
        ("ProtectHostname", "yes"),
        ("RestrictSUIDSGID", "yes"),
    ]
    assert settings(by_name["50-hardening-v244.conf"].text) == [("ProtectKernelLogs", "yes")]
    assert settings(by_name["50-hardening-v245.conf"].text) == [("ProtectClock", "yes")]
    for d in by_name.values():
        assert newest(d.text) == d.version and d.text.splitlines()[2] == "[Service]"


def test_every_newer_setting_is_newer_than_the_baseline() -> None:
    """A setting 237 has belongs in the base unit, not in a drop-in."""
    for unit, steps in NEWER.items():
        for step in steps:
            assert newest("".join(f"{k}={v}\n" for k, v in step)) > BASELINE, (unit, step)
