"""Gantry on a GRBL-class serial motion controller: stock Grbl 1.1h or grblHAL (4 axes).

Transport: ``serial.serial_for_url(port)`` (a device path or ``socket://host:port``)
read by one reader thread that hands complete lines to the event loop.
Flow control: send-response (interface.md "Simple Send-Response"), one line in
flight; a queued path (``queue``) is streamed with character counting
(interface.md "Streaming Protocol: Character-Counting"): see ``_queue``.
Wire units mm, mm/min, A in degrees; here m, rad.

Coordinates: every move is sent as ``G53 G1`` (machine coordinates), after a
check against the controller's own machine space ``[-$13x, 0]`` (read with
``$$`` at connect) on top of the base class's travel check. Gantry and machine
positions are related per axis by the homed-corner transform
``gantry = origin + sign * machine`` (m, rad; ``origin`` is the gantry
coordinate of machine zero, the corner GRBL's homing leaves at 0).

Completion: the ``G1`` is followed by ``G4 P0.01``, whose ``ok`` comes only
once the planner is empty (interface.md "Synchronization"); the position is
then the target, and the next status report must agree (else DeviceFault).

Status: ``?`` every ``poll`` s (>= 0.2 s: interface.md recommends <= 5 Hz); no
report for ``lost_after`` s (default 2.5 x poll) is ``DeviceLost`` -- except
during ``$H``, when GRBL sends none: homing has its own timeout and ends with
``ok``. ``stop()`` is a feed hold, a wait for ``Hold:0`` within the
deceleration bound, then a soft reset: no ALARM:3, homing kept.

Connect: opening the port may reset an Arduino (DTR): the driver waits up to
``boot_wait`` s for the banner or a status report, soft-resets only if neither
comes, and refuses (DeviceRefused naming the axis or setting) a controller
that lacks an axis, homing, or reports inches. See
docs/protocols/serial-gantry.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import threading
import time

import serial

from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.gantry import grbl_plan
from drivers.gantry.base import Gantry, Motion, MotionLimits, Pose, Travel
from drivers.gantry.grbl_wire import (
    ALARMS,
    CRITICAL,
    ERRORS,
    LOST_POSITION,
    REFUSALS,
    Status,
    axes_of,
    parse_options,
    parse_settings,
    parse_status,
)
from drivers.health import Health, HealthState
from drivers.link import Backoff

log = logging.getLogger("drivers.gantry.grbl")

RAD = 180.0 / math.pi
LETTER = {"x": "X", "y": "Y", "z": "Z", "yaw": "A"}
SCALE = {"x": 1000.0, "y": 1000.0, "z": 1000.0, "yaw": RAD}      # wire units per SI unit
UNIT = {"x": "mm", "y": "mm", "z": "mm", "yaw": "deg"}
ORIGIN = {"x": 1.7, "y": 1.5, "z": 0.8, "yaw": math.pi}
"""Default homed corner: the gantry coordinates of machine zero (m, rad)."""
MIN_POLL = 0.2
STOP_POLL = 0.05
SYNC = "G4P0.01"
"""A dwell: its ok comes once the planner is empty (interface.md "Synchronization")."""


class _Stream:
    """A path's lines in flight (character counting): replies are FIFO per line."""

    def __init__(self, lines: list[tuple[str, int | None]]) -> None:
        self.lines = lines                 # (text, waypoint index or None for a dwell)
        self.sent = 0
        self.in_flight: list[int] = []     # bytes of each line not yet answered
        self.replies = 0
        self.error: tuple[int, int] | None = None     # (line index, error code)

    def reply(self, code: int | None) -> None:
        if self.in_flight:
            self.in_flight.pop(0)
        if code is not None and self.error is None:
            self.error = (self.replies, code)
        self.replies += 1


