"""Queued paths on CiA 402 drives (buffered set-points, change on set-point)
against emulated drives: in process on the virtual bus, in each drive
setting that changes how a buffered set-point runs, and in their own
processes on the relay bus."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import pytest
from realtime import aio, running
from test_drv_canopen402 import AXES, START, driver, start_drives, world_frame_axes

from drivers.canopen import cia402
from drivers.emulators.cia402 import DriveSettings
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched, DeviceTimeout
from drivers.gantry.base import Pose
from drivers.gantry.path import Waypoint

pytestmark = pytest.mark.timeout(120)

# lift, carry in two legs, lower: at W1 and W3 the axes that start (x, y; z) are held
# on the host until the others are within the zone; W2 every axis goes on: bit 9
PATH = [Waypoint(Pose(0.4, 0.2, 0.4, 0.5), 0.05), Waypoint(Pose(0.8, 0.45, 0.4, 0.5), 0.05),
        Waypoint(Pose(1.3, 0.7, 0.4, 0.5), 0.05), Waypoint(Pose(1.3, 0.7, 0.25, 0.5), 0.0)]
SETTINGS = {
    "change-on-set-point": DriveSettings(event_timer=10),
    "pass-at-end-velocity": DriveSettings(event_timer=10, end_velocity=True),
    "no-change-on-set-point": DriveSettings(event_timer=10, change_on_set_point=False),
    "on-change-tpdo": DriveSettings(event_timer=0),
}


class Recorder:
    """World (t, position, velocity) every ~2 ms, in a thread."""

    def __init__(self, cell) -> None:
        self.cell, self.rows, self._stop = cell, [], threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self.cell.lock:
                self.rows.append((time.monotonic(), dict(self.cell.gantry.position),
                                  self.cell.gantry.velocity()))
            time.sleep(0.002)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(1)

    def nearest(self, ax: str, value: float, before: float = float("inf")):
        rows = [r for r in self.rows if r[0] <= before]
        return min(rows, key=lambda r: abs(r[1][ax] - value))

    def first_reach(self, ax: str, value: float, tol: float = 2e-4) -> float:
        """When the axis first came within ``tol`` of ``value`` or crossed it
        (interpolated between samples: a passing axis moves mm per sample)."""
        for (t0, p0, _), (t1, p1, _) in zip(self.rows, self.rows[1:], strict=False):
            a, b = p0[ax] - value, p1[ax] - value
            if abs(a) <= tol:
                return t0
            if a * b < 0:
                return t0 + (t1 - t0) * a / (a - b)
        raise AssertionError(f"{ax} never reached {value}")


@contextlib.asynccontextmanager
async def gantry(settings: DriveSettings, **kw):
    cell = KinematicCell()
    cell.gantry.position.update(START)
    with running(cell):
        emu = start_drives(cell, f"zp-queue-{id(cell)}", settings)
        # silence limits for a loaded box: detection is measured in test_drv_canopen402
        g = driver(emu.channel, axes=world_frame_axes(), drive_heartbeat=0.2, lost_max=1.0,
                   deadman=1.5, **kw)
        try:
            await g.connect()
            await g.home()
            yield g, emu, cell
        finally:
            await g.close()
            emu.stop()


def set_points_after(emu, t: float) -> int:
    """Controlwords with a rising new set-point (bit 4) received after ``t``."""
    n = 0
    for ax in AXES:
        prev = 0
        for r in emu.motion_commands(ax):
            if r.index != 0x6040:
                continue
            if r.t > t and r.value & cia402.CW_NEW_SET_POINT and not prev & \
                    cia402.CW_NEW_SET_POINT:
                n += 1
            prev = r.value
    return n


@pytest.mark.parametrize("setting", sorted(SETTINGS))
@aio
async def test_a_queued_path_reaches_every_waypoint_in_each_drive_setting(setting):
    async with gantry(SETTINGS[setting]) as (g, _emu, cell):
        t0 = time.monotonic()
        m = await g.queue(PATH, timeout=5)
        assert list(m.arrivals) == sorted(m.arrivals) and len(m.arrivals) == 4
        got, at = [], []
        for i in range(4):
            got.append(await m.wait(i))
            at.append(time.monotonic() - t0)
        for w, p in zip(PATH, got, strict=True):
            assert p.as_tuple() == pytest.approx(w.pose.as_tuple(), abs=1e-4)
        with cell.lock:
            assert cell.gantry.position == pytest.approx(
                dict(zip(AXES, PATH[-1].pose.as_tuple(), strict=True)), abs=2e-4)
        # the prediction (host planner) is within 0.3 s of the drives (load: generous)
        assert at[-1] == pytest.approx(m.arrivals[-1], abs=0.3)
        # nothing buffered is left: a move after the path goes straight there
        assert (await g.move_to(Pose(0.6, 0.4, 0.3, 0.0))).x == pytest.approx(0.6, abs=2e-4)


@pytest.mark.parametrize("setting", ["change-on-set-point", "pass-at-end-velocity"])
@aio
async def test_change_on_set_point_passes_a_waypoint_at_speed(setting):
    async with gantry(SETTINGS[setting]) as (g, emu, cell):
        with Recorder(cell) as rec:
            m = await g.queue(PATH, timeout=5)
            await m.wait()
        _, _, v = rec.nearest("x", 0.8)
        assert v["x"] > 0.3 and v["y"] > 0.15                  # through W2, not stopped
        bit9 = [r for ax in ("x", "y") for r in emu.motion_commands(ax)
                if r.index == 0x6040 and r.value & cia402.CW_CHANGE_ON_SET_POINT]
        assert bit9, "no set-point asked to pass its predecessor"
        # x and y start the carry before z is up (the zone of W1), z the descent
        # before x and y have stopped (W3)
        t_up = rec.first_reach("z", 0.4, tol=1e-4)
        assert rec.first_reach("x", 0.401, tol=1e-3) < t_up
        t_there = rec.first_reach("x", 1.3, tol=1e-4)
        assert rec.first_reach("z", 0.399, tol=1e-3) < t_there


@aio
async def test_a_drive_without_change_on_set_point_stops_at_each_waypoint():
    async with gantry(SETTINGS["no-change-on-set-point"]) as (g, _emu, cell):
        with Recorder(cell) as rec:
            m = await g.queue(PATH, timeout=5)
            end = await m.wait()
        assert end.as_tuple() == pytest.approx(PATH[-1].pose.as_tuple(), abs=1e-4)
        near = [r for r in rec.rows if abs(r[1]["x"] - 0.8) < 2e-3 and abs(r[1]["y"] - 0.45) < 2e-3]
        assert near and min(max(abs(v[ax]) for ax in AXES) for _, _, v in near) < 0.01


@aio
async def test_the_axes_of_a_segment_arrive_together():
    async with gantry(SETTINGS["change-on-set-point"]) as (g, _emu, cell):
        with Recorder(cell) as rec:
            m = await g.queue(PATH, timeout=5)
            await m.wait()
        # W2: x and y pass it together, W3: they stop there together (within 25 ms)
        for w, tol in ((PATH[1], 2e-3), (PATH[2], 2e-4)):
            t = [rec.first_reach(ax, getattr(w.pose, ax), tol=tol) for ax in ("x", "y")]
            assert abs(t[0] - t[1]) < 0.025


@pytest.mark.parametrize("how", ["stop", "halt"])
@aio
async def test_a_stop_ends_the_path_and_no_buffered_set_point_runs_after_it(how):
    async with gantry(SETTINGS["change-on-set-point"]) as (g, emu, cell):
        slow = [Waypoint(Pose(0.9, 0.5, 0.3, 0.5), 0.05), Waypoint(Pose(1.3, 0.8, 0.35, 0.5)),
                Waypoint(Pose(0.5, 0.8, 0.35, 0.5))]
        m = await g.queue(slow, speed=0.1, timeout=30)
        for _ in range(2000):                       # the second set-point waits in x's drive
            if emu.drives["x"].pending is not None:
                break
            await asyncio.sleep(0.005)
        assert emu.drives["x"].pending is not None
        t_stop = time.monotonic()
        await (g.stop("stop in a path") if how == "stop" else g.halt())
        for i in range(3):
            with pytest.raises(DeviceError):
                await m.wait(i)
        await asyncio.sleep(1.0)                    # the halt ramp has ended
        with cell.lock:
            rest = dict(cell.gantry.position)
        await asyncio.sleep(0.5)
        with cell.lock:
            assert cell.gantry.position == rest, "a buffered set-point ran after the stop"
        assert set_points_after(emu, t_stop) == 0
        assert rest["x"] < 0.9                      # stopped in the first segment
        if how == "stop":
            with pytest.raises(DeviceLatched):
                await g.queue([Pose(0.5, 0.5, 0.3)])
            assert set_points_after(emu, t_stop) == 0
            g.release()
        # the next path starts with "change set immediately": the old buffer is gone
        with Recorder(cell) as rec:
            m = await g.queue([Pose(0.3, 0.3, 0.3, 0.5)], timeout=10)
            await m.wait()
        assert max(p["x"] for _, p, _ in rec.rows) <= rest["x"] + 1e-6


@aio
async def test_a_drive_fault_mid_path_ends_it_naming_the_axis():
    async with gantry(SETTINGS["change-on-set-point"]) as (g, emu, _cell):
        m = await g.queue(PATH, speed=0.2, timeout=10)
        await m.wait(0)
        emu.inject_following_error("y")
        with pytest.raises(DeviceFault, match=r"^gantry\.y: .*0x8611"):
            await m.wait()
        assert len(m.reached) < 4


@aio
async def test_a_drive_that_never_reaches_times_out_naming_it():
    async with gantry(SETTINGS["change-on-set-point"]) as (g, emu, cell):
        with cell.lock:
            z = cell.gantry.position["z"]
        # z blocked: the drive commands it, the axis creeps and never gets there
        cell.gantry.follow(lambda: {"z": (z, 1e-4)})
        t0 = time.monotonic()
        m = await g.queue(PATH[:2], timeout=0.5)
        with pytest.raises(DeviceTimeout, match=r"^gantry\.z: path waypoint 0 .*0\.5 s"):
            await m.wait()
        assert time.monotonic() - t0 < m.arrivals[0] + 0.5 + 1.0
        for _ in range(200):                  # the halt frame is on its way to the drive
            halts = [r for r in emu.motion_commands("x") if r.index == 0x6040
                     and r.value & cia402.CW_HALT]
            if halts:
                break
            await asyncio.sleep(0.005)
        assert halts, "a timed-out path was not halted"


@aio
async def test_a_queued_path_on_drives_in_their_own_processes():
    from test_canopen_processes import axes as process_axes

    from drivers.emulators.cia402_process import DriveProcesses
    from drivers.gantry.canopen402 import Canopen402Gantry

    cell = KinematicCell()
    cell.gantry.position.update(START)
    with running(cell):
        dp = DriveProcesses(cell, home_positions={"z": 0.3},
                            settings=DriveSettings(event_timer=10))
        with dp:
            g = Canopen402Gantry(axes=process_axes(), interface=dp.interface,
                                 channel=dp.channel, sdo_timeout=0.3, drive_heartbeat=0.1,
                                 lost_max=0.5, deadman=1.0)
            try:
                await g.connect()
                await g.home(timeout=20)
                m = await g.queue(PATH, timeout=5)
                for i, w in enumerate(PATH):
                    assert (await m.wait(i)).as_tuple() == pytest.approx(w.pose.as_tuple(),
                                                                         abs=1e-4)
                with cell.lock:
                    assert cell.gantry.position == pytest.approx(
                        dict(zip(AXES, PATH[-1].pose.as_tuple(), strict=True)), abs=5e-4)
            finally:
                await g.close()
