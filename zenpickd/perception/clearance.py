"""How high the gripper must fly over the pile: the heightmap under a path.

Pure array code. The heightmap holds, in a cell no pixel saw (a shadow), the
highest height the material there could have (``heightmap`` module), so the
top under a path is a bound on what the path can meet, shadows included.
Outside the grid nothing is known, and a cell as high as the travel height
(a cell hidden to the top, out of the camera's view) tells no more: over both
a path keeps the travel height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenpickd.perception.grid import Grid

__all__ = ["Descent", "descent_over"]


@dataclass(frozen=True)
class Descent:
    """Where a straight approach from a to b may leave the travel height.

    entry: the fraction of the way (0..1) until which the gripper's footprint
    still covers a cell outside the grid or at or above the travel height;
    top: the highest cell (m) the footprint covers after it (-inf: none)."""

    entry: float
    top: float


def descent_over(heightmap: np.ndarray, grid: Grid, a: tuple[float, float],
                 b: tuple[float, float], radius: float, ceiling: float) -> Descent:
    """The descent of a footprint of ``radius`` m moving from a to b (x, y in the
    grid's frame, m) over ``heightmap`` (ny, nx, m): cells at or
    over ``ceiling`` m and the area off the grid are flown over at the ceiling.

    A cell (a square) that a disc of ``radius`` around a point of the segment
    touches, at the fraction tc of the way where it is nearest, is covered at
    the fractions tc +- (radius + cell) / |ab|; the whole disc must be on the
    grid from ``entry`` on (entry 1 when it is not at b)."""
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    L = float(np.hypot(dx, dy))
    if L < 1e-9:
        L, dx, dy = 1e-9, 0.0, 0.0
    reach = (radius + grid.cell) / L            # the footprint's extent, as a fraction
    c = grid.cell
    x0, y0 = grid.x0, grid.y0
    j0 = max(0, int(np.floor((min(ax, bx) - radius - x0) / c)) - 1)
    j1 = min(grid.nx, int(np.ceil((max(ax, bx) + radius - x0) / c)) + 2)
    i0 = max(0, int(np.floor((min(ay, by) - radius - y0) / c)) - 1)
    i1 = min(grid.ny, int(np.ceil((max(ay, by) + radius - y0) / c)) + 2)
    # off the grid: the fraction from which the whole footprint is on it
    entry = 0.0
    ex0, ex1, ey0, ey1 = grid.extent
    for p, d, lo, hi in ((ax, dx, ex0 + radius, ex1 - radius),
                         (ay, dy, ey0 + radius, ey1 - radius)):
        q = p + d
        if not lo <= q <= hi:
            return Descent(1.0, float("-inf"))      # the footprint at b is off the grid
        if p < lo:
            entry = max(entry, (lo - p) / d)
        elif p > hi:
            entry = max(entry, (hi - p) / d)
    if j0 >= j1 or i0 >= i1:
        return Descent(1.0, float("-inf"))
    xs = x0 + (np.arange(j0, j1) + 0.5) * c
    ys = y0 + (np.arange(i0, i1) + 0.5) * c
    px = xs[None, :] - ax
    py = ys[:, None] - ay
    tc = np.clip((px * dx + py * dy) / (L * L), 0.0, 1.0)
    r_cell = radius + 0.71 * c                  # a cell touched by the footprint's edge
    near = (px - tc * dx) ** 2 + (py - tc * dy) ** 2 <= r_cell * r_cell
    h = heightmap[i0:i1, j0:j1]
    high = near & (h >= ceiling)
    if high.any():
        entry = max(entry, float(tc[high].max()) + reach)
    if entry > 0.0:
        entry = min(1.0, entry + grid.cell / L)
    after = near & (tc >= entry - reach + 1e-12) & ~high
    top = float(h[after].max()) if after.any() else float("-inf")
    return Descent(float(entry), top)
