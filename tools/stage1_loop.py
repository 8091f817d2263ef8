"""Stage-1 picking loop in the simulated cell (no learning): the baseline.

capture -> plan (a random stage-1 handle) -> approach above the handle at a
safe height, rotate, open to opening + extra -> descend -> close -> lift ->
watch the opening sensor (closed almost completely = slipped) -> throw into
the chute. Reports the success rate by the opening sensor and by ground
truth and how often they disagree (label noise). Last line: one JSON object.

    python tools/stage1_loop.py [--picks N] [--seed S] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.camera.sim import SimCamera
from drivers.gantry.base import Pose
from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.plc.sim import SimPlc
from drivers.sim.lockstep import SimClock
from drivers.sim.waste import ObjectMix
from drivers.sim.world import World
from zenpickd.calibration import ProjectiveCalibration
from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.pipeline import Planner

SAFE_Z = 0.40        # m, travel height above the belt
SLIPPED = 0.008      # m, sensed opening below this after the lift = nothing held


async def pick_motion(gantry, gripper, handle: dict, throw: Pose, *, safe_z: float = SAFE_Z,
                      slipped: float = SLIPPED) -> tuple[bool, float]:
    """One pick of ``handle`` (dict x, y, z, angle, opening, extra; metres,
    radians): approach, open, descend, close, lift, check, throw. Returns
    (success by the opening sensor, the sensed opening after the lift m).
    The sensor is watched after the lift and again at the chute; the object
    is thrown (opened) at the chute either way."""
    yaw = float(handle["angle"])
    yaw = yaw - math.pi if yaw > math.pi / 2 else yaw        # shortest turn, same grasp
    x, y = float(handle["x"]), float(handle["y"])
    z = max(0.0, float(handle["z"]))
    await gantry.move_to(Pose(x, y, safe_z, yaw))
    await gripper.set_opening(min(handle["opening"] + handle["extra"], 0.3))
    await gantry.move_to(Pose(x, y, z, yaw))
    await gripper.set_opening(0.0)
    await gantry.move_to(Pose(x, y, safe_z, yaw))
    sensed = await gripper.opening()
    ok = sensed > slipped
    if ok:
        await gantry.move_to(throw)
        sensed = await gripper.opening()
        ok = sensed > slipped
    else:
        await gantry.move_to(throw)
    await gripper.set_opening(0.25)
    await gripper.set_opening(0.0)
    return ok, sensed


async def run(picks: int, seed: int, count: int) -> dict:
    mix = ObjectMix.load()
    mix = mix.model_copy(update={"count": count})
    world = World(seed=seed, objects=mix)
    calib = ProjectiveCalibration(matrix=world.true_projective_matrix(), rms=0.0,
                                  max_residual=0.0)
    planner = Planner(calib, Grid(), GripperModel(world.config.gripper.geometry))
    cam, gantry, gripper, plc = SimCamera(world), SimGantry(world), SimGripper(world), SimPlc(world)
    clock = SimClock(world)
    await cam.open()
    for d in (gantry, gripper, plc):
        await d.connect()
    await gantry.home()
    rng = np.random.default_rng(seed)
    rows = []
    w0, t0 = time.perf_counter(), world.t
    empty = 0
    while len(rows) < picks:
        await plc.heartbeat()
        frame = await cam.capture()
        plan = planner.plan(frame.depth, model=None, rng=rng)
        if plan.chosen is None:
            empty += 1
            await plc.belt_run(0.2)          # bring material in
            await clock.sleep(1.0)
            await plc.belt_halt()
            if empty > 20:
                break
            continue
        before = world.chute_count
        ok, sensed = await pick_motion(gantry, gripper, plan.chosen, world.config.chute.throw)
        await clock.sleep(0.5)
        truth = world.chute_count > before
        rows.append({"sensor": ok, "truth": truth, "opening": sensed, **plan.chosen})
        if len(rows) % 10 == 0:
            await plc.belt_run(0.2)
            await clock.sleep(0.5)
            await plc.belt_halt()
    wall, sim = time.perf_counter() - w0, world.t - t0
    n = len(rows)
    s = sum(r["sensor"] for r in rows)
    g = sum(r["truth"] for r in rows)
    dis = sum(r["sensor"] != r["truth"] for r in rows)
    world.close()
    return {"picks": n, "success_sensor": s / max(n, 1), "success_truth": g / max(n, 1),
            "disagree": dis / max(n, 1), "sim_s": sim, "wall_s": wall,
            "cycle_sim_s": sim / max(n, 1), "realtime_factor": sim / max(wall, 1e-9)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="10 picks, 20 objects")
    a = ap.parse_args(argv)
    picks, count = (10, 20) if a.quick else (a.picks, a.objects)
    res = asyncio.run(run(picks, a.seed, count))
    print(f"{'picks':>22} {res['picks']}")
    for k in ("success_sensor", "success_truth", "disagree"):
        print(f"{k:>22} {res[k]:.3f}")
    for k in ("cycle_sim_s", "sim_s", "wall_s", "realtime_factor"):
        print(f"{k:>22} {res[k]:.2f}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in res.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
