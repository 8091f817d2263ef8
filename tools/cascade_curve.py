"""Learning curves with and without the candidate cascade, several seeds.

Runs the real daemon on the sim (``tools/experiment.py``: Supervisor, trainer
subprocess, hot-swap, training every 10 s of robot time) from an empty store,
once per seed and arm: ``sampled`` (the planner scores the weighted sample of
``picking.n_sample`` closed handles and their extra openings, as the daemon
does by default) and ``cascade`` (``picking.cascade = true``: every closed
handle gets the cheap score, the best ``picking.cascade_top`` and 50 drawn
ones are scored in full). Both arms of a seed see the same world and objects;
stage 1 (before the first model) is the same code in both.

Per seed the daemon first calibrates itself once (a run of one pick); both
arms then start from that calibration file, so both start picking on the
same world at the same moment. The ``sampled`` arm runs the daemon exactly
as configured; the ``cascade`` arm sets ``picking.cascade = true``
(``--set picking.cascade_top=...`` works).

Writes ``DIR/seed<k>/<arm>.csv`` (as learning_curve.py), prints a table of
success per block of 25 attempts (opening sensor), by seed and the mean over
seeds, with the ground truth's success rate beside it, and ends with one
JSON line. ``--report`` only reads existing CSVs.

    nice python tools/cascade_curve.py --attempts 300 --seeds 0,1,2 --out out/cascade
    python tools/cascade_curve.py --report --out out/cascade --png docs/img/cascade_curve.png
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools import experiment as ex
from zenpickd.report import block_rates

ARMS = {"sampled": {"picking": {"cascade": False}}, "cascade": {"picking": {"cascade": True}}}
SCHEDULE = {"learning": {"schedule": "interval", "interval": 10.0, "lockstep": True}}


def run(state: Path, ov: dict, scorer: ex.Scorer, calibration: Path):
    """``experiment.run`` from ``calibration``, ``scorer`` started on the world;
    returns the Supervisor."""
    return ex.run(state, ov, [scorer], calibration=calibration,
                  on_ready=lambda sup: scorer.start(sup.devices.world))


def read(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(sensor verdicts, ground-truth verdicts) of one CSV."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return (np.array([int(r["verdict_sensor"]) for r in rows], float),
            np.array([int(r["verdict_truth"]) for r in rows], float))


def report(out: Path, block: int, png: Path | None) -> dict:
    res: dict = {}
    seeds = sorted(p for p in out.glob("seed*") if p.is_dir())
    for arm in ARMS:
        per = {}
        for d in seeds:
            f = d / f"{arm}.csv"
            if f.exists() and f.stat().st_size:
                v = read(f)
                if v[0].size:
                    per[d.name] = v
        if not per:
            continue
        blocks = {k: block_rates(v[0], block) for k, v in per.items()}
        n = min(len(b) for b in blocks.values())
        m = np.array([b[:n] for b in blocks.values()])
        res[arm] = {
            "seeds": list(per),
            "blocks": {k: [round(float(x), 3) for x in b] for k, b in blocks.items()},
            "mean": [round(float(x), 3) for x in m.mean(0)],
            "success_sensor": {k: round(float(v[0].mean()), 3) for k, v in per.items()},
            "success_truth": {k: round(float(v[1].mean()), 3) for k, v in per.items()},
            "after_100_sensor": {k: round(float(v[0][100:].mean()), 3) for k, v in per.items()
                                 if v[0].size > 100},
            "last4": {k: round(float(b[-4:].mean()), 3) for k, b in blocks.items()},
        }
    print(f"{'arm':<9}{'seed':<7}blocks of {block} (%)")
    for arm, r in res.items():
        for k, b in r["blocks"].items():
            print(f"{arm:<9}{k:<7}" + " ".join(f"{100 * x:3.0f}" for x in b)
                  + f"   all {100 * r['success_sensor'][k]:.1f} %, truth "
                    f"{100 * r['success_truth'][k]:.1f} %")
        print(f"{arm:<9}{'mean':<7}" + " ".join(f"{100 * x:3.0f}" for x in r["mean"]))
    if png is not None and res:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for arm, r in res.items():
            x = block * (np.arange(len(r["mean"])) + 1)
            b = np.array([v[:len(x)] for v in r["blocks"].values()])
            ax.plot(x, r["mean"], marker="o", label=f"{arm} (mean of {len(r['seeds'])})")
            ax.fill_between(x, b.min(0), b.max(0), alpha=0.2)
        ax.set_xlabel("attempts")
        ax.set_ylabel(f"success per block of {block} (opening sensor)")
        ax.set_ylim(0, 1)
        ax.legend(loc="lower right")
        ax.set_title("200 sampled handles vs the cascade over every closed handle")
        fig.tight_layout()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
        plt.close(fig)
        print(f"png: {png}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--attempts", type=int, default=300)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--arms", default="sampled,cascade", help="comma-separated: "
                    + ", ".join(ARMS))
    ap.add_argument("--block", type=int, default=25)
    ap.add_argument("--out", type=Path, default=Path("out/cascade"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the daemon (repeatable)")
    ap.add_argument("--report", action="store_true", help="only summarise existing CSVs")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--quick", action="store_true",
                    help="tiny run for tests: 30 attempts, 25 objects, early training")
    args = ap.parse_args(argv)
    block = 10 if args.quick else args.block
    if not args.report:
        arms = [a.strip() for a in args.arms.split(",") if a.strip()]
        for a in arms:
            if a not in ARMS:
                ap.error(f"--arms: unknown arm {a!r}; choose from {sorted(ARMS)}")
        attempts = min(args.attempts, 30) if args.quick else args.attempts
        extra: dict = {}
        if args.quick:
            extra = {"sim": {"objects": 25}, "learning": {"min_samples": 10, "min_per_class": 2}}
        for item in args.set:
            extra = ex.cfgmod.merge(extra, ex.cfgmod.parse_override(item))
        for seed in [int(s) for s in args.seeds.split(",") if s.strip()]:
            d = args.out / f"seed{seed}"
            calib = d / "calibration.json"
            if not calib.exists():
                state = d / "calibrate"
                ov = ex.overrides(state, seed, ex.cfgmod.merge(
                    {"cell": {"max_picks": 1, "mode": "continuous"}}, extra))
                run(state, ov, ex.Scorer(), calib)
                if not (state / "calibration.json").exists():
                    print(f"seed {seed}: the daemon did not calibrate (see {state})")
                    return 1
                shutil.copy(state / "calibration.json", calib)
            for arm in arms:
                state = d / arm
                if state.exists():
                    shutil.rmtree(state)
                ov = ex.overrides(state, seed, ex.cfgmod.merge(ex.cfgmod.merge(
                    ex.cfgmod.merge({"cell": {"max_picks": attempts, "mode": "continuous"}},
                                    extra), SCHEDULE), ARMS[arm]))
                scorer = ex.Scorer()
                t0 = time.perf_counter()
                sup = run(state, ov, scorer, calib)
                ex.write_csv(scorer.rows, d / f"{arm}.csv")
                lab = np.array([r.verdict_sensor for r in scorer.rows], float)
                print(f"seed {seed} {arm:<8} attempts {lab.size:>4}  success "
                      f"{lab.mean() if lab.size else float('nan'):.3f}  fault {sup.fault}  "
                      f"wall {time.perf_counter() - t0:.0f} s", flush=True)
    res = report(args.out, block, args.png)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
