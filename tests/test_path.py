"""Blended paths (drivers/gantry/path.py): exact ends, limits kept, zones kept,
and shorter than stopping at every waypoint."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.gantry.base import MotionLimits, Pose
from drivers.gantry.path import Waypoint, plan_path, rest_to_rest

LIM = MotionLimits()
coord = st.floats(0.0, 1.4, allow_nan=False)
poses = st.builds(Pose, coord, coord, st.floats(0.0, 0.6), st.floats(-3.0, 3.0))
paths = st.lists(st.tuples(poses, st.sampled_from([0.0, 0.01, 0.05, 0.2, 0.6])), min_size=1,
                 max_size=5)


def _sample(plan, n=2000):
    ts = np.linspace(0.0, plan.duration, n)
    pos = np.array([[plan.at(t)[0][ax] for ax in ("x", "y", "z", "yaw")] for t in ts])
    vel = np.array([[plan.at(t)[1][ax] for ax in ("x", "y", "z", "yaw")] for t in ts])
    return ts, pos, vel


@settings(max_examples=150, deadline=None)
@given(start=poses, path=paths, speed=st.sampled_from([1.0, 0.5]))
def test_paths_end_exactly_keep_the_limits_and_the_zones(start, path, speed):
    wps = [Waypoint(p, b) for p, b in path]
    plan = plan_path(start, wps, LIM, speed)
    assert plan.pose(plan.duration + 1.0).as_tuple() == pytest.approx(wps[-1].pose.as_tuple(),
                                                                       abs=1e-9)
    ts, pos, vel = _sample(plan)
    vmax = np.array([LIM.v_xy, LIM.v_xy, LIM.v_z, LIM.v_yaw]) * speed
    amax = np.array([LIM.a_xy, LIM.a_xy, LIM.a_z, LIM.a_yaw]) * speed * speed
    assert np.all(np.abs(vel) <= vmax * (1 + 1e-6) + 1e-9)
    if len(ts) > 2 and plan.duration > 0:
        acc = np.diff(vel, axis=0) / np.diff(ts)[:, None]
        assert np.all(np.abs(acc) <= amax * 1.02 + 1e-6)
    # each blended waypoint is passed within its zone; a stopped one exactly
    for wp in wps:
        d = np.min(np.linalg.norm(pos[:, :3] - np.array(wp.pose.as_tuple()[:3]), axis=1))
        assert d <= wp.blend + 2.5 * plan.duration / 2000 + 1e-6
    # never slower than stopping at each waypoint; equal when nothing is blended
    stops, here = 0.0, start
    for wp in wps:
        stops += rest_to_rest(here, wp.pose, LIM, speed)
        here = wp.pose
    assert plan.duration <= stops + 1e-9
    if all(wp.blend == 0 for wp in wps[:-1]):
        assert plan.duration == pytest.approx(stops, abs=1e-9)
    assert list(plan.arrivals) == sorted(plan.arrivals)
    assert plan.arrivals[-1] == pytest.approx(plan.duration)


def test_an_approach_flowing_into_a_descent_saves_the_ramp_time():
    start = Pose(0.75, 1.3, 0.45)
    above, grasp = Pose(0.3, 0.5, 0.45, 1.0), Pose(0.3, 0.5, 0.1, 1.0)
    stopped = plan_path(start, [Waypoint(above, 0.0), grasp], LIM)
    blended = plan_path(start, [Waypoint(above, 0.05), grasp], LIM)
    saved = stopped.duration - blended.duration
    assert 0.05 < saved < 0.3, saved            # about one ramp of the shorter leg
    # the descent starts before the travel ends, never below the grasp height
    _, pos, _ = _sample(blended)
    assert pos[:, 2].min() >= 0.1 - 1e-9


def test_a_drop_sharing_no_axis_with_the_travel_overlaps_it_for_the_whole_zone():
    start = Pose(0.0, 0.0, 0.45)
    above, low = Pose(1.0, 0.0, 0.45), Pose(1.0, 0.0, 0.15)
    plan = plan_path(start, [Waypoint(above, 0.3), low], LIM)
    travel, drop = plan.segments
    # the drop starts when the travel has 0.3 m left: longer than any ramp
    assert travel.t0 + travel.duration - drop.t0 > 0.2
    assert plan.pose(drop.t0).x == pytest.approx(0.7, abs=1e-6)
    assert plan.pose(drop.t0).z == pytest.approx(0.45)
    # the travel's own duration is unchanged: only the drop moved earlier
    assert plan.duration < rest_to_rest(start, above, LIM) + rest_to_rest(above, low, LIM) - 0.2
    # a shared axis (z in both) keeps the ramp bound
    shared = plan_path(start, [Waypoint(Pose(1.0, 0.0, 0.40), 0.3), low], LIM)
    t1, t2 = shared.segments
    assert t1.t0 + t1.duration - t2.t0 <= min(t1.ramp, t2.ramp) + 1e-9


@pytest.mark.parametrize("dx,zone", [(0.05, 0.05), (0.1, 0.1), (0.2, 0.2), (0.03, 0.05)])
def test_a_short_travel_between_a_climb_and_a_drop_never_lets_three_overlap(dx, zone):
    """After a lift that closed on nothing: climb 5 cm, a short travel, the drop. The
    drop shares z with the climb: it must not begin before the climb has ended."""
    here = Pose(0.5, 0.5, 0.40, 0.0)
    wps = [Waypoint(Pose(0.5, 0.5, 0.45, 0.0), 0.05), Waypoint(Pose(0.5 + dx, 0.5, 0.45), zone),
           Pose(0.5 + dx, 0.5, 0.10)]
    plan = plan_path(here, wps, LIM)
    climb, _, drop = plan.segments
    assert drop.t0 >= climb.t0 + climb.duration - 1e-12
    ts, pos, vel = _sample(plan, 6000)
    acc = np.diff(vel, axis=0) / np.diff(ts)[:, None]
    amax = np.array([LIM.a_xy, LIM.a_xy, LIM.a_z, LIM.a_yaw])
    assert np.all(np.abs(acc) <= amax * 1.02 + 1e-6)
    assert pos[:, 2].max() <= 0.45 + 1e-9


def test_a_corner_where_an_axis_turns_back_is_not_blended():
    a, b, c = Pose(0.0, 0.0, 0.3), Pose(1.0, 0.0, 0.3), Pose(0.2, 0.5, 0.3)
    blended = plan_path(a, [Waypoint(b, 0.2), c], LIM)
    stopped = plan_path(a, [b, c], LIM)
    assert blended.duration == pytest.approx(stopped.duration)


def test_bad_blends_and_speeds_are_refused():
    with pytest.raises(ValueError, match="zone radius"):
        Waypoint(Pose(0, 0, 0), -0.1)
    with pytest.raises(ValueError, match="zone radius"):
        Waypoint(Pose(0, 0, 0), math.nan)
    with pytest.raises(ValueError, match="speed scale"):
        plan_path(Pose(0, 0, 0), [Pose(1, 0, 0)], LIM, speed=0)


def test_a_move_commanded_during_a_path_replaces_it():
    from drivers.gantry.base import MotionLimits, Pose
    from drivers.gantry.path import plan_path
    from drivers.sim.kinematics import GantryModel

    g = GantryModel()
    g.command_plan(plan_path(Pose(0, 0, 0, 0), [Pose(1.0, 0.0, 0.0, 0.0)], MotionLimits()))
    g.step(0.3)
    x = g.position["x"]
    g.command({"y": 0.2})                # a move from here: the path is gone
    for _ in range(200):
        g.step(0.01)
    assert g.position["x"] == x and g.position["y"] == 0.2
    assert g.axis_velocity("x") == 0.0 and not g.moving
