"""A queued path streamed to the GRBL emulator (character counting) through a pty:
the firmware's look-ahead blends its corners by the junction deviation ``$11``,
tested at the 1.1h default (0.010 mm), at 0 (exact stop) and at a large value."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from realtime import aio, running

from drivers.emulators.grbl import GrblEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched, DeviceTimeout
from drivers.gantry import grbl_plan
from drivers.gantry.base import Pose
from drivers.gantry.grbl import GrblGantry
from drivers.gantry.path import Waypoint

pytestmark = pytest.mark.timeout(120)
FAST = {24: 6000.0, 25: 30000.0, 26: 10}        # quick homing for tests
START = Pose(0.3, 0.3, 0.2)
ZIGZAG = [Waypoint(Pose(0.3, 0.3, 0.5), 0.05),   # lift
          Waypoint(Pose(1.0, 0.6, 0.5), 0.05),   # carry
          Waypoint(Pose(1.2, 1.0, 0.5), 0.05),   # corner
          Pose(1.2, 1.0, 0.2)]                   # down


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.1, "y": 1.3, "z": 0.6, "yaw": 0.0})
    with running(world):
        yield world


async def started(cell, deviation: float, firmware: str = "grbl"
                  ) -> tuple[GrblEmulator, GrblGantry]:
    """A homed 1.1h (3 axes, 128-byte RX) or grblHAL (4 axes) gantry at START;
    ``deviation`` the controller's junction deviation $11 (mm)."""
    base = {**FAST, 23: 1, 10: 1} if firmware == "grbl" else {**FAST, 23: 9, 10: 511}
    emu = GrblEmulator(cell, firmware=firmware, settings=base | {11: deviation},
                       boot_delay=0.3)
    emu.start()
    # a looser silence limit for a loaded box: detection is measured in test_drv_grbl
    g = GrblGantry(emu.port, axes="xyz" if firmware == "grbl" else "xyza", lost_after=2.0)
    await g.connect()
    await g.home(timeout=30)
    await g.move_to(START, timeout=10)
    return emu, g


async def finish(emu: GrblEmulator, g: GrblGantry) -> None:
    await g.close()
    emu.stop()


def world_xyz(cell) -> tuple[float, float, float]:
    with cell.lock:
        p = cell.gantry.position
        return (p["x"], p["y"], p["z"])


@pytest.mark.parametrize("deviation", [0.010, 0.5])
@aio
async def test_a_streamed_path_passes_its_corners_without_stopping(cell, deviation):
    emu, g = await started(cell, deviation)
    try:
        n_before = len(emu.planner.junctions)
        m = await g.queue(ZIGZAG, timeout=5)
        for i, w in enumerate(ZIGZAG):
            want = w.pose if isinstance(w, Waypoint) else w
            got = await m.wait(i)
            assert got.as_tuple() == pytest.approx(want.as_tuple(), abs=2e-5)
        assert world_xyz(cell) == pytest.approx((1.2, 1.0, 0.2), abs=2e-5)
        speeds = emu.planner.junctions[n_before:]
        assert len(speeds) == 4 and speeds[-1] == 0.0
        # corners passed at speed (mm/s); a larger $11 passes them faster
        assert min(speeds[:3]) > (10.0 if deviation < 0.1 else 100.0), speeds
        # one line per waypoint and the final dwell; none sent one at a time
        sent = [r.line for r in emu.received[-5:]]
        assert [ln.startswith("G53G1") for ln in sent] == [True] * 4 + [False]
        assert g.rx_high > 2 * 40                 # several lines in flight at once
    finally:
        await finish(emu, g)


@aio
async def test_junction_deviation_zero_stops_at_every_corner(cell):
    emu, g = await started(cell, 0.0)
    try:
        n_before = len(emu.planner.junctions)
        m = await g.queue(ZIGZAG, timeout=5)
        end = await m.wait()
        assert end.as_tuple() == pytest.approx((1.2, 1.0, 0.2, 0.0), abs=2e-5)
        assert emu.planner.junctions[n_before:] == [0.0, 0.0, 0.0, 0.0]
    finally:
        await finish(emu, g)


@aio
async def test_a_straight_continuation_never_slows_even_at_zero_deviation(cell):
    emu, g = await started(cell, 0.0)
    try:
        n_before = len(emu.planner.junctions)
        line = [Waypoint(Pose(0.3 + 0.1 * k, 0.3, 0.2), 0.01) for k in range(1, 6)]
        await (await g.queue(line, timeout=5)).wait()
        speeds = emu.planner.junctions[n_before:]
        assert min(speeds[:-1]) > 500.0, speeds          # mm/s: planner.c "straight line"
    finally:
        await finish(emu, g)


