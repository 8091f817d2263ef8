"""Every closed handle, scored through a cascade: a cheap score on all of them,
the full features and the forest only for the best few hundred.

A pile has tens of thousands of closed handles (44 k after merging runs of
the same grasp on neighbouring lines); full features cost ~20 us each and
the forest ~10 us, so scoring them all takes seconds. The cascade:

1. ``cheap_features`` for every handle: ``CHEAP_NAMES``, from quantities the
   search already has (opening, z, weight, the rise of its interior) and a
   few lookups in 2.5 cm box means of the heightmap and of the unknown
   mask around the fingers, in one compiled pass (~0.1 us a handle).
2. A small regression forest on those (``Distiller``), *derived from the
   big forest*: fitted on the handles the planner scored in full in its
   last few decisions, its target being the big forest's best score over a
   handle's extra openings. When the planner's model changes, the kept
   feature rows are scored again by the new model before refitting, so the
   cheap score always follows the model in use.
3. The best ``top`` handles by the cheap score, plus ``explore`` drawn as
   stage 1 draws (by weight) from the rest, get their extra openings, full
   features and the forest's score; the choice is the usual one.

The drawn share keeps the distiller's data from being only what it already
ranks high (it learns where it is wrong) and keeps stage 1's variety in
every decision. Before the first fit for a model (nothing kept yet) the
planner scores the usual weighted sample, which then seeds the distiller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from zenpickd.perception.grid import Grid
from zenpickd.perception.handles import WEIGHT_CAP
from zenpickd.perception.handles_types import Handles
from zenpickd.perception.parallel import section

__all__ = ["CHEAP_NAMES", "Distiller", "box_means", "cheap_features"]

#: Box half-width (cells) of the means the cheap features look up: 5 x 5 cells.
BOX = 2
#: Across-line offsets (m) of the looked-up points.
ACROSS = (-0.03, 0.0, 0.03)
#: Beyond the outer face of a finger, where the looked-up outer points lie (m).
OUTSIDE = 0.02

CHEAP_NAMES = (
    "opening", "z", "weight", "rise",
    *(f"h_{a}_{b}" for b in ("minus", "mid", "plus")
      for a in ("outL", "fingerL", "centre", "fingerR", "outR")),
    "unknown_fingerL", "unknown_centre", "unknown_fingerR",
)
"""The cheap features, in order: opening (m), z (m), weight (m, capped as
sampling caps it), rise (the interior's highest max-filtered height minus
z, m); the box-mean height minus z at 5 points along the closing line
(outside the left finger, the left finger, the centre, the right finger,
outside the right finger) times 3 across it (-3, 0, +3 cm); the unknown
share at the fingers and the centre."""


@numba.njit(cache=True, nogil=True)
def _box_means(a, r, out):  # pragma: no cover - compiled
    """out[i, j] = mean of a over the (2r+1)^2 box at (i, j), clipped to the grid."""
    ny, nx = a.shape
    c = np.zeros((ny + 1, nx + 1))
    for i in range(ny):
        acc = 0.0
        for j in range(nx):
            acc += a[i, j]
            c[i + 1, j + 1] = c[i, j + 1] + acc
    for i in range(ny):
        i0 = max(i - r, 0)
        i1 = min(i + r + 1, ny)
        for j in range(nx):
            j0 = max(j - r, 0)
            j1 = min(j + r + 1, nx)
            s = c[i1, j1] - c[i0, j1] - c[i1, j0] + c[i0, j0]
            out[i, j] = s / ((i1 - i0) * (j1 - j0))


def box_means(a, r: int = BOX) -> np.ndarray:
    """(ny, nx) float64: the mean of a (ny, nx) over the (2r+1) x (2r+1) cells
    around each cell (clipped at the edges)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    out = np.empty(a.shape)
    if a.size:
        _box_means(a, int(r), out)
    return out


@numba.njit(cache=True, nogil=True, parallel=True)
def _cheap(bh, bu, x0, y0, cell, x, y, z, ca, sa, opening, weight, top, thick, along_out,
           across, cap, out):  # pragma: no cover - compiled
    """The rows of ``cheap_features``; handles shared among numba's threads."""
    ny, nx = bh.shape
    na = across.size
    for n in numba.prange(x.size):
        out[n, 0] = opening[n]
        out[n, 1] = z[n]
        out[n, 2] = min(weight[n], cap)
        out[n, 3] = top[n] - z[n]
        half = 0.5 * opening[n]
        for q in range(5):
            if q == 0:
                a = -(half + thick + along_out)
            elif q == 1:
                a = -(half + 0.5 * thick)
            elif q == 2:
                a = 0.0
            elif q == 3:
                a = half + 0.5 * thick
            else:
                a = half + thick + along_out
            for k in range(na):
                b = across[k]
                px = x[n] + a * ca[n] - b * sa[n]
                py = y[n] + a * sa[n] + b * ca[n]
                i = min(max(math.floor((py - y0) / cell), 0), ny - 1)
                j = min(max(math.floor((px - x0) / cell), 0), nx - 1)
                out[n, 4 + k * 5 + q] = bh[i, j] - z[n]
                if k == na // 2 and q >= 1 and q <= 3:
                    out[n, 4 + 5 * na + (q - 1)] = bu[i, j]


