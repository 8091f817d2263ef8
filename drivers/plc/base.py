"""Cell PLC interface: belt, encoder, e-stop, chute counter, heartbeat."""

from __future__ import annotations

import abc

from drivers.health import Health


class Plc(abc.ABC):
    name: str = "plc"

    @abc.abstractmethod
    async def connect(self) -> None: ...

    @abc.abstractmethod
    async def belt_run(self, speed: float) -> None:
        """Run the belt at ``speed`` m/s (>= 0)."""

    @abc.abstractmethod
    async def belt_halt(self) -> None: ...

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

    async def close(self) -> None:  # noqa: B027 - optional
        """Release the device."""
