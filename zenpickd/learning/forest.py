"""The stage-2 classifier: a forest whose share of success votes scores a handle.

``make_forest()`` builds it with settings chosen by measurement
(``tools/bench_training.py``, table in docs/learning.md) so that a retrain
on 50,000 attempts of ~1000 features fits in well under the 10 s schedule
on 2 cores while its held-out ROC AUC stays within 0.01 of a default
``RandomForestClassifier(n_estimators=100)``:

- extremely randomised trees (random thresholds: no sort per split),
- bootstrap subsamples of at most ``MAX_SAMPLES`` rows per tree (the fit
  time stops growing with the data; the out-of-bag rows give the score),
- ``max_features="sqrt"`` and a minimum leaf size that keeps trees shallow.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.ensemble import ExtraTreesClassifier
from sklearn.metrics import roc_auc_score

#: Trees in the forest.
N_ESTIMATORS = 100
#: Rows drawn (with replacement) for each tree, at most.
MAX_SAMPLES = 20_000
#: Smallest leaf.
MIN_SAMPLES_LEAF = 3
#: Features tried per split.
MAX_FEATURES = "sqrt"
#: Worker threads (the cell controller has 2 cores; picking gets priority by nice).
N_JOBS = 2


def forest_settings(n_samples: int) -> dict[str, Any]:
    """The keyword arguments ``make_forest`` passes for ``n_samples`` training rows."""
    return {
        "n_estimators": N_ESTIMATORS,
        "max_features": MAX_FEATURES,
        "min_samples_leaf": MIN_SAMPLES_LEAF,
        "bootstrap": True,
        # a fraction (0, 1] or None = all; cap the draw at MAX_SAMPLES rows
        "max_samples": None if n_samples <= MAX_SAMPLES else MAX_SAMPLES / n_samples,
        "oob_score": True,  # keeps oob_decision_function_ for oob_roc_auc
        "n_jobs": N_JOBS,
        "class_weight": None,
    }


def make_forest(n_samples: int, seed: int = 0, **overrides: Any) -> ExtraTreesClassifier:
    """An unfitted classifier for ``n_samples`` rows; ``overrides`` replace settings."""
    kw = forest_settings(n_samples)
    kw.update(overrides)
    return ExtraTreesClassifier(random_state=seed, **kw)


def oob_roc_auc(forest: Any, y: np.ndarray) -> float | None:
    """ROC AUC of the out-of-bag success votes of a forest fitted with ``oob_score=True``.

    Each row is scored only by the trees that did not draw it. None when it
    cannot be computed (one class only, or no out-of-bag votes).
    """
    oob = getattr(forest, "oob_decision_function_", None)
    if oob is None or len(np.unique(y)) < 2:
        return None
    p = oob[:, 1]
    ok = np.isfinite(p)
    if ok.sum() < 2 or len(np.unique(y[ok])) < 2:
        return None
    return float(roc_auc_score(y[ok], p[ok]))
