"""A mock board's control socket: one JSON command per connection, one JSON reply (docs/hil.md).

Shared by the Python mock (:mod:`hil_mock.stm32`) and the firmware under QEMU (:mod:`hil_mock.qemu_stm32`):
the fleet runner and the tests switch faults, unplug, reset or query either board the same way. The board's
loop watches :attr:`ControlSocket.sock` for readability and calls :meth:`ControlSocket.serve` with its
``control(command) -> status`` method; :func:`send_control` is the client side.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Callable
from typing import Any

__all__ = ["ControlSocket", "send_control"]


class ControlSocket:
    """A listening UNIX socket at ``path`` (a stale one there is replaced), non-blocking."""

    def __init__(self, path: str) -> None:
        self.path = path
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(path)
        s.listen(4)
        s.setblocking(False)
        self.sock: socket.socket | None = s

    def serve(self, control: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        """Answer one waiting connection, if any: ``{"ok": true, ...control(command)}``, or ``{"ok": false,
        "error": ...}`` when the command is not JSON or ``control`` refuses it (ValueError, TypeError)."""
        if self.sock is None:
            return
        try:
            conn, _ = self.sock.accept()
        except BlockingIOError:
            return
        with conn:
            conn.settimeout(1.0)
            buf = b""
            try:
                while not buf.endswith(b"\n"):
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                try:
                    reply: dict[str, Any] = {"ok": True, **control(json.loads(buf or b"{}"))}
                except (ValueError, TypeError) as e:
                    reply = {"ok": False, "error": str(e)}
                conn.sendall(json.dumps(reply).encode() + b"\n")
            except OSError:
                pass

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def send_control(path: str, command: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one control command to a running board's control socket and return its reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(json.dumps(command).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    reply = json.loads(buf)
    if not isinstance(reply, dict):
        raise ValueError(f"unexpected reply {reply!r}")
    return reply
