"""A GRBL 1.1h controller (or a grblHAL-class 4-axis one) on a pty pair, moving a world's gantry.

Written from gnea/grbl v1.1h: ``doc/markdown/interface.md`` (IM), ``commands.md``
(CM), ``settings.md`` (SM) and, where they leave details open, the sources
``grbl/serial.c``, ``protocol.c``, ``system.c``, ``limits.c``,
``motion_control.c``, ``main.c``, ``report.c``; and grblHAL core (``report.c``,
``machine_limits.c``, ``settings.h``) for the 4-axis mode. Firmware specifics
and settings: ``drivers/emulators/grbl_firmware.py``; the G-code subset:
``drivers/emulators/grbl_gcode.py``. Read, never copied.

``GrblEmulator(world, firmware="grbl"|"grblhal", settings={...}, switches={...})``;
``start()`` returns the pty path the driver opens. Modelled:

- **Serial** (serial.c ``ISR(SERIAL_RX)``): real-time bytes ``?`` ``!`` ``~``
  0x18 and every byte >= 0x80 are picked off the stream wherever they appear
  and never buffered (0x85 jog cancel acts; 0x84 door and the overrides
  0x90-0xA1 are taken and ignored: not modelled); other bytes enter an RX ring
  of ``Firmware.rx_buffer`` bytes (128 on 1.1h: ``RX_BUFFER_SIZE``, a ring of
  129 slots holding 128) that the main loop empties only while it is not busy
  (homing, a full planner, a dwell, a critical alarm); a byte arriving at a
  full ring is lost (``rx_dropped``).
- **Boot** (an Arduino reset by DTR): opening the port (the pty slave; seen as
  the master's POLLHUP clearing) resets the board when ``dtr_reset``: the
  position is zeroed where the axes stand, for ``boot_delay`` s the bootloader
  drops every byte, then the banner (IM "Welcome Message").
- **Lines** (protocol.c): comments, spaces dropped, upper case; more than 79
  characters error:11; ``ok``/``error:N`` per line (IM "Simple Send-Response").
  G-code is error:9 in Alarm and Jog (IM error table).
- **Machine space** (limits.c ``limits_go_home``): the power-up position is
  machine zero; ``$H`` runs the homing cycles (1.1h: Z, then X and Y; grblHAL:
  ``$44``-``$47``), each axis seeking its switch (``switches``, world frame) at
  ``$25`` in the direction ``$23`` gives (bit clear: machine +), pulling off
  ``$27``, locating at ``$24``, pulling off again, ``$26`` ms between phases;
  then machine zero is at the switch (bit clear) or ``-$13x`` there (bit set):
  machine space is [-max travel, 0]. No switch within 1.5 x max travel:
  ALARM:9. ``$3`` bit set = the axis' machine + runs toward world -.
- **Homing reports**: none while homing (IM "Real-time Status Reports": not
  answered "during a homing cycle"; grblHAL: unless ``$10`` bit 12); a ``?``
  received meanwhile is answered when the cycle ends, then ``ok``.
- **Soft limits** (``$20``; system.c ``system_check_travel_limits``, limits.c
  ``limits_soft_check``): a target outside machine space holds a running
  cycle, then ALARM:2 (grblHAL: homed axes only). Jogs outside are error:15.
- **Critical alarms** ALARM:1 (``alarm(1)``: a hard limit) and ALARM:2
  (protocol.c ``protocol_exec_rt_system``): ``[MSG:Reset to continue]``, then
  nothing is processed and no ``?`` answered until a soft reset.
- **Alarm lock** (IM "[MSG:'$H'|'$X' to unlock]"): at power-up with homing on
  (1.1h ``HOMING_INIT_LOCK``; grblHAL ``$22`` bit 2) and after any alarm; only
  ``$H`` or ``$X`` leave it.
- **Motion** (planner.c, stepper.c; ``drivers/emulators/grbl_planner.py``):
  G0/G1 and jog blocks run as straight lines at the programmed feed (G0: the
  rapid rate) limited per axis by ``$11x`` and ``$12x`` (planner.c
  ``limit_value_by_axis_maximum``), with GRBL's look-ahead: consecutive blocks
  pass their junctions at the speed the junction deviation ``$11`` allows
  (``plan_buffer_line``), planned backward to rest at the newest block and
  forward from the running one (``planner_recalculate``); a block that reaches
  an empty planner starts from rest; ``$11`` = 0 stops at every corner (exact
  stop), a straight continuation never. 15 usable planner blocks on 1.1h, a
  full planner delays the ``ok`` (and stops the RX ring draining). Targets are
  rounded to whole steps (``$10x``).
- **Feed hold** (protocol.c, stepper.c): ``!`` in Run decelerates along the
  path at the blocks' acceleration (``Hold:1``), then ``Hold:0``; ``~`` resumes
  from rest. In Idle ``Hold:0`` at once; in Jog it cancels the jog.
- **Soft reset** 0x18 (motion_control.c ``mc_reset``, main.c): in Run, Jog or
  ``Hold:1`` ALARM:3, during homing ALARM:6 (the axes stop at once, homing is
  lost); otherwise the position is kept. The planner, RX ring and parser are
  reset, the banner printed; a state Alarm survives the reset.
- **Status report** (report.c ``report_realtime_status``): state, ``MPos``
  (``$10`` bit 0) or ``WPos`` (= MPos - WCO; the G54 offset ``work_offset``),
  ``Bf`` (``$10`` bit 1), ``FS``, ``WCO`` in the first report after a reset
  and every 10 (idle) / 30 (busy) reports, ``Ov`` likewise (10 / 20).

Not modelled: arcs, probing, coordinate-system commands,
M codes, overrides, safety door, check mode ``$C``, sleep, startup lines.
``watchdog`` (s, 0 = off) is **not** GRBL: a host-silence feed hold some
cells add outside the controller (docs/protocols/serial-gantry.md).

For the stop-contract tests every received line is kept in ``received``
(``Received``: monotonic time its end arrived, text, whether it is motion:
G0/G1/G2/G3, ``$H``, ``$J=``) and every real-time byte in ``realtime``
(time, byte); ``rx_high`` is the RX ring's high-water mark (bytes) and
``planner.junctions`` the path speed at every block end run. Faults for
tests: ``silent``, ``garbage()``, ``truncate_next_status``, ``alarm(code)``,
``corrupt_line`` (line noise: the first byte of that line arrives as ``#``).
"""

