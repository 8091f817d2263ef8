"""One log format: structlog events and stdlib records (drivers, canopen, pymodbus,
asyncio, warnings, uncaught exceptions) are the same JSON lines; a traceback is one
record with its ``exception`` field; a TTY gets the console renderer; the rate
limit counts what it drops."""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from zenpickd import logs

ROOT = Path(__file__).resolve().parents[1]
KEYS = {"event", "level", "timestamp", "logger_name"}


@pytest.fixture
def stream():
    buf = io.StringIO()
    logs.configure("info", stream=buf)
    yield buf
    logs.configure("info")


def _records(buf: io.StringIO) -> list[dict]:
    text = buf.getvalue()
    return [json.loads(line) for line in text.splitlines()]   # every line is JSON


def test_stdlib_records_are_the_same_json_lines_as_our_own(stream):
    logs.get_logger("zenpickd.x").info("ours", n=1)
    logging.getLogger("drivers.gantry.grbl").warning("alarm %d on %s", 2, "gantry.x")
    logging.getLogger("canopen.sdo.client").error("SDO abort")
    logging.getLogger("pymodbus.logging").warning("two\nlines")
    logging.getLogger("drivers.plc.modbus").debug("below the level")
    ours, grbl, sdo, modbus = _records(stream)
    for r in (ours, grbl, sdo, modbus):
        assert set(r) >= KEYS, r
    assert (ours["event"], ours["n"], ours["logger_name"]) == ("ours", 1, "zenpickd.x")
    assert grbl == {**grbl, "event": "alarm 2 on gantry.x", "level": "warning",
                    "logger_name": "drivers.gantry.grbl"}
    assert sdo["level"] == "error" and sdo["logger_name"] == "canopen.sdo.client"
    assert modbus["event"] == "two\nlines"


def test_a_traceback_is_one_record_with_its_exception_field(stream):
    try:
        {}["missing"]
    except KeyError:
        logging.getLogger("canopen").exception("PDO callback failed")
        logs.get_logger("zenpickd.y").exception("ours failed", job="pick")
    assert len(stream.getvalue().splitlines()) == 2
    theirs, ours = _records(stream)
    for r in (theirs, ours):
        assert r["exception"].startswith("Traceback (most recent call last):")
        assert "KeyError: 'missing'" in r["exception"]
    assert ours["job"] == "pick" and theirs["event"] == "PDO callback failed"


def test_asyncio_errors_are_json_too(stream):
    loop = asyncio.new_event_loop()
    try:
        loop.call_exception_handler({"message": "socket.accept() out of system resource",
                                     "exception": OSError(24, "Too many open files")})
    finally:
        loop.close()
    (aio,) = _records(stream)
    assert aio["logger_name"] == "asyncio" and "Too many open files" in aio["exception"]


def test_warnings_and_uncaught_exceptions_in_threads_and_main_are_records(tmp_path):
    code = textwrap.dedent("""
        import threading, warnings
        from zenpickd import logs
        logs.configure()
        warnings.warn("old api", UserWarning, stacklevel=1)
        t = threading.Thread(target=lambda: 1 / 0, name="perception_0")
        t.start(); t.join()
        raise RuntimeError("at exit")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 1 and r.stderr == ""
    warn, died, crash = (json.loads(x) for x in r.stdout.splitlines())
    assert warn["logger_name"] == "py.warnings" and "old api" in warn["event"]
    assert died["event"] == "thread_died" and died["thread"] == "perception_0"
    assert "ZeroDivisionError" in died["exception"]
    assert crash["event"] == "uncaught_exception" and "RuntimeError: at exit" in crash["exception"]


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_tty_gets_the_console_renderer():
    tty = _Tty()
    try:
        logs.configure("info", stream=tty)
        logs.get_logger("zenpickd.z").info("hello", n=3)
        logging.getLogger("drivers.x").warning("theirs")
    finally:
        logs.configure("info")
    lines = tty.getvalue().splitlines()
    assert len(lines) == 2 and "hello" in lines[0] and "theirs" in lines[1]
    with pytest.raises(json.JSONDecodeError):
        json.loads(lines[0])


def test_configure_again_replaces_the_handler(stream):
    logs.configure("warning", stream=stream)
    logging.getLogger("drivers.x").warning("once")
    logs.get_logger("zenpickd.x").info("filtered")
    assert [r["event"] for r in _records(stream)] == ["once"]
    assert len(logging.getLogger().handlers) == 1


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_rate_limit_logs_burst_then_counts_then_reports(stream):
    clock = _Clock()
    lim = logs.RateLimited(logs.get_logger("zenpickd.rl"), interval=10.0, burst=2, clock=clock)
    logged = [lim("k", "refused", n=i) for i in range(100)]
    assert logged[:2] == [True, True] and not any(logged[2:])
    lim("other", "refused", n=0)
    clock.t = 10.0
    lim("k", "refused", n=100)               # a new window: the count comes first
    events = [(r["event"], r.get("key"), r.get("suppressed"), r.get("n"))
              for r in _records(stream)]
    assert events == [("refused", None, None, 0), ("refused", None, None, 1),
                      ("refused", None, None, 0), ("log_suppressed", "k", 98, None),
                      ("refused", None, None, 100)]
    assert lim.suppressed_total == 98


def test_rate_limit_reports_at_the_end_of_a_window_on_the_loop(stream):
    async def main():
        lim = logs.RateLimited(logs.get_logger("zenpickd.rl"), interval=0.2, burst=1)
        for _ in range(50):
            lim("k", "refused")
        await asyncio.sleep(0.4)

    asyncio.run(main())
    assert [(r["event"], r.get("suppressed")) for r in _records(stream)] == [
        ("refused", None), ("log_suppressed", 49)]
