"""Modbus PLC driver against the Modbus PLC emulator on loopback."""

from __future__ import annotations

import asyncio

import pytest
from realtime import aio, running

from drivers.emulators.modbus_plc import ModbusPlcEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceFault, DeviceLost, DeviceRefused
from drivers.health import HealthState
from drivers.link import Backoff
from drivers.plc import registers as R
from drivers.plc.modbus import ModbusPlc, parse_status

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def cell():
    world = KinematicCell()
    with running(world):
        yield world


@pytest.fixture
def plc_emu(cell):
    emu = ModbusPlcEmulator(cell, deadman=0.3)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def make_plc(emu: ModbusPlcEmulator) -> ModbusPlc:
    return ModbusPlc("127.0.0.1", emu.port, timeout=0.15, backoff=Backoff(first=0.02, cap=0.1))


async def feed(plc: ModbusPlc, seconds: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        await plc.heartbeat()
        await asyncio.sleep(0.05)


def test_parse_status_known_words():
    words = [0b1011, 0x0001, 0x0002, 0, 7, 12345, 9, 250, 500]
    st = parse_status(words)
    assert st.belt_running and st.estop and not st.light_curtain and st.deadman_tripped
    assert st.belt_position_raw == 65538 and st.chute_count == 7
    assert st.gripper_opening == pytest.approx(0.12345)
    assert st.belt_speed == pytest.approx(0.25) and st.deadman == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"expected 9 input registers, got 3"):
        parse_status([1, 2, 3])


def test_u32_roundtrip():
    for v in (0, 1, 65535, 65536, 2**32 - 1):
        assert R.u32(R.split_u32(v), 0) == v


@aio
async def test_belt_runs_and_encoder_counts(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    assert plc.health().state is HealthState.OK
    p0 = await plc.belt_position()
    await plc.belt_run(0.2)
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.2)
    await feed(plc, 0.3)
    travelled = await plc.belt_position() - p0
    with cell.lock:
        truth = cell.belt_position
    assert travelled > 0.02
    assert abs((await plc.belt_position()) - truth) < 0.01   # encoder tracks the belt
    await plc.belt_halt()
    with cell.lock:
        assert cell.belt_speed == 0.0
    await plc.close()


@aio
async def test_estop_refuses_belt_and_chute_count(plc_emu, cell):
    plc = make_plc(plc_emu)
    await plc.connect()
    with cell.lock:
        cell.estop = True
        cell.chute_count = 70000   # beyond 16 bits: two registers
    assert await plc.estop()
    assert await plc.chute_count() == 70000
    with pytest.raises(DeviceRefused, match=r"plc: belt run .* e-stop active"):
        await plc.belt_run(0.1)
    with cell.lock:
        cell.estop = False
        assert cell.belt_speed == 0.0
    await plc.belt_run(0.1)   # asked again after release: runs
    with cell.lock:
        assert cell.belt_speed == pytest.approx(0.1)
    await plc.close()


@aio
async def test_deadman_halts_belt_when_heartbeat_stalls(plc_emu, cell):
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
    assert st.deadman_tripped and not st.belt_running
    await feed(plc, 0.1)                      # heartbeat back: belt stays halted
    assert not (await plc.status()).belt_running
    await plc.belt_run(0.3)                   # until the host asks again
    assert (await plc.status()).belt_running
    await plc.close()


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
async def test_plc_restart_reconnects_on_same_port(plc_emu):
    plc = make_plc(plc_emu)
    await plc.connect()
    plc_emu.stop()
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
    with pytest.raises(ValueError, match=r"0..0.655 m"):
        await plc.set_gripper(1.0)
    await plc.close()


@aio
async def test_unreachable_plc_is_lost():
    plc = ModbusPlc("127.0.0.1", 1, timeout=0.1)
    with pytest.raises(DeviceLost, match=r"plc: cannot connect to 127.0.0.1:1"):
        await plc.connect()
    assert plc.health().state is HealthState.OFFLINE
