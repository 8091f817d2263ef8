"""The pick state machine against the sim: a box on a stopped and on a moving
belt is picked into the chute (conveyor tracking), an empty belt is labelled
a failure by the opening sensor, and phases are reported."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from drivers.camera.sim import SimCamera
from drivers.gantry.base import MotionLimits, Pose
from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.plc.sim import SimPlc
from drivers.sim.lockstep import SimClock
from drivers.sim.waste import ObjectMix, Part, WasteSpec
from drivers.sim.world import World
from zenpickd.calibration import ProjectiveCalibration
from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.pipeline import Planner
from zenpickd.perception.policy import Choice
from zenpickd.picking import Picker, PickSettings, gripper_yaw, move_time

EMPTY = ObjectMix(count=0, kinds={})
BOX = WasteSpec("brick", [Part("box", half_extents=(0.05, 0.035, 0.03))], 0.4, 0.8,
                (0.10, 0.07, 0.06))


class FixedPlanner:
    """Runs the real planner on the frame, then grasps a box of known pose
    across its narrow (y) side: the state machine and the conveyor tracking
    are under test here, not the choice (tests/test_policy.py covers that)."""

    def __init__(self, planner: Planner, handle: dict) -> None:
        self.planner, self.handle = planner, handle
        self.grid = planner.grid

    def plan(self, depth, model, rng):
        plan = self.planner.plan(depth, model, rng)
        plan.choice = Choice(index=0, score=None, reason="test")
        plan.chosen = dict(self.handle)
        return plan


def _across(x: float, y: float) -> dict:
    return {"x": x, "y": y, "z": 0.0, "angle": math.pi / 2, "opening": 0.07, "extra": 0.04,
            "weight": 0.06}


def _picker(world, planner, belt_speed=0.0):
    lim = MotionLimits()
    geom = world.config.gripper.geometry
    return Picker(camera=SimCamera(world), gantry=SimGantry(world, lim),
                  gripper=SimGripper(world), plc=SimPlc(world), clock=SimClock(world),
                  planner=planner, model_slot=None, geometry=geom, limits=lim,
                  settings=PickSettings(chute=world.config.chute.throw.as_tuple()[:3]),
                  rng=np.random.default_rng(0))


async def _up(p: Picker):
    await p.camera.open()
    for d in (p.gantry, p.gripper, p.plc):
        await d.connect()
    await p.gantry.home()


def _planner(world):
    cal = ProjectiveCalibration(matrix=world.true_projective_matrix(), rms=0.0,
                                max_residual=0.0)
    return Planner(cal, Grid(), GripperModel(world.config.gripper.geometry))


@pytest.mark.parametrize("belt_speed", [0.0, 0.1])
def test_isolated_box_goes_to_the_chute(belt_speed):
    w = World(seed=1, objects=EMPTY)
    body = w.add_object(BOX, (0.5, 0.5, 0.031))
    w.step(0.5)

    async def main():
        picker = _picker(w, None)
        await _up(picker)
        if belt_speed:
            await picker.plc.belt_run(belt_speed)
            picker.belt_speed = belt_speed
        x0 = w.object_pose(body)[0][0]
        picker.planner = FixedPlanner(_planner(w), _across(x0, 0.5))
        chute0 = w.chute_count
        res = await picker.pick()
        # the pick ends while the fingers still open and the box falls
        await picker.settle_release()
        await picker.clock.sleep(1.0)
        return res, chute0

    res, chute0 = asyncio.run(main())
    assert res.verdict == "success", res.reason
    assert w.chute_count == chute0 + 1
    for phase in ("capture", "plan", "approach", "descend", "close", "lift", "verify", "throw"):
        assert res.phases[phase] >= 0.0, phase
    assert res.phases["cycle"] > 0.5


def test_empty_belt_pick_is_a_failure_by_the_opening_sensor():
    w = World(seed=2, objects=EMPTY)
    w.add_object(BOX, (0.5, 0.5, 0.031))
    w.step(0.5)

    async def main():
        picker = _picker(w, None)
        await _up(picker)
        # aim next to the box: the fingers close on nothing
        picker.planner = FixedPlanner(_planner(w), _across(1.2, 0.2))
        return await picker.pick()

    res = asyncio.run(main())
    assert res.verdict == "failure" and res.reason == "closed_on_nothing"


def test_gripper_yaw_is_the_nearer_equivalent_within_travel():
    assert gripper_yaw(0.1, 0.0) == pytest.approx(0.1)
    assert gripper_yaw(3.0, 0.0) == pytest.approx(3.0 - math.pi)
    y = gripper_yaw(3.0, 3.1)
    assert -math.pi <= y <= math.pi and y == pytest.approx(3.0)


def test_move_time_matches_the_trapezoid():
    lim = MotionLimits(v_xy=2.0, a_xy=10.0)
    # 1 m: 0.2 s to 2 m/s over 0.2 m each end, 0.6 m cruise at 2 m/s
    assert move_time(Pose(0, 0, 0), Pose(1, 0, 0), lim) == pytest.approx(0.7)
    # 0.1 m: triangular, 2 sqrt(d / a)
    assert move_time(Pose(0, 0, 0), Pose(0, 0.1, 0), lim) == pytest.approx(2 * math.sqrt(0.01))


def test_a_readback_past_the_yaw_travel_by_rounding_faults_no_move():
    """A drive reads back a commanded yaw of -pi as a hair beyond it (encoder
    counts): the lift and the carry keep the yaw they read, clamped into travel,
    instead of a refused move (a fault) with the object held."""
    from drivers.gantry.base import Travel

    class RoundingGantry(SimGantry):
        async def pose(self):
            p = await super().pose()
            return Pose(p.x, p.y, p.z, p.yaw * (1 + 1e-8))

    w = World(seed=1, objects=EMPTY)
    body = w.add_object(BOX, (0.5, 0.5, 0.031))
    w.step(0.5)

    async def main():
        picker = _picker(w, None)
        picker.gantry = RoundingGantry(w, MotionLimits(), Travel.of(
            {"x": (-0.2, 1.8), "y": (-0.2, 1.8), "z": (0.0, 1.0), "yaw": (-math.pi, math.pi)}))
        await _up(picker)
        here = await picker.gantry.pose()
        await picker.gantry.move_to(Pose(here.x, here.y, here.z, -3.0))
        x0 = w.object_pose(body)[0][0]
        # closing along x: the nearest yaw to -3.0 rad is -pi, at the travel's edge
        h = {**_across(x0, 0.5), "angle": 0.0, "opening": 0.13, "extra": 0.02}
        picker.planner = FixedPlanner(_planner(w), h)
        res = await picker.pick()
        await picker.settle_release()
        return res

    res = asyncio.run(main())
    assert res.attempted and res.reason != "", res
    assert res.handle["angle"] == 0.0


TOWER = WasteSpec("brick", [Part("box", half_extents=(0.04, 0.04, 0.125))], 0.4, 0.8,
                  (0.08, 0.08, 0.25))


def _approach_over(tower_at, mouth=(0.35, 1.15, 1.05, 1.5)):
    """Pick the box at (0.5, 0.5) from the chute with an optional 0.25 m tower;
    returns (result, the approach's path plan, the release pose, chute count gain)."""
    w = World(seed=3, objects=EMPTY)
    w.add_object(BOX, (0.5, 0.5, 0.031))
    if tower_at is not None:
        w.add_object(TOWER, (*tower_at, 0.126))
    w.step(0.5)
    plans = []
    real = w.gantry.command_plan
    w.gantry.command_plan = lambda plan: (plans.append(plan), real(plan))[1]

    async def main():
        picker = _picker(w, None)
        picker.s.chute_mouth = mouth
        await _up(picker)
        await picker.gantry.move_to(Pose(0.75, 1.3, 0.45, 0.0))
        plans.clear()
        x0 = w.object_pose(next(iter(w._objs)))[0][0]
        picker.planner = FixedPlanner(_planner(w), _across(x0, 0.5))
        chute0 = w.chute_count
        res = await picker.pick()
        release = await picker.gantry.pose()
        await picker.settle_release()
        await picker.clock.sleep(1.0)
        return res, release, w.chute_count - chute0

    res, release, gained = asyncio.run(main())
    return res, plans[0], release, gained


def test_the_approach_follows_the_pile_and_keeps_its_clearance_over_a_tower():
    s = PickSettings()
    # no tower: the approach arrives low over the box, the descent is short
    res, plan, release, gained = _approach_over(None)
    assert res.verdict == "success" and gained == 1
    travel = plan.segments[-2]
    arrived = plan.pose(travel.t0 + travel.duration)    # the travel over, x-y at the box
    assert arrived.z < s.safe_z - 0.15                  # the descent began long before
    assert res.phases["descend"] < 0.8 * move_time(Pose(0.5, 0.5, s.safe_z, 0.0),
                                                   Pose(0.5, 0.5, 0.0, 0.0), MotionLimits())
    # released over the chute mouth's point nearest the grasp, 0.15 m inside
    assert release.x == pytest.approx(0.5, abs=0.01)
    assert release.y == pytest.approx(1.05 + s.chute_margin, abs=0.01)
    # a 0.25 m tower under the straight line, and one beside the handle (its edge
    # 5 cm from the fingers): until over the box, never lower than its top
    # plus the clearance where the fingers (0.11 m apart, 2 cm thick) could meet it
    for at in ((0.55, 0.66), (0.62, 0.5)):
        res, plan, _, gained = _approach_over(at)
        assert res.verdict == "success" and gained == 1
        worst = math.inf
        travel = plan.segments[-2]
        for t in np.linspace(0.0, travel.t0 + travel.duration - 1e-3, 600):
            p = plan.pose(t)
            if math.hypot(p.x - at[0], p.y - at[1]) < 0.04 * math.sqrt(2) + 0.11 / 2 + 0.02:
                worst = min(worst, p.z)
        assert worst >= 0.25 + s.pile_clearance - 0.02, (at, worst)
