"""structlog set-up, done once for the package.

JSON lines to stdout (for journald) unless stdout is a TTY, where a
readable console renderer is used. ``configure()`` is idempotent.
"""

from __future__ import annotations

import logging
import sys

import structlog

_configured = False


def configure(level: str = "info", json: bool | None = None) -> None:
    """Configure structlog and stdlib logging; ``json=None`` picks by TTY."""
    global _configured
    if json is None:
        json = not sys.stdout.isatty()
    lvl = getattr(logging, level.upper(), logging.INFO)
    logging.basicConfig(format="%(message)s", stream=sys.stdout, level=lvl, force=True)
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
        else structlog.dev.ConsoleRenderer(colors=sys.stdout.isatty())
    )
    structlog.configure(
        processors=[*processors, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stdout),
        cache_logger_on_first_use=False,
    )
    _configured = True


def get_logger(name: str, **ctx):
    """A bound logger; configures with defaults if nobody has yet."""
    if not _configured:
        configure()
    return structlog.get_logger(name).bind(**ctx)
