"""Gantry backend moving the simulated world's gantry in lockstep."""

from __future__ import annotations

from drivers.errors import DeviceError, DeviceFault, DeviceLost
from drivers.gantry.base import AXES, Gantry, MotionLimits, Pose, Travel
from drivers.health import Health, HealthState
from drivers.sim.lockstep import advance_until


class SimGantry(Gantry):
    """x, y, z, yaw of ``world.gantry``; an awaited move steps the world until done.

    ``limits`` (default: the world's) are written to the world's gantry model
    like drive parameters. ``travel`` (default: ``world.config.travel``) are
    the software limits the base class checks. Timeouts are in simulated
    seconds. Homing moves to ``world.config.park`` (the homed pose).
    """

    def __init__(self, world, limits: MotionLimits | None = None,
                 travel: Travel | dict | None = None, name: str = "gantry") -> None:
        self.world = world
        self.name = name
        self.limits = limits or world.config.limits
        self.travel = Travel.of(travel) or Travel.of(world.config.travel)
        self._connected = False
        self._homed = False

    async def connect(self) -> None:
        lim = self.limits
        with self.world.lock:
            self.world.gantry.limits = {ax: lim.axis(ax) for ax in AXES}
        self._connected = True

    def _check_ready(self) -> None:
        if not self._connected:
            raise DeviceLost(self.name, "not connected (call connect() first)")
        if self.world.estop:
            raise DeviceFault(self.name, "e-stop active")

    async def _home(self, timeout: float) -> None:
        self._check_ready()
        self._homed = False             # as the wire backends: homed only once it is done
        await self._run(self.world.config.park, 1.0, timeout)
        self._homed = True

    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        self._check_ready()
        return await self._run(pose, speed, timeout)

    async def _run(self, pose: Pose, speed: float, timeout: float) -> Pose:
        target = dict(zip(AXES, pose.as_tuple(), strict=True))
        stops = self.stop_count
        w = self.world
        with w.lock:
            w.gantry.command(target, speed)

        def done() -> bool:
            return not w.gantry.moving or w.estop or self.stop_count != stops

        try:
            await advance_until(w, done, timeout, self.name, f"move to {pose}")
        except DeviceError:
            with w.lock:
                w.gantry.halt()
            raise
        if w.estop:
            raise DeviceFault(self.name, "e-stop active")
        if self.stop_count != stops:
            raise DeviceError(self.name, f"move to {pose}: stopped ({self.latch.reason})")
        return await self.pose()

    async def _halt(self) -> None:
        with self.world.lock:
            self.world.gantry.halt()

    async def pose(self) -> Pose:
        with self.world.lock:
            p = self.world.gantry.position
            return Pose(p["x"], p["y"], p["z"], p["yaw"])

    @property
    def homed(self) -> bool:
        return self._homed

    def health(self) -> Health:
        if not self._connected:
            return Health(HealthState.OFFLINE, "not connected")
        if self.world.estop:
            return Health(HealthState.FAULT, "e-stop active")
        if not self._homed:
            return Health(HealthState.DEGRADED, "not homed")
        return Health(HealthState.OK)
