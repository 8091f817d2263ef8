"""Grippers: on a CANopen CiA 401 I/O node and on PLC registers, against emulators."""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest
from realtime import aio, running

from drivers.emulators.cia401 import Cia401Gripper
from drivers.emulators.modbus_plc import ModbusPlcEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceLatched, DeviceLost, DeviceRefused
from drivers.gripper.canopen401 import Canopen401Gripper
from drivers.gripper.plc import PlcGripper
from drivers.gripper.settle import Settle
from drivers.health import HealthState
from drivers.link import Backoff
from drivers.plc.modbus import ModbusPlc

pytestmark = pytest.mark.timeout(60)
_channels = itertools.count()


@pytest.fixture
def cell():
    world = KinematicCell(gripper_speed=0.8)
    with running(world):
        yield world


def test_settle_reached_blocked_and_still_moving():
    s = Settle(0.10, t0=0.0)
    s.add(0.01, 0.02)
    assert not s.done
    s.add(0.02, 0.0995)
    assert s.done                                     # within tolerance of the command
    b = Settle(0.0, t0=0.0)
    for k in range(20):                               # closes, then stops on an object
        b.add(0.01 * k, max(0.05, 0.1 - 0.01 * k))
    assert b.done
    m = Settle(0.0, t0=0.0)
    for k in range(12):
        m.add(0.01 * k, 0.3 - 0.02 * k)               # still closing: not settled
    assert not m.done


# (I/O node settings, driver options): how the node's sensor TPDO is set up
IO_SETTINGS = {
    "timer-10ms": ({"event_timer": 10}, {"pdo": "verify"}),
    "on-change": ({"event_timer": 0}, {}),           # the driver enables 0x6423
}


@pytest.fixture(params=sorted(IO_SETTINGS))
def io_setting(request):
    return IO_SETTINGS[request.param]


def start_node(cell, **settings):
    ch = f"zp-grip-{next(_channels)}-{id(object())}"
    emu = Cia401Gripper(cell, channel=ch, **settings)
    emu.start()
    return emu, ch


@pytest.fixture
def io_node(cell, io_setting):
    emu, ch = start_node(cell, **io_setting[0])
    try:
        yield emu, ch
    finally:
        emu.stop()


@aio
async def test_canopen401_opens_closes_and_is_blocked_by_an_object(io_node, cell, io_setting):
    emu, ch = io_node
    g = Canopen401Gripper(interface="virtual", channel=ch, sdo_timeout=0.2, **io_setting[1])
    await g.connect()
    assert g.health().ok
    io = emu.io
    assert io.mapping(0x1A00, 0) == [(0x6401, 1, 16)] and io.mapping(0x1600, 0) == [
        (0x6411, 1, 16)]
    assert io.value(0x6423) == (0 if io_setting[1] else 1)
    assert await g.set_opening(0.12) == pytest.approx(0.12, abs=1e-3)
    with cell.lock:
        cell.object_width = 0.05                      # an object between the fingers
    assert await g.set_opening(0.0) == pytest.approx(0.05, abs=1e-3)
    with cell.lock:
        cell.object_width = 0.0                       # it slipped out
    await asyncio.sleep(0.3)
    assert await g.opening() < 0.005
    with pytest.raises(ValueError, match=r"opening must be in \[0, 0.3\] m"):
        await g.set_opening(0.5)
    writes = emu.output_writes()                      # the node saw both commands
    assert [round(r.value * 1e-5, 3) for r in writes] == [0.12, 0.0]
    assert all(r.via == "rpdo" for r in writes)
    t = time.monotonic()
    await g.stop("test")                              # a stop opens nothing, closes nothing
    with pytest.raises(DeviceLatched):
        await g.set_opening(0.2)
    await asyncio.sleep(0.05)
    assert [r for r in emu.output_writes() if r.t >= t] == []
    await g.close()


