"""The paper's second experiment: picking a conveyor clean.

An 80-object pile on the belt in ``clean`` mode: the belt stands while the
working area holds material worth picking; when nothing worth picking
remains it advances a short distance. Training every 10 s (of simulated
time) from the beginning, or from a warm start (``--warm-start DB``, e.g. a
learning-curve run's attempt store, as the paper's run followed an initial
learning period). The merry-go-round is off: what reaches the chute stays
there; and the pile starts wholly on the belt (``sim.world.pile_on_belt``:
what the collapsing drop spills is dropped again). Ends when the belt has
carried the whole pile through the working area, or at the time limit.

Calibration: ``--calibration FILE`` starts the run from that file (an
argparse error if it does not exist). Without it the daemon first calibrates
itself on an empty belt, in ``OUT/calibrate`` (the same config, no objects in
the world), and the run starts from that file (``OUT/calibration.json``).
Nothing else is read: calibrating with the pile on the belt would run the
belt until the view is still, which carries the pile away.

Refusal: the run is refused (exit status 1, the reason on stderr, no table
and no JSON) when the pile was not on the working area when picking began:
no attempt was made, or at the end of the first attempt fewer than 90 % of
the objects were on the working area (centre over it by true pose), held, in
the chute or let go by that attempt (wherever it fell). Normal runs score
98-100 % (docs/sim.md, "Object mixes"); a pile past the working area, 0.

Counts by ground truth: objects in the chute, lost (off the belt, on the
floor or carried downstream past the working area), left (still upstream or
in the working area). Snapshot PNGs of the heightmap at start, middle, end.
Prints a table; the last line is one JSON object.

    python tools/clean_conveyor.py [--objects 80] [--seed 0] [--objects-config FILE]
        [--warm-start DB] [--calibration FILE] [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools import experiment as ex


class Ender:
    """Observer that stops the daemon once no object is left upstream or in
    the working area (the pile has been carried through), or at the limit."""

    def __init__(self, limit_s: float) -> None:
        self.limit_s = limit_s
        self.reason = "running"

    def left(self, world) -> int:
        w = world.count_where()
        return w.get("working", 0) + w.get("upstream", 0) + w.get("held", 0)

    def __call__(self, sup, res) -> None:
        world = sup.devices.world
        if self.left(world) == 0:
            self.reason = "pile carried through"
        elif sup.devices.clock.now() > self.limit_s:
            self.reason = "time limit"
        else:
            return
        sup.request_stop(self.reason)


PILE_SHARE = 0.9
"""Share of the pile that must be on the working area at the first attempt."""


def on_working_area(world, let_go=frozenset()) -> int:
    """Objects of the pile on the working area: held, in the chute, in ``let_go``,
    or with their centre (true pose) over the working area's x range and over
    the belt (not fallen). By pose, not by the world's ``where``: an object
    that the initial re-drop moved while it was frozen keeps its old ``where``
    until the gripper comes near."""
    b = world.config.belt
    n = 0
    for body, g in world.ground_truth().items():
        if g["where"] in ("held", "in_chute") or body in let_go:
            n += 1
        elif g["where"] not in ("floor", "lost", "cleared"):
            x, y, z = world.object_pose(body)[0]
            n += b.work_x0 <= x <= b.work_x1 and b.y_min <= y <= b.y_max and z > -0.06
    return n


class PileAtStart:
    """Observer: how much of the pile was on the working area when picking began.

    At the end of the first attempt counts ``on_working_area`` with the objects
    let go during that attempt (wherever they fell) (``on``); ``n`` is the pile.
    ``start(world)`` marks the releases that came before."""

    def __init__(self) -> None:
        self.on: int | None = None
        self.n = 0
        self.where: dict[str, int] = {}
        self._t0 = -1.0

    def start(self, world) -> None:
        self.n = len(world.object_ids())
        self._t0 = world.releases[-1][0] if world.releases else -1.0

    def __call__(self, sup, res) -> None:
        if self.on is not None or not res.attempted:
            return
        world = sup.devices.world
        let_go = frozenset(b for t, b in list(world.releases) if t > self._t0)
        self.on = on_working_area(world, let_go)
        self.where = world.count_where()


def refusal(attempts: int, on: int | None, n: int, share: float = PILE_SHARE) -> str | None:
    """Why a run cannot stand as a result (None: it can): no attempt, or fewer
    than ``share`` of the ``n`` objects on the working area (``on``) at the
    first attempt."""
    if attempts == 0 or on is None:
        return "no attempt was made"
    if on < share * n:
        return (f"only {on} of {n} objects were on the working area at the first attempt "
                f"(need >= {share:.0%}): the pile was gone before picking began")
    return None


def snapshots_png(snaps, grid, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(snaps), figsize=(4.2 * len(snaps), 3.4), squeeze=False)
    ext = grid.extent
    for ax, (label, hm) in zip(axes[0], snaps, strict=True):
        im = ax.imshow(np.clip(hm, 0, 0.3), origin="lower", extent=ext, cmap="viridis",
                       vmin=0, vmax=0.3)
        ax.set_title(label)
        ax.set_xlabel("x (m, belt travel)")
        ax.set_ylabel("y (m)")
    fig.colorbar(im, ax=axes[0].tolist(), label="height (m)", shrink=0.8)
    fig.suptitle("Working area heightmap while picking the conveyor clean")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects-config", type=Path, default=None, help="object-mix TOML")
    ap.add_argument("--warm-start", type=Path, default=None,
                    help="attempt store to start from (copied, not modified)")
    ap.add_argument("--limit", type=float, default=1800.0, help="simulated seconds")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="start from this calibration file (default: calibrate on an empty "
                         "belt first)")
    ap.add_argument("--out", type=Path, default=Path("out/clean_conveyor"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the daemon, as zenpickd --set (repeatable)")
    ap.add_argument("--quick", action="store_true", help="tiny run for tests")
    args = ap.parse_args(argv)
    ex.check_calibration_arg(ap, args.calibration)
    objects, limit = args.objects, args.limit
    if args.quick:
        objects, limit = min(objects, 6), min(limit, 60.0)
    state = args.out / "state"
    if state.exists():
        import shutil

        shutil.rmtree(state)
    extra = {"cell": {"mode": "clean", "max_picks": 0},
             "sim": {"objects": objects, "world": {"return_delay": 1e9, "pile_on_belt": True}},
             "learning": {"schedule": "interval", "interval": 10.0, "lockstep": True}}
    if args.quick:
        extra["learning"].update(min_samples=10, min_per_class=2)
    if args.objects_config is not None:
        extra["sim"]["objects_file"] = str(args.objects_config)
    for item in args.set:
        extra = ex.cfgmod.merge(extra, ex.cfgmod.parse_override(item))
    try:
        calib, cal_info = ex.calibration_for(args.out, args.calibration, args.seed, extra)
    except ex.NoCalibration as err:
        print(f"clean_conveyor: {err}", file=sys.stderr)
        return 1
    ov = ex.overrides(state, args.seed, extra)
    ender = Ender(limit)
    scorer = ex.Scorer(keep_heightmaps=True)
    pile = PileAtStart()

    def ready(sup):
        scorer.start(sup.devices.world)
        pile.start(sup.devices.world)

    t0 = time.perf_counter()
    sup = ex.run(state, ov, [pile, scorer, ender], on_ready=ready, calibration=calib,
                 warm_db=args.warm_start)
    wall = time.perf_counter() - t0
    why = refusal(len(scorer.rows), pile.on, pile.n or objects)
    if why is not None:
        where = (f"at the first attempt {pile.where}" if pile.where else
                 f"at the end {sup.devices.world.count_where()}" if sup.devices else "unknown")
        print(f"clean_conveyor: refused: {why} (objects where: {where}; fault {sup.fault}; "
              f"see {state})", file=sys.stderr)
        return 1
    world = sup.devices.world if sup.devices else None
    counts = {"in_chute": 0, "lost": 0, "left": objects}
    by_kind: dict[str, dict[str, int]] = {}
    lost_where: dict[str, int] = {}
    if world is not None:
        classes = {"in_chute": ("in_chute",), "lost": ("lost", "floor", "downstream"),
                   "left": ("working", "upstream", "held")}
        gt = list(world.ground_truth().values())
        counts = {c: sum(o["where"] in ws for o in gt) for c, ws in classes.items()}
        for o in gt:
            if o["where"] in classes["lost"]:     # floor: off the belt's sides
                lost_where[o["where"]] = lost_where.get(o["where"], 0) + 1
            k = by_kind.setdefault(o["kind"], dict.fromkeys(classes, 0))
            for c, ws in classes.items():
                k[c] += o["where"] in ws
    rows = scorer.rows
    ex.write_csv(rows, args.out / "attempts.csv")
    png = args.out / "snapshots.png"
    hms = scorer.heightmaps
    if hms:
        picks = [hms[0], hms[len(hms) // 2], hms[-1]]
        labels = ["start", "middle", "end"]
        snapshots_png([(f"{lab} (after {n} attempts)", hm.astype(np.float32))
                       for lab, (n, hm) in zip(labels, picks, strict=True)], _grid(sup), png)
    res = {
        "objects": objects, **counts, "attempts": len(rows),
        "success_rate": float(np.mean([r.verdict_sensor for r in rows])) if rows else None,
        "cycle_s_median": float(np.median([r.cycle_s for r in rows])) if rows else None,
        "label_noise": ex.label_noise(rows), "ended": ender.reason, "fault": sup.fault,
        "sim_s": round(sup.devices.clock.now(), 1) if sup.devices else None,
        "wall_s": round(wall, 1), "png": str(png) if hms else None,
        "by_kind": dict(sorted(by_kind.items())),
        "lost_where": lost_where,
        "on_working_at_first_attempt": pile.on, "calibration": cal_info,
    }
    print(f"objects {objects}: in chute {counts['in_chute']}, lost {counts['lost']}, "
          f"left {counts['left']}; attempts {len(rows)}, success "
          f"{res['success_rate']}, cycle median {res['cycle_s_median']} s ({ender.reason})")
    print(ex.dump(res))
    return 0


def _grid(sup):
    from zenpickd.perception.grid import Grid

    return Grid(**sup.cfg.grid.model_dump())


if __name__ == "__main__":
    sys.exit(main())
