"""The heightmap grid on gantry (x, y).

A heightmap is an (ny, nx) array: row i runs along y, column j along x;
cell (i, j) has its centre at x = x0 + (j + 0.5) * cell,
y = y0 + (i + 0.5) * cell. Metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    x0: float = 0.0
    y0: float = 0.0
    cell: float = 0.005
    nx: int = 300   # 1.5 m along belt travel
    ny: int = 200   # 1.0 m across the belt

    def __post_init__(self) -> None:
        if self.cell <= 0 or self.nx < 1 or self.ny < 1:
            raise ValueError(f"bad grid: cell={self.cell} m, nx={self.nx}, ny={self.ny}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres."""
        return (self.x0, self.x0 + self.nx * self.cell, self.y0, self.y0 + self.ny * self.cell)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates: xs (nx,), ys (ny,)."""
        xs = self.x0 + (np.arange(self.nx) + 0.5) * self.cell
        ys = self.y0 + (np.arange(self.ny) + 0.5) * self.cell
        return xs, ys

    def to_cell(self, x, y):
        """Fractional (row, col) of gantry points; centres are integers."""
        col = (np.asarray(x) - self.x0) / self.cell - 0.5
        row = (np.asarray(y) - self.y0) / self.cell - 0.5
        return row, col
