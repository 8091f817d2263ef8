"""Stage 1 of handle generation: closed handles, sampling, extra openings.

A closed handle on a line with height curve h (the max-filtered heightmap:
the lowest a finger centred at s can go) is a pair of contact cells s0 < s1,
s1 >= s0 + 2, with h[s0] < h[s] > h[s1] for every s0 < s < s1: both fingers
touch and the material rises between them. All of them are found in one
left-to-right pass with a stack (see ``closed_handles_on_line_reference``).
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import numba
import numpy as np
from scipy import ndimage

from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles_types import Handles
from zenpickd.perception.parallel import section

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
def _run_pairs(h, lo, hi, rv, rs, stack, hst, cover, out0, out1, outm, max_span,
               min_rise):  # pragma: no cover - compiled
    """Closed handles of h[lo:hi] into out0/out1 (cell indices of h); returns
    their number. Only pairs with s1 - s0 <= max_span whose interior rises at
    least min_rise above the higher contact are written; outm gets each
    pair's interior maximum max(h[s0+1 .. s1-1]). A cell >= OFF_MAP is a
    barrier no pair spans or touches.

    The line is first cut into runs of equal heights (rv: height, rs: first
    cell): a left contact is always the last cell of its run and a right
    contact the first of its run (a neighbour of equal height breaks the
    strict inequalities), and the interior of a pair is whole runs, so the
    stack pass (``closed_handles_on_line_reference``) runs over runs, not
    cells. ``cover[p]`` is the max over the runs after the stack entry below
    p up to entry p itself (all of them popped, so every run is covered
    once): the pops at a right contact merge the covers of the popped
    entries, which is exactly the pair's interior. O(1) extra per pop;
    ``hst`` holds the heights of the stack entries.
    """
    m = 0
    if hi > lo:
        rv[0] = h[lo]
        rs[0] = lo
        m = 1
        for s in range(lo + 1, hi):       # branch-free: written, kept if new
            v = h[s]
            rv[m] = v
            rs[m] = s
            m += v != h[s - 1]
    rs[m] = hi
    n = 0
    top = 0
    for k1 in range(m):
        hs = rv[k1]
        if hs >= OFF_MAP:
            top = 0
            continue
        acc = hs          # below every popped cover, and of h's type
        s1 = rs[k1]
        while top > 0 and hst[top - 1] > hs:
            top -= 1
            acc = max(acc, cover[top])
            if top > 0:                   # branch-free: written, kept if it passes
                s0 = rs[stack[top - 1] + 1] - 1
                out0[n] = s0
                out1[n] = s1
                outm[n] = acc
                n += (s1 - s0 <= max_span) & (acc - max(hst[top - 1], hs) >= min_rise)
        if top > 0 and hst[top - 1] == hs:
            top -= 1
            acc = max(acc, cover[top])
        stack[top] = k1
        hst[top] = hs
        cover[top] = max(acc, hs)
        top += 1
    return n


@numba.njit(cache=True, nogil=True)
def _closed_handles_nb(h, min_rise):  # pragma: no cover - compiled
    n = h.size
    rv = np.empty(n + 1, h.dtype)
    rs = np.empty(n + 1, np.int64)
    stack = np.empty(n + 1, np.int64)
    hst = np.empty(n + 1, h.dtype)
    cover = np.empty(n + 1, h.dtype)
    out0 = np.empty(n + 1, np.int64)
    out1 = np.empty(n + 1, np.int64)
    outm = np.empty(n + 1, h.dtype)
    k = _run_pairs(h, 0, n, rv, rs, stack, hst, cover, out0, out1, outm, n, min_rise)
    order = np.argsort(out0[:k] * (n + 1) + out1[:k])
    res = np.empty((k, 2), np.int64)
    for q in range(k):
        res[q, 0] = out0[order[q]]
        res[q, 1] = out1[order[q]]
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
def _search_angle(a, hm_flat, unknown, tab, tab_off, row_off, lo, hi, vlo, vhi, n_rows,
                  n_cols, cos_a, sin_a, centre_x, centre_y, x0, y0, cell, ny, nx, T, Wc,
                  max_span, min_weight, min_rise, use_unknown, img, pre, suf, o_ang, o_row,
                  o_s0, o_s1, o_x, o_y, o_z, o_open, o_w, o_top, n):  # pragma: no cover
    """Closed handles of angle a, written to o_* from index n; returns the new n.

    The heightmap is gathered (nearest cell, table ``tab``) onto the angle's
    rotated grid of n_rows[a] x n_cols[a] cells, only where a rotated row
    lies on the map (cells [lo, hi) of the row). A line cell s of row r is
    *valid* when the whole finger footprint (Wc rows across, T cells along)
    lies on the map: s in [vlo, vhi) of the row, precomputed; any other cell
    is off the map for the finger (no handle may touch it), so nothing
    outside the valid cells is filtered or searched. Within them a height
    >= OFF_MAP (a NaN cell) splits the line. The max over the finger width is
    van Herk / Gil-Werman's (prefix and suffix maxima in blocks of Wc rows:
    three comparisons per cell whatever the width); the max along the line
    doubles its window. A row whose valid heights stay within min_rise has no
    handle and is not searched. Per handle: its angle index, row, contacts
    (s0, s1), centre (x, y) in gantry m, z, opening (m), weight and the
    interior's highest max-filtered height (m). img, pre, suf: scratch of at
    least n_rows[a] * n_cols[a] cells.
    """
    kt = T // 2
    kw = Wc // 2
    s_max = n_cols[a]
    work = np.empty(s_max, np.float32)
    work2 = np.empty(s_max, np.float32)
    line = np.empty(s_max, np.float32)
    rv = np.empty(s_max + 1, np.float32)
    rs = np.empty(s_max + 1, np.int64)
    stack = np.empty(s_max, np.int64)
    hst = np.empty(s_max, np.float32)
    cover = np.empty(s_max, np.float32)
    p0 = np.empty(s_max, np.int64)
    p1 = np.empty(s_max, np.int64)
    pm = np.empty(s_max, np.float32)
    R = n_rows[a]
    S = n_cols[a]
    base = row_off[a]
    ca = cos_a[a]
    sa = sin_a[a]
    for r in range(R):
        q = base + r
        t0 = tab_off[q] - lo[q]
        o = r * S
        for s in range(lo[q], hi[q]):
            img[o + s] = hm_flat[tab[t0 + s]]
    # prefix / suffix maxima over blocks of Wc rows, on each row's map cells:
    # a window of Wc rows spans at most two blocks, max(suf[r - kw], pre[r + kw])
    for r in range(R):
        q = base + r
        o = r * S
        if r % Wc == 0:
            for s in range(lo[q], hi[q]):
                pre[o + s] = img[o + s]
        else:
            for s in range(lo[q], hi[q]):
                pre[o + s] = max(pre[o - S + s], img[o + s])
    for r in range(R - 1, -1, -1):
        q = base + r
        o = r * S
        if r % Wc == Wc - 1 or r == R - 1:
            for s in range(lo[q], hi[q]):
                suf[o + s] = img[o + s]
        else:
            for s in range(lo[q], hi[q]):
                suf[o + s] = max(suf[o + S + s], img[o + s])
    for r in range(kw, R - kw):
        q = base + r
        v0 = vlo[q]
        v1 = vhi[q]
        if v1 - v0 < 3:
            continue
        oq = (r - kw) * S
        op = (r + kw) * S
        for s in range(v0 - kt, v1 + kt):
            work[s] = max(suf[oq + s], pre[op + s])
        # doubling windows, each pass into the other buffer (so it vectorises)
        src_b = work
        dst_b = work2
        width = 1
        while 2 * width <= T:
            for s in range(v0 - kt, v1 + kt - width):
                dst_b[s] = max(src_b[s], src_b[s + width])
            src_b, dst_b = dst_b, src_b
            width *= 2
        # src_b[s] = max over [s, s + width); two such windows cover T cells
        L = v1 - v0
        b = kt - width + 1
        for i in range(L):
            line[i] = max(src_b[v0 + i - kt], src_b[v0 + i + b])
        lo_h = line[0]
        hi_h = line[0]
        for i in range(1, L):
            lo_h = min(lo_h, line[i])
            hi_h = max(hi_h, line[i])
        if hi_h - lo_h < min_rise:
            continue
        dr = (r - 0.5 * (R - 1)) * cell
        k = _run_pairs(line, 0, L, rv, rs, stack, hst, cover, p0, p1, pm, max_span,
                       min_rise)
        for e in range(k):
            s0 = p0[e]
            s1 = p1[e]
            h0 = line[s0]
            h1 = line[s1]
            hc = max(h0, h1)
            wgt = (line[s0 + 1] - h0) + (line[s1 - 1] - h1)
            if wgt < min_weight:
                continue
            g0 = s0 + v0
            g1 = s1 + v0
            ds = (0.5 * (g0 + g1) - 0.5 * (S - 1)) * cell
            x = centre_x + ds * ca - dr * sa
            y = centre_y + ds * sa + dr * ca
            if use_unknown:
                ii = min(max(int(np.rint((y - y0) / cell - 0.5)), 0), ny - 1)
                jj = min(max(int(np.rint((x - x0) / cell - 0.5)), 0), nx - 1)
                if unknown[ii, jj]:
                    continue
            o_ang[n] = a
            o_row[n] = r
            o_s0[n] = g0
            o_s1[n] = g1
            o_x[n] = x
            o_y[n] = y
            o_z[n] = hc
            o_open[n] = max(g1 - g0 - T, 0) * cell
            o_w[n] = wgt
            o_top[n] = pm[e]
            n += 1
    return n


@numba.njit(cache=True, nogil=True, parallel=True)
def _search(hm_flat, unknown, tab, tab_off, row_off, lo, hi, vlo, vhi, n_rows, n_cols,
            cos_a, sin_a, centre_x, centre_y, x0, y0, cell, ny, nx, T, Wc, max_span,
            min_weight, min_rise, use_unknown, scratch, o_start, counts, o_ang, o_row, o_s0,
            o_s1, o_x, o_y, o_z, o_open, o_w, o_top):  # pragma: no cover - compiled
    """``_search_angle`` for every angle, the angles shared among numba's
    threads; angle a writes from o_start[a] and leaves its count in
    counts[a]. scratch (threads, 3, cells): each thread's img, pre, suf."""
    for a in numba.prange(n_rows.size):
        t = numba.get_thread_id()
        n = _search_angle(a, hm_flat, unknown, tab, tab_off, row_off, lo, hi, vlo, vhi,
                          n_rows, n_cols, cos_a, sin_a, centre_x, centre_y, x0, y0, cell,
                          ny, nx, T, Wc, max_span, min_weight, min_rise, use_unknown,
                          scratch[t, 0], scratch[t, 1], scratch[t, 2], o_ang, o_row, o_s0,
                          o_s1, o_x, o_y, o_z, o_open, o_w, o_top, o_start[a])
        counts[a] = n - o_start[a]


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


