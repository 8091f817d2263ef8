"""Learning curves of several seeds together: mean and spread per schedule.

Reads the per-schedule CSVs that ``tools/learning_curve.py`` wrote into each
``--out`` directory, computes the success by the opening sensor per block of
25 attempts, and draws per schedule the mean over seeds with a band from the
worst to the best seed. Prints a table (mean block rates, and per seed the
first block at or over the target); the last line is one JSON object.

    python tools/learning_curve_seeds.py out/lc3-s0 out/lc3-s1 out/lc3-s2 \
        --png docs/img/learning_curve_seeds.png
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zenpickd.report import block_rates

SCHEDULES = ("stage1", "every-100", "every-10s")


def read_sensor(path: Path) -> np.ndarray:
    """Verdicts by the opening sensor (n,) of one schedule's CSV."""
    with open(path, newline="") as f:
        return np.array([int(r["verdict_sensor"]) for r in csv.DictReader(f)], dtype=float)


def first_at(blocks: np.ndarray, target: float, block: int) -> int | None:
    """Attempts until the end of the first block at or over ``target`` (None: never)."""
    hit = np.flatnonzero(blocks >= target - 1e-9)
    return None if hit.size == 0 else int((hit[0] + 1) * block)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="learning_curve.py --out directories")
    ap.add_argument("--block", type=int, default=25)
    ap.add_argument("--target", type=float, default=0.8)
    ap.add_argument("--png", type=Path, default=None)
    a = ap.parse_args(argv)
    res: dict[str, dict] = {}
    for name in SCHEDULES:
        per_seed = [block_rates(read_sensor(d / f"{name}.csv"), a.block)
                    for d in a.dirs if (d / f"{name}.csv").exists()]
        if not per_seed:
            continue
        n = min(len(b) for b in per_seed)
        m = np.array([b[:n] for b in per_seed])
        res[name] = {
            "seeds": len(per_seed),
            "mean": [round(float(v), 3) for v in m.mean(0)],
            "min": [round(float(v), 3) for v in m.min(0)],
            "max": [round(float(v), 3) for v in m.max(0)],
            "first_block_at_target": [first_at(b, a.target, a.block) for b in per_seed],
            "last4_mean": [round(float(b[-4:].mean()), 3) for b in per_seed],
        }
    print(f"{'schedule':<10} {'seeds':>5}  mean per block of {a.block} (%)")
    for name, r in res.items():
        print(f"{name:<10} {r['seeds']:>5}  " + " ".join(f"{100 * v:3.0f}" for v in r["mean"]))
    for name, r in res.items():
        print(f"{name:<10} attempts to the first block >= {a.target:.0%}: "
              f"{r['first_block_at_target']}  last-4 mean {r['last4_mean']}")
    if a.png is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for name, r in res.items():
            x = a.block * (np.arange(len(r["mean"])) + 1)
            ax.plot(x, r["mean"], marker="o", label=f"{name} (mean of {r['seeds']})")
            ax.fill_between(x, r["min"], r["max"], alpha=0.2)
        ax.axhline(a.target, color="k", lw=0.8, ls="--")
        ax.set_xlabel("attempts")
        ax.set_ylabel(f"success per block of {a.block} (opening sensor)")
        ax.set_ylim(0, 1)
        ax.legend(loc="lower right")
        ax.set_title("Learning to pick in the sim: mean over seeds, band = worst..best seed")
        fig.tight_layout()
        a.png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.png, dpi=110)
        plt.close(fig)
        print(f"png: {a.png}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
