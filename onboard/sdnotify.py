"""systemd's readiness and watchdog protocol (sd_notify), in pure Python, without a dependency.

The service manager passes ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace) to a
``Type=notify`` service; the service sends newline-separated ``KEY=VALUE`` datagrams to it:

* ``READY=1`` once the daemon is linked and calibrated (systemd then considers the start finished),
* ``STATUS=...`` a one-line state for ``systemctl status``,
* ``WATCHDOG=1`` keep-alive pings, and ``STOPPING=1`` on the way out.

With ``WatchdogSec=`` systemd passes ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``); it kills and, with
``Restart=on-failure``, restarts the service when no ping arrives within that time. As sd_watchdog_enabled(3)
recommends, :meth:`SdNotifier.watchdog` pings every half of it: the daemon calls it from every *healthy*
control-loop tick and the notifier sends at most one datagram per ``WATCHDOG_USEC / 2``, so a stalled loop,
not just a dead process, stops the pings.

Nothing here ever raises into the caller: a missing or broken socket makes every call a no-op returning False.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping


def parse_watchdog_usec(env: Mapping[str, str], pid: int | None = None) -> int | None:
    """The watchdog timeout in µs from ``WATCHDOG_USEC``, or None if the watchdog is off for this process.

    As sd_watchdog_enabled(3): the value must be a positive integer, and if ``WATCHDOG_PID`` is set it must be
    this process's pid.
    """
    raw = env.get("WATCHDOG_USEC", "").strip()
    if not raw.isdigit() or int(raw) <= 0:
        return None
    wpid = env.get("WATCHDOG_PID", "").strip()
    if wpid and (not wpid.isdigit() or int(wpid) != (os.getpid() if pid is None else pid)):
        return None
    return int(raw)


def socket_address(notify_socket: str) -> str | bytes | None:
    """The AF_UNIX address of ``NOTIFY_SOCKET``: a path, or the abstract-namespace name for ``@name``."""
    if notify_socket.startswith("@"):
        return b"\0" + notify_socket[1:].encode()
    if notify_socket.startswith("/"):
        return notify_socket
    return None  # vsock: and relative paths are not supported (systemd passes neither to a local service)


class SdNotifier:
    """sd_notify over ``NOTIFY_SOCKET``; the daemon's ``notifier`` (ready, status, watchdog, stopping)."""

    def __init__(
        self,
        env: Mapping[str, str] | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        env = os.environ if env is None else env
        self._address = socket_address(env.get("NOTIFY_SOCKET", ""))
        usec = parse_watchdog_usec(env)
        self.watchdog_usec = usec
        self.watchdog_interval_s: float | None = None if usec is None else usec / 2e6
        self._clock = clock
        self._last_ping: float | None = None
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0
        if self._address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None

    @property
    def enabled(self) -> bool:
        """True when running under a service manager that listens (``NOTIFY_SOCKET`` usable)."""
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments in one datagram; False (never an exception) if it was not sent."""
        if self._sock is None or self._address is None or not assignments:
            return False
        try:
            self._sock.sendto("\n".join(assignments).encode(), self._address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def watchdog(self) -> bool:
        """Call from every healthy loop tick: sends ``WATCHDOG=1`` once per half watchdog period."""
        if self.watchdog_interval_s is None:
            return False
        now = self._clock()
        if self._last_ping is not None and now - self._last_ping < self.watchdog_interval_s:
            return False
        if self.notify("WATCHDOG=1"):
            self._last_ping = now
            return True
        return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())


def from_environment() -> SdNotifier | None:
    """An :class:`SdNotifier` when started by systemd with ``NOTIFY_SOCKET``, else None (keep the no-op)."""
    n = SdNotifier()
    if n.enabled:
        return n
    n.close()
    return None
