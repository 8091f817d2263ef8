"""The sim's speed levers keep the meaning of the physics.

The belt frame (``WorldConfig.belt_frame``) and the freeze lever make the
running belt cheap; these tests hold them to what the slab belt does: piles
ride at the belt's speed, nothing falls through the belt or hangs past its
end, flying bodies keep their speed when the belt starts, and the same picks
on the running belt succeed as often in both frames.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.config import WorldConfig
from drivers.sim.waste import ObjectMix, Part, WasteSpec
from drivers.sim.world import World

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from oracle_picks import SAFE_Z, _go, aim

EMPTY = ObjectMix(count=0, kinds={})
FRAMES = [pytest.param(True, id="belt-frame"), pytest.param(False, id="slab")]


def _box(m=0.3, he=(0.03, 0.05, 0.025), mu=0.7):
    return WasteSpec("brick", [Part("box", half_extents=he)], m, mu, tuple(2 * v for v in he))


@pytest.mark.parametrize("belt_frame", [*FRAMES, pytest.param("rebase", id="belt-frame-rebased")])
def test_a_pile_rides_the_running_belt_by_the_belt_travel_and_stays_on_it(belt_frame,
                                                                         monkeypatch):
    # 40 objects settled in piles; 4 s at 0.1 m/s. Belt frame: every object
    # still on the belt moved by the belt's travel within 3 mm along, 3 mm
    # across and up or down (none sank into the belt). The slab belt carries
    # by friction and lets stacked objects slip back (measured up to 30 mm of
    # 0.4 m): only its median is held to 5 mm. Rebased: the belt frame moved
    # back onto the gantry frame every 5 cm of travel (every 5 m in use)
    rebased = belt_frame == "rebase"
    if rebased:
        import drivers.sim.world as world_module
        monkeypatch.setattr(world_module, "_REBASE", 0.05)
        belt_frame = True
    w = World(WorldConfig(belt_frame=belt_frame), seed=1,
              objects=ObjectMix.load().model_copy(update={"count": 40}))
    try:
        w.step(1.0)
        on = [b for b, g in w.ground_truth().items() if g["where"] in ("working", "upstream")]
        p0 = {b: np.array(w.object_pose(b)[0]) for b in on}
        lo0 = np.array([w.object_aabb(b)[0][2] for b in on])
        e0 = w.belt_position
        w.set_belt_speed(0.1)
        w.step(4.0)
        travel = w.belt_position - e0
        assert travel == pytest.approx(0.4, abs=1e-9)
        gt = w.ground_truth()
        assert all(gt[b]["where"] in ("working", "downstream") for b in on)
        d = np.array([np.array(w.object_pose(b)[0]) - p0[b] for b in on])
        along = np.abs(d[:, 0] - travel)
        if belt_frame:
            assert along.max() < 0.003, along.max()
            assert np.abs(d[:, 1:]).max() < 0.003
        else:
            assert np.median(along) < 0.005, np.median(along)
            assert along.max() < 0.05
        assert all(w.object_pose(b)[0][2] > 0.0 for b in on)      # none fell through
        if belt_frame:                         # 0.4 m of travel, unless rebased
            assert (w._shift < 0.06) == rebased
        if belt_frame:
            lo = np.array([w.object_aabb(b)[0][2] for b in on])
            assert (lo > lo0 - 0.003).all()
    finally:
        w.close()


@pytest.mark.parametrize("freeze", [pytest.param(0.45, id="frozen"),
                                    pytest.param(0.0, id="asleep")])
@pytest.mark.parametrize("belt_frame", FRAMES)
def test_a_resting_box_carried_past_the_belt_end_falls_off(belt_frame, freeze):
    # the box is frozen (far from the gripper) or asleep before the belt
    # starts; in the belt frame the slab's end moves under it, and a sleeping
    # or frozen body there would hang in the air past the end
    w = World(WorldConfig(belt_frame=belt_frame, freeze_distance=freeze), seed=0,
              objects=EMPTY)
    try:
        b = w.add_object(_box(), (w.config.belt.x_end - 0.8, 0.5, 0.026))
        w.step(3.0)
        w.set_belt_speed(0.4)
        w.step(2.5)
        assert w.ground_truth()[b]["where"] == "lost"
    finally:
        w.close()


@pytest.mark.parametrize("belt_frame", FRAMES)
def test_a_body_in_flight_keeps_its_speed_when_the_belt_starts(belt_frame):
    w = World(WorldConfig(belt_frame=belt_frame), seed=0, objects=EMPTY)
    try:
        b = w.add_object(_box(), (0.75, 0.5, 0.6))
        w.step(0.05)
        w.set_belt_speed(0.4)
        w.step(0.2)                        # still falling, touching nothing
        x, _, z = w.object_pose(b)[0]
        assert z > 0.2
        assert x == pytest.approx(0.75, abs=0.002)
        w.step(1.5)                        # landed: rides with the belt
        x0 = w.object_pose(b)[0][0]
        w.step(0.5)
        assert w.object_pose(b)[0][0] - x0 == pytest.approx(0.2, abs=0.01)
    finally:
        w.close()


@pytest.mark.parametrize("belt_frame", FRAMES)
def test_a_box_gripped_on_the_running_belt_is_held_and_thrown(belt_frame):
    # the fingers stand in the gantry frame while the belt drags the box
    # between them: it is gripped, lifted and thrown as on a standing belt
    w = World(WorldConfig(belt_frame=belt_frame), seed=0, objects=EMPTY)
    try:
        b = w.add_object(_box(), (0.4, 0.5, 0.026))
        w.step(0.3)
        v = 0.1
        w.set_belt_speed(v)
        _go(w, x=0.6, y=0.5, z=0.3, yaw=0.0)
        w.set_gripper_opening(0.12)
        while w.object_pose(b)[0][0] < 0.6 - 0.045:   # it arrives as the fingers do
            w.step(0.02)
        _go(w, z=0.01)
        w.set_gripper_opening(0.0)
        w.step(0.5)
        _go(w, z=0.4)
        assert w.held_object() == b
        assert w.gripper_opening() == pytest.approx(0.06, abs=0.006)
        throw = w.config.chute.throw
        _go(w, x=throw.x, y=throw.y, z=throw.z)
        w.set_gripper_opening(0.25)
        w.step(1.0)
        assert w.ground_truth()[b]["where"] == "in_chute"
    finally:
        w.close()


def _belt_picks(belt_frame: bool, n: int, seed: int, v: float = 0.05) -> tuple[int, int]:
    """``n`` ground-truth-aimed picks on a 20-object pile with the belt
    running at ``v`` (the aim leads the object by the belt's travel during
    the descent); (picks made, objects in the chute by those picks)."""
    w = World(WorldConfig(belt_frame=belt_frame), seed=seed,
              objects=ObjectMix.load().model_copy(update={"count": 20}))
    lim = w.config.limits
    try:
        w.step(1.0)
        w.set_belt_speed(v)
        throw = w.config.chute.throw
        made = chuted = 0
        for _ in range(n):
            gt = w.ground_truth()
            working = [b for b, g in gt.items() if g["where"] == "working"]
            if not working:
                break
            body = max(working, key=lambda b: w.object_aabb(b)[1][2])
            before = gt[body]["in_chute"]
            x, y, z, yaw, opening = aim(w, body)
            _go(w, x=x, y=y, z=SAFE_Z, yaw=yaw)
            w.set_gripper_opening(opening)
            w.step(0.4)
            x, y, z, yaw, opening = aim(w, body)
            dz = SAFE_Z - z
            t_down = (dz / lim.v_z + lim.v_z / lim.a_z if dz > lim.v_z ** 2 / lim.a_z
                      else 2 * math.sqrt(dz / lim.a_z))
            _go(w, x=x + v * (t_down + 0.1), y=y, z=SAFE_Z, yaw=yaw)
            _go(w, z=z)
            w.set_gripper_opening(0.0)
            w.step(0.5)
            _go(w, z=SAFE_Z)
            _go(w, x=throw.x, y=throw.y, z=throw.z)
            w.set_gripper_opening(w.config.gripper.geometry.max_opening)
            w.step(1.0)
            made += 1
            chuted += w.ground_truth()[body]["in_chute"] > before
        return made, chuted
    finally:
        w.close()


def test_picks_on_the_running_belt_succeed_as_often_in_the_belt_frame_as_on_the_slab():
    # the same aimed picks, seeds 0 and 1: the belt frame's success share is
    # the slab's within 0.2 (the runs diverge chaotically after the first
    # contacts, so not pick for pick), and most picks succeed in both
    res = {bf: [_belt_picks(bf, 6, seed) for seed in (0, 1)] for bf in (True, False)}
    share = {bf: sum(c for _, c in r) / sum(m for m, _ in r) for bf, r in res.items()}
    assert all(m >= 4 for r in res.values() for m, _ in r), res
    assert share[False] >= 0.6, res
    assert abs(share[True] - share[False]) <= 0.2, (share, res)


def _grazing_reference(z, K, cos_max):
    """The grazing-angle mask as first written: stacked (H, W, 3) points, np.cross."""
    u = (np.arange(z.shape[1]) - K.cx) / K.fx
    v = (np.arange(z.shape[0]) - K.cy) / K.fy
    P = np.stack([z * u[None, :], z * v[:, None], z], axis=-1)
    du, dv = np.zeros_like(P), np.zeros_like(P)
    fu, bu = P[:, 2:] - P[:, 1:-1], P[:, 1:-1] - P[:, :-2]
    du[:, 1:-1] = np.where((np.abs(fu[..., 2]) < np.abs(bu[..., 2]))[..., None], fu, bu)
    fv, bv = P[2:] - P[1:-1], P[1:-1] - P[:-2]
    dv[1:-1] = np.where((np.abs(fv[..., 2]) < np.abs(bv[..., 2]))[..., None], fv, bv)
    nrm = np.cross(du, dv)
    norms = np.linalg.norm(nrm, axis=-1) * np.linalg.norm(P, axis=-1) + 1e-12
    return np.abs((nrm * P).sum(-1)) / norms < cos_max


def test_the_per_component_grazing_mask_equals_the_stacked_one():
    # the capture's grazing-angle test was rewritten per component for speed:
    # on a rendered pile (belt edges, object sides, depth edges) it marks the
    # same pixels, and a fair share of them
    w = World(seed=0, objects=ObjectMix.load().model_copy(update={"count": 30}))
    try:
        depth, _ = w.render_depth()
        z = depth.astype(np.float64)
        z[z == 0] = 3.0
        c = math.cos(math.radians(w.config.camera.grazing_deg))
        got, want = w._grazing(z, c), _grazing_reference(z, w.camera_intrinsics, c)
        assert 0.001 < want.mean() < 0.5
        assert np.array_equal(got, want)
    finally:
        w.close()


def test_the_camera_sees_a_carried_box_where_it_is_in_the_gantry_frame():
    # the camera stands in the gantry frame: after 0.4 m of belt travel (the
    # belt frame 0.4 m from the gantry frame) the box's top face renders at
    # its ground-truth place, and the belt beside it at belt height
    from drivers.sim.config import CameraConfig
    cfg = WorldConfig(camera=CameraConfig(noise_k=0.0, dropout=0.0, quantum=1e-6))
    w = World(cfg, seed=0, objects=EMPTY)
    try:
        he = (0.1, 0.08, 0.05)
        b = w.add_object(_box(m=2.0, he=he), (0.35, 0.45, he[2]))
        w.step(0.5)
        w.set_belt_speed(0.2)
        w.step(2.0)
        w.set_belt_speed(0.0)
        w.step(0.2)
        (x, y, _), _ = w.object_pose(b)
        assert x == pytest.approx(0.75, abs=0.005)
        depth, _ = w.render_depth()
        T = np.linalg.inv(w.camera_pose)
        K = w.camera_intrinsics
        gx, gy = np.meshgrid(np.linspace(-0.7, 0.7, 4), np.linspace(-0.7, 0.7, 4))
        top = np.column_stack([x + gx.ravel() * he[0], y + gy.ravel() * he[1],
                               np.full(16, 2 * he[2])])
        belt = np.array([[0.3, 0.2, 0.0], [1.2, 0.8, 0.0]])
        for pts in (top, belt):
            pc = (T[:3, :3] @ pts.T + T[:3, 3:4]).T
            u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
            v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
            got = depth[np.round(v).astype(int), np.round(u).astype(int)]
            assert np.allclose(got, pc[:, 2], atol=0.004)
    finally:
        w.close()