@numba.njit(cache=True, nogil=True)
def _merge_runs_nb(ang, row, s0, s1, z, n_cols, max_span, dz):  # pragma: no cover
    """``merge_row_runs`` for handles in the search's order (by angle, then
    row): a table per angle keyed by (s0, s1 - s0) follows each open run, so
    no sort is needed. Returns the kept indices, ascending."""
    n = ang.size
    run = np.empty(n, np.int64)        # run of each handle
    ordinal = np.empty(n, np.int64)    # its place in the run
    length = np.zeros(n, np.int64)     # per run
    n_runs = 0
    s_max = 1
    for a in range(n_cols.size):
        s_max = max(s_max, n_cols[a])
    width = max_span + 1
    last_row = np.empty(s_max * width, np.int64)
    last_z = np.empty(s_max * width, np.float64)
    last_run = np.empty(s_max * width, np.int64)
    cur = -1
    for h in range(n):
        if ang[h] != cur:
            cur = ang[h]
            last_row[:] = -2
        key = s0[h] * width + (s1[h] - s0[h])
        zz = np.float64(z[h])
        if last_row[key] == row[h] - 1 and abs(zz - last_z[key]) <= dz:
            r = last_run[key]
        else:
            r = n_runs
            n_runs += 1
            last_run[key] = r
        ordinal[h] = length[r]
        length[r] += 1
        run[h] = r
        last_row[key] = row[h]
        last_z[key] = zz
    keep = np.empty(n_runs, np.int64)
    k = 0
    for h in range(n):
        if ordinal[h] == (length[run[h]] - 1) // 2:
            keep[k] = h
            k += 1
    return keep[:k]