from __future__ import annotations

import logging
import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from drivers.emulators.backends import AxisBackend
from drivers.emulators.grbl_firmware import (
    DEG,
    FIRMWARES,
    HOMING_ENABLE,
    HOMING_INIT_LOCK,
    REPORT_BUFFER,
    REPORT_MPOS,
    REPORT_WHEN_HOMING,
    Firmware,
    cell_settings,
    format_value,
)
from drivers.emulators.grbl_gcode import Block, Modal, parse
from drivers.emulators.grbl_planner import Planner
from drivers.gantry.base import AXES, MotionLimits

log = logging.getLogger("drivers.emulators.grbl")

SCALE = {"x": 1000.0, "y": 1000.0, "z": 1000.0, "yaw": DEG}   # wire units per world unit
CELL_SWITCHES = {"x": -0.2, "y": 1.5, "z": 0.8, "yaw": -math.pi}
"""World positions of the cell's homing switches (m, rad); with ``cell_settings``
machine zero lands at x 1.7, y 1.5, z 0.8 m, yaw +pi."""
LOST_POSITION = {1, 3, 6, 7, 8, 9}        # IM alarm table: re-homing needed
Wait = Callable[[], bool]


@dataclass(frozen=True)
class Received:
    """One line as it reached the controller (real-time bytes already taken out)."""

    t: float        # time.monotonic() when its end-of-line byte arrived
    line: str
    motion: bool    # G0/G1/G2/G3, $H or $J=


def is_motion(line: str) -> bool:
    """True for a line that commands motion: a G0-G3 word, ``$H...`` or ``$J=...``."""
    text = re.sub(r"\(.*?\)|;.*$|\s", "", line.upper())
    if text.startswith("$"):
        return text.startswith("$H") or text.startswith("$J=")
    return re.search(r"G0*[0-3](?![0-9.])", text) is not None


@dataclass
class _Move:
    """A line for the planner: machine target (wire units) and path feed (mm/min)."""

    target: list[float]
    feed: float
    rapid: bool = False
    jog: bool = False


