"""Gripper hanging on the cell PLC: opening command and sensor as registers.

Uses the PLC driver's registers (``gripper_cmd`` / ``gripper_sensor``, see
docs/protocols/plc.md): ``set_opening`` writes the command, then polls the
sensor every ``poll`` s until it settles (reached, or blocked by an object:
``drivers.gripper.settle``). The PLC drives its output at its next scan and
publishes the sensor at the scan after, so readings count towards "stopped
on an object" only from two PLC scans after the write (before that the
fingers have not been told to move). PLC link errors come through as the
PLC's typed errors, renamed to this gripper.
"""

from __future__ import annotations

import asyncio

from drivers.errors import DeviceError, DeviceTimeout
from drivers.gripper.base import Gripper
from drivers.gripper.settle import Settle
from drivers.health import Health
from drivers.plc.modbus import ModbusPlc


class PlcGripper(Gripper):
    """On ``plc`` (a ModbusPlc, shared), or on its own Modbus connection to
    ``host:port`` (a second client of the PLC; what config builds)."""

    def __init__(self, plc: ModbusPlc | None = None, host: str | None = None, port: int = 502,
                 unit: int = 1, timeout: float = 0.15, max_opening: float = 0.30,
                 poll: float = 0.02, name: str = "gripper") -> None:
        self._own = plc is None
        if plc is None:
            if host is None:
                raise ValueError("PlcGripper needs plc= or host=")
            plc = ModbusPlc(host, port, unit=unit, timeout=timeout, name=f"{name}.plc")
        self.plc, self.max_opening, self.poll, self.name = plc, max_opening, poll, name

    async def connect(self) -> None:
        await self._guard(self.plc.connect())

    async def _guard(self, aw):
        try:
            return await aw
        except DeviceError as e:
            raise type(e)(self.name, f"via {e.device}: {e.message}") from e

    def latch_now(self, reason: str) -> None:
        """Latch this gripper and the PLC link its commands go through."""
        super().latch_now(reason)
        self.plc.latch.set(reason)

    def release(self) -> None:
        super().release()
        if self._own:
            self.plc.release()

    async def _set_opening(self, opening: float, timeout: float) -> float:
        loop = asyncio.get_running_loop()
        await self._guard(self.plc.set_gripper(opening))
        moving = loop.time() + 2 * self.plc.scan     # the PLC has applied the command
        s = Settle(opening, moving)
        deadline = loop.time() + timeout
        while True:
            sensed = await self.opening()
            now = loop.time()
            if now >= moving or abs(sensed - opening) <= s.tol:
                s.add(now, sensed)
            if s.done:
                return sensed
            if loop.time() > deadline:
                raise DeviceTimeout(self.name, f"opening {opening:.4f} m not settled within "
                                               f"{timeout} s (sensor {sensed:.4f} m)")
            await asyncio.sleep(self.poll)

    async def opening(self) -> float:
        return await self._guard(self.plc.gripper_opening())

    def health(self) -> Health:
        return self.plc.health()

    async def close(self) -> None:
        if self._own:          # a shared PLC link is closed by its owner
            await self.plc.close()
