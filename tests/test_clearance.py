"""The approach over the pile: ``descent_over`` against a brute-force sweep of
the gripper's footprint along the path, and the picker's approach keeping its
clearance over every cell it passes."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from zenpickd.perception.clearance import descent_over
from zenpickd.perception.grid import Grid

GRID = Grid(x0=0.0, y0=0.0, cell=0.02, nx=40, ny=30)     # 0.8 x 0.6 m


def sweep(hm: np.ndarray, grid: Grid, a, b, radius: float, ceiling: float, n: int = 2000):
    """Brute force: the footprint (a disc of ``radius``) at n + 1 points of a-b;
    per point, whether it reaches off the grid or over a cell at or above the
    ceiling, and the highest cell it touches (a cell is a square)."""
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    x0, x1, y0, y1 = grid.extent
    h = grid.cell / 2
    out = []
    for t in np.linspace(0.0, 1.0, n + 1):
        px, py = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
        off = px - radius < x0 or px + radius > x1 or py - radius < y0 or py + radius > y1
        # distance from the point to each cell's square
        ddx = np.maximum(np.abs(X - px) - h, 0.0)
        ddy = np.maximum(np.abs(Y - py) - h, 0.0)
        touched = ddx ** 2 + ddy ** 2 <= radius ** 2
        top = float(hm[touched].max()) if touched.any() else -math.inf
        high = bool((hm[touched] >= ceiling).any())
        out.append((t, off or high, top))
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), ax=st.floats(-0.3, 1.1), ay=st.floats(-0.3, 0.9),
       bx=st.floats(0.15, 0.65), by=st.floats(0.15, 0.45), radius=st.floats(0.03, 0.14),
       n_high=st.integers(0, 3))
def test_the_descent_clears_every_cell_the_footprint_sweeps(seed, ax, ay, bx, by, radius,
                                                            n_high):
    rng = np.random.default_rng(seed)
    hm = rng.uniform(0.0, 0.2, GRID.shape).astype(np.float32)
    for _ in range(n_high):                      # cells hidden to the top
        i, j = rng.integers(0, GRID.ny), rng.integers(0, GRID.nx)
        hm[i, j] = 0.6
    ceiling = 0.37
    d = descent_over(hm, GRID, (ax, ay), (bx, by), radius, ceiling)
    sw = sweep(hm, GRID, (ax, ay), (bx, by), radius, ceiling)
    # nothing off the grid or over the ceiling is met after the entry ...
    blocked = [t for t, bad, _ in sw if bad]
    if blocked:
        assert d.entry >= max(blocked) - 1e-9 or d.entry == 1.0
    # ... and no cell swept after it is higher than the top
    after = [top for t, bad, top in sw if t >= d.entry and not bad]
    if after and d.entry < 1.0:
        assert max(after) <= d.top + 1e-6
    # not wasteful: the entry is within a footprint and two cells of the last block
    L = math.hypot(bx - ax, by - ay)
    if d.entry < 1.0 and L > 0.05:
        last = max(blocked, default=0.0)
        assert d.entry <= last + (radius + 3 * GRID.cell) / L + 1e-6


def test_a_flat_belt_is_entered_at_the_grid_edge_plus_the_footprint():
    hm = np.zeros(GRID.shape, np.float32)
    hm[10:14, 18:22] = 0.12                      # a box under the end of the path
    d = descent_over(hm, GRID, (0.4, 1.0), (0.4, 0.3), 0.05, 0.37)
    # off the grid until y = 0.6 - 0.05: 0.45 of the way from y = 1.0 to 0.3
    assert d.entry == np.float64(d.entry) and abs(d.entry - (0.4 + 0.05) / 0.7) < 1e-9 + 0.02 / 0.7
    assert d.top == np.float32(0.12)


def test_a_footprint_off_the_grid_at_the_handle_flies_high_all_the_way():
    hm = np.zeros(GRID.shape, np.float32)
    d = descent_over(hm, GRID, (0.4, 1.0), (0.4, 0.57), 0.05, 0.37)
    assert d.entry == 1.0


def test_a_cell_hidden_to_the_top_under_the_path_moves_the_entry_past_it():
    hm = np.zeros(GRID.shape, np.float32)
    hm[20, 20] = 0.6                             # centre (0.41, 0.41)
    d = descent_over(hm, GRID, (0.41, 0.55), (0.41, 0.1), 0.05, 0.37)
    # the path passes over it: the disc is clear of its square from y < 0.40 - 0.05 on
    y_entry = 0.55 - d.entry * 0.45
    assert y_entry <= 0.35 + 1e-9
    assert y_entry >= 0.35 - (0.05 + 3 * GRID.cell)
    assert d.top == 0.0
