"""Modbus PLC driver against the PLC program model on loopback, at two scan cycles."""

from __future__ import annotations

import asyncio

import pytest
from pymodbus.client import AsyncModbusTcpClient
from realtime import aio, running

from drivers.emulators.modbus_plc import ModbusPlcEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import (
    DeviceError,
    DeviceFault,
    DeviceLatched,
    DeviceLost,
    DeviceRefused,
    DeviceTimeout,
)
from drivers.health import HealthState
from drivers.link import Backoff
from drivers.plc import registers as R
from drivers.plc.modbus import ModbusPlc, parse_status

pytestmark = pytest.mark.timeout(60)
SCANS = [0.01, 0.05]          # the default scan cycle and a slow PLC


@pytest.fixture
def cell():
    world = KinematicCell()
    with running(world):
        yield world


def emulator(cell, **kw) -> ModbusPlcEmulator:
    emu = ModbusPlcEmulator(cell, **kw)
    emu.start()
    return emu


@pytest.fixture(params=SCANS, ids=lambda s: f"scan{round(s * 1000)}ms")
def plc_emu(request, cell):
    emu = emulator(cell, deadman=0.3, scan_time=request.param)
    try:
        yield emu
    finally:
        emu.stop()


def make_plc(emu: ModbusPlcEmulator, **kw) -> ModbusPlc:
    return ModbusPlc("127.0.0.1", emu.port, timeout=0.15, backoff=Backoff(first=0.02, cap=0.1),
                     **kw)


async def feed(plc: ModbusPlc, seconds: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        await plc.heartbeat()
        await asyncio.sleep(0.05)


async def scans(emu: ModbusPlcEmulator, n: int = 2) -> None:
    """Let at least ``n`` full PLC scans pass."""
    start = emu.scans
    while emu.scans < start + n + 1:
        await asyncio.sleep(emu.scan_time / 4)


def test_parse_status_known_words():
    words = [0b1011, 0x0001, 0x0002, 0, 7, 12345, 9, 250, 500, 41, 1, 4, 10, 2]
    st = parse_status(words)
    assert st.belt_running and st.estop and not st.light_curtain and st.deadman_tripped
    assert st.belt_position_raw == 65538 and st.chute_count == 7
    assert st.gripper_opening == pytest.approx(0.12345)
    assert st.belt_speed == pytest.approx(0.25) and st.deadman == pytest.approx(0.5)
    assert st.run_request_ack == 41 and st.run_result == R.RESULT_LATCHED
    assert st.halt_cause == R.REFUSED_DEADMAN and st.scan_time == pytest.approx(0.01)
    assert st.map_version == 2
    with pytest.raises(ValueError, match=r"expected 14 input registers, got 3"):
        parse_status([1, 2, 3])


def test_u32_roundtrip():
    for v in (0, 1, 65535, 65536, 2**32 - 1):
        assert R.u32(R.split_u32(v), 0) == v


def test_map_addresses_are_unique_and_v1_addresses_kept():
    for table, count in ((R.HOLDING, R.HR_COUNT), (R.INPUT, R.IR_COUNT)):
        cells = [a for r in table for a in range(r.address, r.address + r.words)]
        assert sorted(cells) == list(range(count))
    v1 = {"command": 0, "belt_speed_sp": 1, "heartbeat": 2, "gripper_cmd": 3, "status": 0,
          "belt_position": 1, "chute_count": 3, "gripper_sensor": 5, "heartbeat_echo": 6,
          "belt_speed": 7, "deadman_ms": 8}
    for reg in R.HOLDING + R.INPUT:
        if reg.name in v1:
            assert reg.address == v1[reg.name], reg.name


@aio
async def test_writes_take_effect_at_the_next_scan(cell):
    """The program sees values at its scan: a read right after a write still
    shows the last scan's answer (what broke the old read-after-write check)."""
    emu = emulator(cell, scan_time=0.2)
    client = AsyncModbusTcpClient("127.0.0.1", port=emu.port, timeout=1.0)
    try:
        await client.connect()
        await client.write_registers(0, [R.CMD_RUN, 100, 1], slave=1)
        await client.write_registers(R.RUN_REQUEST.address, [1], slave=1)
        now = (await client.read_input_registers(0, count=R.IR_COUNT, slave=1)).registers
        assert now[R.RUN_REQUEST_ACK.address] == 0 and not now[R.STATUS.address] & 1
        await scans(emu, 1)
        later = parse_status(
            (await client.read_input_registers(0, count=R.IR_COUNT, slave=1)).registers)
        assert later.run_request_ack == 1 and later.run_result == R.RESULT_LATCHED
        assert later.belt_running and later.scan_time == pytest.approx(0.2)
    finally:
        client.close()
        emu.stop()


@aio
async def test_belt_run_latched_within_the_bound(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    assert plc.health().state is HealthState.OK
    assert plc.answer_within == pytest.approx(3 * max(0.02, plc_emu.scan_time) + 0.15)
    loop = asyncio.get_running_loop()
    p0 = await plc.belt_position()
    t0 = loop.time()
    await plc.belt_run(0.2)
    assert loop.time() - t0 <= plc.answer_within
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.2)
    st = await plc.status()
    assert st.belt_running and st.run_result == R.RESULT_LATCHED
    assert st.run_request_ack == plc_emu.belt_run_requests[-1].value
    await feed(plc, 0.3)
    travelled = await plc.belt_position() - p0
    with cell.lock:
        truth = cell.belt_position
    assert travelled > 0.02
    assert abs((await plc.belt_position()) - truth) < 0.02   # encoder tracks the belt
    await plc.belt_run(0.1)                   # a run while running: a new speed
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.1)
    await plc.belt_halt()                     # returns once the PLC has dropped the latch
    with cell.lock:
        assert cell.belt_speed == 0.0
    assert (await plc.status()).halt_cause == R.HALT_HOST
    await plc.close()


