"""Cell PLC over Modbus TCP (pymodbus 3.8), register map in ``registers``.

Every exchange has a timeout (``timeout`` s). A failed exchange (timeout,
refused or dropped connection, garbled reply) closes the link and raises
``DeviceLost("plc", ...)``; the next call reconnects, no sooner than the
link's exponential backoff allows (until then calls fail fast with
``DeviceLost``). Modbus exception replies raise ``DeviceFault``. A belt run
request the PLC does not latch (e-stop, light curtain, dead-man) raises
``DeviceRefused``.

The PLC halts the belt by itself when the heartbeat register stalls
(dead-man); ``heartbeat()`` writes it and the daemon calls it every cycle.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.errors import DeviceError, DeviceFault, DeviceLost, DeviceRefused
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
    )


class ModbusPlc(Plc):
    """The cell PLC at ``host:port`` (unit id ``unit``)."""

    def __init__(self, host: str, port: int = 502, unit: int = 1, timeout: float = 0.15,
                 max_belt_speed: float = 1.0, name: str = "plc",
                 backoff: Backoff | None = None) -> None:
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        self.name, self.host, self.port, self.unit = name, host, port, unit
        self.timeout, self.max_belt_speed = timeout, max_belt_speed
        self.link = Link(name, backoff or Backoff(first=0.05, cap=2.0))
        self._client: AsyncModbusTcpClient | None = None
        self._lock = asyncio.Lock()
        self._hb = 0
        self._belt_raw: int | None = None
        self._belt_wraps = 0
        self._closed = False

    # -- link ----------------------------------------------------------------
    async def connect(self) -> None:
        """Connect and read the status once; DeviceLost if the PLC is unreachable."""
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
        log.info("plc connected to %s:%s", self.host, self.port)
        self._client = client
        return client

    def _drop(self, why: str) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        self.link.down(why)
        log.warning("plc link down: %s", why)

    async def _exchange(self, what: str,
                        call: Callable[[AsyncModbusTcpClient], Awaitable[Any]]) -> Any:
        if self._closed:
            raise DeviceLost(self.name, "closed")
        async with self._lock:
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
        return st

    def _track_belt(self, raw: int) -> None:
        if self._belt_raw is not None and raw < self._belt_raw - (1 << 31):
            self._belt_wraps += 1
        self._belt_raw = raw

    async def _write(self, what: str, address: int, values: list[int]) -> None:
        await self._exchange(
            what, lambda c: c.write_registers(address, values, slave=self.unit))

    async def _belt_run(self, speed: float) -> None:
        self._hb = (self._hb + 1) & 0xFFFF
        sp = round(speed / R.BELT_SPEED_SP.scale)
        await self._write("belt run", R.COMMAND.address, [R.CMD_BELT_RUN, sp, self._hb])
        st = await self.status()
        if not st.belt_running:
            why = ("e-stop active" if st.estop else "light curtain open" if st.light_curtain
                   else "dead-man tripped" if st.deadman_tripped else "not latched")
            raise DeviceRefused(self.name, f"belt run at {speed} m/s refused: {why}")

    async def belt_halt(self) -> None:
        await self._write("belt halt", R.COMMAND.address, [0])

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

    async def set_gripper(self, opening: float) -> None:
        """Write the gripper opening command (m) for a gripper on PLC outputs."""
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
