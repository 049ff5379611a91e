"""The mock boards' control socket (hil_mock/control_socket.py): one JSON command per connection."""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Any

import pytest

from hil_mock.control_socket import ControlSocket, send_control


def _client(path: str, command: dict[str, Any], out: list[Any]) -> threading.Thread:
    def run() -> None:
        try:
            out.append(send_control(path, command))
        except (OSError, ValueError) as e:
            out.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def _serve_until_answered(ctl: ControlSocket, control: Any, out: list[Any], th: threading.Thread) -> None:
    for _ in range(500):
        ctl.serve(control)
        th.join(0.01)
        if not th.is_alive():
            return
    raise AssertionError("the client got no reply")


def test_a_command_gets_the_boards_status_with_ok(tmp_path: Path) -> None:
    ctl = ControlSocket(str(tmp_path / "m.sock"))
    seen: list[dict[str, Any]] = []

    def control(cmd: dict[str, Any]) -> dict[str, Any]:
        seen.append(cmd)
        return {"armed": False}

    out: list[Any] = []
    _serve_until_answered(ctl, control, out, _client(ctl.path, {"status": True}, out))
    assert seen == [{"status": True}]
    assert out == [{"ok": True, "armed": False}]
    ctl.close()


@pytest.mark.parametrize(
    ("send", "error"),
    [(b"not json\n", "Expecting value"), (b'{"fault": "nonsense"}\n', "unknown fault 'nonsense'")],
)
def test_a_bad_command_gets_ok_false_and_the_reason(tmp_path: Path, send: bytes, error: str) -> None:
    ctl = ControlSocket(str(tmp_path / "m.sock"))

    def control(cmd: dict[str, Any]) -> dict[str, Any]:
        raise ValueError(f"unknown fault {cmd['fault']!r}")

    replies: list[bytes] = []

    def raw_client() -> None:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5.0)
            s.connect(ctl.path)
            s.sendall(send)
            replies.append(s.recv(4096))

    th = threading.Thread(target=raw_client, daemon=True)
    th.start()
    _serve_until_answered(ctl, control, [], th)
    assert replies and replies[0].startswith(b'{"ok": false, "error": ')
    assert error.encode() in replies[0]
    ctl.close()


def test_serve_without_a_client_returns_at_once_and_close_removes_the_path(tmp_path: Path) -> None:
    path = tmp_path / "m.sock"
    path.write_text("stale")  # a stale file where the socket goes is replaced
    ctl = ControlSocket(str(path))
    ctl.serve(lambda cmd: {})  # nobody connected: nothing happens, no blocking
    assert path.exists()
    ctl.close()
    assert not path.exists()
    ctl.serve(lambda cmd: {})  # closed: a no-op
    with pytest.raises(OSError):
        send_control(str(path), {"status": True}, timeout_s=0.5)
