"""Stage-2 features of candidate handles: heightmap slices -> DTCWT -> vector.

Geometry (see docs/perception.md for the sketch). A handle at centre c,
angle a (closing direction u = (cos a, sin a), across it v = (-sin a, cos a)),
opening w (the gap between the fingers' inner faces) and extra opening e
puts its fingers' centres down at c -/+ (w + e + t)/2 u, t the finger
thickness: the *left* finger at minus, the *right* at plus. Three
slices of ``slice_rows`` x ``slice_cols`` pixels of ``pixel`` metres (80 x 39
at 5 mm = 40 x 19.5 cm) are sampled from the heightmap, all oriented the
same way: slice row r runs along +u, column k along +v, and pixel (r, k) of
slice s in (left, centre, right) lies at

    c + ((r - (R-1)/2) + (s - 1) * o) * pixel * u + (k - (K-1)/2) * pixel * v,

with o = round((w + e + t) / (2 pixel)) the finger offset in whole pixels (the
finger positions are quantised to half a pixel, 2.5 mm, so the three slices
of a handle and of all its extra openings are windows of one strip along u).
Heights are bilinear in the heightmap (edge cells repeated outside the grid)
minus the handle height z; the unknown mask is sampled at the nearest cell
and is 1 outside the grid.

Features per candidate (``schema_version(cfg)`` names the layout): each
slice is block-averaged by ``downsample`` (the columns padded by repeating
the last one), transformed by the DTCWT (``nlevels``), and contributes
|highpass| of every level (row-major, (h_l, w_l, 6)) then the lowpass; after
the three slices come, if ``use_unknown``, the three block-averaged unknown
fractions; last come opening, extra opening and height z (m).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from zenpickd.perception.grid import Grid
from zenpickd.perception.handles_types import Handles
from zenpickd.perception.parallel import section
from zenpickd.perception.wavelets import forward_batch, forward_magnitudes

__all__ = [
    "FEATURE_SCHEMA_VERSION",
    "SCHEMAS",
    "CandidateSlices",
    "FeatureConfig",
    "compute_features",
    "extract_slices",
    "feature_length",
    "featurize",
    "schema_config",
    "schema_version",
]

FEATURE_SCHEMA_VERSION: int = 1
"""The default layout's version (``schema_version(FeatureConfig())``)."""

#: The fields of FeatureConfig that shape the vector (finger_thickness only
#: moves where the finger slices are cut; it is the gripper's, not the layout's).
LAYOUT_FIELDS = ("slice_rows", "slice_cols", "pixel", "downsample", "nlevels", "biort",
                 "qshift", "use_unknown")

#: Every feature layout a model or a stored attempt can have, by version: the
#: values of LAYOUT_FIELDS that differ from FeatureConfig's defaults. A new
#: layout gets a new number here; a number never changes its meaning.
SCHEMAS: dict[int, dict] = {
    1: {},                       # 1353 values: 3 slices x 450, then opening, extra, z
    2: {"use_unknown": True},    # 1953 values: schema 1 with 3 x 200 unknown fractions
}

N_SLICES = 3    # left finger, centre, right finger


