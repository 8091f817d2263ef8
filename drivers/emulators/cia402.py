"""CiA 402 servo drives on a python-can bus, each moving one axis of a world's gantry.

Written from the specifications, not from our driver:

- CiA 301 v4.2.0 for the communication (NMT, SDO, PDO communication and
  mapping parameters, SYNC, heartbeat, EMCY, boot-up): ``drivers.canopen.
  device.Node301``, whose docstring names the sections.
- CiA 402-2 / IEC 61800-7-201 for the drive:
  * "Device control": the state machine (``drivers.canopen.cia402.
    next_state``) driven by the controlword 0x6040, shown in the
    statusword 0x6041; fault reset on a rising bit 7; transition 16 (quick
    stop active -> operation enabled) only for quick-stop option codes 5..8.
  * "Quick stop option code" 0x605A: 1 = slow down on the slow-down ramp
    (0x6084) then switch on disabled, 2 = on the quick-stop ramp (0x6085)
    then switch on disabled, 5 / 6 = the same ramps, staying in quick stop
    active. Other codes are refused (SDO abort 0x06090030).
  * "Halt option code" 0x605D: 1 = slow-down ramp, 2 = quick-stop ramp
    (controlword bit 8); others refused. Clearing halt resumes the
    interrupted positioning. Target reached (bit 10) = standing still
    while halted.
  * "Modes of operation" 0x6060 / display 0x6061 and "supported drive
    modes" 0x6502 (bit 0 profile position, bit 5 homing): a mode the drive
    does not support is refused with SDO abort 0x06090030.
  * "Profile position mode": a rising "new set-point" (bit 4) takes the
    target 0x607A with the profile velocity 0x6081, acceleration 0x6083,
    deceleration 0x6084 and end velocity 0x6082 as they are then (a
    set-point is its target and its profile: objects written later change
    the next set-point, not this one); bit 6 = relative (to the last
    target, the positioning option default); bit 5 = change set
    immediately (the new target replaces the move in progress, and the
    buffered one, from the current position and velocity) or, bit 5 = 0,
    buffered ("set of set-points": one set-point is buffered behind the
    move in progress and "set-point acknowledge", bit 12, stays 1 while
    the buffer is full: 0 = "previous set-point already processed, waiting
    for new set-point", 1 = "previous set-point still in process"). Bit 9
    "change on set-point", taken with a buffered set-point (only with bit
    5 = 0): 0 = the move in progress ends at rest in the position window
    0x6067 before the buffered one starts; 1 = the axis does not stop at
    the first target: it goes on at the first set-point's profile velocity
    until it has reached that target, then changes over to the new set-
    point's profile (as the standard's bit table and drive manuals state
    it, e.g. Applied Motion's CANopen manual, appendix K, and Bonfiglioli
    Active Cube CM-PROFINET, profile position bits). Drive-configurable
    (``DriveSettings``): ``change_on_set_point`` (False: a drive that
    ignores bit 9, as drives that offer only single set-points or finish
    each positioning at rest) and ``end_velocity`` (True: the target is
    passed at the end velocity 0x6082 of its set-point, at most its
    profile velocity, as drives that use the end velocity object for
    this; 0x6082 = 0 is then a stop). Halt (bit 8) keeps both set-points:
    "0 = positioning shall be executed or continued"; a new set-point with
    bit 5 = 1 replaces them. Each axis moves on its own trapezoid
    (``GantryModel.command_axis_legs``). Target reached (bit 10) =
    standing within the position window 0x6067 of the target with no
    set-point buffered.
  * "Homing mode": method 0x6098 started by a rising bit 4; 35 (the old
    number) and 37 "homing on the current position": no motion, position
    actual 0x6064 := home offset 0x607C. Methods 19 and 20 (home switch on
    the positive side, without index pulse): the switch is active for
    positions >= the switch position (``home_switches``, world metres);
    19: from an inactive switch search positive at 0x6099:1 "speed during
    search for switch" until it is active, then negative at 0x6099:2
    "speed during search for zero" until it falls (from an active switch:
    only the second leg); 20: from an active switch search negative at
    0x6099:1 until it falls, then positive at 0x6099:2 until it rises
    (from an inactive switch: only the second leg); homing acceleration
    0x609A. The edge's position becomes 0x607C (latched exactly, as a
    drive's capture input does; the axis stops past it); no edge within
    ``home_search`` m is a homing error (bit 13). Bits 10/12 as in the
    standard's table (attained + target reached = done). Before homing the
    position counts from an arbitrary power-up offset (an incremental
    encoder).
  * Fault reaction: decelerate on the quick-stop ramp, then fault.
- Dead-man: the consumer heartbeat 0x1016:1 (CiA 301) watches the host;
  a missed heartbeat in operation is EMCY 0x8130 and a fault.

Each drive is its own ``Node301`` with ``drivers/eds/cia402_axis.eds``;
the drives of one ``Cia402Gantry`` share a tick thread (``tick`` s). The
drive settings an integrator could change on a real drive are the
emulator's ``settings`` (``DriveSettings``: factory values of its
objects, the home switch). Every RPDO and every SDO write to 0x6040 /
0x607A a drive receives is in ``drive.received`` (``Received`` records
with monotonic times; ``motion_commands(axis)``).

Faults for tests: ``inject_following_error``, ``silence`` (no frame out,
nothing answered), ``abort_sdo``, ``send_garbage``, ``reboot`` (a power
cycle: boot-up, defaults, homing lost).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass

import canopen
from canopen.sdo import SdoAbortedError

from drivers.canopen import AXIS_EDS, TPDO1, cia402, connect_network
from drivers.canopen.cia402 import (
    CW_CHANGE_IMMEDIATELY,
    CW_CHANGE_ON_SET_POINT,
    CW_HALT,
    CW_NEW_SET_POINT,
    CW_RELATIVE,
    FAULT,
    FAULT_REACTION_ACTIVE,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    SWITCH_ON_DISABLED,
)
from drivers.canopen.device import ABORT_RANGE, Node301, Received
from drivers.emulators.backends import AxisBackend
from drivers.emulators.lifecycle import TickingEmulator

log = logging.getLogger("drivers.emulators.cia402")

DEFAULT_NODES = {"x": 1, "y": 2, "z": 3, "yaw": 4}
DEFAULT_SCALES = {"x": 1e-5, "y": 1e-5, "z": 1e-5, "yaw": 1e-4}
SUPPORTED_HOMING = (19, 20, 35, 37)
MOTION_OBJECTS = frozenset({(0x6040, 0), (0x607A, 0)})
_ALLOWED = {0x605A: (1, 2, 5, 6), 0x605D: (1, 2), 0x6098: SUPPORTED_HOMING}


@dataclass(frozen=True)
class DriveSettings:
    """What a drive's commissioning leaves in it (the objects' factory values).

    ``event_timer`` ms (0x1800:5), ``inhibit`` 100 µs (0x1800:3),
    ``transmission`` (0x1800:2), ``heartbeat`` ms (0x1017), ``homing_method``
    (0x6098), ``home_offset`` increments (0x607C), ``quick_stop_option``
    (0x605A), ``halt_option`` (0x605D); ``home_switch`` world m of the home
    switch edge (methods 19/20), ``home_search`` m searched before a homing
    error; ``serial`` (0x1018:4); ``supported_modes`` (0x6502 bits);
    ``change_on_set_point``: controlword bit 9 honoured (False: ignored, every
    buffered set-point starts from rest); ``end_velocity``: a target passed
    with bit 9 is passed at its set-point's 0x6082 (True) or its profile
    velocity 0x6081 (False).
    """

    event_timer: int = 10
    inhibit: int = 0
    transmission: int = 255
    heartbeat: int = 50
    homing_method: int = 35
    home_offset: int = 0
    quick_stop_option: int = 2
    halt_option: int = 1
    home_switch: float = 0.0
    home_search: float = 3.0
    serial: int = 1
    supported_modes: int = 0x21
    change_on_set_point: bool = True
    end_velocity: bool = False

    def with_(self, **kw) -> DriveSettings:
        return dataclasses.replace(self, **kw)


def settings_for(nodes: dict[str, int], scales: dict[str, float],
                 settings: DriveSettings | dict[str, DriveSettings] | None,
                 home_positions: dict[str, float] | None) -> dict[str, DriveSettings]:
    """Per-axis settings: ``settings`` (one for all, or per axis); an axis in
    ``home_positions`` (world m) without its own settings is commissioned to
    home there: a home switch at that position, method 19, and the home
    offset that makes the drive count world coordinates."""
    base = settings if isinstance(settings, DriveSettings) else DriveSettings()
    per = settings if isinstance(settings, dict) else {}
    out = {}
    for ax in nodes:
        s = per.get(ax, base)
        if home_positions and ax in home_positions and ax not in per:
            pos = home_positions[ax]
            s = s.with_(home_switch=pos, homing_method=19,
                        home_offset=round(pos / scales[ax]))
        out[ax] = s
    return out


@dataclass(frozen=True)
class SetPoint:
    """A set-point as the drive took it: target (increments) and its profile
    (velocity, acceleration, deceleration, end velocity in world units per s,
    s^2); ``through``: bit 9 was 1 when it was buffered (pass the one before)."""

    target: int
    v: float
    a: float
    d: float
    ve: float
    through: bool = False


class Cia402Drive(Node301):
    """One drive: CiA 301 node + the CiA 402 application on ``world.gantry[axis]``."""

    def __init__(self, axis: str, node_id: int, scale: float, world: AxisBackend,
                 settings: DriveSettings, lock: threading.RLock, power_up_offset: int) -> None:
        super().__init__(node_id, str(AXIS_EDS), f"drive.{axis}", lock=lock,
                         logged=MOTION_OBJECTS)
        self.axis, self.scale, self.world, self.settings = axis, scale, world, settings
        s = settings
        for (index, sub), value in {(0x1800, 5): s.event_timer, (0x1800, 3): s.inhibit,
                                    (0x1800, 2): s.transmission, (0x1017, 0): s.heartbeat,
                                    (0x6098, 0): s.homing_method, (0x607C, 0): s.home_offset,
                                    (0x605A, 0): s.quick_stop_option,
                                    (0x605D, 0): s.halt_option, (0x1018, 4): s.serial,
                                    (0x6502, 0): s.supported_modes}.items():
            self.set_default(index, sub, value)
        self._power_up_offset = power_up_offset
        self.inject_fe = False
        self._reset_app()

    # -- application state ----------------------------------------------------------
    def _reset_app(self) -> None:
        self.state = SWITCH_ON_DISABLED
        self.cw = 0
        self.mode = 0
        self.zero = self._power_up_offset      # position actual = world / scale + zero
        self.homed = False
        self.attained = False
        self.homing_error = False
        self.homing: list[tuple[int, int, bool]] | None = None   # legs (dir, speed, until)
        self.target: int | None = None
        self.sp: SetPoint | None = None          # the set-point in progress
        self.pending: SetPoint | None = None     # the buffered one
        self.leg_end: float | None = None        # when the axis passes self.target
        self.in_move = False
        self.ack = False
        self.halted = False
        self.qs_option = 0
        self.following_error = False

    def app_reset(self) -> None:
        with self.world.lock:
            self.world.gantry.stop_axis(self.axis, self._dec(0x6085))
        self._power_up_offset += 104729       # the encoder counts from wherever it is
        self._reset_app()

    # -- units ------------------------------------------------------------------------
    def _pos_world(self) -> float:
        return self.world.gantry.position[self.axis]

    def pos_inc(self) -> int:
        with self.world.lock:
            return round(self._pos_world() / self.scale) + self.zero

    def _dec(self, index: int) -> float:
        return max(1, self.value(index)) * self.scale

    def _standstill(self) -> bool:
        return not self.world.gantry.axis_moving(self.axis)

    def _take(self, target: int, through: bool) -> SetPoint:
        """Latch the profile objects with a set-point (rising bit 4)."""
        return SetPoint(target, max(1, self.value(0x6081)) * self.scale,
                        max(1, self.value(0x6083)) * self.scale, self._dec(0x6084),
                        self.value(0x6082) * self.scale, through)

    def _passing_speed(self, sp: SetPoint) -> float:
        return min(sp.v, sp.ve) if self.settings.end_velocity else sp.v

    def _go(self) -> None:
        """Move to the set-point in progress from the axis's present motion; with
        a buffered set-point taken with bit 9 = 1, through its target into it."""
        assert self.sp is not None
        sp, nxt = self.sp, self.pending
        world = (sp.target - self.zero) * self.scale
        legs = [(world, sp.v, sp.a, sp.d, 0.0)]
        if nxt is not None and nxt.through and self._passing_speed(sp) > 0.0:
            legs = [(world, sp.v, sp.a, sp.d, self._passing_speed(sp)),
                    ((nxt.target - self.zero) * self.scale, nxt.v, nxt.a, nxt.d, 0.0)]
        ends = self.world.gantry.command_axis_legs(self.axis, legs)
        self.leg_end = ends[0] if len(ends) > 1 else None
        self.in_move = True

    def _stop(self, index: int) -> None:
        self.world.gantry.stop_axis(self.axis, self._dec(index))

    # -- statusword -------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        st = self.state
        sw = cia402.STATUS_OF_STATE[st] | cia402.SW_REMOTE
        if st not in (QUICK_STOP_ACTIVE, SWITCH_ON_DISABLED, FAULT, FAULT_REACTION_ACTIVE):
            sw |= cia402.SW_QUICK_STOP
        if st in (cia402.READY_TO_SWITCH_ON, cia402.SWITCHED_ON, OPERATION_ENABLED,
                  QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            sw |= cia402.SW_VOLTAGE_ENABLED
        with self.world.lock:
            still = self._standstill()
        if self.mode == cia402.MODE_HOMING:
            if self.homing is None and still:
                sw |= cia402.SW_TARGET_REACHED
            if self.attained:
                sw |= cia402.SW_HOMING_ATTAINED
            if self.homing_error:
                sw |= cia402.SW_HOMING_ERROR
        else:
            if (self.halted and still) or (not self.in_move and self.pending is None):
                sw |= cia402.SW_TARGET_REACHED
            if self.ack:
                sw |= cia402.SW_SET_POINT_ACK
            if self.following_error:
                sw |= cia402.SW_FOLLOWING_ERROR
        return sw

    # -- object access ------------------------------------------------------------------
    def app_read(self, index: int, sub: int) -> int | None:
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.pos_inc()
        if index == 0x6061:
            return self.mode
        return None

    def app_write(self, index: int, sub: int, value: int) -> None:
        if index == 0x6060:
            if value <= 0 or not (self.value(0x6502) >> cia402.MODE_BITS.get(value, 31)) & 1:
                raise SdoAbortedError(ABORT_RANGE)
            with self.world.lock:
                if self.mode != value:
                    self.homing = None
                    self.mode = value
        elif value not in _ALLOWED.get(index, (value,)):
            raise SdoAbortedError(ABORT_RANGE)
        elif index == 0x6040:
            with self.world.lock:
                self._controlword(value)

    # -- device control ------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        prev, self.cw = self.cw, cw
        old = self.state
        new = cia402.next_state(old, cw, prev)
        if (old == QUICK_STOP_ACTIVE and new == QUICK_STOP_ACTIVE and cw & 0x0F == 0x0F
                and cw & cia402.CW_QUICK_STOP and self.qs_option in (5, 6)
                and self._standstill()):
            new = OPERATION_ENABLED                                    # transition 16
        if new != old:
            if old == FAULT:
                self.following_error = False
                self.store(0x603F, 0, 0)
                self.emcy(0x0000, 0x00)
            if old == OPERATION_ENABLED and new == QUICK_STOP_ACTIVE:
                self.qs_option = self.value(0x605A)
                self._stop(0x6084 if self.qs_option in (1, 5) else 0x6085)
                self._abort_motion()
            elif old in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
                self._stop(0x6084)                       # disable operation: slow down
                self._abort_motion()
            self.state = new
        if self.state != OPERATION_ENABLED:
            self.halted = bool(cw & CW_HALT)
            return
        rising = cw & CW_NEW_SET_POINT and not prev & CW_NEW_SET_POINT
        if cw & CW_HALT and not prev & CW_HALT:
            self.halted = True
            self._stop(0x6084 if self.value(0x605D) == 1 else 0x6085)
            if self.homing is not None:
                self.homing = None                       # homing interrupted
        elif prev & CW_HALT and not cw & CW_HALT:
            self.halted = False
            if self.mode == cia402.MODE_PROFILE_POSITION and self.in_move:
                self._go()                               # continue the positioning
        if self.mode == cia402.MODE_PROFILE_POSITION:
            if rising:
                self._set_point(cw)
            elif not cw & CW_NEW_SET_POINT and self.pending is None:
                self.ack = False
        elif self.mode == cia402.MODE_HOMING and rising and not cw & CW_HALT:
            self._start_homing()

    def _abort_motion(self) -> None:
        self.in_move, self.pending, self.homing, self.ack = False, None, None, False
        self.leg_end = None

    def _set_point(self, cw: int) -> None:
        t = self.value(0x607A)
        if cw & CW_RELATIVE:
            t += self.target if self.target is not None else self.pos_inc()
        through = bool(cw & CW_CHANGE_ON_SET_POINT) and self.settings.change_on_set_point
        if cw & CW_CHANGE_IMMEDIATELY or not self.in_move:
            self.sp, self.pending, self.ack = self._take(t, False), None, True
            self.target = t
            if self.halted:
                self.in_move = True                      # starts when halt is released
            else:
                self._go()
        elif self.pending is None:
            self.pending, self.ack = self._take(t, through), True   # buffered
            if through and not self.halted:
                self._go()                               # pass the target in progress
        # else: the buffer is full; the set-point is not taken (ack stays 1)

    def _next(self) -> None:
        """The buffered set-point becomes the one in progress."""
        self.sp, self.pending, self.leg_end = self.pending, None, None
        assert self.sp is not None
        self.target = self.sp.target
        self.ack = bool(self.cw & CW_NEW_SET_POINT)

    def _start_homing(self) -> None:
        self.attained = self.homing_error = False
        self.homed = False
        method = self.value(0x6098)
        if method in cia402.HOMING_CURRENT_POSITION:
            self.zero = self.value(0x607C) - round(self._pos_world() / self.scale)
            self._homed()
            return
        fast, slow = self.value(0x6099, 1), self.value(0x6099, 2)
        active = self._pos_world() >= self.settings.home_switch
        if method == 19:
            legs = [(-1, slow, False)] if active else [(+1, fast, True), (-1, slow, False)]
        else:
            legs = [(-1, fast, False), (+1, slow, True)] if active else [(+1, slow, True)]
        self.homing = legs
        self._leg()

    def _leg(self) -> None:
        assert self.homing
        direction, speed, _ = self.homing[0]
        acc = max(1, self.value(0x609A)) * self.scale
        self.world.gantry.command_axis(self.axis, self._pos_world() + direction *
                                       self.settings.home_search,
                                       max(1, speed) * self.scale, acc, acc)

    def _homed(self) -> None:
        self.homing, self.homed, self.attained = None, True, True
        self.target, self.in_move, self.pending = None, False, None
        self.sp, self.leg_end = None, None

    def _homing_step(self) -> None:
        assert self.homing is not None
        _, _, until_active = self.homing[0]
        pos = self._pos_world()
        if (pos >= self.settings.home_switch) == until_active:
            self.homing.pop(0)
            if self.homing:
                self._leg()
            else:                 # the edge, latched by the drive's capture input
                edge = self.settings.home_switch
                self.zero = self.value(0x607C) - round(edge / self.scale)
                acc = max(1, self.value(0x609A)) * self.scale
                self.world.gantry.stop_axis(self.axis, acc)
                self._homed()
        elif self._standstill():
            log.warning("%s: homing found no switch edge within %.2f m", self.name,
                        self.settings.home_search)
            self.homing, self.homing_error = None, True

    def fault(self, code: int) -> None:
        """The fault reaction: quick-stop ramp, EMCY ``code``, then fault."""
        with self.world.lock:
            if self.state in (FAULT, FAULT_REACTION_ACTIVE):
                return
            self.state = FAULT_REACTION_ACTIVE
            self._stop(0x6085)
            self._abort_motion()
        self.store(0x603F, 0, code)
        self.emcy(code)

    def on_heartbeat_lost(self, node_id: int, silent: float) -> None:
        if self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
            log.warning("%s: host 0x%02X silent for %.0f ms: fault", self.name, node_id,
                        silent * 1e3)
            self.fault(0x8130)

    def app_tick(self, now: float) -> None:
        if self.inject_fe and self.state == OPERATION_ENABLED:
            self.inject_fe, self.following_error = False, True
            self.fault(0x8611)
        with self.world.lock:
            still = self._standstill()
            if self.state == FAULT_REACTION_ACTIVE and still:
                self.state = FAULT
            if self.state == QUICK_STOP_ACTIVE and still and self.qs_option in (1, 2):
                self.state = SWITCH_ON_DISABLED                          # transition 12
            if self.state != OPERATION_ENABLED:
                return
            if self.homing is not None:
                self._homing_step()
            elif self.in_move and not self.halted and self.leg_end is not None:
                elapsed = self.world.gantry.axis_elapsed(self.axis)
                if elapsed is None or elapsed >= self.leg_end:
                    self._next()                   # target passed: the axis goes on
            elif self.in_move and still and not self.halted:
                window = self.value(0x6067)
                if self.target is not None and abs(self.pos_inc() - self.target) <= window:
                    self.in_move = False
                    if self.pending is not None:
                        self._next()
                        self._go()
                else:
                    self.in_move = False


class Cia402Gantry(TickingEmulator):
    """CiA 402 drives on ``interface``/``channel`` (one per axis in ``nodes``),
    moving ``world.gantry``; ``settings``: one DriveSettings for all or per
    axis; ``home_positions``: see ``settings_for``."""

    def __init__(self, world: AxisBackend, channel: str, interface: str = "virtual",
                 nodes: dict[str, int] | None = None, scales: dict[str, float] | None = None,
                 home_positions: dict[str, float] | None = None,
                 settings: DriveSettings | dict[str, DriveSettings] | None = None,
                 tick: float = 0.005, on_tick=None, **bus_kwargs) -> None:
        self.world, self.channel, self.interface = world, channel, interface
        self.nodes = dict(nodes or DEFAULT_NODES)
        self.scales = {ax: (scales or DEFAULT_SCALES)[ax] for ax in self.nodes}
        self.settings = settings_for(self.nodes, self.scales, settings, home_positions)
        self.tick, self.on_tick, self.bus_kwargs = tick, on_tick, bus_kwargs
        self.network: canopen.Network | None = None
        self.drives: dict[str, Cia402Drive] = {}
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.network = connect_network(interface=self.interface, channel=self.channel,
                                       **self.bus_kwargs)
        for k, (ax, nid) in enumerate(self.nodes.items()):
            d = Cia402Drive(ax, nid, self.scales[ax], self.world, self.settings[ax],
                            self._mutex, power_up_offset=7919 * (k + 1))
            d.attach(self.network)
            self.drives[ax] = d
        for d in self.drives.values():
            d.boot()
        self._start_ticking("cia402-emulator")

    # -- for tests --------------------------------------------------------------------
    def motion_commands(self, axis: str) -> list[Received]:
        """Every RPDO object and SDO write to 0x6040/0x607A the drive received."""
        with self._mutex:
            return [r for r in self.drives[axis].received if (r.index, r.sub) in
                    MOTION_OBJECTS]

    def inject_following_error(self, axis: str) -> None:
        with self._mutex:
            self.drives[axis].inject_fe = True

    def silence(self, axis: str, silent: bool = True) -> None:
        with self._mutex:
            self.drives[axis].silent = silent

    def abort_sdo(self, axis: str, index: int, times: int = 1) -> None:
        with self._mutex:
            self.drives[axis].sdo_aborts[index] = times

    def reboot(self, axis: str) -> None:
        """A power cycle of one drive: boot-up, every object at its default."""
        self.drives[axis].reset_node()

    def send_garbage(self, axis: str) -> None:
        """A short TPDO, a short EMCY and a frame on an unused COB-ID."""
        nid = self.nodes[axis]
        assert self.network is not None
        self.network.send_message(TPDO1 + nid, b"\x27\x06\x01")
        self.network.send_message(0x080 + nid, b"\x11")
        self.network.send_message(0x6FF, b"\xde\xad\xbe\xef")

    # -- the tick -------------------------------------------------------------------------
    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += self.tick
            now = time.monotonic()
            for d in self.drives.values():
                try:
                    d.tick(now)
                except Exception:   # a drive keeps running
                    log.exception("%s: tick failed", d.name)
            if self.on_tick is not None:
                self.on_tick()
            time.sleep(max(0.0, nxt - time.monotonic()))
            if nxt < time.monotonic() - 10 * self.tick:
                nxt = time.monotonic()
