"""The belt modes: continuous (the belt runs at ``picking.belt_speed``) and
clean (the belt stands; when nothing worth picking is left it advances
``picking.clean_advance`` m and stands again).

Only the job that owns motion calls these (the picking job, at its safe
points); belt runs go through ``Plc.belt_run``, so the stop latch refuses
them after a safe stop.
"""

from __future__ import annotations

from drivers.clock import Clock
from drivers.plc.base import Plc

MODES = ("continuous", "clean")


class Belt:
    def __init__(self, plc: Plc, clock: Clock, speed: float, clean_advance: float) -> None:
        self.plc, self.clock = plc, clock
        self.speed, self.clean_advance = float(speed), float(clean_advance)

    def speed_in(self, mode: str) -> float:
        """The belt speed the picker tracks in ``mode`` (m/s)."""
        return self.speed if mode == "continuous" else 0.0

    async def apply(self, mode: str) -> float:
        """Run or halt the belt for ``mode``; returns the speed the picker tracks."""
        if mode == "continuous" and self.speed > 0:
            await self.plc.belt_run(self.speed)
        else:
            await self.plc.belt_halt()
        return self.speed_in(mode)

    async def advance(self, dist: float | None = None) -> float:
        """Clean mode: run until the encoder shows ``dist`` m (default
        clean_advance) or a bounded time passed, then halt; returns the travel."""
        dist = self.clean_advance if dist is None else float(dist)
        p0 = await self.plc.belt_position()
        speed = max(self.speed, 0.05)
        await self.plc.belt_run(speed)
        deadline = self.clock.now() + dist / speed * 3 + 2.0
        try:
            while (await self.plc.belt_position()) - p0 < dist and self.clock.now() < deadline:
                await self.clock.sleep(0.05)
        finally:
            await self.plc.belt_halt()
        return (await self.plc.belt_position()) - p0

    async def halt(self) -> None:
        await self.plc.belt_halt()