@dataclass(frozen=True)
class FeatureConfig:
    """How features are made.

    slice_rows: slice pixels along the closing direction (80).
    slice_cols: slice pixels across it (39).
    pixel: slice pixel size (m), 5 mm = the heightmap cell.
    downsample: block size of the averaging before the DTCWT (slice_rows must
        be a multiple; the columns are padded up to one).
    nlevels, biort, qshift: the DTCWT.
    use_unknown: append the unknown-mask fractions (the fix for shadows).
    finger_thickness: finger extent along the closing direction (m), for the
        finger slices' centres (the planner sets the gripper model's).
    """

    slice_rows: int = 80
    slice_cols: int = 39
    pixel: float = 0.005
    downsample: int = 4
    nlevels: int = 3
    biort: str = "near_sym_a"
    qshift: str = "qshift_a"
    use_unknown: bool = False
    finger_thickness: float = 0.025

    def __post_init__(self) -> None:
        if self.slice_rows < 1 or self.slice_cols < 1:
            raise ValueError(
                f"slice size must be >= 1 px, got {self.slice_rows} x {self.slice_cols}"
            )
        if not self.pixel > 0:
            raise ValueError(f"pixel must be > 0 m, got {self.pixel}")
        if self.downsample < 1 or self.slice_rows % self.downsample:
            raise ValueError(
                f"downsample must be >= 1 and divide slice_rows={self.slice_rows}, "
                f"got {self.downsample}"
            )
        if self.nlevels < 0:
            raise ValueError(f"nlevels must be >= 0, got {self.nlevels}")

    @property
    def small_shape(self) -> tuple[int, int]:
        """(rows, cols) of a slice after block averaging."""
        d = self.downsample
        return self.slice_rows // d, -(-self.slice_cols // d)


def _layout_key(cfg: FeatureConfig) -> dict:
    base = FeatureConfig()
    return {f: getattr(cfg, f) for f in LAYOUT_FIELDS if getattr(cfg, f) != getattr(base, f)}


def schema_version(cfg: FeatureConfig = FeatureConfig()) -> int:
    """The version that names ``cfg``'s layout (``SCHEMAS``); ValueError for a
    layout without one (give it a number in SCHEMAS first)."""
    key = _layout_key(cfg)
    for v, fields in SCHEMAS.items():
        if fields == key:
            return v
    raise ValueError(f"feature layout {key} has no schema version: add it to "
                     "zenpickd.perception.features.SCHEMAS")


def schema_config(version: int) -> FeatureConfig:
    """The FeatureConfig of schema ``version``; ValueError if unknown."""
    if version not in SCHEMAS:
        raise ValueError(f"feature schema {version} unknown; known: {sorted(SCHEMAS)}")
    return FeatureConfig(**SCHEMAS[version])


@lru_cache(maxsize=16)
def _layout(cfg: FeatureConfig) -> tuple[int, int]:
    """(image features per slice, unknown features per slice)."""
    lo, hi = forward_batch(np.zeros((1, *cfg.small_shape)), cfg.nlevels, cfg.biort, cfg.qshift)
    per_slice = lo[0].size + sum(h[0].size for h in hi)
    unk = cfg.small_shape[0] * cfg.small_shape[1] if cfg.use_unknown else 0
    return per_slice, unk


def feature_length(cfg: FeatureConfig = FeatureConfig()) -> int:
    """Length F of one feature vector under ``cfg``."""
    per_slice, unk = _layout(cfg)
    return N_SLICES * (per_slice + unk) + 3


# ----------------------------------------------------------------------------
# Sampling: one strip along u per distinct (x, y, angle)
# ----------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _strip_row(x0, y0, cell, cx, cy, ca, sa, rc, kc, pixel, r):
    """Fractional heightmap (row, col) of strip pixel (r, 0), and their change
    per column: pixel (r, k) lies at (fi0 + k di, fj0 + k dj)."""
    step = pixel / cell
    dj = -sa * step                # cell-index change per slice column
    di = ca * step
    along = (r - rc) * pixel
    fj0 = (cx + along * ca - x0) / cell - 0.5 - kc * dj
    fi0 = (cy + along * sa - y0) / cell - 0.5 - kc * di
    return fi0, fj0, di, dj


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear(hm, fi, fj):
    """Bilinear height at fractional (row, col), edge cells repeated outside."""
    ny, nx = hm.shape
    fi = min(max(fi, 0.0), ny - 1.0)
    fj = min(max(fj, 0.0), nx - 1.0)
    i0 = int(fi)
    j0 = int(fj)
    i1 = min(i0 + 1, ny - 1)
    j1 = min(j0 + 1, nx - 1)
    ti = fi - i0
    tj = fj - j0
    top = hm[i0, j0] + tj * (hm[i0, j1] - hm[i0, j0])
    bot = hm[i1, j0] + tj * (hm[i1, j1] - hm[i1, j0])
    return top + ti * (bot - top)


