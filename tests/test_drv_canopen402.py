"""CANopen CiA 402 gantry driver against four emulated drives on a virtual bus."""

from __future__ import annotations

import asyncio
import itertools

import pytest
from realtime import aio, running

from drivers.canopen import cia402
from drivers.emulators.cia402 import Cia402Gantry
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched, DeviceLost, DeviceRefused
from drivers.gantry.base import Pose
from drivers.gantry.canopen402 import Canopen402Gantry
from drivers.health import HealthState

pytestmark = pytest.mark.timeout(60)
HOME = {"x": 0.05, "y": 0.04, "z": 0.3, "yaw": 0.0}
_channels = itertools.count()


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.4, "y": 0.2, "z": 0.1, "yaw": 0.5})
    with running(world):
        yield world


@pytest.fixture
def channel():
    return f"zp-test-{next(_channels)}-{id(object())}"


@pytest.fixture
def drives(cell, channel):
    emu = Cia402Gantry(cell, channel=channel, home_positions=HOME)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def driver(channel: str) -> Canopen402Gantry:
    return Canopen402Gantry(interface="virtual", channel=channel, sdo_timeout=0.2)


def world_pose(cell) -> dict[str, float]:
    with cell.lock:
        return dict(cell.gantry.position)


def test_state_machine_reaches_operation_enabled():
    s = cia402.SWITCH_ON_DISABLED
    for cw, want in ((cia402.SHUTDOWN, cia402.READY_TO_SWITCH_ON),
                     (cia402.SWITCH_ON, cia402.SWITCHED_ON),
                     (cia402.ENABLE_OPERATION, cia402.OPERATION_ENABLED),
                     (cia402.QUICK_STOP, cia402.QUICK_STOP_ACTIVE),
                     (cia402.DISABLE_VOLTAGE, cia402.SWITCH_ON_DISABLED)):
        s = cia402.next_state(s, cw, 0)
        assert s == want
        assert cia402.state_of(cia402.STATUS_OF_STATE[s] | cia402.SW_REMOTE) == s
    assert cia402.next_state(cia402.FAULT, cia402.FAULT_RESET, 0) == cia402.SWITCH_ON_DISABLED
    assert cia402.next_state(cia402.FAULT, cia402.FAULT_RESET, cia402.FAULT_RESET) == cia402.FAULT


@aio
async def test_home_then_moves_arrive(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    assert g.health().state is HealthState.OK
    with pytest.raises(DeviceRefused, match=r"^gantry: not homed"):
        await g.move_to(Pose(0.1, 0.1, 0.2))
    await g.home(timeout=10)
    assert g.homed
    assert world_pose(cell) == pytest.approx(HOME, abs=1e-6)
    for target in (Pose(0.3, 0.5, 0.2, 0.8), Pose(1.2, 0.1, 0.05, -1.0), Pose(0.3, 0.3, 0.3)):
        got = await g.move_to(target, speed=1.0, timeout=5)
        w = world_pose(cell)
        assert got.as_tuple() == pytest.approx(target.as_tuple(), abs=2e-4)
        assert [w[a] for a in ("x", "y", "z", "yaw")] == pytest.approx(target.as_tuple(),
                                                                       abs=2e-4)
    await g.close()


@aio
async def test_stop_interrupts_move(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.3, timeout=10))
    await asyncio.sleep(0.3)
    await g.stop()
    with pytest.raises(DeviceError, match="stopped by stop"):
        await move
    await asyncio.sleep(0.1)
    with cell.lock:
        assert not cell.gantry.moving
        assert cell.gantry.position["x"] < 1.0
    with pytest.raises(DeviceLatched, match=r"^gantry: move to .* refused: stop latched"):
        await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    g.release()
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)   # released: a new move clears the halt
    assert got.x == pytest.approx(0.2, abs=2e-4)
    await g.close()


@aio
async def test_silent_node_is_lost_naming_the_axis(drives, channel):
    g = driver(channel)
    await g.connect()
    drives.silence("y")
    for _ in range(100):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert g.health().state is HealthState.FAULT
    assert g.health().detail.startswith("gantry.y: no heartbeat for")
    assert "(limit 150 ms)" in g.health().detail
    with pytest.raises(DeviceLost, match=r"^gantry\.y: no heartbeat"):
        await g.pose()
    await g.close()


