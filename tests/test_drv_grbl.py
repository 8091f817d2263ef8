"""GRBL serial gantry driver against the GRBL emulator on a pty pair, in several
controller settings: stock Grbl 1.1h (3 axes) and grblHAL (4 axes), two homing
direction masks with a reversed axis, status reports in MPos and in WPos."""

from __future__ import annotations

import asyncio
import itertools
import math
import time

import pytest
from realtime import aio, running

from drivers.emulators.grbl import GrblEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import (
    DeviceError,
    DeviceFault,
    DeviceLatched,
    DeviceLost,
    DeviceRefused,
    DeviceTimeout,
)
from drivers.gantry.base import Pose
from drivers.gantry.grbl import GrblGantry
from drivers.gantry.grbl_wire import parse_status
from drivers.health import HealthState

pytestmark = pytest.mark.timeout(90)
FAST = {24: 6000.0, 25: 30000.0, 26: 10}        # quick homing for tests
FLIP_Y = {"origin": {"y": -0.1}, "sign": {"y": -1.0}}
SETUPS = {
    # stock 1.1h: X homes toward machine -, Y and Z toward +; MPos reports
    "grbl-mpos": dict(firmware="grbl", settings={**FAST, 23: 1, 10: 1}, axes="xyz", drv={}),
    # 1.1h, Y motor reversed ($3 bit 1) and homing toward machine - ($23=3); WPos reports
    "grbl-wpos": dict(firmware="grbl", settings={**FAST, 23: 3, 3: 2, 10: 0}, axes="xyz",
                      drv=FLIP_Y, work_offset={"X": -500.0, "Y": 250.0, "Z": -100.0}),
    # grblHAL XYZA, A homed in its own cycle, Y reversed; WPos + Bf reports
    "grblhal-wpos": dict(firmware="grblhal", settings={**FAST, 23: 11, 3: 2, 10: 510},
                         axes="xyza", drv=FLIP_Y,
                         work_offset={"X": -10.0, "Y": 20.0, "Z": 0.0, "A": 90.0}),
}
CORE = ["grbl-mpos", "grblhal-wpos"]


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.1, "y": 1.3, "z": 0.6, "yaw": -2.8})
    with running(world):
        yield world


def start(cell, setup: str, **kw) -> tuple[GrblEmulator, GrblGantry]:
    s = SETUPS[setup]
    emu_kw = dict(firmware=s["firmware"], settings=s["settings"], boot_delay=0.3,
                  work_offset=s.get("work_offset")) | kw.pop("emu", {})
    emu = GrblEmulator(cell, **emu_kw)
    emu.start()
    drv = GrblGantry(emu.port, axes=s["axes"], **(s["drv"] | kw))
    return emu, drv


def world_pose(cell) -> tuple[float, float, float, float]:
    with cell.lock:
        p = cell.gantry.position
        return (p["x"], p["y"], p["z"], p["yaw"])


def yaw_of(setup: str, yaw: float) -> float:
    return yaw if SETUPS[setup]["axes"] == "xyza" else 0.0


def test_parse_status_reports():
    st = parse_status("<Run|MPos:100.000,-2.500,30.000,90.000|FS:600,0|WCO:1.000,0,0,0>")
    assert (st.state, st.sub, st.kind) == ("Run", None, "MPos")
    assert st.pos == (100.0, -2.5, 30.0, 90.0) and st.feed == 600.0 and st.wco[0] == 1.0
    st = parse_status("<Hold:1|WPos:0.000,0.000,0.000|Bf:15,128|FS:0,0>")
    assert (st.state, st.sub, st.kind, st.wco) == ("Hold", 1, "WPos", None)
    for bad in ("<Idle|MPos:1.0,2.0", "<Idle|MPos:a,b,c>", "<Flying|MPos:1,2,3>", "ok", "",
                "<Idle|MPos:1,2,3|WCO:1,2>", "<Idle|XPos:1,2,3>"):
        assert parse_status(bad) is None


