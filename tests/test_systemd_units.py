"""The units in systemd/ pass ``systemd-analyze verify`` (with their executables stubbed in a temporary
directory: the real ones live on the robot) and say what the deployment relies on."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[1] / "systemd"
SERVICES = sorted(p.name for p in UNITS.glob("*.service"))
ANALYZE = shutil.which("systemd-analyze")

needs_analyze = pytest.mark.skipif(
    ANALYZE is None and not os.environ.get("CI"), reason="systemd-analyze not installed (CI installs it)"
)


def stub_executables(text: str, bindir: Path) -> str:
    """Point every Exec*= command at an executable stub of the same name under ``bindir``."""

    def repl(m: re.Match[str]) -> str:
        stub = bindir / Path(m.group(2)).name
        if not stub.exists():
            stub.write_text("#!/bin/sh\nexit 0\n")
            stub.chmod(0o755)
        return f"{m.group(1)}{stub}"

    return re.sub(r"^(Exec\w+=[-@:+!]*)(/\S+)", repl, text, flags=re.MULTILINE)


def verify(unit_files: dict[str, str], tmp_path: Path, unit: str) -> subprocess.CompletedProcess[str]:
    """Write ``unit_files`` (relative name -> text) under tmp_path and verify ``unit``."""
    assert ANALYZE is not None, "systemd-analyze is required (apt-get install systemd)"
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    for name, text in unit_files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(stub_executables(text, bindir))
    return subprocess.run(
        [ANALYZE, "verify", "--man=no", str(tmp_path / unit)], capture_output=True, text=True, timeout=60
    )


def parse(name: str) -> configparser.RawConfigParser:
    cp = configparser.RawConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((UNITS / name).read_text())
    return cp


def test_there_are_units() -> None:
    assert {"onboard@.service", "onboard-router.service", "onboard-timesync.service"} <= set(SERVICES)


@needs_analyze
@pytest.mark.parametrize("name", SERVICES)
def test_systemd_analyze_verify(name: str, tmp_path: Path) -> None:
    out = verify({name: (UNITS / name).read_text()}, tmp_path, name)
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "", out.stderr  # warnings (unknown keys, bad values) fail too


@needs_analyze
def test_realtime_drop_in_verifies(tmp_path: Path) -> None:
    files = {
        "onboard@.service": (UNITS / "onboard@.service").read_text(),
        "onboard@.service.d/realtime.conf": (UNITS / "onboard-realtime.conf").read_text(),
    }
    out = verify(files, tmp_path, "onboard@.service")
    assert out.returncode == 0 and out.stderr.strip() == "", out.stderr


@needs_analyze
def test_verify_catches_a_bad_unit(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key or value is reported."""
    text = (UNITS / "onboard@.service").read_text().replace("Restart=on-failure", "Restart=on-falure")
    out = verify({"onboard@.service": text + "\n[Service]\nWatchDogSec=2\n"}, tmp_path, "onboard@.service")
    assert "on-falure" in out.stderr and "WatchDogSec" in out.stderr


def test_daemon_unit_contract() -> None:
    cp = parse("onboard@.service")
    unit, svc = cp["Unit"], cp["Service"]
    assert svc["Type"] == "notify"
    assert svc["NotifyAccess"] == "main"
    assert svc["WatchdogSec"] == "2s"
    assert svc["Restart"] == "on-failure"
    assert int(unit["StartLimitBurst"]) > 1 and unit["StartLimitIntervalSec"]
    assert svc["KillSignal"] == "SIGTERM" and svc["TimeoutStopSec"] == "5s"
    assert "network-online.target" in unit["After"] and "time-sync.target" in unit["After"]
    assert "network-online.target" in unit["Wants"]
    exec_start = svc["ExecStart"]
    assert "--id %i" in exec_start and "--role ${ONBOARD_ROLE}" in exec_start
    assert (
        "--config /etc/onboard/fleet.yaml" in exec_start
        and "--zenoh-config /etc/onboard/zenoh.json5" in exec_start
    )
    assert svc["EnvironmentFile"] == "/etc/onboard/robot.env"
    assert svc["User"] == "onboard" and svc["SupplementaryGroups"] == "dialout"
    assert svc["ProtectSystem"] == "strict" and svc["NoNewPrivileges"] == "yes"
    assert svc["DevicePolicy"] == "closed"
    assert "onboard/recordings" in svc["StateDirectory"]
    text = (UNITS / "onboard@.service").read_text()
    assert "DeviceAllow=/dev/stm32 rw" in text
    assert cp["Install"]["WantedBy"] == "multi-user.target"


def test_realtime_drop_in_lifts_the_restriction() -> None:
    text = (UNITS / "onboard-realtime.conf").read_text()
    assert "RestrictRealtime=no" in text and "CPUSchedulingPolicy=fifo" in text
    assert re.search(r"^CPUSchedulingPriority=\d+$", text, re.MULTILINE)


def test_router_unit_uses_the_rendered_router_config() -> None:
    svc = parse("onboard-router.service")["Service"]
    assert (
        "onboard-router" in svc["ExecStart"]
        and "--zenoh-config /etc/onboard/router.json5" in svc["ExecStart"]
    )
    assert svc["Restart"] == "on-failure" and svc["User"] == "onboard"


def test_timesync_unit_orders_before_time_sync_target() -> None:
    cp = parse("onboard-timesync.service")
    assert "time-sync.target" in cp["Unit"]["Before"]
    assert "waitsync" in cp["Service"]["ExecStart"]
