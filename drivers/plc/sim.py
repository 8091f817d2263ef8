"""PLC backend on the simulated world's belt, encoder, e-stop and chute sensor."""

from __future__ import annotations

from drivers.errors import DeviceLost, DeviceRefused
from drivers.health import Health, HealthState
from drivers.plc.base import Plc


class SimPlc(Plc):
    """Belt, encoder, e-stop, chute counter; a dead-man on the heartbeat.

    ``watchdog_s``: after ``connect`` the world halts the belt by itself when
    ``heartbeat`` is not called for that long (simulated seconds); None = off.
    """

    def __init__(self, world, watchdog_s: float | None = 5.0, name: str = "plc") -> None:
        self.world = world
        self.name = name
        self.max_belt_speed = world.config.belt.max_speed
        self.watchdog_s = watchdog_s
        self._connected = False

    def _check(self) -> None:
        if not self._connected:
            raise DeviceLost(self.name, "not connected (call connect() first)")

    async def connect(self) -> None:
        with self.world.lock:
            self.world.plc_watchdog_s = self.watchdog_s
            self.world.feed_plc_watchdog()
        self._connected = True

    async def _belt_run(self, speed: float) -> None:
        self._check()
        if self.world.estop:
            raise DeviceRefused(self.name, "belt run refused: e-stop active")
        self.world.feed_plc_watchdog()
        self.world.set_belt_speed(speed)

    async def belt_halt(self) -> None:
        self._check()
        self.world.set_belt_speed(0.0)

    async def belt_position(self) -> float:
        self._check()
        return self.world.belt_position

    async def estop(self) -> bool:
        self._check()
        return bool(self.world.estop)

    async def chute_count(self) -> int:
        self._check()
        return int(self.world.chute_count)

    async def heartbeat(self) -> None:
        self._check()
        self.world.feed_plc_watchdog()

    def health(self) -> Health:
        if not self._connected:
            return Health(HealthState.OFFLINE, "not connected")
        if self.world.estop:
            return Health(HealthState.FAULT, "e-stop active")
        return Health(HealthState.OK)
