"""The simulated world: determinism, belt, camera geometry, grasps, e-stop, mix files."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.config import CameraConfig, WorldConfig
from drivers.sim.waste import ObjectMix, Part, WasteSpec
from drivers.sim.world import World, grasp_capacity

EMPTY = ObjectMix(count=0, kinds={})


def _box(m=0.3, he=(0.03, 0.05, 0.025), mu=0.7):
    return WasteSpec("brick", [Part("box", half_extents=he)], m, mu, tuple(2 * v for v in he))


def _small_mix(n=12):
    return ObjectMix.load().model_copy(update={"count": n})


def _go(w, **target):
    w.gantry.command(target)
    while w.gantry.moving:
        w.step(0.02)


def _close_on(w, x, y, opening, z, settle=0.4):
    """Open to ``opening`` above (x, y), descend to gantry ``z``, close."""
    _go(w, x=x, y=y, z=0.3, yaw=0.0)
    w.set_gripper_opening(opening)
    w.step(0.3)
    _go(w, z=z)
    w.set_gripper_opening(0.0)
    w.step(settle)


def test_same_seed_same_pile_and_outcome_other_seed_differs():
    def run(seed):
        w = World(seed=seed, objects=_small_mix())
        w.set_belt_speed(0.2)
        w.step(0.5)
        w.set_belt_speed(0.0)
        _go(w, x=0.7, y=0.5, z=0.05)
        w.set_gripper_opening(0.1)
        w.step(0.3)
        poses = np.array([w.object_pose(b)[0] for b in w.object_ids()])
        w.close()
        return poses
    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)


def test_objects_travel_with_the_belt_at_its_speed():
    w = World(seed=0, objects=EMPTY)
    b = w.add_object(_box(), (0.3, 0.5, 0.026))
    w.step(0.5)
    w.set_belt_speed(0.25)
    w.step(0.5)                       # spin-up
    x0, e0 = w.object_pose(b)[0][0], w.belt_position
    w.step(2.0)
    x1, e1 = w.object_pose(b)[0][0], w.belt_position
    assert (x1 - x0) / 2.0 == pytest.approx(0.25, abs=0.01)
    assert (e1 - e0) == pytest.approx(0.5, abs=1e-9)


def test_box_appears_where_the_pinhole_model_says():
    cfg = WorldConfig(camera=CameraConfig(noise_k=0.0, dropout=0.0, quantum=1e-6))
    w = World(cfg, seed=0, objects=EMPTY)
    he = (0.1, 0.08, 0.05)
    w.add_object(_box(m=2.0, he=he), (0.6, 0.45, he[2]))
    w.step(0.5)
    depth, _ = w.render_depth()
    T = np.linalg.inv(w.camera_pose)
    K = w.camera_intrinsics
    # interior points of the top face and belt points well outside the box
    gx, gy = np.meshgrid(np.linspace(-0.8, 0.8, 5), np.linspace(-0.8, 0.8, 5))
    top = np.column_stack([0.6 + gx.ravel() * he[0], 0.45 + gy.ravel() * he[1],
                           np.full(25, 2 * he[2])])
    belt = np.array([[0.3, 0.2, 0.0], [1.2, 0.8, 0.0], [0.9, 0.3, 0.0]])
    for pts in (top, belt):
        pc = (T[:3, :3] @ pts.T + T[:3, 3:4]).T
        u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
        v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
        got = depth[np.round(v).astype(int), np.round(u).astype(int)]
        assert np.allclose(got, pc[:, 2], atol=0.004)
    # the box's corners: the pixel just beyond the top face's far corner sees the belt
    assert (depth > 0).mean() > 0.3


def test_true_projective_matrix_inverts_the_pinhole_projection():
    w = World(seed=0, objects=EMPTY, config=WorldConfig(settle_s=0))
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(0, 1.5, 50), rng.uniform(0, 1, 50), rng.uniform(0, 0.5, 50)])
    T = np.linalg.inv(w.camera_pose)
    K = w.camera_intrinsics
    pc = (T[:3, :3] @ P.T + T[:3, 3:4]).T
    q = np.column_stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy,
                         1 / pc[:, 2], np.ones(50)])
    h = q @ w.true_projective_matrix().T
    assert np.allclose(h[:, :3] / h[:, 3:], P, atol=1e-9)


def test_centred_grasp_of_a_light_box_holds_and_reaches_the_chute():
    w = World(seed=0, objects=EMPTY)
    b = w.add_object(_box(), (0.75, 0.5, 0.026))
    w.step(0.3)
    _close_on(w, 0.75, 0.5, 0.12, 0.01)
    assert w.gripper_opening() == pytest.approx(0.06, abs=0.006)   # fingers stop on the box
    _go(w, z=0.4)
    assert w.held_object() == b
    _go(w, **dict(zip(("x", "y", "z"), w.config.chute.throw.as_tuple()[:3], strict=True)))
    w.set_gripper_opening(0.25)
    w.step(1.0)
    assert w.chute_count == 1
    assert w.ground_truth()[b]["where"] == "in_chute"


def test_closing_on_empty_belt_reads_closed():
    w = World(seed=0, objects=EMPTY)
    _close_on(w, 0.75, 0.5, 0.1, 0.01)
    _go(w, z=0.4)
    assert w.gripper_opening() < 0.004
    assert w.held_object() is None


def test_grasp_capacity_known_answers():
    flat = [np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])]
    cf, ct = grasp_capacity(flat, [0.02, 0.02], False, 0.5, 20.0)
    assert cf == pytest.approx(2 * 20 * 0.5)
    assert ct == pytest.approx(0.5 * 20 * 0.04)
    s = np.sin(np.radians(30))
    slope = [np.array([np.cos(np.radians(30)), 0, s]), np.array([-np.cos(np.radians(30)), 0, s])]
    cf2, _ = grasp_capacity(slope, [0.02, 0.02], False, 0.5, 20.0)
    assert cf2 == 0.0                               # tan 30 deg > mu: squeezed out
    _, ct_edge = grasp_capacity(flat, [0.02, 0.02], True, 0.5, 20.0)
    assert ct_edge < ct


def test_merry_go_round_returns_thrown_objects_upstream():
    w = World(seed=0, objects=EMPTY, config=WorldConfig(return_delay=2.0))
    ch = w.config.chute
    b = w.add_object(_box(), (np.mean(ch.x), np.mean(ch.y), 0.2))
    w.step(1.0)
    assert w.ground_truth()[b]["where"] == "in_chute" and w.chute_count == 1
    w.step(2.5)  # the line is halted: the merry-go-round delivers nothing
    assert w.ground_truth()[b]["returned"] == 0
    w.set_belt_speed(0.2)
    w.step(0.5)
    gt = w.ground_truth()[b]
    assert gt["returned"] == 1 and gt["where"] == "upstream"
    x0 = w.object_pose(b)[0][0]
    assert x0 < w.config.belt.work_x0
    w.step(3.0)  # and it rides the belt (a returned body must not stay asleep)
    assert w.object_pose(b)[0][0] > x0 + 0.3


def test_estop_stops_belt_and_gantry():
    w = World(seed=0, objects=EMPTY)
    b = w.add_object(_box(), (0.3, 0.5, 0.026))
    w.set_belt_speed(0.3)
    w.gantry.command({"x": 0.0})
    w.step(0.3)
    w.estop = True
    w.step(0.5)
    x0 = w.object_pose(b)[0][0]
    w.step(0.5)
    assert w.belt_speed == 0.0 and not w.gantry.moving
    assert abs(w.object_pose(b)[0][0] - x0) < 1e-3


def test_bad_object_mix_file_names_key_and_value(tmp_path):
    f = tmp_path / "mix.toml"
    f.write_text("count = 5\n[kinds.stone]\nshare = 1\nsize = [0.05, 0.1]\ndensity = -3\n"
                 "friction = 0.5\n")
    with pytest.raises(ValueError, match=r"kinds\.stone\.density.*-3"):
        ObjectMix.load(f)
    f.write_text("count = 5\ncolour = 'red'\n[kinds.stone]\nshare = 1\nsize = [0.05, 0.1]\n"
                 "density = 2000\nfriction = 0.5\n")
    with pytest.raises(ValueError, match="colour"):
        ObjectMix.load(f)
    f.write_text("count = 5\n[kinds.glass]\nshare = 1\nsize = [0.05, 0.1]\n"
                 "density = 2000\nfriction = 0.5\n")
    with pytest.raises(ValueError, match="glass"):
        ObjectMix.load(f)


def test_default_mix_makes_five_kinds_with_plausible_masses():
    w = World(seed=2, objects=_small_mix(60), config=WorldConfig(settle_s=0.2))
    gt = w.ground_truth()
    kinds = {g["kind"] for g in gt.values()}
    assert kinds == {"stone", "brick", "wood", "metal", "sheet"}
    assert all(0.005 < g["mass"] < 15 for g in gt.values())



def test_a_finger_knocked_off_its_guide_is_put_back_at_once():
    # the finger constraint is as soft as the grip force in every direction;
    # a finger thrown 0.3 m off (the pile, a solver blow-up) once read as a
    # half-metre opening for 10 s and faulted the cell. A real finger stays on
    # its guide, between its stops
    w = World(seed=0, objects=EMPTY)
    _go(w, x=0.75, y=0.5, z=0.3, yaw=0.0)
    w.set_gripper_opening(0.1)
    w.step(0.3)
    pb, f = w._pb, w._fingers[1]
    pb.resetBasePositionAndOrientation(f, (1.15, 0.5, 0.2),
                                       pb.getQuaternionFromEuler((0.0, 1.2, 0.0)))
    w.step(w.config.physics_dt)
    assert w.finger_resets == 1
    assert w.gripper_opening() == pytest.approx(0.1, abs=0.01)
    w.set_gripper_opening(0.0)
    w.step(0.5)
    assert w.gripper_opening() < 0.004
    assert w.finger_resets == 1      # normal moves are left alone


def test_ground_truth_aimed_picks_mostly_reach_the_chute():
    # the sim's ceiling for a good policy (tools/oracle_picks.py): gripped
    # through the centre of mass across the least width, most objects of the
    # default mix are held and thrown. A gripper too weak for the mix (the
    # first sim's 25 N per finger: 0-1 of 12) makes learning pointless
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from oracle_picks import run
    res = run(12, 0, 12, log=lambda m: None)
    assert res["picks"] == 12
    assert res["in_chute"] >= 6, res
    weak = run(12, 0, 12, grip_force=25.0, log=lambda m: None)
    assert weak["in_chute"] <= 2, weak


def test_a_held_thin_stick_reads_its_thickness_not_closed():
    # gripped objects are rigid: the 150 N squeeze must not drive the fingers
    # through a 15 mm stick (the sensor would call a held stick a slip)
    w = World(seed=0, objects=EMPTY)
    stick = WasteSpec("wood", [Part("box", half_extents=(0.0075, 0.15, 0.02))], 0.1, 0.6,
                      (0.015, 0.3, 0.04))
    b = w.add_object(stick, (0.75, 0.5, 0.021))
    w.step(0.3)
    _close_on(w, 0.75, 0.5, 0.08, 0.005, settle=0.5)
    _go(w, z=0.4)
    assert w.held_object() == b
    assert w.gripper_opening() == pytest.approx(0.015, abs=0.004)


def test_pile_on_belt_keeps_every_object_of_the_drop_on_the_belt():
    # the collapsing 80-object pile spills objects off the belt and into the
    # chute before any pick; an experiment that counts the pile starts clean
    from drivers.sim.config import WorldConfig

    spilled = World(seed=0)
    assert spilled.count_where().get("floor", 0) + spilled.count_where().get("in_chute", 0) > 0
    spilled.close()
    w = World(WorldConfig(pile_on_belt=True), seed=0)
    where = w.count_where()
    assert set(where) <= {"working", "upstream"} and sum(where.values()) == 80, where
    assert w.chute_count == 0
    assert all(g["in_chute"] == 0 and g["lost"] == 0 for g in w.ground_truth().values())
    w.close()
