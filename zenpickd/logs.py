"""structlog set-up, done once for the package.

JSON lines to stdout (for journald) unless stdout is a TTY, where a
readable console renderer is used. ``configure()`` is idempotent.
"""

from __future__ import annotations

import logging
import sys

import structlog

_configured = False


def configure(level: str = "info", json: bool | None = None, stream=None) -> None:
    """Configure structlog and stdlib logging to ``stream`` (stdout by default);
    ``json=None`` picks JSON unless the stream is a TTY."""
    global _configured
    stream = stream or sys.stdout
    if json is None:
        json = not stream.isatty()
    lvl = getattr(logging, level.upper(), logging.INFO)
    logging.basicConfig(format="%(message)s", stream=stream, level=lvl, force=True)
    processors = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
        structlog.processors.format_exc_info,
    ]
    renderer = (
        structlog.processors.JSONRenderer()
        if json
        else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    )
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
    _configured = True


def get_logger(name: str, **ctx):
    """A lazy logger: it follows whatever ``configure()`` set last, so module-level
    loggers created at import time log where the daemon later points them."""
    if not _configured:
        configure()
    return structlog.get_logger(logger_name=name, **ctx)
