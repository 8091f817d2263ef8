"""Depth image -> isometric heightmap on gantry (x, y), with its unknown mask.

Every valid pixel (u, v, z') is mapped to the gantry by the calibration and
its height raises the cell it falls in: a cell with points holds the top
observed surface (max z of its points) and is known.

A cell with no point gets its *maximum possible height*, found along the
vertical column above its centre: a point (x, y, z) of the column is free
space if the camera's ray through it went on to hit something behind it,
i.e. its predicted depth z'(z) = calib.inverse(x, y, z) is less than the
observed depth D there (D = the nearest of the 2 x 2 pixels around the
projected point, so silhouettes err on the hidden side). Along the column f(z) = z'(z) - D(pixel(z))
is positive below the surface (the point is hidden behind something) and
negative above it; for a 2.5-D scene the hidden part of a column is an
interval [0, z*] (if a ray to a point is blocked, so is the ray to any point
below it), so z* is found by bisection on the sign of f. Invalid pixels and
points outside the image count as hidden. The cell's height is z* and:

* where f crosses zero continuously (|f| <= tol on both sides of z*), the
  column meets the observed surface: the cell was seen but no pixel landed in
  it (sparse far-field sampling) and it is known;
* where f jumps (a depth discontinuity: the cell is in the shadow of an
  object, or behind invalid pixels) the cell is unknown and z* is the highest
  a hidden surface there could be.

tol = depth_tol + 3 * noise_coeff * D^2 (the sensor's depth noise).
"""

from __future__ import annotations

import numba
import numpy as np

from zenpickd.calibration import ProjectiveCalibration
from zenpickd.perception.grid import Grid
from zenpickd.perception.parallel import section


@numba.njit(cache=True, nogil=True)
def _project_rows(depth, v0, v1, m, x0, y0, cell, ny, nx, max_height, top,
                  count):  # pragma: no cover - compiled
    """Every valid pixel (u, v, d) of image rows [v0, v1) to the gantry,
    M [u v 1/d 1]; its cell keeps the highest z. M's terms in u and v are
    summed per pixel (cheaper than reading a cached per-pixel table)."""
    w = depth.shape[1]
    inv_cell = 1.0 / cell
    for v in range(v0, v1):
        r0 = m[0, 1] * v + m[0, 3]
        r1 = m[1, 1] * v + m[1, 3]
        r2 = m[2, 1] * v + m[2, 3]
        r3 = m[3, 1] * v + m[3, 3]
        for u in range(w):
            d = depth[v, u]
            if not d > 0.0:          # 0, negative or NaN: invalid
                continue
            iw = 1.0 / d
            h3 = m[3, 0] * u + r3 + m[3, 2] * iw
            if h3 == 0.0:
                continue
            ih = 1.0 / h3
            x = (m[0, 0] * u + r0 + m[0, 2] * iw) * ih
            y = (m[1, 0] * u + r1 + m[1, 2] * iw) * ih
            z = (m[2, 0] * u + r2 + m[2, 2] * iw) * ih
            fj = (x - x0) * inv_cell
            fi = (y - y0) * inv_cell
            if fj < 0.0 or fi < 0.0:
                continue
            j = int(fj)
            i = int(fi)
            if i >= ny or j >= nx:
                continue
            if z > max_height:
                z = max_height
            if count[i, j] == 0 or z > top[i, j]:
                top[i, j] = z
            count[i, j] += 1


@numba.njit(cache=True, nogil=True, parallel=True)
def _project_points(depth, m, x0, y0, cell, ny, nx, max_height, tops, counts, top,
                    count):  # pragma: no cover - compiled
    """``_project_rows`` over bands of image rows, one band per numba thread
    into its own tops[p] / counts[p]; then per cell the highest of the bands
    that saw it, and their total count, into top / count."""
    parts = tops.shape[0]
    h = depth.shape[0]
    for p in numba.prange(parts):
        _project_rows(depth, p * h // parts, (p + 1) * h // parts, m, x0, y0, cell, ny, nx,
                      max_height, tops[p], counts[p])
    for i in numba.prange(ny):
        for j in range(nx):
            n = 0
            z = np.float32(0.0)
            for p in range(parts):
                c = counts[p, i, j]
                if c > 0 and (n == 0 or tops[p, i, j] > z):
                    z = tops[p, i, j]
                n += c
            top[i, j] = z
            count[i, j] = n


@numba.njit(cache=True, nogil=True)
def _column_f(depth, a, b, z, depth_tol, noise_coeff):
    """(f, tol) at height z of a column: f = predicted - observed depth (m);
    f = +inf where the point is out of view or its pixel is invalid."""
    h, w = depth.shape
    h0 = a[0] + b[0] * z
    h1 = a[1] + b[1] * z
    h2 = a[2] + b[2] * z
    h3 = a[3] + b[3] * z
    if h2 == 0.0 or h3 == 0.0:
        return np.inf, 0.0
    zp = h3 / h2
    if not zp > 0.0:
        return np.inf, 0.0
    uf = h0 / h3
    vf = h1 / h3
    if not (uf >= 0.0 and vf >= 0.0 and uf <= w - 1 and vf <= h - 1):
        return np.inf, 0.0
    # the nearest surface among the 2 x 2 pixels around the point: conservative
    # at silhouettes (a point a fraction of a pixel behind an edge stays hidden)
    u0 = min(int(uf), w - 2) if w > 1 else 0
    v0 = min(int(vf), h - 2) if h > 1 else 0
    d = np.inf
    for dv in range(min(2, h)):
        for du in range(min(2, w)):
            dd = depth[v0 + dv, u0 + du]
            if not dd > 0.0:
                return np.inf, 0.0
            if dd < d:
                d = dd
    return zp - d, depth_tol + 3.0 * noise_coeff * d * d


