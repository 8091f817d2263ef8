"""GRBL serial gantry driver against the GRBL emulator on a pty pair."""

from __future__ import annotations

import asyncio

import pytest
from realtime import aio, running

from drivers.emulators.grbl import GrblEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched, DeviceLost, DeviceRefused
from drivers.gantry.base import Pose
from drivers.gantry.grbl import GrblGantry, parse_status
from drivers.health import HealthState

pytestmark = pytest.mark.timeout(60)
HOME = {"x": 0.02, "y": 0.03, "z": 0.4, "yaw": 0.0}


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.3, "y": 0.2, "z": 0.1})
    with running(world):
        yield world


@pytest.fixture
def grbl(cell):
    emu = GrblEmulator(cell, home_positions=HOME, watchdog=0.3)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def world_pose(cell):
    with cell.lock:
        p = cell.gantry.position
        return (p["x"], p["y"], p["z"], p["yaw"])


def test_parse_status_reports():
    st = parse_status("<Run|MPos:100.000,-2.500,30.000,90.000|FS:600,0>")
    assert st.state == "Run" and st.sub is None
    assert st.pose.as_tuple() == pytest.approx((0.1, -0.0025, 0.03, 1.5707963), abs=1e-6)
    st = parse_status("<Hold:1|MPos:0.000,0.000,0.000|FS:0,0>")
    assert st.state == "Hold" and st.sub == 1 and st.pose.yaw == 0.0
    for bad in ("<Idle|MPos:1.0,2.0", "<Idle|MPos:a,b,c>", "<Flying|MPos:1,2,3>", "ok", ""):
        assert parse_status(bad) is None


@aio
async def test_home_and_moves_arrive(grbl, cell):
    g = GrblGantry(grbl.port)
    await g.connect()
    with pytest.raises(DeviceRefused, match=r"^gantry: not homed"):
        await g.move_to(Pose(0.1, 0.1, 0.1))
    await g.home(timeout=10)
    assert g.homed
    assert world_pose(cell) == pytest.approx(tuple(HOME.values()), abs=1e-6)
    for target in (Pose(0.5, 0.4, 0.2, 1.0), Pose(1.1, 0.05, 0.3, -0.5)):
        got = await g.move_to(target, timeout=5)
        assert got.as_tuple() == pytest.approx(target.as_tuple(), abs=1e-4)
        assert world_pose(cell) == pytest.approx(target.as_tuple(), abs=1e-4)
    await g.close()


@aio
async def test_stop_interrupts_move_and_keeps_position(grbl, cell):
    g = GrblGantry(grbl.port)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.2, timeout=10))
    await asyncio.sleep(0.3)
    await g.stop()
    with pytest.raises(DeviceError, match="stopped by stop"):
        await move
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.0
    assert g.homed                      # hold then reset: no ALARM:3
    with pytest.raises(DeviceLatched, match=r"^gantry: move to .* refused: stop latched"):
        await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    g.release()
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    assert got.x == pytest.approx(0.2, abs=1e-4)
    await g.close()


@aio
async def test_alarm_and_error_become_typed_exceptions(grbl, cell):
    # software travel wider than the controller's, to reach its own soft limit
    g = GrblGantry(grbl.port, travel={"x": (-1, 5), "y": (-1, 5), "z": (-1, 5), "yaw": (-4, 4)})
    await g.connect()
    await g.home()
    with pytest.raises(DeviceFault, match=r"^gantry: error:20 unsupported"):
        await g._command("G5")
    move = asyncio.create_task(g.move_to(Pose(1.0, 0.8, 0.3), speed=0.3, timeout=10))
    await asyncio.sleep(0.2)
    grbl.alarm(1)
    with pytest.raises(DeviceFault, match=r"^gantry: ALARM:1 hard limit"):
        await move
    assert not g.homed
    await g.reset()
    with pytest.raises(DeviceRefused, match="not homed"):
        await g.move_to(Pose(0.2, 0.2, 0.2))
    await g.home()
    with pytest.raises(DeviceFault, match=r"ALARM:2 soft limit"):
        await g.move_to(Pose(3.0, 0.2, 0.2))    # outside the controller's travel
    await g.close()


@aio
async def test_silent_controller_is_lost_then_reconnects(grbl):
    g = GrblGantry(grbl.port)
    await g.connect()
    grbl.silent = True
    for _ in range(100):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert g.health().detail.startswith("gantry: no status report for")
    assert "(limit 150 ms)" in g.health().detail
    with pytest.raises(DeviceLost, match="no status report"):
        await g.pose()
    grbl.silent = False
    await g.reset()
    assert g.health().ok
    await g.close()


@aio
async def test_garbage_and_truncated_reports_are_survived(grbl):
    g = GrblGantry(grbl.port)
    await g.connect()
    await g.home()
    grbl.garbage()
    grbl.truncate_next_status = True
    got = await g.move_to(Pose(0.3, 0.3, 0.3), timeout=5)
    assert got.z == pytest.approx(0.3, abs=1e-4)
    assert g.bad_lines >= 2 and g.health().ok
    await g.close()


@aio
async def test_controller_watchdog_holds_when_host_goes_quiet(grbl, cell):
    g = GrblGantry(grbl.port)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.2, timeout=10))
    await asyncio.sleep(0.2)
    g._poller.cancel()                # the host stops polling, as if it hung
    await asyncio.sleep(0.6)
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.0
    assert grbl.state.startswith("Hold")
    move.cancel()
    await g.close()


@aio
async def test_missing_port_is_lost():
    g = GrblGantry("/dev/does-not-exist-zp")
    with pytest.raises(DeviceLost, match=r"^gantry: cannot open /dev/does-not-exist-zp"):
        await g.connect(timeout=0.3)
