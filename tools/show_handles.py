"""Picture of one decision: heightmap, unknown mask, sampled handles by score.

A synthetic oblique depth view of a box pile goes through the planner; the
sampled candidates (e = 0) are drawn as gripper rectangles (two finger
footprints joined by a line) coloured by their score: the success share of
a small forest trained on synthetic labels (``--model``, default), or their
stage-1 weight (``--no-model``). The chosen handle is drawn thick.

    python tools/show_handles.py --out docs/img/handles.png [--seed N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PolyCollection

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from zenpickd.gripper import GripperModel  # noqa: E402
from zenpickd.perception.grid import Grid  # noqa: E402
from zenpickd.perception.pipeline import Planner  # noqa: E402


def synthetic_model(planner: Planner, hm, unknown, rng):
    """A small forest that learns 'tall, well-seen, moderate opening' as success.

    Labels come from a rule on the candidates' own features (no ground truth):
    it only stands in for a trained model so the picture shows scores.
    """
    from sklearn.ensemble import ExtraTreesClassifier

    p = planner.plan_heightmap(hm, unknown, None, rng)
    x, c = p.features, p.candidates
    good = (c.z > 0.03) & (c.opening > 0.03) & (c.opening < 0.2) & (c.extra <= 0.04)
    y = (good & (rng.random(len(c)) < 0.9)).astype(int)
    if y.min() == y.max():
        y[0] = 1 - y[0]
    return ExtraTreesClassifier(n_estimators=30, min_samples_leaf=3, random_state=0).fit(x, y)


def finger_polys(c, i: int, gm: GripperModel):
    """Two finger rectangles (4, 2) each and the joining segment, gantry metres."""
    u = np.array([np.cos(c.angle[i]), np.sin(c.angle[i])])
    v = np.array([-u[1], u[0]])
    t = gm.thickness_cells * gm.cell
    wd = gm.width_cells * gm.cell
    half = 0.5 * (c.opening[i] + c.extra[i] + t)
    centre = np.array([c.x[i], c.y[i]])
    polys = []
    for sgn in (-1, 1):
        f = centre + sgn * half * u
        polys.append(np.array([f + a * 0.5 * t * u + b * 0.5 * wd * v
                               for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]))
    return polys, np.array([centre - half * u, centre + half * u])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "handles.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--boxes", type=int, default=20)
    ap.add_argument("--no-model", action="store_true", help="colour by stage-1 weight")
    ap.add_argument("--show", type=int, default=60, help="candidates drawn (best first)")
    args = ap.parse_args(argv)

    import synthetic as S

    grid = Grid()
    cam = S.oblique_camera()
    boxes = S.random_pile(np.random.default_rng(args.seed), args.boxes, grid)
    depth = S.render_boxes(boxes, cam, noise_rng=np.random.default_rng(args.seed + 1))
    gm = GripperModel(cell=grid.cell)
    planner = Planner(cam.calibration(), grid, gm)
    rng = np.random.default_rng(args.seed)
    hm, unknown = planner.heightmap(depth)
    model = None if args.no_model else synthetic_model(planner, hm, unknown, rng)
    plan = planner.plan_heightmap(hm, unknown, model, rng)
    c = plan.candidates
    if plan.scores is not None:
        value, label = plan.scores, "score (forest success share)"
        title = "sampled handles by score of a forest trained on synthetic labels"
    else:
        value, label = c.weight, "stage-1 weight (m)"
        title = "sampled handles by stage-1 weight (no model)"
    first = np.flatnonzero(c.extra == 0.0)                  # one per sampled handle
    order = first[np.argsort(value[first])][-args.show:]    # best drawn last (on top)

    ext = grid.extent
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.2), constrained_layout=True)
    top = float(np.percentile(hm, 99.5))                    # a few max-height cells
    im0 = axes[0].imshow(hm, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=top)
    fig.colorbar(im0, ax=axes[0], label="height (m)", shrink=0.85)
    axes[0].set_title(f"heightmap ({grid.nx} x {grid.ny} cells of {grid.cell * 1e3:.0f} mm)")
    axes[1].imshow(unknown, origin="lower", extent=ext, cmap="gray_r", vmin=0, vmax=1)
    axes[1].set_title(f"unknown (shadowed) cells: {unknown.mean():.0%}")
    axes[2].imshow(hm, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=top)
    cmap = plt.get_cmap("plasma")
    vmin, vmax = float(value[order].min()), float(value[order].max())
    norm = plt.Normalize(vmin, vmax if vmax > vmin else vmin + 1e-9)
    polys, lines, colours = [], [], []
    for i in order:
        p, seg = finger_polys(c, i, gm)
        col = cmap(norm(value[i]))
        polys += p
        lines.append(seg)
        colours += [col, col]
    axes[2].add_collection(PolyCollection(polys, facecolors=colours, edgecolors="k",
                                          linewidths=0.3))
    axes[2].add_collection(LineCollection(lines, colors=colours[::2], linewidths=1.2))
    if plan.choice.index is not None:
        p, seg = finger_polys(c, plan.choice.index, gm)
        axes[2].add_collection(PolyCollection(p, facecolors="none", edgecolors="lime",
                                              linewidths=2.5))
        axes[2].plot(*seg.T, color="lime", lw=2.5, label=f"chosen ({plan.choice.reason})")
        axes[2].legend(loc="upper right", fontsize=8)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes[2], label=label, shrink=0.85)
    axes[2].set_title(f"{title}\n{len(plan.handles)} closed handles, top {len(order)} "
                      f"of {len(first)} sampled shown", fontsize=10)
    for ax in axes:
        ax.set_xlabel("x along belt (m)")
        ax.set_ylabel("y across belt (m)")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
    fig.suptitle("one decision on a synthetic oblique depth view "
                 f"(seed {args.seed}, {args.boxes} boxes; camera at y < 0, shadows toward +y)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}: {len(c)} candidates, choice {plan.choice}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
