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


class MonotonicClock:
    """Wall time: ``time.monotonic`` and ``asyncio.sleep``."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(max(0.0, dt))