class _PlannerRun:
    """The planner's execution as the world gantry's plan (``GantryModel.command_plan``):
    the world's stepping calls ``at(t)`` with its own time, which runs the planner."""

    def __init__(self, emu: GrblEmulator) -> None:
        self.emu, self._t = emu, 0.0

    @property
    def duration(self) -> float:
        return math.inf if self.emu.planner.busy else self._t

    def at(self, t: float) -> tuple[dict[str, float], dict[str, float]]:
        emu = self.emu
        if t > self._t:
            emu.planner.advance(t - self._t)
            self._t = t
        pos: dict[str, float] = {}
        vel = dict.fromkeys(AXES, 0.0)
        for ax, m, v in zip(emu.fw.axes, emu.planner.here, emu.planner.velocity(),
                            strict=True):
            pos[ax] = emu._world(ax, m)
            vel[ax] = emu._dir[ax] * v / SCALE[ax]
        return pos, vel


class GrblEmulator:
    def __init__(self, world: AxisBackend, firmware: str = "grbl",
                 settings: dict[int | str, float] | None = None,
                 switches: dict[str, float] | None = None,
                 limits: MotionLimits | None = None,
                 work_offset: dict[str, float] | None = None,
                 dtr_reset: bool | None = None, boot_delay: float = 0.8,
                 watchdog: float = 0.0, tick: float = 0.004) -> None:
        """``settings``: ``$n`` -> value over ``cell_settings(firmware, limits)``;
        ``switches``: world position of each axis' homing switch (m, rad);
        ``work_offset``: the stored G54 offset (wire units, machine frame);
        ``dtr_reset``: opening the port resets the board (default: 1.1h yes,
        grblHAL no); ``boot_delay``: s from a reset to the banner."""
        if firmware not in FIRMWARES:
            raise ValueError(f"firmware {firmware!r}: choose one of {sorted(FIRMWARES)}")
        self.fw: Firmware = FIRMWARES[firmware]
        self.world, self.tick, self.watchdog = world, tick, watchdog
        self.settings = cell_settings(self.fw, limits)
        for k, v in (settings or {}).items():
            self.settings[int(k)] = float(v)
        self.switches = {ax: CELL_SWITCHES[ax] for ax in self.fw.axes} | dict(switches or {})
        self.work_offset = [float((work_offset or {}).get(ltr, 0.0)) for ltr in self.fw.letters]
        self.dtr_reset = (not self.fw.hal) if dtr_reset is None else dtr_reset
        self.boot_delay = boot_delay
        self.received: list[Received] = []
        """Every line received, with its arrival time (monotonic) and motion flag."""
        self.realtime: list[tuple[float, int]] = []
        """Every real-time byte received: (time.monotonic(), byte)."""
        self.rx_dropped = 0
        """Bytes lost to a full RX ring."""
        self.boot_dropped = 0
        """Bytes the bootloader dropped."""
        self.resets = 0
        """Board resets (power-up and DTR)."""
        self.silent = False
        self.truncate_next_status = False
        self.corrupt_line: int | None = None
        """Index in ``received`` of a line whose first byte arrives as ``#`` (noise)."""
        self.state = "Alarm"
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master = -1
        self.port = ""
        self._ring: deque[int] = deque()
        self._rx_acc = bytearray()
        self._line = bytearray()
        self._line_flags = ""
        self._task: Iterator[Wait] | None = None
        self._wait: Wait | None = None
        self.planner = Planner(self.fw.n_axes, self.fw.planner_blocks)
        """The look-ahead planner (``drivers.emulators.grbl_planner``)."""
        self.rx_high = 0
        """The most bytes the RX ring ever held."""
        self._hold = ""             # "" | "decel" | "done"
        self._jog_cancel = False
        self._soft_alarm = False
        self._critical = False
        self._report_pending = False
        self._hold_pending = False
        self._start_pending = False
        self._booting_until = 0.0
        self._last_rx = time.monotonic()
        self._wco_counter = self._ovr_counter = 0
        self._homed: set[str] = set()
        self.modal = Modal()
        self._parser_pos: list[float] = []
        self._dir = {ax: -1.0 if int(self.settings[3]) >> i & 1 else 1.0
                     for i, ax in enumerate(self.fw.axes)}
        self._ref_w: dict[str, float] = {}
        self._ref_m: dict[str, float] = {}

    # -- life cycle ----------------------------------------------------------------
    def start(self) -> str:
        """Power up and open the pty; returns the path the host opens."""
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        os.close(slave)                    # the host's open is what we watch for
        os.set_blocking(self.master, False)
        with self._mutex, self.world.lock:
            self._board_reset(time.monotonic())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="grbl-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self.master >= 0:
            os.close(self.master)
        self.master = -1

    def __enter__(self) -> GrblEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- for tests -----------------------------------------------------------------------
    @property
    def homed(self) -> bool:
        """Every axis in a homing cycle homed, with no position-losing alarm since."""
        return bool(self._homed) and self._homed >= set(self._homing_axes())

    @property
    def motion_lines(self) -> list[Received]:
        return [r for r in self.received if r.motion]

    def machine_position(self) -> list[float]:
        """Machine position, wire units (mm, deg), in axis order."""
        with self._mutex, self.world.lock:
            return self._mpos()

    def garbage(self) -> None:
        self._send("\x07#~%<Id!e|MP", eol=False)
        self._send("okk?? \xff\xfe")

    def alarm(self, code: int) -> None:
        """Raise ALARM:code now; 1 is a hard limit (critical: reset first)."""
        with self._mutex, self.world.lock:
            self.world.gantry.halt()
            self._alarm(code, critical=code == 1)

    # -- wire ------------------------------------------------------------------------------
    def _send(self, text: str, eol: bool = True) -> None:
        if self.silent or self.master < 0:
            return
        data = text.encode("latin-1") + (b"\r\n" if eol else b"")
        try:
            os.write(self.master, data)
        except OSError as e:               # port closed or host not reading
            log.debug("grbl emulator write failed: %s", e)

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self.master, select.POLLIN)
        hung = True
        while not self._stop.is_set():
            events = poller.poll(self.tick * 1000.0)
            now = time.monotonic()
            flags = events[0][1] if events else 0
            data = b""
            if flags & select.POLLHUP:
                hung = True
                time.sleep(self.tick)
            else:
                if hung:
                    hung = False
                    self._port_opened(now)
                if flags & select.POLLIN:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        data = b""
            try:
                with self._mutex, self.world.lock:
                    if data:
                        self._last_rx = now
                        for b in data:
                            self._rx_byte(b, now)
                    self._main_loop(time.monotonic())
            except Exception:
                log.exception("grbl emulator step failed")

    def _port_opened(self, now: float) -> None:
        if self.dtr_reset:
            with self._mutex, self.world.lock:
                log.info("grbl emulator: port opened, DTR resets the board")
                self._board_reset(now)

    # -- serial RX interrupt (serial.c ISR(SERIAL_RX)) ---------------------------------------
    def _rx_byte(self, b: int, now: float) -> None:
        if now < self._booting_until:
            self.boot_dropped += 1
            return
        if b in (0x18, 0x3F, 0x21, 0x7E) or b > 0x7F:
            self.realtime.append((now, b))
            if b == 0x18:
                self._soft_reset()
            elif b == 0x3F:
                self._report_pending = True
            elif b == 0x21:
                self._hold_pending = True
            elif b == 0x7E:
                self._start_pending = True
            elif b == 0x85 and self.state == "Jog":
                self._hold_pending = True
            return
        if len(self._ring) >= self.fw.rx_buffer:
            self.rx_dropped += 1
            return
        if not self._rx_acc and b not in (0x0A, 0x0D) and \
                self.corrupt_line == len(self.received):
            self.corrupt_line, b = None, 0x23
        self._ring.append(b)
        self.rx_high = max(self.rx_high, len(self._ring))
        if b in (0x0A, 0x0D):
            if self._rx_acc.strip():
                text = self._rx_acc.decode("latin-1")
                self.received.append(Received(now, text, is_motion(text)))
            self._rx_acc = bytearray()
        else:
            self._rx_acc.append(b)

    # -- resets ----------------------------------------------------------------------------
    def _board_reset(self, now: float) -> None:
        """Power-up or a hardware (DTR) reset: position zeroed here, homing lost."""
        self.resets += 1
        g = self.world.gantry
        g.halt()
        self._ref_w = {ax: g.position[ax] for ax in self.fw.axes}
        self._ref_m = dict.fromkeys(self.fw.axes, 0.0)
        self._homed = set()
        self._critical = False
        self._ring.clear()
        self._rx_acc = bytearray()
        homing_on = int(self.settings[22]) & HOMING_ENABLE
        lock = (int(self.settings[22]) & HOMING_INIT_LOCK) if self.fw.hal else homing_on
        self.state = "Alarm" if homing_on and lock else "Idle"
        self._reinit()
        self._booting_until = now + self.boot_delay
        self._task, self._wait = self._boot(), None

    def _boot(self) -> Iterator[Wait]:
        yield lambda: time.monotonic() >= self._booting_until
        self._welcome()

    def _welcome(self) -> None:
        self._send("")
        self._send(self.fw.banner)
        if self.state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

    def _soft_reset(self) -> None:
        """0x18 (mc_reset, then main.c's re-initialisation)."""
        moving = self.state in ("Run", "Jog") or self._hold == "decel"
        if self.state == "Home":
            self._alarm(6)
        elif moving and not self._critical:
            self._alarm(3)
        self.world.gantry.halt()
        self._critical = False
        if self.state not in ("Alarm",):
            self.state = "Idle"
        self._ring.clear()
        self._reinit()
        self._welcome()

    def _reinit(self) -> None:
        self._hold = ""
        self._jog_cancel = self._soft_alarm = False
        self._report_pending = self._hold_pending = self._start_pending = False
        self._task = self._wait = None
        self._line = bytearray()
        self._line_flags = ""
        self._wco_counter = self._ovr_counter = 0
        self.modal = Modal()
        self._parser_pos = self._mpos()
        self.planner.clear(self._parser_pos)

    def _alarm(self, code: int, critical: bool = False) -> None:
        self.state = "Alarm"
        self.planner.clear(self._mpos())
        self._hold = ""
        if code in LOST_POSITION:
            self._homed = set()
        self._send(f"ALARM:{code}")
        if critical:
            self._send("[MSG:Reset to continue]")
            self._critical = True
            self._task, self._wait = self._until_reset(), None

    def _until_reset(self) -> Iterator[Wait]:
        while True:
            yield lambda: False

    # -- machine <-> world -----------------------------------------------------------------
    def _mpos(self) -> list[float]:
        pos = self.world.gantry.position
        return [self._ref_m[ax] + self._dir[ax] * (pos[ax] - self._ref_w[ax]) * SCALE[ax]
                for ax in self.fw.axes]

    def _world(self, ax: str, m: float) -> float:
        return self._ref_w[ax] + self._dir[ax] * (m - self._ref_m[ax]) / SCALE[ax]

    def _axis(self, ax: str) -> tuple[float, float, float]:
        """(max rate mm/s, acceleration mm/s^2, max travel mm) of an axis."""
        i = self.fw.axes.index(ax)
        s = self.settings
        return s[110 + i] / 60.0, s[120 + i], s[130 + i]

    def _homing_axes(self) -> list[str]:
        return [ax for cycle in self._cycles() for ax in cycle]

    def _cycles(self) -> list[list[str]]:
        if not self.fw.hal:
            return [["z"], ["x", "y"]]               # config.h HOMING_CYCLE_0, _1
        return [[ax for i, ax in enumerate(self.fw.axes) if int(self.settings[n]) >> i & 1]
                for n in (44, 45, 46, 47) if int(self.settings.get(n, 0))]

    def _outside(self, target: list[float]) -> int | None:
        """Index of the first axis outside machine space [-max travel, 0], or None."""
        for i, ax in enumerate(self.fw.axes):
            if self.fw.hal and ax not in self._homed:
                continue                              # grblHAL: homed axes only
            if target[i] > 0.0 or target[i] < -self.settings[130 + i]:
                return i
        return None

    # -- the main loop (protocol.c protocol_main_loop) ------------------------------------
    def _main_loop(self, now: float) -> None:
        self._realtime_checkpoint()
        if self.watchdog and self.state == "Run" and now - self._last_rx > self.watchdog:
            log.warning("grbl emulator: host silent %.2f s, feed hold", now - self._last_rx)
            self._hold_pending = True
        self._motion(now)
        while True:
            if self._task is not None:
                if self._wait is None or self._wait():
                    try:
                        self._wait = next(self._task)
                        continue
                    except StopIteration:
                        self._task = self._wait = None
                        continue
                return
            if not self._ring:
                return
            self._serial_byte(self._ring.popleft())

    def _realtime_checkpoint(self) -> None:
        """protocol_exec_rt_system: reports, holds and cycle starts, where GRBL runs it."""
        if self._critical or self._booting():
            return
        homing = self.state == "Home"
        if self._report_pending and not (homing and not self._reports_while_homing()):
            self._report_pending = False
            self._send(self._status())
        if homing:
            self._hold_pending = self._start_pending = False   # the homing loop ignores them
            return
        if self._hold_pending:
            self._hold_pending = False
            self._feed_hold()
        if self._start_pending:
            self._start_pending = False
            self._cycle_start()

    def _booting(self) -> bool:
        return time.monotonic() < self._booting_until

    def _reports_while_homing(self) -> bool:
        return self.fw.hal and bool(int(self.settings[10]) & REPORT_WHEN_HOMING)

    def _serial_byte(self, c: int) -> None:
        if c in (0x0A, 0x0D):
            text = self._line.decode("latin-1")
            flags, self._line, self._line_flags = self._line_flags, bytearray(), ""
            if "overflow" in flags:
                self._send("error:11")
            elif not text:
                self._send("ok")
            else:
                self._execute(text)
            return
        ch = chr(c)
        if self._line_flags:
            if ch == ")" and self._line_flags == "paren":
                self._line_flags = ""
            return
        if c <= 0x20 or ch == "/":
            return
        if ch == "(":
            self._line_flags = "paren"
        elif ch == ";":
            self._line_flags = "semicolon"
        elif len(self._line) >= 79:
            self._line_flags = "overflow"
        else:
            self._line.append(ord(ch.upper()))

    # -- lines -----------------------------------------------------------------------------
    def _execute(self, line: str) -> None:
        if line.startswith("$"):
            reply = self._system(line)
        elif self.state in ("Alarm", "Jog"):
            reply = "error:9"
        else:
            reply = self._gcode(line)
        if reply is not None:
            self._send(reply)

    def _system(self, line: str) -> str | None:
        s = self.state
        cmd = line[1:]
        if cmd == "":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $C $X $H ~ ! ? ctrl-x]")
            return "ok"
        if cmd.startswith("J"):
            if s not in ("Idle", "Jog"):
                return "error:8"
            if not cmd.startswith("J="):
                return "error:3"
            return self._jog(cmd[2:])
        if cmd in ("$", "G", "X", "C"):
            if cmd == "$":
                if s in ("Run", "Hold"):
                    return "error:8"
                for k in sorted(self.settings):
                    self._send(f"${k}={format_value(self.settings[k])}")
            elif cmd == "G":
                m = self.modal
                self._send(f"[GC:G{m.motion} G54 G17 G{20 if m.inches else 21} "
                           f"G{90 if m.absolute else 91} G94 M5 M9 T0 F{m.feed:.0f} S0]")
            elif cmd == "X":
                if s == "Alarm":
                    self._send("[MSG:Caution: Unlocked]")
                    self.state = "Idle"
            else:
                return "error:20"                     # check mode: not modelled
            return "ok"
        if s not in ("Idle", "Alarm"):
            return "error:8"
        if cmd == "H":
            if not int(self.settings[22]) & HOMING_ENABLE:
                return "error:5"
            self.state = "Home"
            self._task, self._wait = self._homing(), None
            return None
        if cmd == "I":
            self._send(f"[VER:{self.fw.version}:]")
            self._send(f"[OPT:V,{self.fw.planner_blocks},{self.fw.rx_buffer}]")
            if self.fw.hal:
                self._send(f"[AXS:{self.fw.n_axes}:{self.fw.letters}]")
            return "ok"
        if cmd == "#":
            off = ",".join(f"{v:.3f}" for v in self.work_offset)
            zero = ",".join("0.000" for _ in self.fw.axes)
            for name in ("G54", "G55", "G56", "G57", "G58", "G59"):
                self._send(f"[{name}:{off if name == 'G54' else zero}]")
            for name in ("G28", "G30", "G92"):
                self._send(f"[{name}:{zero}]")
            self._send("[TLO:0.000]")
            self._send(f"[PRB:{zero}:0]")
            return "ok"
        if cmd == "N":
            self._send("$N0=")
            self._send("$N1=")
            return "ok"
        m = re.fullmatch(r"(\d+)=([-+]?[\d.]+)", cmd)
        if m is None:
            return "error:3"
        key, value = int(m.group(1)), float(m.group(2))
        if key not in self.settings:
            return "error:3"
        self.settings[key] = value
        if key == 3:
            self._dir = {ax: -1.0 if int(value) >> i & 1 else 1.0
                         for i, ax in enumerate(self.fw.axes)}
        return "ok"

    def _targets(self, block: Block) -> list[float]:
        out = list(self._parser_pos)
        for i, letter in enumerate(self.fw.letters):
            if letter in block.axes:
                v = block.axes[letter]
                if not block.absolute:
                    out[i] += v
                else:
                    out[i] = v + (0.0 if block.machine else self.work_offset[i])
        steps = [self.settings[100 + i] for i in range(self.fw.n_axes)]
        return [round(v * k) / k for v, k in zip(out, steps, strict=True)]

    def _gcode(self, line: str) -> str | None:
        block = parse(line, self.modal, self.fw.letters)
        if isinstance(block, int):
            return f"error:{block}"
        if block.kind == "dwell":
            self._task, self._wait = self._dwell(block.dwell), None
            return None
        if block.kind == "none":
            return "ok"
        target = self._targets(block)
        if int(self.settings[20]) and self._outside(target) is not None:
            self._soft_limit()
            return None
        move = _Move(target, block.feed, rapid=block.motion == 0)
        self._parser_pos = list(target)
        self._task, self._wait = self._plan(move), None
        return None

    def _jog(self, words: str) -> str | None:
        block = parse(words, Modal(absolute=self.modal.absolute, inches=self.modal.inches),
                      self.fw.letters, jog=True)
        if isinstance(block, int):
            return f"error:{block}"
        target = self._targets(block)
        if int(self.settings[20]) and self._outside(target) is not None:
            return "error:15"
        self._parser_pos = list(target)
        self._task, self._wait = self._plan(_Move(target, block.feed, jog=True)), None
        return None

    # -- main-loop tasks (generators yielding what they wait for) --------------------------
    def _plan(self, move: _Move) -> Iterator[Wait]:
        """mc_line: wait for room in the planner, queue, answer ok."""
        def room() -> bool:
            return not self.planner.full
        if not room():
            yield room
        p, was_busy = self.planner, self.planner.busy
        rates = [self._axis(ax)[0] for ax in self.fw.axes]
        accels = [self._axis(ax)[1] for ax in self.fw.axes]
        if p.add(move.target, move.feed, move.rapid, move.jog, rates, accels,
                 self.settings[11]):
            if self.state == "Idle":
                self.state = "Jog" if move.jog else "Run"
            if not was_busy and not self._hold:
                self.world.gantry.command_plan(_PlannerRun(self))
        self._send("ok")

    def _dwell(self, seconds: float) -> Iterator[Wait]:
        """mc_dwell: protocol_buffer_synchronize, then the delay."""
        yield lambda: not self.planner.blocks and self.state != "Run"
        t_end = time.monotonic() + seconds
        yield lambda: time.monotonic() >= t_end
        self._send("ok")

    def _soft_limit(self) -> None:
        """limits_soft_check: hold a running cycle first, then ALARM:2 (critical)."""
        if self.state == "Run":
            self._soft_alarm = True
            self._hold_pending = True
            self._task, self._wait = self._until_reset(), None   # blocked in the check
            return
        self._alarm(2, critical=True)

    def _homing(self) -> Iterator[Wait]:
        """limits_go_home per cycle: seek, pull off, locate, pull off; then machine zero."""
        g = self.world.gantry
        mask = int(self.settings[23])
        pull = self.settings[27]
        for cycle in self._cycles():
            toward: dict[str, float] = {}
            for ax in cycle:
                i = self.fw.axes.index(ax)
                toward[ax] = self._dir[ax] * (-1.0 if mask >> i & 1 else 1.0)
            phases = (("seek", self.settings[25]), ("pulloff", self.settings[25]),
                      ("locate", self.settings[24]), ("pulloff", self.settings[25]))
            for phase, rate in phases:
                target, v, a = {}, {}, {}
                failed = []
                for ax in cycle:
                    _, acc, travel = self._axis(ax)
                    sw, s = self.switches[ax], toward[ax]
                    if phase == "seek":
                        search = 1.5 * travel / SCALE[ax]
                        ahead = (sw - g.position[ax]) * s
                        if -1e-9 <= ahead <= search:
                            target[ax] = sw
                        else:
                            target[ax] = g.position[ax] + s * search
                            failed.append(ax)
                    elif phase == "locate":
                        target[ax] = sw
                    else:
                        target[ax] = sw - s * pull / SCALE[ax]
                    v[ax] = rate / 60.0 / SCALE[ax]
                    a[ax] = acc / SCALE[ax]
                g.move_axes(target, v, a)
                yield lambda: not self.world.gantry.moving
                if failed:
                    self._alarm(9)
                    return
                t_end = time.monotonic() + self.settings[26] / 1000.0
                yield lambda t=t_end: time.monotonic() >= t
            for ax in cycle:
                i = self.fw.axes.index(ax)
                self._ref_w[ax] = self.switches[ax]
                self._ref_m[ax] = -self.settings[130 + i] if mask >> i & 1 else 0.0
                self._homed.add(ax)
        self._parser_pos = self._mpos()
        self.planner.clear(self._parser_pos)        # plan_sync_position
        self.state = "Idle"
        if self._report_pending:                    # mc_homing_cycle's realtime check
            self._report_pending = False
            self._send(self._status())
        self._send("ok")

    # -- motion ----------------------------------------------------------------------------
    def _motion(self, now: float) -> None:
        p = self.planner
        if self._hold == "decel" and p.speed == 0.0:
            if self._jog_cancel:
                self._jog_cancel = False
                self._hold = ""
                p.clear(self._mpos())
                self._parser_pos = self._mpos()
                self.state = "Idle"
            elif self._soft_alarm:
                self._soft_alarm = False
                self._alarm(2, critical=True)
            else:
                self._hold = "done"
        if self.state in ("Run", "Jog") and not self._hold and not p.blocks:
            self.state = "Idle"

    def _feed_hold(self) -> None:
        if self.state in ("Run", "Jog") and not self._hold:
            self.planner.hold()
            self._hold = "decel"
            if self.state == "Jog":
                self._jog_cancel = True
            else:
                self.state = "Hold"
        elif self.state == "Idle":
            self._hold, self.state = "done", "Hold"

    def _cycle_start(self) -> None:
        if self.state == "Hold" and self._hold == "done":
            self._hold = ""
            self.planner.resume()
            if self.planner.blocks:
                self.world.gantry.command_plan(_PlannerRun(self))
            self.state = "Run" if self.planner.blocks else "Idle"
        elif self.state == "Idle" and self.planner.blocks:
            self.state = "Run"

    # -- status report ---------------------------------------------------------------------
    def _state_text(self) -> str:
        if self.state == "Hold":
            return "Hold:0" if self._hold == "done" else "Hold:1"
        return self.state

    def _status(self) -> str:
        mpos = self._mpos()
        mask = int(self.settings[10])
        wco = self.work_offset
        if mask & REPORT_MPOS:
            pos, kind = mpos, "MPos"
        else:
            pos, kind = [m - w for m, w in zip(mpos, wco, strict=True)], "WPos"
        fields = [self._state_text(), f"{kind}:" + ",".join(f"{v:.3f}" for v in pos)]
        if mask & REPORT_BUFFER:
            used = len(self.planner.blocks)
            fields.append(f"Bf:{self.fw.planner_blocks - used},"
                          f"{self.fw.rx_buffer - len(self._ring)}")
        vel = self.world.gantry.velocity()
        feed = math.sqrt(sum((vel[ax] * SCALE[ax]) ** 2 for ax in self.fw.axes)) * 60.0
        fields.append(f"FS:{feed:.0f},0")
        busy = self.state in ("Home", "Run", "Hold", "Jog")
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = 29 if busy else 9
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            fields.append("WCO:" + ",".join(f"{v:.3f}" for v in wco))
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = 19 if busy else 9
            fields.append("Ov:100,100,100")
        text = "<" + "|".join(fields) + ">"
        if self.truncate_next_status:
            self.truncate_next_status = False
            return text[: len(text) // 2]
        return text