@aio
async def test_a_blend_zero_waypoint_is_an_exact_stop(cell):
    emu, g = await started(cell, 0.5)
    try:
        n_before = len(emu.planner.junctions)
        wps = [Waypoint(ZIGZAG[0].pose, 0.05), Waypoint(ZIGZAG[1].pose, 0.0), ZIGZAG[2]]
        await (await g.queue(wps, timeout=5)).wait()
        speeds = emu.planner.junctions[n_before:]
        assert speeds[0] > 100.0 and speeds[1] == 0.0, speeds
    finally:
        await finish(emu, g)


@aio
async def test_the_stream_keeps_the_rx_buffer_and_loses_no_byte(cell):
    """30 waypoints (more than the 15 planner blocks and the 128-byte RX buffer)."""
    emu, g = await started(cell, 0.010)
    try:
        wps = [Waypoint(Pose(0.3 + 0.03 * k, 0.3 + 0.02 * (k % 2), 0.2), 0.01)
               for k in range(1, 31)]
        n0, q0, t0 = len(emu.received), len(emu.realtime), time.monotonic()
        m = await g.queue(wps, timeout=5)
        end = await m.wait()
        polls = sum(1 for _, b in emu.realtime[q0:] if b == 0x3F)
        assert polls <= 5.0 * (time.monotonic() - t0) + 1      # no more than the 5 Hz poll
        assert end.as_tuple() == pytest.approx(wps[-1].pose.as_tuple(), abs=2e-5)
        assert len(m.reached) == 30
        assert emu.rx_dropped == 0 and emu.rx_high <= 128
        assert 80 < g.rx_high <= 127, g.rx_high                  # streamed, and in bounds
        got = [r.line for r in emu.received[n0:]]
        assert len(got) == 31 and got[-1] == "G4P0.01"           # every line, once
    finally:
        await finish(emu, g)


@pytest.mark.parametrize("how", ["stop", "halt"])
@aio
async def test_a_stop_in_a_path_empties_the_planner_and_nothing_moves(cell, how):
    emu, g = await started(cell, 0.010)
    try:
        wps = [Waypoint(Pose(1.3, 0.3, 0.2), 0.05), Waypoint(Pose(1.3, 1.2, 0.2), 0.05),
               Waypoint(Pose(0.3, 1.2, 0.2), 0.05), Pose(0.3, 0.3, 0.2)]
        bad = g.bad_lines
        m = await g.queue(wps, speed=0.1, timeout=30)
        t_end = time.monotonic() + 5
        while world_xyz(cell)[0] < 0.5 and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        t_stop = time.monotonic()
        await (g.stop("operator") if how == "stop" else g.halt())
        for i in range(4):
            with pytest.raises(DeviceError):
                await m.wait(i)
        assert emu.planner.blocks == [] and not emu.planner.busy
        here = world_xyz(cell)
        await asyncio.sleep(0.6)
        assert world_xyz(cell) == pytest.approx(here, abs=1e-9)
        assert [r for r in emu.motion_lines if r.t > t_stop] == []
        assert g.bad_lines == bad            # replies of flushed lines: none stray
        if how == "stop":
            with pytest.raises(DeviceLatched):
                await g.queue(wps)
            assert [r for r in emu.motion_lines if r.t > t_stop] == []
    finally:
        await finish(emu, g)


@aio
async def test_an_error_on_a_streamed_line_ends_the_path_with_a_fault(cell):
    emu, g = await started(cell, 0.010)
    try:
        emu.corrupt_line = len(emu.received) + 2             # the third streamed line
        m = await g.queue(ZIGZAG, speed=0.3, timeout=5)
        with pytest.raises(DeviceFault, match=r"streamed line 3 'G53G1X-500\.000Y-500\.000"
                                              r"Z-300\.000F\d+' \(waypoint 2\): error:1 "):
            await m.wait()
        assert emu.planner.blocks == []
        here = world_xyz(cell)
        n = len(emu.motion_lines)
        await asyncio.sleep(0.5)
        assert world_xyz(cell) == pytest.approx(here, abs=1e-9)
        assert len(emu.motion_lines) == n
    finally:
        await finish(emu, g)


@aio
async def test_a_path_the_controller_never_runs_times_out():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.1, "y": 1.3, "z": 0.6, "yaw": 0.0})
    frozen = threading.Event()
    thread = threading.Thread(target=world.run_realtime, args=(frozen,), daemon=True)
    thread.start()
    emu, g = await started(world, 0.010)
    try:
        frozen.set()                      # the axes stand still from now on
        thread.join(2)
        t0 = time.monotonic()
        m = await g.queue(ZIGZAG, timeout=0.5)
        with pytest.raises(DeviceTimeout, match=r"path waypoint 0 .* not reached within"):
            await m.wait()
        took = time.monotonic() - t0
        assert m.arrivals[0] + 0.5 <= took < m.arrivals[0] + 0.5 + 8.0
    finally:
        await finish(emu, g)


