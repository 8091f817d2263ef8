"""Batched 2-D dual-tree complex wavelet transform (DTCWT).

``forward_batch`` transforms a whole stack of equal-sized images at once and
returns what ``dtcwt.Transform2d(biort, qshift).forward(image, nlevels)``
returns for each image (``.lowpass``, ``.highpasses``), to rounding error.

How: every step of the transform along one image axis (the odd-size
extension, the level-1 biorthogonal filters, the level >= 2 extension to a
multiple of 4 and the decimating q-shift filters, all with symmetric
extension repeating the end samples) is linear in the samples along that
axis, and the 2-D transform is separable. So for one image shape each
subband is ``A @ X @ B.T`` with small matrices ``A`` (rows) and ``B``
(columns) composed once per (shape, nlevels, wavelets) and cached. A batch is
then a few large matrix products over the whole (N, H, W) stack, with no
Python loop over images; the final quad-to-complex step is the same
arithmetic as the reference's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from zenpickd.perception.parallel import section

__all__ = ["forward_batch"]


# ----------------------------------------------------------------------------
# 1-D operators as matrices (rows: output samples, columns: input samples)
# ----------------------------------------------------------------------------


def _reflect(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices ``idx`` folded into [0, n) by half-sample symmetric extension.

    ..., 1, 0 | 0, 1, ..., n-1 | n-1, n-2, ...  (end samples repeated, period 2n).
    """
    u = np.mod(idx, 2 * n)
    return np.where(u >= n, 2 * n - 1 - u, u)


def _odd_extend(n: int) -> np.ndarray:
    """(n + n % 2, n): append a copy of the last sample when n is odd."""
    rows = np.arange(n + n % 2).clip(max=n - 1)
    return np.eye(n)[rows]


def _quad_extend(n: int) -> np.ndarray:
    """(n or n + 2, n): repeat the first and last sample when n % 4 != 0."""
    if n % 4 == 0:
        return np.eye(n)
    rows = np.concatenate([[0], np.arange(n), [n - 1]])
    return np.eye(n)[rows]


def _filter_matrix(n: int, h: np.ndarray) -> np.ndarray:
    """Undecimated filtering by ``h`` (odd length m) with symmetric extension.

    Output sample i is sum_k h[k] x[i + m - 1 - k] of the signal extended by
    floor(m/2) samples each side: the 'valid' part of the convolution, so an
    odd-length filter keeps the length n and is centred on each sample.
    """
    m = h.shape[0]
    m2 = m // 2
    ext = _reflect(np.arange(-m2, n + m2), n)
    n_out = n + 2 * m2 - m + 1
    out = np.zeros((n_out, n))
    i = np.arange(n_out)
    for k in range(m):
        np.add.at(out, (i, ext[i + m - 1 - k]), h[k])
    return out


