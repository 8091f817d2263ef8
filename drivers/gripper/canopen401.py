"""Gripper on a CANopen CiA 401 I/O node: analog out = opening command,
analog in = opening sensor (``drivers/eds/cia401_io.eds``).

Connect: NMT pre-operational; the device type must be CiA 401 with
analogue inputs and outputs (0x1000 bits 18/19); the PDOs, RPDO1 =
0x6411:1 (int16) and TPDO1 = 0x6401:1 (int16) event-driven: with
``pdo="configure"`` (default) it writes their communication and mapping
parameters, enables analogue input events (0x6423 = TRUE) with
``sensor_delta`` counts (0x6426:1) and the event timer when given; with
``pdo="verify"`` it refuses a node set otherwise (``DeviceRefused``
naming the object and the value). One count is ``scale`` m.

``set_opening`` sends RPDO1 and waits until the sensor settles (reached,
or blocked by an object: ``drivers.gripper.settle``); readings come from
TPDOs, and by SDO when no TPDO came for ``sensor_poll`` s (a node that
sends on change is silent once the fingers stop). Heartbeat consumer as for
the gantry: no heartbeat for ``min(3 x period, lost_max)`` is
``DeviceLost("gripper")``. SDO runs off the event loop; frames reach the
loop by ``call_soon_threadsafe``.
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

from drivers.canopen import HEARTBEAT, IO_EDS, RPDO1, TPDO1, open_network, pdoconf
from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.gripper.base import Gripper
from drivers.gripper.settle import Settle
from drivers.health import Health, HealthState

log = logging.getLogger("drivers.gripper.canopen401")
I16 = struct.Struct("<h")
RPDO_MAP, TPDO_MAP = 0x64110110, 0x64010110
ANALOG_IO = 0x0C            # 0x1000 bits 18 (analogue inputs) and 19 (outputs), >> 16


class Canopen401Gripper(Gripper):
    def __init__(self, node_id: int = 5, interface: str = "socketcan", channel: str = "can0",
                 bitrate: int | None = 500_000, scale: float = 1e-5, max_opening: float = 0.30,
                 sdo_timeout: float = 0.3, lost_max: float = 0.15, name: str = "gripper",
                 pdo: str = "configure", tpdo_event_timer: float | None = None,
                 sensor_delta: int = 1, sensor_poll: float = 0.02,
                 bus_options: dict | None = None) -> None:
        if not max_opening / scale <= 32767:
            raise ValueError(f"max_opening {max_opening} m needs more than int16 counts of "
                             f"{scale} m")
        if pdo not in ("configure", "verify"):
            raise ValueError(f"pdo must be 'configure' or 'verify', got {pdo!r}")
        self.name, self.node_id, self.scale, self.max_opening = name, node_id, scale, max_opening
        self.bus = {"interface": interface, "channel": channel, **(bus_options or {})}
        if bitrate is not None and interface != "virtual":
            self.bus["bitrate"] = bitrate
        self.sdo_timeout, self.lost_max = sdo_timeout, lost_max
        self.pdo, self.tpdo_event_timer = pdo, tpdo_event_timer
        self.sensor_delta, self.sensor_poll = sensor_delta, sensor_poll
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
            if e.code in (0x08000020, 0x08000021):
                raise DeviceFault(self.name, f"SDO {what} aborted: {e}") from e
            raise DeviceRefused(self.name, f"SDO {what} refused: {e}") from e
        except SdoCommunicationError as e:
            raise DeviceLost(self.name, f"SDO {what}: no answer ({e})") from e

    def _var(self, index: int, sub: int):
        obj = self.node.sdo[index]
        return obj if isinstance(obj, canopen.sdo.SdoVariable) else obj[sub]

    async def _read(self, index: int, sub: int = 0) -> int:
        var = self._var(index, sub)
        return int(await self._sdo(f"read 0x{index:04X}:{sub}", lambda: var.raw))

    async def _write(self, index: int, value: int, sub: int = 0) -> None:
        var = self._var(index, sub)

        def put() -> None:
            var.raw = value
        await self._sdo(f"write 0x{index:04X}:{sub}={value}", put)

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
        self.node.nmt.send_command(0x80)
        dev = await self._read(0x1000)
        if dev & 0xFFFF != 401 or (dev >> 16) & ANALOG_IO != ANALOG_IO:
            raise DeviceRefused(self.name, f"0x1000 device type 0x{dev:08X} is not a CiA 401 "
                                           "node with analogue inputs and outputs")
        if self.pdo == "configure":
            await self._configure_pdos()
        await self._verify_pdos()
        self._hb_period = max(0.001, await self._read(0x1017) / 1e3)
        self._last_hb = time.monotonic()
        self.node.nmt.send_command(0x01)
        if self._watch is None:
            self._watch = asyncio.create_task(self._watchdog(), name="canopen401-watch")
        await self._poll_sensor()
        self._state, self._detail = HealthState.OK, f"node {self.node_id} on {self.bus['channel']}"

    def _pdos(self) -> tuple[tuple[str, int, int, int, tuple[int, ...]], ...]:
        nid = self.node_id
        return (("RPDO1", 0x1400, 0x1600, RPDO1 + nid, (RPDO_MAP,)),
                ("TPDO1", 0x1800, 0x1A00, TPDO1 + nid, (TPDO_MAP,)))

    async def _configure_pdos(self) -> None:
        for name, comm, mapping, cob, entries in self._pdos():
            extra = {}
            if name == "TPDO1" and self.tpdo_event_timer is not None:
                extra[5] = round(self.tpdo_event_timer * 1e3)
            await pdoconf.configure(self._write, comm, mapping, cob, entries, extra)
        await self._write(0x6426, self.sensor_delta, 1)
        await self._write(0x6423, 1)

    async def _verify_pdos(self) -> None:
        for name, comm, mapping, cob, entries in self._pdos():
            await pdoconf.verify(self._read, self.name, name, comm, mapping, cob, entries)
        if not await self._read(0x6423) and not await self._read(0x1800, 5):
            raise DeviceRefused(self.name, "0x6423 analogue input interrupt enable = FALSE and "
                                           "0x1800:5 event timer = 0: the sensor is never sent")

    async def _poll_sensor(self) -> None:
        """One sensor reading by SDO."""
        v = await self._read(0x6401, 1)
        self._on_sensor(I16.unpack(I16.pack(v))[0] * self.scale)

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
        """Until ``pred()``; the sensor is read by SDO when no TPDO came for
        ``sensor_poll`` s."""
        deadline = self._loop.time() + timeout
        while True:
            left = deadline - self._loop.time()
            try:
                await self._changes.until(pred, max(0.0, min(left, self.sensor_poll)),
                                          device=self.name, what=what, check=self._check)
                return
            except DeviceTimeout:
                if self._loop.time() >= deadline:
                    raise DeviceTimeout(self.name, f"{what}: not done within {timeout} s"
                                        ) from None
            if time.monotonic() - self._sensed_at >= self.sensor_poll:
                await self._poll_sensor()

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