@pytest.mark.parametrize("setup", list(SETUPS))
@aio
async def test_homing_sends_no_reports_and_ends_with_ok(cell, setup):
    emu, g = start(cell, setup)
    await g.connect()
    with pytest.raises(DeviceRefused, match=r"^gantry: not homed"):
        await g.move_to(Pose(0.5, 0.5, 0.3))
    before, polls = g.reports, g.polls_sent
    t0 = time.monotonic()
    await g.home(timeout=20)
    took = time.monotonic() - t0
    assert took > 2 * g.lost_after            # far longer than the silence limit ...
    assert g.health().ok and g.homed          # ... and no DeviceLost
    assert g.polls_sent - polls >= 5          # polled throughout
    assert g.reports - before <= 1            # answered once, as the cycle ended
    assert emu.homed and emu.state == "Idle"
    await g.close()
    emu.stop()


@pytest.mark.parametrize("setup", list(SETUPS))
@aio
async def test_machine_space_is_negative_and_the_transform_maps_it(cell, setup):
    emu, g = start(cell, setup)
    await g.connect()
    await g.home(timeout=20)
    mpos = emu.machine_position()
    assert all(v <= 0.0 for v in mpos), mpos             # machine zero at the homed corner
    assert max(mpos) == pytest.approx(-2.0, abs=1e-6)     # pulled off the switch by $27
    here = await g.pose()
    assert here.as_tuple() == pytest.approx((*world_pose(cell)[:3], yaw_of(setup, here.yaw)),
                                            abs=1e-5)
    for target in (Pose(0.5, 0.4, 0.2, yaw_of(setup, 1.0)),
                   Pose(1.1, 1.2, 0.3, yaw_of(setup, -0.5))):
        got = await g.move_to(target, timeout=5)
        assert got.as_tuple() == pytest.approx(target.as_tuple(), abs=1e-4)
        w = world_pose(cell)
        assert w[:3] == pytest.approx(target.as_tuple()[:3], abs=1e-4)
        if setup.startswith("grblhal"):
            assert w[3] == pytest.approx(target.yaw, abs=1e-4)     # degrees on the wire
    x, y, _z = (float(v) for v in emu.machine_position()[:3])
    assert x == pytest.approx((1.1 - 1.7) * 1000.0, abs=0.01)      # gantry = 1.7 + machine
    flipped = bool(SETUPS[setup]["drv"])
    assert y == pytest.approx(((-0.1 - 1.2) if flipped else (1.2 - 1.5)) * 1000.0, abs=0.01)
    sent = [r.line for r in emu.motion_lines if r.line.startswith("G53")]
    assert sent and all(("A" in ln) == setup.startswith("grblhal") for ln in sent)
    await g.close()
    emu.stop()


@aio
async def test_grbl_11h_refuses_an_a_word_and_a_4_axis_driver(cell):
    emu, g = start(cell, "grbl-mpos")
    await g.connect()
    await g.home(timeout=20)
    with pytest.raises(DeviceFault, match=r"^gantry: error:20 unsupported"):
        await g._command("G53G1X-100A10F1000")
    with pytest.raises(DeviceRefused, match=r"^gantry\.yaw: target yaw=0\.5 rad: this 3-axis"):
        await g.move_to(Pose(0.5, 0.5, 0.3, 0.5))
    await g.close()
    g4 = GrblGantry(emu.port, axes="xyza")
    with pytest.raises(DeviceRefused, match=r"^gantry\.yaw: controller .Grbl 1\.1h .* has 3 "
                                            r"axes \(XYZ\); yaw needs an A axis"):
        await g4.connect()
    assert g4.health().state is HealthState.FAULT
    await g4.close()
    emu.stop()


@aio
async def test_grblhal_connects_with_four_axes_and_checks_homing_cycles(cell):
    emu, g = start(cell, "grblhal-wpos", emu={"settings": {**FAST, 47: 0}})
    with pytest.raises(DeviceRefused, match=r"^gantry\.yaw: axis A is in no homing cycle"):
        await g.connect()
    await g.close()
    emu.stop()
    emu, g = start(cell, "grblhal-wpos")
    await g.connect()
    assert g.firmware.startswith("GrblHAL 1.1f") and set(g.machine_space) == {"x", "y", "z",
                                                                                "yaw"}
    assert g.machine_space["yaw"] == (-360.0, 0.0)
    await g.close()
    emu.stop()