@numba.njit(cache=True, nogil=True, inline="always")
def _nearest_flag(unknown, fi, fj):
    """Unknown flag of the nearest cell; 1 outside the grid."""
    ny, nx = unknown.shape
    ni = int(fi + 0.5) if fi > -0.5 else -1
    nj = int(fj + 0.5) if fj > -0.5 else -1
    if ni < ny and nj < nx and ni >= 0 and nj >= 0:
        return unknown[ni, nj]
    return 1


@numba.njit(cache=True, nogil=True)
def _sample_raw(hm, unknown, x0, y0, cell, cx, cy, ca, sa, n_rows, n_cols, pixel,
                row_lo, row_hi, out_h, out_u):  # pragma: no cover - compiled
    """Raw strips: bilinear heights out_h (S, n_rows, n_cols) float64 and
    nearest-cell unknown flags out_u (same) uint8 of strip s centred at
    (cx[s], cy[s]), rows along (ca[s], sa[s]), columns along (-sa[s], ca[s]).
    Only rows row_lo[s] <= r < row_hi[s] of strip s are written."""
    rc = 0.5 * (n_rows - 1)
    kc = 0.5 * (n_cols - 1)
    for s in range(cx.shape[0]):
        for r in range(row_lo[s], row_hi[s]):
            fi0, fj0, di, dj = _strip_row(x0, y0, cell, cx[s], cy[s], ca[s], sa[s], rc, kc,
                                          pixel, r)
            for k in range(n_cols):
                fi = fi0 + k * di
                fj = fj0 + k * dj
                out_u[s, r, k] = _nearest_flag(unknown, fi, fj)
                out_h[s, r, k] = _bilinear(hm, fi, fj)


@numba.njit(cache=True, nogil=True, parallel=True)
def _sample_blocks(hm, unknown, x0, y0, cell, cx, cy, ca, sa, n_rows, n_cols, pixel, d,
                   row_lo, row_hi, want_unknown, out_hc, out_uc, out_sh,
                   out_su):  # pragma: no cover - compiled
    """Strips averaged over column blocks of d (the last column repeated to
    fill): out_hc (S, n_rows, ceil(n_cols / d)) float64 heights and, if
    want_unknown, out_uc the unknown fractions; the same samples as
    ``_sample_raw``, summed in the same order, without storing them. Then,
    while the strip is in cache, their sums over d rows (``_strip_sums``) into
    out_sh / out_su. Strips are shared among numba's threads."""
    ny, nx = hm.shape
    rc = 0.5 * (n_rows - 1)
    kc = 0.5 * (n_cols - 1)
    nb = out_hc.shape[2]
    inv_d = 1.0 / d
    for s in numba.prange(cx.shape[0]):
        row_h = np.empty(n_cols)
        row_u = np.empty(n_cols)
        for r in range(row_lo[s], row_hi[s]):
            fi0, fj0, di, dj = _strip_row(x0, y0, cell, cx[s], cy[s], ca[s], sa[s], rc, kc,
                                          pixel, r)
            fi1 = fi0 + (n_cols - 1) * di
            fj1 = fj0 + (n_cols - 1) * dj
            if (min(fi0, fi1) >= 0.0 and max(fi0, fi1) < ny - 1.0 and min(fj0, fj1) >= 0.0
                    and max(fj0, fj1) < nx - 1.0):
                # the whole row lies inside: no clamping (the same arithmetic)
                for k in range(n_cols):
                    fi = fi0 + k * di
                    fj = fj0 + k * dj
                    i0 = int(fi)
                    j0 = int(fj)
                    ti = fi - i0
                    tj = fj - j0
                    a = hm[i0, j0]
                    top = a + tj * (hm[i0, j0 + 1] - a)
                    c = hm[i0 + 1, j0]
                    bot = c + tj * (hm[i0 + 1, j0 + 1] - c)
                    row_h[k] = top + ti * (bot - top)
            else:
                for k in range(n_cols):
                    row_h[k] = _bilinear(hm, fi0 + k * di, fj0 + k * dj)
            if want_unknown:
                for k in range(n_cols):
                    row_u[k] = _nearest_flag(unknown, fi0 + k * di, fj0 + k * dj)
            for b in range(nb):
                acc_h = 0.0
                acc_u = 0.0
                for t in range(d):
                    k = min(b * d + t, n_cols - 1)
                    acc_h += row_h[k]
                    if want_unknown:
                        acc_u += row_u[k]
                out_hc[s, r, b] = acc_h * inv_d
                if want_unknown:
                    out_uc[s, r, b] = acc_u * inv_d
        _strip_sums(out_hc, s, d, row_lo[s], row_hi[s], out_sh)
        if want_unknown:
            _strip_sums(out_uc, s, d, row_lo[s], row_hi[s], out_su)


