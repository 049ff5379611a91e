"""onboard/logging.py: the format by the stream, and journald's priority prefixes on the journal's stream."""

from __future__ import annotations

import io
import json
import os
import pty
from pathlib import Path

import pytest

from onboard import logging as olog


def _lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines()


def test_json_lines_carry_the_syslog_priority_only_on_the_journals_stream(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "out"
    with open(path, "w", encoding="utf-8") as out:
        st = os.fstat(out.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        olog.configure("auto", "debug", stream=out)  # a file: JSON
        log = olog.get_logger(robot=1)
        log.info("tick", n=1)
        log.warning("late", ms=3.5)
        log.error("lost")
        log.debug("detail")
    lines = _lines(path)
    assert [ln[:3] for ln in lines] == ["<6>", "<4>", "<3>", "<7>"]
    first = json.loads(lines[0][3:])
    assert first["event"] == "tick" and first["level"] == "info" and first["robot"] == 1


def test_no_prefix_on_another_stream_or_without_the_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "out"
    monkeypatch.setenv("JOURNAL_STREAM", "1:2")  # someone else's stream
    with open(path, "w", encoding="utf-8") as out:
        olog.configure("json", stream=out)
        olog.get_logger().warning("late")
    monkeypatch.delenv("JOURNAL_STREAM")
    with open(path, "a", encoding="utf-8") as out:
        olog.configure("json", stream=out)
        olog.get_logger().warning("late")
    assert [json.loads(ln)["event"] for ln in _lines(path)] == ["late", "late"]


def test_auto_is_the_console_on_a_terminal_and_json_otherwise() -> None:
    assert olog.resolve_format("auto", io.StringIO()) == "json"
    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as tty:
            assert olog.resolve_format("auto", tty) == "console"
            assert olog.resolve_format("json", tty) == "json"
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(ValueError, match="unknown log format"):
        olog.configure("xml", stream=io.StringIO())  # type: ignore[arg-type]