def cheap_features(hm, unknown, grid: Grid, thickness: float, handles: Handles, top,
                   *, boxes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N, len(CHEAP_NAMES)) float32 cheap features of ``handles`` (see
    CHEAP_NAMES). hm (ny, nx) m; unknown (ny, nx) bool or None; thickness:
    the finger's extent along the closing line (m); top (N,) m: each
    handle's highest interior height (``find_handles(with_top=True)``).
    ``boxes``: ``box_means`` of hm and of the unknown mask, if already made.
    Points off the grid read its nearest edge cell.
    """
    n = len(handles)
    out = np.empty((n, len(CHEAP_NAMES)), np.float32)
    if n == 0:
        return out
    if boxes is None:
        unk = np.zeros(grid.shape) if unknown is None else np.asarray(unknown, np.float64)
        boxes = box_means(hm), box_means(unk)
    bh, bu = boxes
    h = handles
    with section():
        _cheap(bh, bu, grid.x0, grid.y0, grid.cell, h.x, h.y, h.z, np.cos(h.angle),
               np.sin(h.angle), h.opening, h.weight, np.asarray(top, np.float64),
               float(thickness), OUTSIDE, np.asarray(ACROSS, np.float64), WEIGHT_CAP, out)
    return out


@dataclass
class _Decision:
    """What one decision scored in full: the cheap rows of its handles, the
    full feature rows of their candidates, each candidate's handle, and the
    candidates' scores under ``scored_by``."""

    cheap: np.ndarray
    features: np.ndarray
    handle: np.ndarray
    scores: np.ndarray
    scored_by: object


@dataclass
class Distiller:
    """The cheap score: a small regression forest on cheap features fitted
    to the big model's scores (see the module docstring).

    keep: decisions kept for fitting; trees, depth, min_leaf: the small
    forest (sklearn ``ExtraTreesRegressor``, scored by ``treescore``); seed.
    """

    keep: int = 4
    trees: int = 20
    depth: int = 8
    min_leaf: int = 5
    seed: int = 0
    _kept: list = field(default_factory=list)
    _fitted_for: object = None
    _forest: object = None
    _stamp: int = 0
    _fitted_stamp: int = -1

    def ready(self, model) -> bool:
        """Fitted for ``model`` (its scores rank the handles)?"""
        return self._forest is not None and self._fitted_for is model

    def add(self, model, cheap: np.ndarray, features: np.ndarray, handle: np.ndarray,
            scores: np.ndarray) -> None:
        """Keep one decision: cheap (H, C) rows of its fully scored handles,
        features (N, F) of their N candidates, handle (N,) in [0, H), scores
        (N,) by ``model``."""
        self._kept.append(_Decision(np.asarray(cheap, np.float32), features,
                                    np.asarray(handle, np.int64),
                                    np.asarray(scores, np.float64), model))
        del self._kept[:-self.keep]
        self._stamp += 1

    def fit(self, model, score) -> bool:
        """Refit on the kept decisions for ``model``; rows another model scored
        are scored again with ``score(features) -> (N,)``. Returns whether a
        fit was made (there is something to fit on, and it changed)."""
        from sklearn.ensemble import ExtraTreesRegressor

        from zenpickd.perception.treescore import CompiledForest

        if not self._kept or (self._fitted_for is model and self._fitted_stamp == self._stamp):
            return False
        xs, ys = [], []
        for d in self._kept:
            if d.scored_by is not model:
                d.scores = np.asarray(score(d.features), np.float64)
                d.scored_by = model
            best = np.full(d.cheap.shape[0], -np.inf)
            np.maximum.at(best, d.handle, d.scores)
            ok = np.isfinite(best)
            xs.append(d.cheap[ok])
            ys.append(best[ok])
        x, y = np.concatenate(xs), np.concatenate(ys)
        if x.shape[0] < 2:
            return False
        reg = ExtraTreesRegressor(n_estimators=self.trees, max_depth=self.depth,
                                  min_samples_leaf=self.min_leaf, max_features=0.5,
                                  random_state=self.seed, n_jobs=1)
        reg.fit(x, y)
        self._forest = CompiledForest.from_estimator(reg, None)
        self._fitted_for = model
        self._fitted_stamp = self._stamp
        return True

    def predict(self, cheap: np.ndarray) -> np.ndarray:
        """Cheap scores (N,) of cheap rows (N, C)."""
        if self._forest is None:
            raise RuntimeError("Distiller.predict before a fit")
        return self._forest.scores(cheap)

    def forget(self) -> None:
        """Drop everything (a new scene or planner configuration)."""
        self._kept.clear()
        self._forest = self._fitted_for = None
        self._fitted_stamp = -1
