"""Helpers for tests of drivers against emulators that run in wall time."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import threading


def aio(fn):
    """Run an async test body on a fresh event loop."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return asyncio.run(fn(*args, **kwargs))
    return wrapper


@contextlib.contextmanager
def running(world):
    """Step ``world`` against the wall clock in a thread while the block runs."""
    stop = threading.Event()
    t = threading.Thread(target=world.run_realtime, args=(stop,), daemon=True)
    t.start()
    try:
        yield world
    finally:
        stop.set()
        t.join(2)
