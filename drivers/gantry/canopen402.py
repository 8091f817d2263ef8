"""Gantry of four CiA 402 servo drives over CANopen (canopen 2.4 on python-can).

Connection (``connect``), per axis: NMT pre-operational; SDO checks of the
device type (402) and of the supported drive modes 0x6502 (profile
position and homing); the PDOs it relies on, RPDO1 = controlword +
target position and TPDO1 = statusword + position actual, event-driven
(transmission type 254/255): with ``pdo="configure"`` (default) it writes
their communication and mapping parameters (CiA 301's procedure: PDO
invalid, mapping cleared, entries, count, PDO valid; the TPDO's inhibit
time and event timer when given), with ``pdo="verify"`` it only reads them
and refuses a drive set otherwise (``DeviceRefused`` naming the axis, the
object and the value); heartbeat producer 0x1017 and the host heartbeat
consumer 0x1016:1 (the drive's dead-man); the halt option code 0x605D
(``halt_option``, default 2: a stop ends on the drive's quick-stop ramp
0x6085, not on the move's own deceleration); homing method 0x6098, home
offset 0x607C, homing speeds 0x6099 and acceleration 0x609A when the axis
config gives them; NMT start; the 402 state machine to "operation
enabled" (fault reset first). The host sends its own heartbeat every
``host_heartbeat`` s from the event loop, so a stalled loop trips the
drives' dead-man.

Status: a TPDO on change is enough. After each command the driver reads
the statusword by SDO (the answer is later than the command), and any TPDO
received after that answer counts; while waiting, a status older than
``status_poll`` s is read again by SDO. Nothing needs a TPDO every 10 ms.

Moves: one straight line in (x, y, z, yaw): each axis's profile velocity,
acceleration and deceleration (0x6081/0x6083/0x6084) are its distance
times a common factor, the largest that keeps every axis within its
limits, so every drive's own trapezoid has the same shape and the axes
arrive together.

Blocking canopen calls (SDO) run in a one-thread executor, never on the
event loop; TPDO, EMCY, heartbeat and SDO-response frames arrive on
canopen's notifier thread and are handed to the loop with
``call_soon_threadsafe``.

Faults: a node whose heartbeat stops for ``min(3 x period, lost_max)`` is
``DeviceLost("gantry.<axis>")``; an EMCY or a fault statusword is
``DeviceFault("gantry.<axis>", "EMCY 0x8611 following error")``; a boot-up
message from a configured drive (it restarted: NMT reset or power cycle)
is ``DeviceFault`` and clears ``homed``. A fault ends the move in progress
and every later command until ``reset()``; the gantry never re-enables
itself. Units: the drives count increments, ``scale`` metres (yaw:
radians) per increment.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen import (
    AXIS_EDS,
    EMCY,
    HEARTBEAT,
    RPDO1,
    TPDO1,
    cia402,
    open_network,
    pdoconf,
)
from drivers.canopen.cia402 import PDO
from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.gantry.base import Gantry, Motion, MotionLimits, Pose, Travel
from drivers.health import Health, HealthState
from drivers.link import Backoff

log = logging.getLogger("drivers.gantry.canopen402")
AXES = ("x", "y", "z", "yaw")
BOOTUP = 0x00
NMT_OPERATIONAL = 0x05
_HOMED = cia402.SW_HOMING_ATTAINED | cia402.SW_TARGET_REACHED
_TRANSIENT_ABORTS = (0x08000020, 0x08000021)
PDO_MODES = ("configure", "verify")


@dataclass(frozen=True)
class AxisConfig:
    """One drive: CANopen node id, SI units per increment, and its homing.

    ``homing_method`` (0x6098) and ``home_offset`` (m or rad, written to
    0x607C) are written at connect when given (None: the drive's own);
    ``homing_speeds`` = (search for switch, search for zero) m/s (0x6099)
    and ``homing_acceleration`` m/s^2 (0x609A) with them.
    """

    node_id: int
    scale: float
    homing_method: int | None = None
    home_offset: float | None = None
    homing_speeds: tuple[float, float] = (0.05, 0.005)
    homing_acceleration: float = 0.5

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {self.node_id}")
        if not self.scale > 0:
            raise ValueError(f"scale must be > 0 units/increment, got {self.scale}")
        object.__setattr__(self, "homing_speeds", tuple(float(v) for v in self.homing_speeds))
        if len(self.homing_speeds) != 2 or not all(v > 0 for v in self.homing_speeds):
            raise ValueError(f"homing_speeds must be two speeds > 0, got {self.homing_speeds}")
        if not self.homing_acceleration > 0:
            raise ValueError(f"homing_acceleration must be > 0, got {self.homing_acceleration}")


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
        self.status_seq = 0           # frame sequence number behind sw
        self.status_at = 0.0          # monotonic time of the last status
        self.sdo_seq = 0              # sequence number of the last SDO response
        self.confirm_seq: int | None = None   # the SDO answer after the last command
        self.hb_period = 0.05
        self.last_hb = 0.0
        self.nmt: int | None = None
        self.configured = False
        self.enabled = False
        self.profile: tuple[int, int, int] | None = None
        self.end_velocity: int | None = None      # 0x6082 as last written
        self.identity: tuple[int, int, int] = (0, 0, 0)

    @property
    def fresh(self) -> bool:
        """The status is later than the drive's reading of our last command."""
        return self.confirm_seq is not None and self.status_seq >= self.confirm_seq


class Canopen402Gantry(Gantry):
    """Four drives on one CAN bus; bus settings follow python-can's names
    (``interface``, ``channel``, ``bitrate``, more in ``bus_options``).
    ``axes``: axis -> AxisConfig or a mapping of its fields."""

    def __init__(self, axes: dict[str, AxisConfig] | None = None, interface: str = "socketcan",
                 channel: str = "can0", bitrate: int | None = 500_000,
                 limits: MotionLimits | None = None, travel: Travel | dict | None = None,
                 host_node_id: int = 0x7F,
                 sdo_timeout: float = 0.3, sdo_retries: int = 2, lost_max: float = 0.15,
                 host_heartbeat: float = 0.05, deadman: float = 0.2,
                 drive_heartbeat: float | None = None, pdo: str = "configure",
                 tpdo_event_timer: float | None = None, tpdo_inhibit: float | None = None,
                 status_poll: float = 0.25, halt_option: int | None = 2,
                 home_order: tuple[tuple[str, ...], ...] = (("z",), ("x", "y", "yaw")),
                 name: str = "gantry", eds: str | None = None,
                 bus_options: dict | None = None) -> None:
        axes = {ax: cfg if isinstance(cfg, AxisConfig) else AxisConfig(**cfg)
                for ax, cfg in (axes or DEFAULT_AXES).items()}
        if set(axes) != set(AXES):
            raise ValueError(f"axes must be exactly {AXES}, got {tuple(axes)}")
        if pdo not in PDO_MODES:
            raise ValueError(f"pdo must be one of {PDO_MODES}, got {pdo!r}")
        for what, v in (("tpdo_event_timer", tpdo_event_timer), ("tpdo_inhibit", tpdo_inhibit)):
            if v is not None and not 0 <= v <= 6.5:
                raise ValueError(f"{what} must be in [0, 6.5] s or None, got {v}")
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
        self.pdo, self.tpdo_event_timer, self.tpdo_inhibit = pdo, tpdo_event_timer, tpdo_inhibit
        self.status_poll = status_poll
        self.halt_option = halt_option  # 0x605D written at connect; None: the drive's
        self.home_order = home_order
        self.eds = eds or str(AXIS_EDS)
        self.network: canopen.Network | None = None
        self.bad_frames = 0
        self._seq = 0                  # frames seen, counted on the notifier thread
        self._exec = ThreadPoolExecutor(1, thread_name_prefix="canopen-sdo")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changes = Changes()
        self._fault: DeviceError | None = None
        self._state, self._detail = HealthState.OFFLINE, "not connected"
        self._homed = False
        self._tasks: list[asyncio.Task] = []
        self._backoff = Backoff(first=0.1, cap=2.0)

    # -- SDO ---------------------------------------------------------------------
    async def _sdo(self, a: _Axis, what: str, fn: Callable[[], object]) -> object:
        """Run one blocking SDO access off the loop, retrying transient aborts
        and timeouts; an abort that refuses the value is DeviceRefused at once."""
        assert self._loop is not None
        err: Exception | None = None
        for attempt in range(self.sdo_retries + 1):
            try:
                return await self._loop.run_in_executor(self._exec, fn)
            except SdoAbortedError as e:
                if e.code not in _TRANSIENT_ABORTS:
                    raise DeviceRefused(a.device, f"SDO {what} refused: {e}") from e
                err = e
                log.warning("%s: SDO %s aborted (%s), attempt %d", a.device, what, e, attempt + 1)
            except SdoCommunicationError as e:
                err = e
                log.warning("%s: SDO %s: %s, attempt %d", a.device, what, e, attempt + 1)
        if isinstance(err, SdoAbortedError):
            raise DeviceFault(a.device, f"SDO {what} aborted: {err}")
        raise DeviceLost(a.device, f"SDO {what}: no answer ({err})")

    @staticmethod
    def _var(a: _Axis, index: int, sub: int):
        assert a.node is not None
        obj = a.node.sdo[index]
        return obj if isinstance(obj, canopen.sdo.SdoVariable) else obj[sub]

    async def _read(self, a: _Axis, index: int, sub: int = 0) -> int:
        var = self._var(a, index, sub)
        return int(await self._sdo(a, f"read 0x{index:04X}:{sub}", lambda: var.raw))

    async def _write(self, a: _Axis, index: int, value: int, sub: int = 0) -> None:
        var = self._var(a, index, sub)

        def put() -> None:
            var.raw = value
        await self._sdo(a, f"write 0x{index:04X}:{sub}={value}", put)

    async def _confirm(self, a: _Axis) -> None:
        """Read the statusword by SDO: from then on the status is fresh."""
        sw = await self._read(a, 0x6041)
        seq = a.sdo_seq
        if a.status_seq < seq:
            a.sw, a.status_seq, a.status_at = sw, seq, time.monotonic()
        a.confirm_seq = seq
        self._wake()

    # -- RPDO out -------------------------------------------------------------------
    def _send(self, a: _Axis, cw: int, target: int | None = None, stale: bool = True) -> None:
        """Send RPDO1; ``stale``: the status no longer counts until confirmed."""
        if self.network is None:
            raise DeviceLost(self.name, "not connected")
        a.cw = cw
        if target is not None:
            a.target = target
        if stale:
            a.confirm_seq = None
        try:
            self.network.send_message(RPDO1 + a.cfg.node_id, PDO.pack(cw, a.target))
        except Exception as e:   # python-can raises CanError/OSError
            raise DeviceLost(a.device, f"cannot send RPDO: {e}") from e

    def _guard(self, stops: int, what: str) -> None:
        """Nothing more reaches the drives once stop() was called."""
        if self.stop_count != stops:
            raise DeviceError(self.name, f"{what}: stopped by stop()")
        self.latch.check(what)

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
                    device: str | None = None, stops: int | None = None,
                    poll: Iterable[_Axis] = ()) -> None:
        """Until ``pred()``; statuses of ``poll`` axes older than ``status_poll``
        s are read again by SDO (a drive that sends TPDOs only on change)."""
        assert self._loop is not None
        poll = list(poll)
        device = device or self.name

        def check() -> None:
            self._check()
            if stops is not None and self.stop_count != stops:
                raise DeviceError(self.name, f"{what}: stopped by stop()")

        deadline = self._loop.time() + timeout
        while True:
            left = deadline - self._loop.time()
            step = min(left, self.status_poll) if poll else left
            try:
                await self._changes.until(pred, max(0.0, step), device=device, what=what,
                                          check=check)
                return
            except DeviceTimeout:
                if not poll or self._loop.time() >= deadline:
                    raise DeviceTimeout(device, f"{what}: not done within {timeout} s") from None
            now = time.monotonic()
            for a in poll:
                if now - a.status_at >= self.status_poll:
                    await self._confirm(a)

    # -- frames from the notifier thread ------------------------------------------------
    def _subscribe(self, a: _Axis) -> None:
        assert self.network is not None and self._loop is not None
        loop = self._loop

        def next_seq() -> int:
            self._seq += 1
            return self._seq

        def on_tpdo(can_id: int, data: bytes, ts: float) -> None:
            if len(data) != PDO.size:
                self.bad_frames += 1
                log.warning("%s: TPDO of %d bytes ignored: %s", a.device, len(data),
                            bytes(data).hex())
                return
            sw, pos = PDO.unpack(bytes(data))
            with contextlib.suppress(RuntimeError):      # the loop closed under us
                loop.call_soon_threadsafe(self._on_status, a, sw, pos, next_seq())

        def on_sdo_response(can_id: int, data: bytes, ts: float) -> None:
            a.sdo_seq = next_seq()       # runs before canopen's SDO client sees the frame

        def on_emcy(can_id: int, data: bytes, ts: float) -> None:
            if len(data) != 8:
                self.bad_frames += 1
                log.warning("%s: EMCY of %d bytes ignored", a.device, len(data))
                return
            code, reg = struct.unpack_from("<HB", bytes(data))
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._on_emcy, a, code, reg)

        def on_hb(can_id: int, data: bytes, ts: float) -> None:
            if len(data) < 1:
                self.bad_frames += 1
                return
            a.last_hb = time.monotonic()
            if data[0] == BOOTUP:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._on_bootup, a)
            a.nmt = data[0]

        nid = a.cfg.node_id
        self.network.subscribe(0x580 + nid, on_sdo_response)
        self.network.subscribe(TPDO1 + nid, on_tpdo)
        self.network.subscribe(EMCY + nid, on_emcy)
        self.network.subscribe(HEARTBEAT + nid, on_hb)

    def _on_status(self, a: _Axis, sw: int, pos: int, seq: int) -> None:
        a.pos = pos
        if seq > a.status_seq:
            a.sw, a.status_seq, a.status_at = sw, seq, time.monotonic()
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
        was = a.configured
        a.configured = a.enabled = False
        a.profile = a.end_velocity = None
        if was:
            self._homed = False
            self._set_fault(DeviceFault(a.device, "boot-up: the drive restarted (NMT reset or "
                                                  "power cycle); homing lost"))

    async def _watch(self) -> None:
        """Host heartbeat out, drive heartbeats in (consumer)."""
        while True:
            now = time.monotonic()
            net = self.network
            if net is not None:
                with contextlib.suppress(Exception):
                    net.send_message(HEARTBEAT + self.host_node_id, bytes([NMT_OPERATIONAL]))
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
        """Open the bus, configure every drive and enable it (retry with backoff).
        While the stop is latched the drives are configured but not enabled."""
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
                self._subscribe(a)            # before add_node: our SDO hook runs first
                net.add_node(a.node)
            self._tasks.append(asyncio.create_task(self._watch(), name="canopen402-watch"))
        for a in self.axes.values():
            await self._configure(a)
        if not self.latch.latched:
            for a in self.axes.values():
                await self._enable(a)
        self._state, self._detail = HealthState.OK, f"{self.bus['interface']}:{self.bus['channel']}"

    async def _configure(self, a: _Axis) -> None:
        assert a.node is not None
        a.configured = a.enabled = False
        a.node.nmt.send_command(0x80)   # enter pre-operational
        dev = await self._read(a, 0x1000)
        if dev & 0xFFFF != cia402.DEVICE_PROFILE:
            raise DeviceRefused(a.device, f"0x1000 device type 0x{dev:08X} is not a CiA 402 "
                                          "drive")
        a.identity = tuple([await self._read(a, 0x1018, k) for k in (1, 2, 3)])
        modes = await self._read(a, 0x6502)
        for mode, label in ((cia402.MODE_PROFILE_POSITION, "profile position"),
                            (cia402.MODE_HOMING, "homing")):
            if not modes >> cia402.MODE_BITS[mode] & 1:
                raise DeviceRefused(a.device, f"0x6502 supported drive modes = 0x{modes:08X}: "
                                              f"no {label} (bit {cia402.MODE_BITS[mode]})")
        if self.pdo == "configure":
            await self._configure_pdos(a)
        await self._verify_pdos(a)
        if self.drive_heartbeat is not None:  # configure the drive's producer time
            await self._write(a, 0x1017, round(self.drive_heartbeat * 1e3))
        hb = await self._read(a, 0x1017)
        if hb == 0:
            raise DeviceRefused(a.device, "0x1017 producer heartbeat time = 0 (off): set "
                                          "drive_heartbeat or the drive's heartbeat")
        a.hb_period = hb / 1e3
        await self._write(a, 0x1016, (self.host_node_id << 16) | round(self.deadman * 1e3), 1)
        await self._write(a, 0x6060, cia402.MODE_PROFILE_POSITION)
        if self.halt_option is not None:
            await self._write(a, 0x605D, self.halt_option)
        await self._configure_homing(a)
        a.profile = a.end_velocity = None
        a.last_hb = time.monotonic()
        a.node.nmt.send_command(0x01)   # start: operational
        a.pos = await self._read(a, 0x6064)
        a.target = a.pos
        a.configured = True

    def _pdos(self, a: _Axis) -> tuple[tuple[str, int, int, int, tuple[int, ...]], ...]:
        nid = a.cfg.node_id
        return (("RPDO1", 0x1400, 0x1600, RPDO1 + nid, cia402.RPDO1_MAP),
                ("TPDO1", 0x1800, 0x1A00, TPDO1 + nid, cia402.TPDO1_MAP))

    async def _configure_pdos(self, a: _Axis) -> None:
        async def write(index: int, value: int, sub: int) -> None:
            await self._write(a, index, value, sub)
        for name, comm, mapping, cob, entries in self._pdos(a):
            extra = {}
            if name == "TPDO1" and self.tpdo_inhibit is not None:
                extra[3] = round(self.tpdo_inhibit * 1e4)
            if name == "TPDO1" and self.tpdo_event_timer is not None:
                extra[5] = round(self.tpdo_event_timer * 1e3)
            await pdoconf.configure(write, comm, mapping, cob, entries, extra)

    async def _verify_pdos(self, a: _Axis) -> None:
        """Refuse a drive whose PDOs are not what this driver relies on."""
        async def read(index: int, sub: int) -> int:
            return await self._read(a, index, sub)
        for name, comm, mapping, cob, entries in self._pdos(a):
            await pdoconf.verify(read, a.device, name, comm, mapping, cob, entries)
        if self.tpdo_event_timer is not None:
            et = await self._read(a, 0x1800, 5)
            if et != round(self.tpdo_event_timer * 1e3):
                raise DeviceRefused(a.device, f"0x1800:5 TPDO1 event timer = {et} ms: "
                                              f"configured {self.tpdo_event_timer * 1e3:.0f} ms")

    async def _configure_homing(self, a: _Axis) -> None:
        c = a.cfg
        if c.homing_method is not None:
            await self._write(a, 0x6098, c.homing_method)
            fast, slow = c.homing_speeds
            await self._write(a, 0x6099, max(1, round(fast / c.scale)), 1)
            await self._write(a, 0x6099, max(1, round(slow / c.scale)), 2)
            await self._write(a, 0x609A, max(1, round(c.homing_acceleration / c.scale)))
        if c.home_offset is not None:
            await self._write(a, 0x607C, round(c.home_offset / c.scale))

    async def _enable(self, a: _Axis, timeout: float = 1.0) -> None:
        """The state machine to operation enabled; refused once the stop latches
        (a controlword reaches no drive after stop())."""
        self.latch.check(f"enabling {a.device}")
        await self._confirm(a)
        if cia402.state_of(a.sw) == cia402.FAULT_REACTION_ACTIVE:
            await self._wait(lambda: cia402.state_of(a.sw) == cia402.FAULT, timeout,
                             "fault reaction", a.device, poll=[a])
        if cia402.state_of(a.sw) == cia402.FAULT:
            self.latch.check(f"fault reset of {a.device}")
            self._send(a, cia402.FAULT_RESET)
            await self._confirm(a)
            await self._wait(lambda: a.fresh and cia402.state_of(a.sw) != cia402.FAULT,
                             timeout, "fault reset", a.device, poll=[a])
        self.latch.check(f"enabling {a.device}")
        self._send(a, 0)
        for cw, state in ((cia402.SHUTDOWN, cia402.READY_TO_SWITCH_ON),
                          (cia402.SWITCH_ON, cia402.SWITCHED_ON),
                          (cia402.ENABLE_OPERATION, cia402.OPERATION_ENABLED)):
            self.latch.check(f"enabling {a.device}")
            self._send(a, cw, a.pos)
            await self._confirm(a)
            await self._wait(lambda s=state: a.fresh and cia402.state_of(a.sw) == s, timeout,
                             f"state '{state}'", a.device, poll=[a])
        a.enabled = True

    async def reset(self, timeout: float = 5.0) -> None:
        """Clear a fault: re-configure and re-enable all drives (homing is kept
        unless a drive rebooted)."""
        self._fault = None
        await self.connect(timeout)

    # -- motion ---------------------------------------------------------------------------
    async def _ready(self) -> None:
        self._check()
        if self._state not in (HealthState.OK, HealthState.DEGRADED):
            raise DeviceLost(self.name, f"not connected ({self._detail})")
        for a in self.axes.values():
            if not a.enabled:            # connected while latched: enable now
                await self._enable(a)

    def _line(self, values: dict[str, float], speed: float, start: Pose | None = None
              ) -> dict[str, tuple[int, int, int]]:
        """Per-axis (velocity, acceleration, deceleration) in increments so that
        every axis's trapezoid is its distance times one shape: a straight line
        from ``start`` (default: where the axes are) to ``values``."""
        here = ({ax: a.pos * a.cfg.scale for ax, a in self.axes.items()} if start is None
                else dict(zip(AXES, start.as_tuple(), strict=True)))
        dist = {ax: abs(values[ax] - here[ax]) for ax in self.axes}
        lim = {ax: self.limits.axis(ax) for ax in AXES}
        moving = [ax for ax in AXES if dist[ax] > self.axes[ax].cfg.scale]
        kv = min((lim[ax][0] * speed / dist[ax] for ax in moving), default=0.0)
        ka = min((lim[ax][1] * speed * speed / dist[ax] for ax in moving), default=0.0)
        out = {}
        for ax, a in self.axes.items():
            if ax in moving:
                v, acc = dist[ax] * kv, dist[ax] * ka
            else:
                v, acc = lim[ax][0] * speed, lim[ax][1] * speed * speed
            vi, ai = max(1, round(v / a.cfg.scale)), max(1, round(acc / a.cfg.scale))
            out[ax] = (vi, ai, ai)
        return out

    async def _set_profiles(self, profiles: dict[str, tuple[int, int, int]], stops: int,
                            axes: Iterable[str] = AXES,
                            end_velocity: dict[str, int] | None = None) -> None:
        """Write the profile objects that differ from what the drive has (and the
        end velocity 0x6082 of the axes in ``end_velocity``)."""
        for ax in axes:
            a = self.axes[ax]
            want, have = profiles[ax], a.profile
            a.profile = None                    # unknown until every write went through
            for k, index in enumerate((0x6081, 0x6083, 0x6084)):
                if have is None or have[k] != want[k]:
                    self._guard(stops, "profile")
                    await self._write(a, index, want[k])
            if end_velocity is not None and a.end_velocity != end_velocity[ax]:
                a.end_velocity = None
                self._guard(stops, "profile")
                await self._write(a, 0x6082, end_velocity[ax])
                a.end_velocity = end_velocity[ax]
            a.profile = want

    async def _home(self, timeout: float) -> None:
        await self._ready()
        stops = self.stop_count
        assert self._loop is not None
        deadline = self._loop.time() + timeout
        self._homed = False
        for group in self.home_order:
            axes = [self.axes[ax] for ax in group]
            try:
                for a in axes:
                    await self._write(a, 0x6060, cia402.MODE_HOMING)
                self._guard(stops, f"homing {group}")
                for a in axes:
                    self._send(a, cia402.ENABLE_OPERATION)
                for a in axes:
                    self._send(a, cia402.ENABLE_OPERATION | cia402.CW_NEW_SET_POINT)
                for a in axes:
                    await self._confirm(a)

                def done(axes=axes) -> bool:
                    for a in axes:
                        if a.fresh and a.sw & cia402.SW_HOMING_ERROR:
                            raise DeviceFault(a.device, f"homing error (method "
                                                        f"{a.cfg.homing_method or 'of the drive'})")
                    return all(a.fresh and a.sw & _HOMED == _HOMED for a in axes)
                await self._wait(done, max(0.0, deadline - self._loop.time()),
                                 f"homing {group}", stops=stops, poll=axes)
            finally:
                for a in axes:
                    with contextlib.suppress(DeviceError):
                        if self.stop_count == stops and not self.latch.latched:
                            self._send(a, cia402.ENABLE_OPERATION, stale=False)
                        await self._write(a, 0x6060, cia402.MODE_PROFILE_POSITION)
            for a in axes:
                a.pos = await self._read(a, 0x6064)
                a.target = a.pos
        self._homed = True

    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        values = dict(zip(AXES, pose.as_tuple(), strict=True))
        await self._ready()
        stops = self.stop_count
        await self._set_profiles(self._line(values, speed), stops)
        self._guard(stops, f"move to {pose}")
        targets = {ax: round(values[ax] / self.axes[ax].cfg.scale) for ax in AXES}
        run = cia402.ENABLE_OPERATION | cia402.CW_CHANGE_IMMEDIATELY
        ack = cia402.SW_SET_POINT_ACK
        axes = list(self.axes.values())
        try:
            for ax, a in self.axes.items():
                self._send(a, run | cia402.CW_NEW_SET_POINT, targets[ax])
            for a in axes:
                await self._confirm(a)
            await self._wait(lambda: all(a.fresh and a.sw & ack for a in axes),
                             min(timeout, 1.0), "set-point acknowledge", stops=stops, poll=axes)
            for a in axes:
                self._send(a, run, stale=False)

            def done() -> bool:
                for a in axes:
                    if a.sw & cia402.SW_FOLLOWING_ERROR:
                        raise DeviceFault(a.device, "following error")
                return all(a.fresh and not a.sw & ack and a.sw & cia402.SW_TARGET_REACHED
                           for a in axes)
            await self._wait(done, timeout, f"move to {pose}", stops=stops, poll=axes)
        except DeviceTimeout:
            await self._halt()
            raise
        return self._pose()

    async def _queue(self, waypoints, speed: float, timeout: float, stops: int) -> Motion:
        """Buffered set-points (``drivers.gantry.canopen402_path``); arrivals
        predicted by the host planner (``plan_path``) from the last pose."""
        from drivers.gantry.canopen402_path import run_path
        from drivers.gantry.path import plan_path

        await self._ready()
        self._guard(stops, "path")
        plan = plan_path(self._pose(), waypoints, self.limits, speed)
        motion = Motion(tuple(w.pose for w in waypoints), plan.arrivals)
        return motion.start(run_path(self, list(waypoints), speed, timeout, motion, stops))

    async def _halt(self) -> None:
        """Halt (controlword bit 8) every axis in operation; an axis not enabled is
        left alone: a halt word with the low bits clear would be "disable voltage",
        and a z axis without a brake would drop."""
        if self.network is not None:
            for a in self.axes.values():
                if a.cw & cia402.ENABLE_OPERATION != cia402.ENABLE_OPERATION:
                    continue
                with contextlib.suppress(DeviceError):
                    self._send(a, (a.cw & ~cia402.CW_NEW_SET_POINT) | cia402.CW_HALT,
                               stale=False)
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
            if not self.latch.latched:     # a latched stop has halted them already
                await self._halt()
            net, self.network = self.network, None
            await asyncio.get_running_loop().run_in_executor(self._exec, net.disconnect)
        self._exec.shutdown(wait=False)
        self._state, self._detail = HealthState.OFFLINE, "closed"


CanopenGantry = Canopen402Gantry   # the name the daemon's wiring uses