@pytest.mark.parametrize("setup", CORE)
@aio
async def test_stop_holds_then_resets_keeping_homing(cell, setup):
    emu, g = start(cell, setup)
    await g.connect()
    await g.home(timeout=20)
    move = asyncio.create_task(g.move_to(Pose(1.5, 0.0, 0.3), speed=1.0, timeout=10))
    await asyncio.sleep(0.25)
    n_rt = len(emu.realtime)
    t0 = time.monotonic()
    await g.stop("test")
    took = time.monotonic() - t0
    with pytest.raises(DeviceError, match="stopped by stop"):
        await move
    sent = [b for _, b in emu.realtime[n_rt:]]
    assert sent.index(0x21) < sent.index(0x18)          # feed hold before the soft reset
    assert took < g._decel_bound() + 0.5
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.45
    assert g.homed and emu.homed and emu.state == "Idle"   # no ALARM:3
    assert g.health().ok
    await g.close()
    emu.stop()


@pytest.mark.parametrize("setup", CORE)
@aio
async def test_reset_during_motion_is_alarm_3_and_loses_homing(cell, setup):
    emu, g = start(cell, setup)
    await g.connect()
    await g.home(timeout=20)
    move = asyncio.create_task(g.move_to(Pose(1.5, 0.0, 0.3), speed=0.5, timeout=10))
    await asyncio.sleep(0.3)
    g._write(b"\x18")                                   # a reset while running
    with pytest.raises(DeviceFault, match=r"^gantry: ALARM:3 reset while in motion"):
        await move
    assert not g.homed and not emu.homed and emu.state == "Alarm"
    with pytest.raises(DeviceFault, match="ALARM:3"):
        await g.pose()
    await g.reset()                                     # reconnects; the alarm lock stays
    assert g.health().ok and not g.homed
    with pytest.raises(DeviceRefused, match=r"error:9 G-code locked out"):
        await g._command("G53G0X-10")
    await g.home(timeout=20)                            # $H leaves the lock
    got = await g.move_to(Pose(0.3, 0.3, 0.3, 0.0), timeout=5)
    assert got.x == pytest.approx(0.3, abs=1e-4)
    await g.close()
    emu.stop()


@aio
async def test_alarm_lock_needs_unlock_or_home(cell):
    emu, g = start(cell, "grbl-mpos")
    await g.connect()
    with pytest.raises(DeviceRefused, match="error:9"):
        await g._command("G0X-1")                       # power-up lock
    await g._command("$X")
    await g._command("G91G0X-1")                        # unlocked (not homed: relative jog)
    await g._command("G90")
    await g.close()
    emu.stop()


@aio
async def test_critical_alarms_need_a_reset_first(cell):
    # software travel wider than the controller's, yet the driver refuses first ...
    emu, g = start(cell, "grbl-mpos", travel={"x": (-1, 5), "y": (-1, 5), "z": (-1, 5),
                                              "yaw": (-4, 4)})
    await g.connect()
    await g.home(timeout=20)
    n = len(emu.received)
    with pytest.raises(DeviceRefused, match=r"^gantry\.x: target x=3 m is machine X1300\.000 "
                                            r"mm, outside the controller's machine space"):
        await g.move_to(Pose(3.0, 0.5, 0.3))
    assert len(emu.received) == n                       # nothing reached the controller
    # ... so a raw line goes past it: the controller's own soft limit
    with pytest.raises(DeviceFault, match=r"^gantry: ALARM:2 soft limit"):
        await g._command("G53G1X100F1000")
    assert g.homed                                      # ALARM:2 keeps the position
    g._fault = None
    g._state = HealthState.OK
    with pytest.raises(DeviceTimeout):                  # nothing is answered before a reset
        await g._command("$X", timeout=0.5)
    g._fault = None
    await g.reset()                                     # soft reset, then $X
    assert g.health().ok and g.homed
    got = await g.move_to(Pose(0.4, 0.4, 0.3), timeout=5)
    assert got.x == pytest.approx(0.4, abs=1e-4)
    # a hard limit mid-move: position lost
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.1, 0.3), speed=0.3, timeout=10))
    await asyncio.sleep(0.2)
    emu.alarm(1)
    with pytest.raises(DeviceFault, match=r"^gantry: ALARM:1 hard limit"):
        await move
    assert not g.homed
    await g.reset()
    with pytest.raises(DeviceRefused, match="not homed"):
        await g.move_to(Pose(0.2, 0.2, 0.2))
    await g.home(timeout=20)
    assert g.homed
    await g.close()
    emu.stop()


