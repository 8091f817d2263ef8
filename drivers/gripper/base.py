"""Gripper interface: opening = distance between finger tips, metres."""

from __future__ import annotations

import abc

from drivers.health import Health


class Gripper(abc.ABC):
    name: str = "gripper"

    @abc.abstractmethod
    async def connect(self) -> None: ...

    @abc.abstractmethod
    async def set_opening(self, opening: float, timeout: float = 2.0) -> float:
        """Command the opening (m) and wait until it settles or is blocked by
        an object (force limit); returns the sensed opening."""

    @abc.abstractmethod
    async def opening(self) -> float:
        """The opening sensor's reading, metres."""

    @abc.abstractmethod
    def health(self) -> Health: ...

    async def close(self) -> None:  # noqa: B027 - optional
        """Release the device."""
