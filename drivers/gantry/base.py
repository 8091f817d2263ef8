"""Gantry interface: x, y, z in metres, yaw in radians, gantry frame.

Gantry frame: x along belt travel, y across the belt, z up with the belt
surface at z = 0; yaw = angle of the gripper's closing direction from +x.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

from drivers.health import Health


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    z: float
    yaw: float = 0.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.z, self.yaw)


@dataclass(frozen=True)
class MotionLimits:
    """Per-axis limits: speed m/s (yaw rad/s), acceleration m/s^2 (rad/s^2)."""

    v_xy: float = 2.0
    a_xy: float = 10.0
    v_z: float = 1.5
    a_z: float = 10.0
    v_yaw: float = 6.0
    a_yaw: float = 30.0


class Gantry(abc.ABC):
    name: str = "gantry"

    @abc.abstractmethod
    async def connect(self) -> None: ...

    @abc.abstractmethod
    async def home(self, timeout: float = 60.0) -> None:
        """Home all axes; required before moves (DeviceRefused otherwise)."""

    @abc.abstractmethod
    async def move_to(self, pose: Pose, speed: float = 1.0, timeout: float = 10.0) -> Pose:
        """Move and wait until the move completes; returns the reached pose.

        ``speed`` scales the configured limits (0 < speed <= 1). Raises
        DeviceTimeout if not done within ``timeout`` seconds, DeviceFault on
        a drive fault; ``stop()`` from another task ends it with DeviceError.
        """

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop all motion now (idempotent, safe to call in any state)."""

    @abc.abstractmethod
    async def pose(self) -> Pose: ...

    @property
    @abc.abstractmethod
    def homed(self) -> bool: ...

    @abc.abstractmethod
    def health(self) -> Health: ...

    async def close(self) -> None:  # noqa: B027 - optional
        """Release the device."""