@numba.njit(cache=True, nogil=True)
def _strip_sums(hc, s, d, lo, hi, out):  # pragma: no cover - compiled
    """out[s, r, j] = hc[s, r, j] + ... + hc[s, r + d - 1, j] (in that order) for
    lo <= r <= hi - d: every row block a window of strip s can start at."""
    w = hc.shape[2]
    for r in range(lo, hi - d + 1):
        for j in range(w):
            acc = 0.0
            for t in range(d):
                acc += hc[s, r + t, j]
            out[s, r, j] = acc


@numba.njit(cache=True, nogil=True)
def _cut_blocks(sums, strip, row0, z, d, n_out, out):  # pragma: no cover - compiled
    """Row-block means of slice windows, minus z: out[m, i, j] =
    sums[strip[m], row0[m] + i d, j] / d - z[m] (``_Strips.blocks``); strip,
    row0, z (M,); out (M, n_out, w)."""
    inv_d = 1.0 / d
    w = sums.shape[2]
    for m in range(strip.shape[0]):
        s = strip[m]
        for i in range(n_out):
            r = row0[m] + i * d
            for j in range(w):
                out[m, i, j] = sums[s, r, j] * inv_d - z[m]


def _groups(*keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of the columns ``keys`` (each (N,), compared exactly):
    (index of each group's first row (G,), group of each row (N,))."""
    order = np.lexsort(keys[::-1])
    new = np.ones(order.size, bool)
    if order.size:
        new[1:] = np.any(np.stack([k[order][1:] != k[order][:-1] for k in keys]), axis=0)
    group_sorted = np.cumsum(new) - 1
    which = np.empty(order.size, np.int64)
    which[order] = group_sorted
    return order[new], which


@numba.njit(cache=True, nogil=True)
def _scatter_rows(src, idx, out, width):  # pragma: no cover - compiled
    """out[n, k * width + f] = src[idx[n, k], f]: each candidate's slices from
    the transformed distinct images."""
    for n in range(idx.shape[0]):
        for k in range(idx.shape[1]):
            u = idx[n, k]
            base = k * width
            for f in range(width):
                out[n, base + f] = src[u, f]


@dataclass
class _Strips:
    """Where the candidates' strips lie; their samples come on demand.

    hm (ny, nx) float64 and unknown (ny, nx) uint8: the inputs; base (S, 3):
    (x, y, angle) of each distinct strip; strip (N,): each candidate's strip;
    offset (N,): its finger offset o (px); margin: o_max (the strip row of
    slice row 0 at o = 0); z (N,): handle heights (m).
    """

    hm: np.ndarray
    unknown: np.ndarray
    grid: Grid
    base: np.ndarray
    strip: np.ndarray
    offset: np.ndarray
    margin: int
    z: np.ndarray

    def rows(self, cfg: FeatureConfig, strips: np.ndarray, i=None) -> tuple[np.ndarray, ...]:
        """(row_lo, row_hi) per strip: the rows the windows of its candidates
        (all, or those in ``i``) reach."""
        o_max = np.zeros(len(self.base), np.int64)
        sel = np.arange(len(self.strip)) if i is None else np.asarray(i)
        np.maximum.at(o_max, self.strip[sel], self.offset[sel])
        o_max = o_max[strips]
        return self.margin - o_max, self.margin + o_max + cfg.slice_rows

    def sample(self, cfg: FeatureConfig, strips: np.ndarray, i=None):
        """Raw (heights (s, L, K) float64, flags (s, L, K) uint8) of strips."""
        g, b = self.grid, self.base[strips]
        n_rows = cfg.slice_rows + 2 * self.margin
        heights = np.zeros((len(b), n_rows, cfg.slice_cols))
        flags = np.ones((len(b), n_rows, cfg.slice_cols), np.uint8)
        lo, hi = self.rows(cfg, strips, i)
        _sample_raw(self.hm, self.unknown, g.x0, g.y0, g.cell, np.ascontiguousarray(b[:, 0]),
                    np.ascontiguousarray(b[:, 1]), np.cos(b[:, 2]), np.sin(b[:, 2]), n_rows,
                    cfg.slice_cols, cfg.pixel, lo, hi, heights, flags)
        return heights, flags

    def blocks(self, cfg: FeatureConfig, want_unknown: bool):
        """Sums over ``downsample`` rows of the column-block means, (heights
        (S, L, w), unknown fractions or None): block r of a window starting
        at strip row r0 + i d is sums[:, r0 + i d] / d."""
        g, b = self.grid, self.base
        n_rows = cfg.slice_rows + 2 * self.margin
        w = cfg.small_shape[1]
        shape = (len(b), n_rows, w)
        hc, sh = np.empty(shape), np.empty(shape)
        uc, su = (np.empty(shape), np.empty(shape)) if want_unknown else (
            np.empty((1, 1, 1)), np.empty((1, 1, 1)))
        lo, hi = self.rows(cfg, np.arange(len(b)))
        with section():
            _sample_blocks(self.hm, self.unknown, g.x0, g.y0, g.cell,
                           np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1]),
                           np.cos(b[:, 2]), np.sin(b[:, 2]), n_rows, cfg.slice_cols,
                           cfg.pixel, cfg.downsample, lo, hi, want_unknown, hc, uc, sh, su)
        return sh, (su if want_unknown else None)

    def window_rows(self, i) -> np.ndarray:
        """Strip row of slice row 0 for candidates i, (len(i), 3): left, centre, right."""
        o = self.offset[i]
        return self.margin + np.stack([-o, 0 * o, o], axis=-1)


