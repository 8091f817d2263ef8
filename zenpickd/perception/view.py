"""Whether the gripper hides part of the working area from the camera.

The camera is fixed and oblique: the gripper can hide cells of the grid while
its own x, y lie outside the grid (between the camera and the belt), and can
stand beside the grid without hiding anything (behind it). A frame for the
next decision is taken only once no ray from the camera to the working
volume passes through the gripper.
"""

from __future__ import annotations

import numpy as np

__all__ = ["hides_the_grid"]


def hides_the_grid(camera: np.ndarray, extent: tuple[float, float, float, float],
                   tip: tuple[float, float, float], *, half: float = 0.15,
                   below: float = 0.3, above: float = 0.3, z_top: float = 0.4,
                   n: int = 4) -> bool:
    """True if the gripper may hide part of the working volume from ``camera``.

    camera: (3,) optical centre (m, gantry frame); extent: the grid's (x_min,
    x_max, y_min, y_max) m; the working volume is that area from z 0 to
    ``z_top`` m. The gripper is a box around its tip point ``tip`` (x, y, z m):
    ``half`` m to each side, from ``below`` m under the tip (a held object) to
    ``above`` m over it. Sampled on an n x n x n lattice: a point hides the
    volume if the ray from the camera through it meets the volume beyond it.
    """
    c = np.asarray(camera, dtype=np.float64)
    x, y, z = (float(v) for v in tip)
    s = np.linspace(-1.0, 1.0, n)
    gx, gy, gz = np.meshgrid(x + half * s, y + half * s,
                             np.linspace(z - below, z + above, n), indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    lo = np.array([extent[0], extent[2], 0.0])
    hi = np.array([extent[1], extent[3], z_top])
    d = pts - c                                         # ray c + t d, the point at t = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - c) / d, (hi - c) / d
    near = np.where(d != 0, np.minimum(t1, t2), -np.inf)
    far = np.where(d != 0, np.maximum(t1, t2), np.inf)
    inside = (d != 0) | ((c >= lo) & (c <= hi))          # a ray parallel to a slab
    t_in = np.max(near, axis=1)
    t_out = np.min(far, axis=1)
    hit = np.all(inside, axis=1) & (t_out >= np.maximum(t_in, 1.0))
    return bool(np.any(hit))
