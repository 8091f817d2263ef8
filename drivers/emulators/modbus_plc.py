"""The cell PLC on Modbus TCP: a model of its program, backed by a world.

Specifications followed:

- The register map and the PLC program are ours: docs/protocols/plc.md
  ("Register map", "PLC program", version 2) with ``drivers.plc.registers``.
  This module is that program, run the way a programmable controller runs
  one (the cyclic scan of IEC 61131-3 controllers): every ``scan_time`` s
  it takes an image of the holding registers' *values* and of its inputs
  (e-stop, light curtain), computes the run latch, the dead-man and the
  request answer from them, drives its outputs (belt speed, gripper) and
  publishes the input registers. A Modbus write changes register memory
  only: it takes effect at the next scan, and reads return what the last
  scan published.
- Modbus Application Protocol Specification V1.1b3 (modbus.org): function
  codes 03/04/06/16 (sections 6.3, 6.4, 6.6, 6.12) served by pymodbus;
  an address outside the map is exception 02 ILLEGAL DATA ADDRESS
  (section 7).

The scan, in order (docs/protocols/plc.md, "PLC program"):

1. heartbeat: a value different from last scan's restarts the dead-man
   timer and clears ``deadman_tripped``; unchanged for ``deadman`` s sets it;
2. the run latch drops on e-stop, light curtain, dead-man or a clear run
   enable bit (``halt_cause`` says which);
3. a ``run_request`` value different from last scan's is one request: it
   latches the run if e-stop, light curtain and dead-man are clear and the
   run enable bit is set, else it is refused; ``run_request_ack`` and
   ``run_result`` answer it;
4. outputs: the belt at the set-point while latched (a set-point beyond the
   belt's drive drops the latch), the gripper at its command (with
   ``drive_gripper``);
5. the input registers are published.

Settings: ``scan_time`` (s, default 0.01), ``deadman`` (s, default 0.5),
``map_version`` (the version the program reports, default 2; with 1 the
input table ends at register 8 as in version 1, so the version register
does not exist), ``drive_gripper``, ``unit``.

Records for tests (device side, ``time.monotonic()`` stamps): ``writes``
holds every write the PLC receives to a motion register (command,
belt_speed_sp, gripper_cmd, run_request; heartbeats are left out),
``belt_run_requests`` and ``gripper_commands`` filter it; ``scans``
counts scans.

Faults for tests: ``silent`` (requests get no reply), ``garble(n)`` (the
next n replies are corrupted), ``stop()`` / ``start()`` (the PLC goes off
the network and its outputs de-energise - the belt stops - then comes back
on the same port with its registers retained and the run latch clear),
``program_stop()`` / ``program_run()`` (the PLC in STOP mode: no scans,
outputs off, Modbus still answers with the last published image; RUN
again starts as from power-up), ``light_curtain`` (the input, True = open).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass

from pymodbus.datastore import ModbusServerContext
from pymodbus.datastore.context import ModbusBaseSlaveContext
from pymodbus.server import ModbusTcpServer

from drivers.emulators.backends import CellBackend
from drivers.plc import registers as R

log = logging.getLogger("drivers.emulators.modbus_plc")

_HR_NAMES = {r.address: r.name for r in R.HOLDING}
_RECORDED = {R.COMMAND.address, R.BELT_SPEED_SP.address, R.GRIPPER_CMD.address,
             R.RUN_REQUEST.address}
_V1_IR_COUNT = 9


@dataclass(frozen=True)
class HoldingWrite:
    """One holding register value the PLC received: ``t`` = time.monotonic()."""

    t: float
    register: str
    value: int


class _PlcContext(ModbusBaseSlaveContext):
    """Holding and input registers; reads and writes go through the emulator."""

    def __init__(self, plc: ModbusPlcEmulator) -> None:
        self.plc = plc

    def reset(self) -> None:  # pragma: no cover - protocol stub
        pass

    def validate(self, fc_as_hex: int, address: int, count: int = 1) -> bool:
        table = self.decode(fc_as_hex)
        n = self.plc.ir_count if table == "i" else R.HR_COUNT
        return table in "hi" and address >= 0 and address + count <= n

    def getValues(self, fc_as_hex: int, address: int, count: int = 1) -> list[int]:
        if self.decode(fc_as_hex) == "i":
            return self.plc.input_registers()[address:address + count]
        return self.plc.holding_registers()[address:address + count]

    def setValues(self, fc_as_hex: int, address: int, values) -> None:
        self.plc.write_holding(address, [int(v) for v in values])


class ModbusPlcEmulator:
    """PLC emulator; ``start()`` returns the TCP port it listens on."""

    def __init__(self, world: CellBackend, host: str = "127.0.0.1", port: int = 0,
                 deadman: float = 0.5, scan_time: float = 0.01, unit: int = 1,
                 drive_gripper: bool = True, map_version: int = R.MAP_VERSION) -> None:
        if not 0.001 <= scan_time <= 1.0:
            raise ValueError(f"scan_time must be in [0.001, 1] s, got {scan_time}")
        if not 0.0 < deadman <= 65.535:
            raise ValueError(f"deadman must be in (0, 65.535] s, got {deadman}")
        self.world, self.host, self.port = world, host, port
        self.drive_gripper = drive_gripper
        self.deadman, self.scan_time, self.unit = deadman, scan_time, unit
        self.map_version = map_version
        self.ir_count = R.IR_COUNT if map_version >= 2 else _V1_IR_COUNT
        self.hr = [0] * R.HR_COUNT
        self.ir = [0] * self.ir_count
        self.latched = False
        self.deadman_tripped = False
        self.light_curtain = False
        self.run_result = R.RESULT_NONE
        self.halt_cause = R.HALT_NONE
        self.silent = False
        self.writes: list[HoldingWrite] = []
        self.scans = 0
        self._garble = 0
        self._hb_seen = 0
        self._hb_time = time.monotonic()
        self._req_seen = 0
        self._gripper_out: int | None = None
        self._mutex = threading.Lock()
        self._thread: threading.Thread | None = None
        self._scanner: threading.Thread | None = None
        self._scan_stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: ModbusTcpServer | None = None
        self._stopping: asyncio.Event | None = None

    # -- register memory (the Modbus side) ---------------------------------
    def write_holding(self, address: int, values: list[int]) -> None:
        """A Modbus write: changes register memory only (the next scan sees it)."""
        now = time.monotonic()
        with self._mutex:
            self.hr[address:address + len(values)] = values
            for i, v in enumerate(values, start=address):
                if i in _RECORDED:
                    self.writes.append(HoldingWrite(now, _HR_NAMES[i], v))

    def holding_registers(self) -> list[int]:
        with self._mutex:
            return list(self.hr)

    def input_registers(self) -> list[int]:
        """What the last scan published."""
        with self._mutex:
            return list(self.ir)

    @property
    def belt_run_requests(self) -> list[HoldingWrite]:
        """Every run_request write received (each one is a belt-run request)."""
        with self._mutex:
            return [w for w in self.writes if w.register == "run_request"]

    @property
    def gripper_commands(self) -> list[HoldingWrite]:
        """Every gripper_cmd write received (value in 0.01 mm)."""
        with self._mutex:
            return [w for w in self.writes if w.register == "gripper_cmd"]

    # -- the PLC program (docs/protocols/plc.md, "PLC program") --------------
    def _interlock(self, estop: bool) -> int | None:
        """The first interlock that holds the belt, in the map's priority order."""
        if estop:
            return R.REFUSED_ESTOP
        if self.light_curtain:
            return R.REFUSED_LIGHT_CURTAIN
        if self.deadman_tripped:
            return R.REFUSED_DEADMAN
        return None

    def scan(self) -> None:
        """One scan (also run by the scan thread every ``scan_time`` s)."""
        now = time.monotonic()
        with self.world.lock:
            estop = bool(self.world.estop)
        with self._mutex:
            hr = list(self.hr)                      # this scan's image of the values
            # 1. dead-man on the heartbeat's value
            if hr[R.HEARTBEAT.address] != self._hb_seen:
                self._hb_seen, self._hb_time = hr[R.HEARTBEAT.address], now
                self.deadman_tripped = False
            elif now - self._hb_time >= self.deadman:
                self.deadman_tripped = True
            run_bit = bool(hr[R.COMMAND.address] & R.CMD_RUN)
            held = self._interlock(estop)
            # 2. the run latch drops
            if self.latched and (held is not None or not run_bit):
                self.latched = False
                self.halt_cause = held if held is not None else R.HALT_HOST
            # 3. a new run_request value is one request
            accepted = False
            if hr[R.RUN_REQUEST.address] != self._req_seen:
                self._req_seen = hr[R.RUN_REQUEST.address]
                if held is not None:
                    self.run_result = held
                elif not run_bit:
                    self.run_result = R.REFUSED_RUN_BIT
                else:
                    self.latched, self.run_result, accepted = True, R.RESULT_LATCHED, True
            speed = hr[R.BELT_SPEED_SP.address] * R.BELT_SPEED_SP.scale if self.latched else 0.0
            grip = hr[R.GRIPPER_CMD.address]
        # 4. outputs
        with self.world.lock:
            try:
                self.world.set_belt_speed(speed)
            except ValueError as e:          # beyond the belt's drive: it stays halted
                log.warning("belt speed set-point refused: %s", e)
                self.world.set_belt_speed(0.0)
                with self._mutex:
                    self.latched, self.halt_cause = False, R.REFUSED_SETPOINT
                    if accepted:
                        self.run_result = R.REFUSED_SETPOINT
            if self.drive_gripper and grip != self._gripper_out:
                self.world.set_gripper_opening(grip * R.GRIPPER_CMD.scale)
                self._gripper_out = grip
            pos = self.world.belt_position
            chute = int(self.world.chute_count)
            opening = self.world.gripper_opening()
        # 5. publish the input registers
        with self._mutex:
            status = ((R.STATUS_BITS["belt_running"] if self.latched else 0)
                      | (R.STATUS_BITS["estop"] if estop else 0)
                      | (R.STATUS_BITS["light_curtain"] if self.light_curtain else 0)
                      | (R.STATUS_BITS["deadman_tripped"] if self.deadman_tripped else 0))
            ir = [status, *R.split_u32(round(pos / R.BELT_POSITION.scale)),
                  *R.split_u32(chute), min(0xFFFF, round(opening / R.GRIPPER_SENSOR.scale)),
                  self._hb_seen, hr[R.BELT_SPEED_SP.address] if self.latched else 0,
                  round(self.deadman * 1000), self._req_seen, self.run_result,
                  self.halt_cause, round(self.scan_time * 1000), self.map_version]
            self.ir = ir[:self.ir_count]
            self.scans += 1

    def _scan_loop(self) -> None:
        next_t = time.monotonic()
        while not self._scan_stop.is_set():
            try:
                self.scan()
            except Exception:                 # a world error must not kill the PLC
                log.exception("PLC scan failed")
            next_t += self.scan_time
            delay = next_t - time.monotonic()
            if delay < 0:                     # overran: the next scan starts now
                next_t, delay = time.monotonic(), 0.0
            self._scan_stop.wait(delay)

    def _power_off_outputs(self) -> None:
        with self._mutex:
            self.latched = False
        with self.world.lock:
            self.world.set_belt_speed(0.0)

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

    def program_stop(self) -> None:
        """STOP mode: scanning ends, outputs go off, the last image stays readable."""
        self._scan_stop.set()
        if self._scanner is not None:
            self._scanner.join(5.0)
            self._scanner = None
        self._power_off_outputs()

    def program_run(self) -> None:
        """RUN mode: scanning starts as from power-up (the run latch clear, no
        request pending: the current run_request value counts as seen)."""
        if self._scanner is not None:
            return
        with self._mutex:
            self.latched = False
            self._req_seen = self.hr[R.RUN_REQUEST.address]
            self._hb_seen = self.hr[R.HEARTBEAT.address]
            self._hb_time = time.monotonic()
        self.scan()                           # the first scan publishes the inputs
        self._scan_stop.clear()
        self._scanner = threading.Thread(target=self._scan_loop, name="modbus-plc-scan",
                                         daemon=True)
        self._scanner.start()

    # -- threads -----------------------------------------------------------
    def start(self, timeout: float = 5.0) -> int:
        """Scan and serve in threads; returns the port (chosen by the OS if 0)."""
        self.program_run()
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
            self.stop()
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
            await self._stopping.wait()
        finally:
            await self._server.shutdown()

    def stop(self) -> None:
        """Off the network, outputs de-energised; registers kept for ``start()``."""
        if self._loop is not None and self._stopping is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join(5.0)
        if self._thread is not None or self._scanner is not None:
            self.program_stop()
        self._thread = None
        self._loop = self._server = self._stopping = None

    def __enter__(self) -> ModbusPlcEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