def _check_inputs(hm, unknown, grid: Grid, handles: Handles) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a Grid, got {type(grid).__name__}")
    if not isinstance(handles, Handles):
        raise TypeError(f"handles must be Handles, got {type(handles).__name__}")
    hm = np.asarray(hm)
    if hm.shape != grid.shape:
        raise ValueError(f"heightmap must have the grid's shape {grid.shape}, got {hm.shape}")
    if unknown is None:
        unk = np.zeros(grid.shape, np.uint8)
    else:
        unk = np.asarray(unknown)
        if unk.shape != grid.shape:
            raise ValueError(f"unknown mask must have shape {grid.shape}, got {unk.shape}")
        unk = np.ascontiguousarray(unk, dtype=np.uint8)
    return np.ascontiguousarray(hm, dtype=np.float64), unk


def _strips(hm, unknown, grid: Grid, handles: Handles, cfg: FeatureConfig) -> _Strips:
    hm, unk = _check_inputs(hm, unknown, grid, handles)
    n = len(handles)
    gap = handles.opening + handles.extra + cfg.finger_thickness
    offset = np.maximum(np.rint(0.5 * gap / cfg.pixel).astype(np.int64), 0)
    margin = int(offset.max()) if n else 0
    first, strip = _groups(handles.x, handles.y, handles.angle)
    base = np.stack([handles.x[first], handles.y[first], handles.angle[first]], axis=1)
    return _Strips(hm, unk, grid, base, strip, offset, margin, handles.z.copy())


