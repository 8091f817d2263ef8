"""A short memory of the spots where picks failed, riding with the belt.

A failed pick at a spot usually fails again next cycle: the pile there did
not change. The memory keeps the last failed grasps in the belt's frame (x
less the encoder, so they move with the material) and lowers the score of
candidates close to them (as Dex-Net's failure memory does). Pure array code.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["FailureMemory", "near_spots"]


class FailureMemory:
    """The last ``size`` failed grasps, each forgotten ``horizon`` s after it.

    ``add(x, y, encoder, t)``: a failed grasp at gantry (x, y) m, the belt's
    encoder then (m) and the clock (s). ``spots(encoder, t)``: (K, 2) the
    remembered spots where they are in a frame whose encoder reads ``encoder``.
    """

    def __init__(self, size: int = 5, horizon: float = 30.0) -> None:
        if size < 0 or not horizon > 0:
            raise ValueError(f"failure memory: size {size} >= 0 and horizon {horizon} > 0 s")
        self.size, self.horizon = size, horizon
        self._spots: deque[tuple[float, float, float]] = deque(maxlen=max(size, 1))

    def add(self, x: float, y: float, encoder: float, t: float) -> None:
        if self.size:
            self._spots.append((x - encoder, y, t))

    def clear(self) -> None:
        self._spots.clear()

    def spots(self, encoder: float, t: float) -> np.ndarray:
        live = [(u + encoder, y) for u, y, t0 in self._spots if t - t0 <= self.horizon]
        return np.array(live, dtype=np.float64).reshape(-1, 2)


def near_spots(xy: np.ndarray, spots: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: candidates at ``xy`` (N, 2, m) within ``radius`` m of a spot (K, 2)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if spots.size == 0 or xy.shape[0] == 0:
        return np.zeros(xy.shape[0], bool)
    d2 = ((xy[:, None, :] - spots[None, :, :]) ** 2).sum(-1)
    return (d2 <= radius * radius).any(1)
