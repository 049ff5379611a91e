"""Fixtures shared by the test files: a real Zenoh router process on 127.0.0.1 and client sessions to it."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest


@pytest.fixture(scope="module")
def router() -> Iterator[int]:
    """``onboard-router`` listening on a free port of 127.0.0.1 for the module's tests; its port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    assert "router up" in proc.stdout.readline()
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    yield port
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)


@pytest.fixture
def zenoh_client() -> Callable[[int], Any]:
    """Opens a Zenoh client session to the router on ``port`` of 127.0.0.1 (no scouting)."""
    zenoh = pytest.importorskip("zenoh")

    def open_client(port: int) -> Any:
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(c)

    return open_client
