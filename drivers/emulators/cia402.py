"""CiA 402 servo drives on a python-can bus, moving a world's gantry.

Each axis is a ``canopen.LocalNode`` with the object dictionary of
``drivers/eds/cia402_axis.eds``. One tick thread (``tick`` s) runs all four
drives: it batches the set-points that arrived since the last tick into one
``GantryModel.command`` (so axes commanded together move together), updates
each drive's statusword and position, sends TPDO1 (event timer = tick) and
the heartbeat (0x1017 ms). Only in NMT OPERATIONAL are PDOs handled.

Device-side behaviour, as on real drives:

- the 402 state machine (``drivers.canopen.cia402.next_state``), fault
  reset on a rising controlword bit 7;
- profile position mode: a rising "new set-point" bit is acknowledged
  (statusword bit 12) and starts the move; "target reached" (bit 10) when
  the axis stands within the window; halt (controlword bit 8) stops it;
- homing mode: the axis runs to its home switch (``home_positions``), then
  "homing attained"; before homing the position counts from an arbitrary
  power-up offset (an incremental encoder);
- dead-man: once the host has been heard, if no RPDO, SYNC or host heartbeat
  arrives for the consumer time in 0x1016:1 (ms), the drive quick-stops,
  faults and sends EMCY 0x8130;
- faults for tests: ``inject_following_error``, ``silence`` (no heartbeat,
  no TPDO, nothing answered), ``abort_sdo`` (the next SDO accesses of an
  object are aborted), ``send_garbage`` (short and malformed frames).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import canopen
from canopen.sdo import SdoAbortedError

from drivers.canopen import AXIS_EDS, HEARTBEAT, RPDO1, SYNC, TPDO1, cia402
from drivers.canopen.cia402 import (
    CW_HALT,
    CW_NEW_SET_POINT,
    FAULT,
    OPERATION_ENABLED,
    PDO,
)
from drivers.emulators.backends import AxisBackend
from drivers.emulators.lifecycle import TickingEmulator

log = logging.getLogger("drivers.emulators.cia402")

DEFAULT_NODES = {"x": 1, "y": 2, "z": 3, "yaw": 4}
DEFAULT_SCALES = {"x": 1e-5, "y": 1e-5, "z": 1e-5, "yaw": 1e-4}


@dataclass
class _Drive:
    axis: str
    node: canopen.LocalNode
    scale: float
    home: float
    offset: int                       # encoder counts at power-up (unknown until homed)
    state: str = cia402.SWITCH_ON_DISABLED
    cw: int = 0
    mode: int = 0
    target: int = 0
    ack: bool = False
    reached: bool = True
    homing: bool = False
    homed: bool = False
    following_error: bool = False
    halted: bool = False
    pending_move: float | None = None
    pending_halt: bool = False
    pending_home: bool = False
    goal: float | None = None         # world target of the move in progress
    pos_inc: int = 0
    host_seen: float = 0.0
    silent: bool = False
    last_hb: float = 0.0
    sdo_aborts: dict[int, int] = field(default_factory=dict)
    inject_fe: bool = False

    @property
    def statusword(self) -> int:
        sw = cia402.STATUS_OF_STATE[self.state] | cia402.SW_REMOTE
        if self.state not in (cia402.QUICK_STOP_ACTIVE,):
            sw |= cia402.SW_QUICK_STOP if self.state != cia402.SWITCH_ON_DISABLED else 0
        if self.state in (cia402.READY_TO_SWITCH_ON, cia402.SWITCHED_ON, OPERATION_ENABLED,
                          cia402.QUICK_STOP_ACTIVE):
            sw |= cia402.SW_VOLTAGE_ENABLED
        if self.reached:
            sw |= cia402.SW_TARGET_REACHED
        if self.mode == cia402.MODE_HOMING:
            if self.homed and not self.homing:
                sw |= cia402.SW_HOMING_ATTAINED
        elif self.ack:
            sw |= cia402.SW_SET_POINT_ACK
        if self.following_error:
            sw |= cia402.SW_FOLLOWING_ERROR
        return sw

    def od_int(self, index: int, sub: int = 0) -> int:
        """A stored object value (as written by SDO, else the EDS default)."""
        obj = self.node.object_dictionary[index]
        if sub or not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        raw = self.node.data_store.get(index, {}).get(sub)
        return int(obj.decode_raw(raw) if raw is not None else obj.default)


class Cia402Gantry(TickingEmulator):
    """Four CiA 402 drives on ``interface``/``channel``, moving ``world.gantry``."""

    def __init__(self, world: AxisBackend, channel: str, interface: str = "virtual",
                 nodes: dict[str, int] | None = None, scales: dict[str, float] | None = None,
                 home_positions: dict[str, float] | None = None, host_node_id: int = 0x7F,
                 tick: float = 0.01, window: float = 2e-5, **bus_kwargs) -> None:
        self.world, self.channel, self.interface = world, channel, interface
        self.nodes = dict(nodes or DEFAULT_NODES)
        self.scales = {ax: (scales or DEFAULT_SCALES)[ax] for ax in self.nodes}
        self.home_positions = {ax: 0.0 for ax in self.nodes} | dict(home_positions or {})
        self.host_node_id, self.tick, self.window = host_node_id, tick, window
        self.bus_kwargs = bus_kwargs
        self.network: canopen.Network | None = None
        self.drives: dict[str, _Drive] = {}
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------
    def start(self) -> None:
        self.network = canopen.Network()
        self.network.connect(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        for k, (ax, nid) in enumerate(self.nodes.items()):
            node = canopen.LocalNode(nid, str(AXIS_EDS))
            self.network.add_node(node)
            node._write_callbacks.remove(node.nmt.on_write)   # heartbeat sent by the tick
            d = _Drive(ax, node, self.scales[ax], self.home_positions[ax],
                       offset=7919 * (k + 1))
            self.drives[ax] = d
            self.network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
            self.network.subscribe(node.sdo.rx_cobid, self._sdo_server(d))
            node.add_read_callback(self._reader(d))
            node.add_write_callback(self._writer(d))
            self.network.subscribe(RPDO1 + nid, self._rpdo(d))
            self.network.subscribe(SYNC, self._host_alive(d))
            self.network.subscribe(HEARTBEAT + self.host_node_id, self._host_alive(d))
            node.nmt.state = "PRE-OPERATIONAL"
            node.nmt.stop_heartbeat()          # the tick sends it (and can fall silent)
            self.network.send_message(HEARTBEAT + nid, bytes([0]))   # boot-up
        self._start_ticking("cia402-emulator")

    # -- faults ----------------------------------------------------------------
    def inject_following_error(self, axis: str) -> None:
        with self._mutex:
            self.drives[axis].inject_fe = True

    def silence(self, axis: str, silent: bool = True) -> None:
        with self._mutex:
            self.drives[axis].silent = silent

    def abort_sdo(self, axis: str, index: int, times: int = 1) -> None:
        with self._mutex:
            self.drives[axis].sdo_aborts[index] = times

    def send_garbage(self, axis: str) -> None:
        """A short TPDO, a short EMCY and a frame on an unused COB-ID."""
        nid = self.nodes[axis]
        assert self.network is not None
        self.network.send_message(TPDO1 + nid, b"\x27\x06\x01")
        self.network.send_message(0x080 + nid, b"\x11")
        self.network.send_message(0x6FF, b"\xde\xad\xbe\xef")

    # -- SDO and PDO callbacks (notifier thread) -------------------------------
    def _sdo_server(self, d: _Drive):
        def on_request(can_id: int, data: bytes, timestamp: float) -> None:
            if not d.silent:            # a silent node answers nothing
                d.node.sdo.on_request(can_id, data, timestamp)
        return on_request

    def _maybe_abort(self, d: _Drive, index: int) -> None:
        n = d.sdo_aborts.get(index, 0)
        if n > 0:
            d.sdo_aborts[index] = n - 1
            raise SdoAbortedError(0x08000020)

    def _reader(self, d: _Drive):
        def read(index: int, subindex: int, od, **_):
            with self._mutex:
                self._maybe_abort(d, index)
                if index == 0x6041:
                    return d.statusword
                if index == 0x6064:
                    return d.pos_inc
                if index == 0x6061:
                    return d.mode
            return None
        return read

    def _writer(self, d: _Drive):
        def write(index: int, subindex: int, od, data: bytes, **_):
            with self._mutex:
                self._maybe_abort(d, index)
                value = od.decode_raw(data)
                if index == 0x6060:
                    d.mode = int(value)
                elif index == 0x607A:
                    d.target = int(value)
                elif index == 0x6040:
                    self._controlword(d, int(value))
        return write

    def _rpdo(self, d: _Drive):
        def on_rpdo(can_id: int, data: bytes, timestamp: float) -> None:
            if len(data) != PDO.size:
                log.warning("%s: RPDO of %d bytes ignored", d.axis, len(data))
                return
            with self._mutex:
                d.host_seen = time.monotonic()
                if d.node.nmt.state != "OPERATIONAL" or d.silent:
                    return
                cw, d.target = PDO.unpack(bytes(data))
                self._controlword(d, cw)
        return on_rpdo

    def _host_alive(self, d: _Drive):
        def alive(can_id: int, data: bytes, timestamp: float) -> None:
            d.host_seen = time.monotonic()
        return alive

    def _controlword(self, d: _Drive, cw: int) -> None:
        prev, d.cw = d.cw, cw
        new = cia402.next_state(d.state, cw, prev)
        if new != d.state:
            if d.state == FAULT:
                d.following_error = False
                d.node.emcy.reset()
            if d.state == OPERATION_ENABLED:
                d.pending_halt = True           # leaving operation: stop the axis
            d.state = new
        if d.state != OPERATION_ENABLED:
            return
        rising = cw & CW_NEW_SET_POINT and not prev & CW_NEW_SET_POINT
        if cw & CW_HALT and not prev & CW_HALT:
            d.pending_halt, d.pending_move, d.halted = True, None, True
        if d.mode == cia402.MODE_PROFILE_POSITION:
            if rising and not cw & CW_HALT:
                d.ack, d.reached, d.halted = True, False, False
                d.pending_move = (d.target - (0 if d.homed else d.offset)) * d.scale
            elif not cw & CW_NEW_SET_POINT:
                d.ack = False
        elif d.mode == cia402.MODE_HOMING and rising:
            d.pending_home, d.homing, d.homed, d.reached = True, True, False, False

    # -- the tick ----------------------------------------------------------------
    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += self.tick
            try:
                self._step()
            except Exception:   # an emulator keeps running, as a drive would
                log.exception("cia402 emulator tick failed")
            time.sleep(max(0.0, nxt - time.monotonic()))

    def _step(self) -> None:
        now = time.monotonic()
        with self._mutex, self.world.lock:
            g = self.world.gantry
            moves: dict[str, float] = {}
            halts = False
            speed = 1e-9
            for d in self.drives.values():
                self._deadman(d, now)
                if d.inject_fe and d.state == OPERATION_ENABLED:
                    d.inject_fe, d.following_error = False, True
                    self._fault(d, 0x8611)
                if d.pending_halt:
                    d.pending_halt, d.goal, halts = False, None, True
                    d.homing = False if not d.homed else d.homing
                if d.pending_home:
                    d.pending_home = False
                    d.pending_move = d.home
                if d.pending_move is not None:
                    moves[d.axis] = d.pending_move
                    d.goal, d.pending_move = moves[d.axis], None
                    vmax = g.limits[d.axis][0]
                    speed = max(speed, d.od_int(0x6081) * d.scale / vmax)
            if halts or moves:
                active = {d.axis: d.goal for d in self.drives.values()
                          if d.goal is not None and d.axis not in moves and g.moving}
                g.halt()
                targets = active | moves
                if targets:
                    g.command(targets, min(1.0, max(speed, 0.01)) if moves else 1.0)
            for d in self.drives.values():
                pos = g.position[d.axis]
                at_goal = d.goal is None or abs(pos - d.goal) <= self.window
                idle = not g.moving
                if d.goal is not None and idle and at_goal:
                    d.goal = None
                    if d.homing:
                        d.homing, d.homed = False, True
                if d.goal is None and not d.reached and (idle or d.halted):
                    d.reached = True
                d.pos_inc = round(pos / d.scale) + (0 if d.homed else d.offset)
        self._transmit(now)

    def _deadman(self, d: _Drive, now: float) -> None:
        ms = d.od_int(0x1016, 1) & 0xFFFF
        if ms and d.host_seen and d.state == OPERATION_ENABLED and now - d.host_seen > ms / 1e3:
            log.warning("%s: host silent for %.0f ms: quick stop", d.axis,
                        (now - d.host_seen) * 1e3)
            self._fault(d, 0x8130)

    def _fault(self, d: _Drive, code: int) -> None:
        d.state, d.pending_halt, d.ack = FAULT, True, False
        d.node.data_store.setdefault(0x603F, {})[0] = code.to_bytes(2, "little")
        d.node.emcy.send(code, register=0x01)

    def _transmit(self, now: float) -> None:
        net = self.network
        if net is None:
            return
        for d in self.drives.values():
            if d.silent:
                continue
            nid = self.nodes[d.axis]
            if d.node.nmt.state == "OPERATIONAL":
                net.send_message(TPDO1 + nid, PDO.pack(d.statusword, d.pos_inc))
            period = d.od_int(0x1017) / 1e3
            if period and now - d.last_hb >= period:
                d.last_hb = now
                code = {"OPERATIONAL": 5, "PRE-OPERATIONAL": 127, "STOPPED": 4}.get(
                    d.node.nmt.state, 127)
                net.send_message(HEARTBEAT + nid, bytes([code]))
