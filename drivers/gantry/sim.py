"""Gantry backend moving the simulated world's gantry in lockstep."""

from __future__ import annotations

from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused
from drivers.gantry.base import Gantry, MotionLimits, Pose
from drivers.health import Health, HealthState
from drivers.sim.lockstep import advance_until

AXES = ("x", "y", "z", "yaw")


class SimGantry(Gantry):
    """x, y, z, yaw of ``world.gantry``; an awaited move steps the world until done.

    ``limits`` (default: the world's) are written to the world's gantry model
    like drive parameters. Travel limits come from ``world.config.travel``.
    Timeouts are in simulated seconds.
    """

    def __init__(self, world, limits: MotionLimits | None = None, name: str = "gantry") -> None:
        self.world = world
        self.name = name
        self.limits = limits or world.config.limits
        self._connected = False
        self._homed = False
        self._stopped = 0
        self._fault = ""

    async def connect(self) -> None:
        lim = self.limits
        with self.world.lock:
            self.world.gantry.limits = {"x": (lim.v_xy, lim.a_xy), "y": (lim.v_xy, lim.a_xy),
                                        "z": (lim.v_z, lim.a_z), "yaw": (lim.v_yaw, lim.a_yaw)}
        self._connected = True

    def _check_ready(self) -> None:
        if not self._connected:
            raise DeviceLost(self.name, "not connected (call connect() first)")
        if self.world.estop:
            raise DeviceFault(self.name, "e-stop active")

    async def home(self, timeout: float = 60.0) -> None:
        self._check_ready()
        park = self.world.config.park
        self._homed = True
        try:
            await self.move_to(park, 1.0, timeout)
        except DeviceError:
            self._homed = False
            raise

    async def move_to(self, pose: Pose, speed: float = 1.0, timeout: float = 10.0) -> Pose:
        self._check_ready()
        if not self._homed:
            raise DeviceRefused(self.name, "not homed (call home() first)")
        if not 0.0 < speed <= 1.0:
            raise DeviceRefused(self.name, f"speed scale {speed} not in (0, 1]")
        target = dict(zip(AXES, pose.as_tuple(), strict=True))
        for ax, v in target.items():
            lo, hi = self.world.config.travel[ax]
            if not lo <= v <= hi:
                unit = "rad" if ax == "yaw" else "m"
                raise DeviceRefused(
                    f"{self.name}.{ax}",
                    f"target {ax}={v:.4g} {unit} outside travel [{lo:.4g}, {hi:.4g}]")
        stops = self._stopped
        w = self.world
        with w.lock:
            w.gantry.command(target, speed)

        def done() -> bool:
            return not w.gantry.moving or w.estop or self._stopped != stops

        try:
            await advance_until(w, done, timeout, self.name, f"move to {pose}")
        except DeviceError:
            with w.lock:
                w.gantry.halt()
            raise
        if w.estop:
            raise DeviceFault(self.name, "e-stop active")
        if self._stopped != stops:
            raise DeviceError(self.name, "move stopped")
        return await self.pose()

    async def stop(self) -> None:
        self._stopped += 1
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
