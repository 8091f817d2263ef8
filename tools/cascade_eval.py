"""The cascade judged by the model itself, on sim frames: does it find the handles
the model rates best among *all* closed handles, and how well does the cheap
score rank them?

A forest of the trainer's kind (``make_forest``) is fitted on the attempts of
a store (e.g. a learning-curve run). The sim world (80-object mix, seeded)
is rendered at ``--frames`` belt positions; on each frame every closed handle
(merged as the cascade merges them) is scored exhaustively with all its
extra openings: per handle its best score, and the frame's best. Then, on
the same frame:

- ``sampled``: the planner as the daemon runs it (200 handles drawn by
  weight, their extra openings): the best score among its candidates;
- ``cascade``: ``Planner(cascade=True)`` (its distiller carries over from
  frame to frame, as in the daemon): the best score among its candidates,
  the Spearman rank correlation of its cheap score with the exhaustive
  per-handle best over all handles, and the share of the exhaustive top 20
  handles it scored in full.

Prints a table per frame and the means (over frames after the first, where
the distiller is fitted), then one JSON line.

    python tools/cascade_eval.py --store out/cascade/seed0/sampled/attempts.sqlite
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic) if a.size > 2 else float("nan")


def exhaustive(planner, hm, unknown, model) -> tuple[np.ndarray, object]:
    """Per merged closed handle its best score over its extra openings."""
    from zenpickd.perception.denoise import median3
    from zenpickd.perception.features import compute_features
    from zenpickd.perception.handles import expand_extra_openings, find_handles
    from zenpickd.perception.pipeline import score_candidates

    hs = median3(hm)
    found = find_handles(hs, planner.grid, planner.gripper, n_angles=planner.n_angles,
                         unknown=unknown, min_rise=planner.min_rise, merge_rows=True)
    best = np.full(len(found), -np.inf)
    step = 2000
    for i0 in range(0, len(found), step):
        idx = np.arange(i0, min(len(found), i0 + step))
        c, h = expand_extra_openings(found.take(idx), hs, planner.grid, planner.gripper,
                                     return_index=True)
        f, _ = compute_features(hm, unknown, planner.grid, c, planner.feature_cfg)
        np.maximum.at(best, idx[h], score_candidates(model, f))
    return best, found


def main(argv=None) -> int:
    from drivers.sim.waste import ObjectMix
    from drivers.sim.world import World
    from zenpickd.calibration import ProjectiveCalibration
    from zenpickd.gripper import GripperModel
    from zenpickd.learning.forest import make_forest
    from zenpickd.learning.store import AttemptStore
    from zenpickd.perception.grid import Grid
    from zenpickd.perception.pipeline import Planner

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True, help="attempts.sqlite to train on")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--advance", type=float, default=0.25, help="belt travel between frames (m)")
    ap.add_argument("--seed", type=int, default=7, help="world seed (not the store's)")
    ap.add_argument("--max-attempts", type=int, default=None, help="train on the first N")
    ap.add_argument("--top", type=int, default=200, help="cascade_top")
    args = ap.parse_args(argv)

    with AttemptStore(args.store, readonly=True) as s:
        x, y, _ = s.load_training(1)
    if args.max_attempts:
        x, y = x[:args.max_attempts], y[:args.max_attempts]
    model = make_forest(len(y), seed=0).fit(x, y)
    model.set_params(n_jobs=1)
    world = World(seed=args.seed, objects=ObjectMix.load())
    calib = ProjectiveCalibration(matrix=world.true_projective_matrix(), rms=0.0,
                                  max_residual=0.0)
    gm = GripperModel(world.config.gripper.geometry)
    sampled = Planner(calib, Grid(), gm)
    cascade = Planner(calib, Grid(), gm, cascade=True, cascade_top=args.top)
    rows = []
    print(f"model: make_forest on {len(y)} attempts ({y.mean():.0%} success) of {args.store}")
    print(f"{'frame':>5}{'handles':>9}{'best':>7}{'sampled':>9}{'cascade':>9}{'rank r':>8}"
          f"{'top20':>7}{'casc ms':>9}")
    for k in range(args.frames):
        world.set_belt_speed(0.2)
        world.step(args.advance / 0.2)
        world.set_belt_speed(0.0)
        depth, _ = world.render_depth()
        hm, unknown = cascade.heightmap(depth)
        best, found = exhaustive(cascade, hm, unknown, model)
        if best.size == 0:
            continue
        rng = np.random.default_rng(k)
        ps = sampled.plan(depth, model, rng)
        t0 = time.perf_counter()
        pc = cascade.plan(depth, model, np.random.default_rng(k))
        ms = 1e3 * (time.perf_counter() - t0)
        top20 = set(np.argsort(-best)[:20].tolist())
        key = {(round(a, 6), round(b, 6), round(c, 6), round(d, 6)): i for i, (a, b, c, d)
               in enumerate(zip(found.x, found.y, found.angle, found.opening))}
        scored = {key.get((round(a, 6), round(b, 6), round(c, 6), round(d, 6)))
                  for a, b, c, d in zip(pc.candidates.x, pc.candidates.y,
                                        pc.candidates.angle, pc.candidates.opening)}
        r = {"frame": k, "handles": int(best.size), "best": float(best.max()),
             "sampled": float(ps.scores.max()) if ps.scores is not None and ps.scores.size
             else float("nan"),
             "cascade": float(pc.scores.max()) if pc.scores is not None and pc.scores.size
             else float("nan"),
             "rank_r": spearman(pc.cheap_scores, best) if pc.cheap_scores is not None
             else float("nan"),
             "top20": len(top20 & scored) / 20.0, "cascade_ms": ms}
        rows.append(r)
        print(f"{k:>5}{r['handles']:>9}{r['best']:>7.3f}{r['sampled']:>9.3f}"
              f"{r['cascade']:>9.3f}{r['rank_r']:>8.2f}{r['top20']:>7.2f}{ms:>9.0f}")
    world.close()
    later = rows[1:]
    summary = {k: float(np.nanmean([r[k] for r in later])) for k in
               ("best", "sampled", "cascade", "rank_r", "top20", "cascade_ms")} if later else {}
    print("mean over frames 2..: " + ", ".join(f"{k} {v:.3f}" for k, v in summary.items()))
    print(json.dumps({"attempts": len(y), "frames": rows, "mean": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
