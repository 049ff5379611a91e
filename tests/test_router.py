"""``onboard-router`` as users run it: a subprocess on a random free 127.0.0.1 port."""

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from onboard.bus.config import session_config
from onboard.core.config import ZenohConfig

pytestmark = pytest.mark.timeout(60)
ROUTER = [sys.executable, "-m", "onboard.router"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(args: list[str]) -> subprocess.Popen[str]:
    p = subprocess.Popen(ROUTER + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline()
    assert json.loads(line)["event"] == "router up", line
    return p


def test_routes_between_two_clients_and_stops_on_sigterm() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = start(["--listen", ep])
    try:
        z = ZenohConfig(connect=(ep,))
        a, b = zenoh.open(session_config(z)), zenoh.open(session_config(z))
        got = threading.Event()
        sub = b.declare_subscriber("formation/x/robot/0/state", lambda s: got.set())
        try:
            time.sleep(0.2)
            for _ in range(50):
                a.put("formation/x/robot/0/state", b"hi")
                if got.wait(0.05):
                    break
            assert got.is_set()
        finally:
            sub.undeclare()
            a.close()
            b.close()
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        assert p.wait(5) == 0
        assert time.monotonic() - t0 < 1.0
        assert p.stdout is not None
        assert json.loads(p.stdout.readline())["event"] == "router stopping"
    finally:
        p.kill()
        p.wait()


def test_endpoints_from_the_fleet_file(tmp_path: Path) -> None:
    import yaml

    from onboard.core.config import fleet_to_data
    from onboard.fleetfile import load_scenario

    ep = f"tcp/127.0.0.1:{free_port()}"
    data = fleet_to_data(load_scenario("paper-experiment"))
    data["zenoh"]["router_listen"] = [ep]
    data["zenoh"]["connect"] = [ep]
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(data))
    p = start(["--config", str(f)])
    try:
        s = zenoh.open(session_config(ZenohConfig(connect=(ep,))))  # connects: the router is there
        s.close()
        p.send_signal(signal.SIGINT)
        assert p.wait(5) == 0
    finally:
        p.kill()
        p.wait()


def run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(ROUTER + args, capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--listen", "foo"], "Endpoints must be of the form"),
        (["--bogus"], "unrecognized arguments"),
        (["--zenoh-config", "/nonexistent.json5"], "no such file"),
        (["--config", "/nonexistent.yaml"], "no such file"),
    ],
)
def test_config_errors_are_one_line_exit_2(args: list[str], needle: str) -> None:
    r = run(args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("onboard-router: error:") and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_port_taken_is_exit_1() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        r = run(["--listen", f"tcp/127.0.0.1:{s.getsockname()[1]}"])
    assert r.returncode == 1
    assert len(r.stderr.strip().splitlines()) == 1 and "Address already in use" in r.stderr


def test_version() -> None:
    r = run(["--version"])
    assert r.returncode == 0 and r.stdout.startswith("onboard-router ")


def test_zenoh_config_file_is_used_in_router_mode(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    f = tmp_path / "router.json5"
    f.write_text(
        '{ mode: "peer", // forced to router\n'
        f'  listen: {{ endpoints: ["{ep}"] }},\n'
        "  scouting: { multicast: { enabled: false } } }\n"
    )
    p = start(["--zenoh-config", str(f)])
    try:
        s = zenoh.open(session_config(ZenohConfig(connect=(ep,))))
        assert any(True for _ in s.info.routers_zid())  # connected to a router, not a peer
        s.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(5) == 0
    finally:
        p.kill()
        p.wait()
