"""Gantry backend moving the simulated world's gantry in lockstep."""

from __future__ import annotations

from drivers.errors import DeviceError, DeviceFault, DeviceLost
from drivers.gantry.base import AXES, Gantry, Motion, MotionLimits, Pose, Travel
from drivers.gantry.path import plan_path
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

        await self._advance(lambda: not w.gantry.moving, timeout, stops, f"move to {pose}")
        return await self.pose()

    async def _advance(self, reached, timeout: float, stops: int, what: str) -> None:
        """Step the world until ``reached()``, an e-stop or a stop since ``stops``;
        halted on a timeout; DeviceFault on the e-stop, DeviceError on the stop."""
        w = self.world

        def done() -> bool:
            return reached() or w.estop or self.stop_count != stops

        try:
            await advance_until(w, done, timeout, self.name, what)
        except DeviceError:
            with w.lock:
                w.gantry.halt()
            raise
        if w.estop:
            raise DeviceFault(self.name, "e-stop active")
        if self.stop_count != stops:
            raise DeviceError(self.name, f"{what}: stopped ({self.latch.reason})")

    async def _queue(self, waypoints, speed: float, timeout: float, stops: int) -> Motion:
        """The whole path planned blended (``drivers.gantry.path``) and run by the
        world's gantry model; each wait steps the world to its arrival."""
        self._check_ready()
        if self.stop_count != stops:
            raise DeviceError(self.name, f"path stopped before it began ({self.latch.reason})")
        w = self.world
        with w.lock:
            here = Pose(*(w.gantry.position[ax] for ax in AXES))
            plan = plan_path(here, waypoints, self.limits, speed)
            w.gantry.command_plan(plan)
            t_start = w.t
        motion = Motion(tuple(wp.pose for wp in waypoints), plan.arrivals)

        async def run() -> None:
            for i, arr in enumerate(plan.arrivals):
                left = max(0.0, arr - (w.t - t_start))
                await self._advance(
                    lambda arr=arr: w.t - t_start >= arr - 1e-9 or not w.gantry.moving,
                    left + timeout, stops, f"path to waypoint {i} {waypoints[i].pose}")
                # where it was at the arrival (the world may have stepped a little past)
                motion.arrived(plan.pose(arr) if w.t - t_start >= arr else await self.pose())

        return motion.start(run())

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
