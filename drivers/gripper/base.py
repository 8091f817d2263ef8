"""Gripper interface: opening = distance between finger tips, metres.

``set_opening`` refuses while the stop is latched (``drivers.latch``) and
checks the range once, here, before a backend's ``_set_opening`` runs. A
stop opens nothing: the gripper keeps what it holds (``_halt`` sends no
new command by default).
"""

from __future__ import annotations

import abc
import math

from drivers.health import Health
from drivers.latch import Latching


class Gripper(Latching, abc.ABC):
    name: str = "gripper"
    max_opening: float = 0.30
    """The largest commandable opening (m)."""

    @abc.abstractmethod
    async def connect(self) -> None: ...

    async def set_opening(self, opening: float, timeout: float = 2.0) -> float:
        """Command the opening (m) and wait until it settles or is blocked by
        an object (force limit); returns the sensed opening. DeviceLatched
        while the stop is latched; ValueError outside [0, max_opening]."""
        self.latch.check(f"opening {opening} m")
        if not (isinstance(opening, int | float) and math.isfinite(opening)
                and 0.0 <= opening <= self.max_opening):
            raise ValueError(f"{self.name}: opening must be in [0, {self.max_opening}] m, "
                             f"got {opening}")
        return await self._set_opening(float(opening), timeout)

    @abc.abstractmethod
    async def _set_opening(self, opening: float, timeout: float) -> float: ...

    async def _halt(self) -> None:
        """Hold: a stop opens nothing and closes nothing."""

    @abc.abstractmethod
    async def opening(self) -> float:
        """The opening sensor's reading, metres."""

    @abc.abstractmethod
    def health(self) -> Health: ...

    async def close(self) -> None:
        """Release the device."""