class CandidateSlices:
    """Raw slices of the candidates, sampled on demand.

    ``slices[i]`` is candidate i's (3, slice_rows, slice_cols) float32 heights
    minus its handle height (what ``extract_slices`` gives for it);
    ``unknown(i)`` its (3, rows, cols) uint8 unknown flags.
    """

    def __init__(self, strips: _Strips, cfg: FeatureConfig) -> None:
        self._st, self._cfg = strips, cfg

    def __len__(self) -> int:
        return int(self._st.strip.shape[0])

    def _one(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"candidate {i} out of range for {len(self)} candidates")
        i %= len(self)
        st, R = self._st, self._cfg.slice_rows
        h, u = st.sample(self._cfg, st.strip[[i]], [i])
        r0 = st.window_rows(np.array([i]))[0]
        return (np.stack([h[0, r:r + R] for r in r0]) - st.z[i]).astype(np.float32), \
            np.stack([u[0, r:r + R] for r in r0])

    def __getitem__(self, i: int) -> np.ndarray:
        return self._one(i)[0]

    def unknown(self, i: int) -> np.ndarray:
        return self._one(i)[1]

    def all(self) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate's (heights, unknown), (N, 3, R, K) float32 / uint8."""
        st, R = self._st, self._cfg.slice_rows
        heights, flags = st.sample(self._cfg, np.arange(len(st.base)))
        rows = st.window_rows(np.arange(len(self)))[..., None] + np.arange(R)
        idx = (st.strip[:, None, None], rows)
        h = (heights[idx] - st.z[:, None, None, None]).astype(np.float32)
        return h, flags[idx]


def extract_slices(hm, unknown, grid: Grid, handles: Handles,
                   cfg: FeatureConfig = FeatureConfig()):
    """Slices at the left finger, centre and right finger of each handle.

    hm: (ny, nx) heightmap (m); unknown: (ny, nx) bool mask or None;
    handles: N candidates. Returns (slices (N, 3, slice_rows, slice_cols)
    float32, heights minus the handle's z (m); unknown_slices, same shape,
    uint8, or None unless cfg.use_unknown). Geometry: the module docstring.
    """
    st = _strips(hm, unknown, grid, handles, cfg)
    h, u = CandidateSlices(st, cfg).all()
    return h, (u if cfg.use_unknown else None)


# ----------------------------------------------------------------------------
# Features
# ----------------------------------------------------------------------------


