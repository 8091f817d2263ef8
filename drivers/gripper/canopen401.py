"""Gripper on a CANopen CiA 401 I/O node: analog out = opening command,
analog in = opening sensor (``drivers/eds/cia401_io.eds``).

PDOs as the EDS defaults (RPDO1 = 0x6411:1 int16, TPDO1 = 0x6401:1 int16,
checked by SDO at ``connect``); one count is ``scale`` m. ``set_opening``
sends RPDO1 and waits until the sensor settles (reached, or blocked by an
object: ``drivers.gripper.settle``). Heartbeat consumer as for the gantry:
no heartbeat for ``min(3 x period, lost_max)`` is ``DeviceLost("gripper")``.
SDO runs off the event loop; frames reach the loop by
``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from concurrent.futures import ThreadPoolExecutor

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen import HEARTBEAT, IO_EDS, RPDO1, TPDO1, open_network
from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused
from drivers.gripper.base import Gripper
from drivers.gripper.settle import Settle
from drivers.health import Health, HealthState

log = logging.getLogger("drivers.gripper.canopen401")
I16 = struct.Struct("<h")
RPDO_MAP, TPDO_MAP = 0x64110110, 0x64010110


class Canopen401Gripper(Gripper):
    def __init__(self, node_id: int = 5, interface: str = "socketcan", channel: str = "can0",
                 bitrate: int | None = 500_000, scale: float = 1e-5, max_opening: float = 0.30,
                 sdo_timeout: float = 0.3, lost_max: float = 0.15, name: str = "gripper",
                 bus_options: dict | None = None) -> None:
        if not max_opening / scale <= 32767:
            raise ValueError(f"max_opening {max_opening} m needs more than int16 counts of "
                             f"{scale} m")
        self.name, self.node_id, self.scale, self.max_opening = name, node_id, scale, max_opening
        self.bus = {"interface": interface, "channel": channel, **(bus_options or {})}
        if bitrate is not None and interface != "virtual":
            self.bus["bitrate"] = bitrate
        self.sdo_timeout, self.lost_max = sdo_timeout, lost_max
        self.network: canopen.Network | None = None
        self.node: canopen.RemoteNode | None = None
        self._exec = ThreadPoolExecutor(1, thread_name_prefix="canopen401-sdo")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sensed: float | None = None
        self._sensed_at = 0.0
        self._settle: Settle | None = None
        self._changes = Changes()
        self._hb_period = 0.05
        self._last_hb = 0.0
        self._fault: DeviceError | None = None
        self._state, self._detail = HealthState.OFFLINE, "not connected"
        self._watch: asyncio.Task | None = None

    async def _sdo(self, what: str, fn):
        try:
            return await self._loop.run_in_executor(self._exec, fn)
        except SdoAbortedError as e:
            raise DeviceFault(self.name, f"SDO {what} aborted: {e}") from e
        except SdoCommunicationError as e:
            raise DeviceLost(self.name, f"SDO {what}: no answer ({e})") from e

    async def connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._fault, self._state, self._detail = None, HealthState.CONNECTING, "connecting"
        if self.network is None:
            self.network = net = await open_network(self.bus, self._loop, self._exec, self.name)
            self.node = canopen.RemoteNode(self.node_id, str(IO_EDS))
            self.node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
            net.add_node(self.node)
            net.subscribe(TPDO1 + self.node_id, self._on_tpdo)
            net.subscribe(HEARTBEAT + self.node_id, self._on_hb)
        node = self.node
        node.nmt.send_command(0x80)
        dev = await self._sdo("read 0x1000", lambda: node.sdo[0x1000].raw)
        if dev & 0xFFFF != 401:
            raise DeviceRefused(self.name, f"device type 0x{dev:08X} is not a CiA 401 I/O node")
        rx = await self._sdo("read 0x1600:1", lambda: node.sdo[0x1600][1].raw)
        tx = await self._sdo("read 0x1A00:1", lambda: node.sdo[0x1A00][1].raw)
        if (rx, tx) != (RPDO_MAP, TPDO_MAP):
            raise DeviceRefused(self.name, f"PDO mapping differs from the EDS defaults: "
                                           f"RPDO1 0x{rx:08X}, TPDO1 0x{tx:08X}")
        self._hb_period = max(0.001, await self._sdo("read 0x1017",
                                                     lambda: node.sdo[0x1017].raw) / 1e3)
        self._last_hb = time.monotonic()
        node.nmt.send_command(0x01)
        if self._watch is None:
            self._watch = asyncio.create_task(self._watchdog(), name="canopen401-watch")
        t0 = time.monotonic()
        await self._wait(lambda: self._sensed_at > t0, 1.0, "first sensor TPDO")
        self._state, self._detail = HealthState.OK, f"node {self.node_id} on {self.bus['channel']}"

    # -- frames (notifier thread) ---------------------------------------------------
    def _on_tpdo(self, can_id: int, data: bytes, ts: float) -> None:
        if len(data) != 2:
            log.warning("gripper: TPDO of %d bytes ignored", len(data))
            return
        v = I16.unpack(bytes(data))[0] * self.scale
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._on_sensor, v)

    def _on_hb(self, can_id: int, data: bytes, ts: float) -> None:
        self._last_hb = time.monotonic()

    def _on_sensor(self, v: float) -> None:
        self._sensed, self._sensed_at = v, time.monotonic()
        if self._settle is not None:
            self._settle.add(self._loop.time(), v)
        self._changes.wake()

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            if self._state is HealthState.OK:
                limit = min(3 * self._hb_period, self.lost_max)
                silent = time.monotonic() - self._last_hb
                if silent > limit:
                    self._fault = DeviceLost(self.name, f"no heartbeat for {silent * 1e3:.0f} ms"
                                                        f" (limit {limit * 1e3:.0f} ms)")
                    log.error("%s", self._fault)
                    self._state, self._detail = HealthState.FAULT, str(self._fault)
                    self._changes.wake()

    def _check(self) -> None:
        if self._fault is not None:
            raise type(self._fault)(self._fault.device, self._fault.message)

    async def _wait(self, pred, timeout: float, what: str) -> None:
        await self._changes.until(pred, timeout, device=self.name, what=what, check=self._check)

    # -- Gripper --------------------------------------------------------------------------
    async def _set_opening(self, opening: float, timeout: float) -> float:
        self._check()
        if self.network is None:
            raise DeviceLost(self.name, "not connected")
        self._settle = s = Settle(opening, self._loop.time())
        try:
            self.network.send_message(RPDO1 + self.node_id, I16.pack(round(opening / self.scale)))
            await self._wait(lambda: s.done, timeout, f"opening {opening:.4f} m")
        finally:
            self._settle = None
        return s.readings[-1][1]

    async def opening(self) -> float:
        self._check()
        if self._sensed is None:
            raise DeviceLost(self.name, "no sensor reading yet")
        return self._sensed

    def health(self) -> Health:
        return Health(self._state, self._detail)

    async def close(self) -> None:
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(BaseException):
                await self._watch
            self._watch = None
        if self.network is not None:
            net, self.network = self.network, None
            await asyncio.get_running_loop().run_in_executor(self._exec, net.disconnect)
        self._exec.shutdown(wait=False)
        self._state, self._detail = HealthState.OFFLINE, "closed"


CanopenGripper = Canopen401Gripper   # the name the daemon's wiring uses