@aio
async def test_interlocks_refuse_by_name_and_release_restarts(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    with cell.lock:
        cell.estop = True
        cell.chute_count = 70000   # beyond 16 bits: two registers
    await scans(plc_emu)
    assert await plc.estop()
    assert await plc.chute_count() == 70000
    with pytest.raises(DeviceRefused, match=r"^plc: belt run at 0.1 m/s refused: e-stop active"):
        await plc.belt_run(0.1)
    with cell.lock:
        cell.estop = False
    plc_emu.light_curtain = True
    await scans(plc_emu)
    with pytest.raises(DeviceRefused, match=r"refused: light curtain open"):
        await plc.belt_run(0.1)
    plc_emu.light_curtain = False
    await scans(plc_emu)
    with cell.lock:
        assert cell.belt_speed == 0.0
    await plc.belt_run(0.1)                   # asked again after release: runs
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.1)
    await plc.close()


@aio
async def test_estop_drops_the_run_and_release_alone_restarts_nothing(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    await plc.belt_run(0.2)
    with cell.lock:
        cell.estop = True
    await scans(plc_emu)
    st = await plc.status()
    assert not st.belt_running and st.halt_cause == R.REFUSED_ESTOP
    with cell.lock:
        cell.estop = False
    await feed(plc, 0.2)
    await plc._write("rewrite run bit", R.COMMAND.address, [R.CMD_RUN])  # 1 over 1
    await scans(plc_emu, 3)
    assert not (await plc.status()).belt_running
    with cell.lock:
        assert cell.belt_speed == 0.0
    await plc.belt_run(0.2)                   # a new request restarts it
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.2)
    await plc.close()


