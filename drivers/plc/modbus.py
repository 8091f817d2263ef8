"""Cell PLC over Modbus TCP (pymodbus 3.8), register map version 2 in ``registers``.

The PLC runs a program that sees register values once per scan
(docs/protocols/plc.md). Every exchange has a timeout (``timeout`` s). A
failed exchange (timeout, refused or dropped connection, garbled reply)
closes the link and raises ``DeviceLost("plc", ...)``; the next call
reconnects, no sooner than the link's exponential backoff allows (until
then calls fail fast with ``DeviceLost``). Every (re)connection first
reads the map version (input register 13): another version, or none, is
``DeviceRefused``. Modbus exception replies raise ``DeviceFault``.

Belt commands wait for the PLC's answer: ``belt_run`` increments the
run-request counter and polls the status until the PLC has evaluated that
request, ``belt_halt`` until the belt is no longer latched, each within
``answer_scans`` scans of the PLC plus the exchange timeout
(``DeviceTimeout`` past that). A request the PLC refuses raises
``DeviceRefused`` naming the interlock (e-stop, light curtain, dead-man).

The PLC halts the belt by itself when the heartbeat register's value stops
changing (dead-man); ``heartbeat()`` writes it and the daemon calls it
every cycle.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.health import Health, HealthState
from drivers.link import Backoff, Link
from drivers.plc import registers as R
from drivers.plc.base import Plc

log = logging.getLogger("drivers.plc.modbus")


@dataclass(frozen=True)
class PlcStatus:
    """One read of the PLC's input registers, SI units."""

    belt_running: bool
    estop: bool
    light_curtain: bool
    deadman_tripped: bool
    belt_position_raw: int   # encoder counts, uint32
    chute_count: int
    gripper_opening: float   # m
    heartbeat_echo: int
    belt_speed: float        # m/s
    deadman: float           # s
    run_request_ack: int     # the last run_request value the PLC evaluated
    run_result: int          # registers.RUN_RESULTS code
    halt_cause: int          # registers.HALT_CAUSES code
    scan_time: float         # s, as the PLC reports it
    map_version: int


def parse_status(words: list[int]) -> PlcStatus:
    """Decode ``IR_COUNT`` input registers; ValueError on a short block."""
    if len(words) != R.IR_COUNT:
        raise ValueError(f"expected {R.IR_COUNT} input registers, got {len(words)}")
    st = words[R.STATUS.address]
    bits = R.STATUS_BITS
    return PlcStatus(
        belt_running=bool(st & bits["belt_running"]), estop=bool(st & bits["estop"]),
        light_curtain=bool(st & bits["light_curtain"]),
        deadman_tripped=bool(st & bits["deadman_tripped"]),
        belt_position_raw=R.u32(words, R.BELT_POSITION.address),
        chute_count=R.u32(words, R.CHUTE_COUNT.address),
        gripper_opening=words[R.GRIPPER_SENSOR.address] * R.GRIPPER_SENSOR.scale,
        heartbeat_echo=words[R.HEARTBEAT_ECHO.address],
        belt_speed=words[R.BELT_SPEED.address] * R.BELT_SPEED.scale,
        deadman=words[R.DEADMAN_MS.address] * R.DEADMAN_MS.scale,
        run_request_ack=words[R.RUN_REQUEST_ACK.address],
        run_result=words[R.RUN_RESULT.address],
        halt_cause=words[R.HALT_CAUSE.address],
        scan_time=words[R.SCAN_MS.address] * R.SCAN_MS.scale,
        map_version=words[R.MAP_VERSION_IR.address],
    )


def _result_text(code: int) -> str:
    return R.RUN_RESULTS.get(code, f"unknown run_result code {code}")


