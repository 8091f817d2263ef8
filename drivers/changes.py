"""Waking the tasks that wait for a device's state to change.

A driver's receive path (a status report, a PDO, a fault) calls ``wake()``;
a task waiting for a condition on that state sleeps in ``until`` until the
next wake (or ``poll`` s, whichever is first) and tests again.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable

from drivers.errors import DeviceTimeout


class Changes:
    """One per driver; use from the event loop's thread only."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def wake(self) -> None:
        """Wake every task in ``until``."""
        self._event.set()
        self._event = asyncio.Event()

    async def until(self, pred: Callable[[], bool], timeout: float, *, device: str, what: str,
                    check: Callable[[], None] | None = None, poll: float = 0.05) -> None:
        """Return once ``pred()`` holds. ``check()`` runs before each test and
        raises the driver's fault; after ``timeout`` s, DeviceTimeout naming
        ``device`` and ``what``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            if check is not None:
                check()
            if pred():
                return
            left = deadline - loop.time()
            if left <= 0:
                raise DeviceTimeout(device, f"{what}: not done within {timeout} s")
            ev = self._event
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ev.wait(), min(left, poll))
