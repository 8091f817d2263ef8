"""The frame check: what a broken camera delivers is never planned on, never
stored as an attempt, never advances the belt unseen, and shows in status."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from cellkit import kinematic_supervisor
from test_stop_contract import _until, _up

from zenpickd.perception.frames import FrameLimits, check_frame

LIM = FrameLimits(min_range=0.4, max_range=4.0, min_valid=0.3, shape=(48, 64))


def good(shape=(48, 64)) -> np.ndarray:
    return np.full(shape, 2.0, np.float32)


@pytest.mark.parametrize("fill", [np.inf, -np.inf, np.nan, np.finfo(np.float32).max, 5.0,
                                  0.1, 0.0, -1.0],
                         ids=["inf", "-inf", "nan", "f32max", "beyond-range", "too-near",
                              "zero", "negative"])
def test_a_frame_of_unusable_readings_is_refused(fill):
    c = check_frame(np.full((48, 64), fill, np.float32), LIM)
    assert not c.ok and "0.0 % of the depth frame is valid" in c.reason


def test_saturated_uint16_reads_invalid_not_far():
    d = np.full((48, 64), 2000, np.uint16)
    d[10:20, 10:20] = 65535                      # saturated object tops
    c = check_frame(d, LIM)
    assert c.ok and c.depth.dtype == np.float32
    assert np.all(c.depth[10:20, 10:20] == 0.0)   # unknown, not a far flat belt
    assert c.depth[0, 0] == pytest.approx(2.0)
    assert c.valid == pytest.approx(1 - 100 / (48 * 64))


def test_readings_beyond_the_range_become_invalid_and_the_rest_passes():
    d = good()
    d[:, :20] = 9.0
    c = check_frame(d, LIM)
    assert c.ok and np.all(c.depth[:, :20] == 0) and np.all(c.depth[:, 20:] == 2.0)
    d[:, :50] = np.nan                            # now under 30 % valid
    assert not check_frame(d, LIM).ok


@pytest.mark.parametrize("shape", [(10, 10), (24, 32), (96, 128)])
def test_a_frame_of_another_size_than_the_calibrations_is_refused(shape):
    c = check_frame(good(shape), LIM)
    assert not c.ok and c.depth is None
    assert f"{shape[1]}x{shape[0]} px, the calibration's is 64x48" in c.reason


def test_the_input_frame_is_not_modified():
    d = good()
    d[0, 0] = np.nan
    check_frame(d, LIM)
    assert np.isnan(d[0, 0])


@pytest.mark.parametrize("mode", ["continuous", "clean"])
def test_the_daemon_stores_nothing_from_bad_frames_and_faults_after_a_run_of_them(tmp_path,
                                                                                  mode):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, cell={"mode": mode},
                                          frames={"fault_after": 6})
        run = await _up(sup)
        world._depth[:] = np.nan                   # the camera delivers NaN
        belt0 = world.belt_position
        await sup.rpc_start()
        await _until(lambda: sup.stats.bad_frames >= 3, "bad frames")
        st = await sup.rpc_status()
        assert st["drivers"]["camera"]["state"] == "degraded"
        assert "bad frames in a row" in st["drivers"]["camera"]["detail"]
        await _until(lambda: sup.state.label == "fault", "fault after 6 bad frames")
        assert sup.fault.startswith("camera: 6 bad depth frames in a row: bad_frame: only 0.0 %")
        assert sup.stats.total_attempts == 0 and sup.stats.picks == 0
        assert not [c for c in world.commands if c.kind == "gripper"]   # no pick was tried
        if mode == "clean":
            assert world.belt_position == belt0       # never advanced unseen
        n = await sup.in_store(sup.store.count)
        assert n == 0
        # a good frame again: reset (once the faulted job has ended; before, start is
        # refused with "try again"), and attempts are stored
        world._depth[:] = 2.0
        await _until(lambda: sup._job_task is None, "the faulted job to end")
        await sup.rpc_start()
        await _until(lambda: sup.stats.picks >= 2, "picks from good frames")
        assert sup.stats.bad_frames_in_a_row == 0
        await sup.rpc_stop()
        sup.request_stop()
        await run

    asyncio.run(main())


def test_frames_of_another_size_than_the_calibration_file_says_are_never_planned(tmp_path):
    from zenpickd.calibration import ProjectiveCalibration

    async def main():
        sup, world = kinematic_supervisor(tmp_path, frames={"fault_after": 4})
        sup.cfg.cell.state_dir.mkdir(parents=True)
        # a map whose 64 x 48 image covers the 1.5 x 1.0 m grid: x = 1.5 u / 64,
        # y = v / 48, z = 1 - 1/z' (the belt at 1 m)
        m = np.array([[1.5 / 64, 0, 0, 0], [0, 1 / 48, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]])
        ProjectiveCalibration(matrix=m, rms=0.0, max_residual=0.0,
                              image_size=(48, 64)).save(sup.cfg.calibration_path)
        run = await _up(sup)
        assert sup.picker.frame_limits.shape == (48, 64)
        world._depth = np.full((24, 32), 2.0, np.float32)     # a QVGA-like half frame
        await sup.rpc_start()
        await _until(lambda: sup.state.label == "fault", "fault")
        assert "32x24 px, the calibration's is 64x48" in sup.fault
        assert sup.stats.total_attempts == 0
        sup.request_stop()
        await run

    asyncio.run(main())


def test_the_calibration_file_keeps_its_image_size(tmp_path):
    from zenpickd.calibration import ProjectiveCalibration

    p = tmp_path / "c.json"
    ProjectiveCalibration(matrix=np.eye(4), rms=0.001, max_residual=0.002,
                          image_size=(480, 640)).save(p)
    assert ProjectiveCalibration.load(p).image_size == (480, 640)


def test_a_frame_blind_over_the_belt_is_refused_after_projection():
    from zenpickd.perception.frames import heightmap_check

    unknown = np.zeros((200, 300), bool)
    assert heightmap_check(unknown, LIM) == ""
    unknown[:, :160] = True                       # 53 % of the grid unknown
    assert "53 % of the working area is unknown" in heightmap_check(unknown, LIM)


def test_the_daemon_treats_a_belt_it_cannot_see_as_a_bad_frame(tmp_path):
    """Valid pixels around, none over the belt: the heightmap is mostly unknown;
    nothing is attempted and clean mode does not advance the belt unseen."""
    async def main():
        sup, world = kinematic_supervisor(tmp_path, cell={"mode": "clean"},
                                          frames={"fault_after": 5})
        run = await _up(sup)
        plan = sup.planner.plan

        def blind(depth, model, rng):
            p = plan(depth, model, rng)
            p.unknown = np.ones((200, 300), bool)
            return p

        sup.planner.plan = blind
        belt0 = world.belt_position
        await sup.rpc_start()
        await _until(lambda: sup.state.label == "fault", "fault after 5 blind frames")
        assert "of the working area is unknown" in sup.fault
        assert sup.stats.total_attempts == 0 and world.belt_position == belt0
        sup.request_stop()
        await run

    asyncio.run(main())
