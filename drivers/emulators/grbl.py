"""A GRBL 1.1-style motion controller on a pty pair, moving a world's gantry.

``GrblEmulator(world).start()`` opens a pty; the driver opens
``emulator.port`` (the slave's path). The dialect (docs/protocols/serial-gantry.md):

- lines: ``$H`` (homing; ``ok`` when done), ``$X`` (unlock alarm), ``G90``,
  ``G21``, ``G1 X.. Y.. Z.. A.. F..`` (mm, degrees, mm/min). Each line is
  answered ``ok`` or ``error:N`` once it is in the planner (15 blocks;
  a full planner delays the ``ok``: that is the host's flow control);
- realtime bytes: ``?`` status report ``<Idle|MPos:x,y,z,a|FS:f,0>``, ``!``
  feed hold (state ``Hold:1`` while stopping, ``Hold:0`` when stopped),
  ``~`` resume, 0x18 soft reset (banner; a reset while moving loses the
  position: ``ALARM:3``);
- at power-up the controller is in ``Alarm`` until ``$H`` (or ``$X``);
  G-code there is ``error:9``; a target outside ``travel`` is ``ALARM:2``;
- F is read as a scale of the gantry's limits: F = ``f_max`` mm/min is
  full speed (the model moves on synchronised trapezoids at that scale);
- watchdog (``watchdog`` s, 0 = off; real GRBL has none): no byte from the
  host for that long while moving -> feed hold.

Faults for tests: ``silent`` (answers nothing), ``garbage()`` (a line of
noise), ``truncate_next_status`` (the next report is cut short),
``alarm(code)`` (e.g. a hard limit).
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from collections import deque

from drivers.emulators.backends import AxisBackend

log = logging.getLogger("drivers.emulators.grbl")

AXES = ("x", "y", "z", "yaw")
LETTER = {"X": "x", "Y": "y", "Z": "z", "A": "yaw"}
BANNER = "Grbl 1.1h ['$' for help]"
PLANNER_BLOCKS = 15


def _to_wire(ax: str, v: float) -> float:
    return v * (57.29577951308232 if ax == "yaw" else 1000.0)


def _from_wire(ax: str, v: float) -> float:
    return v / (57.29577951308232 if ax == "yaw" else 1000.0)


class GrblEmulator:
    def __init__(self, world: AxisBackend, home_positions: dict[str, float] | None = None,
                 travel: dict[str, tuple[float, float]] | None = None, f_max: float = 120000.0,
                 watchdog: float = 0.0, tick: float = 0.005) -> None:
        self.world, self.f_max, self.watchdog, self.tick = world, f_max, watchdog, tick
        self.home_positions = dict.fromkeys(AXES, 0.0) | dict(home_positions or {})
        self.travel = travel or {"x": (-0.01, 1.6), "y": (-0.01, 1.1), "z": (-0.01, 0.8),
                                 "yaw": (-7.0, 7.0)}
        self.state = "Alarm"
        self.homed = False
        self.offset = {"x": 0.0123, "y": -0.0071, "z": 0.0042, "yaw": 0.0}   # before homing
        self.silent = False
        self.truncate_next_status = False
        self.queue: deque[tuple[dict[str, float], float]] = deque()
        self._homing = False
        self._holding = False
        self._feed = 0.0
        self._last_rx = time.monotonic()
        self._waiting_ok = 0
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master = self.slave = -1
        self.port = ""

    # -- life cycle ----------------------------------------------------------------
    def start(self) -> str:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="grbl-emulator", daemon=True)
        self._thread.start()
        self._send(BANNER)
        self._send("[MSG:'$H'|'$X' to unlock]")
        return self.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    def __enter__(self) -> GrblEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- faults ------------------------------------------------------------------------
    def garbage(self) -> None:
        self._send("\x07#~%<Id!e|MP", raw=True)
        self._send("okk?? \xff\xfe")

    def alarm(self, code: int) -> None:
        with self._mutex, self.world.lock:
            self._alarm(code)

    # -- wire ------------------------------------------------------------------------------
    def _send(self, line: str, raw: bool = False) -> None:
        if self.silent or self.master < 0:
            return
        data = line.encode("latin-1") + (b"" if raw else b"\r\n")
        try:
            os.write(self.master, data)
        except OSError as e:
            log.debug("grbl emulator write failed: %s", e)

    def _run(self) -> None:
        buf = b""
        nxt = time.monotonic()
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], self.tick)
            if r:
                try:
                    data = os.read(self.master, 1024)
                except OSError:
                    data = b""
                if data:
                    self._last_rx = time.monotonic()
                for b in data:
                    c = bytes([b])
                    if c in b"?!~\x18":
                        self._realtime(c)
                    elif c in b"\r\n":
                        if buf.strip():
                            self._line(buf.decode("ascii", "replace").strip())
                        buf = b""
                    else:
                        buf += c
            if time.monotonic() >= nxt:
                nxt = time.monotonic() + self.tick
                try:
                    self._step()
                except Exception:
                    log.exception("grbl emulator step failed")

    def _realtime(self, c: bytes) -> None:
        with self._mutex, self.world.lock:
            if c == b"?":
                self._send(self._status())
            elif c == b"!" and self.state in ("Run", "Idle") and (self.queue or self._moving()):
                self._hold()
            elif c == b"~" and self.state.startswith("Hold"):
                self._holding = False
                self.state = "Run"
                if self._current is not None:
                    self.queue.appendleft(self._current)
                    self._current = None
            elif c == b"\x18":
                moving = self.state == "Run" or self._homing
                self.world.gantry.halt()
                self.queue.clear()
                self._current = None
                self._homing = self._holding = False
                self._send(BANNER)
                if moving:
                    self.homed = False
                    self._alarm(3)
                elif self.state != "Alarm":
                    self.state = "Idle"
                else:
                    self._send("[MSG:'$H'|'$X' to unlock]")

    _current: tuple[dict[str, float], float] | None = None

    def _hold(self) -> None:
        self.world.gantry.halt()     # an ideal deceleration
        self._holding = True
        self.state = "Hold:0"

    def _moving(self) -> bool:
        return self.world.gantry.moving

    def _alarm(self, code: int) -> None:
        self.world.gantry.halt()
        self.queue.clear()
        self._current = None
        self.state = "Alarm"
        self._send(f"ALARM:{code}")

    def _mpos(self) -> list[float]:
        pos = self.world.gantry.position
        return [_to_wire(ax, pos[ax] - (0.0 if self.homed else self.offset[ax])) for ax in AXES]

    def _status(self) -> str:
        mpos = ",".join(f"{v:.3f}" for v in self._mpos())
        s = f"<{self.state}|MPos:{mpos}|FS:{self._feed:.0f},0>"
        if self.truncate_next_status:
            self.truncate_next_status = False
            return s[: len(s) // 2]
        return s

    def _line(self, line: str) -> None:
        with self._mutex, self.world.lock:
            reply = self._execute(line.upper().replace(" ", ""))
        if reply is not None:
            self._send(reply)

    def _execute(self, line: str) -> str | None:
        if line == "$H":
            if self.state not in ("Idle", "Alarm"):
                return "error:8"
            self.state, self._homing = "Home", True
            self.world.gantry.command(dict(self.home_positions), 0.5)
            return None                 # ok when homing is done
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
            return "ok"
        if line.startswith("$"):
            return "error:3"
        if self.state == "Alarm":
            return "error:9"
        words = _words(line)
        if words is None:
            return "error:1"
        g = words.pop("G", None)
        if g in (90.0, 21.0) and not words:
            return "ok"
        if g not in (0.0, 1.0):
            return "error:20"
        if "F" in words:
            self._feed = words.pop("F")
        if self._feed <= 0 and g == 1.0:
            return "error:22"
        if any(k not in LETTER for k in words):
            return "error:20"
        target = {LETTER[k]: _from_wire(LETTER[k], v) for k, v in words.items()}
        for ax, v in target.items():
            lo, hi = self.travel[ax]
            if not lo <= v <= hi:
                self._alarm(2)
                return None
        if len(self.queue) >= PLANNER_BLOCKS:
            self._waiting_ok += 1        # answered when a block leaves the planner
        scale = 1.0 if g == 0.0 else min(1.0, self._feed / self.f_max)
        self.queue.append((target, scale))
        if self.state == "Idle":
            self.state = "Run"
        return "ok" if len(self.queue) <= PLANNER_BLOCKS else None

    def _step(self) -> None:
        with self._mutex, self.world.lock:
            g = self.world.gantry
            if self._homing and not g.moving:
                self._homing, self.homed, self.state = False, True, "Idle"
                self._send("ok")
            if self.watchdog and self.state == "Run" and \
                    time.monotonic() - self._last_rx > self.watchdog:
                log.warning("grbl emulator: host silent, feed hold")
                self._hold()
            if self.state == "Run" and not g.moving:
                self._current = None
                if self.queue:
                    target, scale = self.queue.popleft()
                    g.command(target, max(1e-3, scale))
                    self._current = (target, scale)
                    if self._waiting_ok:
                        self._waiting_ok -= 1
                        self._send("ok")
                else:
                    self.state = "Idle"


def _words(line: str) -> dict[str, float] | None:
    """``G1X10Y-2.5F600`` -> {"G": 1, "X": 10, "Y": -2.5, "F": 600}; None if malformed."""
    out: dict[str, float] = {}
    i = 0
    while i < len(line):
        letter = line[i]
        if not letter.isalpha():
            return None
        j = i + 1
        while j < len(line) and (line[j].isdigit() or line[j] in "+-."):
            j += 1
        try:
            out[letter] = float(line[i + 1:j])
        except ValueError:
            return None
        i = j
    return out
