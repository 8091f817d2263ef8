"""Sim backends: lockstep moves, typed errors, e-stop, a pick through the interfaces,
calibration and the stage-1 loop in the sim."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.camera.sim import SimCamera
from drivers.errors import DeviceFault, DeviceRefused, DeviceTimeout
from drivers.gantry.base import Pose
from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.plc.sim import SimPlc
from drivers.sim.config import CameraConfig, WorldConfig
from drivers.sim.lockstep import SimClock
from drivers.sim.waste import ObjectMix, Part, WasteSpec
from drivers.sim.world import World

EMPTY = ObjectMix(count=0, kinds={})


async def _devices(w):
    devs = SimCamera(w), SimGantry(w), SimGripper(w), SimPlc(w)
    await devs[0].open()
    for d in devs[1:]:
        await d.connect()
    return devs


def test_move_steps_world_until_done_and_refuses_bad_targets():
    w = World(seed=0, objects=EMPTY)

    async def main():
        _, g, _, _ = await _devices(w)
        with pytest.raises(DeviceRefused, match="not homed"):
            await g.move_to(Pose(0.5, 0.5, 0.3))
        await g.home()
        t0 = w.t
        p = await g.move_to(Pose(0.2, 0.4, 0.3, 0.5))
        assert (p.x, p.y, p.z, p.yaw) == pytest.approx((0.2, 0.4, 0.3, 0.5), abs=1e-9)
        assert w.t > t0 and not w.gantry.moving
        with pytest.raises(DeviceRefused, match=r"gantry\.z.*z=1\.5"):
            await g.move_to(Pose(0.5, 0.5, 1.5))
        with pytest.raises(DeviceTimeout, match="gantry"):
            await g.move_to(Pose(1.6, 1.4, 0.3), timeout=0.1)
    asyncio.run(main())


def test_estop_refuses_moves_and_belt():
    w = World(seed=0, objects=EMPTY)

    async def main():
        _, g, _, plc = await _devices(w)
        await g.home()
        await plc.belt_run(0.2)
        w.estop = True
        with pytest.raises(DeviceFault, match="e-stop active"):
            await g.move_to(Pose(0.5, 0.5, 0.3))
        with pytest.raises(DeviceRefused, match="e-stop"):
            await plc.belt_run(0.2)
        await SimClock(w).sleep(0.1)
        assert w.belt_speed == 0.0 and await plc.estop()
    asyncio.run(main())


def test_plc_dead_man_halts_the_belt():
    w = World(seed=0, objects=EMPTY)

    async def main():
        plc = SimPlc(w, watchdog_s=1.0)
        await plc.connect()
        await plc.belt_run(0.2)
        await SimClock(w).sleep(0.5)
        assert w.belt_speed == 0.2
        await SimClock(w).sleep(1.0)
        assert w.belt_speed == 0.0
    asyncio.run(main())


def test_pick_of_isolated_box_succeeds_and_empty_belt_fails_by_sensor():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from stage1_loop import pick_motion
    w = World(seed=0, objects=EMPTY)
    box = WasteSpec("brick", [Part("box", half_extents=(0.03, 0.05, 0.025))], 0.3, 0.7,
                    (0.06, 0.1, 0.05))
    w.add_object(box, (0.75, 0.5, 0.026))

    async def main():
        _, g, gr, _ = await _devices(w)
        await g.home()
        throw = w.config.chute.throw
        ok, sensed = await pick_motion(g, gr, dict(x=0.75, y=0.5, z=0.01, angle=0.0,
                                                   opening=0.06, extra=0.04), throw)
        assert ok and sensed == pytest.approx(0.06, abs=0.006)
        await SimClock(w).sleep(0.5)
        assert w.chute_count == 1
        ok, sensed = await pick_motion(g, gr, dict(x=0.4, y=0.3, z=0.01, angle=0.3,
                                                   opening=0.06, extra=0.04), throw)
        assert not ok and sensed < 0.008
    asyncio.run(main())


def _calibrate(n, frames, seed=0, max_rms=0.005):
    """Run the calibration in the sim; returns (fit, RMS m against the true map
    over the working volume, belt level to 0.4 m, on points off the grid)."""
    from zenpickd.calibrate import run_calibration
    from zenpickd.calibration import ProjectiveCalibration
    w = World(seed=seed, objects=EMPTY)

    async def main():
        cam, g, gr, plc = await _devices(w)
        calib = await run_calibration(cam, g, gr, plc, SimClock(w), n=n, frames=frames,
                                      max_rms=max_rms)
        assert w.calibration_sphere is None          # taken off at the end
        return calib
    calib = asyncio.run(main())
    true = ProjectiveCalibration(w.true_projective_matrix(), 0.0, 0.0)
    rng = np.random.default_rng(0)
    P = rng.uniform([0.1, 0.1, 0.0], [1.4, 0.9, 0.4], (400, 3))
    err = np.linalg.norm(calib.apply(true.inverse(P)) - P, axis=1)
    return calib, float(np.sqrt(np.mean(err ** 2)))


def test_calibration_procedure_runs_end_to_end(tmp_path):
    calib, rms_true = _calibrate(24, 1, max_rms=0.05)
    assert calib.n_points >= 12
    assert rms_true < 0.005


@pytest.mark.slow
def test_calibration_reproduces_true_map_within_2mm():
    calib, rms_true = _calibrate(60, 2)
    assert calib.n_points == 60 and calib.rms < 0.005
    assert rms_true < 0.002


def test_true_map_matches_the_renderer_to_a_tenth_of_a_pixel():
    """Back-projected noise-free belt pixels lie on z = 0 and those of a box's
    side face on its plane: the ground-truth map is in the renderer's own
    pixel convention (half a pixel off would be ~1.7 mm here)."""
    from zenpickd.calibration import ProjectiveCalibration
    cfg = WorldConfig(camera=CameraConfig(noise_k=0.0, dropout=0.0, quantum=1e-6))
    w = World(cfg, seed=0, objects=EMPTY)
    box = WasteSpec("brick", [Part("box", half_extents=(0.1, 0.3, 0.15))], 1.0, 0.7,
                    (0.2, 0.6, 0.3))
    w.add_object(box, (0.2, 0.5, 0.15))
    true = ProjectiveCalibration(w.true_projective_matrix(), 0.0, 0.0)
    depth, _ = w.render_depth()
    v, u = np.nonzero(depth > 0)
    P = true.apply(np.column_stack([u, v, depth[v, u]]))
    belt = (P[:, 1] > 0.05) & (P[:, 1] < 0.95) & ((P[:, 0] < 0.05) | (P[:, 0] > 0.35))
    assert np.abs(np.mean(P[belt, 2])) < 1e-4
    wall = ((np.abs(P[:, 0] - 0.3) < 0.01) & (P[:, 2] > 0.02) & (P[:, 2] < 0.28)
            & (np.abs(P[:, 1] - 0.5) < 0.25))
    assert wall.sum() > 500 and np.abs(np.median(P[wall, 0]) - 0.3) < 3e-4


def test_calibration_sphere_is_visual_only_and_follows_the_gripper():
    w = World(seed=0, objects=EMPTY)
    box = WasteSpec("brick", [Part("box", half_extents=(0.05, 0.05, 0.025))], 0.3, 0.7,
                    (0.1, 0.1, 0.05))
    b = w.add_object(box, (0.75, 0.5, 0.025))
    w.step(0.3)
    before = np.array(w.object_pose(b)[0])

    async def main():
        _, g, gr, _ = await _devices(w)
        await g.home()
        await gr.mount_calibration_sphere(0.025, 0.03)
        # the closed tips 5 mm above the box, the sphere's centre 2.5 cm above
        # the belt: the sphere lies wholly inside the box
        await g.move_to(Pose(0.75, 0.5, 0.055, 0.0))
        await SimClock(w).sleep(0.5)
        centre, r = w.calibration_sphere
        assert centre == pytest.approx((0.75, 0.5, 0.025), abs=1e-9) and r == 0.025
        body = w._calib_sphere[0]
        assert w._pb.getCollisionShapeData(body, -1) == ()
        assert not w._pb.getContactPoints(bodyA=body)
        await gr.unmount_calibration_sphere()
        assert w.calibration_sphere is None
    asyncio.run(main())
    assert np.linalg.norm(np.array(w.object_pose(b)[0]) - before) < 1e-3


def test_stage1_loop_quick_runs_end_to_end():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from stage1_loop import run
    res = asyncio.run(run(5, 0, 12))
    assert res["picks"] == 5
    assert 0.0 <= res["success_sensor"] <= 1.0 and 0.0 <= res["disagree"] <= 1.0
    assert res["sim_s"] > 5 * 2.0      # each pick took simulated seconds of motion
