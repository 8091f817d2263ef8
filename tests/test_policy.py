"""The choice of a handle, and the planner that feeds it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenpickd.perception.policy import REASONS, Choice, choose


def rng(seed=0):
    return np.random.default_rng(seed)


def test_best_is_the_highest_score():
    c = choose(np.array([0.2, 0.9, 0.5]), rng())
    assert c == Choice(1, 0.9, "best")


def test_ties_go_to_the_first():
    assert choose(np.array([0.4, 0.7, 0.7]), rng()).index == 1


def test_low_best_is_tried_about_p_low_of_the_time():
    scores = np.array([0.05, 0.02])
    r = rng(1)
    picks = [choose(scores, r) for _ in range(4000)]
    tried = [c for c in picks if c.index is not None]
    assert all(c.reason == "low_score_try" and c.index == 0 for c in tried)
    assert all(c.reason == "nothing_worth_picking" and c.score == 0.05
               for c in picks if c.index is None)
    share = len(tried) / len(picks)
    assert 0.035 < share < 0.065        # 5 % +- 4.4 sigma


def test_threshold_is_inclusive_of_low():
    assert choose(np.array([0.1]), rng()).reason == "best"


def test_without_a_model_a_uniform_stage1_handle():
    r = rng(2)
    idx = [choose(None, r, n=5).index for _ in range(5000)]
    counts = np.bincount(idx, minlength=5)
    assert all(choose(None, r, n=5).reason == "stage1_random" for _ in range(3))
    assert counts.min() > 880 and counts.max() < 1120      # ~1000 each


def test_no_handles():
    assert choose(np.zeros(0), rng()) == Choice(None, None, "no_handles")
    assert choose(None, rng(), n=0) == Choice(None, None, "no_handles")


def test_same_seed_same_choice():
    s = np.full(10, 0.01)
    a = [choose(s, rng(7)).reason for _ in range(1)]
    b = [choose(s, rng(7)).reason for _ in range(1)]
    assert a == b


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=50), st.integers(0, 2**32 - 1))
def test_choice_is_the_argmax_or_nothing(scores, seed):
    s = np.array(scores)
    c = choose(s, rng(seed))
    assert c.reason in REASONS
    assert c.score == s.max()
    if c.index is not None:
        assert s[c.index] == s.max()
    else:
        assert s.max() < 0.1


@pytest.mark.parametrize(
    "args, kw, err",
    [
        ((None, rng()), {}, ValueError),
        ((np.zeros((2, 2)), rng()), {}, ValueError),
        ((np.array([np.nan]), rng()), {}, ValueError),
        ((np.array([0.5]), 3), {}, TypeError),
        ((np.array([0.5, 0.2]), rng()), {"n": 3}, ValueError),
    ],
)
def test_bad_inputs_are_refused(args, kw, err):
    with pytest.raises(err):
        choose(*args, **kw)


# -- the planner ---------------------------------------------------------------

def _scene():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import synthetic as S

    from zenpickd.gripper import GripperModel
    from zenpickd.perception.grid import Grid
    from zenpickd.perception.pipeline import Planner

    grid = Grid()
    cam = S.oblique_camera()
    boxes = S.random_pile(np.random.default_rng(0), 10, grid)
    depth = S.render_boxes(boxes, cam, noise_rng=np.random.default_rng(1))
    return Planner(cam.calibration(), grid, GripperModel(cell=grid.cell), n_sample=50), depth


class ConstantModel:
    classes_ = np.array([0, 1])

    def __init__(self, p):
        self.p = p

    def predict_proba(self, x):
        return np.column_stack([1 - self.p(x), self.p(x)])


def test_planner_without_model_picks_a_sampled_candidate():
    from zenpickd.perception.features import feature_length

    planner, depth = _scene()
    plan = planner.plan(depth, None, rng(0))
    n = len(plan.candidates)
    assert n > 0 and len(plan.handles) >= 50
    assert plan.features.shape == (n, feature_length(planner.feature_cfg))
    assert plan.choice.reason == "stage1_random" and plan.scores is None
    assert plan.chosen == plan.candidates.row(plan.choice.index)
    assert plan.slices[plan.choice.index].shape == (3, 80, 39)
    assert set(plan.timings) >= {"heightmap", "handles", "sample", "features", "score",
                                 "total"}


def test_planner_takes_the_model_best_and_skips_an_empty_looking_belt():
    planner, depth = _scene()
    # the model likes tall handles: the chosen one is the tallest candidate
    plan = planner.plan(depth, ConstantModel(lambda x: np.clip(x[:, -1] * 5, 0, 1)), rng(1))
    assert plan.choice.reason == "best"
    assert plan.chosen["z"] == pytest.approx(plan.candidates.z.max())
    low = [planner.plan(depth, ConstantModel(lambda x: np.full(len(x), 0.01)), rng(s)).choice
           for s in range(5)]
    assert {c.reason for c in low} <= {"nothing_worth_picking", "low_score_try"}


def test_bench_quick_reports_the_figures():
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "tools" / "bench_perception.py"),
                          "--quick"], capture_output=True, text=True, timeout=240, check=True)
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("decision_ms", "all_handles_ms", "dtcwt_speedup", "heightmap_ms",
                "handles_ms", "features_ms", "score_ms", "all_cheap_ms", "all_distill_ms",
                "loop_lag_ms_p99", "loop_lag_cascade_ms_p99", "threads"):
        assert figures[key] is not None, key
    assert figures["candidates"] > 0 and figures["dtcwt_speedup"] > 1
    # the cascade scored every (merged) closed handle cheaply, a few hundred in full
    assert figures["all_closed_handles"] > figures["all_candidates"] > 0


def test_not_worth_picking_follows_the_models_base_rate(tmp_path):
    # a model trained where 80 % of picks hold: a best handle at 0.3 is not
    # worth a cycle (the belt advances instead); early, at 10 %, it still is
    from drivers.sim.waste import ObjectMix
    from drivers.sim.world import World
    from zenpickd.calibration import ProjectiveCalibration
    from zenpickd.gripper import GripperModel
    from zenpickd.learning.model import LoadedModel
    from zenpickd.perception.grid import Grid
    from zenpickd.perception.pipeline import Planner

    w = World(seed=0, objects=ObjectMix(count=0, kinds={}))
    cal = ProjectiveCalibration(matrix=w.true_projective_matrix(), rms=0.0, max_residual=0.0)
    pl = Planner(cal, Grid(), GripperModel(w.config.gripper.geometry), low=0.1, low_rel=0.5)
    w.close()

    def model(pos, n):
        return LoadedModel(1, {"sample_count": n, "positives": pos, "feature_length": 3},
                           tmp_path, None)

    assert model(240, 300).base_rate == pytest.approx(0.8)
    assert pl.low_for(model(240, 300)) == pytest.approx(0.4)
    assert pl.low_for(model(3, 30)) == pytest.approx(0.1)      # the absolute floor
    assert pl.low_for(None) == pytest.approx(0.1)
    assert model(0, 0).base_rate == 0.0
    s = np.array([0.3, 0.2])
    assert choose(s, np.random.default_rng(0), low=pl.low_for(model(240, 300)),
                  p_low=0.0).reason == "nothing_worth_picking"
    assert choose(s, np.random.default_rng(0), low=pl.low_for(model(3, 30)),
                  p_low=0.0).reason == "best"


def test_two_planners_in_two_threads_decide_as_one_does():
    """The parallel kernels run one at a time (their threading layer must not
    be entered from two threads at once): planners in two threads decide
    exactly as they do alone."""
    from concurrent.futures import ThreadPoolExecutor

    planner, depth = _scene()
    other, _ = _scene()
    model = ConstantModel(lambda x: np.clip(x[:, -1] * 5, 0, 1))
    alone = [planner.plan(depth, model, rng(s)).chosen for s in range(4)]
    with ThreadPoolExecutor(2) as pool:
        futs = [pool.submit(p.plan, depth, model, rng(s))
                for s in range(4) for p in (planner, other)]
        together = [f.result().chosen for f in futs]
    assert together[0::2] == alone and together[1::2] == alone
