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
    """3 x 3 median by sorted columns: with each column's three cells sorted
    (lo <= mid <= hi), the median of the nine is the median of (the highest
    lo, the median of the mids, the lowest hi) of the three columns. Rows
    and columns past the edge repeat the edge. Branch-free min/max only."""
    ny, nx = src.shape
    lo = np.empty(nx, src.dtype)
    mid = np.empty(nx, src.dtype)
    hi = np.empty(nx, src.dtype)
    for i in range(ny):
        up = src[max(i - 1, 0)]
        me = src[i]
        dn = src[min(i + 1, ny - 1)]
        for j in range(nx):
            a = up[j]
            b = me[j]
            c = dn[j]
            mn = min(a, b)
            mx = max(a, b)
            lo[j] = min(mn, c)
            hi[j] = max(mx, c)
            mid[j] = max(mn, min(mx, c))
        for j in range(nx):
            jl = max(j - 1, 0)
            jr = min(j + 1, nx - 1)
            p = max(max(lo[jl], lo[j]), lo[jr])
            r = min(min(hi[jl], hi[j]), hi[jr])
            a = mid[jl]
            b = mid[j]
            c = mid[jr]
            q = max(min(a, b), min(max(a, b), c))
            mn = min(p, q)
            mx = max(p, q)
            dst[i, j] = max(mn, min(mx, r))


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