@pytest.mark.parametrize("setup", CORE)
@aio
async def test_boot_delay_is_waited_for_without_resetting(cell, setup):
    emu, g = start(cell, setup, emu={"boot_delay": 1.5, "dtr_reset": True})
    resets = emu.resets
    t0 = time.monotonic()
    await g.connect()
    took = time.monotonic() - t0
    assert 1.4 < took < 3.0
    assert emu.resets == resets + 1                     # the DTR reset of the open, no other
    assert 0x18 not in [b for _, b in emu.realtime]     # the driver sent no soft reset
    assert emu.boot_dropped > 0                         # its polls fell into the bootloader
    assert g.health().ok
    await g.close()
    emu.stop()


@aio
async def test_a_controller_without_dtr_reset_is_not_reset_at_connect(cell):
    emu, g = start(cell, "grblhal-wpos", emu={"dtr_reset": False, "boot_delay": 0.0})
    await asyncio.sleep(0.1)
    t0 = time.monotonic()
    await g.connect()
    assert time.monotonic() - t0 < 1.5                  # a status report answered
    assert emu.resets == 1 and 0x18 not in [b for _, b in emu.realtime]
    await g.close()
    emu.stop()


@aio
async def test_poll_rate_at_the_controller_is_at_most_5_hz(cell):
    emu, g = start(cell, "grbl-mpos")
    await g.connect()
    await g.home(timeout=20)
    t0 = time.monotonic()
    for p in (Pose(0.5, 0.4, 0.2), Pose(1.1, 0.2, 0.3), Pose(0.3, 1.0, 0.5)):
        await g.move_to(p, timeout=5)
    await asyncio.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))
    polls = [t for t, b in emu.realtime if b == 0x3F and t >= t0]
    rate = (len(polls) - 1) / (polls[-1] - polls[0])
    assert 4.0 < rate <= 5.0, rate
    gaps = [b - a for a, b in itertools.pairwise(polls)]
    assert sorted(gaps)[len(gaps) // 2] >= 0.195         # median; single gaps carry the
    assert min(gaps) >= 0.1                             # emulator thread's read jitter
    await g.close()
    emu.stop()


@aio
async def test_silence_is_detected_within_the_derived_limit(cell):
    emu, g = start(cell, "grbl-mpos")
    await g.connect()
    await asyncio.sleep(0.3)
    emu.silent = True
    t0 = time.monotonic()
    while g.health().state is not HealthState.FAULT and time.monotonic() - t0 < 3:
        await asyncio.sleep(0.01)
    detected = time.monotonic() - t0
    assert g.lost_after == pytest.approx(0.5)
    assert detected < g.lost_after + 0.3
    assert g.health().detail.startswith("gantry: no status report for")
    assert "(limit 500 ms)" in g.health().detail
    with pytest.raises(DeviceLost, match="no status report"):
        await g.pose()
    emu.silent = False
    await g.reset()
    assert g.health().ok
    await g.close()
    emu.stop()


@aio
async def test_targets_outside_travel_send_nothing(cell):
    emu, g = start(cell, "grblhal-wpos")
    await g.connect()
    await g.home(timeout=20)
    n = len(emu.received)
    with pytest.raises(DeviceRefused, match=r"^gantry\.x: target x=2 m outside travel"):
        await g.move_to(Pose(2.0, 0.5, 0.3))
    with pytest.raises(DeviceRefused, match=r"^gantry\.yaw: target yaw=4 rad outside travel"):
        await g.move_to(Pose(0.5, 0.5, 0.3, 4.0))
    assert len(emu.received) == n
    await g.close()
    emu.stop()


@aio
async def test_a_stop_latches_until_release(cell):
    emu, g = start(cell, "grblhal-wpos")
    await g.connect()
    await g.home(timeout=20)
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.3, 0.3), speed=0.4, timeout=10))
    await asyncio.sleep(0.2)
    await g.stop("e-stop")
    t_stop = time.monotonic()
    with pytest.raises(DeviceError):
        await move
    with pytest.raises(DeviceLatched, match=r"^gantry: move to .* refused: stop latched"):
        await g.move_to(Pose(0.2, 0.2, 0.2))
    with pytest.raises(DeviceLatched, match=r"^gantry: homing refused"):
        await g.home()
    await asyncio.sleep(0.3)
    assert [r for r in emu.received if r.t > t_stop] == []
    g.release()
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    assert got.x == pytest.approx(0.2, abs=1e-4)
    assert next(r.line for r in emu.motion_lines if r.t > t_stop).startswith("G53G1X")
    await g.close()
    emu.stop()


