"""Cell PLC interface: belt, encoder, e-stop, chute counter, heartbeat.

``belt_run`` refuses while the stop is latched (``drivers.latch``) and
checks the speed here, before a backend's ``_belt_run``; ``stop`` halts
the belt and latches; ``belt_halt`` is always allowed.
"""

from __future__ import annotations

import abc
import math

from drivers.health import Health
from drivers.latch import Latching


class Plc(Latching, abc.ABC):
    name: str = "plc"
    max_belt_speed: float = 1.0
    """The fastest belt speed the host may ask for (m/s)."""

    @abc.abstractmethod
    async def connect(self) -> None: ...

    async def belt_run(self, speed: float) -> None:
        """Run the belt at ``speed`` m/s (0 <= speed <= max_belt_speed, ValueError
        otherwise); DeviceLatched while the stop is latched."""
        self.latch.check(f"belt run at {speed} m/s")
        if not (isinstance(speed, int | float) and math.isfinite(speed)
                and 0.0 <= speed <= self.max_belt_speed):
            raise ValueError(f"{self.name}: belt speed must be in [0, {self.max_belt_speed}] "
                             f"m/s, got {speed}")
        await self._belt_run(float(speed))

    @abc.abstractmethod
    async def _belt_run(self, speed: float) -> None: ...

    @abc.abstractmethod
    async def belt_halt(self) -> None: ...

    async def _halt(self) -> None:
        await self.belt_halt()

    @abc.abstractmethod
    async def belt_position(self) -> float:
        """Belt encoder position, metres travelled (monotonic)."""

    @abc.abstractmethod
    async def estop(self) -> bool:
        """True while the e-stop (or light curtain) is active."""

    @abc.abstractmethod
    async def chute_count(self) -> int:
        """Objects counted by the chute sensor since power-up."""

    @abc.abstractmethod
    async def heartbeat(self) -> None:
        """Feed the PLC's dead-man: if the host stops calling this for the
        PLC's timeout, the PLC halts the belt by itself."""

    @abc.abstractmethod
    def health(self) -> Health: ...

    async def close(self) -> None:
        """Release the device."""
