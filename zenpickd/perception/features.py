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
from zenpickd.perception.wavelets import forward_batch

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


@numba.njit(cache=True, nogil=True)
def _sample_strips(hm, unknown, x0, y0, cell, cx, cy, ca, sa, n_rows, n_cols, pixel, d,
                   row_lo, row_hi, out_h, out_u, out_hc, out_uc):  # pragma: no cover - compiled
    """Bilinear heights and nearest-cell unknown flags on rotated strips.

    hm (ny, nx) float64, unknown (ny, nx) uint8; strip s centred at
    (cx[s], cy[s]), rows along (ca[s], sa[s]), columns along (-sa[s], ca[s]).
    Writes out_h (S, n_rows, n_cols) float64 and out_u (same) uint8, and
    their means over column blocks of d (the last column repeated to fill),
    out_hc / out_uc (S, n_rows, ceil(n_cols / d)) float64. Only rows
    row_lo[s] <= r < row_hi[s] of strip s are written (those its
    candidates' slices use).
    """
    ny, nx = hm.shape
    rc = 0.5 * (n_rows - 1)
    kc = 0.5 * (n_cols - 1)
    nb = out_hc.shape[2]
    inv_d = 1.0 / d
    step = pixel / cell
    for s in range(cx.shape[0]):
        dj = -sa[s] * step            # cell-index change per slice column
        di = ca[s] * step
        for r in range(row_lo[s], row_hi[s]):
            along = (r - rc) * pixel
            fj0 = (cx[s] + along * ca[s] - x0) / cell - 0.5 - kc * dj
            fi0 = (cy[s] + along * sa[s] - y0) / cell - 0.5 - kc * di
            for k in range(n_cols):
                fj = fj0 + k * dj
                fi = fi0 + k * di
                # nearest cell for the unknown flag; outside the grid is unknown
                ni = int(fi + 0.5) if fi > -0.5 else -1
                nj = int(fj + 0.5) if fj > -0.5 else -1
                if ni < ny and nj < nx and ni >= 0 and nj >= 0:
                    out_u[s, r, k] = unknown[ni, nj]
                else:
                    out_u[s, r, k] = 1
                # bilinear, edge cells repeated outside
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
                out_h[s, r, k] = top + ti * (bot - top)
            for b in range(nb):
                acc_h = 0.0
                acc_u = 0.0
                for t in range(d):
                    k = min(b * d + t, n_cols - 1)
                    acc_h += out_h[s, r, k]
                    acc_u += out_u[s, r, k]
                out_hc[s, r, b] = acc_h * inv_d
                out_uc[s, r, b] = acc_u * inv_d


@numba.njit(cache=True, nogil=True)
def _cut_blocks(hc, strip, row0, z, d, n_out, out):  # pragma: no cover - compiled
    """Row-block means of each candidate's slice windows, minus z.

    hc (S, L, w); strip (N,); row0 (N, 3) strip row of each slice's row 0;
    z (N,); out (N, 3, n_out, w): mean over hc[strip, row0 + i d + t], t < d.
    """
    inv_d = 1.0 / d
    w = hc.shape[2]
    for n in range(strip.shape[0]):
        s = strip[n]
        for k in range(row0.shape[1]):
            for i in range(n_out):
                r = row0[n, k] + i * d
                for j in range(w):
                    acc = 0.0
                    for t in range(d):
                        acc += hc[s, r + t, j]
                    out[n, k, i, j] = acc * inv_d - z[n]