def centred_on(mask, grid: Grid, x, y) -> np.ndarray:
    """mask (ny, nx) bool at the nearest cell of each point (x, y) (N,) m,
    clipped to the grid: (N,) bool."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != grid.shape:
        raise ValueError(f"unknown must have shape {grid.shape}, got {mask.shape}")
    i, j = grid.to_cell(x, y)
    i = np.clip(np.rint(i).astype(np.int64), 0, grid.ny - 1)
    j = np.clip(np.rint(j).astype(np.int64), 0, grid.nx - 1)
    return mask[i, j]


class HandleFinder:
    """Closed-handle search over ``n_angles`` closing directions in [0, pi).

    For angle a the heightmap is resampled (nearest cell) on a grid rotated so
    that the closing direction (cos a, sin a) runs along rows; the rotated
    grid covers the working area, cells outside it are off the map (no finger
    can go there, no handle may use them). Built once: per rotated row the
    cells on the map (an interval, the map being a rectangle), their
    heightmap indices, and the *valid* cells, where the whole finger
    footprint is on the map; the search only touches those.
    """

    def __init__(self, grid: Grid, gripper: GripperModel, n_angles: int = 16) -> None:
        if n_angles < 1:
            raise ValueError(f"n_angles must be >= 1, got {n_angles}")
        if abs(gripper.cell - grid.cell) > 1e-12:
            raise ValueError(f"gripper model cell {gripper.cell} m != grid cell {grid.cell} m")
        self.grid, self.gripper, self.n_angles = grid, gripper, n_angles
        self.angles = np.arange(n_angles) * (math.pi / n_angles)
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        x_lo, x_hi, y_lo, y_hi = grid.extent
        self.centre = (0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi))
        kt, kw = gripper.thickness_cells // 2, gripper.width_cells // 2
        rows, cols, tabs, los, his, vlos, vhis = [], [], [], [], [], [], []
        for a in self.angles:
            c, s = math.cos(a), math.sin(a)
            S = math.ceil(grid.nx * abs(c) + grid.ny * abs(s) - 1e-9)
            R = math.ceil(grid.nx * abs(s) + grid.ny * abs(c) - 1e-9)
            x, y = self.rotated_to_gantry(a, *np.meshgrid(np.arange(R), np.arange(S),
                                                          indexing="ij"), R, S)
            i, j = grid.to_cell(x, y)
            i, j = np.rint(i).astype(np.int64), np.rint(j).astype(np.int64)
            inside = (i >= 0) & (i < grid.ny) & (j >= 0) & (j < grid.nx)
            n_in = inside.sum(axis=1)
            lo = np.where(n_in > 0, np.argmax(inside, axis=1), S)
            hi = np.where(n_in > 0, lo + n_in, 0)
            if not np.array_equal(inside, (np.arange(S) >= lo[:, None])
                                  & (np.arange(S) < hi[:, None])):
                raise AssertionError("a rotated row crosses the map in more than one interval")
            # valid line cells: the footprint (rows r -/+ kw, cells s -/+ kt) on the map
            vlo = np.full(R, S, np.int64)
            vhi = np.zeros(R, np.int64)
            for r in range(kw, R - kw):
                vlo[r] = lo[r - kw:r + kw + 1].max() + kt
                vhi[r] = hi[r - kw:r + kw + 1].min() - kt
            rows.append(R)
            cols.append(S)
            tabs.append((i * grid.nx + j)[inside])
            los.append(lo)
            his.append(hi)
            vlos.append(vlo)
            vhis.append(np.maximum(vhi, vlo))
        self._rows = np.asarray(rows, np.int64)
        self._cols = np.asarray(cols, np.int64)
        self._row_off = np.concatenate([[0], np.cumsum(self._rows)[:-1]]).astype(np.int64)
        self._lo = np.concatenate(los).astype(np.int64)
        self._hi = np.concatenate(his).astype(np.int64)
        self._vlo = np.concatenate(vlos).astype(np.int64)
        self._vhi = np.concatenate(vhis).astype(np.int64)
        self._tab = np.concatenate(tabs).astype(np.int32)
        self._tab_off = np.concatenate([[0], np.cumsum(self._hi - np.minimum(self._lo, self._hi))
                                        [:-1]]).astype(np.int64)
        # at most one handle per valid cell: angle a writes from _start[a]
        per_angle = np.add.reduceat(self._vhi - self._vlo, self._row_off)
        self._start = np.concatenate([[0], np.cumsum(per_angle)[:-1]]).astype(np.int64)
        self._cap = int(per_angle.sum())
        self._cells = int(np.max(self._rows * self._cols))
        self._local = threading.local()

    def rotated_to_gantry(self, angle: float, r, s, R: int, S: int):
        """Gantry (x, y) of rotated (row r, col s) in a rotated grid of R x S cells."""
        c, sn = math.cos(angle), math.sin(angle)
        cell = self.grid.cell
        ds = (np.asarray(s, dtype=np.float64) - 0.5 * (S - 1)) * cell
        dr = (np.asarray(r, dtype=np.float64) - 0.5 * (R - 1)) * cell
        return self.centre[0] + ds * c - dr * sn, self.centre[1] + ds * sn + dr * c

    def _buffers(self) -> dict[str, np.ndarray]:
        """This thread's output columns, room for one handle per valid cell.

        Kept between calls: fresh arrays of that size cost more in page faults
        than the search itself; only the pages written are ever resident.
        """
        bufs = getattr(self._local, "bufs", None)
        if bufs is None:
            cap = self._cap
            bufs = {"scratch": np.empty((numba.config.NUMBA_NUM_THREADS, 3, self._cells),
                                        np.float32)}
            bufs.update({k: np.empty(cap, np.int32) for k in ("ang", "row", "s0", "s1")})
            bufs.update({k: np.empty(cap, np.float64) for k in ("x", "y", "opening")})
            bufs.update({k: np.empty(cap, np.float32) for k in ("z", "weight", "top")})
            self._local.bufs = bufs
        return bufs

    def search(self, hm, unknown=None, *, min_weight: float = 0.0,
               min_rise: float = 0.0) -> dict[str, np.ndarray]:
        """Every closed handle of hm (ny, nx) m as columns (N,): ``ang`` (angle
        index), ``row``, ``s0``, ``s1`` (rotated-grid cells), ``x``, ``y``,
        ``z``, ``opening``, ``weight`` and ``top`` (the interior's highest
        max-filtered height, m); see ``find_handles``."""
        g = self.grid
        hm = np.asarray(hm)
        if hm.shape != g.shape:
            raise ValueError(f"heightmap must have shape {g.shape}, got {hm.shape}")
        flat = np.nan_to_num(hm.astype(np.float32, copy=False).ravel(), nan=OFF_MAP)
        if unknown is None:
            unk = np.zeros((1, 1), np.bool_)
        else:
            unk = np.asarray(unknown, dtype=bool)
            if unk.shape != g.shape:
                raise ValueError(f"unknown must have shape {g.shape}, got {unk.shape}")
        cols = self._buffers()
        counts = np.zeros(self.n_angles, np.int64)
        gm = self.gripper
        with section():
            _search(flat, unk, self._tab, self._tab_off, self._row_off, self._lo, self._hi,
                    self._vlo, self._vhi, self._rows, self._cols, self._cos, self._sin,
                    self.centre[0], self.centre[1], g.x0, g.y0, g.cell, g.ny, g.nx,
                    gm.thickness_cells, gm.width_cells, gm.max_span(),
                    np.float32(min_weight), np.float32(min_rise), unknown is not None,
                    cols["scratch"], self._start, counts, cols["ang"], cols["row"], cols["s0"],
                    cols["s1"], cols["x"], cols["y"], cols["z"], cols["opening"],
                    cols["weight"], cols["top"])
        parts = [slice(s, s + c) for s, c in zip(self._start, counts)]
        return {k: np.concatenate([v[p] for p in parts]) for k, v in cols.items()
                if k != "scratch"}

    def __call__(self, hm, unknown=None, *, min_weight: float = 0.0,
                 min_rise: float = 0.0, merge_rows: bool = False,
                 merge_dz: float = 0.005, with_top: bool = False):
        """Closed handles of hm (ny, nx) m; see ``find_handles``."""
        # merging sees every handle; those centred on unknown cells go after it
        c = self.search(hm, None if merge_rows else unknown, min_weight=min_weight,
                        min_rise=min_rise)
        if merge_rows and c["x"].size:
            keep = _merge_runs_nb(c["ang"], c["row"], c["s0"], c["s1"], c["z"], self._cols,
                                  self.gripper.max_span(), float(merge_dz))
            if unknown is not None:
                keep = keep[~centred_on(unknown, self.grid, c["x"][keep], c["y"][keep])]
            c = {k: v[keep] for k, v in c.items()}
        n = c["x"].size
        out = Handles(x=c["x"], y=c["y"], z=c["z"], angle=self.angles[c["ang"]],
                      opening=c["opening"], extra=np.zeros(n), weight=c["weight"])
        return (out, c["top"].astype(np.float64)) if with_top else out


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
                 merge_dz: float = 0.005, with_top: bool = False):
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
    are cached per (grid, gripper, n_angles). ``with_top``: return (handles,
    top (N,) m), top the highest max-filtered height between the contacts.
    """
    if not min_rise >= 0 or not min_weight >= 0:
        raise ValueError(f"min_rise and min_weight must be >= 0 m, got {min_rise}, "
                         f"{min_weight}")
    return _finder(grid, gripper, n_angles)(hm, unknown, min_weight=min_weight,
                                            min_rise=min_rise, merge_rows=merge_rows,
                                            merge_dz=merge_dz, with_top=with_top)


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
    return handles.take(sample_index(handles.weight, n, rng, weight_cap=weight_cap))


