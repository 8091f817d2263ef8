"""How well can the simulated gripper pick at all? Picks aimed with ground truth.

The ceiling the learned policy is measured against: each pick takes the
highest object in the working area, grips it across its narrower horizontal
extent through its centre of mass (the object's pose and extent from the
world's ground truth, which the daemon never sees), with 5 cm of extra
opening, the tips 3 cm below the centre of mass, then lifts and
throws it into the chute. The belt stands still. Counts by the world's
ground truth (held after the lift, in the chute after the throw) and by
kind. Last line: one JSON object.

    python tools/oracle_picks.py [--picks N] [--seed S] [--objects N] [--quick]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.config import WorldConfig
from drivers.sim.waste import ObjectMix
from drivers.sim.world import World

SAFE_Z = 0.45      # m, travel height
EXTRA = 0.05       # m, opening beyond the object's width
TIP_ABOVE = 0.01   # m, finger tips above the object's lowest point


def _go(w: World, **target: float) -> None:
    w.gantry.command(target)
    while w.gantry.moving:
        w.step(0.02)


def aim(w: World, body: int) -> tuple[float, float, float, float, float]:
    """(x, y, gantry z, yaw, opening) gripping ``body`` through its centre of
    mass along the horizontal direction of least width (the object's extent
    box projected, 32 directions), the tips 3 cm below the centre of mass
    (but 1 cm above the object's lowest point); metres, radians."""
    pos, orn = w.object_pose(body)
    rot = np.array(w._pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
    half = 0.5 * np.asarray(w.object_spec(body).extent, float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    pts = (corners * half) @ rot.T                       # (8, 3) about the centre
    best = None
    for yaw in np.linspace(0.0, math.pi, 32, endpoint=False):
        d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        proj = pts @ d
        width = float(proj.max() - proj.min())
        if best is None or width < best[0]:
            best = (width, float(yaw))
    width, yaw = best
    geo = w.config.gripper.geometry
    opening = min(width + EXTRA, geo.max_opening)
    lo, _ = w.object_aabb(body)
    tip_z = max(lo[2] + TIP_ABOVE, pos[2] - 0.03)
    z = max(0.0, tip_z - float(geo.lift(opening)))
    return float(pos[0]), float(pos[1]), z, yaw, opening


def run(picks: int, seed: int, objects: int, grip_force: float | None = None,
        log=print) -> dict:
    """Make ``picks`` ground-truth-aimed picks; the counts as a dict."""
    cfg = WorldConfig()
    if grip_force is not None:
        cfg = dataclasses.replace(cfg, gripper=dataclasses.replace(cfg.gripper, force=grip_force))
    w = World(cfg, seed=seed, objects=ObjectMix.load().model_copy(update={"count": objects}))
    try:
        w.step(2.0)
        throw = w.config.chute.throw
        by_kind: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0, 0])
        held = chuted = tried = 0
        for _ in range(picks):
            gt = w.ground_truth()
            working = [b for b, g in gt.items() if g["where"] == "working"]
            if not working:
                break
            body = max(working, key=lambda b: w.object_aabb(b)[1][2])
            kind = gt[body]["kind"]
            before = gt[body]["in_chute"]
            x, y, z, yaw, opening = aim(w, body)
            _go(w, x=x, y=y, z=SAFE_Z, yaw=yaw)
            w.set_gripper_opening(opening)
            w.step(0.4)
            _go(w, z=z)
            w.set_gripper_opening(0.0)
            w.step(0.5)
            _go(w, z=SAFE_Z)
            h = w.held_object() == body
            _go(w, x=throw.x, y=throw.y, z=throw.z)
            w.set_gripper_opening(w.config.gripper.geometry.max_opening)
            w.step(1.0)
            c = w.ground_truth()[body]["in_chute"] > before
            tried += 1
            held += h
            chuted += c
            for i, v in enumerate((1, h, c)):
                by_kind[kind][i] += v
            log(f"{tried:4d} {kind:6s} opening {opening:.3f} held {int(h)} chute {int(c)}")
    finally:
        w.close()
    return {"picks": tried, "held": held, "in_chute": chuted,
            "success": round(chuted / max(tried, 1), 3),
            "grip_force": cfg.gripper.force, "by_kind": dict(sorted(by_kind.items()))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", type=int, default=80)
    ap.add_argument("--grip-force", type=float, default=None,
                    help="grip force per finger (N); default the world's")
    ap.add_argument("--quick", action="store_true", help="8 picks on 12 objects")
    a = ap.parse_args(argv)
    if a.quick:
        a.picks, a.objects = 8, 12
    res = run(a.picks, a.seed, a.objects, a.grip_force, log=lambda m: print(m, flush=True))
    print(f"{'kind':8s} {'picks':>6s} {'held':>6s} {'chute':>6s}")
    for k, (n, hh, cc) in res["by_kind"].items():
        print(f"{k:8s} {n:6d} {hh:6d} {cc:6d}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
