"""A fitted scikit-learn forest scored by one compiled pass over its flattened trees.

``predict_proba`` of a forest runs every tree through joblib and a generic
tree walker: for the planner's ~700 candidates and the trainer's 100 trees
that overhead is most of the time. ``CompiledForest`` copies the fitted
trees' arrays once (children, split feature, threshold, the leaf's share of
the class) and walks all of them in one GIL-free numba kernel. Its scores
equal ``predict_proba(X)[:, k]`` exactly: the same float32 input, the same
float64 comparisons ``x <= threshold`` (NaN goes where the node's
``missing_go_to_left`` says), the trees' leaf values added in the same
order and divided by the number of trees (tested).

``compiled(estimator)`` keeps one per fitted forest (weakly: it goes with
the forest) and returns None for anything it cannot compile, so the caller
falls back to ``predict_proba``.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numba
import numpy as np

from zenpickd.perception.parallel import section

__all__ = ["CompiledForest", "compiled"]


@numba.njit(cache=True, nogil=True, parallel=True)
def _walk(x, roots, depth, kids, feature, threshold, value, out,
          block):  # pragma: no cover - compiled
    """out[i] = mean over trees of value[leaf of row i]; x (N, F) float32.

    Breadth-first and branch-free: a block of rows steps down a tree one
    level at a time, every row to kids[node, x > threshold] (a leaf is its
    own child, with threshold +inf), for the tree's depth; the rows' walks
    are independent, so their loads overlap instead of waiting on each other.
    No NaN in x (the caller checks). Blocks are shared among numba's threads.
    """
    n = x.shape[0]
    for bi in numba.prange((n + block - 1) // block):
        b0 = bi * block
        m = min(block, n - b0)
        nodes = np.empty(block, np.int32)
        for g in range(m):
            out[b0 + g] = 0.0
        for t in range(roots.size):
            for g in range(m):
                nodes[g] = roots[t]
            for _ in range(depth[t]):
                for g in range(m):
                    nd = nodes[g]
                    v = x[b0 + g, feature[nd]]
                    nodes[g] = kids[nd, 1 if v > threshold[nd] else 0]
            for g in range(m):
                out[b0 + g] += value[nodes[g]]
        for g in range(m):
            out[b0 + g] /= roots.size


@numba.njit(cache=True, nogil=True)
def _has_nan(x):  # pragma: no cover - compiled
    n = 0
    for v in x.ravel():
        n += v != v
    return n > 0


#: Rows walking a tree together (their features stay in cache).
BLOCK = 128


@dataclass(frozen=True)
class CompiledForest:
    """Flattened trees: node arrays of all trees concatenated, ``roots[t]`` the
    first node and ``depth[t]`` the depth of tree t; ``kids`` (nodes, 2) the
    left and right child (a leaf: itself twice); ``threshold`` float32, the
    largest float32 <= sklearn's float64 threshold (so ``x <= threshold``
    for a float32 x is the same test), +inf at leaves; ``value`` the leaf's
    share of the scored class. ``estimator``: the forest itself, which
    scores rows with a missing (NaN) value."""

    n_features: int
    roots: np.ndarray
    depth: np.ndarray
    kids: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    value: np.ndarray
    estimator: object
    column: int

    @classmethod
    def from_estimator(cls, est, column: int | None) -> CompiledForest:
        """Compile a fitted sklearn forest (or a single tree): a classifier,
        scored by its ``predict_proba(X)[:, column]``, or with column None a
        single-output regressor, scored by its ``predict(X)``."""
        trees = [e.tree_ for e in getattr(est, "estimators_", [est])]
        roots, depth, kids, feat, thr, val = [], [], [], [], [], []
        at = 0
        for tr in trees:
            v = np.asarray(tr.value)[:, 0, :]
            if column is not None and not np.allclose(v.sum(axis=1), 1.0):
                s = v.sum(axis=1, keepdims=True)          # counts (older sklearn): shares
                v = v / np.where(s == 0.0, 1.0, s)
            lc = np.asarray(tr.children_left, np.int64)
            rc = np.asarray(tr.children_right, np.int64)
            leaf = lc < 0
            me = np.arange(tr.node_count) + at
            roots.append(at)
            depth.append(int(tr.max_depth))
            kids.append(np.stack([np.where(leaf, me, lc + at), np.where(leaf, me, rc + at)], 1))
            feat.append(np.where(leaf, 0, np.asarray(tr.feature, np.int64)))
            t64 = np.asarray(tr.threshold, np.float64)
            t32 = t64.astype(np.float32)
            t32 = np.where(t32.astype(np.float64) > t64, np.nextafter(t32, np.float32(-np.inf)),
                           t32).astype(np.float32)
            thr.append(np.where(leaf, np.float32(np.inf), t32))
            val.append(np.ascontiguousarray(v[:, 0 if column is None else column], np.float64))
            at += tr.node_count
        return cls(int(est.n_features_in_), np.asarray(roots, np.int32),
                   np.asarray(depth, np.int64),
                   np.ascontiguousarray(np.concatenate(kids), dtype=np.int32),
                   np.concatenate(feat).astype(np.int32), np.concatenate(thr).astype(np.float32),
                   np.concatenate(val), est, column)

    def scores(self, x) -> np.ndarray:
        """(N,) float64 scores of X (N, n_features) (cast to float32, as sklearn does)."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"X must be (N, {self.n_features}), got {x.shape}")
        if _has_nan(x):      # sklearn's own walk knows where missing values go
            if self.column is None:
                return np.asarray(self.estimator.predict(x), np.float64)
            return np.asarray(self.estimator.predict_proba(x)[:, self.column], np.float64)
        out = np.empty(x.shape[0])
        if x.shape[0]:
            with section():
                _walk(x, self.roots, self.depth, self.kids, self.feature, self.threshold,
                      self.value, out, BLOCK)
        return out


_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_lock = threading.Lock()


def compiled(est) -> CompiledForest | None:
    """The CompiledForest of a fitted sklearn tree-ensemble classifier with
    classes [0, 1] (scoring class 1), built once per estimator; None for
    any other model."""
    from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    if not isinstance(est, ExtraTreesClassifier | RandomForestClassifier |
                      DecisionTreeClassifier):
        return None
    classes = list(getattr(est, "classes_", []))
    if classes != [0, 1] or getattr(est, "n_outputs_", 1) != 1:
        return None
    fitted = getattr(est, "estimators_", None) or getattr(est, "tree_", None)
    if fitted is None:
        return None
    with _lock:
        hit = _cache.get(est)
        if hit is None or hit[0] is not fitted:        # a refit makes new trees
            hit = _cache[est] = (fitted, CompiledForest.from_estimator(est, classes.index(1)))
    return hit[1]