class ModbusPlc(Plc):
    """The cell PLC at ``host:port`` (unit id ``unit``).

    ``scan_time`` (s): the PLC's scan cycle as the integrator set it; the
    wait for an answer uses the larger of it and the scan time the PLC
    reports, times ``answer_scans``, plus ``timeout``. ``poll`` (s): the
    status poll period during that wait (default: half a scan).
    """

    def __init__(self, host: str, port: int = 502, unit: int = 1, timeout: float = 0.15,
                 max_belt_speed: float = 1.0, name: str = "plc",
                 backoff: Backoff | None = None, scan_time: float = 0.02,
                 answer_scans: int = 3, poll: float | None = None) -> None:
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        if not 0 < scan_time <= 1.0:
            raise ValueError(f"scan_time must be in (0, 1] s, got {scan_time}")
        if answer_scans < 2:
            raise ValueError(f"answer_scans must be >= 2 (a write waits up to one scan to be "
                             f"seen, one more to be answered), got {answer_scans}")
        self.name, self.host, self.port, self.unit = name, host, port, unit
        self.timeout, self.max_belt_speed = timeout, max_belt_speed
        self.scan_time, self.answer_scans, self.poll = scan_time, answer_scans, poll
        self.link = Link(name, backoff or Backoff(first=0.05, cap=2.0))
        self._client: AsyncModbusTcpClient | None = None
        self._lock = asyncio.Lock()
        self._hb = 0
        self._plc_scan = 0.0
        self._belt_raw: int | None = None
        self._belt_wraps = 0
        self._closed = False

    # -- link ----------------------------------------------------------------
    async def connect(self) -> None:
        """Connect, check the map version and read the status once; DeviceLost
        if the PLC is unreachable, DeviceRefused on another map version."""
        self._closed = False
        await self.status()

    async def _open(self) -> AsyncModbusTcpClient:
        wait = self.link.retry_in()
        if wait > 0:
            raise DeviceLost(self.name, f"offline ({self.link.detail}); retry in {wait:.2f} s")
        self.link.state = HealthState.CONNECTING
        client = AsyncModbusTcpClient(self.host, port=self.port, timeout=self.timeout,
                                      retries=0, reconnect_delay=0, name=self.name)
        try:
            ok = await asyncio.wait_for(client.connect(), self.timeout * 4)
        except (TimeoutError, OSError) as e:
            ok = False
            log.debug("plc connect error: %r", e)
        if not ok:
            client.close()
            msg = f"cannot connect to {self.host}:{self.port}"
            self.link.down(msg, HealthState.OFFLINE)
            raise DeviceLost(self.name, msg)
        try:
            await self._check_version(client)
        except DeviceError:
            client.close()
            raise
        log.info("plc connected to %s:%s (map version %d)", self.host, self.port,
                 R.MAP_VERSION)
        self._client = client
        return client

    async def _check_version(self, client: AsyncModbusTcpClient) -> None:
        """Read input register 13; refuse any map version but ours."""
        addr = R.MAP_VERSION_IR.address
        try:
            reply = await asyncio.wait_for(
                client.read_input_registers(addr, count=1, slave=self.unit), self.timeout)
        except TimeoutError:
            self.link.down(f"no reply to read map version within {self.timeout:.3f} s")
            raise DeviceLost(self.name, self.link.detail) from None
        except (ModbusException, OSError, ValueError, IndexError) as e:
            self.link.down(f"read map version failed: {e}")
            raise DeviceLost(self.name, self.link.detail) from e
        if reply.isError():
            code = getattr(reply, "exception_code", "?")
            msg = (f"register map version unreadable (input register {addr}: Modbus exception "
                   f"code {code}; a version 1 program has no such register); this driver "
                   f"needs map version {R.MAP_VERSION} (docs/protocols/plc.md)")
        elif reply.registers[0] != R.MAP_VERSION:
            msg = (f"register map version {reply.registers[0]} (input register {addr}); this "
                   f"driver needs map version {R.MAP_VERSION} (docs/protocols/plc.md)")
        else:
            return
        self.link.down(msg)
        raise DeviceRefused(self.name, msg)

    def _drop(self, why: str) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        self.link.down(why)
        log.warning("plc link down: %s", why)

    async def _exchange(self, what: str,
                        call: Callable[[AsyncModbusTcpClient], Awaitable[Any]],
                        guard: Callable[[], None] | None = None) -> Any:
        """One request/reply; ``guard()`` runs once the link is ours, just
        before the request is sent, and may refuse it by raising."""
        if self._closed:
            raise DeviceLost(self.name, "closed")
        async with self._lock:
            if guard is not None:
                guard()
            client = self._client or await self._open()
            try:
                reply = await asyncio.wait_for(call(client), self.timeout)
            except TimeoutError:
                self._drop(f"no reply to {what} within {self.timeout:.3f} s")
                raise DeviceLost(self.name, self.link.detail) from None
            except (ModbusException, OSError, ValueError, IndexError) as e:
                self._drop(f"{what} failed: {e}")
                raise DeviceLost(self.name, self.link.detail) from e
            if reply.isError():
                code = getattr(reply, "exception_code", "?")
                self.link.degraded(f"{what}: Modbus exception {code}")
                raise DeviceFault(self.name, f"{what}: Modbus exception code {code}")
            if self.link.state is not HealthState.DEGRADED:
                self.link.up(f"{self.host}:{self.port}")
            return reply

    # -- registers -----------------------------------------------------------
    async def status(self) -> PlcStatus:
        """Read all input registers in one exchange."""
        reply = await self._exchange(
            "read status",
            lambda c: c.read_input_registers(0, count=R.IR_COUNT, slave=self.unit))
        try:
            st = parse_status(list(reply.registers))
        except ValueError as e:
            self._drop(f"bad status reply: {e}")
            raise DeviceLost(self.name, self.link.detail) from e
        self._track_belt(st.belt_position_raw)
        self._plc_scan = st.scan_time
        return st

    def _track_belt(self, raw: int) -> None:
        if self._belt_raw is not None and raw < self._belt_raw - (1 << 31):
            self._belt_wraps += 1
        self._belt_raw = raw

    async def _write(self, what: str, address: int, values: list[int],
                     guard: Callable[[], None] | None = None) -> None:
        await self._exchange(
            what, lambda c: c.write_registers(address, values, slave=self.unit), guard)

    # -- belt ----------------------------------------------------------------
    @property
    def scan(self) -> float:
        """The PLC's scan cycle (s): the larger of ``scan_time`` and what it reports."""
        return max(self.scan_time, self._plc_scan)

    @property
    def answer_within(self) -> float:
        """The longest wait (s) for the PLC to answer a belt command."""
        return self.answer_scans * self.scan + self.timeout

    def _unless_stopped(self, stops: int, what: str) -> Callable[[], None]:
        def guard() -> None:
            if self.stop_count != stops or self.latch.latched:
                raise DeviceError(self.name, f"{what} ended by a stop "
                                             f"({self.latch.reason or 'stop'})")
        return guard

    async def _answer(self, done: Callable[[PlcStatus], bool], what: str,
                      guard: Callable[[], None] | None = None) -> PlcStatus:
        """Poll the status until ``done`` holds, within ``answer_within`` s."""
        loop = asyncio.get_running_loop()
        bound = self.answer_within
        deadline = loop.time() + bound
        while True:
            st = await self.status()
            if done(st):
                return st
            if guard is not None:
                guard()
            if loop.time() >= deadline:
                raise DeviceTimeout(
                    self.name, f"{what}: no answer from the PLC within {bound:.3f} s "
                               f"({self.answer_scans} scans of {self.scan:.3f} s + the "
                               f"{self.timeout:.3f} s exchange timeout)")
            await asyncio.sleep(self.poll or max(0.002, 0.5 * self.scan))

    async def _belt_run(self, speed: float) -> None:
        what = f"belt run at {speed} m/s"
        guard = self._unless_stopped(self.stop_count, what)
        st = await self.status()
        req = (st.run_request_ack + 1) & 0xFFFF     # differs from what the PLC last saw
        self._hb = (self._hb + 1) & 0xFFFF
        sp = round(speed / R.BELT_SPEED_SP.scale)
        await self._write("belt run", R.COMMAND.address, [R.CMD_RUN, sp, self._hb], guard)
        await self._write("belt run request", R.RUN_REQUEST.address, [req], guard)
        st = await self._answer(lambda s: s.run_request_ack == req, what, guard)
        if st.run_result != R.RESULT_LATCHED:
            raise DeviceRefused(self.name, f"{what} refused: {_result_text(st.run_result)}")
        if not st.belt_running:          # latched, then dropped before this read
            cause = R.HALT_CAUSES.get(st.halt_cause, f"halt cause {st.halt_cause}")
            raise DeviceRefused(self.name, f"{what} refused: latched, then halted by {cause}")

    async def belt_halt(self) -> None:
        """Clear the run enable bit and wait until the PLC has dropped the latch."""
        await self._write("belt halt", R.COMMAND.address, [0])
        await self._answer(lambda s: not s.belt_running, "belt halt")

    async def belt_position(self) -> float:
        st = await self.status()
        return (st.belt_position_raw + (self._belt_wraps << 32)) * R.BELT_POSITION.scale

    async def estop(self) -> bool:
        st = await self.status()
        return st.estop or st.light_curtain

    async def chute_count(self) -> int:
        return (await self.status()).chute_count

    async def heartbeat(self) -> None:
        self._hb = (self._hb + 1) & 0xFFFF
        await self._write("heartbeat", R.HEARTBEAT.address, [self._hb])

    # -- gripper on PLC outputs ---------------------------------------------
    async def set_gripper(self, opening: float) -> None:
        """Write the gripper opening command (m) for a gripper on PLC outputs
        (refused while this PLC link's stop is latched, as every motion request)."""
        self.latch.check(f"gripper command {opening} m")
        counts = round(opening / R.GRIPPER_CMD.scale)
        if not 0 <= counts <= 0xFFFF:
            raise ValueError(f"gripper opening {opening} m outside the register's 0..0.655 m")
        await self._write("gripper command", R.GRIPPER_CMD.address, [counts])

    async def gripper_opening(self) -> float:
        return (await self.status()).gripper_opening

    def health(self) -> Health:
        return self.link.health()

    async def close(self) -> None:
        self._closed = True
        if self._client is not None:
            self._client.close()
            self._client = None
        self.link.state, self.link.detail = HealthState.OFFLINE, "closed"


__all__ = ["DeviceError", "ModbusPlc", "PlcStatus", "parse_status"]