@aio
async def test_deadman_trips_on_a_stale_heartbeat_and_a_request_restarts(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    await plc.belt_run(0.3)
    await feed(plc, 0.4)                      # fed: keeps running past the 0.3 s dead-man
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.3)
    await asyncio.sleep(0.6)                  # host goes quiet
    with cell.lock:
        assert cell.belt_speed == 0.0
    st = await plc.status()
    assert st.deadman_tripped and not st.belt_running and st.halt_cause == R.REFUSED_DEADMAN
    await feed(plc, 0.15)                     # heartbeat back: the trip clears ...
    st = await plc.status()
    assert not st.deadman_tripped and not st.belt_running   # ... and the belt stays halted
    await plc._write("rewrite run bit", R.COMMAND.address, [R.CMD_RUN])  # 1 over 1
    await scans(plc_emu, 3)
    assert not (await plc.status()).belt_running
    await plc.belt_run(0.3)                   # until the host asks again
    assert (await plc.status()).belt_running
    await plc.close()


@aio
async def test_request_with_a_stale_heartbeat_is_refused_as_deadman(cell):
    emu = emulator(cell, deadman=0.1, scan_time=0.01)
    plc = make_plc(emu)
    try:
        await plc.connect()
        await asyncio.sleep(0.3)
        # the run request itself carries a fresh heartbeat, so it latches
        await plc.belt_run(0.1)
        await asyncio.sleep(0.3)
        assert (await plc.status()).halt_cause == R.REFUSED_DEADMAN
        # a request that arrives while the heartbeat is stale is refused by name
        client = AsyncModbusTcpClient("127.0.0.1", port=emu.port, timeout=1.0)
        await client.connect()
        ack = (await plc.status()).run_request_ack
        await client.write_registers(R.RUN_REQUEST.address, [ack + 1], slave=1)
        client.close()
        await scans(emu)
        st = await plc.status()
        assert st.run_request_ack == ack + 1 and st.run_result == R.REFUSED_DEADMAN
        assert not st.belt_running
    finally:
        await plc.close()
        emu.stop()


@aio
async def test_map_version_checked_at_connect(cell):
    for version, msg in ((3, r"register map version 3 \(input register 13\); this driver "
                             r"needs map version 2"),
                         (1, r"register map version unreadable \(input register 13: Modbus "
                             r"exception code 2")):
        emu = emulator(cell, map_version=version)
        plc = make_plc(emu)
        try:
            with pytest.raises(DeviceRefused, match=r"^plc: " + msg):
                await plc.connect()
            assert plc.health().state is HealthState.FAULT
            assert "map version" in plc.health().detail
        finally:
            await plc.close()
            emu.stop()
        assert not emu.belt_run_requests


@aio
async def test_stop_latches_no_run_request_reaches_the_plc_until_release(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    await plc.belt_run(0.2)
    assert len(plc_emu.belt_run_requests) == 1
    await plc.stop("e-stop pressed")
    with cell.lock:
        assert cell.belt_speed == 0.0     # the stop waited for the PLC to drop the latch
    t_stop = plc_emu.writes[-1].t             # the halt: run enable bit cleared
    assert plc_emu.writes[-1].register == "command" and plc_emu.writes[-1].value == 0
    for _ in range(3):
        with pytest.raises(DeviceLatched, match=r"^plc: belt run at 0.2 m/s refused: stop "
                                                r"latched \(e-stop pressed\)"):
            await plc.belt_run(0.2)
    await feed(plc, 0.1)
    assert len(plc_emu.belt_run_requests) == 1
    assert [w for w in plc_emu.writes if w.t > t_stop] == []   # nothing but heartbeats
    plc.release()
    await plc.belt_run(0.2)
    assert len(plc_emu.belt_run_requests) == 2
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.2)
    ts = [w.t for w in plc_emu.writes]
    assert ts == sorted(ts)                   # monotonic stamps, in arrival order
    await plc.close()


@aio
async def test_stop_during_the_answer_wait_ends_the_run_request(cell):
    emu = emulator(cell, scan_time=0.2)
    plc = make_plc(emu)
    try:
        await plc.connect()
        n = emu.scans
        while emu.scans == n:                     # start just after a scan: the next
            await asyncio.sleep(0.001)            # one is 0.2 s away
        run = asyncio.create_task(plc.belt_run(0.2))
        while not emu.belt_run_requests:          # the request is on the PLC ...
            await asyncio.sleep(0.005)
        await plc.stop("operator stop")           # ... before its scan saw it
        with pytest.raises(DeviceError, match=r"^plc: belt run at 0.2 m/s ended by a stop"):
            await run
        await scans(emu, 1)
        st = await plc.status()
        assert not st.belt_running and st.run_result == R.REFUSED_RUN_BIT
        with cell.lock:
            assert cell.belt_speed == 0.0
    finally:
        await plc.close()
        emu.stop()


