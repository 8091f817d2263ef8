"""The CiA 402 gantry driver against drives in their own processes, on the
loopback relay bus, with the world following the drives through shared memory."""

from __future__ import annotations

import asyncio
import os
import time

import pytest
from realtime import aio, running
from test_drv_canopen402 import AXES, SCALES, START, Sampler, line_metrics

from drivers.canopen import cia402
from drivers.canopen.udpbus import RelayHub, UdpRelayBus
from drivers.emulators.cia402 import DriveSettings
from drivers.emulators.cia402_process import DriveProcesses
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched
from drivers.gantry.base import MotionLimits, Pose
from drivers.gantry.canopen402 import AxisConfig, Canopen402Gantry
from drivers.health import HealthState

pytestmark = pytest.mark.timeout(120)
SWITCH_Z = 0.3


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update(START)
    with running(world):
        yield world


@pytest.fixture(params=["timer-10ms", "on-change"])
def event_timer(request):
    return {"timer-10ms": 0.01, "on-change": 0.0}[request.param]


@pytest.fixture
def drives(cell):
    dp = DriveProcesses(cell, home_positions={"z": SWITCH_Z},
                        settings=DriveSettings(event_timer=10))
    with dp:
        yield dp


def axes() -> dict[str, AxisConfig]:
    """x, y, yaw: method 37 at START; z: method 19 on its switch, so the
    driver counts in the world's frame."""
    out = {ax: AxisConfig(k + 1, SCALES[ax], homing_method=37, home_offset=START[ax])
           for k, ax in enumerate(AXES)}
    out["z"] = AxisConfig(3, SCALES["z"], homing_method=19, home_offset=SWITCH_Z,
                          homing_speeds=(0.2, 0.02), homing_acceleration=2.0)
    return out


def driver(drives, **kw) -> Canopen402Gantry:
    # silence limits generous for a loaded 2-core box: detection speed is
    # measured against the in-process drives (test_drv_canopen402.py)
    return Canopen402Gantry(axes=axes(), interface=drives.interface, channel=drives.channel,
                            sdo_timeout=0.3, drive_heartbeat=0.1, lost_max=0.5, deadman=1.0,
                            **kw)


def test_relay_bus_carries_frames_between_members_in_order():
    hub = RelayHub().start()
    a, b, c = (UdpRelayBus(hub.channel) for _ in range(3))
    try:
        import can
        time.sleep(0.05)
        for k in range(50):
            a.send(can.Message(arbitration_id=0x181, data=bytes([k, 1, 2]),
                               is_extended_id=False))
        for bus in (b, c):
            got = [bus.recv(1.0) for _ in range(50)]
            assert [m.data[0] for m in got] == list(range(50))
            assert all(m.arbitration_id == 0x181 and len(m.data) == 3 for m in got)
        assert a.recv(0.1) is None                 # not its own frames back
    finally:
        for bus in (a, b, c):
            bus.shutdown()
        hub.stop()


@aio
async def test_drives_in_their_own_processes_home_and_move_a_straight_line(drives, cell,
                                                                           event_timer):
    assert all(pid != os.getpid() for pid in drives.pids.values())
    assert len(set(drives.pids.values())) == 4
    g = driver(drives, tpdo_event_timer=event_timer,
               limits=MotionLimits(v_xy=1.5, a_xy=6.0, v_z=0.8, a_z=4.0, v_yaw=3.0,
                                   a_yaw=10.0))
    await g.connect()
    assert drives.value("x", 0x1800, 5) == round(event_timer * 1e3)
    assert drives.value("z", 0x1A00, 1) == 0x60410010
    await g.home(timeout=20)
    with cell.lock:
        w = dict(cell.gantry.position)
    assert w["z"] == pytest.approx(SWITCH_Z, abs=2e-3)     # z sought its switch
    assert (await g.pose()).as_tuple() == pytest.approx(tuple(w[a] for a in AXES), abs=5e-4)
    start = w
    target = Pose(1.2, 0.7, 0.45, -0.4)
    with Sampler(cell) as s:
        got = await g.move_to(target, speed=0.8, timeout=10)
    assert got.as_tuple() == pytest.approx(target.as_tuple(), abs=2e-4)
    end = dict(zip(AXES, target.as_tuple(), strict=True))
    with cell.lock:
        assert cell.gantry.position == pytest.approx(end, abs=2e-4)
    spread, dev = line_metrics(s.rows, start, end)
    # drives with their own clocks arrive together, and the path stays near
    # the line; the bounds are looser than in-process (typically 2-6 ms and
    # 1-6 mm, 28 mm seen once at load 5 on a 2-core box) because the world
    # sees each drive as of its process's last step, and a busy machine
    # delays a process by milliseconds; the tight bounds are in-process
    assert spread < 0.05
    assert dev < 0.05
    await g.close()


@aio
async def test_stop_latch_across_processes_and_a_reboot_detected(drives, cell):
    g = driver(drives)
    await g.connect()
    await g.home(timeout=20)
    move = asyncio.create_task(g.move_to(Pose(1.5, 1.2, 0.5, 0.0), speed=0.3, timeout=10))
    await asyncio.sleep(0.3)
    t_stop = time.monotonic()
    await g.stop("test")
    with pytest.raises(DeviceError, match="stopped by stop"):
        await move
    with pytest.raises(DeviceLatched):
        await g.move_to(Pose(0.5, 0.5, 0.3))
    await asyncio.sleep(0.5)
    for ax in AXES:
        after = [r for r in drives.motion_commands(ax) if r.t >= t_stop]
        assert [r.index for r in after] == [0x6040, 0x607A]      # one RPDO: the halt
        assert after[0].value & cia402.CW_HALT
    with cell.lock:
        assert not cell.gantry.moving
    g.release()
    await g.move_to(Pose(0.5, 0.5, 0.3), timeout=10)
    drives.reboot("x")                                       # a drive restarts mid-run
    for _ in range(200):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert g.health().detail.startswith("gantry.x: boot-up")
    assert not g.homed
    with pytest.raises(DeviceFault, match=r"^gantry\.x: boot-up"):
        await g.pose()
    await g.close()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"    # a zombie has ended
    except FileNotFoundError:
        return False


def test_drive_processes_end_with_the_process_that_started_them():
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = ("import json, time\n"
              "from drivers.emulators.standin import KinematicCell\n"
              "from drivers.emulators.cia402_process import DriveProcesses\n"
              "dp = DriveProcesses(KinematicCell(), nodes={'x': 1, 'y': 2}).start()\n"
              "print(json.dumps(list(dp.pids.values()) + [dp._hub.proc.pid]), flush=True)\n"
              "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              text=True, cwd=root, env=os.environ | {"PYTHONPATH": str(root)})
    try:
        pids = json.loads(parent.stdout.readline())
        assert len(pids) == 3 and all(_alive(p) for p in pids)
    finally:
        parent.kill()                       # SIGKILL: no clean-up runs in the parent
        parent.wait()
        parent.stdout.close()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids)
