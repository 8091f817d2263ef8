"""Gantry on a GRBL 1.1-style serial motion controller (G-code over pyserial).

Transport: ``serial.serial_for_url(port)`` (a device path or
``socket://host:port``) read by one reader thread that hands complete lines
to the event loop with ``call_soon_threadsafe``; writes are short and made
from the loop. Flow control: send-response, one line in flight, each
answered ``ok`` or ``error:N`` within ``reply_timeout`` (homing: its own
timeout). Units on the wire: mm, mm/min, A in degrees; here m, rad.

Status: a ``?`` is sent every ``poll`` s; each ``<State|MPos:..|FS:..>``
report refreshes the pose. No report for ``lost_after`` s (default
0.15 s) is ``DeviceLost("gantry")``; this poll is also the dead-man feed
for a controller with a watchdog (GRBL itself has none; see
docs/protocols/serial-gantry.md). ``ALARM:N`` is a ``DeviceFault`` with its
meaning; ``error:N`` a ``DeviceRefused`` (locked, out of travel) or
``DeviceFault``. Garbage and truncated reports are counted, logged and
skipped. ``stop()`` is feed hold, then a soft reset once held, which
flushes the planner and keeps the position.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import re
import threading
import time
from dataclasses import dataclass

import serial

from drivers.changes import Changes
from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.gantry.base import Gantry, MotionLimits, Pose, Travel
from drivers.health import Health, HealthState
from drivers.link import Backoff

log = logging.getLogger("drivers.gantry.grbl")

ERRORS = {
    1: "G-code words consist of a letter and a value; letter not found",
    2: "numeric value format is not valid or missing",
    3: "'$' system command not recognised or supported",
    8: "'$' command only valid when idle",
    9: "G-code locked out during alarm or jog state (home or unlock first)",
    15: "jog target exceeds machine travel",
    20: "unsupported or invalid G-code command",
    22: "feed rate has not yet been set or is undefined",
}
REFUSALS = {8, 9, 15}
ALARMS = {
    1: "hard limit triggered; position lost, re-home",
    2: "soft limit: motion target exceeds machine travel",
    3: "reset while in motion; position lost, re-home",
    4: "probe fail: not in expected initial state",
    5: "probe fail: did not contact",
    6: "homing fail: reset during homing",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: could not clear limit switch",
    9: "homing fail: could not find limit switch",
}
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
_STATUS = re.compile(r"^<([A-Za-z]+)(?::(\d))?\|MPos:(-?[\d.]+),(-?[\d.]+),(-?[\d.]+)"
                     r"(?:,(-?[\d.]+))?(?:\|[^<>]*)?>$")
RAD = 57.29577951308232


@dataclass(frozen=True)
class Status:
    """One parsed status report (SI units)."""

    state: str
    sub: int | None
    pose: Pose


def parse_status(line: str) -> Status | None:
    """``<Idle|MPos:1.000,2.000,3.000,90.000|FS:0,0>`` -> Status; None if malformed."""
    m = _STATUS.match(line.strip())
    if not m or m.group(1) not in STATES:
        return None
    try:
        x, y, z = (float(m.group(i)) / 1000.0 for i in (3, 4, 5))
        a = float(m.group(6)) / RAD if m.group(6) is not None else 0.0
    except ValueError:
        return None
    return Status(m.group(1), int(m.group(2)) if m.group(2) else None, Pose(x, y, z, a))


class GrblGantry(Gantry):
    def __init__(self, port: str, baudrate: int = 115200, limits: MotionLimits | None = None,
                 travel: Travel | dict | None = None,
                 poll: float = 0.04, lost_after: float = 0.15, reply_timeout: float = 0.5,
                 tolerance: float = 2e-5, yaw_tolerance: float = 1e-4,
                 name: str = "gantry") -> None:
        self.name, self.port, self.baudrate = name, port, baudrate
        self.limits = limits or MotionLimits()
        self.travel = Travel.of(travel) or Travel()
        self.poll, self.lost_after, self.reply_timeout = poll, lost_after, reply_timeout
        self.tolerance, self.yaw_tolerance = tolerance, yaw_tolerance
        self.bad_lines = 0
        self._ser: serial.SerialBase | None = None
        self._reader: threading.Thread | None = None
        self._reading = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reply: asyncio.Future | None = None
        self._cmd_lock = asyncio.Lock()
        self._status: Status | None = None
        self._status_at = 0.0
        self._changes = Changes()
        self._fault: DeviceError | None = None
        self._state, self._detail = HealthState.OFFLINE, "not connected"
        self._homed = False
        self._banner = asyncio.Event()
        self._poller: asyncio.Task | None = None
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

    # -- incoming ------------------------------------------------------------------------
    def _wake(self) -> None:
        self._changes.wake()

    def _set_fault(self, err: DeviceError) -> None:
        if self._fault is None:
            log.error("%s", err)
            self._fault = err
            self._state, self._detail = HealthState.FAULT, str(err)
        if self._reply is not None and not self._reply.done():
            self._reply.set_exception(type(err)(err.device, err.message))
        self._wake()

    def _on_lost(self, why: str) -> None:
        self._set_fault(DeviceLost(self.name, why))

    def _on_line(self, line: str) -> None:
        if line.startswith("<"):
            st = parse_status(line)
            if st is None:
                self._bad(line)
                return
            self._status, self._status_at = st, time.monotonic()
            self._wake()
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
            code = int(line[6:])
            if code in (1, 3, 6, 7, 8, 9):
                self._homed = False
            self._set_fault(DeviceFault(self.name, f"ALARM:{code} {ALARMS.get(code, 'alarm')}"))
        elif line.startswith("Grbl "):
            self._banner.set()
            log.info("gantry: controller banner %r", line)
        elif line.startswith("[") and line.endswith("]"):
            log.info("gantry: %s", line)
        else:
            self._bad(line)

    def _bad(self, line: str) -> None:
        self.bad_lines += 1
        log.warning("gantry: unexpected line skipped: %r", line[:80])

    # -- exchanges ---------------------------------------------------------------------------
    async def _command(self, line: str, timeout: float | None = None) -> None:
        """Send one line; wait for its ok (DeviceTimeout) or error:N."""
        async with self._cmd_lock:
            self._check()
            assert self._loop is not None
            self._reply = self._loop.create_future()
            self._write(line.encode("ascii") + b"\n")
            t = self.reply_timeout if timeout is None else timeout
            try:
                await asyncio.wait_for(asyncio.shield(self._reply), t)
            except TimeoutError:
                raise DeviceTimeout(self.name, f"no reply to {line!r} within {t} s") from None
            finally:
                self._reply = None

    async def _poll(self) -> None:
        while True:
            with contextlib.suppress(DeviceError):
                self._write(b"?")
            await asyncio.sleep(self.poll)
            if self._state in (HealthState.OK, HealthState.DEGRADED):
                silent = time.monotonic() - self._status_at
                if silent > self.lost_after:
                    self._on_lost(f"no status report for {silent * 1e3:.0f} ms "
                                  f"(limit {self.lost_after * 1e3:.0f} ms)")

    def _check(self) -> None:
        if self._fault is not None:
            raise type(self._fault)(self._fault.device, self._fault.message)

    async def _wait(self, pred, timeout: float, what: str, stops: int | None = None) -> None:
        def check() -> None:
            self._check()
            if stops is not None and stops != self.stop_count:
                raise DeviceError(self.name, f"{what}: stopped by stop()")

        await self._changes.until(pred, timeout, device=self.name, what=what, check=check)

    async def _fresh_status(self, timeout: float = 0.5) -> Status:
        t0 = time.monotonic()
        await self._wait(lambda: self._status_at > t0, timeout, "status report")
        assert self._status is not None
        return self._status

    # -- Gantry -----------------------------------------------------------------------------
    async def connect(self, timeout: float = 5.0) -> None:
        """Open the port, soft-reset to a known state, read the status (retry with backoff)."""
        self._loop = asyncio.get_running_loop()
        deadline = self._loop.time() + timeout
        while True:
            try:
                await self._connect_once()
                self._backoff.reset()
                return
            except DeviceError as e:
                self._backoff.failed()
                await self._close_port()
                self._state, self._detail = HealthState.FAULT, str(e)
                wait = self._backoff.delay()
                if self._loop.time() + wait > deadline:
                    raise
                log.warning("gantry connect failed (%s); retry in %.2f s", e, wait)
                await asyncio.sleep(wait)

    async def _connect_once(self) -> None:
        assert self._loop is not None
        self._state, self._detail, self._fault = HealthState.CONNECTING, "connecting", None
        if self._ser is None:
            try:
                self._ser = await self._loop.run_in_executor(None, self._open_port)
            except (serial.SerialException, OSError, ValueError) as e:
                raise DeviceLost(self.name, f"cannot open {self.port}: {e}") from e
            self._reading.set()
            self._reader = threading.Thread(target=self._read_loop, args=(self._ser, self._loop),
                                            name="grbl-reader", daemon=True)
            self._reader.start()
        self._banner.clear()
        self._write(b"\x18")
        try:
            await asyncio.wait_for(self._banner.wait(), 1.0)
        except TimeoutError:
            raise DeviceLost(self.name, f"no GRBL banner on {self.port} within 1 s") from None
        self._status_at = 0.0
        if self._poller is None or self._poller.done():
            self._poller = asyncio.create_task(self._poll(), name="grbl-poll")
        st = await self._fresh_status()
        self._homed = self._homed and st.state != "Alarm"
        with contextlib.suppress(DeviceRefused):   # locked in alarm until homed
            await self._command("G21")
            await self._command("G90")
        self._state, self._detail = HealthState.OK, f"{self.port} ({st.state})"

    async def reset(self, timeout: float = 5.0) -> None:
        """Clear a fault by reconnecting (soft reset); re-home if the alarm lost position."""
        self._fault = None
        await self.connect(timeout)

    async def _home(self, timeout: float) -> None:
        self._ready()
        self._homed = False
        await self._command("$H", timeout=timeout)
        await self._command("G21")
        await self._command("G90")
        self._homed = True

    def _ready(self) -> None:
        self._check()
        if self._state not in (HealthState.OK, HealthState.DEGRADED):
            raise DeviceLost(self.name, f"not connected ({self._detail})")

    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        self._ready()
        stops = self.stop_count
        feed = speed * self.limits.v_xy * 60000.0
        line = (f"G1X{pose.x * 1000:.3f}Y{pose.y * 1000:.3f}Z{pose.z * 1000:.3f}"
                f"A{pose.yaw * RAD:.3f}F{feed:.0f}")
        t0 = time.monotonic()
        await self._command(line)

        def arrived() -> bool:
            st = self._status
            if st is None or self._status_at <= t0:
                return False
            if st.state == "Hold" and stops == self.stop_count:
                raise DeviceFault(self.name, "feed hold (controller watchdog or hold button)")
            tol = (self.tolerance,) * 3 + (self.yaw_tolerance,)
            near = all(abs(a - b) <= t for a, b, t in zip(st.pose.as_tuple(), pose.as_tuple(), tol))
            return st.state == "Idle" and near
        try:
            await self._wait(arrived, timeout, f"move to {pose}", stops=stops)
        except DeviceTimeout:
            await self._halt()
            raise
        return self._status.pose

    async def _halt(self) -> None:
        """Feed hold; once held (or after 0.5 s) a soft reset flushes the planner."""
        self._wake()
        if self._ser is None:
            return
        with contextlib.suppress(DeviceError):
            self._write(b"!")
            t0 = time.monotonic()
            with contextlib.suppress(DeviceError):
                await self._wait(lambda: self._status_at > t0 and self._status.state in
                                 ("Idle", "Hold", "Alarm") and self._status.sub in (None, 0),
                                 0.5, "feed hold")
            self._write(b"\x18")

    async def pose(self) -> Pose:
        self._check()
        if self._status is None:
            raise DeviceLost(self.name, "no status report yet")
        return self._status.pose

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