@aio
async def test_following_error_is_a_fault_then_reset(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.0, 0.8, 0.3), speed=0.5, timeout=10))
    await asyncio.sleep(0.2)
    drives.inject_following_error("x")
    with pytest.raises(DeviceFault, match=r"^gantry\.x: .*(EMCY 0x8611 following error|fault)"):
        await move
    with pytest.raises(DeviceFault):
        await g.move_to(Pose(0.2, 0.2, 0.2))
    await g.reset()
    assert g.health().ok and g.homed
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    assert got.as_tuple() == pytest.approx((0.2, 0.2, 0.2, 0.0), abs=2e-4)
    await g.close()


@aio
async def test_drive_deadman_stops_when_host_goes_quiet(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.2, timeout=10))
    await asyncio.sleep(0.2)
    g._tasks[0].cancel()              # the host heartbeat stops, as if the host hung
    with pytest.raises(DeviceFault, match=r"EMCY 0x8130 heartbeat"):
        await move
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.0
    await g.close()


@aio
async def test_garbage_frames_and_sdo_abort_survived(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    drives.abort_sdo("x", 0x6081, times=1)   # the first speed write is aborted, then retried
    drives.send_garbage("z")
    got = await g.move_to(Pose(0.5, 0.5, 0.2), speed=0.7, timeout=5)
    assert got.x == pytest.approx(0.5, abs=2e-4)
    assert g.bad_frames >= 1          # the short TPDO; the short EMCY stops in canopen
    assert g.health().ok
    drives.abort_sdo("y", 0x6081, times=5)   # more aborts than retries: a typed fault
    with pytest.raises(DeviceFault, match=r"^gantry\.y: SDO write 0x6081.*aborted"):
        await g.move_to(Pose(0.5, 0.5, 0.2), speed=0.5)
    await g.close()


@aio
async def test_reconnect_after_drives_come_back(cell, channel):
    emu = Cia402Gantry(cell, channel=channel, home_positions=HOME)
    emu.start()
    g = driver(channel)
    try:
        await g.connect()
        await g.home()
        emu.stop()                                   # power loss of the drives
        for _ in range(100):
            if g.health().state is HealthState.FAULT:
                break
            await asyncio.sleep(0.01)
        with pytest.raises(DeviceLost, match=r"^gantry\.(x|y|z|yaw): no heartbeat"):
            await g.move_to(Pose(0.2, 0.2, 0.2))
        emu = Cia402Gantry(cell, channel=channel, home_positions=HOME)
        emu.start()                                  # back, freshly booted
        await asyncio.sleep(0.1)
        await g.reset()
        assert g.health().ok
        assert not g.homed                           # a reboot loses the reference
        await g.home()
        got = await g.move_to(Pose(0.6, 0.3, 0.2), timeout=5)
        assert got.x == pytest.approx(0.6, abs=2e-4)
    finally:
        await g.close()
        emu.stop()


@aio
async def test_no_drives_on_the_bus_is_lost(channel):
    g = driver(channel)
    with pytest.raises(DeviceLost, match=r"^gantry\.x: SDO read 0x1000"):
        await g.connect(timeout=0.5)
    await g.close()


def test_axes_from_config_tables_and_their_validation():
    from drivers.gantry.canopen402 import CanopenGantry
    axes = {ax: {"node_id": k + 1, "scale": 1e-5} for k, ax in enumerate(("x", "y", "z", "yaw"))}
    g = CanopenGantry(axes=axes, interface="virtual", channel="unused")
    assert g.axes["yaw"].cfg.node_id == 4 and g.axes["z"].device == "gantry.z"
    with pytest.raises(ValueError, match=r"node_id must be 1\.\.127, got 200"):
        CanopenGantry(axes=axes | {"x": {"node_id": 200, "scale": 1e-5}})
    with pytest.raises(ValueError, match=r"axes must be exactly"):
        CanopenGantry(axes={"x": {"node_id": 1, "scale": 1e-5}})
