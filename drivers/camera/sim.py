"""Depth camera backend rendering the simulated world (``drivers.sim.world``)."""

from __future__ import annotations

import asyncio

from drivers.camera.base import Camera, DepthFrame
from drivers.errors import DeviceLost, DeviceTimeout
from drivers.health import Health, HealthState
from drivers.sim.lockstep import advance


class SimCamera(Camera):
    """Renders the world's depth camera at the current simulated time.

    A capture waits (in simulated time) for the next frame of a ``fps`` camera
    and renders then; rendering itself costs wall time only (the daemon charges
    its compute time on the sim clock). Frames carry ``t`` on the world's clock
    and a sequence number.
    """

    def __init__(self, world, frame_rate: float = 30.0, name: str = "camera") -> None:
        self.world = world
        self.name = name
        if not frame_rate >= 0:
            raise ValueError(f"frame_rate must be >= 0 Hz, got {frame_rate}")
        self.fps = float(frame_rate)
        """Frames per (simulated) second: a capture waits for the next frame, as a
        driver waits for a fresh one from an Xtion (0: a frame at once)."""
        self._open = False
        self._seq = 0

    async def open(self) -> None:
        self._open = True

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        if not self._open:
            raise DeviceLost(self.name, "not open (call open() first)")
        if self.fps > 0:                  # the next frame of the camera's own clock
            period = 1.0 / self.fps
            wait = period - (self.world.t % period)
            if wait < period - 1e-9:
                await advance(self.world, wait)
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