def _block_cols(a: np.ndarray, d: int) -> np.ndarray:
    """Mean over column blocks of d (last column repeated to fill), (..., ceil(K/d))."""
    k = a.shape[-1]
    kp = -(-k // d) * d
    if kp != k:
        a = np.concatenate([a, np.repeat(a[..., -1:], kp - k, axis=-1)], axis=-1)
    return a.reshape(*a.shape[:-1], kp // d, d).mean(axis=-1)


def _block_rows(a: np.ndarray, d: int) -> np.ndarray:
    """Mean over row blocks of d along axis -2."""
    r, k = a.shape[-2:]
    return a.reshape(*a.shape[:-2], r // d, d, k).mean(axis=-2)


def _assemble(images: np.ndarray, which: np.ndarray, small_unknown: np.ndarray | None,
              handles: Handles, cfg: FeatureConfig) -> np.ndarray:
    """Feature rows (N, F) float32 from distinct block-averaged slices.

    images (U, h, w): the distinct slices (minus z); which (N, 3): the image
    of each candidate's left, centre and right slice; small_unknown (N, 3,
    h, w) or None.
    """
    n = which.shape[0]
    out = np.empty((n, feature_length(cfg)), np.float32)
    if n == 0:
        return out
    per_slice, _ = _layout(cfg)
    mags = forward_magnitudes(images, cfg.nlevels, cfg.biort, cfg.qshift,
                              out=np.empty((images.shape[0], per_slice), np.float32))
    _scatter_rows(mags, np.ascontiguousarray(which, np.int64), out, per_slice)
    at = N_SLICES * per_slice
    if cfg.use_unknown:
        u = small_unknown.reshape(n, -1)
        out[:, at: at + u.shape[1]] = u
        at += u.shape[1]
    out[:, at] = handles.opening
    out[:, at + 1] = handles.extra
    out[:, at + 2] = handles.z
    return out


def featurize(slices, handles: Handles, cfg: FeatureConfig = FeatureConfig(),
              unknown_slices=None) -> np.ndarray:
    """Feature vectors from raw slices (e.g. stored ones, to re-featurize).

    slices: (N, 3, slice_rows, slice_cols) heights minus z (m);
    handles: the N handles (opening, extra, z are features);
    unknown_slices: (N, 3, rows, cols) 0/1, required if cfg.use_unknown.
    Returns (N, feature_length(cfg)) float32; layout in the module docstring.
    """
    s = np.asarray(slices, dtype=np.float64)
    want = (N_SLICES, cfg.slice_rows, cfg.slice_cols)
    if s.ndim != 4 or s.shape[1:] != want:
        raise ValueError(f"slices must be (N, {', '.join(map(str, want))}), got {s.shape}")
    if not isinstance(handles, Handles) or len(handles) != s.shape[0]:
        raise ValueError(f"handles must be Handles with {s.shape[0]} rows, one per slice set")
    d = cfg.downsample
    small = _block_rows(_block_cols(s, d), d)
    small_u = None
    if cfg.use_unknown:
        if unknown_slices is None:
            raise ValueError("cfg.use_unknown is set: unknown_slices are required")
        u = np.asarray(unknown_slices, dtype=np.float64)
        if u.shape != s.shape:
            raise ValueError(f"unknown_slices must have shape {s.shape}, got {u.shape}")
        small_u = _block_rows(_block_cols(u, d), d)
    n = s.shape[0]
    which = np.arange(n * N_SLICES).reshape(n, N_SLICES)
    return _assemble(small.reshape(n * N_SLICES, *small.shape[2:]), which, small_u, handles,
                     cfg)


def compute_features(hm, unknown, grid: Grid, handles: Handles,
                     cfg: FeatureConfig = FeatureConfig()
                     ) -> tuple[np.ndarray, CandidateSlices]:
    """Features straight from the heightmap (the fast path the planner uses).

    Same as ``featurize(*extract_slices(...))`` up to float32 rounding of the
    raw slices, but samples each strip once for all the candidates cut from
    it, averaged over column blocks as it goes (raw slices are sampled only
    when asked for, ``CandidateSlices``), and transforms each distinct slice
    once: the centre slice of a handle is the same for all its extra
    openings. Returns (features (N, F) float32, the candidates' raw slices).
    """
    st = _strips(hm, unknown, grid, handles, cfg)
    n, d = len(handles), cfg.downsample
    cs = CandidateSlices(st, cfg)
    if n == 0:
        return np.empty((0, feature_length(cfg)), np.float32), cs
    sums, usums = st.blocks(cfg, cfg.use_unknown)
    row0 = np.ascontiguousarray(st.window_rows(np.arange(n)).reshape(-1))     # (3n,)
    h, w = cfg.small_shape
    # distinct (strip, first row, z): one image each
    strip3 = np.repeat(st.strip, N_SLICES)
    z3 = np.repeat(st.z, N_SLICES)
    first, which = _groups(strip3, row0, z3)
    images = np.empty((len(first), h, w))
    _cut_blocks(sums, strip3[first], row0[first], z3[first], d, h, images)
    small_u = None
    if cfg.use_unknown:
        small_u = np.empty((n * N_SLICES, h, w))
        _cut_blocks(usums, strip3, row0, np.zeros(n * N_SLICES), d, h, small_u)
    return _assemble(images, which.reshape(n, N_SLICES), small_u, handles, cfg), cs
