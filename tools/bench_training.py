"""Benchmark: retrain time and held-out ROC AUC of the stage-2 forest as data grows.

For each training size (default 1k, 10k, 50k attempts) it fits the project's
forest (``zenpickd.learning.forest.make_forest``; the timing includes the
out-of-bag score, as in a trainer round) and, in the same run, a default
``RandomForestClassifier(n_estimators=100, n_jobs=2)``; both are scored on
the same held-out set. Prints a table, then ONE JSON line of figures.

Data: synthetic attempts with the real feature length (``feature_length()``
of the feature code when it is importable, else ``--features``). The
generator (``synthetic_attempts``) imitates DTCWT magnitudes: non-negative,
skewed (softplus of Gaussians), correlated in runs of 8 neighbouring
coefficients. The label depends non-linearly on 32 fixed columns (tanh
ramps, pairwise products and a threshold), 40 % positives, then 15 % of the
labels are flipped (the opening sensor's noise). With ``--db`` the recorded
attempts of one feature schema are used instead (sizes above what is there
are skipped).

    .venv/bin/python tools/bench_training.py            # full run (minutes)
    .venv/bin/python tools/bench_training.py --quick    # seconds
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from sklearn.ensemble import RandomForestClassifier
from sklearn.metrics import roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zenpickd.learning.forest import forest_settings, make_forest, oob_roc_auc

STRUCTURE_SEED = 20240611  # the synthetic "world": which columns matter and how


def _default_feature_length() -> tuple[int, int | None]:
    try:
        from zenpickd.perception.features import FEATURE_SCHEMA_VERSION, feature_length
    except ImportError:
        return 1000, None
    return int(feature_length()), int(FEATURE_SCHEMA_VERSION)


def synthetic_attempts(
    n: int, f: int, seed: int, k: int = 32, noise: float = 0.15
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Synthetic attempts: X (n, f) float32 >= 0, noisy labels y (n,) int8, clean latent (n,).

    The dependence of the label on X is fixed by STRUCTURE_SEED (same for
    every ``seed``), so sets drawn with different seeds share it.
    """
    if f < k:
        raise ValueError(f"synthetic_attempts: expected f >= k={k} features, got {f}")
    srng = np.random.default_rng(STRUCTURE_SEED)
    cols = srng.choice(f, size=k, replace=False)
    w = srng.uniform(0.5, 1.5, k) * srng.choice([-1.0, 1.0], k)
    x = _features(n, f, np.random.default_rng(seed))
    latent = _latent(x, cols, w)
    ref = _latent(_features(4000, f, np.random.default_rng(STRUCTURE_SEED + 1)), cols, w)
    y = (latent > np.quantile(ref, 0.6)).astype(np.int8)  # 40 % positives before noise
    rng = np.random.default_rng(seed + 7919)
    flip = rng.random(n) < noise
    y[flip] = 1 - y[flip]
    return x, y, latent


