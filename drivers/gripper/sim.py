"""Gripper backend on the simulated world's force-limited fingers."""

from __future__ import annotations

from drivers.errors import DeviceLost
from drivers.gripper.base import Gripper
from drivers.health import Health, HealthState
from drivers.sim.lockstep import advance, advance_until


class SimGripper(Gripper):
    """Commands the opening and reads the noisy opening sensor.

    ``set_opening`` steps the world until the fingers settle or stall on an
    object (the device's 'in motion' bit clears), then returns the sensed
    opening. Timeouts are in simulated seconds.
    """

    def __init__(self, world, name: str = "gripper") -> None:
        self.world = world
        self.name = name
        self.max_opening = world.config.gripper.geometry.max_opening
        self._connected = False

    async def connect(self) -> None:
        self._connected = True

    async def _set_opening(self, opening: float, timeout: float) -> float:
        if not self._connected:
            raise DeviceLost(self.name, "not connected (call connect() first)")
        w = self.world
        w.set_gripper_opening(opening)
        await advance(w, 2 * w.config.physics_dt)
        ramp_done = w.t + abs(w.gripper_opening() - opening) / w.config.gripper.speed
        last = {"t": w.t, "w": w.gripper_opening()}

        def settled() -> bool:
            if not w.gripper_busy:
                return True
            # stalled: the valve has finished its ramp and the fingers have
            # moved less than 2 mm in the last 0.2 s (an object jiggling
            # between them keeps them "in motion" without going anywhere)
            if w.t - last["t"] >= 0.2:
                now = w.gripper_opening()
                stalled = abs(now - last["w"]) < 0.002 and w.t >= ramp_done
                last.update(t=w.t, w=now)
                return stalled
            return False

        await advance_until(w, settled, timeout, self.name, f"set opening {opening:.4g} m")
        return await self.opening()

    async def opening(self) -> float:
        if not self._connected:
            raise DeviceLost(self.name, "not connected (call connect() first)")
        return self.world.gripper_opening()

    async def mount_calibration_sphere(self, radius: float, offset: float) -> None:
        """Clip the calibration sphere (``radius`` m, centre ``offset`` m below the
        closed tips) on the simulated fingers; visual only (see World)."""
        self.world.mount_calibration_sphere(radius, offset)

    async def unmount_calibration_sphere(self) -> None:
        """Take the calibration sphere off (no-op when none is mounted)."""
        self.world.unmount_calibration_sphere()

    def health(self) -> Health:
        if not self._connected:
            return Health(HealthState.OFFLINE, "not connected")
        return Health(HealthState.OK)