def _decimating_matrix(n: int, ha: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """Two-tree decimating q-shift filtering of a length-n signal (n % 4 == 0).

    The signal is extended by m samples each side (m = len(ha), even). The
    output has n/2 samples: tree a (filter ``ha``) on one phase and tree b
    (``hb``) on the other, interleaved; which tree takes the even outputs
    depends on the sign of sum(ha * hb). Each output sample sums the even
    taps of its filter over one input phase and the odd taps over the phase
    two samples earlier.
    """
    m = ha.shape[0]
    mh = m // 2
    ext = _reflect(np.arange(-m, n + m), n)
    t = np.arange(5, n + 2 * m - 2, 4)        # 1-based phase anchors, step 4
    q = len(t) - mh + 1                      # = n / 4 outputs per tree
    out = np.zeros((n // 2, n))
    a_rows = np.arange(q) * 2
    b_rows = a_rows + 1
    if np.sum(ha * hb) <= 0:
        a_rows, b_rows = b_rows, a_rows
    i = np.arange(q)
    for k in range(mh):
        tk = t[i + mh - 1 - k]
        np.add.at(out, (a_rows, ext[tk - 1]), ha[2 * k])
        np.add.at(out, (a_rows, ext[tk - 3]), ha[2 * k + 1])
        np.add.at(out, (b_rows, ext[tk]), hb[2 * k])
        np.add.at(out, (b_rows, ext[tk - 2]), hb[2 * k + 1])
    return out


# ----------------------------------------------------------------------------
# Per-shape plan
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _AxisPlan:
    """Composite matrices along one axis, index l = level - 1.

    lo[l]: the lowpass after level l+1; hi[l]: the highpass band of level l+1;
    bp[l]: the diagonal-band filter of level l+1 (is hi[l] unless the wavelet
    has a separate band-pass filter); base: the odd-size extension alone.
    """

    base: np.ndarray
    lo: tuple[np.ndarray, ...]
    hi: tuple[np.ndarray, ...]
    bp: tuple[np.ndarray, ...]


def _column(v) -> np.ndarray:
    return np.asarray(v, dtype=np.float64).reshape(-1)


def _axis_plan(n: int, nlevels: int, biort: tuple, qshift: tuple) -> _AxisPlan:
    base = _odd_extend(n)
    lo: list[np.ndarray] = []
    hi: list[np.ndarray] = []
    bp: list[np.ndarray] = []
    if nlevels >= 1:
        h0o, h1o = _column(biort[0]), _column(biort[2])
        m = base.shape[0]
        lo.append(_filter_matrix(m, h0o) @ base)
        hi.append(_filter_matrix(m, h1o) @ base)
        if len(biort) >= 6:
            bp.append(_filter_matrix(m, _column(biort[4])) @ base)
        else:
            bp.append(hi[-1])
    h0a, h0b, h1a, h1b = (_column(qshift[i]) for i in (0, 1, 4, 5))
    for _ in range(1, nlevels):
        prev = _quad_extend(lo[-1].shape[0]) @ lo[-1]
        m = prev.shape[0]
        lo.append(_decimating_matrix(m, h0b, h0a) @ prev)
        hi.append(_decimating_matrix(m, h1b, h1a) @ prev)
        if len(qshift) >= 12:
            h2a, h2b = _column(qshift[8]), _column(qshift[9])
            bp.append(_decimating_matrix(m, h2b, h2a) @ prev)
        else:
            bp.append(hi[-1])
    return _AxisPlan(base, tuple(lo), tuple(hi), tuple(bp))


@dataclass(frozen=True)
class _Plan:
    """Matrices for one (H, W, nlevels, wavelets), per level l.

    Each band of a level is ``rows @ X @ cols`` with a row-axis and a
    column-axis matrix whose output samples are reordered even ones first,
    then odd ones, so that the quads q2c combines are plain slices.
    rows_*[l]: (h_l, H), scaled by q2c's sqrt(1/2); rows_lohi[l]: lo and hi
    stacked; cols_*[l]: (W, w_l), transposed. bp[l]: whether the diagonal
    band has its own filters. lo_rows, lo_cols_t: the unscaled, unreordered
    lowpass matrices of the last level; base_*: the odd-size extension.
    """

    nlevels: int
    base_rows: np.ndarray
    base_cols_t: np.ndarray
    rows_lo: tuple[np.ndarray, ...]
    rows_hi: tuple[np.ndarray, ...]
    rows_bp: tuple[np.ndarray, ...]
    rows_lohi: tuple[np.ndarray, ...]
    cols_lo: tuple[np.ndarray, ...]
    cols_hi: tuple[np.ndarray, ...]
    cols_bp: tuple[np.ndarray, ...]
    bp: tuple[bool, ...]
    lo_rows: np.ndarray | None
    lo_cols_t: np.ndarray | None


def _wavelets(biort, qshift) -> tuple[tuple, tuple]:
    from dtcwt.coeffs import biort as load_biort
    from dtcwt.coeffs import qshift as load_qshift

    b = load_biort(biort)
    q = load_qshift(qshift)
    if len(b) not in (4, 6):
        raise ValueError(f"biort {biort!r} must have 4 or 6 filters, got {len(b)}")
    if len(q) not in (8, 12):
        raise ValueError(f"qshift {qshift!r} must have 8 or 12 filters, got {len(q)}")
    return b, q


def _c(m: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(m)


def _parity(m: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Rows of ``m`` reordered: even rows first, then odd rows; times ``scale``."""
    return _c(np.concatenate([m[0::2], m[1::2]]) * scale)


@lru_cache(maxsize=64)
def _plan(h: int, w: int, nlevels: int, biort: str, qshift: str) -> _Plan:
    b, q = _wavelets(biort, qshift)
    r = _axis_plan(h, nlevels, b, q)
    c = _axis_plan(w, nlevels, b, q)
    s = np.sqrt(0.5)
    lv = range(nlevels)
    return _Plan(
        nlevels=nlevels,
        base_rows=_c(r.base),
        base_cols_t=_c(c.base.T),
        rows_lo=tuple(_parity(r.lo[i], s) for i in lv),
        rows_hi=tuple(_parity(r.hi[i], s) for i in lv),
        rows_bp=tuple(_parity(r.bp[i], s) for i in lv),
        rows_lohi=tuple(_c(np.concatenate([_parity(r.lo[i], s), _parity(r.hi[i], s)]))
                        for i in lv),
        cols_lo=tuple(_c(_parity(c.lo[i]).T) for i in lv),
        cols_hi=tuple(_c(_parity(c.hi[i]).T) for i in lv),
        cols_bp=tuple(_c(_parity(c.bp[i]).T) for i in lv),
        bp=tuple(c.bp[i] is not c.hi[i] for i in lv),
        lo_rows=_c(r.lo[-1]) if nlevels else None,
        lo_cols_t=_c(c.lo[-1].T) if nlevels else None,
    )


# ----------------------------------------------------------------------------
# The transform
# ----------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _quads_to_complex(hor, diag, ver, out):  # pragma: no cover - compiled
    """Complex band pairs from quads of the band products.

    hor, diag, ver: (2, h2, N, 2, w2) float64 (row parity, row, image, column
    parity, column), q2c's sqrt(1/2) already applied; out: (N, h2, w2, 12)
    float64, the (re, im) view of (N, h2, w2, 6) complex. Per quad
    [[a, b], [c, d]] the pair is (a - d) + j(b + c) and (a + d) + j(b - c),
    at k = (0, 5) for hor, (1, 4) for diag, (2, 3) for ver as in dtcwt.
    """
    n = hor.shape[2]
    h2 = hor.shape[1]
    w2 = hor.shape[4]
    for im in range(n):
        for i in range(h2):
            for j in range(w2):
                for p in range(3):
                    v = hor if p == 0 else (diag if p == 1 else ver)
                    a = v[0, i, im, 0, j]
                    b = v[0, i, im, 1, j]
                    c = v[1, i, im, 0, j]
                    d = v[1, i, im, 1, j]
                    km = 2 * p
                    kp = 10 - 2 * p
                    out[im, i, j, km] = a - d
                    out[im, i, j, km + 1] = b + c
                    out[im, i, j, kp] = a + d
                    out[im, i, j, kp + 1] = b - c


def forward_batch(
    images,
    nlevels: int = 3,
    biort: str = "near_sym_a",
    qshift: str = "qshift_a",
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """DTCWT of every image in a stack.

    images: (N, H, W) real (or one (H, W) image, treated as N = 1).
    nlevels: number of levels (>= 0).
    biort, qshift: wavelet names as ``dtcwt.coeffs.biort`` / ``qshift`` take.

    Returns (lowpass, highpasses): lowpass (N, h, w) float64 and, per level,
    highpasses[l] (N, h_l, w_l, 6) complex128, each image's slice equal to
    ``dtcwt.Transform2d(biort, qshift).forward(image, nlevels)`` (odd sizes
    handled as dtcwt does: the last row/column is repeated first).

    >>> lo, hi = forward_batch(np.zeros((5, 40, 20)), nlevels=2)
    >>> lo.shape, [h.shape for h in hi]
    ((5, 20, 10), [(5, 20, 10, 6), (5, 10, 5, 6)])
    """
    x = np.asarray(images, dtype=np.float64)
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or min(x.shape[1:], default=0) < 1:
        raise ValueError(f"images must be (N, H, W) with H, W >= 1, got shape {x.shape}")
    if not isinstance(nlevels, int | np.integer) or nlevels < 0:
        raise ValueError(f"nlevels must be an int >= 0, got {nlevels!r}")
    if not (isinstance(biort, str) and isinstance(qshift, str)):
        raise TypeError("biort and qshift must be wavelet names (str)")
    n, h, w = x.shape
    plan = _plan(h, w, int(nlevels), biort, qshift)
    if plan.nlevels == 0:
        lowpass = np.empty((n, *plan.base_rows.shape[:1], plan.base_cols_t.shape[1]))
        highpasses: tuple[np.ndarray, ...] = ()
    else:
        lowpass = np.empty((n, plan.lo_rows.shape[0], plan.lo_cols_t.shape[1]))
        highpasses = tuple(
            np.empty((n, plan.rows_hi[i].shape[0] // 2, plan.cols_hi[i].shape[1] // 2, 6),
                     dtype=np.complex128)
            for i in range(plan.nlevels)
        )
    # Chunks keep the intermediate products in cache; the loop is over chunks
    # of many images, never over single images.
    step = max(1, CHUNK_PIXELS // (h * w))
    for i0 in range(0, n, step):
        i1 = min(n, i0 + step)
        _forward_chunk(x[i0:i1], plan, lowpass[i0:i1], [hp[i0:i1] for hp in highpasses])
    return lowpass, highpasses


CHUNK_PIXELS = 40_000
"""Pixels per chunk of the batch (tuned on a 2-core machine; any value is exact)."""


def _forward_chunk(x: np.ndarray, plan: _Plan, lowpass: np.ndarray, highpasses: list) -> None:
    """Transform x (n, H, W) into the given output views (see forward_batch)."""
    n, h, w = x.shape
    x2 = x.reshape(n * h, w)

    def cols(mt: np.ndarray) -> np.ndarray:
        """Column-axis product, laid out (H, n * w') for the row-axis product."""
        u = (x2 @ mt).reshape(n, h, mt.shape[1])
        return np.ascontiguousarray(u.transpose(1, 0, 2)).reshape(h, -1)

    def rows(m: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Row-axis product of a cols() result: (h', n, w')."""
        return (m @ t).reshape(m.shape[0], n, -1)

    if plan.nlevels == 0:
        lowpass[...] = rows(plan.base_rows, cols(plan.base_cols_t)).transpose(1, 0, 2)
        return

    for lvl in range(plan.nlevels):
        t_lo = cols(plan.cols_lo[lvl])
        t_hi = cols(plan.cols_hi[lvl])
        h2, w2 = plan.rows_hi[lvl].shape[0] // 2, plan.cols_hi[lvl].shape[1] // 2
        shape = (2, h2, n, 2, w2)
        hor = rows(plan.rows_hi[lvl], t_lo).reshape(shape)          # rows hi, cols lo
        if plan.bp[lvl]:
            ver = rows(plan.rows_lo[lvl], t_hi).reshape(shape)      # rows lo, cols hi
            diag = rows(plan.rows_bp[lvl], cols(plan.cols_bp[lvl])).reshape(shape)
        else:
            both = rows(plan.rows_lohi[lvl], t_hi).reshape((2, *shape))
            ver, diag = both[0], both[1]
        out = highpasses[lvl].view(np.float64).reshape(n, h2, w2, 12)
        _quads_to_complex(hor, diag, ver, out)
    lowpass[...] = rows(plan.lo_rows, cols(plan.lo_cols_t)).transpose(1, 0, 2)


# ----------------------------------------------------------------------------
# Magnitudes straight from the images (the feature path)
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _SparsePlan:
    """The per-shape matrices of ``_Plan`` as sparse operators for one kernel.

    Row-axis matrices (m x H) in CSR and column-axis matrices (W x w') in CSC
    (per output column), all concatenated: matrix q's rows are
    ``rptr[rbeg[q]] .. rptr[rbeg[q] + rn[q]]`` (and likewise for columns).
    Per level l the row matrices are 3 l + (0: hi, 1: lo, 2: bp or hi) and
    the column matrices 3 l + (0: lo, 1: hi, 2: bp or hi); the last of each
    is the lowpass (base, without levels). Exact zeros are dropped (the
    level-1 filters are 5-7 taps: their matrices are banded).
    """

    nlevels: int
    bp: np.ndarray
    rbeg: np.ndarray
    rn: np.ndarray
    rptr: np.ndarray
    ridx: np.ndarray
    rval: np.ndarray
    cbeg: np.ndarray
    cn: np.ndarray
    cptr: np.ndarray
    cidx: np.ndarray
    cval: np.ndarray
    offsets: np.ndarray     # feature offset of each level's magnitudes, then the lowpass
    length: int             # values per image


def _csr(mats: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    beg, num, ptr, idx, val = [], [], [0], [], []
    for m in mats:
        beg.append(len(ptr) - 1)
        num.append(m.shape[0])
        for row in m:
            nz = np.flatnonzero(row)
            idx.extend(nz)
            val.extend(row[nz])
            ptr.append(len(idx))
    return (np.asarray(beg, np.int64), np.asarray(num, np.int64), np.asarray(ptr, np.int64),
            np.asarray(idx, np.int64), np.asarray(val, np.float32))


@lru_cache(maxsize=64)
def _sparse_plan(h: int, w: int, nlevels: int, biort: str, qshift: str) -> _SparsePlan:
    p = _plan(h, w, nlevels, biort, qshift)
    rows, cols, offs = [], [], [0]
    for lv in range(nlevels):
        rows += [p.rows_hi[lv], p.rows_lo[lv], p.rows_bp[lv] if p.bp[lv] else p.rows_hi[lv]]
        cols += [p.cols_lo[lv], p.cols_hi[lv], p.cols_bp[lv] if p.bp[lv] else p.cols_hi[lv]]
        offs.append(offs[-1] + (p.rows_hi[lv].shape[0] // 2) * (p.cols_lo[lv].shape[1] // 2) * 6)
    if nlevels:
        rows.append(p.lo_rows)
        cols.append(p.lo_cols_t)
    else:
        rows.append(p.base_rows)
        cols.append(p.base_cols_t)
    length = offs[-1] + rows[-1].shape[0] * cols[-1].shape[1]
    r = _csr(rows)
    c = _csr([m.T for m in cols])
    return _SparsePlan(nlevels, np.asarray(p.bp, np.bool_), *r, *c,
                       np.asarray(offs, np.int64), int(length))


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _apply_cols(x, m, q, cbeg, cn, cptr, cidx, cval, t):  # pragma: no cover - compiled
    """t[i, j, :m] = sum_k B_q[k, j] x[i, k, :m] (column-axis operator q)."""
    H = x.shape[0]
    for j in range(cn[q]):
        r = cbeg[q] + j
        for i in range(H):
            for n in range(m):
                t[i, j, n] = 0.0
        for p in range(cptr[r], cptr[r + 1]):
            k = cidx[p]
            v = cval[p]
            for i in range(H):
                for n in range(m):
                    t[i, j, n] += v * x[i, k, n]


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _apply_rows(t, m, wl, q, rbeg, rn, rptr, ridx, rval, b):  # pragma: no cover - compiled
    """b[i, :wl, :m] = sum_k A_q[i, k] t[k, :wl, :m] (row-axis operator q)."""
    for i in range(rn[q]):
        r = rbeg[q] + i
        for j in range(wl):
            for n in range(m):
                b[i, j, n] = 0.0
        for p in range(rptr[r], rptr[r + 1]):
            k = ridx[p]
            v = rval[p]
            for j in range(wl):
                for n in range(m):
                    b[i, j, n] += v * t[k, j, n]


@numba.njit(cache=True, nogil=True)
def _band_magnitudes(b, m, h2, w2, k_minus, k_plus, out, c0, off):  # pragma: no cover
    """q2c of one band product b (parity-ordered rows and columns): per quad
    [[a, b], [c, d]] the magnitudes |(a - d) + j(b + c)| at complex index
    k_minus and |(a + d) + j(b - c)| at k_plus, row-major (h2, w2, 6)."""
    for i in range(h2):
        for j in range(w2):
            base = off + (i * w2 + j) * 6
            for n in range(m):
                a = b[i, j, n]
                bb = b[i, w2 + j, n]
                c = b[h2 + i, j, n]
                d = b[h2 + i, w2 + j, n]
                re = a - d
                im = bb + c
                out[c0 + n, base + k_minus] = np.sqrt(re * re + im * im)
                re = a + d
                im = bb - c
                out[c0 + n, base + k_plus] = np.sqrt(re * re + im * im)


@numba.njit(cache=True, nogil=True, parallel=True)
def _magnitudes_kernel(x, nlevels, bp, rbeg, rn, rptr, ridx, rval, cbeg, cn, cptr, cidx,
                       cval, offsets, out, chunk):  # pragma: no cover - compiled
    """out[n] = the DTCWT magnitudes and lowpass of image x[n] (see
    forward_magnitudes). Chunks of ``chunk`` images are laid out (H, W, n),
    images innermost, so every filter tap is one long vector update; the
    arithmetic is float32 (twice the lanes of float64). Chunks are shared
    among numba's threads."""
    N, H, W = x.shape
    wmax = 1
    hmax = 1
    for q in range(cn.size):
        wmax = max(wmax, cn[q])
    for q in range(rn.size):
        hmax = max(hmax, rn[q])
    lowq = 3 * nlevels
    for ci in numba.prange((N + chunk - 1) // chunk):
        c0 = ci * chunk
        m = min(chunk, N - c0)
        xb = np.empty((H, W, chunk), np.float32)
        t1 = np.empty((H, wmax, chunk), np.float32)
        t2 = np.empty((H, wmax, chunk), np.float32)
        t3 = np.empty((H, wmax, chunk), np.float32)
        b1 = np.empty((hmax, wmax, chunk), np.float32)
        b2 = np.empty((hmax, wmax, chunk), np.float32)
        b3 = np.empty((hmax, wmax, chunk), np.float32)
        for n in range(m):
            for i in range(H):
                for j in range(W):
                    xb[i, j, n] = x[c0 + n, i, j]
        for lv in range(nlevels):
            q = 3 * lv
            wl = cn[q]
            _apply_cols(xb, m, q, cbeg, cn, cptr, cidx, cval, t1)          # cols lo
            _apply_cols(xb, m, q + 1, cbeg, cn, cptr, cidx, cval, t2)      # cols hi
            _apply_rows(t1, m, wl, q, rbeg, rn, rptr, ridx, rval, b1)      # hor: rows hi
            _apply_rows(t2, m, wl, q + 1, rbeg, rn, rptr, ridx, rval, b2)  # ver: rows lo
            if bp[lv]:
                _apply_cols(xb, m, q + 2, cbeg, cn, cptr, cidx, cval, t3)
                _apply_rows(t3, m, wl, q + 2, rbeg, rn, rptr, ridx, rval, b3)
            else:
                _apply_rows(t2, m, wl, q, rbeg, rn, rptr, ridx, rval, b3)  # diag: hi, hi
            h2 = rn[q] // 2
            w2 = wl // 2
            _band_magnitudes(b1, m, h2, w2, 0, 5, out, c0, offsets[lv])
            _band_magnitudes(b3, m, h2, w2, 1, 4, out, c0, offsets[lv])
            _band_magnitudes(b2, m, h2, w2, 2, 3, out, c0, offsets[lv])
        wl = cn[lowq]
        _apply_cols(xb, m, lowq, cbeg, cn, cptr, cidx, cval, t1)
        _apply_rows(t1, m, wl, lowq, rbeg, rn, rptr, ridx, rval, b1)
        off = offsets[nlevels]
        for i in range(rn[lowq]):
            for j in range(wl):
                for n in range(m):
                    out[c0 + n, off + i * wl + j] = b1[i, j, n]


#: Images per chunk of ``forward_magnitudes`` (its scratch stays in cache).
MAG_CHUNK = 128


def forward_magnitudes(
    images,
    nlevels: int = 3,
    biort: str = "near_sym_a",
    qshift: str = "qshift_a",
    out: np.ndarray | None = None,
) -> np.ndarray:
    """|highpass| of every level then the lowpass, per image: the features' layout.

    images: (N, H, W) real. Returns (N, L) (``out`` if given: float32 or
    float64, (N, L)): for each level the magnitudes of ``forward_batch``'s
    highpasses[l][n] in row-major (h_l, w_l, 6) order, then lowpass[n]
    row-major. One compiled pass over sparse operators in float32 (the
    features are float32): equal to the magnitudes of ``forward_batch``'s
    float64 bands to ~1e-6 of the images' scale (tested), about 3x faster
    with no complex arrays.
    """
    x = np.ascontiguousarray(images, dtype=np.float64)
    if x.ndim != 3 or min(x.shape[1:], default=0) < 1:
        raise ValueError(f"images must be (N, H, W) with H, W >= 1, got shape {x.shape}")
    if not isinstance(nlevels, int | np.integer) or nlevels < 0:
        raise ValueError(f"nlevels must be an int >= 0, got {nlevels!r}")
    sp = _sparse_plan(x.shape[1], x.shape[2], int(nlevels), biort, qshift)
    if out is None:
        out = np.empty((x.shape[0], sp.length))
    elif out.shape != (x.shape[0], sp.length):
        raise ValueError(f"out must be {(x.shape[0], sp.length)}, got {out.shape}")
    if x.shape[0]:
        with section():
            _magnitudes_kernel(x, sp.nlevels, sp.bp, sp.rbeg, sp.rn, sp.rptr, sp.ridx,
                               sp.rval, sp.cbeg, sp.cn, sp.cptr, sp.cidx, sp.cval, sp.offsets,
                               out, MAG_CHUNK)
    return out
