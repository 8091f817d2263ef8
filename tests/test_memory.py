"""The failure memory: spots ride with the belt and are forgotten, candidates
near one lose their place to the next best, stage 1 draws among the others,
and the picker remembers where a pick closed on nothing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_policy import ConstantModel, _scene

from zenpickd.perception.memory import FailureMemory, near_spots


def test_spots_ride_with_the_belt_and_are_forgotten():
    m = FailureMemory(size=2, horizon=10.0)
    m.add(0.50, 0.40, encoder=3.0, t=0.0)
    # a frame captured after the belt ran 0.2 m sees the spot 0.2 m downstream
    assert m.spots(3.2, 5.0) == pytest.approx(np.array([[0.70, 0.40]]))
    m.add(0.60, 0.30, encoder=3.1, t=4.0)
    m.add(0.80, 0.20, encoder=3.1, t=6.0)          # size 2: the first is dropped
    assert len(m.spots(3.1, 6.0)) == 2
    assert m.spots(3.1, 14.5) == pytest.approx(np.array([[0.80, 0.20]]))   # 4.0 + 10 passed
    off = FailureMemory(size=0)
    off.add(0.5, 0.5, 0.0, 0.0)
    assert len(off.spots(0.0, 0.0)) == 0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 1000), r=st.floats(0.005, 0.2))
def test_near_spots_is_the_brute_force_distance(seed, r):
    rng = np.random.default_rng(seed)
    xy, spots = rng.uniform(0, 1, (40, 2)), rng.uniform(0, 1, (3, 2))
    want = [any(np.hypot(*(p - s)) <= r for s in spots) for p in xy]
    assert near_spots(xy, spots, r).tolist() == want


def test_a_candidate_near_a_failed_spot_gives_way_to_the_next_best():
    planner, depth = _scene()
    tall = ConstantModel(lambda x: np.clip(x[:, -1] * 5, 0, 1))
    first = planner.plan(depth, tall, np.random.default_rng(1))
    spot = np.array([[first.chosen["x"], first.chosen["y"]]])
    again = planner.plan(depth, tall, np.random.default_rng(1), avoid=spot)
    d = np.hypot(again.chosen["x"] - spot[0, 0], again.chosen["y"] - spot[0, 1])
    near = near_spots(np.column_stack([again.candidates.x, again.candidates.y]), spot,
                      planner.memory_radius)
    best_far = again.scores[~near].max()
    lowered = again.scores[near].max() * (1 - planner.memory_penalty)
    if best_far > lowered:                     # the far one now wins
        assert d > planner.memory_radius
        assert again.choice.score == pytest.approx(best_far)   # the model's own score
    # stage 1 never draws near a spot while others remain
    for s in range(20):
        p = planner.plan(depth, None, np.random.default_rng(s), avoid=spot)
        assert np.hypot(p.chosen["x"] - spot[0, 0], p.chosen["y"] - spot[0, 1]) > \
            planner.memory_radius


def test_the_picker_remembers_a_closed_on_nothing_where_the_belt_takes_it():
    import asyncio

    from test_picking import BOX, EMPTY, FixedPlanner, _across, _picker, _planner, _up

    from drivers.sim.world import World

    w = World(seed=2, objects=EMPTY)
    w.add_object(BOX, (0.5, 0.5, 0.031))
    w.step(0.5)

    async def main():
        picker = _picker(w, None)
        picker.memory = FailureMemory(size=5, horizon=30.0)
        await _up(picker)
        picker.planner = FixedPlanner(_planner(w), _across(1.2, 0.2))   # beside the box
        res = await picker.pick()
        enc = await picker.plc.belt_position()
        return res, picker._planning(enc + 0.25), picker._last_grasp

    res, plan_fn, grasp = asyncio.run(main())
    assert res.reason == "closed_on_nothing"
    spots = plan_fn.keywords["avoid"]
    # the spot where it failed, 0.25 m on in a frame taken after 0.25 m more belt
    assert spots == pytest.approx(np.array([[grasp[0] + 0.25, grasp[1]]]), abs=1e-6)
