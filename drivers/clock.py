"""Clocks the picking logic takes time from.

The same logic runs in real time (``MonotonicClock``) or against the
simulated world, whose clock advances as the world is stepped, so a sim
run goes faster than real time. Times are seconds.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock (monotonic, arbitrary origin)."""

    async def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds of this clock pass."""

    def compute_time(self, measured: float) -> float:
        """How long computing that took ``measured`` s of wall time counts on this
        clock (a simulated clock may use a fixed, machine-independent figure)."""

    async def charge(self, dt: float) -> None:
        """``dt`` s of computing just took place that this clock did not see pass:
        let them pass now (wall time: they did already; nothing to do)."""


class MonotonicClock:
    """Wall time: ``time.monotonic`` and ``asyncio.sleep``."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(max(0.0, dt))

    def compute_time(self, measured: float) -> float:
        return measured

    async def charge(self, dt: float) -> None:
        """Wall time already passed while the computing ran."""
