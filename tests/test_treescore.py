"""Compiled forests score exactly as scikit-learn does."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.ensemble import ExtraTreesClassifier, ExtraTreesRegressor, RandomForestClassifier
from sklearn.tree import DecisionTreeClassifier

from zenpickd.perception.pipeline import score_candidates
from zenpickd.perception.treescore import CompiledForest, compiled


def data(seed: int, n: int = 600, f: int = 30, levels: int | None = None):
    """Rows with a learnable label; ``levels``: values on a coarse grid, so
    that many equal the thresholds (ties decide left or right)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, f))
    if levels:
        x = np.round(x * levels) / levels
    y = (x[:, 0] + x[:, 1] * x[:, 2] + rng.normal(0, 0.5, n) > 0).astype(int)
    return x.astype(np.float32), y


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["et", "rf", "tree"]),
       levels=st.sampled_from([None, 2, 8]), leaf=st.sampled_from([1, 5, 20]))
def test_compiled_scores_equal_predict_proba(seed, kind, levels, leaf):
    x, y = data(seed, levels=levels)
    est = {"et": ExtraTreesClassifier(20, min_samples_leaf=leaf, random_state=seed),
           "rf": RandomForestClassifier(20, min_samples_leaf=leaf, random_state=seed),
           "tree": DecisionTreeClassifier(min_samples_leaf=leaf, random_state=seed)}[kind]
    est.fit(x, y)
    xt, _ = data(seed + 1, n=333, levels=levels)
    xt = np.concatenate([xt, x[:50]])                         # rows on training values too
    np.testing.assert_array_equal(compiled(est).scores(xt), est.predict_proba(xt)[:, 1])
    # float64 rows are cast to float32 first, as sklearn does
    x64 = xt.astype(np.float64) + 1e-9
    np.testing.assert_array_equal(compiled(est).scores(x64), est.predict_proba(x64)[:, 1])


def test_a_regressor_compiles_to_its_predict():
    x, _ = data(3)
    y = x[:, 0] ** 2 + x[:, 1]
    reg = ExtraTreesRegressor(15, min_samples_leaf=3, max_depth=8, random_state=0).fit(x, y)
    xt, _ = data(4, n=500)
    np.testing.assert_array_equal(CompiledForest.from_estimator(reg, None).scores(xt),
                                  reg.predict(xt))


def test_missing_values_are_scored_by_sklearn():
    x, y = data(5)
    est = ExtraTreesClassifier(10, random_state=0).fit(x, y)
    xt, _ = data(6, n=20)
    xt[3, 0] = np.nan
    np.testing.assert_array_equal(compiled(est).scores(xt), est.predict_proba(xt)[:, 1])


def test_the_cache_follows_refits_and_refuses_what_it_cannot_compile():
    x, y = data(7)
    est = ExtraTreesClassifier(5, random_state=0).fit(x, y)
    first = compiled(est)
    assert compiled(est) is first
    est.fit(x[::-1], y[::-1])                                   # new trees
    again = compiled(est)
    assert again is not first
    np.testing.assert_array_equal(again.scores(x), est.predict_proba(x)[:, 1])
    assert compiled(ExtraTreesClassifier(3).fit(x, y * 2 + 1)) is None     # classes [1, 3]
    assert compiled(object()) is None
    with pytest.raises(ValueError, match=r"X must be \(N, 30\)"):
        first.scores(np.zeros((2, 29), np.float32))


def test_score_candidates_uses_the_compiled_forest_of_a_loaded_model():
    x, y = data(8)
    est = ExtraTreesClassifier(10, random_state=0).fit(x, y)

    class Loaded:                      # what the daemon's LoadedModel exposes
        estimator = est

        def score(self, features):
            raise AssertionError("the compiled forest should have scored these")

    xt, _ = data(9, n=100)
    want = est.predict_proba(xt)[:, 1]
    np.testing.assert_array_equal(score_candidates(Loaded(), xt), want)
    np.testing.assert_array_equal(score_candidates(est, xt), want)
