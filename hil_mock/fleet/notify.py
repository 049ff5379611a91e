"""The systemd side of sd_notify for the fleet's daemons (Type=notify, WatchdogSec)."""

from __future__ import annotations

import contextlib
import itertools
import socket
import time
from pathlib import Path

from hil_mock.fleet.options import WATCHDOG_USEC

# ------------------------------------------------------------------------------------------------ sd_notify


class NotifyReceiver:
    """The systemd side of sd_notify for one unit: a datagram socket; READY=1, STATUS=, WATCHDOG=1 timed."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.ready_mono: float | None = None
        self.stopping = False
        self.status = ""
        self.watchdog_pings: list[float] = []

    def poll(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, OSError):
                return
            now = time.monotonic()
            for line in data.decode("utf-8", "replace").splitlines():
                if line == "READY=1" and self.ready_mono is None:
                    self.ready_mono = now
                elif line == "WATCHDOG=1":
                    self.watchdog_pings.append(now)
                elif line == "STOPPING=1":
                    self.stopping = True
                elif line.startswith("STATUS="):
                    self.status = line[7:]

    def watchdog_misses(self, since: float, until: float, usec: int = WATCHDOG_USEC) -> int:
        """Intervals longer than WatchdogSec without a ping (systemd would have killed the unit)."""
        if self.ready_mono is None or not self.watchdog_pings:
            return 0
        limit = usec / 1e6
        pts = [since, *[p for p in self.watchdog_pings if since <= p <= until], until]
        return sum(1 for a, b in itertools.pairwise(pts) if b - a > limit)

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()