def sample_index(weight, n: int, rng: np.random.Generator | None, *,
                 weight_cap: float | None = WEIGHT_CAP) -> np.ndarray:
    """The sorted indices (<= n,) ``sample_handles`` draws from weights (N,)."""
    if rng is None:
        raise ValueError("sample_handles needs a seeded numpy Generator (rng=...)")
    w = np.asarray(weight, dtype=np.float64)
    if weight_cap is not None:
        w = np.minimum(w, weight_cap)
    pos = np.flatnonzero(w > 0)
    if pos.size <= n:
        return pos
    keys = np.log(rng.random(pos.size)) / w[pos]
    return np.sort(pos[np.argpartition(keys, pos.size - n)[pos.size - n:]])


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


@numba.njit(cache=True, nogil=True)
def _extras_ok(hx, hy, ca, sa, span, z, lifts, lift_o, ks, ok, hm, x0, y0, cell, T, Wc,
               margin, tol):  # pragma: no cover - compiled
    """``allowed_extra_mask`` on ``line_profiles``, per handle, in one pass.

    ok (N, E) arrives with o + e <= max_opening and is and-ed with the sweep
    rule; lifts[n, k] = lift(o + 2 k cell), lift_o[n] = lift(o) of handle n. The line
    profile is computed exactly as ``line_profiles`` does (nearest cells of
    a Wc-wide strip, max across, then max over T along), on the handle's own
    length span + 2 margin + 1.
    """
    ny, nx = hm.shape
    kt = T // 2
    kw = Wc // 2
    n_max = 0
    for n in range(span.size):
        n_max = max(n_max, span[n])
    K_max = n_max + 2 * margin + 1
    raw = np.empty(K_max + 2 * kt, np.float64)
    prof = np.empty(K_max, np.float64)
    for n in range(span.size):
        K = span[n] + 2 * margin + 1
        c = ca[n]
        s = sa[n]
        for a in range(K + 2 * kt):
            off = ((a - kt - margin) - 0.5 * span[n]) * cell
            m = -np.inf
            for w in range(Wc):
                acr = (w - kw) * cell
                x = hx[n] + off * c - acr * s
                y = hy[n] + off * s + acr * c
                i = int(np.rint((y - y0) / cell - 0.5))
                j = int(np.rint((x - x0) / cell - 0.5))
                inside = i >= 0 and i < ny and j >= 0 and j < nx
                m = max(m, hm[i, j] if inside else 1000.0)     # 1000 m: OFF_MAP
            raw[a] = m
        for k in range(K):
            m = raw[k]
            for t in range(1, T):
                m = max(m, raw[k + t])
            prof[k] = m
        s0 = margin
        s1 = margin + span[n]
        for q in range(ks.size):
            if not ok[n, q]:
                continue
            k = ks[q]
            good = s0 - k >= 0 and s1 + k < K
            for st in range(k + 1):
                if not good:
                    break
                tip = z[n] + lifts[n, st] - lift_o[n] + tol
                good = prof[s0 - st] <= tip and prof[s1 + st] <= tip
            ok[n, q] = good
    return ok


