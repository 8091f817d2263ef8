"""Depth camera interface."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from drivers.health import Health


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels: focal lengths and principal point."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class DepthFrame:
    """One depth image.

    depth: (H, W) float32, metres along the optical axis; 0 = invalid.
    t: capture time on the driver's clock, seconds.
    seq: frame counter of the camera.
    """

    depth: np.ndarray
    t: float
    seq: int = 0
    intrinsics: Intrinsics | None = None
    meta: dict = field(default_factory=dict)


class Camera(abc.ABC):
    """A depth camera. ``name`` is the device name used in errors and health."""

    name: str = "camera"

    @abc.abstractmethod
    async def open(self) -> None:
        """Connect; raises DeviceError naming what is missing."""

    @abc.abstractmethod
    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        """Return the next frame; DeviceTimeout after ``timeout`` seconds."""

    async def close(self) -> None:  # noqa: B027 - optional
        """Release the device."""

    @abc.abstractmethod
    def health(self) -> Health: ...
