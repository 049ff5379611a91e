"""Structured logging: JSON lines on stdout (for journald) or a human console format.

Every line has ``timestamp`` (ISO 8601 UTC), ``level`` and ``event``; the daemon binds ``robot`` and ``role``.
``auto`` (the commands' default) is the console format on a terminal and JSON otherwise. When stdout is the
journal's stream (``JOURNAL_STREAM`` names its device and inode, systemd.exec(5)), each JSON line starts with
its syslog priority, ``<6>`` for info, ``<4>`` for a warning (sd-daemon(3)), so that ``journalctl -p warning``
selects by the daemon's own levels; journald strips the prefix (``SyslogLevelPrefix=yes``, its default).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any, Literal

import structlog

LogFormat = Literal["json", "console", "auto"]

PRIORITY = {"debug": 7, "info": 6, "warning": 4, "error": 3, "critical": 2, "exception": 3}
"""structlog's levels as syslog priorities (sd-daemon(3): SD_DEBUG 7 ... SD_CRIT 2)."""


def journal_stream(out: Any, environ: dict[str, str] | None = None) -> bool:
    """Whether ``out`` is the stream systemd connected to the journal (``JOURNAL_STREAM=DEV:INODE``)."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    dev, sep, ino = value.partition(":")
    if not sep:
        return False
    try:
        st = os.fstat(out.fileno())
        return (st.st_dev, st.st_ino) == (int(dev), int(ino))
    except (AttributeError, OSError, ValueError):
        return False


def resolve_format(fmt: str, out: Any) -> str:
    """``auto``: the console format on a terminal, JSON otherwise; any other format as it is."""
    if fmt == "auto":
        return "console" if hasattr(out, "isatty") and out.isatty() else "json"
    return fmt


def _with_priority(render: Any) -> Any:
    def rendered(logger: Any, name: str, event: dict[str, Any]) -> str:
        return f"<{PRIORITY.get(str(event.get('level')), 6)}>{render(logger, name, event)}"

    return rendered


def configure(fmt: LogFormat = "json", level: str = "info", stream: Any = None) -> None:
    """Configure structlog once per process. ``stream`` defaults to stdout."""
    out = sys.stdout if stream is None else stream
    renderer: Any
    resolved = resolve_format(fmt, out)
    if resolved == "json":
        renderer = structlog.processors.JSONRenderer(ensure_ascii=False)
        if journal_stream(out):
            renderer = _with_priority(renderer)
    elif resolved == "console":
        renderer = structlog.dev.ConsoleRenderer(colors=out.isatty() if hasattr(out, "isatty") else False)
    else:
        raise ValueError(f"unknown log format {fmt!r}")
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(logging.getLevelName(level.upper())),
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )


def get_logger(**bind: Any) -> Any:
    return structlog.get_logger().bind(**bind)
