"""Perception benchmark: depth frame -> chosen handle, stage by stage.

Scene: a synthetic oblique depth view (Xtion-like, 640 x 480, noise and
shadows) of a random pile of boxes over the 1.5 x 1.0 m working area
(tests/synthetic.py). Model: a forest trained on random features of the real
feature length with a learnable synthetic label (made with the trainer's
``make_forest`` settings unless overridden by flags). Reports the median
over --runs decisions of every stage, the decision scoring every closed
handle through the cascade (after two decisions that fit its distiller),
the batched DTCWT against one ``dtcwt`` call per image, and the event
loop's lag while decisions run in an executor thread as in the daemon (a
1 ms ticker on the loop; ``loop_lag_ms_p99``: the drivers' heartbeats and
dead-man feeds share that loop).

Prints a table, then ONE JSON line of figures (milliseconds unless named).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from zenpickd.gripper import GripperModel  # noqa: E402
from zenpickd.perception.features import FeatureConfig, feature_length  # noqa: E402
from zenpickd.perception.grid import Grid  # noqa: E402
from zenpickd.perception.pipeline import Planner  # noqa: E402
from zenpickd.perception.wavelets import forward_batch  # noqa: E402

STAGES = ("heightmap", "handles", "cheap", "sample", "features", "score", "distill",
          "choose", "total")


def scene(seed: int, n_boxes: int, grid: Grid):
    import synthetic as S

    cam = S.oblique_camera()
    boxes = S.random_pile(np.random.default_rng(seed), n_boxes, grid)
    depth = S.render_boxes(boxes, cam, noise_rng=np.random.default_rng(seed + 1))
    return cam.calibration(), depth


def train_model(n_features: int, args):
    """A forest of the trainer's kind on synthetic rows of the real length."""
    rng = np.random.default_rng(args.seed)
    x = rng.normal(size=(args.train, n_features)).astype(np.float32)
    informative = rng.choice(n_features, 10, replace=False)
    y = (x[:, informative].sum(axis=1) + rng.normal(0, 1.5, args.train) > 0).astype(int)
    kw = {"n_estimators": args.trees, "n_jobs": 2, "oob_score": False}
    if args.min_leaf is not None:
        kw["min_samples_leaf"] = args.min_leaf
    if args.max_depth is not None:
        kw["max_depth"] = args.max_depth
    try:
        from zenpickd.learning.forest import make_forest

        model = make_forest(args.train, seed=args.seed, **kw)
        source = "zenpickd.learning.forest.make_forest"
    except ImportError:
        from sklearn.ensemble import ExtraTreesClassifier

        model = ExtraTreesClassifier(random_state=args.seed, min_samples_leaf=5, **kw)
        source = "ExtraTreesClassifier"
    model.fit(x, y)
    model.set_params(n_jobs=args.predict_jobs)
    return model, source


