"""Benchmark of the simulated cell: real-time factor with an 80-object pile.

Each configuration drops the default 80-object mix, then makes picks aimed
at random objects in the working area (ground truth, as
``tools/oracle_picks.py`` aims; ``stage1_loop.pick_motion`` through the sim
backends) twice: with the belt standing, and with the belt running at
``--belt-speed`` while the gantry picks and for ``--idle`` s while it stands
(continuous mode). Real-time factor = simulated s / wall s of each phase.
The configurations run round-robin ``--repeats`` times (the machine is
shared: compare them as ratios within one run); the table gives medians
over the repeats and ends with one JSON line with ``realtime_factor``
(belt standing) and ``realtime_factor_belt`` (belt running) of the default
configuration, and both per configuration (``configs``).

    python tools/bench_sim.py [--picks N] [--repeats R] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from oracle_picks import aim
from stage1_loop import pick_motion

from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.sim.config import WorldConfig
from drivers.sim.waste import ObjectMix
from drivers.sim.world import World

DEFAULT = "belt frame + sleep + freeze (default)"
CONFIGS = {
    "slab belt, no sleep, no freeze": dict(belt_frame=False, sleeping=False, freeze_distance=0.0),
    "slab belt + sleep + freeze": dict(belt_frame=False),
    "belt frame + sleep, no freeze": dict(freeze_distance=0.0),
    DEFAULT: dict(),
    "belt frame, 1/120 s": dict(physics_dt=1 / 120),
}


async def _picks(world: World, g: SimGantry, gr: SimGripper, n: int, rng) -> list[tuple]:
    """``n`` picks of random working-area objects: (wall s, sim s, success) each."""
    out = []
    for _ in range(n):
        gt = world.ground_truth()
        working = sorted(b for b, v in gt.items() if v["where"] == "working")
        if not working:
            break
        x, y, z, yaw, opening = aim(world, int(rng.choice(working)))
        h = dict(x=x, y=y, z=z, angle=yaw, opening=opening, extra=0.0)
        w0, t0 = time.perf_counter(), world.t
        ok, _ = await pick_motion(g, gr, h, world.config.chute.throw)
        out.append((time.perf_counter() - w0, world.t - t0, ok))
    return out


async def _run(world: World, n: int, belt_speed: float, idle: float) -> dict:
    g, gr = SimGantry(world), SimGripper(world)
    await g.connect()
    await gr.connect()
    await g.home()
    rng = np.random.default_rng(0)
    stand = await _picks(world, g, gr, n, rng)
    world.set_belt_speed(belt_speed)
    belt = await _picks(world, g, gr, n, rng)
    w0, t0 = time.perf_counter(), world.t
    world.step(idle)
    idle_row = (time.perf_counter() - w0, world.t - t0)
    world.set_belt_speed(0.0)

    def rtf(rows):
        return sum(r[1] for r in rows) / max(sum(r[0] for r in rows), 1e-9)

    return {"rtf_stand": rtf(stand), "rtf_belt": rtf([*belt, idle_row]),
            "rtf_belt_idle": idle_row[1] / idle_row[0],
            "pick_wall_s": float(np.median([r[0] for r in stand])),
            "pick_sim_s": float(np.median([r[1] for r in stand])),
            "pick_wall_belt_s": float(np.median([r[0] for r in belt])),
            "success_stand": float(np.mean([r[2] for r in stand])),
            "success_belt": float(np.mean([r[2] for r in belt]))}


def bench(kw: dict, n_picks: int, count: int, belt_speed: float, idle: float) -> dict:
    mix = ObjectMix.load().model_copy(update={"count": count})
    w0 = time.perf_counter()
    world = World(WorldConfig(**kw), seed=0, objects=mix)
    build = time.perf_counter() - w0
    try:
        res = asyncio.run(_run(world, n_picks, belt_speed, idle))
        r = []
        for _ in range(3):
            r0 = time.perf_counter()
            world.render_depth()
            r.append(time.perf_counter() - r0)
    finally:
        world.close()
    return {"build_s": build, **res, "render_s": float(np.median(r))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=6, help="picks per phase")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--objects", type=int, default=80)
    ap.add_argument("--belt-speed", type=float, default=0.05, help="m/s (the daemon's default)")
    ap.add_argument("--idle", type=float, default=3.0, help="s of belt running, gantry standing")
    ap.add_argument("--config", action="append", choices=list(CONFIGS),
                    help="run only these configurations (repeatable)")
    ap.add_argument("--quick", action="store_true", help="2 picks, 1 repeat, default only")
    a = ap.parse_args(argv)
    names = a.config or list(CONFIGS)
    if a.quick:
        names, a.picks, a.repeats = [DEFAULT], 2, 1
    runs: dict[str, list[dict]] = {k: [] for k in names}
    for _ in range(a.repeats):
        for k in names:
            runs[k].append(bench(CONFIGS[k], a.picks, a.objects, a.belt_speed, a.idle))
    med = {k: {f: float(np.median([r[f] for r in rs])) for f in rs[0]} for k, rs in runs.items()}
    base = med[names[0]]
    print(f"{'config':38} {'build s':>7} {'pick wall s':>11} {'RTF stand':>9} "
          f"{'RTF belt':>8} {'x first':>7} {'belt idle':>9} {'ok stand':>8} {'ok belt':>7} "
          f"{'render s':>8}")
    for k, m in med.items():
        print(f"{k:38} {m['build_s']:7.2f} {m['pick_wall_s']:11.3f} {m['rtf_stand']:9.1f} "
              f"{m['rtf_belt']:8.1f} {m['rtf_belt'] / base['rtf_belt']:7.2f} "
              f"{m['rtf_belt_idle']:9.1f} {m['success_stand']:8.2f} {m['success_belt']:7.2f} "
              f"{m['render_s']:8.3f}")
    d = med.get(DEFAULT, base)
    print(json.dumps({"objects": a.objects, "repeats": a.repeats, "picks": a.picks,
                      "belt_speed": a.belt_speed,
                      "realtime_factor": round(d["rtf_stand"], 2),
                      "realtime_factor_belt": round(d["rtf_belt"], 2),
                      "belt_realtime_factor": round(d["rtf_belt_idle"], 2),
                      "pick_wall_s": round(d["pick_wall_s"], 4),
                      "pick_sim_s": round(d["pick_sim_s"], 3),
                      "render_s": round(d["render_s"], 4),
                      "configs": {k: {"realtime_factor": round(m["rtf_stand"], 2),
                                      "realtime_factor_belt": round(m["rtf_belt"], 2)}
                                  for k, m in med.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
