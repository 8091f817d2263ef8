"""The paper's first experiment: learning to pick from no knowledge.

The daemon picks from a continuously moving belt fed by the merry-go-round,
starting with an empty attempt store, under each training schedule:
``stage1`` (never trains: the baseline), ``every-100`` (train on all data
after every 100 attempts) and ``every-10s`` (every 10 s of simulated time).

Writes per schedule a CSV (attempt, score, verdict by opening sensor,
verdict by ground truth, model version) and one PNG of success per block of
25 attempts, one line per schedule, model updates marked. Prints a table;
the last line is one JSON object.

Calibration: ``--calibration FILE`` starts every schedule from that file (an
argparse error if it does not exist). Without it the daemon first calibrates
itself on an empty belt, in ``OUT/calibrate`` (the same config, no objects in
the world), and every schedule starts from that file (``OUT/calibration.json``).
Nothing else is read. Each schedule ends at ``--attempts`` or at ``--limit``
simulated seconds (default 20 s per attempt; an attempt takes ~2.6 s). A
schedule whose run made no attempt is refused: exit status 1, the reason on
stderr, no table line and no JSON.

    python tools/learning_curve.py [--attempts 600] [--seed 0] [--objects-config FILE]
        [--calibration FILE] [--limit S] [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools import experiment as ex
from zenpickd.report import block_rates, plot_learning_curve


class TimeLimit:
    """Observer that stops the daemon once the sim clock passes ``limit_s``."""

    def __init__(self, limit_s: float) -> None:
        self.limit_s = limit_s
        self.reached = False

    def __call__(self, sup, res) -> None:
        if not self.reached and sup.devices.clock.now() > self.limit_s:
            self.reached = True
            sup.request_stop("time limit")


def summarise(name: str, rows: list[ex.Row], block: int) -> dict:
    lab = np.array([r.verdict_sensor for r in rows], dtype=float)
    b = block_rates(lab, block)
    return {
        "schedule": name, "attempts": len(rows),
        "blocks": [round(float(v), 3) for v in b],
        "first_block": float(b[0]) if len(b) else None,
        "best_block": float(b.max()) if len(b) else None,
        "last4_mean": float(b[-4:].mean()) if len(b) else None,
        "label_noise": ex.label_noise(rows),
        "success_truth": float(np.mean([r.verdict_truth for r in rows])) if rows else None,
        "models": len({r.model_version for r in rows} - {None}),
        "cycle_s_median": float(np.median([r.cycle_s for r in rows])) if rows else None,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--attempts", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--schedules", default="stage1,every-100,every-10s",
                    help="comma-separated: " + ", ".join(ex.SCHEDULES))
    ap.add_argument("--objects-config", type=Path, default=None, help="object-mix TOML")
    ap.add_argument("--objects", type=int, default=None, help="override the mix's count")
    ap.add_argument("--block", type=int, default=25)
    ap.add_argument("--limit", type=float, default=None,
                    help="simulated seconds per schedule (default 20 s per attempt)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="start every schedule from this calibration file (default: "
                         "calibrate on an empty belt first)")
    ap.add_argument("--out", type=Path, default=Path("out/learning_curve"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the daemon, as zenpickd --set (repeatable)")
    ap.add_argument("--quick", action="store_true",
                    help="tiny run for tests: 30 attempts, few objects, early training")
    args = ap.parse_args(argv)
    ex.check_calibration_arg(ap, args.calibration)
    names = [s.strip() for s in args.schedules.split(",") if s.strip()]
    for n in names:
        if n not in ex.SCHEDULES:
            ap.error(f"--schedules: unknown schedule {n!r}; choose from {sorted(ex.SCHEDULES)}")
    attempts, block = args.attempts, args.block
    extra: dict = {}
    if args.quick:
        attempts, block = min(attempts, 30), 10
        extra = {"sim": {"objects": 25}, "learning": {"min_samples": 10, "min_per_class": 2}}
    if args.objects_config is not None:
        extra = ex.cfgmod.merge(extra, {"sim": {"objects_file": str(args.objects_config)}})
    if args.objects is not None:
        extra = ex.cfgmod.merge(extra, {"sim": {"objects": args.objects}})
    for item in args.set:
        extra = ex.cfgmod.merge(extra, ex.cfgmod.parse_override(item))
    out = args.out
    try:
        calib, cal_info = ex.calibration_for(out, args.calibration, args.seed, extra)
    except ex.NoCalibration as err:
        print(f"learning_curve: {err}", file=sys.stderr)
        return 1
    results, series = {}, {}
    for name in names:
        state = out / name
        if state.exists():
            shutil.rmtree(state)
        sched = dict(ex.SCHEDULES[name])
        if args.quick and name == "every-100":
            sched = {"learning": {"schedule": "every-n", "every_n": 10, "lockstep": True}}
        ov = ex.overrides(state, args.seed, ex.cfgmod.merge(
            ex.cfgmod.merge({"cell": {"max_picks": attempts, "mode": "continuous"}}, extra),
            sched))
        scorer = ex.Scorer()
        limit = TimeLimit(args.limit if args.limit is not None else 20.0 * attempts)
        t0 = time.perf_counter()
        sup = ex.run(state, ov, [scorer, limit], calibration=calib,
                     on_ready=lambda s, sc=scorer: sc.start(s.devices.world))
        wall = time.perf_counter() - t0
        if not scorer.rows:
            print(f"learning_curve: refused: schedule {name} made no attempt (fault "
                  f"{sup.fault}; see {state})", file=sys.stderr)
            return 1
        ex.write_csv(scorer.rows, out / f"{name}.csv")
        res = summarise(name, scorer.rows, block)
        res["wall_s"] = round(wall, 1)
        res["fault"] = sup.fault
        res["ended"] = ("time limit" if limit.reached
                        else "max_picks" if len(scorer.rows) >= attempts else "stopped")
        results[name] = res
        versions = np.array([-1 if r.model_version is None else r.model_version
                             for r in scorer.rows])
        series[name] = (np.array([r.verdict_sensor for r in scorer.rows]), versions)
        print(f"{name:<10} attempts {res['attempts']:>4}  first {res['first_block']}  "
              f"best {res['best_block']}  last4 {res['last4_mean']}  "
              f"noise {res['label_noise']:.3f}  models {res['models']}  wall {wall:.0f} s",
              flush=True)
    png = out / "learning_curve.png"
    plot_learning_curve(series, png, block=block,
                        title=f"Success per block of {block} attempts (seed {args.seed})")
    print(f"png: {png}")
    main_name = "every-10s" if "every-10s" in results else names[-1]
    last = dict(results[main_name])
    last["runs"] = results
    last["png"] = str(png)
    last["calibration"] = cal_info
    print(ex.dump(last))
    return 0


if __name__ == "__main__":
    sys.exit(main())