@numba.njit(cache=True, nogil=True, parallel=True)
def _fill_unsampled(depth, cell_a, b, count, top, unknown, max_height, depth_tol,
                    noise_coeff, n_iter, scan_dz):  # pragma: no cover - compiled
    """Maximum possible height and the unknown flag of every cell no pixel
    landed in (see the module docstring); rows shared among numba's threads."""
    ny, nx = count.shape
    for i in numba.prange(ny):
        for j in range(nx):
            if count[i, j] > 0:
                continue
            a = cell_a[i * nx + j]
            f_lo, t_lo = _column_f(depth, a, b, 0.0, depth_tol, noise_coeff)
            if f_lo < 0.0:                       # the belt point itself is seen free
                top[i, j] = 0.0
                continue
            # the first free point up the column, in steps of scan_dz: the
            # column's top may be out of view (pixels there read nothing), so
            # the top alone cannot tell a hidden column from a seen one
            lo = 0.0
            hi = -1.0
            z = 0.0
            while z < max_height:
                z = min(z + scan_dz, max_height)
                f, t = _column_f(depth, a, b, z, depth_tol, noise_coeff)
                if f < 0.0:
                    hi = z
                    f_hi = f
                    t_hi = t
                    break
                lo = z
                f_lo = f
                t_lo = t
            if hi < 0.0:                         # hidden (or out of view) to the top
                top[i, j] = max_height
                unknown[i, j] = True
                continue
            for _ in range(n_iter):
                mid = 0.5 * (lo + hi)
                f, t = _column_f(depth, a, b, mid, depth_tol, noise_coeff)
                if f >= 0.0:
                    lo = mid
                    f_lo = f
                    t_lo = t
                else:
                    hi = mid
                    f_hi = f
                    t_hi = t
            top[i, j] = hi
            if not (f_lo <= t_lo and -f_hi <= t_hi):
                unknown[i, j] = True


class HeightmapProjector:
    """Precomputed projection of one camera calibration onto one grid.

    calib: the camera-to-gantry map; grid: the heightmap grid; image_shape:
    (H, W) of the depth images. Per-cell homogeneous terms are cached (per
    pixel they are cheaper summed than read), so ``__call__`` costs one pass
    over the pixels plus a short scan and bisection over the cells no pixel
    landed in.
    """

    def __init__(self, calib: ProjectiveCalibration, grid: Grid, image_shape: tuple[int, int],
                 *, max_height: float = 0.6, depth_tol: float = 0.005,
                 noise_coeff: float = 1.4e-3, n_iter: int = 6,
                 scan_dz: float = 0.02) -> None:
        if len(image_shape) != 2 or min(image_shape) < 1:
            raise ValueError(f"image_shape must be (H, W), got {image_shape}")
        if not max_height > 0:
            raise ValueError(f"max_height must be > 0 m, got {max_height}")
        self.calib, self.grid = calib, grid
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.max_height = float(max_height)
        self.depth_tol, self.noise_coeff, self.n_iter = float(depth_tol), float(noise_coeff), n_iter
        if not scan_dz > 0:
            raise ValueError(f"scan_dz must be > 0 m, got {scan_dz}")
        self.scan_dz = float(scan_dz)
        self._m = np.ascontiguousarray(calib.matrix, dtype=np.float64)
        Mi = calib.inverse_matrix
        xs, ys = grid.centres()
        X, Y = np.meshgrid(xs, ys)
        xy = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size), np.ones(X.size)], axis=1)
        self._cell_a = np.ascontiguousarray(xy @ Mi.T)    # (ny*nx, 4): Minv [x y 0 1]
        self._b = np.ascontiguousarray(Mi[:, 2])          # times z

    def __call__(self, depth) -> tuple[np.ndarray, np.ndarray]:
        """depth (H, W): float metres, or uint16 millimetres; 0 or NaN = invalid.

        Returns (hm float32 (ny, nx) metres above the belt, unknown bool (ny, nx)).
        """
        d = np.asarray(depth)
        if d.shape != self.image_shape:
            raise ValueError(f"depth image must have shape {self.image_shape}, got {d.shape}")
        if d.dtype == np.uint16:
            d = d.astype(np.float32) * np.float32(0.001)
        elif d.dtype.kind == "f":
            d = np.ascontiguousarray(d, dtype=np.float32)
        else:
            raise ValueError(f"depth must be float metres or uint16 millimetres, got {d.dtype}")
        g = self.grid
        top = np.zeros(g.shape, np.float32)
        count = np.zeros(g.shape, np.int32)
        unknown = np.zeros(g.shape, np.bool_)
        parts = max(1, numba.get_num_threads())
        tops = np.zeros((parts, *g.shape), np.float32)
        counts = np.zeros((parts, *g.shape), np.int32)
        with section():
            _project_points(d, self._m, g.x0, g.y0, g.cell, g.ny, g.nx, self.max_height,
                            tops, counts, top, count)
            _fill_unsampled(d, self._cell_a, self._b, count, top, unknown, self.max_height,
                            self.depth_tol, self.noise_coeff, self.n_iter, self.scan_dz)
        return top, unknown


def heightmap(depth, calib: ProjectiveCalibration, grid: Grid, *, max_height: float = 0.6,
              **kw) -> tuple[np.ndarray, np.ndarray]:
    """One-off heightmap: (hm float32 (ny, nx) m, unknown bool (ny, nx)).

    Builds a HeightmapProjector each call (~tens of ms); keep a projector for
    repeated frames. See the module docstring for the unknown-cell rule.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {d.shape}")
    return HeightmapProjector(calib, grid, d.shape, max_height=max_height, **kw)(d)
