"""Depth camera backend rendering the simulated world (``drivers.sim.world``)."""

from __future__ import annotations

import asyncio

from drivers.camera.base import Camera, DepthFrame
from drivers.errors import DeviceLost, DeviceTimeout
from drivers.health import Health, HealthState


class SimCamera(Camera):
    """Renders the world's depth camera at the current simulated time.

    A capture does not advance simulated time (rendering costs wall time
    only); frames carry ``t`` on the world's clock and a sequence number.
    """

    def __init__(self, world, name: str = "camera") -> None:
        self.world = world
        self.name = name
        self._open = False
        self._seq = 0

    async def open(self) -> None:
        self._open = True

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        if not self._open:
            raise DeviceLost(self.name, "not open (call open() first)")
        try:
            depth, t = await asyncio.wait_for(asyncio.to_thread(self.world.render_depth),
                                              timeout=max(timeout, 0.001) + 30.0)
        except TimeoutError as e:
            raise DeviceTimeout(self.name, f"no frame within {timeout:.3g} s") from e
        self._seq += 1
        return DepthFrame(depth=depth, t=t, seq=self._seq, intrinsics=self.world.camera_intrinsics)

    async def close(self) -> None:
        self._open = False

    def health(self) -> Health:
        if not self._open:
            return Health(HealthState.OFFLINE, "not open")
        return Health(HealthState.OK)