@numba.njit(cache=True, nogil=True)
def _magnitudes_into(h, out, col0, stride):  # pragma: no cover - compiled
    """out[n, col0 + k * stride + m] = |h[n, k, m]|, h (N, 3, M) as (N, 3, 2M) floats."""
    for n in range(h.shape[0]):
        for k in range(h.shape[1]):
            base = col0 + k * stride
            for m in range(h.shape[2] // 2):
                re = h[n, k, 2 * m]
                im = h[n, k, 2 * m + 1]
                out[n, base + m] = np.sqrt(re * re + im * im)


@dataclass
class _Strips:
    """Sampled strips and, per candidate, its strip and finger offset."""

    heights: np.ndarray    # (S, L, K) float64, raw heights (m)
    unknown: np.ndarray    # (S, L, K) uint8
    heights_c: np.ndarray  # (S, L, w) float64, heights averaged over column blocks
    unknown_c: np.ndarray  # (S, L, w) float64, unknown fraction over column blocks
    strip: np.ndarray      # (N,) int: strip of each candidate
    offset: np.ndarray     # (N,) int: finger offset o (px)
    margin: int            # o_max: strip row of slice row 0 at o = 0 is margin
    z: np.ndarray          # (N,) handle heights (m)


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
    offset = np.rint(0.5 * gap / cfg.pixel).astype(np.int64)
    offset = np.maximum(offset, 0)
    margin = int(offset.max()) if n else 0
    if n:
        base, strip = np.unique(
            np.stack([handles.x, handles.y, handles.angle], axis=1), axis=0, return_inverse=True
        )
        strip = strip.reshape(-1)
    else:
        base, strip = np.zeros((0, 3)), np.zeros(0, np.int64)
    n_rows = cfg.slice_rows + 2 * margin
    heights = np.empty((len(base), n_rows, cfg.slice_cols))
    flags = np.empty((len(base), n_rows, cfg.slice_cols), np.uint8)
    w = cfg.small_shape[1]
    heights_c = np.empty((len(base), n_rows, w))
    flags_c = np.empty((len(base), n_rows, w))
    # per strip only the rows its candidates' windows reach
    o_max = np.zeros(len(base), np.int64)
    np.maximum.at(o_max, strip, offset)
    row_lo = margin - o_max
    row_hi = margin + o_max + cfg.slice_rows
    _sample_strips(hm, unk, grid.x0, grid.y0, grid.cell,
                   np.ascontiguousarray(base[:, 0]), np.ascontiguousarray(base[:, 1]),
                   np.cos(base[:, 2]), np.sin(base[:, 2]),
                   n_rows, cfg.slice_cols, cfg.pixel, cfg.downsample, row_lo, row_hi,
                   heights, flags, heights_c, flags_c)
    return _Strips(heights, flags, heights_c, flags_c, strip, offset, margin, handles.z.copy())


def _window_rows(st: _Strips, cfg: FeatureConfig, i) -> np.ndarray:
    """Strip row of slice row 0 for candidates i, (len(i), 3): left, centre, right."""
    o = st.offset[i]
    return st.margin + np.stack([-o, 0 * o, o], axis=-1)


class CandidateSlices:
    """Raw slices of the candidates, cut from the strips on demand.

    ``slices[i]`` is candidate i's (3, slice_rows, slice_cols) float32 heights
    minus its handle height (what ``extract_slices`` gives for it);
    ``unknown(i)`` its (3, rows, cols) uint8 unknown flags.
    """

    def __init__(self, strips: _Strips, cfg: FeatureConfig) -> None:
        self._st, self._cfg = strips, cfg

    def __len__(self) -> int:
        return int(self._st.strip.shape[0])

    def _cut(self, arr: np.ndarray, i: int) -> np.ndarray:
        st, R = self._st, self._cfg.slice_rows
        r0 = _window_rows(st, self._cfg, np.array([i]))[0]
        return np.stack([arr[st.strip[i], r:r + R] for r in r0])

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"candidate {i} out of range for {len(self)} candidates")
        i %= len(self)
        return (self._cut(self._st.heights, i) - self._st.z[i]).astype(np.float32)

    def unknown(self, i: int) -> np.ndarray:
        return self._cut(self._st.unknown, int(i) % len(self))

    def all(self) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate's (heights, unknown), (N, 3, R, K) float32 / uint8."""
        st, R = self._st, self._cfg.slice_rows
        rows = _window_rows(st, self._cfg, np.arange(len(self)))[..., None] + np.arange(R)
        idx = (st.strip[:, None, None], rows)
        h = (st.heights[idx] - st.z[:, None, None, None]).astype(np.float32)
        return h, st.unknown[idx]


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


def _assemble(small: np.ndarray, small_unknown: np.ndarray | None, handles: Handles,
              cfg: FeatureConfig) -> np.ndarray:
    """(N, 3, h, w) block-averaged slices (minus z) -> (N, F) float32."""
    n = small.shape[0]
    out = np.empty((n, feature_length(cfg)), np.float32)
    if n == 0:
        return out
    lo, hi = forward_batch(small.reshape(n * N_SLICES, *small.shape[2:]),
                           cfg.nlevels, cfg.biort, cfg.qshift)
    per_slice, _ = _layout(cfg)
    img = out[:, : N_SLICES * per_slice].reshape(n, N_SLICES, per_slice)
    at = 0
    for h in hi:
        m = h[0].size
        _magnitudes_into(h.view(np.float64).reshape(n, N_SLICES, 2 * m), out, at, per_slice)
        at += m
    img[:, :, at:] = lo.reshape(n, N_SLICES, -1)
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
    return _assemble(small, small_u, handles, cfg)


def compute_features(hm, unknown, grid: Grid, handles: Handles,
                     cfg: FeatureConfig = FeatureConfig()
                     ) -> tuple[np.ndarray, CandidateSlices]:
    """Features straight from the heightmap (the fast path the planner uses).

    Same as ``featurize(*extract_slices(...))`` up to float32 rounding of the
    raw slices, but block-averages each strip's columns once for all the
    candidates cut from it. Returns (features (N, F) float32, the candidates'
    raw slices, cut on demand).
    """
    st = _strips(hm, unknown, grid, handles, cfg)
    n, d = len(handles), cfg.downsample
    cs = CandidateSlices(st, cfg)
    if n == 0:
        return np.empty((0, feature_length(cfg)), np.float32), cs
    row0 = np.ascontiguousarray(_window_rows(st, cfg, np.arange(n)))
    h, w = cfg.small_shape
    small = np.empty((n, N_SLICES, h, w))
    _cut_blocks(st.heights_c, st.strip, row0, st.z, d, h, small)
    small_u = None
    if cfg.use_unknown:
        small_u = np.empty((n, N_SLICES, h, w))
        _cut_blocks(st.unknown_c, st.strip, row0, np.zeros(n), d, h, small_u)
    return _assemble(small, small_u, handles, cfg), cs
