"""From a depth frame to the handle to pick: heightmap -> closed handles ->
sample -> extra openings -> features -> scores -> choice.

Pure: no I/O, no asyncio; the daemon runs ``Planner.plan`` in an executor,
the benchmark and the tools call it directly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from zenpickd.perception.features import (
    CandidateSlices,
    FeatureConfig,
    compute_features,
    feature_length,
)
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles_types import Handles
from zenpickd.perception.policy import Choice, choose

__all__ = ["Plan", "Planner", "score_candidates", "warm_kernels"]


@dataclass
class Plan:
    """Everything one decision saw and made.

    heightmap (ny, nx) float32 m and unknown (ny, nx) bool; handles: every
    closed handle found; candidates: the scored ones (sample x extra
    openings, or all); slices: the candidates' raw slices (``slices[i]`` is
    (3, rows, cols) float32, ``slices.unknown(i)`` the unknown flags);
    features (N, F) float32; scores (N,) or None without a model; choice;
    chosen: the chosen candidate as a dict (None if nothing); timings:
    seconds per stage (heightmap, handles, sample, features, score, choose,
    total; with the cascade also cheap and distill); cheap_scores: with the
    cascade, the cheap score of every closed handle (None before the
    distiller's first fit and without the cascade).
    """

    heightmap: np.ndarray
    unknown: np.ndarray
    handles: Handles
    candidates: Handles
    slices: CandidateSlices
    features: np.ndarray
    scores: np.ndarray | None
    choice: Choice
    chosen: dict | None
    timings: dict[str, float] = field(default_factory=dict)
    cheap_scores: np.ndarray | None = None


def score_candidates(model, features: np.ndarray) -> np.ndarray:
    """Success scores (N,) in [0, 1] of features (N, F) from ``model``.

    ``model``: a scikit-learn classifier (``predict_proba``; the column of
    class 1 is used) or the daemon's loaded model (``score(X)``, which is its
    ``estimator``'s ``predict_proba``). A fitted sklearn forest with classes
    [0, 1], given or as the loaded model's ``estimator``, is scored by its
    compiled trees (``treescore``): the same numbers, ~2.5x faster.
    """
    from zenpickd.perception.treescore import compiled

    if features.shape[0] == 0:
        return np.zeros(0)
    est = model if hasattr(model, "predict_proba") else getattr(model, "estimator", None)
    cf = compiled(est) if est is not None else None
    if cf is not None and features.ndim == 2 and features.shape[1] == cf.n_features:
        return cf.scores(features)
    if hasattr(model, "predict_proba"):
        p = np.asarray(model.predict_proba(features))
        classes = list(getattr(model, "classes_", [0, 1]))
        if 1 not in classes or p.ndim != 2:
            raise ValueError(f"model must classify labels [0, 1], has classes {classes}")
        return p[:, classes.index(1)].astype(np.float64)
    if hasattr(model, "score"):
        return np.asarray(model.score(features), dtype=np.float64).reshape(-1)
    raise TypeError(f"model must have predict_proba(X) or score(X), got {type(model).__name__}")


_warm_lock = threading.Lock()
_warm = False


def warm_kernels() -> None:
    """Compile (or load from numba's cache) the kernels a plan with a model
    and the cascade use, on tiny inputs, once per process: the first plan
    calls it, so the daemon's warm-up plan on a blank frame (no model) also
    readies the compiled forest and the cascade instead of the first pick."""
    global _warm
    with _warm_lock:
        if _warm:
            return
        from sklearn.ensemble import ExtraTreesClassifier

        from zenpickd.perception.cascade import CHEAP_NAMES, Distiller, cheap_features
        from zenpickd.perception.handles import _merge_runs_nb
        from zenpickd.perception.treescore import compiled

        x = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0], [1.0, 1.0]], np.float32)
        compiled(ExtraTreesClassifier(2, random_state=0).fit(x, [0, 1, 0, 1])).scores(x)
        g = Grid(nx=4, ny=4)
        h = Handles(*(np.full(1, v) for v in (0.01, 0.01, 0.0, 0.0, 0.01, 0.0, 0.01)))
        cheap = cheap_features(np.zeros(g.shape), None, g, 0.025, h, np.zeros(1))
        d = Distiller(trees=1)
        d.add(0, np.zeros((2, len(CHEAP_NAMES))), np.zeros((2, 1), np.float32),
              np.array([0, 1]), np.array([0.0, 1.0]))
        d.fit(0, None)
        d.predict(cheap)
        z = np.zeros(1, np.int32)
        _merge_runs_nb(z, z, z, z + 2, np.zeros(1, np.float32), np.array([4]), 2, 0.0)
        _warm = True


class Planner:
    """Decides where to pick from a depth frame.

    calib: camera-to-gantry calibration (``zenpickd.calibration``); grid: the
    heightmap grid; gripper: ``zenpickd.gripper.GripperModel``; feature_cfg:
    the features (its finger_thickness is replaced by the gripper's);
    n_sample: stage-1 sample size; n_angles: closing directions searched;
    low, p_low: the choice's low-score rule; low_rel: the threshold is at
        least ``low_rel`` times the model's ``base_rate`` (its training
        data's success share), so "not worth picking" follows what this
        cell's picks achieve; denoise: search the handles
    (and check their extra openings) on the 3 x 3 median of the heightmap
    (features still see the heightmap itself); min_rise, min_weight: the
    handle filter of ``find_handles`` (m); threads: numba threads the
    compiled stages share within one plan (None: numba's default, one per
    core; 1: all on the calling thread); cascade: with a model, score every
    closed handle through the cascade (``zenpickd.perception.cascade``):
    the cheap score on all, full features and the model for the best
    ``cascade_top`` and ``cascade_explore`` more drawn by weight. A planner
    keeps the cascade's distiller between plans: use one from one thread.
    """

    def __init__(self, calib, grid: Grid, gripper, feature_cfg: FeatureConfig | None = None,
                 n_sample: int = 200, n_angles: int = 16, *, low: float = 0.1,
                 p_low: float = 0.05, low_rel: float = 0.0, denoise: bool = True,
                 memory_radius: float = 0.03, memory_penalty: float = 0.5,
                 min_rise: float | None = None, min_weight: float = 0.0,
                 threads: int | None = None, cascade: bool = False, cascade_top: int = 200,
                 cascade_explore: int = 50) -> None:
        from zenpickd.perception.cascade import Distiller
        from zenpickd.perception.handles import MIN_RISE

        if not isinstance(grid, Grid):
            raise TypeError(f"grid must be a Grid, got {type(grid).__name__}")
        if n_sample < 1 or n_angles < 1:
            raise ValueError(f"n_sample and n_angles must be >= 1, got {n_sample}, {n_angles}")
        cfg = feature_cfg if feature_cfg is not None else FeatureConfig()
        thickness = gripper.thickness_cells * gripper.cell
        self.feature_cfg = dataclasses.replace(cfg, finger_thickness=thickness)
        self.calib, self.grid, self.gripper = calib, grid, gripper
        self.n_sample, self.n_angles = int(n_sample), int(n_angles)
        self.low, self.p_low, self.low_rel = float(low), float(p_low), float(low_rel)
        self.memory_radius, self.memory_penalty = float(memory_radius), float(memory_penalty)
        self.denoise = bool(denoise)
        self.min_rise = MIN_RISE if min_rise is None else float(min_rise)
        self.min_weight = float(min_weight)
        if not self.min_rise >= 0 or not self.min_weight >= 0:
            raise ValueError(f"min_rise and min_weight must be >= 0 m, got {self.min_rise}, "
                             f"{self.min_weight}")
        import numba

        if threads is not None and not 1 <= int(threads) <= numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must be in [1, {numba.config.NUMBA_NUM_THREADS}], "
                             f"got {threads}")
        self.threads = numba.config.NUMBA_NUM_THREADS if threads is None else int(threads)
        if cascade_top < 1 or cascade_explore < 0:
            raise ValueError(f"cascade_top must be >= 1 and cascade_explore >= 0, got "
                             f"{cascade_top}, {cascade_explore}")
        self.cascade = bool(cascade)
        self.cascade_top, self.cascade_explore = int(cascade_top), int(cascade_explore)
        self.distiller = Distiller()
        self._projector = None

    @property
    def feature_length(self) -> int:
        return feature_length(self.feature_cfg)

    def heightmap(self, depth) -> tuple[np.ndarray, np.ndarray]:
        """(hm (ny, nx) float32 m, unknown (ny, nx) bool) of a depth frame (H, W)."""
        from zenpickd.perception.heightmap import HeightmapProjector

        d = np.asarray(depth)
        if d.ndim != 2:
            raise ValueError(f"depth must be a 2-D image, got shape {d.shape}")
        p = self._projector
        if p is None or p.image_shape != d.shape:
            p = self._projector = HeightmapProjector(self.calib, self.grid, d.shape)
        return p(d)

    def low_for(self, model) -> float:
        """The low-score threshold with ``model``: max(low, low_rel * base rate)."""
        return max(self.low, self.low_rel * float(getattr(model, "base_rate", 0.0) or 0.0))

    def plan(self, depth, model=None, rng: np.random.Generator | None = None, *,
             all_handles: bool | None = None, avoid: np.ndarray | None = None) -> Plan:
        """Decide on one depth frame (H, W) (metres, or uint16 mm; 0 = invalid).

        model: None (stage 1 only: a random sampled handle) or a classifier
        (see ``score_candidates``); rng: a seeded Generator (sampling, choice);
        all_handles: score every closed handle through the cascade (None:
        the planner's ``cascade``; it needs a model, stage 1 samples); avoid:
        (K, 2) spots (m, the frame's x-y) where picks just failed
        (``zenpickd.perception.memory``): candidates within ``memory_radius``
        of one score ``memory_penalty`` less (a share), and stage 1 draws
        among the others.
        """
        with self._threads():
            warm_kernels()
            t0 = time.perf_counter()
            hm, unknown = self.heightmap(depth)
            t_hm = time.perf_counter() - t0
            plan = self.plan_heightmap(hm, unknown, model, rng, all_handles=all_handles,
                                       avoid=avoid)
        plan.timings = {"heightmap": t_hm, **plan.timings, "total": time.perf_counter() - t0}
        return plan

    @contextlib.contextmanager
    def _threads(self):
        """numba's threads for this thread's parallel kernels set to ``threads``."""
        import numba

        prev = numba.get_num_threads()
        numba.set_num_threads(self.threads)
        try:
            yield
        finally:
            numba.set_num_threads(prev)

    def plan_heightmap(self, hm, unknown, model=None, rng: np.random.Generator | None = None,
                       *, all_handles: bool | None = None,
                       avoid: np.ndarray | None = None) -> Plan:
        """Like ``plan`` from a heightmap (ny, nx) m and its unknown mask (or None)."""
        with self._threads():
            return self._plan_heightmap(hm, unknown, model, rng, all_handles, avoid)

    def _choose(self, scores, cands, rng, model, avoid) -> Choice:
        """``policy.choose`` with the failure memory: candidates near a spot in
        ``avoid`` score ``memory_penalty`` less (the choice keeps the model's own
        score), and stage 1 draws among the others while there are any."""
        from zenpickd.perception.memory import near_spots

        low = self.low_for(model)
        near = None
        if avoid is not None and len(avoid) and len(cands) and self.memory_penalty > 0:
            near = near_spots(np.column_stack([cands.x, cands.y]), avoid, self.memory_radius)
            if not near.any():
                near = None
        if near is None:
            return choose(scores, rng, n=len(cands), low=low, p_low=self.p_low)
        if scores is None:
            rest = np.flatnonzero(~near)
            if rest.size == 0:
                return choose(None, rng, n=len(cands))
            c = choose(None, rng, n=rest.size)
            return Choice(int(rest[c.index]), None, c.reason)
        lowered = np.where(near, scores * (1.0 - self.memory_penalty), scores)
        c = choose(lowered, rng, n=len(cands), low=low, p_low=self.p_low)
        if c.index is None:
            return c
        return Choice(c.index, float(scores[c.index]), c.reason)

    def _plan_heightmap(self, hm, unknown, model, rng, all_handles: bool, avoid) -> Plan:
        from zenpickd.perception.denoise import median3
        from zenpickd.perception.handles import (
            expand_extra_openings,
            find_handles,
            sample_handles,
        )

        if rng is None or not isinstance(rng, np.random.Generator):
            raise ValueError("plan needs a seeded numpy Generator (rng=...)")
        hm = np.asarray(hm)
        if hm.shape != self.grid.shape:
            raise ValueError(f"heightmap must have the grid's shape {self.grid.shape}, "
                             f"got {hm.shape}")
        unknown = (np.zeros(hm.shape, bool) if unknown is None
                   else np.asarray(unknown, dtype=bool))
        timings: dict[str, float] = {}
        t = t_start = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            timings[name] = now - t
            t = now

        hs = median3(hm) if self.denoise else hm
        if (self.cascade if all_handles is None else all_handles) and model is not None:
            return self._plan_cascade(hm, hs, unknown, model, rng, timings, lap, t_start,
                                      avoid)
        found = find_handles(hs, self.grid, self.gripper, n_angles=self.n_angles,
                             unknown=unknown, min_rise=self.min_rise,
                             min_weight=self.min_weight)
        lap("handles")
        base = sample_handles(found, self.n_sample, rng)
        cands = expand_extra_openings(base, hs, self.grid, self.gripper)
        lap("sample")
        feats, slices = compute_features(hm, unknown, self.grid, cands, self.feature_cfg)
        lap("features")
        scores = None if model is None else score_candidates(model, feats)
        lap("score")
        choice = self._choose(scores, cands, rng, model, avoid)
        chosen = None if choice.index is None else cands.row(choice.index)
        lap("choose")
        timings["total"] = time.perf_counter() - t_start
        return Plan(hm, unknown, found, cands, slices, feats, scores, choice, chosen, timings)

    def _plan_cascade(self, hm, hs, unknown, model, rng, timings, lap, t_start,
                      avoid) -> Plan:
        """Every closed handle through the cascade (``zenpickd.perception.cascade``)."""
        from zenpickd.perception.cascade import cheap_features
        from zenpickd.perception.handles import (
            expand_extra_openings,
            find_handles,
            sample_index,
        )

        found, top = find_handles(hs, self.grid, self.gripper, n_angles=self.n_angles,
                                  unknown=unknown, min_rise=self.min_rise,
                                  min_weight=self.min_weight, merge_rows=True, with_top=True)
        lap("handles")
        thickness = self.gripper.thickness_cells * self.gripper.cell
        cheap = cheap_features(hm, unknown, self.grid, thickness, found, top)
        d, cheap_scores = self.distiller, None
        if d.ready(model) and len(found):
            cheap_scores = d.predict(cheap)
            k = min(self.cascade_top, len(found))
            best = np.argpartition(-cheap_scores, k - 1)[:k]
            rest = np.ones(len(found), bool)
            rest[best] = False
            rest = np.flatnonzero(rest)
            drawn = rest[sample_index(found.weight[rest], self.cascade_explore, rng)]
            pick = np.sort(np.concatenate([best, drawn]))
        else:                   # nothing fitted for this model yet: the usual sample
            pick = sample_index(found.weight, self.n_sample, rng)
        lap("cheap")
        cands, handle = expand_extra_openings(found.take(pick), hs, self.grid, self.gripper,
                                              return_index=True)
        lap("sample")
        feats, slices = compute_features(hm, unknown, self.grid, cands, self.feature_cfg)
        lap("features")
        scores = score_candidates(model, feats)
        lap("score")
        if len(cands):
            d.add(model, cheap[pick], feats, handle, scores)
            d.fit(model, lambda f: score_candidates(model, f))
        lap("distill")
        choice = self._choose(scores, cands, rng, model, avoid)
        chosen = None if choice.index is None else cands.row(choice.index)
        lap("choose")
        timings["total"] = time.perf_counter() - t_start
        return Plan(hm, unknown, found, cands, slices, feats, scores, choice, chosen, timings,
                    cheap_scores)