@aio
async def test_homing_timeout_resets_the_cycle(cell):
    emu, g = start(cell, "grbl-mpos", emu={"settings": {**FAST, 25: 3000.0}})
    await g.connect()
    with pytest.raises(DeviceTimeout, match=r"no reply to '\$H'"):
        await g.home(timeout=0.5)
    await asyncio.sleep(0.2)
    assert emu.state == "Alarm" and not emu.homed       # the reset aborted homing: ALARM:6
    with pytest.raises(DeviceFault, match="ALARM:6 homing fail"):
        await g.pose()
    await g.close()
    emu.stop()


@pytest.mark.parametrize("how", ["cancel", "halt"])
@aio
async def test_homing_ended_by_the_host_stops_the_controller(cell, how):
    """A cancelled homing task (an operator's stop, a shutdown) or a halt during
    homing ends the cycle at the controller: GRBL ignores a feed hold while
    homing, so the driver resets (ALARM:6, homing lost), and nothing moves on."""
    emu, g = start(cell, "grbl-mpos", emu={"settings": {**FAST, 25: 3000.0}})
    await g.connect()
    homing = asyncio.create_task(g.home(timeout=30))
    await asyncio.sleep(0.4)
    with cell.lock:
        assert cell.gantry.moving                       # the cycle runs
    if how == "cancel":
        homing.cancel()
    else:
        await g.halt()
    with pytest.raises((asyncio.CancelledError, DeviceError)):
        await homing
    await asyncio.sleep(0.3)
    with cell.lock:
        assert not cell.gantry.moving
        p0 = dict(cell.gantry.position)
    await asyncio.sleep(0.5)
    with cell.lock:
        assert cell.gantry.position == p0               # it stays where it stopped
    assert not g.homed and emu.state == "Alarm"
    await g.close()
    emu.stop()


@aio
async def test_an_unasked_hold_is_a_fault(cell):
    emu, g = start(cell, "grbl-mpos", emu={"watchdog": 0.6})
    await g.connect()
    await g.home(timeout=20)
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.2, 0.3), speed=0.2, timeout=10))
    await asyncio.sleep(0.2)
    g._poller.cancel()                # the host stops polling, as if it hung
    await asyncio.sleep(1.2)
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.0
    assert emu.state == "Hold"
    g._quiet_from = time.monotonic()  # the host recovers and polls again
    g._poller = asyncio.create_task(g._poll())
    with pytest.raises(DeviceFault, match="feed hold nobody here asked for"):
        await move
    await g.reset()                   # soft reset from Hold:0: position kept
    assert g.homed and emu.state == "Idle"
    await g.close()
    emu.stop()


@aio
async def test_garbage_and_truncated_reports_are_survived(cell):
    emu, g = start(cell, "grbl-mpos")
    await g.connect()
    await g.home(timeout=20)
    emu.garbage()
    emu.truncate_next_status = True
    got = await g.move_to(Pose(0.3, 0.3, 0.3), timeout=5)
    await asyncio.sleep(0.5)
    assert got.z == pytest.approx(0.3, abs=1e-4)
    assert g.bad_lines >= 2 and g.health().ok
    await g.close()
    emu.stop()


@aio
async def test_missing_port_is_lost():
    g = GrblGantry("/dev/does-not-exist-zp")
    with pytest.raises(DeviceLost, match=r"^gantry: cannot open /dev/does-not-exist-zp"):
        await g.connect(timeout=0.3)


def test_poll_faster_than_5_hz_is_refused():
    with pytest.raises(ValueError, match=r"poll must be >= 0\.2 s"):
        GrblGantry("/dev/null", poll=0.04)
    assert math.isclose(GrblGantry("/dev/null", poll=0.4).lost_after, 1.0)
