"""Timings of the perception geometry: heightmap, closed handles, sampling, extras.

Synthetic oblique 640 x 480 view of a random pile (25 boxes) on the default
300 x 200 grid. Prints a table of medians and ends with one JSON line.
Usage: python tools/bench_geometry.py [--repeats N] [--png docs/img/perception-geometry.png]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from synthetic import oblique_camera, random_pile, render_boxes

from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles import (
    HandleFinder,
    expand_extra_openings,
    sample_handles,
)
from zenpickd.perception.heightmap import HeightmapProjector


def median_ms(fn, repeats: int) -> float:
    fn()                                   # warm (numba compile / cache load)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--png", default=None)
    args = ap.parse_args()
    grid, gripper, cam = Grid(), GripperModel(), oblique_camera()
    boxes = random_pile(np.random.default_rng(0), 25, grid)
    depth = render_boxes(boxes, cam, noise_rng=np.random.default_rng(1))
    proj = HeightmapProjector(cam.calibration(), grid, cam.shape)
    finder = HandleFinder(grid, gripper, 16)
    hm, unknown = proj(depth)
    handles = finder(hm)
    rng = np.random.default_rng(2)
    sample = sample_handles(handles, 200, rng)
    expanded = expand_extra_openings(sample, hm, grid, gripper)
    fig = {
        "heightmap_ms": median_ms(lambda: proj(depth), args.repeats),
        "find_handles_ms": median_ms(lambda: finder(hm), args.repeats),
        "find_handles_minw5mm_ms": median_ms(lambda: finder(hm, min_weight=0.005),
                                             args.repeats),
        "handles_minw5mm": len(finder(hm, min_weight=0.005)),
        "sample_200_ms": median_ms(lambda: sample_handles(handles, 200, rng), args.repeats),
        "extra_openings_ms": median_ms(
            lambda: expand_extra_openings(sample, hm, grid, gripper), args.repeats),
        "closed_handles": len(handles),
        "expanded_handles": len(expanded),
        "unknown_cells": int(unknown.sum()),
    }
    fig["stage1_total_ms"] = (fig["heightmap_ms"] + fig["find_handles_ms"]
                              + fig["sample_200_ms"] + fig["extra_openings_ms"])
    print(f"{'step':<22}{'median ms':>10}")
    for k in ("heightmap_ms", "find_handles_ms", "find_handles_minw5mm_ms", "sample_200_ms",
              "extra_openings_ms", "stage1_total_ms"):
        print(f"{k[:-3]:<22}{fig[k]:>10.2f}")
    print(f"closed handles {fig['closed_handles']}, after extras {fig['expanded_handles']}, "
          f"unknown cells {fig['unknown_cells']}")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        f, ax = plt.subplots(1, 3, figsize=(15, 4.2))
        ax[0].imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
        ax[0].set_title("oblique depth image (m)")
        ext = grid.extent
        im = ax[1].imshow(hm, origin="lower", extent=ext, cmap="terrain", vmin=0, vmax=0.2)
        ax[1].contour(unknown, levels=[0.5], colors="red", linewidths=0.6, origin="lower",
                      extent=ext)
        ax[1].set_title("heightmap (m); red: unknown (shadows)")
        ax[1].set_xlabel("x (m)")
        ax[1].set_ylabel("y (m) — camera at y < 0")
        f.colorbar(im, ax=ax[1], shrink=0.8)
        ax[2].imshow(hm, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=0.2)
        for k in range(len(sample)):
            c, s = np.cos(sample.angle[k]), np.sin(sample.angle[k])
            half = 0.5 * sample.opening[k] + 0.5 * gripper.geometry.finger_thickness
            ax[2].plot([sample.x[k] - half * c, sample.x[k] + half * c],
                       [sample.y[k] - half * s, sample.y[k] + half * s], "-", lw=0.8,
                       color="orange")
        ax[2].set_title("200 sampled closed handles (finger centres)")
        f.tight_layout()
        f.savefig(args.png, dpi=110)
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in fig.items()}))


if __name__ == "__main__":
    main()
