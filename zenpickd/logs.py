"""structlog set-up, done once for the package, and a rate limit for log lines.

One format for everything the process logs: structlog events and stdlib
records (drivers, canopen, pymodbus, asyncio, warnings, uncaught exceptions)
go through one stdlib handler whose ``structlog.stdlib.ProcessorFormatter``
renders each as one JSON line (for journald) with the same keys: ``event``,
``level``, ``timestamp``, ``logger_name``, and ``exception`` (the traceback as
one string) when there is one. On a TTY the console renderer is used instead.
``configure()`` may be called again (it replaces the handler).
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

_configured = False
_HANDLER_NAME = "zenpickd"


def _stdlib_name(_logger, _method: str, event_dict: dict) -> dict:
    """A stdlib record's logger name under the key our own events use."""
    record = event_dict.get("_record")
    if record is not None and "logger_name" not in event_dict:
        event_dict["logger_name"] = record.name
    return event_dict


def configure(level: str = "info", json: bool | None = None, stream=None,
              hooks: bool = True) -> None:
    """Route structlog and stdlib logging to ``stream`` (stdout by default) as one
    format; ``json=None`` picks JSON unless the stream is a TTY. ``hooks``: log
    uncaught exceptions (main thread and others) as records too."""
    global _configured
    stream = stream or sys.stdout
    if json is None:
        json = not stream.isatty()
    lvl = getattr(logging, level.upper(), logging.INFO)
    shared = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    renderer = (
        structlog.processors.JSONRenderer()
        if json
        else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=[*shared, _stdlib_name],
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            structlog.processors.StackInfoRenderer(),
            *([structlog.processors.format_exc_info] if json else []),
            renderer,
        ],
    )
    handler = logging.StreamHandler(stream)
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(formatter)
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(lvl)
    logging.captureWarnings(True)
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.stdlib.LoggerFactory(),
        cache_logger_on_first_use=False,
    )
    if hooks:
        _install_excepthooks()
    _configured = True


def _install_excepthooks() -> None:
    """Uncaught exceptions (main thread and others) become one log record each."""
    def main_hook(tp, value, tb):
        if issubclass(tp, KeyboardInterrupt):
            sys.__excepthook__(tp, value, tb)
            return
        get_logger("zenpickd.uncaught").critical("uncaught_exception", exc_info=(tp, value, tb))

    def thread_hook(args):
        if args.exc_type is SystemExit:
            return
        get_logger("zenpickd.uncaught").error(
            "thread_died", thread=getattr(args.thread, "name", None),
            exc_info=(args.exc_type, args.exc_value, args.exc_traceback))

    sys.excepthook = main_hook
    threading.excepthook = thread_hook


def get_logger(name: str, **ctx):
    """A lazy logger: it follows whatever ``configure()`` set last, so module-level
    loggers created at import time log where the daemon later points them."""
    if not _configured:
        configure(hooks=False)               # a process that only imports us keeps its hooks
    return structlog.get_logger(name, logger_name=name, **ctx)


@dataclass
class _Window:
    start: float
    logged: int = 0
    suppressed: int = 0
    timer: Any = None


class RateLimited:
    """At most ``burst`` lines per key in each ``interval`` seconds; lines over that
    are counted, and the count is logged as one ``log_suppressed`` line when the
    window ends (on the running event loop, or at the key's next line).

    ``limited(key, event, level="warning", **fields)`` -> True if logged.
    """

    def __init__(self, log, interval: float = 10.0, burst: int = 1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log, self.interval, self.burst, self.clock = log, interval, burst, clock
        self._windows: dict[str, _Window] = {}
        self.suppressed_total = 0

    def __call__(self, key: str, event: str, level: str = "warning", **fields) -> bool:
        now = self.clock()
        w = self._windows.get(key)
        if w is None or now - w.start >= self.interval:
            if w is not None:
                self._flush(key, w)
            w = self._windows[key] = _Window(now)
        if w.logged < self.burst:
            w.logged += 1
            getattr(self.log, level)(event, **fields)
            return True
        w.suppressed += 1
        self.suppressed_total += 1
        if w.timer is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                loop = None
            if loop is not None:
                delay = max(0.0, w.start + self.interval - now)
                w.timer = loop.call_later(delay, self._flush, key, w)
        return False

    def _flush(self, key: str, w: _Window) -> None:
        if w.timer is not None:
            w.timer.cancel()
            w.timer = None
        if w.suppressed:
            self.log.warning("log_suppressed", key=key, suppressed=w.suppressed,
                             interval_s=self.interval)
            w.suppressed = 0

    def close(self) -> None:
        """Log what is still counted and cancel the timers."""
        for key, w in list(self._windows.items()):
            self._flush(key, w)