def loop_lag(planner, depth, model, runs: int, tick: float = 0.001) -> dict:
    """Lag of an asyncio loop (ms beyond each ``tick`` sleep) while ``runs``
    decisions run back to back in a one-thread executor, as in the daemon."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    async def measure():
        pool = ThreadPoolExecutor(1)
        loop = asyncio.get_running_loop()
        lags: list[float] = []
        done = asyncio.Event()

        async def ticker():
            while not done.is_set():
                t0 = time.perf_counter()
                await asyncio.sleep(tick)
                lags.append(max(0.0, time.perf_counter() - t0 - tick))

        task = asyncio.create_task(ticker())
        rng = np.random.default_rng(1)
        for _ in range(runs):
            await loop.run_in_executor(pool, planner.plan, depth, model, rng)
        done.set()
        await task
        pool.shutdown()
        return lags

    lags = np.array(asyncio.run(measure())) * 1e3
    return {"p50": float(np.percentile(lags, 50)), "p99": float(np.percentile(lags, 99)),
            "max": float(lags.max()), "samples": int(lags.size)}


def dtcwt_speedup(shape: tuple[int, int], n: int, nlevels: int, runs: int) -> dict:
    import dtcwt

    logging.disable(logging.WARNING)
    imgs = np.random.default_rng(0).normal(size=(n, *shape))
    t = dtcwt.Transform2d()
    forward_batch(imgs, nlevels)
    ref, mine = [], []
    for _ in range(max(3, runs // 4)):
        a = time.perf_counter()
        for im in imgs:
            t.forward(im, nlevels=nlevels)
        ref.append(time.perf_counter() - a)
    for _ in range(runs):
        a = time.perf_counter()
        forward_batch(imgs, nlevels)
        mine.append(time.perf_counter() - a)
    r, m = statistics.median(ref), statistics.median(mine)
    return {"shape": shape, "dtcwt_ms_per_image": 1e3 * r / n, "batch_ms": 1e3 * m,
            "speedup": r / m}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few runs, small model (for tests)")
    ap.add_argument("--runs", type=int, default=30, help="decisions per measurement (>= 20)")
    ap.add_argument("--all-runs", type=int, default=10,
                    help="decisions scoring every handle (the cascade)")
    ap.add_argument("--boxes", type=int, default=25, help="objects in the pile")
    ap.add_argument("--trees", type=int, default=100, help="forest size")
    ap.add_argument("--min-leaf", type=int, default=None, help="min_samples_leaf override")
    ap.add_argument("--max-depth", type=int, default=None, help="max_depth override")
    ap.add_argument("--train", type=int, default=10_000, help="synthetic training rows")
    ap.add_argument("--predict-jobs", type=int, default=1, help="n_jobs when predicting")
    ap.add_argument("--threads", type=int, default=None,
                    help="numba threads per plan (default: the planner's, one per core)")
    ap.add_argument("--dtcwt-n", type=int, default=600, help="images for the DTCWT ratio")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.quick:
        args.runs, args.all_runs, args.trees, args.train = 3, 2, 10, 500
        args.boxes, args.dtcwt_n = 8, 100

    grid = Grid()
    cfg = FeatureConfig()
    F = feature_length(cfg)
    calib, depth = scene(args.seed, args.boxes, grid)
    model, source = train_model(F, args)
    planner = Planner(calib, grid, GripperModel(cell=grid.cell), cfg, threads=args.threads)
    rng = np.random.default_rng(args.seed)

    planner.plan(depth, model, rng)                      # warm: compile, caches
    times = {s: [] for s in STAGES}
    n_cand = []
    for _ in range(args.runs):
        p = planner.plan(depth, model, rng)
        for s in STAGES:
            times[s].append(p.timings.get(s, 0.0))
        n_cand.append(len(p.candidates))
    med = {s: 1e3 * statistics.median(v) for s, v in times.items()}
    n_handles = len(p.handles)

    all_t, all_n, all_h = [], [], 0
    all_stage = {s: [] for s in STAGES}
    cascade = Planner(calib, grid, GripperModel(cell=grid.cell), cfg, threads=args.threads,
                      cascade=True)
    if args.all_runs:
        for _ in range(2):                               # the distiller's first fit
            cascade.plan(depth, model, rng)
    for _ in range(args.all_runs):
        pa = cascade.plan(depth, model, rng)
        all_t.append(pa.timings["total"])
        for s in STAGES:
            all_stage[s].append(pa.timings.get(s, 0.0))
        all_n.append(len(pa.candidates))
        all_h = len(pa.handles)
    all_ms = 1e3 * statistics.median(all_t) if all_t else None

    lag = loop_lag(planner, depth, model, max(args.runs, 5))
    lag_c = loop_lag(cascade, depth, model, max(args.all_runs, 5))
    ratios = [dtcwt_speedup(cfg.small_shape, args.dtcwt_n, cfg.nlevels, max(args.runs, 5)),
              dtcwt_speedup((40, 20), args.dtcwt_n, cfg.nlevels, max(args.runs, 5))]

    print(f"scene: {args.boxes} boxes, depth {depth.shape}, grid {grid.shape} at "
          f"{grid.cell * 1e3:.0f} mm; {n_handles} closed handles; "
          f"{statistics.median(n_cand):.0f} candidates (sample {planner.n_sample} x extras)")
    print(f"model: {source}, {args.trees} trees on {args.train} x {F} synthetic rows, "
          f"predict n_jobs={args.predict_jobs}")
    print(f"\n{'stage':<12}{'sample, median ms':>20}{'all handles, median ms':>26}")
    for s in STAGES:
        a = 1e3 * statistics.median(all_stage[s]) if all_t else float("nan")
        print(f"{s:<12}{med[s]:>20.2f}{a:>26.1f}")
    print(f"\nall handles: the cheap score on {all_h} closed handles (runs of a grasp "
          f"merged), {statistics.median(all_n) if all_n else 0:.0f} candidates in full")
    for name, lg in (("planning", lag), ("planning through the cascade", lag_c)):
        print(f"\nevent-loop lag while {name} in a thread ({lg['samples']} ticks of 1 ms): "
              f"p50 {lg['p50']:.2f} ms, p99 {lg['p99']:.2f} ms, max {lg['max']:.1f} ms")
    print(f"\n{'DTCWT image':<14}{'dtcwt ms/img':>14}{'batch ms':>10}{'speedup':>9}"
          f"   (N = {args.dtcwt_n}, {cfg.nlevels} levels)")
    for r in ratios:
        print(f"{'x'.join(map(str, r['shape'])):<14}{r['dtcwt_ms_per_image']:>14.3f}"
              f"{r['batch_ms']:>10.2f}{r['speedup']:>9.1f}")
    out = {
        "decision_ms": round(med["total"], 2),
        "all_handles_ms": None if all_ms is None else round(all_ms, 1),
        "dtcwt_speedup": round(ratios[0]["speedup"], 1),
        "dtcwt_speedup_40x20": round(ratios[1]["speedup"], 1),
        "heightmap_ms": round(med["heightmap"], 2),
        "handles_ms": round(med["handles"], 2),
        "sample_ms": round(med["sample"], 2),
        "features_ms": round(med["features"], 2),
        "score_ms": round(med["score"], 2),
        "loop_lag_ms_p99": round(lag["p99"], 2),
        "loop_lag_ms_max": round(lag["max"], 1),
        "loop_lag_cascade_ms_p99": round(lag_c["p99"], 2),
        "predict_jobs": args.predict_jobs,
        "threads": planner.threads,
        "candidates": int(statistics.median(n_cand)),
        "closed_handles": int(n_handles),
        "all_closed_handles": int(all_h),
        "all_candidates": int(statistics.median(all_n)) if all_n else 0,
        "all_cheap_ms": round(1e3 * statistics.median(all_stage["cheap"]), 2) if all_t else None,
        "all_distill_ms": (round(1e3 * statistics.median(all_stage["distill"]), 2)
                           if all_t else None),
        "runs": args.runs,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
