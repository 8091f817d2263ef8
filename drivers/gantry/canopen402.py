"""Gantry of four CiA 402 servo drives over CANopen (canopen 2.4 on python-can).

Connection (``connect``), per axis: NMT pre-operational; SDO checks of the
device type (402) and of the PDO mapping (the EDS defaults: RPDO1 =
controlword + target position, TPDO1 = statusword + position actual; a
drive mapped otherwise is refused); read the heartbeat producer time
(0x1017); write the host heartbeat consumer time (0x1016:1, the drive's
dead-man), profile velocity/acceleration and mode 1 (profile position);
NMT start; the 402 state machine to "operation enabled" (fault reset
first). The host then sends its own heartbeat every ``host_heartbeat`` s
from the event loop, so a stalled loop trips the drives' dead-man.

Blocking canopen calls (SDO) run in a one-thread executor, never on the
event loop; TPDO, EMCY and heartbeat frames arrive on canopen's notifier
thread and are handed to the loop with ``call_soon_threadsafe``.

Faults: a node whose heartbeat stops for ``min(3 x period, lost_max)`` is
``DeviceLost("gantry.<axis>")``; an EMCY or a fault statusword is
``DeviceFault("gantry.<axis>", "EMCY 0x8611 following error")``. A fault
ends the move in progress and every later command until ``reset()``; the
gantry never re-enables itself. Units: the drives count increments,
``scale`` metres (yaw: radians) per increment.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen import AXIS_EDS, EMCY, HEARTBEAT, RPDO1, TPDO1, cia402, open_network
from drivers.canopen.cia402 import PDO
from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.gantry.base import Gantry, MotionLimits, Pose, Travel
from drivers.health import Health, HealthState
from drivers.link import Backoff

log = logging.getLogger("drivers.gantry.canopen402")
AXES = ("x", "y", "z", "yaw")


@dataclass(frozen=True)
class AxisConfig:
    """One drive: CANopen node id and SI units per increment."""

    node_id: int
    scale: float

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {self.node_id}")
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0 units/increment, got {self.scale}")


DEFAULT_AXES = {"x": AxisConfig(1, 1e-5), "y": AxisConfig(2, 1e-5), "z": AxisConfig(3, 1e-5),
                "yaw": AxisConfig(4, 1e-4)}


class _Axis:
    def __init__(self, name: str, cfg: AxisConfig) -> None:
        self.name, self.cfg = name, cfg
        self.device = f"gantry.{name}"
        self.node: canopen.RemoteNode | None = None
        self.sw = 0
        self.pos = 0
        self.cw = 0
        self.target = 0
        self.seen = 0               # TPDOs since the last command

    @property
    def fresh(self) -> bool:
        """A status the drive made after our last command: the first TPDO after a
        command may have been sent before the drive read it, the second cannot
        (TPDOs come every event-timer period, RPDOs are read within one)."""
        return self.seen >= 2
        self.hb_period = 0.05
        self.last_hb = 0.0
        self.nmt = 0


class Canopen402Gantry(Gantry):
    """Four drives on one CAN bus; bus settings follow python-can's names
    (``interface``, ``channel``, ``bitrate``, more in ``bus_options``).
    ``axes``: axis -> AxisConfig or {"node_id": .., "scale": ..}."""

    def __init__(self, axes: dict[str, AxisConfig] | None = None, interface: str = "socketcan",
                 channel: str = "can0", bitrate: int | None = 500_000,
                 limits: MotionLimits | None = None, travel: Travel | dict | None = None,
                 host_node_id: int = 0x7F,
                 sdo_timeout: float = 0.3, sdo_retries: int = 2, lost_max: float = 0.15,
                 host_heartbeat: float = 0.05, deadman: float = 0.2,
                 drive_heartbeat: float | None = None,
                 home_order: tuple[tuple[str, ...], ...] = (("z",), ("x", "y", "yaw")),
                 name: str = "gantry", eds: str | None = None,
                 bus_options: dict | None = None) -> None:
        axes = {ax: cfg if isinstance(cfg, AxisConfig) else AxisConfig(**cfg)
                for ax, cfg in (axes or DEFAULT_AXES).items()}
        if set(axes) != set(AXES):
            raise ValueError(f"axes must be exactly {AXES}, got {tuple(axes)}")
        self.name = name
        self.axes = {ax: _Axis(ax, cfg) for ax, cfg in axes.items()}
        for a in self.axes.values():
            a.device = f"{name}.{a.name}"
        self.bus = {"interface": interface, "channel": channel, **(bus_options or {})}
        if bitrate is not None and interface != "virtual":
            self.bus["bitrate"] = bitrate
        self.limits = limits or MotionLimits()
        self.travel = Travel.of(travel) or Travel()
        self.host_node_id = host_node_id
        self.sdo_timeout, self.sdo_retries = sdo_timeout, sdo_retries
        self.lost_max, self.host_heartbeat, self.deadman = lost_max, host_heartbeat, deadman
        self.drive_heartbeat = drive_heartbeat  # s; None: keep the drive's 0x1017
        self.home_order = home_order
        self.eds = eds or str(AXIS_EDS)
        self.network: canopen.Network | None = None
        self.bad_frames = 0
        self._exec = ThreadPoolExecutor(1, thread_name_prefix="canopen-sdo")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changes = Changes()
        self._fault: DeviceError | None = None
        self._state, self._detail = HealthState.OFFLINE, "not connected"
        self._homed = False
        self._speed: float | None = None
        self._tasks: list[asyncio.Task] = []
        self._backoff = Backoff(first=0.1, cap=2.0)

    # -- helpers -----------------------------------------------------------------
    def _limit(self, ax: str) -> tuple[float, float]:
        L = self.limits
        return {"x": (L.v_xy, L.a_xy), "y": (L.v_xy, L.a_xy), "z": (L.v_z, L.a_z),
                "yaw": (L.v_yaw, L.a_yaw)}[ax]

    async def _sdo(self, a: _Axis, what: str, fn: Callable[[], object]) -> object:
        """Run one blocking SDO access off the loop, retrying aborts and timeouts."""
        assert self._loop is not None
        err: Exception | None = None
        for attempt in range(self.sdo_retries + 1):
            try:
                return await self._loop.run_in_executor(self._exec, fn)
            except SdoAbortedError as e:
                err = e
                log.warning("%s: SDO %s aborted (%s), attempt %d", a.device, what, e, attempt + 1)
            except SdoCommunicationError as e:
                err = e
                log.warning("%s: SDO %s: %s, attempt %d", a.device, what, e, attempt + 1)
        if isinstance(err, SdoAbortedError):
            raise DeviceFault(a.device, f"SDO {what} aborted: {err}")
        raise DeviceLost(a.device, f"SDO {what}: no answer ({err})")

    async def _read(self, a: _Axis, index: int, sub: int = 0) -> int:
        assert a.node is not None
        var = a.node.sdo[index] if sub == 0 else a.node.sdo[index][sub]
        return int(await self._sdo(a, f"read 0x{index:04X}:{sub}", lambda: var.raw))

    async def _write(self, a: _Axis, index: int, value: int, sub: int = 0) -> None:
        assert a.node is not None
        var = a.node.sdo[index] if sub == 0 else a.node.sdo[index][sub]

        def put() -> None:
            var.raw = value
        await self._sdo(a, f"write 0x{index:04X}:{sub}={value}", put)

    def _send(self, a: _Axis, cw: int, target: int | None = None) -> None:
        if self.network is None:
            raise DeviceLost(self.name, "not connected")
        a.cw = cw
        if target is not None:
            a.target = target
        a.seen = 0
        try:
            self.network.send_message(RPDO1 + a.cfg.node_id, PDO.pack(cw, a.target))
        except Exception as e:   # python-can raises CanError/OSError
            raise DeviceLost(a.device, f"cannot send RPDO: {e}") from e

    def _wake(self) -> None:
        self._changes.wake()

    def _set_fault(self, err: DeviceError) -> None:
        if self._fault is None:
            log.error("%s", err)
            self._fault = err
            self._state, self._detail = HealthState.FAULT, str(err)
        self._wake()

    def _check(self) -> None:
        if self._fault is not None:
            raise type(self._fault)(self._fault.device, self._fault.message)

    async def _wait(self, pred: Callable[[], bool], timeout: float, what: str,
                    device: str | None = None, stops: int | None = None) -> None:
        def check() -> None:
            self._check()
            if stops is not None and self.stop_count != stops:
                raise DeviceError(self.name, f"{what}: stopped by stop()")

        await self._changes.until(pred, timeout, device=device or self.name, what=what,
                                  check=check)

    # -- frames from the notifier thread ------------------------------------------------
    def _subscribe(self, a: _Axis) -> None:
        assert self.network is not None and self._loop is not None
        loop = self._loop

        def on_tpdo(can_id: int, data: bytes, ts: float) -> None:
            if len(data) != PDO.size:
                self.bad_frames += 1
                log.warning("%s: TPDO of %d bytes ignored: %s", a.device, len(data),
                            bytes(data).hex())
                return
            sw, pos = PDO.unpack(bytes(data))
            loop.call_soon_threadsafe(self._on_status, a, sw, pos)

        def on_emcy(can_id: int, data: bytes, ts: float) -> None:
            if len(data) != 8:
                self.bad_frames += 1
                log.warning("%s: EMCY of %d bytes ignored", a.device, len(data))
                return
            code, reg = struct.unpack_from("<HB", bytes(data))
            loop.call_soon_threadsafe(self._on_emcy, a, code, reg)

        def on_hb(can_id: int, data: bytes, ts: float) -> None:
            if len(data) < 1:
                self.bad_frames += 1
                return
            a.last_hb = time.monotonic()
            if data[0] == canopen_bootup and a.nmt not in (0, canopen_bootup):
                loop.call_soon_threadsafe(self._on_bootup, a)
            a.nmt = data[0]

        self.network.subscribe(TPDO1 + a.cfg.node_id, on_tpdo)
        self.network.subscribe(EMCY + a.cfg.node_id, on_emcy)
        self.network.subscribe(HEARTBEAT + a.cfg.node_id, on_hb)

    def _on_status(self, a: _Axis, sw: int, pos: int) -> None:
        a.sw, a.pos = sw, pos
        a.seen += 1
        if sw & cia402.SW_FAULT and self._state is not HealthState.CONNECTING:
            self._set_fault(DeviceFault(a.device, f"drive in fault (statusword 0x{sw:04X})"))
        self._wake()

    def _on_emcy(self, a: _Axis, code: int, reg: int) -> None:
        if code == 0:
            log.info("%s: EMCY reset", a.device)
            return
        self._set_fault(DeviceFault(a.device, f"EMCY 0x{code:04X} {cia402.emcy_text(code)}"
                                              f" (error register 0x{reg:02X})"))

    def _on_bootup(self, a: _Axis) -> None:
        self._homed = False
        self._set_fault(DeviceLost(a.device, "node rebooted (boot-up seen); homing lost"))

    async def _watch(self) -> None:
        """Host heartbeat out, drive heartbeats in (consumer)."""
        while True:
            now = time.monotonic()
            net = self.network
            if net is not None:
                with contextlib.suppress(Exception):
                    net.send_message(HEARTBEAT + self.host_node_id, bytes([cia402_nmt_op]))
            if self._state in (HealthState.OK, HealthState.DEGRADED):
                for a in self.axes.values():
                    limit = min(3 * a.hb_period, self.lost_max)
                    silent = now - a.last_hb
                    if silent > limit:
                        self._set_fault(DeviceLost(
                            a.device, f"no heartbeat for {silent * 1e3:.0f} ms"
                                      f" (limit {limit * 1e3:.0f} ms)"))
            await asyncio.sleep(min(self.host_heartbeat, 0.02))

    # -- connection ---------------------------------------------------------------------
    async def connect(self, timeout: float = 5.0) -> None:
        """Open the bus and bring all drives to operation enabled (retry with backoff)."""
        self._loop = asyncio.get_running_loop()
        deadline = self._loop.time() + timeout
        while True:
            try:
                await self._connect_once()
                self._backoff.reset()
                return
            except DeviceRefused:
                raise
            except DeviceError as e:
                self._backoff.failed()
                self._state, self._detail = HealthState.FAULT, str(e)
                wait = self._backoff.delay()
                if self._loop.time() + wait > deadline:
                    raise
                log.warning("gantry connect failed (%s); retry in %.2f s", e, wait)
                await asyncio.sleep(wait)

    async def _connect_once(self) -> None:
        self._state, self._detail, self._fault = HealthState.CONNECTING, "connecting", None
        if self.network is None:
            self.network = net = await open_network(self.bus, self._loop, self._exec, self.name)
            for a in self.axes.values():
                a.node = canopen.RemoteNode(a.cfg.node_id, self.eds)
                a.node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
                net.add_node(a.node)
                self._subscribe(a)
            self._tasks.append(asyncio.create_task(self._watch(), name="canopen402-watch"))
        for a in self.axes.values():
            await self._configure(a)
        for a in self.axes.values():
            await self._enable(a)
        self._state, self._detail = HealthState.OK, f"{self.bus['interface']}:{self.bus['channel']}"

    async def _configure(self, a: _Axis) -> None:
        assert a.node is not None
        a.node.nmt.send_command(0x80)   # enter pre-operational
        dev = await self._read(a, 0x1000)
        if dev & 0xFFFF != cia402.DEVICE_PROFILE:
            raise DeviceRefused(a.device, f"device type 0x{dev:08X} is not a CiA 402 drive")
        rx = (await self._read(a, 0x1600, 1), await self._read(a, 0x1600, 2))
        tx = (await self._read(a, 0x1A00, 1), await self._read(a, 0x1A00, 2))
        if rx != cia402.RPDO1_MAP or tx != cia402.TPDO1_MAP:
            raise DeviceRefused(a.device, "PDO mapping differs from the EDS defaults: RPDO1 "
                                f"{[hex(v) for v in rx]}, TPDO1 {[hex(v) for v in tx]}")
        if self.drive_heartbeat is not None:  # configure the drive's producer time
            await self._write(a, 0x1017, round(self.drive_heartbeat * 1e3))
        a.hb_period = max(0.001, await self._read(a, 0x1017) / 1e3)
        await self._write(a, 0x1016, (self.host_node_id << 16) | round(self.deadman * 1e3), 1)
        await self._write(a, 0x6060, cia402.MODE_PROFILE_POSITION)
        v, acc = self._limit(a.name)
        await self._write(a, 0x6081, round(v / a.cfg.scale))
        await self._write(a, 0x6083, round(acc / a.cfg.scale))
        self._speed = 1.0
        a.last_hb = time.monotonic()
        a.node.nmt.send_command(0x01)   # start: operational

    async def _enable(self, a: _Axis, timeout: float = 1.0) -> None:
        await self._wait(lambda: a.fresh, timeout, "first TPDO", a.device)
        if cia402.state_of(a.sw) == cia402.FAULT:
            self._send(a, cia402.FAULT_RESET)
            await self._wait(lambda: cia402.state_of(a.sw) != cia402.FAULT, timeout,
                             "fault reset", a.device)
        self._send(a, 0)
        for cw, state in ((cia402.SHUTDOWN, cia402.READY_TO_SWITCH_ON),
                          (cia402.SWITCH_ON, cia402.SWITCHED_ON),
                          (cia402.ENABLE_OPERATION, cia402.OPERATION_ENABLED)):
            self._send(a, cw, a.pos)
            await self._wait(lambda s=state: a.fresh and cia402.state_of(a.sw) == s, timeout,
                             f"state '{state}'", a.device)

    async def reset(self, timeout: float = 5.0) -> None:
        """Clear a fault: re-configure and re-enable all drives (homing is kept
        unless a drive rebooted)."""
        self._fault = None
        await self.connect(timeout)

    # -- motion ---------------------------------------------------------------------------
    async def _set_speed(self, speed: float) -> None:
        if self._speed == speed:
            return
        for a in self.axes.values():
            v, acc = self._limit(a.name)
            await self._write(a, 0x6081, max(1, round(v * speed / a.cfg.scale)))
            await self._write(a, 0x6083, max(1, round(acc * speed * speed / a.cfg.scale)))
        self._speed = speed

    def _ready(self) -> None:
        self._check()
        if self._state not in (HealthState.OK, HealthState.DEGRADED):
            raise DeviceLost(self.name, f"not connected ({self._detail})")

    async def _home(self, timeout: float) -> None:
        self._ready()
        stops = self.stop_count
        assert self._loop is not None
        deadline = self._loop.time() + timeout
        self._homed = False
        for group in self.home_order:
            axes = [self.axes[ax] for ax in group]
            for a in axes:
                await self._write(a, 0x6060, cia402.MODE_HOMING)
                self._send(a, cia402.ENABLE_OPERATION)
            for a in axes:
                self._send(a, cia402.ENABLE_OPERATION | cia402.CW_NEW_SET_POINT)
            try:
                await self._wait(
                    lambda axes=axes: all(a.fresh and a.sw & _HOMED == _HOMED for a in axes),
                    max(0.0, deadline - self._loop.time()), f"homing {group}", stops=stops)
                bad = [a for a in axes if a.sw & cia402.SW_HOMING_ERROR]
                if bad:
                    raise DeviceFault(bad[0].device, "homing error")
            finally:
                for a in axes:
                    with contextlib.suppress(DeviceError):
                        self._send(a, cia402.ENABLE_OPERATION, a.pos)
                        await self._write(a, 0x6060, cia402.MODE_PROFILE_POSITION)
        self._homed = True

    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        values = dict(zip(AXES, pose.as_tuple(), strict=True))
        self._ready()
        stops = self.stop_count
        await self._set_speed(speed)
        targets = {ax: round(values[ax] / self.axes[ax].cfg.scale) for ax in AXES}
        run = cia402.ENABLE_OPERATION | cia402.CW_CHANGE_IMMEDIATELY
        ack = cia402.SW_SET_POINT_ACK
        try:
            for ax, a in self.axes.items():
                self._send(a, run | cia402.CW_NEW_SET_POINT, targets[ax])
            await self._wait(lambda: all(a.fresh and a.sw & ack for a in self.axes.values()),
                             min(timeout, 1.0), "set-point acknowledge", stops=stops)
            for a in self.axes.values():
                self._send(a, run)

            def done() -> bool:
                for a in self.axes.values():
                    if a.sw & cia402.SW_FOLLOWING_ERROR:
                        raise DeviceFault(a.device, "following error")
                return all(a.fresh and not a.sw & ack and a.sw & cia402.SW_TARGET_REACHED
                           for a in self.axes.values())
            await self._wait(done, timeout, f"move to {pose}", stops=stops)
        except DeviceTimeout:
            await self._halt()
            raise
        return self._pose()

    async def _halt(self) -> None:
        if self.network is not None:
            for a in self.axes.values():
                with contextlib.suppress(DeviceError):
                    self._send(a, a.cw | cia402.CW_HALT)
        self._wake()

    def _pose(self) -> Pose:
        p = {ax: a.pos * a.cfg.scale for ax, a in self.axes.items()}
        return Pose(p["x"], p["y"], p["z"], p["yaw"])

    async def pose(self) -> Pose:
        self._check()
        return self._pose()

    @property
    def homed(self) -> bool:
        return self._homed

    def health(self) -> Health:
        return Health(self._state, self._detail)

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(BaseException):
                await t
        self._tasks.clear()
        if self.network is not None:
            await self._halt()
            net, self.network = self.network, None
            await asyncio.get_running_loop().run_in_executor(self._exec, net.disconnect)
        self._exec.shutdown(wait=False)
        self._state, self._detail = HealthState.OFFLINE, "closed"


CanopenGantry = Canopen402Gantry   # the name the daemon's wiring uses
canopen_bootup = 0x00
cia402_nmt_op = 0x05
_HOMED = cia402.SW_HOMING_ATTAINED | cia402.SW_TARGET_REACHED