class GrblGantry(Gantry):
    def __init__(self, port: str, baudrate: int = 115200, limits: MotionLimits | None = None,
                 travel: Travel | dict | None = None, axes: str = "xyza",
                 origin: dict[str, float] | None = None, sign: dict[str, float] | None = None,
                 fixed_yaw: float = 0.0, poll: float = 0.2, lost_after: float | None = None,
                 reply_timeout: float = 0.5, boot_wait: float = 2.5, stop_margin: float = 0.25,
                 tolerance: float = 2e-5, yaw_tolerance: float = 1e-4,
                 name: str = "gantry") -> None:
        """``axes``: "xyza" (yaw on the controller's A axis) or "xyz" (a 3-axis
        controller; every pose's yaw must be ``fixed_yaw``). ``origin``/``sign``:
        the homed-corner transform per axis. ``poll`` s between ``?``;
        ``lost_after`` s of silence is DeviceLost; ``boot_wait`` s for the banner
        after opening; ``stop_margin`` s added to the deceleration bound."""
        if axes not in ("xyza", "xyz"):
            raise ValueError(f"{name}: axes must be 'xyza' or 'xyz', got {axes!r}")
        if not poll >= MIN_POLL:
            raise ValueError(f"{name}: poll must be >= {MIN_POLL} s (<= 5 Hz), got {poll}")
        lost_after = 2.5 * poll if lost_after is None else float(lost_after)
        if not lost_after > poll:
            raise ValueError(f"{name}: lost_after ({lost_after} s) must exceed poll ({poll} s)")
        self.name, self.port, self.baudrate = name, port, baudrate
        self.limits = limits or MotionLimits()
        self.travel = Travel.of(travel) or Travel()
        self.axes = ("x", "y", "z", "yaw") if axes == "xyza" else ("x", "y", "z")
        self.origin = ORIGIN | {k: float(v) for k, v in (origin or {}).items()}
        self.sign = dict.fromkeys(ORIGIN, 1.0) | {k: float(v) for k, v in (sign or {}).items()}
        for ax, s in self.sign.items():
            if s not in (1.0, -1.0):
                raise ValueError(f"{name}: sign.{ax} must be 1 or -1, got {s}")
        self.fixed_yaw = fixed_yaw
        self.poll, self.lost_after, self.reply_timeout = poll, lost_after, reply_timeout
        self.boot_wait, self.stop_margin = boot_wait, stop_margin
        self.tolerance, self.yaw_tolerance = tolerance, yaw_tolerance
        self.bad_lines = 0
        self.polls_sent = 0
        self.reports = 0
        """Status reports received (a test counts them across homing)."""
        self.firmware = ""
        """The controller's banner (or its ``[VER:]`` line when no banner was seen)."""
        self.settings: dict[int, float] = {}
        """The controller's ``$$`` settings, read at connect."""
        self.machine_space: dict[str, tuple[float, float]] = {}
        """Per axis (min, max) machine position, wire units (mm, deg)."""
        self.rx_buffer = 128
        """The controller's serial RX buffer (bytes; ``[OPT:]`` of ``$I``, else 1.1h's)."""
        self.planner_blocks = 15
        """Usable planner blocks (``[OPT:]``, else 1.1h's)."""
        self.rx_high = 0
        """The most bytes a streamed path ever had unanswered."""
        self._stream: _Stream | None = None
        self._stale = 0       # replies still due to an ended path's lines (until a reset)
        self._ser: serial.SerialBase | None = None
        self._reader: threading.Thread | None = None
        self._reading = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reply: asyncio.Future | None = None
        self._cmd_lock = asyncio.Lock()
        self._collect: list[str] | None = None
        self._status: Status | None = None
        self._status_at = 0.0
        self._machine: tuple[float, ...] | None = None
        self._wco: tuple[float, ...] | None = None
        self._reached: tuple[tuple[float, ...], float] | None = None
        self._banner_at = 0.0
        self._expect_banner = 0
        self._changes = Changes()
        self._fault: DeviceError | None = None
        self._alarm: int | None = None
        self._state, self._detail = HealthState.OFFLINE, "not connected"
        self._homed = False
        self._homing = False
        self._quiet_from = 0.0
        self._poller: asyncio.Task | None = None
        self._fast_until = 0.0
        self._backoff = Backoff(first=0.1, cap=2.0)

    # -- transport ---------------------------------------------------------------
    def _open_port(self) -> serial.SerialBase:
        try:
            return serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.02)
        except serial.SerialException as e:
            if getattr(e, "errno", None) == errno.ENOTTY:   # modem lines on a pty
                ser = serial.serial_for_url(self.port, do_not_open=True, baudrate=self.baudrate,
                                            timeout=0.02)
                ser.dsrdtr = ser.rtscts = False
                ser.open()
                return ser
            raise

    def _read_loop(self, ser: serial.SerialBase, loop: asyncio.AbstractEventLoop) -> None:
        buf = b""
        while self._reading.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as e:
                if self._reading.is_set():
                    with contextlib.suppress(RuntimeError):   # loop already closed
                        loop.call_soon_threadsafe(self._on_lost, f"port read failed: {e}")
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                text = line.decode("ascii", "replace").strip()
                if text:
                    self._deliver(loop, text)
            if len(buf) > 512:   # no newline in a long stretch: noise
                self._deliver(loop, buf[:80].decode("ascii", "replace"))
                buf = b""

    def _deliver(self, loop: asyncio.AbstractEventLoop, line: str) -> None:
        with contextlib.suppress(RuntimeError):   # loop closed while the thread ends
            loop.call_soon_threadsafe(self._on_line, line)

    def _write(self, data: bytes) -> None:
        if self._ser is None:
            raise DeviceLost(self.name, "port not open")
        try:
            self._ser.write(data)
        except (serial.SerialException, OSError) as e:
            self._on_lost(f"port write failed: {e}")
            raise DeviceLost(self.name, f"port write failed: {e}") from e

    def _soft_reset(self) -> None:
        self._expect_banner += 1
        self._write(b"\x18")

    # -- incoming ------------------------------------------------------------------------
    def _wake(self) -> None:
        self._changes.wake()

    def _set_fault(self, err: DeviceError) -> None:
        if self._fault is None:
            log.error("%s", err)
            self._fault = err
            self._state, self._detail = HealthState.FAULT, str(err)
        self._fail_reply(type(err)(err.device, err.message))
        self._wake()

    def _fail_reply(self, err: DeviceError) -> None:
        if self._reply is not None and not self._reply.done():
            self._reply.set_exception(err)

    def _on_lost(self, why: str) -> None:
        self._set_fault(DeviceLost(self.name, why))

    def _on_line(self, line: str) -> None:
        if line.startswith("<"):
            self._on_status(line)
        elif self._stream is not None and (line == "ok" or (
                line.startswith("error:") and line[6:].isdigit())):
            self._stream.reply(None if line == "ok" else int(line[6:]))
        elif self._stale and (line == "ok" or line.startswith("error:")):
            self._stale -= 1          # an ended path's line, answered before the reset
        elif line == "ok":
            if self._reply is not None and not self._reply.done():
                self._reply.set_result(None)
            else:
                self._bad(line)
        elif line.startswith("error:") and line[6:].isdigit():
            code = int(line[6:])
            text = f"error:{code} {ERRORS.get(code, 'unknown error')}"
            cls = DeviceRefused if code in REFUSALS else DeviceFault
            if self._reply is not None and not self._reply.done():
                self._reply.set_exception(cls(self.name, text))
            else:
                log.warning("gantry: unsolicited %s", text)
        elif line.startswith("ALARM:") and line[6:].isdigit():
            self._on_alarm(int(line[6:]))
        elif line.startswith(("Grbl ", "GrblHAL ")) and "help" in line:
            self._on_banner(line)
        elif (line.startswith("[") and line.endswith("]")) or \
                (line.startswith("$") and "=" in line):
            if self._collect is not None:
                self._collect.append(line)
            elif line.startswith("[MSG:"):
                log.info("gantry: %s", line)
        elif line.startswith(">") and ":" in line:
            log.info("gantry: startup line %s", line)
        else:
            self._bad(line)
        self._wake()

    def _on_status(self, line: str) -> None:
        st = parse_status(line)
        if st is None:
            self._bad(line)
            return
        if st.wco is not None:
            self._wco = st.wco
        if st.kind == "MPos":
            machine = st.pos
        elif self._wco is not None and len(self._wco) == len(st.pos):
            machine = tuple(w + o for w, o in zip(st.pos, self._wco, strict=True))
        else:
            return           # WPos before the first WCO: not usable yet
        now = time.monotonic()
        self.reports += 1
        self._status, self._status_at, self._machine = st, now, machine
        if self._reached is not None and st.state == "Idle":
            target, _ = self._reached
            self._reached = None
            off = self._mismatch(machine, target)
            if off is not None:
                self._set_fault(DeviceFault(self.name, off))

    def _on_alarm(self, code: int) -> None:
        self._alarm = code
        if code in LOST_POSITION:
            self._homed = False
        self._set_fault(DeviceFault(self.name, f"ALARM:{code} {ALARMS.get(code, 'alarm')}"))

    def _on_banner(self, line: str) -> None:
        self._banner_at = time.monotonic()
        self._stale = 0               # the reset flushed the RX buffer
        self.firmware = line
        self._fail_reply(DeviceError(self.name, "line flushed by a controller reset"))
        if self._expect_banner > 0:
            self._expect_banner -= 1
            log.info("gantry: controller reset: %r", line)
            return
        self._homed = False          # a reset we did not ask for: power or DTR
        if self._state in (HealthState.OK, HealthState.DEGRADED):
            self._set_fault(DeviceFault(self.name, f"controller reset itself ({line!r}); "
                                                   "position lost, re-home"))
        else:
            log.info("gantry: controller booted: %r", line)

    def _bad(self, line: str) -> None:
        self.bad_lines += 1
        log.warning("gantry: unexpected line skipped: %r", line[:80])

    def _mismatch(self, machine: tuple[float, ...], target: tuple[float, ...]) -> str | None:
        for ax, m, t in zip(self.axes, machine, target, strict=False):
            tol = (self.yaw_tolerance if ax == "yaw" else self.tolerance) * SCALE[ax]
            if abs(m - t) > tol:
                return (f"at rest at {LETTER[ax]}{m:.3f} {UNIT[ax]} after the move to "
                        f"{LETTER[ax]}{t:.3f} {UNIT[ax]} completed")
        return None

    # -- exchanges ---------------------------------------------------------------------------
    async def _command(self, line: str, timeout: float | None = None, stops: int | None = None,
                       hold_is_fault: bool = False) -> None:
        """Send one line; wait for its ok (DeviceTimeout) or error:N. With
        ``stops``, a stop() before or while waiting ends it with DeviceError."""
        async with self._cmd_lock:
            self._check()
            if stops is not None and stops != self.stop_count:
                raise DeviceError(self.name, f"{line!r} not sent: stopped by stop()")
            assert self._loop is not None
            reply = self._loop.create_future()
            self._reply = reply
            t = self.reply_timeout if timeout is None else timeout
            sent = time.monotonic()
            self._write(line.encode("ascii") + b"\n")

            def done() -> bool:
                if hold_is_fault and self._status is not None and self._status_at > sent \
                        and self._status.state == "Hold" and stops == self.stop_count:
                    self._set_fault(DeviceFault(self.name, "feed hold nobody here asked for "
                                                           "(hold button or controller watchdog)"))
                return reply.done()
            try:
                await self._wait(done, t, f"reply to {line!r}", stops=stops)
                reply.result()
            except DeviceTimeout:
                raise DeviceTimeout(self.name, f"no reply to {line!r} within {t} s") from None
            finally:
                self._reply = None
                if reply.done() and not reply.cancelled():
                    reply.exception()            # retrieved: no 'never retrieved' warning

    async def _lines(self, command: str) -> list[str]:
        """Send a ``$`` query; the push lines it printed before its ok."""
        self._collect = []
        try:
            await self._command(command)
            return self._collect
        finally:
            self._collect = None

    async def _poll(self) -> None:
        """``?`` every ``poll`` s (every STOP_POLL s while a stop waits for the
        hold); the silence watch runs every STOP_POLL s and does not count a
        stall of this event loop as the controller's silence."""
        last = woke = time.monotonic() - self.poll
        while True:
            now = time.monotonic()
            if now - woke > 4 * STOP_POLL:
                # the host's own event loop stalled (not the controller): reports
                # may wait in the loop's queue; restart the silence clock
                self._quiet_from = now
            woke = now
            period = STOP_POLL if now < self._fast_until else self.poll
            if now - last >= period:
                with contextlib.suppress(DeviceError):
                    self._write(b"?")
                    self.polls_sent += 1
                last = now
            if self._state in (HealthState.OK, HealthState.DEGRADED) and not self._homing:
                silent = now - max(self._status_at, self._quiet_from)
                if silent > self.lost_after:
                    self._on_lost(f"no status report for {silent * 1e3:.0f} ms "
                                  f"(limit {self.lost_after * 1e3:.0f} ms)")
            await asyncio.sleep(STOP_POLL)

    def _check(self) -> None:
        if self._fault is not None:
            raise type(self._fault)(self._fault.device, self._fault.message)

    async def _wait(self, pred, timeout: float, what: str, stops: int | None = None) -> None:
        def check() -> None:
            self._check()
            if stops is not None and stops != self.stop_count:
                raise DeviceError(self.name, f"{what}: stopped by stop()")

        await self._changes.until(pred, timeout, device=self.name, what=what, check=check)

    async def _fresh_status(self, timeout: float) -> Status:
        t0 = time.monotonic()
        await self._wait(lambda: self._status_at > t0, timeout, "status report")
        assert self._status is not None
        return self._status

    # -- coordinates -----------------------------------------------------------------------------
    def _pose_of(self, machine: tuple[float, ...]) -> Pose:
        v = {ax: self.origin[ax] + self.sign[ax] * m / SCALE[ax]
             for ax, m in zip(self.axes, machine, strict=False)}
        return Pose(v["x"], v["y"], v["z"], v.get("yaw", self.fixed_yaw))

    def _machine_of(self, pose: Pose) -> tuple[float, ...]:
        """Machine target in wire units, rounded as sent; DeviceRefused naming
        ``gantry.<axis>`` if outside the controller's machine space."""
        g = dict(zip(("x", "y", "z", "yaw"), pose.as_tuple(), strict=True))
        out = []
        for ax in self.axes:
            m = round(self.sign[ax] * (g[ax] - self.origin[ax]) * SCALE[ax], 3) + 0.0
            lo, hi = self.machine_space[ax]
            if not lo <= m <= hi:
                i = self.axes.index(ax)
                raise DeviceRefused(
                    f"{self.name}.{ax}",
                    f"target {ax}={g[ax]:.4g} {'rad' if ax == 'yaw' else 'm'} is machine "
                    f"{LETTER[ax]}{m:.3f} {UNIT[ax]}, outside the controller's machine space "
                    f"[{lo:.3f}, {hi:.3f}] {UNIT[ax]} ($13{i}={self.settings.get(130 + i)})")
            out.append(m)
        return tuple(out)

    def _feed(self, target: tuple[float, ...], speed: float,
              here: tuple[float, ...] | None = None) -> float:
        """Path feed (mm/min) for a straight line to ``target`` (from ``here``,
        default where the machine is): ``speed`` x the fastest rate no axis
        exceeds (our limits and the controller's $11x)."""
        here = here or self._machine_now() or target
        delta = [t - h for t, h in zip(target, here, strict=False)]
        length = math.sqrt(sum(d * d for d in delta))
        vmax = [min(self.limits.axis(ax)[0] * SCALE[ax] * 60.0, self.settings[110 + i])
                for i, ax in enumerate(self.axes)]
        if length < 1e-6:
            return speed * min(vmax)
        return speed * min(v * length / abs(d) for v, d in zip(vmax, delta, strict=True) if d)

    def _machine_now(self) -> tuple[float, ...] | None:
        if self._reached is not None:
            return self._reached[0]
        return self._machine

    def _decel_bound(self) -> float:
        """Worst-case hold time (s): a line's deceleration takes at most
        max over axes of (max rate / acceleration); plus ``stop_margin``."""
        worst = 0.0
        for i, _ax in enumerate(self.axes):
            rate, acc = self.settings.get(110 + i), self.settings.get(120 + i)
            if rate and acc:
                worst = max(worst, rate / 60.0 / acc)
        return (worst or 1.0) + self.stop_margin

    # -- Gantry -----------------------------------------------------------------------------
    async def connect(self, timeout: float = 10.0) -> None:
        """Open the port (tolerating a DTR reset), read and check the controller's
        settings (retry with backoff; a refusal is not retried)."""
        await self._connect(timeout, reset_first=False)

    async def _connect(self, timeout: float, reset_first: bool) -> None:
        self._loop = asyncio.get_running_loop()
        deadline = self._loop.time() + timeout
        while True:
            try:
                await self._connect_once(reset_first)
                self._backoff.reset()
                return
            except DeviceRefused as e:
                self._state, self._detail = HealthState.FAULT, str(e)
                raise
            except DeviceError as e:
                self._backoff.failed()
                if isinstance(e, DeviceLost):
                    await self._close_port()
                self._state, self._detail = HealthState.FAULT, str(e)
                wait = self._backoff.delay()
                if self._loop.time() + wait > deadline:
                    raise
                log.warning("gantry connect failed (%s); retry in %.2f s", e, wait)
                await asyncio.sleep(wait)
                reset_first = False

    async def _connect_once(self, reset_first: bool) -> None:
        assert self._loop is not None
        self._state, self._detail, self._fault = HealthState.CONNECTING, "connecting", None
        self._homing = False
        self._expect_banner = 0
        fresh = self._ser is None
        t0 = time.monotonic()
        if fresh:
            try:
                self._ser = await self._loop.run_in_executor(None, self._open_port)
            except (serial.SerialException, OSError, ValueError) as e:
                raise DeviceLost(self.name, f"cannot open {self.port}: {e}") from e
            self._reading.set()
            self._reader = threading.Thread(target=self._read_loop, args=(self._ser, self._loop),
                                            name="grbl-reader", daemon=True)
            self._reader.start()
        if self._poller is None or self._poller.done():
            self._poller = asyncio.create_task(self._poll(), name="grbl-poll")
        if reset_first:
            await self._reset_and_wait(1.0)
        else:
            wait = self.boot_wait if fresh else 2.0 * self.poll + 0.1
            with contextlib.suppress(DeviceTimeout):
                await self._wait(lambda: max(self._banner_at, self._status_at) > t0, wait,
                                 "banner or status report")
            if max(self._banner_at, self._status_at) <= t0:
                await self._reset_and_wait(1.0)
        st = await self._fresh_status(2.5)
        if st.state in ("Run", "Jog", "Hold", "Home"):
            log.warning("gantry: controller in %s at connect: hold and reset", st.state)
            await self._halt()
            self._check()
            st = await self._fresh_status(2.5)
        info = await self._lines("$I")
        self.settings = parse_settings(await self._lines("$$"))
        self._check_controller(info, len(st.pos))
        self.planner_blocks, self.rx_buffer = parse_options(info) or (15, 128)
        dev = self.settings.get(11)
        if dev is not None and dev <= 0.0:
            log.warning("gantry: $11=%s: junction deviation 0, every corner of a queued "
                        "path is an exact stop", dev)
        else:
            log.info("gantry: junction deviation $11=%s mm (blends a queued path's corners)",
                     dev)
        if st.state == "Alarm":
            if self._homed and self._alarm not in LOST_POSITION:
                await self._command("$X")     # ALARM:2 keeps the position (interface.md)
            else:
                self._homed = False
        if self._homed:
            await self._command("G21")
            await self._command("G90")
        self._alarm = None
        self._quiet_from = time.monotonic()
        self._state, self._detail = HealthState.OK, f"{self.port} ({self.firmware}, {st.state})"

    async def _reset_and_wait(self, timeout: float) -> None:
        t0 = time.monotonic()
        self._soft_reset()
        try:
            await self._wait(lambda: self._banner_at > t0, timeout, "banner")
        except DeviceTimeout:
            raise DeviceLost(self.name, f"no GRBL banner on {self.port} within "
                                        f"{timeout} s of a soft reset") from None

    def _check_controller(self, info: list[str], reported_axes: int) -> None:
        """Refuse a controller the driver cannot run (DeviceRefused naming what)."""
        s = self.settings
        ver = next((ln for ln in info if ln.startswith("[VER:")), "")
        self.firmware = self.firmware or ver
        letters = axes_of(info) or "XYZA"[:max(3, reported_axes)]
        hal = axes_of(info) is not None or self.firmware.startswith("GrblHAL")
        for ax in self.axes:
            if LETTER[ax] not in letters:
                raise DeviceRefused(
                    f"{self.name}.{ax}",
                    f"controller {self.firmware!r} has {len(letters)} axes ({letters}); "
                    f"{ax} needs an {LETTER[ax]} axis: use a 4-axis controller (grblHAL) or "
                    "axes='xyz' with a fixed gripper yaw (docs/protocols/serial-gantry.md)")
        missing = [k for k in (10, 13, 22, 23) if k not in s]
        missing += [110 + i for i in range(len(self.axes)) if 110 + i not in s]
        missing += [120 + i for i in range(len(self.axes)) if 120 + i not in s]
        missing += [130 + i for i in range(len(self.axes)) if 130 + i not in s]
        if missing:
            raise DeviceRefused(self.name, f"controller did not report ${missing[0]} in '$$'")
        if int(s[13]):
            raise DeviceRefused(self.name, "$13=1 reports inches: set $13=0")
        if not int(s[22]) & 1:
            raise DeviceRefused(self.name, "$22 homing is disabled: the driver needs homing "
                                           "(set $22=1; grblHAL: bit 0)")
        if hal and int(s[22]) & 8:
            raise DeviceRefused(self.name, "$22 bit 3 (homing force set origin) moves machine "
                                           "zero off the homed corner: clear it")
        if hal:
            cycles = 0
            for k in (44, 45, 46, 47):
                cycles |= int(s.get(k, 0))
            for i, ax in enumerate(self.axes):
                if not cycles >> i & 1:
                    raise DeviceRefused(f"{self.name}.{ax}",
                                        f"axis {LETTER[ax]} is in no homing cycle ($44-$47)")
        if not int(s[20]):
            log.warning("gantry: $20=0: the controller's soft limits are off; the driver "
                        "still checks every target against machine space")
        self.machine_space = {ax: (-s[130 + i], 0.0) for i, ax in enumerate(self.axes)}
        for i, ax in enumerate(self.axes):
            ends = sorted(self.origin[ax] + self.sign[ax] * m / SCALE[ax]
                          for m in self.machine_space[ax])
            lo, hi = getattr(self.travel, ax)
            if lo < ends[0] - 1e-9 or hi > ends[1] + 1e-9:
                log.warning("gantry.%s: software travel [%.4g, %.4g] reaches past the "
                            "controller's machine space [%.4g, %.4g] ($13%d): such targets "
                            "are refused", ax, lo, hi, ends[0], ends[1], i)

    async def reset(self, timeout: float = 10.0) -> None:
        """Clear a fault: soft-reset first only after a critical alarm (1, 2)
        or an unasked hold, else reconnect without a reset."""
        critical = self._alarm in CRITICAL or (
            self._fault is not None and "feed hold" in self._fault.message)
        self._fault = None
        await self._connect(timeout, reset_first=critical)

    async def _home(self, timeout: float) -> None:
        self._ready()
        stops = self.stop_count
        self._homed = False
        self._homing = True
        self._reached = None
        try:
            await self._command("$H", timeout=timeout, stops=stops)
        except BaseException:
            # whatever ends the wait while homing (a timeout, a stop, a cancelled
            # task): GRBL ignores a feed hold during the cycle; only a soft reset
            # ends it (ALARM:6, the homing is lost)
            if self._homing:
                with contextlib.suppress(DeviceError):
                    self._soft_reset()
            raise
        finally:
            self._homing = False
            self._quiet_from = time.monotonic()
        await self._command("G21", stops=stops)
        await self._command("G90", stops=stops)
        self._homed = True
        self._detail = f"{self.port} ({self.firmware}, homed)"

    def _ready(self) -> None:
        self._check()
        if self._state not in (HealthState.OK, HealthState.DEGRADED):
            raise DeviceLost(self.name, f"not connected ({self._detail})")

    def check_target(self, pose: Pose) -> None:
        """The base checks, then this controller's own: a 3-axis gantry's fixed yaw
        and the machine space read at connect (so ``reachable`` knows them too and a
        target the controller would refuse is never sent)."""
        super().check_target(pose)
        if "yaw" not in self.axes and abs(pose.yaw - self.fixed_yaw) > self.yaw_tolerance:
            raise DeviceRefused(f"{self.name}.yaw", f"target yaw={pose.yaw:.4g} rad: this "
                                                    f"3-axis gantry's yaw is fixed at "
                                                    f"{self.fixed_yaw:.4g} rad")
        if self.machine_space:
            self._machine_of(pose)

    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        self._ready()
        target = self._machine_of(pose)
        stops = self.stop_count
        feed = self._feed(target, speed)
        words = "".join(f"{LETTER[ax]}{m:.3f}" for ax, m in zip(self.axes, target, strict=True))
        t0 = time.monotonic()
        self._reached = None
        await self._command(f"G53G1{words}F{max(1.0, feed):.0f}", stops=stops)
        left = max(0.1, timeout - (time.monotonic() - t0))
        try:
            await self._command("G4P0.01", timeout=left, stops=stops, hold_is_fault=True)
        except DeviceTimeout:
            await self._halt()
            raise DeviceTimeout(self.name, f"move to {pose}: not done within {timeout} s") \
                from None
        self._reached = (target, time.monotonic())
        return self._pose_of(target)

    async def _queue(self, waypoints, speed: float, timeout: float, stops: int) -> Motion:
        """Stream the path with character counting: one ``G53 G1`` per waypoint at
        the scaled feed, a waypoint with ``blend`` 0 followed by a ``G4`` dwell (an
        exact stop: the controller empties its planner there), a final dwell
        whose ok says the path is done. GRBL has no zone: its look-ahead passes
        every other junction on the exact line through the waypoint at the speed
        the controller's junction deviation ``$11`` allows (a machine setting;
        0 stops at every corner), so a blended waypoint is passed, not rounded.
        At most ``rx_buffer`` - 1 bytes are unanswered (interface.md's stream.py);
        each ok/error frees its line. ``arrivals``: ``grbl_plan.predict`` (a model
        of the look-ahead over the whole path, from rest). A waypoint counts as
        reached when a status report puts the machine on it or on a later line
        and off its own (``grbl_plan.passed``), a stopped one when its dwell is
        answered, the last when the final dwell is. Each waypoint not reached
        ``timeout`` s after its predicted arrival halts the path
        (DeviceTimeout); an error:N on a streamed line halts it (DeviceFault
        naming the line and the code); ``stop()``/``halt()`` (feed hold, then a
        soft reset that flushes planner and RX buffer) end it with DeviceError."""
        self._ready()
        if stops != self.stop_count:
            raise DeviceError(self.name, f"path stopped before it began ({self.latch.reason})")
        here = self._machine_now()
        if here is None:
            raise DeviceLost(self.name, "no status report yet")
        lines, targets, arrivals = self._stream_plan(here, waypoints, speed)
        motion = Motion(tuple(w.pose for w in waypoints), tuple(arrivals))
        tol = [(self.yaw_tolerance if ax == "yaw" else self.tolerance) * SCALE[ax]
               for ax in self.axes]
        return motion.start(self._stream_path(motion, lines, here, targets, tol, timeout,
                                              stops))

    def predict(self, start: Pose, waypoints, speed: float = 1.0) -> tuple[float, ...]:
        """Arrival times as ``queue`` predicts them: the look-ahead model
        (``grbl_plan.predict``) over the lines it would stream from ``start``."""
        from drivers.gantry.path import Waypoint

        wps = [w if isinstance(w, Waypoint) else Waypoint(w) for w in waypoints]
        return tuple(self._stream_plan(self._machine_of(start), wps, speed)[2])

    def _stream_plan(self, here, waypoints, speed: float):
        """(lines, machine targets, predicted arrivals) of a path from machine
        position ``here``."""
        targets = [self._machine_of(w.pose) for w in waypoints]
        lines: list[tuple[str, int | None]] = []
        feeds, at = [], here
        for i, (w, target) in enumerate(zip(waypoints, targets, strict=True)):
            feed = max(1.0, self._feed(target, speed, at))
            feeds.append(feed)
            words = "".join(f"{LETTER[ax]}{m:.3f}"
                            for ax, m in zip(self.axes, target, strict=True))
            lines.append((f"G53G1{words}F{feed:.0f}", i))
            if w.blend <= 0.0 and i < len(waypoints) - 1:
                lines.append((SYNC, i))
            at = target
        lines.append((SYNC, len(waypoints) - 1))
        n = len(self.axes)
        stops_at = [w.blend <= 0.0 for w in waypoints]
        arrivals = grbl_plan.predict(
            here, targets, feeds, stops_at, [self.settings[110 + i] for i in range(n)],
            [self.settings[120 + i] for i in range(n)], float(self.settings.get(11, 0.0)),
            dwell=0.01)
        return lines, targets, arrivals

    async def _stream_path(self, motion: Motion, lines: list[tuple[str, int | None]],
                           here: tuple[float, ...], targets: list[tuple[float, ...]],
                           tol: list[float], timeout: float, stops: int) -> None:
        async with self._cmd_lock:
            self._check()
            if stops != self.stop_count:
                raise DeviceError(self.name, f"path not sent: stopped ({self.latch.reason})")
            st = _Stream(lines)
            window = self.rx_buffer - 1
            self._reached = None
            self._stream = st
            t0 = time.monotonic()
            cursor = 0
            reports = self.reports
            try:
                while True:
                    self._check()
                    if stops != self.stop_count:
                        raise DeviceError(self.name, f"path stopped ({self.latch.reason})")
                    while st.sent < len(lines):          # character counting
                        data = lines[st.sent][0].encode("ascii") + b"\n"
                        if sum(st.in_flight) + len(data) > window:
                            break
                        self._write(data)
                        st.in_flight.append(len(data))
                        st.sent += 1
                        self.rx_high = max(self.rx_high, sum(st.in_flight))
                    if st.error is not None:
                        k, code = st.error
                        text, wp = lines[k]
                        await self._halt()
                        raise DeviceFault(self.name, f"streamed line {k + 1} {text!r} "
                                                     f"(waypoint {wp}): error:{code} "
                                                     f"{ERRORS.get(code, 'unknown error')}")
                    done = st.replies == len(lines)
                    # a dwell answered: its waypoint and all before it are reached
                    for k in range(st.replies):
                        text, wp = lines[k]
                        if text == SYNC and wp is not None:
                            cursor = max(cursor, wp + 1)
                    if self.reports != reports and self._machine is not None and \
                            self._status_at > t0:
                        reports = self.reports
                        if self._status is not None and self._status.state == "Hold":
                            self._set_fault(DeviceFault(
                                self.name, "feed hold nobody here asked for (hold button or "
                                           "controller watchdog) during a path"))
                            continue
                        cursor = max(cursor, grbl_plan.passed(self._machine, here, targets,
                                                              cursor, tol))
                    while len(motion.reached) < min(cursor, len(targets)):
                        motion.arrived(self._pose_of(targets[len(motion.reached)]))
                    if done:
                        self._reached = (targets[-1], time.monotonic())
                        return
                    i = len(motion.reached)
                    deadline = t0 + motion.arrivals[i] + timeout
                    left = deadline - time.monotonic()
                    if left <= 0:
                        await self._halt()
                        raise DeviceTimeout(
                            self.name, f"path waypoint {i} {motion.targets[i]}: not reached "
                                       f"within {motion.arrivals[i]:.2f} s + {timeout} s")
                    replies, reps = st.replies, self.reports
                    with contextlib.suppress(DeviceTimeout):
                        await self._wait(lambda n=replies, r=reps: st.replies != n
                                         or self.reports != r or stops != self.stop_count,
                                         left, "path")
            except asyncio.CancelledError:
                if stops == self.stop_count and st.replies < len(lines):
                    await self._halt()         # nothing runs on unwatched
                raise
            finally:
                self._stream = None
                self._stale = len(st.in_flight) if self._banner_at <= t0 else 0

    async def _halt(self) -> None:
        """Feed hold; once ``Hold:0`` (or after the deceleration bound; twice
        the bound while reports still say ``Hold:1``) a soft reset flushes the
        planner. During homing: the reset at once (ALARM:6)."""
        self._wake()
        if self._ser is None:
            return
        with contextlib.suppress(DeviceError):
            if not self._homing:
                self._write(b"!")
                t0 = time.monotonic()
                bound = self._decel_bound()
                self._fast_until = t0 + bound
                def held() -> bool:
                    st = self._status
                    return self._status_at > t0 and st is not None and (
                        st.state in ("Idle", "Alarm") or (st.state == "Hold" and st.sub == 0))
                with contextlib.suppress(DeviceError):
                    await self._changes.until(held, bound, device=self.name, what="feed hold")
                st = self._status
                if not held() and self._status_at > t0 and st is not None and \
                        st.state == "Hold":
                    # still decelerating (Hold:1) when the bound ran out: this host
                    # was late, not the controller; allow the bound once more
                    self._fast_until = time.monotonic() + bound
                    with contextlib.suppress(DeviceError):
                        await self._changes.until(held, bound, device=self.name,
                                                  what="feed hold")
                self._fast_until = 0.0
            t1 = time.monotonic()
            self._soft_reset()
            self._reached = None
            await self._changes.until(lambda: self._banner_at > t1, 0.5, device=self.name,
                                      what="banner after the stop's soft reset")
            self._quiet_from = time.monotonic()

    async def pose(self) -> Pose:
        self._check()
        machine = self._machine_now()
        if machine is None:
            raise DeviceLost(self.name, "no status report yet")
        return self._pose_of(machine)

    @property
    def homed(self) -> bool:
        return self._homed

    def health(self) -> Health:
        return Health(self._state, self._detail)

    async def _close_port(self) -> None:
        self._reading.clear()
        if self._reader is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._reader.join, 1.0)
            self._reader = None
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
            self._ser = None

    async def close(self) -> None:
        if self._poller is not None:
            self._poller.cancel()
            with contextlib.suppress(BaseException):
                await self._poller
            self._poller = None
        await self._close_port()
        self._state, self._detail = HealthState.OFFLINE, "closed"