@aio
async def test_canopen401_verify_refuses_a_node_that_never_sends_its_sensor(cell):
    emu, ch = start_node(cell, event_timer=0, interrupt_enable=False)
    try:
        g = Canopen401Gripper(interface="virtual", channel=ch, sdo_timeout=0.2, pdo="verify")
        with pytest.raises(DeviceRefused, match=r"^gripper: 0x6423 analogue input interrupt "
                                                r"enable = FALSE and 0x1800:5 event timer = 0"):
            await g.connect()
        await g.close()
    finally:
        emu.stop()


def test_cia401_eds_device_type_and_mapping_flags():
    import canopen

    from drivers.canopen import IO_EDS
    od = canopen.import_od(str(IO_EDS), 5)
    assert od[0x1000].default == 0x000C0191            # 401, analogue in + out, no digital
    assert od[0x6401][1].pdo_mappable and od[0x6411][1].pdo_mappable
    assert (od[0x1018][1].default, od[0x1018][2].default, od[0x1018][3].default) == (
        0x5A, 0x00040101, 0x00020000)


@aio
async def test_canopen401_silent_node_is_lost(io_node, io_setting):
    emu, ch = io_node
    g = Canopen401Gripper(interface="virtual", channel=ch, sdo_timeout=0.2, **io_setting[1])
    await g.connect()
    emu.silence()
    for _ in range(100):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    with pytest.raises(DeviceLost, match=r"^gripper: no heartbeat for \d+ ms \(limit 150 ms\)"):
        await g.set_opening(0.1)
    await g.close()


@pytest.mark.parametrize("scan_time", [0.01, 0.05, 0.1], ids=["scan10ms", "scan50ms", "scan100ms"])
@aio
async def test_plc_gripper_follows_and_is_blocked(cell, scan_time):
    emu = ModbusPlcEmulator(cell, scan_time=scan_time)
    emu.start()
    plc = ModbusPlc("127.0.0.1", emu.port, backoff=Backoff(first=0.02, cap=0.1))
    g = PlcGripper(plc)
    try:
        await g.connect()
        assert await g.set_opening(0.2) == pytest.approx(0.2, abs=1e-3)
        with cell.lock:
            cell.object_width = 0.08
        assert await g.set_opening(0.0) == pytest.approx(0.08, abs=1e-3)
        assert [w.value for w in emu.gripper_commands] == [20000, 0]
        emu.stop()
        with pytest.raises(DeviceLost, match=r"^gripper: via plc:"):
            await g.opening()
    finally:
        await plc.close()
        emu.stop()


@aio
async def test_plc_gripper_stop_latches_no_command_reaches_the_plc(cell):
    emu = ModbusPlcEmulator(cell)
    emu.start()
    g = PlcGripper(host="127.0.0.1", port=emu.port)
    try:
        await g.connect()
        assert await g.set_opening(0.1) == pytest.approx(0.1, abs=1e-3)
        await g.stop("e-stop")
        with pytest.raises(DeviceLatched, match=r"^gripper: opening 0.2 m refused: stop latched"):
            await g.set_opening(0.2)
        # the PLC link under it is latched too: its command path refuses as well
        with pytest.raises(DeviceLatched, match=r"^gripper\.plc: gripper command 0.2 m refused"):
            await g.plc.set_gripper(0.2)
        await asyncio.sleep(0.1)
        assert [w.value for w in emu.gripper_commands] == [10000]   # a stop opens nothing
        assert await g.opening() == pytest.approx(0.1, abs=1e-3)
        g.release()
        assert await g.set_opening(0.2) == pytest.approx(0.2, abs=1e-3)
        cmds = emu.gripper_commands
        assert [w.value for w in cmds] == [10000, 20000] and cmds[0].t < cmds[1].t
    finally:
        await g.close()
        emu.stop()


@aio
async def test_plc_gripper_refuses_a_plc_of_another_map_version(cell):
    emu = ModbusPlcEmulator(cell, map_version=1)
    emu.start()
    g = PlcGripper(host="127.0.0.1", port=emu.port)
    try:
        with pytest.raises(DeviceRefused, match=r"^gripper: via gripper.plc: register map "
                                                r"version unreadable"):
            await g.connect()
    finally:
        await g.close()
        emu.stop()