@aio
async def test_grblhal_streams_a_four_axis_path_through_its_larger_buffer(cell):
    emu, g = await started(cell, 0.010, firmware="grblhal")
    try:
        assert (g.planner_blocks, g.rx_buffer) == (35, 1024)
        wps = [Waypoint(Pose(0.3 + 0.04 * k, 0.3, 0.2, 0.1 * (k % 3)), 0.01)
               for k in range(1, 21)]
        end = await (await g.queue(wps, timeout=5)).wait()
        assert end.as_tuple() == pytest.approx(wps[-1].pose.as_tuple(), abs=1e-4)
        assert emu.rx_dropped == 0 and g.rx_high > 128      # more than 1.1h's window
    finally:
        await finish(emu, g)


@pytest.mark.parametrize("deviation", [0.0, 0.010, 1.0])
@aio
async def test_queued_is_not_slower_than_sequential_moves(cell, deviation):
    """Wall time of ZIGZAG queued vs. four move_to (docs/protocols/serial-gantry.md)."""
    emu, g = await started(cell, deviation)
    try:
        t0 = time.monotonic()
        m = await g.queue(ZIGZAG, timeout=5)
        await m.wait()
        queued = time.monotonic() - t0
        # the prediction: never later than the emulated controller can be; on a
        # loaded machine the emulator's real-time loop may run behind it
        assert m.arrivals[-1] - 0.25 <= queued <= m.arrivals[-1] + 1.0
        await g.move_to(START, timeout=10)
        t0 = time.monotonic()
        for w in ZIGZAG:
            await g.move_to(w.pose if isinstance(w, Waypoint) else w, timeout=10)
        sequential = time.monotonic() - t0
        print(f"$11={deviation}: queued {queued:.3f} s (predicted {m.arrivals[-1]:.3f}), "
              f"sequential {sequential:.3f} s")
        assert queued < sequential + 0.1
    finally:
        await finish(emu, g)


def test_passing_is_decided_from_the_line_the_machine_is_on():
    tol = [0.02, 0.02, 0.02]
    start, pts = (0.0, 0.0, 0.0), [(100.0, 0.0, 0.0), (100.0, 50.0, 0.0), (0.0, 50.0, 0.0)]
    assert grbl_plan.passed((60.0, 0.0, 0.0), start, pts, 0, tol) == 0
    assert grbl_plan.passed((100.0, 0.01, 0.0), start, pts, 0, tol) == 1     # at the corner
    assert grbl_plan.passed((100.0, 20.0, 0.0), start, pts, 0, tol) == 1
    assert grbl_plan.passed((40.0, 50.0, 0.0), start, pts, 0, tol) == 2      # never the last
    # a reversal: on the way back the machine is on both lines: late, never early
    back = [(100.0, 0.0, 0.0), (20.0, 0.0, 0.0), (20.0, 30.0, 0.0)]
    assert grbl_plan.passed((50.0, 0.0, 0.0), start, back, 0, tol) == 0
    assert grbl_plan.passed((20.0, 10.0, 0.0), start, back, 0, tol) == 2


def test_the_prediction_follows_the_junction_deviation():
    rates, accels = [120000.0] * 3, [10000.0] * 3
    corner = [(500.0, 0.0, 0.0), (500.0, 500.0, 0.0)]
    feeds = [120000.0, 120000.0]
    t = {dev: grbl_plan.predict((0.0, 0.0, 0.0), corner, feeds, [False, False], rates,
                                accels, dev)
         for dev in (0.0, 0.01, 1.0, 100.0)}
    # rest to rest: 500 mm at 2000 mm/s, 10 m/s^2 -> 0.25 + 0.2 s per leg
    assert t[0.0] == pytest.approx([0.45, 0.9], abs=1e-9)
    assert t[0.0][1] > t[0.01][1] > t[1.0][1] > t[100.0][1]
    # a straight continuation runs through at the feed: 1000 mm in 0.5 + 0.2 s
    line = [(500.0, 0.0, 0.0), (1000.0, 0.0, 0.0)]
    assert grbl_plan.predict((0.0, 0.0, 0.0), line, feeds, [False, False], rates, accels,
                             0.0)[1] == pytest.approx(0.7, abs=1e-9)
    # stopped at the first (a dwell there): rest to rest again, plus the dwell
    assert grbl_plan.predict((0.0, 0.0, 0.0), line, feeds, [True, False], rates, accels,
                             1.0, dwell=0.01)[1] == pytest.approx(0.91, abs=1e-9)