def _features(n: int, f: int, rng: np.random.Generator) -> np.ndarray:
    """(n, f) float32: softplus of Gaussians correlated in runs of 8 columns."""
    g = -(-f // 8)
    x = np.empty((n, f), np.float32)
    for s in range(0, n, 5000):  # chunks keep the float64 temporaries small
        m = min(n, s + 5000) - s
        z = np.repeat(rng.standard_normal((m, g)), 8, axis=1)[:, :f] * 0.7
        z += 0.7 * rng.standard_normal((m, f))
        x[s : s + m] = np.logaddexp(0.0, z)
    return x


def _latent(x: np.ndarray, cols: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Clean success propensity: tanh ramps on k columns plus pairwise products."""
    k = len(cols)
    c = x[:, cols] - 0.9  # about the median of softplus(N(0, 0.99))
    lat = (np.tanh(2.0 * c) * w).sum(axis=1) / np.sqrt(k)
    lat += 0.5 * (c[:, 0:k:2] * c[:, 1:k:2]).sum(axis=1) / np.sqrt(k / 2)
    return lat


def _load_db(path: str, schema: int | None) -> tuple[np.ndarray, np.ndarray]:
    from zenpickd.learning.store import AttemptStore

    with AttemptStore(path, readonly=True) as s:
        if schema is None:
            schema = max(s.summary()["per_feature_schema"])
        x, y, _ = s.load_training(schema)
    return x, y


def _fit(model, x, y) -> float:
    t0 = time.perf_counter()
    model.fit(x, y)
    return time.perf_counter() - t0


def plot(figures: dict, out: Path) -> None:
    """Fit time and held-out AUC against training size, ours and the default forest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k[len("fit_s_"):] for k in figures if k.startswith("fit_s_")]
    n = [int(k.replace("k", "000")) for k in keys]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for prefix, name, st in (("", "chosen ExtraTrees", "o-"), ("default_", "default RF", "s--")):
        ft = [figures.get(f"{prefix}fit_s_{k}") for k in keys]
        au = [figures.get(f"{prefix}auc_{k}") for k in keys]
        a.plot([x for x, v in zip(n, ft) if v], [v for v in ft if v], st, label=name)
        b.plot([x for x, v in zip(n, au) if v], [v for v in au if v], st, label=name)
    a.axhline(10, color="r", lw=0.8, ls=":", label="10 s schedule")
    a.set(xscale="log", yscale="log", xlabel="stored attempts", ylabel="fit time (s, 2 cores)")
    if figures.get("oracle_auc"):
        b.axhline(figures["oracle_auc"], color="g", lw=0.8, ls=":", label="clean-label oracle")
    b.set(xscale="log", xlabel="stored attempts", ylabel="held-out ROC AUC")
    a.legend(fontsize=8)
    b.legend(fontsize=8)
    fig.suptitle(f"retraining the stage-2 forest, {figures['features']} features", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000,50000")
    ap.add_argument("--features", type=int, default=None, help="feature length (synthetic)")
    ap.add_argument("--test", type=int, default=10_000, help="held-out rows")
    ap.add_argument("--repeats", type=int, default=3, help="fits of our forest per size")
    ap.add_argument("--no-default", action="store_true", help="skip the default forest")
    ap.add_argument("--db", default=None, help="recorded attempts instead of synthetic")
    ap.add_argument("--schema", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, for a test")
    ap.add_argument("--png", type=Path, default=None, help="write the figure here")
    ap.add_argument("--plot-json", default=None, help="only plot this run's JSON line")
    args = ap.parse_args(argv)
    if args.plot_json:
        plot(json.loads(args.plot_json), args.png or Path("docs/img/training_bench.png"))
        return 0

    f_default, schema = _default_feature_length()
    f = args.features or f_default
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.quick:
        sizes, f, args.test, args.repeats = [200, 400, 800], min(f, 96), 400, 1
    labels = {1000: "1k", 10000: "10k", 50000: "50k"}

    if args.db:
        xa, ya = _load_db(args.db, args.schema)
        perm = np.random.default_rng(0).permutation(len(ya))
        n_test = min(args.test, len(ya) // 4)
        xt, yt = xa[perm[:n_test]], ya[perm[:n_test]]
        pool_x, pool_y = xa[perm[n_test:]], ya[perm[n_test:]]
        sizes = [s for s in sizes if s <= len(pool_y)] or [len(pool_y)]
        f = xa.shape[1]
        oracle = None
    else:
        xt, yt, lt = synthetic_attempts(args.test, f, seed=1)
        pool_x, pool_y, _ = synthetic_attempts(max(sizes), f, seed=2)
        oracle = float(roc_auc_score(yt, lt))

    rows = []
    figures: dict[str, float | int | None] = {"features": f, "oracle_auc": oracle}
    for n in sizes:
        x, y = pool_x[:n], pool_y[:n]
        times, aucs, oobs = [], [], []
        for r in range(args.repeats):
            m = make_forest(n, seed=r)
            t0 = time.perf_counter()
            m.fit(x, y)
            oobs.append(oob_roc_auc(m, x, y))  # part of a trainer round: timed with the fit
            times.append(time.perf_counter() - t0)
            aucs.append(float(roc_auc_score(yt, m.predict_proba(xt)[:, 1])))
        fit_s, auc = statistics.median(times), statistics.median(aucs)
        d_fit = d_auc = None
        if not args.no_default:
            d = RandomForestClassifier(n_estimators=100, n_jobs=2, random_state=0)
            d_fit = _fit(d, x, y)
            d_auc = float(roc_auc_score(yt, d.predict_proba(xt)[:, 1]))
        rows.append((n, fit_s, auc, statistics.median(oobs), d_fit, d_auc))
        key = labels.get(n, str(n))
        figures.update(
            {
                f"fit_s_{key}": round(fit_s, 3),
                f"auc_{key}": round(auc, 4),
                f"oob_auc_{key}": round(statistics.median(oobs), 4),
                f"default_fit_s_{key}": None if d_fit is None else round(d_fit, 3),
                f"default_auc_{key}": None if d_auc is None else round(d_auc, 4),
            }
        )
        print(f"... n={n} done", file=sys.stderr, flush=True)

    settings = {k: v for k, v in forest_settings(max(sizes)).items() if k != "max_samples"}
    print(f"forest: ExtraTreesClassifier {settings}, max_samples capped by MAX_SAMPLES")
    print(f"features: {f}  held-out rows: {len(yt)}  repeats: {args.repeats} (median)"
          + (f"  oracle AUC: {oracle:.4f}" if oracle is not None else ""))
    head = ("n", "fit s", "AUC", "OOB AUC", "default fit s", "default AUC")
    print("{:>7} {:>8} {:>7} {:>8} {:>14} {:>12}".format(*head))
    for n, fit_s, auc, oob, d_fit, d_auc in rows:
        ds = "-" if d_fit is None else f"{d_fit:14.2f}"
        da = "-" if d_auc is None else f"{d_auc:12.4f}"
        print(f"{n:>7} {fit_s:8.2f} {auc:7.4f} {oob:8.4f} {ds:>14} {da:>12}")
    figures["feature_schema_version"] = schema
    if args.png:
        plot(figures, args.png)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
