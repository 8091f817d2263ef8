"""Benchmark of the simulated cell: real-time factor with an 80-object pile.

Each configuration drops the default 80-object mix, then runs picks of
random spots in the pile (belt standing, as while picking) and a belt run;
prints a table (median over picks) and ends with one JSON line with
``realtime_factor`` and ``pick_wall_s`` of the default configuration.

    python tools/bench_sim.py [--picks N] [--quick]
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

from stage1_loop import pick_motion

from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.sim.config import WorldConfig
from drivers.sim.waste import ObjectMix
from drivers.sim.world import World

CONFIGS = {
    "naive 1/240 s, no sleep": dict(physics_dt=1 / 240, sleeping=False, freeze_distance=0.0),
    "1/240 s + sleep": dict(physics_dt=1 / 240, sleeping=True, freeze_distance=0.0),
    "1/240 s + sleep + freeze (default)": dict(),
    "1/120 s + sleep + freeze": dict(physics_dt=1 / 120),
}


async def picks(world: World, n: int, rng) -> list[tuple[float, float]]:
    g, gr = SimGantry(world), SimGripper(world)
    await g.connect()
    await gr.connect()
    await g.home()
    out = []
    for _ in range(n):
        h = dict(x=rng.uniform(0.3, 1.2), y=rng.uniform(0.25, 0.75), z=0.02,
                 angle=rng.uniform(0, np.pi), opening=0.08, extra=0.04)
        w0, t0 = time.perf_counter(), world.t
        await pick_motion(g, gr, h, world.config.chute.throw)
        out.append((time.perf_counter() - w0, world.t - t0))
    return out


def bench(name: str, kw: dict, n_picks: int, count: int) -> dict:
    mix = ObjectMix.load().model_copy(update={"count": count})
    w0 = time.perf_counter()
    world = World(WorldConfig(**kw), seed=0, objects=mix)
    build = time.perf_counter() - w0
    rows = asyncio.run(picks(world, n_picks, np.random.default_rng(0)))
    wall = np.array([r[0] for r in rows])
    sim = np.array([r[1] for r in rows])
    world.set_belt_speed(0.2)
    b0 = time.perf_counter()
    world.step(2.0)
    belt_rtf = 2.0 / (time.perf_counter() - b0)
    world.set_belt_speed(0.0)
    r = []
    for _ in range(5):
        r0 = time.perf_counter()
        world.render_depth()
        r.append(time.perf_counter() - r0)
    world.close()
    return {"config": name, "build_s": build, "pick_wall_s": float(np.median(wall)),
            "pick_sim_s": float(np.median(sim)), "realtime_factor": float(sim.sum() / wall.sum()),
            "belt_rtf": belt_rtf, "render_s": float(np.median(r))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=10)
    ap.add_argument("--objects", type=int, default=80)
    ap.add_argument("--quick", action="store_true", help="3 picks, default config only")
    a = ap.parse_args(argv)
    names = ["1/240 s + sleep + freeze (default)"] if a.quick else list(CONFIGS)
    n = 3 if a.quick else a.picks
    res = [bench(k, CONFIGS[k], n, a.objects) for k in names]
    print(f"{'config':36} {'build s':>8} {'pick wall s':>11} {'pick sim s':>10} "
          f"{'RTF picking':>11} {'RTF belt':>8} {'render s':>8}")
    for r in res:
        print(f"{r['config']:36} {r['build_s']:8.2f} {r['pick_wall_s']:11.3f} "
              f"{r['pick_sim_s']:10.2f} {r['realtime_factor']:11.1f} {r['belt_rtf']:8.1f} "
              f"{r['render_s']:8.3f}")
    d = next(r for r in res if "default" in r["config"])
    print(json.dumps({"objects": a.objects, "realtime_factor": round(d["realtime_factor"], 2),
                      "pick_wall_s": round(d["pick_wall_s"], 4),
                      "pick_sim_s": round(d["pick_sim_s"], 3),
                      "belt_realtime_factor": round(d["belt_rtf"], 2),
                      "render_s": round(d["render_s"], 4)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
