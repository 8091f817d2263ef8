"""Stage 1 of handle generation: closed handles, sampling, extra openings.

A closed handle on a line with height curve h (the max-filtered heightmap:
the lowest a finger centred at s can go) is a pair of contact cells s0 < s1,
s1 >= s0 + 2, with h[s0] < h[s] > h[s1] for every s0 < s < s1: both fingers
touch and the material rises between them. All of them are found in one
left-to-right pass with a stack (see ``closed_handles_on_line_reference``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np
from scipy import ndimage

from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles_types import Handles

OFF_MAP = np.float32(1e3)        # height of cells outside the heightmap (m)


def closed_handles_on_line_reference(h) -> np.ndarray:
    """All closed handles (k, 2) int64 rows (s0, s1) of h (n,), sorted by (s0, s1).

    The stack holds, bottom to top, the strict suffix minima of h[:s1]: the
    cells lower than everything after them, so heights rise up the stack.
    Those are exactly the possible s0 for a right contact s1, and the pair
    (below, t) of neighbours on the stack has interior minimum h[t]. So at
    s1 every stack top t with h[t] > h[s1] is popped and pairs its neighbour
    below with s1; a top equal to h[s1] is popped without a pair (plateaus:
    the inequalities are strict). Every cell is pushed and popped once and
    every pop emits at most one pair: O(n) time, at most n pairs.
    """
    h = np.asarray(h, dtype=np.float64).ravel()
    pairs = []
    stack: list[int] = []
    for s1 in range(h.size):
        while stack and h[stack[-1]] > h[s1]:
            stack.pop()
            if stack:
                pairs.append((stack[-1], s1))
        if stack and h[stack[-1]] == h[s1]:
            stack.pop()
        stack.append(s1)
    pairs.sort()
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


@numba.njit(cache=True, nogil=True)
def _line_pairs(h, stack, cover, out0, out1, outm, n):
    """Append the closed handles of h to out0/out1 from index n; returns new n.

    outm gets each pair's interior maximum max(h[s0+1 .. s1-1]). ``cover[p]``
    is the max of h over the cells after the stack entry below p up to entry
    p itself (all of them popped, so every cell is covered once): the pops at
    s1 merge the covers of the popped entries, which is exactly the interior
    of the pair (below, s1). O(1) extra per pop.
    """
    top = 0
    for s1 in range(h.size):
        hs = h[s1]
        acc = -np.inf
        while top > 0 and h[stack[top - 1]] > hs:
            top -= 1
            c = cover[top]
            if c > acc:
                acc = c
            if top > 0:
                out0[n] = stack[top - 1]
                out1[n] = s1
                outm[n] = acc
                n += 1
        if top > 0 and h[stack[top - 1]] == hs:
            top -= 1
            c = cover[top]
            if c > acc:
                acc = c
        stack[top] = s1
        cover[top] = acc if acc > hs else hs
        top += 1
    return n


@numba.njit(cache=True, nogil=True)
def _closed_handles_nb(h, min_rise):
    n = h.size
    stack = np.empty(max(n, 1), np.int64)
    cover = np.empty(max(n, 1), h.dtype)
    out0 = np.empty(max(n, 1), np.int64)
    out1 = np.empty(max(n, 1), np.int64)
    outm = np.empty(max(n, 1), h.dtype)
    k = _line_pairs(h, stack, cover, out0, out1, outm, 0)
    keep = np.empty(k, np.bool_)
    m = 0
    for q in range(k):
        keep[q] = outm[q] - max(h[out0[q]], h[out1[q]]) >= min_rise
        m += keep[q]
    order = np.argsort(out0[:k] * (n + 1) + out1[:k])
    res = np.empty((m, 2), np.int64)
    i = 0
    for q in range(k):
        if keep[order[q]]:
            res[i, 0] = out0[order[q]]
            res[i, 1] = out1[order[q]]
            i += 1
    return res


def closed_handles_on_line(h, *, min_rise: float = 0.0) -> np.ndarray:
    """Closed handles (k, 2) int64 rows (s0, s1) of h (n,), sorted (numba).

    With ``min_rise`` > 0 (m) only those whose interior rises at least that
    much above the higher contact, max(h[s0+1 .. s1-1]) - max(h[s0], h[s1])
    >= min_rise, are kept (every closed handle rises by > 0, so min_rise = 0
    gives the plain definition).
    """
    a = np.ascontiguousarray(np.asarray(h, dtype=np.float64).ravel())
    return _closed_handles_nb(a, float(min_rise))


@numba.njit(cache=True, nogil=True)
def _max_across(src, dst, work, R, S, W):
    """dst[r, s] = max(src[r - W//2 .. r + W//2, s]) (row-major R x S), OFF_MAP
    where the window leaves the image. Windows double (1, 2, 4, ...) so a
    width-W max costs ~log2(W) + 1 comparisons per cell; ``work`` is scratch."""
    k = W // 2
    n = R * S
    for q in range(n):
        work[q] = src[q]
    width = 1
    while 2 * width <= W:
        for r in range(R - width):
            for s in range(S):
                a = work[r * S + s]
                b = work[(r + width) * S + s]
                work[r * S + s] = a if a > b else b
        width *= 2
    # work[r] = max(src[r .. r + width - 1]); two such windows cover W
    for r in range(R):
        if r - k < 0 or r + k > R - 1:
            for s in range(S):
                dst[r * S + s] = OFF_MAP
            continue
        r1 = r - k
        r2 = r + k - width + 1
        for s in range(S):
            a = work[r1 * S + s]
            b = work[r2 * S + s]
            dst[r * S + s] = a if a > b else b


@numba.njit(cache=True, nogil=True)
def _find_angle(a, hm_flat, idx, offsets, n_rows, n_cols, T, Wc, max_span, min_weight,
                min_rise, o_row, o_s0, o_s1, o_h0, o_h1, o_w):
    """Closed handles over every row of rotated heightmap a, written from
    offsets[a] on (at most one pair per cell); returns their number."""
    R = n_rows[a]
    S = n_cols[a]
    base = offsets[a]
    img = np.empty(R * S, np.float32)
    tmp = np.empty(R * S, np.float32)
    tmp2 = np.empty(R * S, np.float32)
    line = np.empty(S, np.float32)
    stack = np.empty(S, np.int64)
    cover = np.empty(S, np.float32)
    p0 = np.empty(S, np.int64)
    p1 = np.empty(S, np.int64)
    pm = np.empty(S, np.float32)
    offc = np.empty(S + 1, np.int64)
    kt = T // 2
    for k in range(R * S):
        img[k] = hm_flat[idx[base + k]]
    # max over the finger width (across the line: along rows)
    _max_across(img, tmp, tmp2, R, S, Wc)
    n = base
    for r in range(R):
        # max over the finger thickness (along the line)
        for s in range(S):
            if s - kt < 0 or s + kt > S - 1:
                line[s] = OFF_MAP
                continue
            m = tmp[r * S + s - kt]
            for ss in range(s - kt + 1, s + kt + 1):
                v = tmp[r * S + ss]
                if v > m:
                    m = v
            line[s] = m
        offc[0] = 0
        for s in range(S):
            offc[s + 1] = offc[s] + (1 if line[s] >= OFF_MAP else 0)
        k = _line_pairs(line, stack, cover, p0, p1, pm, 0)
        for q in range(k):
            s0 = p0[q]
            s1 = p1[q]
            if s1 - s0 > max_span:
                continue
            hc = max(line[s0], line[s1])
            if pm[q] - hc < min_rise:
                continue
            if offc[s1] - offc[s0 + 1] > 0 or line[s0] >= OFF_MAP or line[s1] >= OFF_MAP:
                continue
            wgt = (line[s0 + 1] - line[s0]) + (line[s1 - 1] - line[s1])
            if wgt < min_weight:
                continue
            o_row[n] = r
            o_s0[n] = s0
            o_s1[n] = s1
            o_h0[n] = line[s0]
            o_h1[n] = line[s1]
            o_w[n] = wgt
            n += 1
    return n - base


@numba.njit(cache=True, nogil=True)
def _find_all(hm_flat, idx, offsets, n_rows, n_cols, T, Wc, max_span, min_weight, min_rise,
              o_row, o_s0, o_s1, o_h0, o_h1, o_w, counts):
    """Every closed handle of every rotated heightmap: angle a's handles are
    o_*[offsets[a] : offsets[a] + counts[a]]. Serial on purpose: numba's
    parallel loops gained nothing on the shared 2-core machine (40 vs 44 ms)
    and its default threading layer must not be entered from two threads."""
    for a in range(n_rows.size):
        counts[a] = _find_angle(a, hm_flat, idx, offsets, n_rows, n_cols, T, Wc, max_span,
                                min_weight, min_rise, o_row, o_s0, o_s1, o_h0, o_h1, o_w)


def merge_row_runs(ang, row, s0, s1, z, dz: float) -> np.ndarray:
    """Indices (sorted) of one handle per run of near-identical handles.

    A run: handles of one angle with the same contacts s0, s1 on consecutive
    rows r, r + 1, ... whose heights z step by at most ``dz`` (m) row to row,
    i.e. the same grasp shifted sideways by a cell (5 mm). The middle row of
    each run is kept. All arguments (N,) except dz.
    """
    order = np.lexsort((row, s1, s0, ang))
    a, r, p, q = ang[order], row[order], s0[order], s1[order]
    zz = np.asarray(z, dtype=np.float64)[order]
    same = np.ones(order.size, bool)
    same[1:] = ((a[1:] == a[:-1]) & (p[1:] == p[:-1]) & (q[1:] == q[:-1])
                & (r[1:] == r[:-1] + 1) & (np.abs(zz[1:] - zz[:-1]) <= dz))
    same[0] = False
    start = np.flatnonzero(~same)
    end = np.append(start[1:], order.size)
    return np.sort(order[(start + end - 1) // 2])


class HandleFinder:
    """Closed-handle search over ``n_angles`` closing directions in [0, pi).

    For angle a the heightmap is resampled (nearest cell) on a grid rotated so
    that the closing direction (cos a, sin a) runs along rows; the rotated
    grid covers the working area, cells outside it are OFF_MAP (no finger can
    go there, no handle may use them). The resampling tables are built once.
    """

    def __init__(self, grid: Grid, gripper: GripperModel, n_angles: int = 16) -> None:
        if n_angles < 1:
            raise ValueError(f"n_angles must be >= 1, got {n_angles}")
        if abs(gripper.cell - grid.cell) > 1e-12:
            raise ValueError(f"gripper model cell {gripper.cell} m != grid cell {grid.cell} m")
        self.grid, self.gripper, self.n_angles = grid, gripper, n_angles
        self.angles = np.arange(n_angles) * (math.pi / n_angles)
        x_lo, x_hi, y_lo, y_hi = grid.extent
        self.centre = (0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi))
        tables, rows, cols = [], [], []
        for a in self.angles:
            c, s = math.cos(a), math.sin(a)
            S = math.ceil(grid.nx * abs(c) + grid.ny * abs(s) - 1e-9)
            R = math.ceil(grid.nx * abs(s) + grid.ny * abs(c) - 1e-9)
            x, y = self.rotated_to_gantry(a, *np.meshgrid(np.arange(R), np.arange(S),
                                                          indexing="ij"), R, S)
            i, j = grid.to_cell(x, y)
            i, j = np.rint(i).astype(np.int64), np.rint(j).astype(np.int64)
            inside = (i >= 0) & (i < grid.ny) & (j >= 0) & (j < grid.nx)
            tables.append(np.where(inside, i * grid.nx + j, grid.ny * grid.nx).ravel())
            rows.append(R)
            cols.append(S)
        self._idx = np.concatenate(tables).astype(np.int64)
        self._rows = np.asarray(rows, np.int64)
        self._cols = np.asarray(cols, np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._rows * self._cols)[:-1]])
        self._cap = int(np.sum(self._rows * self._cols))

    def rotated_to_gantry(self, angle: float, r, s, R: int, S: int):
        """Gantry (x, y) of rotated (row r, col s) in a rotated grid of R x S cells."""
        c, sn = math.cos(angle), math.sin(angle)
        cell = self.grid.cell
        ds = (np.asarray(s, dtype=np.float64) - 0.5 * (S - 1)) * cell
        dr = (np.asarray(r, dtype=np.float64) - 0.5 * (R - 1)) * cell
        return self.centre[0] + ds * c - dr * sn, self.centre[1] + ds * sn + dr * c

    def __call__(self, hm, unknown=None, *, min_weight: float = 0.0,
                 min_rise: float = 0.0, merge_rows: bool = False,
                 merge_dz: float = 0.005) -> Handles:
        """Closed handles of hm (ny, nx) m; see ``find_handles``."""
        g = self.grid
        hm = np.asarray(hm)
        if hm.shape != g.shape:
            raise ValueError(f"heightmap must have shape {g.shape}, got {hm.shape}")
        flat = np.empty(g.ny * g.nx + 1, np.float32)
        flat[:-1] = np.nan_to_num(hm.astype(np.float32, copy=False).ravel(), nan=OFF_MAP)
        flat[-1] = OFF_MAP
        cap = self._cap
        o_row = np.empty(cap, np.int64)
        o_s0 = np.empty(cap, np.int64)
        o_s1 = np.empty(cap, np.int64)
        o_h0 = np.empty(cap, np.float32)
        o_h1 = np.empty(cap, np.float32)
        o_w = np.empty(cap, np.float32)
        counts = np.zeros(self.n_angles, np.int64)
        gm = self.gripper
        _find_all(flat, self._idx, self._offsets, self._rows, self._cols,
                  gm.thickness_cells, gm.width_cells, gm.max_span(), np.float32(min_weight),
                  np.float32(min_rise), o_row, o_s0, o_s1, o_h0, o_h1, o_w, counts)
        keep = np.concatenate([np.arange(o, o + c) for o, c in zip(self._offsets, counts)])
        n = keep.size
        o_ang = np.repeat(np.arange(self.n_angles), counts)
        o_row, o_s0, o_s1 = o_row[keep], o_s0[keep], o_s1[keep]
        o_h0, o_h1, o_w = o_h0[keep], o_h1[keep], o_w[keep]
        if merge_rows and n:
            keep = merge_row_runs(o_ang, o_row, o_s0, o_s1, np.maximum(o_h0, o_h1), merge_dz)
            n = keep.size
            o_ang, o_row, o_s0, o_s1 = o_ang[keep], o_row[keep], o_s0[keep], o_s1[keep]
            o_h0, o_h1, o_w = o_h0[keep], o_h1[keep], o_w[keep]
        ang = o_ang
        R, S = self._rows[ang], self._cols[ang]
        theta = self.angles[ang]
        c, sn = np.cos(theta), np.sin(theta)
        ds = (0.5 * (o_s0[:n] + o_s1[:n]) - 0.5 * (S - 1)) * g.cell
        dr = (o_row[:n] - 0.5 * (R - 1)) * g.cell
        out = Handles(
            x=self.centre[0] + ds * c - dr * sn,
            y=self.centre[1] + ds * sn + dr * c,
            z=np.maximum(o_h0[:n], o_h1[:n]),
            angle=theta,
            opening=gm.opening_of_span(o_s1[:n] - o_s0[:n]),
            extra=np.zeros(n),
            weight=o_w[:n],
        )
        if unknown is not None:
            unknown = np.asarray(unknown, dtype=bool)
            if unknown.shape != g.shape:
                raise ValueError(f"unknown must have shape {g.shape}, got {unknown.shape}")
            i, j = g.to_cell(out.x, out.y)
            i = np.clip(np.rint(i).astype(np.int64), 0, g.ny - 1)
            j = np.clip(np.rint(j).astype(np.int64), 0, g.nx - 1)
            out = out.take(~unknown[i, j])
        return out


@lru_cache(maxsize=8)
def _finder(grid: Grid, gripper: GripperModel, n_angles: int) -> HandleFinder:
    return HandleFinder(grid, gripper, n_angles)


MIN_RISE = 0.010
"""Default minimum rise (m) of a closed handle's interior above its higher
contact: on an Xtion-like noisy belt, 3 x 3 median-filtered, noise bumps
rise <= ~10 mm (99.9 % under 8.5 mm); see docs/perception-geometry.md."""


def find_handles(hm, grid: Grid, gripper: GripperModel, *, n_angles: int = 16,
                 unknown=None, min_weight: float = 0.0,
                 min_rise: float = MIN_RISE, merge_rows: bool = False,
                 merge_dz: float = 0.005) -> Handles:
    """Closed handles of heightmap ``hm`` (ny, nx) m over ``n_angles`` angles.

    Per handle: x, y = midpoint of the contacts (gantry m); z = max(h[s0],
    h[s1]); angle = closing direction from +x in [0, pi); opening = gap
    between the fingers' inner faces, (s1 - s0 - thickness_cells) * cell, at
    most max_opening; extra = 0; weight = [h(s0+1) - h(s0)] + [h(s1-1) - h(s1)]
    (m, > 0). With ``unknown`` (ny, nx) bool, handles centred on an unknown
    cell (the grasped material was never seen) are dropped.

    Inside the search, after the plain definition, a handle is kept only if
    material rises between the fingers: its interior max(h[s0+1 .. s1-1])
    stands at least ``min_rise`` (m) above z (0 = every closed handle), and
    its weight is at least ``min_weight`` (m). On a noisy heightmap almost
    every closed handle is a noise ripple of a few mm; denoise it first
    (``zenpickd.perception.denoise.median3``, as the planner does).

    ``merge_rows``: keep one handle (the middle) per run of handles of one
    angle with the same contacts on neighbouring lines whose heights differ
    by <= ``merge_dz`` m from line to line (``merge_row_runs``): the same
    grasp shifted sideways 5 mm at a time. The finder's resampling tables
    are cached per (grid, gripper, n_angles).
    """
    if not min_rise >= 0 or not min_weight >= 0:
        raise ValueError(f"min_rise and min_weight must be >= 0 m, got {min_rise}, "
                         f"{min_weight}")
    return _finder(grid, gripper, n_angles)(hm, unknown, min_weight=min_weight,
                                            min_rise=min_rise, merge_rows=merge_rows,
                                            merge_dz=merge_dz)


WEIGHT_CAP = 0.10
"""Sampling weights are capped here (m): an unknown cell carries its maximum
possible height (up to 0.6 m), so a contact beside a shadow gets a "slope"
ten times a real object's edge and would dominate the sample."""


def sample_handles(handles: Handles, n: int = 200,
                   rng: np.random.Generator | None = None, *,
                   weight_cap: float | None = WEIGHT_CAP) -> Handles:
    """``n`` distinct handles drawn without replacement, probability by weight.

    Successive draws with probability proportional to weight among those
    not yet drawn (Efraimidis-Spirakis keys log(U)/w, O(N)). With fewer than
    ``n`` handles of positive weight, all of them are returned. The weight
    used for drawing is ``min(weight, weight_cap)`` (None: uncapped); the
    handles keep their own weights.
    """
    if rng is None:
        raise ValueError("sample_handles needs a seeded numpy Generator (rng=...)")
    w = np.asarray(handles.weight, dtype=np.float64)
    if weight_cap is not None:
        w = np.minimum(w, weight_cap)
    pos = np.flatnonzero(w > 0)
    if pos.size <= n:
        return handles.take(pos)
    keys = np.log(rng.random(pos.size)) / w[pos]
    pick = pos[np.argpartition(keys, pos.size - n)[pos.size - n:]]
    return handles.take(np.sort(pick))


def line_profiles(handles: Handles, hm, grid: Grid, gripper: GripperModel, margin: int):
    """Max-filtered height curves along each handle's closing line.

    Returns (profiles (N, K) float64 m, s0 (N,) int, s1 (N,) int): cell k of a
    profile lies (k - s0 - span/2) cells from the handle centre along its
    closing direction; s0, s1 are its contact cells; ``margin`` cells of line
    extend beyond each contact. Cells off the heightmap are OFF_MAP.
    """
    T, Wc = gripper.thickness_cells, gripper.width_cells
    span = gripper.span_of_opening(handles.opening)
    n = len(handles)
    K = int(span.max(initial=0)) + 2 * margin + 1
    kt = T // 2
    along = np.arange(-kt, K + kt)                       # raw cells incl. footprint reach
    across = np.arange(Wc) - Wc // 2
    c, s = np.cos(handles.angle), np.sin(handles.angle)
    off = (along[None, :] - margin - 0.5 * span[:, None]) * grid.cell      # (N, A)
    acr = across * grid.cell
    c, s = c[:, None, None], s[:, None, None]
    off, acr = off[:, None, :], acr[None, :, None]
    x = handles.x[:, None, None] + off * c - acr * s
    y = handles.y[:, None, None] + off * s + acr * c
    i, j = grid.to_cell(x, y)
    i, j = np.rint(i).astype(np.int64), np.rint(j).astype(np.int64)   # as HandleFinder
    inside = (i >= 0) & (i < grid.ny) & (j >= 0) & (j < grid.nx)
    hm = np.asarray(hm, dtype=np.float64)
    raw = np.where(inside, hm[np.clip(i, 0, grid.ny - 1), np.clip(j, 0, grid.nx - 1)],
                   float(OFF_MAP))
    raw = raw.reshape(n, Wc, along.size).max(axis=1)
    prof = ndimage.maximum_filter1d(raw, size=T, axis=1, mode="nearest")[:, kt:kt + K]
    # positions whose footprint reaches off the raw window are not used by any e
    return prof, np.full(n, margin, np.int64), margin + span


def expand_extra_openings(handles: Handles, hm, grid: Grid, gripper: GripperModel,
                          *, tol: float = 0.0) -> Handles:
    """Each handle repeated once per extra opening it allows (extra set to it).

    Uses GripperModel.allowed_extra_openings on the handle's max-filtered line
    profile; e = 0 is kept whenever the opening fits max_opening.
    """
    if len(handles) == 0:
        return handles
    margin = math.ceil(max(gripper.extra_openings) / (2 * grid.cell)) + 1
    prof, s0, s1 = line_profiles(handles, hm, grid, gripper, margin)
    ok = gripper.allowed_extra_mask(prof, s0, s1, handles.z, tol=tol)     # (N, E)
    idx, q = np.nonzero(ok)
    extra = np.asarray(gripper.extra_openings)[q]
    out = handles.take(np.asarray(idx, dtype=np.int64))
    out.extra = np.asarray(extra, dtype=np.float64)
    return out
