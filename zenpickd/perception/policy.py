"""The choice of the handle to pick from scored candidates.

The score of a candidate is the forest's success probability,
``predict_proba(X)[:, 1]``: for scikit-learn forests that is the mean over
the trees of each tree's success fraction in the leaf the candidate falls
in. With pure leaves (fully grown trees) it is exactly the share of trees
voting success, the paper's score; with a minimum leaf size (what our
trainer uses, to average label noise) it is the soft-vote version of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["REASONS", "Choice", "choose"]

REASONS = ("best", "low_score_try", "nothing_worth_picking", "stage1_random", "no_handles")


@dataclass(frozen=True)
class Choice:
    """index: the chosen candidate (None: pick nothing); score: its score
    (None without a model); reason: one of REASONS."""

    index: int | None
    score: float | None
    reason: str


def choose(scores, rng: np.random.Generator, *, n: int | None = None, low: float = 0.1,
           p_low: float = 0.05) -> Choice:
    """Choose a candidate.

    scores: (N,) success scores in [0, 1], or None when there is no model;
    then ``n`` (the number of candidates) is required and a uniformly random
    candidate is chosen ("stage1_random"). With scores the best is taken
    ("best"); if its score is below ``low`` it is attempted only with
    probability ``p_low`` ("low_score_try"), else nothing is picked
    ("nothing_worth_picking": the belt is probably empty). No candidates:
    "no_handles". Ties go to the lowest index.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    if not 0.0 <= p_low <= 1.0:
        raise ValueError(f"p_low must be in [0, 1], got {p_low}")
    if scores is None:
        if n is None or n < 0:
            raise ValueError(f"without scores, n (the number of candidates) is needed, got {n}")
        if n == 0:
            return Choice(None, None, "no_handles")
        return Choice(int(rng.integers(n)), None, "stage1_random")
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"scores must be (N,), got shape {s.shape}")
    if n is not None and n != s.shape[0]:
        raise ValueError(f"n={n} candidates but {s.shape[0]} scores")
    if s.shape[0] == 0:
        return Choice(None, None, "no_handles")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite")
    i = int(np.argmax(s))
    best = float(s[i])
    if best >= low:
        return Choice(i, best, "best")
    if rng.random() < p_low:
        return Choice(i, best, "low_score_try")
    return Choice(None, best, "nothing_worth_picking")
