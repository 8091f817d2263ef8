"""Picture of the simulated cell: the depth camera's image beside a top view.

    python tools/show_world.py --out docs/img/world.png [--seed S] [--objects N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.waste import ObjectMix
from drivers.sim.world import World

COLOURS = {"stone": "tab:gray", "brick": "tab:red", "wood": "tab:brown", "metal": "tab:blue",
           "sheet": "tab:green"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/img/world.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", type=int, default=80)
    a = ap.parse_args(argv)
    w = World(seed=a.seed, objects=ObjectMix.load().model_copy(update={"count": a.objects}))
    w.gantry.command({"x": 0.9, "y": 0.55, "z": 0.25})
    while w.gantry.moving:
        w.step(0.05)
    depth, _ = w.render_depth()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 5.2))
    im = ax0.imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
    ax0.set_title("depth camera (m; white = invalid: beyond the belt, shadows, dropouts)")
    ax0.set_xlabel("u (px)")
    ax0.set_ylabel("v (px)")
    fig.colorbar(im, ax=ax0, fraction=0.035)
    b, ch = w.config.belt, w.config.chute
    ax1.add_patch(Rectangle((b.x_start, b.y_min), b.x_end - b.x_start, b.y_max - b.y_min,
                            fc="0.92", ec="k", label="belt (travel +x)"))
    ax1.add_patch(Rectangle((b.work_x0, b.y_min), b.work_x1 - b.work_x0, b.y_max - b.y_min,
                            fc="none", ec="tab:orange", lw=2, ls="--", label="working area"))
    ax1.add_patch(Rectangle((ch.x[0], ch.y[0]), ch.x[1] - ch.x[0], ch.y[1] - ch.y[0],
                            fc="tab:olive", alpha=0.4, ec="k", label="chute"))
    for k, c in COLOURS.items():
        ax1.plot([], [], "s", color=c, label=k)
    for body, g in w.ground_truth().items():
        if g["where"] in ("working", "upstream", "downstream"):
            lo, hi = w.object_aabb(body)
            ax1.add_patch(Rectangle(lo[:2], hi[0] - lo[0], hi[1] - lo[1], fc=COLOURS[g["kind"]],
                                    alpha=0.55, ec="k", lw=0.4))
    pos = w.gantry.position
    ax1.plot(pos["x"], pos["y"], "k+", ms=14, mew=2, label="gripper")
    cam = w.config.camera
    ax1.plot(cam.position[0], cam.position[1], "rv", ms=10,
             label=f"camera (z={cam.position[2]:.2f} m)")
    ax1.set_xlim(b.x_start - 0.05, b.x_end + 0.05)
    ax1.set_ylim(cam.position[1] - 0.1, ch.y[1] + 0.1)
    ax1.set_aspect("equal")
    ax1.set_xlabel("x (m, along travel)")
    ax1.set_ylabel("y (m, across)")
    ax1.set_title(f"top view, seed {a.seed}: {a.objects} objects (bounding boxes)")
    ax1.legend(loc="upper left", fontsize=7, ncol=2)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
