"""Light denoising of the heightmap before the closed-handle search.

A 3 x 3 median over cells removes isolated depth-noise spikes and single
unknown cells (a dropout pixel gives one cell at the maximum possible
height) while keeping edges of anything two or more cells (1 cm) wide.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["median3"]


@numba.njit(cache=True, nogil=True)
def _median3(src, dst):  # pragma: no cover - compiled
    ny, nx = src.shape
    w = np.empty(9, src.dtype)
    for i in range(ny):
        for j in range(nx):
            k = 0
            for di in range(-1, 2):
                ii = min(max(i + di, 0), ny - 1)
                for dj in range(-1, 2):
                    jj = min(max(j + dj, 0), nx - 1)
                    v = src[ii, jj]
                    # insertion into the sorted prefix w[:k]
                    m = k
                    while m > 0 and w[m - 1] > v:
                        w[m] = w[m - 1]
                        m -= 1
                    w[m] = v
                    k += 1
            dst[i, j] = w[4]


def median3(hm) -> np.ndarray:
    """3 x 3 median of heightmap hm (ny, nx) m, edge cells repeated; float32 (ny, nx).

    Equals ``scipy.ndimage.median_filter(hm, 3, mode="nearest")``; NaN is
    not allowed (the heightmap has none).
    """
    a = np.asarray(hm)
    if a.ndim != 2:
        raise ValueError(f"heightmap must be 2-D (ny, nx), got shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    out = np.empty_like(a)
    if a.size:
        _median3(a, out)
    return out