@aio
async def test_a_plc_that_does_not_scan_is_a_timeout(cell):
    emu = emulator(cell, scan_time=0.01)
    plc = make_plc(emu)
    try:
        await plc.connect()
        emu.program_stop()                        # the PLC in STOP mode
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(DeviceTimeout, match=r"^plc: belt run at 0.1 m/s: no answer from "
                                                r"the PLC within 0.210 s"):
            await plc.belt_run(0.1)
        assert loop.time() - t0 < 0.21 + 0.5   # the bound, not the test's own timeout
    finally:
        await plc.close()
        emu.stop()


@aio
async def test_silent_plc_is_lost_then_reconnects(plc_emu):
    plc = make_plc(plc_emu)
    await plc.connect()
    plc_emu.silent = True
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(DeviceLost, match=r"plc: no reply to read status within 0.150 s"):
        await plc.status()
    assert loop.time() - t0 < 1.0
    assert plc.health().state is HealthState.FAULT
    plc_emu.silent = False
    await asyncio.sleep(0.05)
    for _ in range(20):                       # reconnects once backoff allows
        try:
            await plc.status()
            break
        except DeviceLost:
            await asyncio.sleep(0.05)
    assert plc.health().state is HealthState.OK
    await plc.close()


@aio
async def test_plc_restart_reconnects_on_same_port_with_the_belt_halted(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    await plc.belt_run(0.1)
    plc_emu.stop()
    with cell.lock:
        assert cell.belt_speed == 0.0         # outputs de-energised
    with pytest.raises(DeviceLost, match=r"plc:"):
        for _ in range(3):
            await plc.status()
    plc_emu.start()
    for _ in range(40):
        try:
            await plc.chute_count()
            break
        except DeviceLost:
            await asyncio.sleep(0.05)
    assert plc.health().ok
    assert not (await plc.status()).belt_running   # power-up: no restart by itself
    await plc.belt_run(0.1)
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.1)
    await plc.close()


@aio
async def test_garbled_reply_is_survived(plc_emu):
    plc = make_plc(plc_emu)
    await plc.connect()
    plc_emu.garble(1)
    failures = 0
    for _ in range(20):
        try:
            await plc.status()
            if failures or _ > 2:
                break
        except DeviceLost:
            failures += 1
            await asyncio.sleep(0.05)
    assert (await plc.status()).deadman > 0
    assert plc.health().ok
    await plc.close()


@aio
async def test_modbus_exception_is_a_fault(plc_emu):
    plc = make_plc(plc_emu)
    await plc.connect()
    with pytest.raises(DeviceFault, match=r"plc: .*Modbus exception code 2"):
        await plc._write("bad write", 40, [1])   # outside the map: ILLEGAL ADDRESS
    assert (await plc.chute_count()) == 0     # link still fine
    await plc.close()


@aio
async def test_gripper_on_plc_registers(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    await plc.set_gripper(0.1)
    await asyncio.sleep(0.4)
    assert await plc.gripper_opening() == pytest.approx(0.1, abs=1e-4)
    assert [w.value for w in plc_emu.gripper_commands] == [10000]
    with pytest.raises(ValueError, match=r"0..0.655 m"):
        await plc.set_gripper(1.0)
    await plc.close()


@aio
async def test_unreachable_plc_is_lost():
    plc = ModbusPlc("127.0.0.1", 1, timeout=0.1)
    with pytest.raises(DeviceLost, match=r"plc: cannot connect to 127.0.0.1:1"):
        await plc.connect()
    assert plc.health().state is HealthState.OFFLINE
