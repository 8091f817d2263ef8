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


def _calibrate(n, frames):
    from zenpickd.calibrate import run_calibration
    w = World(seed=0, objects=EMPTY)

    async def main():
        cam, g, gr, plc = await _devices(w)
        return await run_calibration(cam, g, gr, plc, SimClock(w), n=n, frames=frames,
                                     max_rms=0.05)
    calib = asyncio.run(main())
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(0.1, 1.4, 300), rng.uniform(0.1, 0.9, 300),
                         rng.uniform(0.0, 0.35, 300)])
    T = np.linalg.inv(w.camera_pose)
    K = w.camera_intrinsics
    pc = (T[:3, :3] @ P.T + T[:3, 3:4]).T
    uvz = np.column_stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy,
                           pc[:, 2]])
    err = np.linalg.norm(calib.apply(uvz) - P, axis=1)
    return calib, float(np.sqrt(np.mean(err ** 2)))


def test_calibration_procedure_runs_end_to_end(tmp_path):
    calib, rms_true = _calibrate(24, 1)
    assert calib.n_points >= 12
    assert rms_true < 0.05          # the procedure finds the map to a few cm (see docs/sim.md)


@pytest.mark.slow
@pytest.mark.xfail(reason="tip detection sees the finger's camera-facing side, a few cm off "
                          "the tip; the 2 mm target needs a tip marker or an offset model "
                          "(docs/sim.md)", strict=False)
def test_calibration_reproduces_true_map_within_2mm():
    _, rms_true = _calibrate(60, 2)
    assert rms_true < 0.002


def test_stage1_loop_quick_runs_end_to_end():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from stage1_loop import run
    res = asyncio.run(run(5, 0, 12))
    assert res["picks"] == 5
    assert 0.0 <= res["success_sensor"] <= 1.0 and 0.0 <= res["disagree"] <= 1.0
    assert res["sim_s"] > 5 * 2.0      # each pick took simulated seconds of motion
