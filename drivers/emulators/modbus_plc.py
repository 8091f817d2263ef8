"""A cell PLC on Modbus TCP, backed by a world (belt, e-stop, chute, gripper).

Runs a pymodbus TCP server on its own thread and event loop, serving the
register map of ``drivers.plc.registers``. The PLC logic, as on the real one:

- the belt runs at the speed set-point while the run request is latched;
  the latch is set by a write of the command register with the run bit,
  and only if the e-stop is clear and the heartbeat is fresh;
- dead-man: if the heartbeat register has not changed for ``deadman`` s,
  the latch drops (belt halts) and ``deadman_tripped`` is set until the
  host writes the command register again with a fresh heartbeat;
- an e-stop (or light curtain) drops the latch; after release the belt
  stays halted until the host asks again.

With ``drive_gripper`` the gripper command register moves the world's
gripper (a gripper hanging on PLC outputs); the sensor is always served.

Faults for tests: ``silent`` (requests get no reply), ``garble(n)`` (the
next n replies are corrupted), ``stop()`` / ``start()`` (the PLC goes away
and comes back on the same port).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

from pymodbus.datastore import ModbusServerContext
from pymodbus.datastore.context import ModbusBaseSlaveContext
from pymodbus.server import ModbusTcpServer

from drivers.emulators.backends import CellBackend
from drivers.plc import registers as R

log = logging.getLogger("drivers.emulators.modbus_plc")


class _PlcContext(ModbusBaseSlaveContext):
    """Holding and input registers; reads and writes go through the emulator."""

    def __init__(self, plc: ModbusPlcEmulator) -> None:
        self.plc = plc

    def reset(self) -> None:  # pragma: no cover - protocol stub
        pass

    def validate(self, fc_as_hex: int, address: int, count: int = 1) -> bool:
        n = R.IR_COUNT if self.decode(fc_as_hex) == "i" else R.HR_COUNT
        return self.decode(fc_as_hex) in "hi" and address >= 0 and address + count <= n

    def getValues(self, fc_as_hex: int, address: int, count: int = 1) -> list[int]:
        if self.decode(fc_as_hex) == "i":
            return self.plc.input_registers()[address:address + count]
        return list(self.plc.hr[address:address + count])

    def setValues(self, fc_as_hex: int, address: int, values) -> None:
        self.plc.write_holding(address, [int(v) for v in values])


class ModbusPlcEmulator:
    """PLC emulator; ``start()`` returns the TCP port it listens on."""

    def __init__(self, world: CellBackend, host: str = "127.0.0.1", port: int = 0,
                 deadman: float = 0.5, tick: float = 0.02, unit: int = 1,
                 drive_gripper: bool = True) -> None:
        self.world, self.host, self.port = world, host, port
        self.drive_gripper = drive_gripper
        self.deadman, self.tick, self.unit = deadman, tick, unit
        self.hr = [0] * R.HR_COUNT
        self.run_latched = False
        self.deadman_tripped = False
        self.light_curtain = False
        self.silent = False
        self._garble = 0
        self._hb_changed = -1e9
        self._mutex = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: ModbusTcpServer | None = None
        self._stopping: asyncio.Event | None = None

    # -- PLC logic -------------------------------------------------------
    def _hb_fresh(self, now: float) -> bool:
        return now - self._hb_changed < self.deadman

    def write_holding(self, address: int, values: list[int]) -> None:
        now = time.monotonic()
        with self._mutex:
            old_hb = self.hr[R.HEARTBEAT.address]
            self.hr[address:address + len(values)] = values
            if self.hr[R.HEARTBEAT.address] != old_hb:
                self._hb_changed = now
            if address <= R.COMMAND.address < address + len(values):
                run = bool(self.hr[R.COMMAND.address] & R.CMD_BELT_RUN)
                if self._hb_fresh(now):
                    self.deadman_tripped = False
                self.run_latched = (run and not self._estop() and not self.deadman_tripped
                                    and self._hb_fresh(now))
            if self.drive_gripper and address <= R.GRIPPER_CMD.address < address + len(values):
                with self.world.lock:
                    self.world.set_gripper_opening(
                        self.hr[R.GRIPPER_CMD.address] * R.GRIPPER_CMD.scale)
            self._apply()

    def _estop(self) -> bool:
        with self.world.lock:
            return bool(self.world.estop) or self.light_curtain

    def _apply(self) -> None:
        speed = self.hr[R.BELT_SPEED_SP.address] * R.BELT_SPEED_SP.scale
        with self.world.lock:
            try:
                self.world.set_belt_speed(speed if self.run_latched else 0.0)
            except ValueError as e:      # beyond the belt's drive: the PLC keeps it halted
                log.warning("belt speed set-point refused: %s", e)
                self.run_latched = False
                self.world.set_belt_speed(0.0)

    def _scan(self) -> None:
        """One PLC scan: e-stop and dead-man rules."""
        now = time.monotonic()
        with self._mutex:
            if self.run_latched and self._estop():
                self.run_latched = False
            if self.run_latched and not self._hb_fresh(now):
                self.run_latched = False
                self.deadman_tripped = True
            self._apply()

    def input_registers(self) -> list[int]:
        with self.world.lock:
            estop = bool(self.world.estop)
            pos = self.world.belt_position
            chute = int(self.world.chute_count)
            opening = self.world.gripper_opening()
        with self._mutex:
            status = ((R.STATUS_BITS["belt_running"] if self.run_latched else 0)
                      | (R.STATUS_BITS["estop"] if estop else 0)
                      | (R.STATUS_BITS["light_curtain"] if self.light_curtain else 0)
                      | (R.STATUS_BITS["deadman_tripped"] if self.deadman_tripped else 0))
            speed = self.hr[R.BELT_SPEED_SP.address] if self.run_latched else 0
            hb = self.hr[R.HEARTBEAT.address]
        return [status, *R.split_u32(round(pos / R.BELT_POSITION.scale)),
                *R.split_u32(chute), min(0xFFFF, round(opening / R.GRIPPER_SENSOR.scale)),
                hb, speed, round(self.deadman * 1000)]

    # -- faults ------------------------------------------------------------
    def garble(self, n: int = 1) -> None:
        """Corrupt the next ``n`` replies (truncated, bad length field)."""
        self._garble = n

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return b"" if self.silent else data
        if self._garble > 0:
            self._garble -= 1
            return b"\x00\x01\xff" + data[3:5]
        return data

    # -- server thread -----------------------------------------------------
    def start(self, timeout: float = 5.0) -> int:
        """Serve in a thread; returns the port (chosen by the OS if 0)."""
        ready = threading.Event()
        err: list[BaseException] = []

        def main() -> None:
            try:
                asyncio.run(self._serve(ready))
            except BaseException as e:
                err.append(e)
                ready.set()

        self._thread = threading.Thread(target=main, name="modbus-plc-emulator", daemon=True)
        self._thread.start()
        if not ready.wait(timeout) or err:
            raise RuntimeError(f"PLC emulator did not start: {err[0] if err else 'timeout'}")
        return self.port

    async def _serve(self, ready: threading.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        ctx = ModbusServerContext(slaves={self.unit: _PlcContext(self)}, single=False)
        self._server = ModbusTcpServer(ctx, address=(self.host, self.port),
                                       trace_packet=self._trace)
        await self._server.serve_forever(background=True)
        if self._server.transport is None:
            raise OSError(f"cannot listen on {self.host}:{self.port}")
        self.port = self._server.transport.sockets[0].getsockname()[1]
        ready.set()
        try:
            while not self._stopping.is_set():
                self._scan()
                try:
                    await asyncio.wait_for(self._stopping.wait(), self.tick)
                except TimeoutError:
                    pass
        finally:
            await self._server.shutdown()

    def stop(self) -> None:
        """Stop serving (connections drop); the state is kept for ``start()``."""
        if self._loop is not None and self._stopping is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join(5.0)
        self._thread = self._loop = self._server = None

    def __enter__(self) -> ModbusPlcEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