def allowed_extras(handles: Handles, hm, grid: Grid, gripper: GripperModel, *,
                   tol: float = 0.0) -> np.ndarray:
    """(N, E) bool: which of ``gripper.extra_openings`` each handle allows.

    The rule of ``GripperModel.allowed_extra_openings`` on the handle's
    ``line_profiles`` (tested equal to them), computed per handle in one
    compiled pass without the (N, K) profiles.
    """
    n = len(handles)
    e = np.asarray(gripper.extra_openings)
    if n == 0:
        return np.zeros((0, e.size), bool)
    margin = math.ceil(max(gripper.extra_openings) / (2 * grid.cell)) + 1
    span = gripper.span_of_opening(handles.opening)
    o = gripper.opening_of_span(span)
    ks = np.asarray([round(v / (2.0 * grid.cell)) for v in e], np.int64)
    steps = np.arange(int(ks.max()) + 1)
    lift_o = np.ascontiguousarray(gripper.lift(o), dtype=np.float64)
    lifts = np.ascontiguousarray(gripper.lift(o[:, None] + 2.0 * steps * grid.cell),
                                 dtype=np.float64)
    ok = np.ascontiguousarray(o[:, None] + e[None, :] <= gripper.max_opening + 1e-9)
    return _extras_ok(handles.x, handles.y, np.cos(handles.angle), np.sin(handles.angle),
                      np.ascontiguousarray(span, np.int64), handles.z, lifts, lift_o, ks, ok,
                      np.ascontiguousarray(hm, dtype=np.float64), grid.x0, grid.y0,
                      grid.cell, gripper.thickness_cells, gripper.width_cells, margin,
                      float(tol))


def expand_extra_openings(handles: Handles, hm, grid: Grid, gripper: GripperModel,
                          *, tol: float = 0.0, return_index: bool = False):
    """Each handle repeated once per extra opening it allows (extra set to it).

    Uses the rule of GripperModel.allowed_extra_openings on the handle's
    max-filtered line profile (``allowed_extras``); e = 0 is kept whenever
    the opening fits max_opening. ``return_index``: also return each
    candidate's handle (index into ``handles``).
    """
    if len(handles) == 0:
        return (handles, np.zeros(0, np.int64)) if return_index else handles
    ok = allowed_extras(handles, hm, grid, gripper, tol=tol)
    idx, q = np.nonzero(ok)
    idx = np.asarray(idx, dtype=np.int64)
    out = handles.take(idx)
    out.extra = np.asarray(gripper.extra_openings, dtype=np.float64)[q]
    return (out, idx) if return_index else out
