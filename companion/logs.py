"""structlog set-up: human-readable on a terminal, JSON lines otherwise (and under systemd)."""

from __future__ import annotations

import logging
import os
import sys
from typing import Any, TextIO

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def under_systemd() -> bool:
    return bool(os.environ.get("INVOCATION_ID") or os.environ.get("JOURNAL_STREAM"))


def setup_logging(level: str = "info", fmt: str = "auto", stream: TextIO | None = None) -> Any:
    """Configure structlog once for the process; returns the bound logger ``companion``."""
    out = stream or sys.stderr
    if fmt == "auto":
        fmt = "console" if (out.isatty() and not under_systemd()) else "json"
    renderer: Any = (
        structlog.dev.ConsoleRenderer(colors=out.isatty()) if fmt == "console" else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, logging.INFO)),
        logger_factory=structlog.PrintLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )
    return structlog.get_logger("companion")


class QuietLog:
    """A structlog-shaped logger that drops everything (offline batch runs, fuzzing and tests need no log lines)."""

    def __getattr__(self, _name: str) -> Any:
        return lambda *a, **k: None

    def bind(self, **_kw: Any) -> QuietLog:
        return self
