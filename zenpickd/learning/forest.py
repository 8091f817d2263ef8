"""The stage-2 classifier: a forest whose share of success votes scores a handle.

``make_forest()`` builds it with settings chosen by measurement
(``tools/bench_training.py``, table in docs/learning.md) so that a retrain
on 50,000 attempts of ~1000 features fits in well under the 10 s schedule
on 2 cores while its held-out ROC AUC stays within 0.01 of a default
``RandomForestClassifier(n_estimators=100)``:

- extremely randomised trees (random thresholds: no sort per split),
- bootstrap subsamples of at most ``MAX_SAMPLES`` rows per tree (the fit
  time stops growing with the data; the out-of-bag rows give the score),
- 10 % of the features tried per split (``sqrt`` misses the few informative
  ones too often with random thresholds),
- a minimum leaf that grows with the rows per tree up to 20: large leaves
  average the opening sensor's label noise (and keep model files small);
  small early data sets still get deep enough trees to learn from.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.ensemble import ExtraTreesClassifier
from sklearn.metrics import roc_auc_score

#: Trees in the forest.
N_ESTIMATORS = 100
#: Rows drawn (with replacement) for each tree, at most.
MAX_SAMPLES = 10_000
#: Largest minimum leaf size, reached at MAX_LEAF * LEAF_PER_ROWS rows per tree.
MAX_LEAF = 20
#: Rows per tree for each unit of minimum leaf size.
LEAF_PER_ROWS = 250
#: Share of the features tried per split.
MAX_FEATURES = 0.1
#: Worker threads (the cell controller has 2 cores; picking gets priority by nice).
N_JOBS = 2


def forest_settings(n_samples: int) -> dict[str, Any]:
    """The keyword arguments ``make_forest`` passes for ``n_samples`` training rows."""
    if n_samples < 1:
        raise ValueError(f"forest_settings: expected n_samples >= 1, got {n_samples}")
    rows_per_tree = min(n_samples, MAX_SAMPLES)
    return {
        "n_estimators": N_ESTIMATORS,
        "max_features": MAX_FEATURES,
        "min_samples_leaf": int(np.clip(rows_per_tree // LEAF_PER_ROWS, 1, MAX_LEAF)),
        "bootstrap": True,
        # a fraction (0, 1] or None = all; cap the draw at MAX_SAMPLES rows
        "max_samples": None if n_samples <= MAX_SAMPLES else MAX_SAMPLES / n_samples,
        "oob_score": False,  # oob_roc_auc does it on a subsample, far cheaper
        "n_jobs": N_JOBS,
        "class_weight": None,
    }


def make_forest(n_samples: int, seed: int = 0, **overrides: Any) -> ExtraTreesClassifier:
    """An unfitted classifier for ``n_samples`` rows; ``overrides`` replace settings."""
    kw = forest_settings(n_samples)
    kw.update(overrides)
    return ExtraTreesClassifier(random_state=seed, **kw)


def oob_roc_auc(
    forest: Any, x: np.ndarray, y: np.ndarray, max_rows: int = 5000, seed: int = 0
) -> float | None:
    """Out-of-bag ROC AUC of a fitted bootstrap forest, on at most ``max_rows`` rows.

    Each row is scored only by the trees that did not draw it (from the
    public ``estimators_samples_``). A random subset of rows keeps this cheap
    at 50k attempts (sklearn's own OOB pass copies the whole out-of-bag
    matrix for every tree). None when it cannot be computed (one class).
    """
    n = x.shape[0]
    rows = np.arange(n)
    if n > max_rows:
        rows = np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    xs, ys = x[rows], y[rows]
    if len(np.unique(ys)) < 2:
        return None
    votes = np.zeros(len(rows))
    seen = np.zeros(len(rows))
    for tree, inbag in zip(forest.estimators_, forest.estimators_samples_):
        oob = ~np.isin(rows, inbag)
        if oob.any():
            votes[oob] += tree.predict_proba(xs[oob])[:, 1]
            seen[oob] += 1
    ok = seen > 0
    if len(np.unique(ys[ok])) < 2:
        return None
    return float(roc_auc_score(ys[ok], votes[ok] / seen[ok]))
