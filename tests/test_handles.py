"""Closed handles: oracle on lines, geometry on a box, weights, sampling, extra openings."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic import Box, random_pile, true_heightmap

from zenpickd.gripper import GripperModel
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles import (
    closed_handles_on_line,
    closed_handles_on_line_reference,
    expand_extra_openings,
    find_handles,
    line_profiles,
    sample_handles,
)
from zenpickd.perception.handles_types import Handles

GRID = Grid()
GRIPPER = GripperModel()


def brute_force(h) -> np.ndarray:
    h = list(h)
    out = [(i, j) for i in range(len(h)) for j in range(i + 2, len(h))
           if all(h[i] < h[s] > h[j] for s in range(i + 1, j))]
    return np.asarray(out, dtype=np.int64).reshape(-1, 2)


def check_line(h):
    want = brute_force(h)
    np.testing.assert_array_equal(closed_handles_on_line_reference(h), want)
    np.testing.assert_array_equal(closed_handles_on_line(np.asarray(h, float)), want)


@settings(max_examples=1500, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=0, max_size=40))
def test_line_equals_brute_force_small_integers(h):
    check_line(h)                     # plateaus and equal heights are common here


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1, 1, allow_nan=False, width=32), min_size=0, max_size=60))
def test_line_equals_brute_force_floats(h):
    check_line(h)


@pytest.mark.parametrize("h", [
    [], [1.0], [1.0, 2.0], [0, 1, 0], [0, 1, 1, 0], [2, 2, 2, 2], list(range(20)),
    list(range(20, 0, -1)), [0, 5, 0, 5, 0, 5, 0], [0, 1, 2, 3, 2, 1, 0],
    [3, 0, 3, 0, 3], [0, 2, 1, 2, 0], [0, 1, 2, 1, 2, 1, 0], [1, 3, 3, 1],
])
def test_line_adversarial(h):
    check_line(h)


def test_nested_bumps_have_all_pairs():
    # 0 1 2 1 0: the bump (0, 4) and the inner (1, 3)
    np.testing.assert_array_equal(closed_handles_on_line([0, 1, 2, 1, 0]), [[0, 4], [1, 3]])


def test_box_handles_land_on_its_sides():
    box = Box(0.75, 0.50, lx=0.10, ly=0.20, h=0.10)      # cells x 140..159, y 80..119
    hm = true_heightmap([box], GRID).astype(np.float32)
    H = find_handles(hm, GRID, GRIPPER, n_angles=16)
    a0 = np.isclose(H.angle, 0.0)
    a90 = np.isclose(H.angle, np.pi / 2)
    # openings are between the fingers' inner faces: exactly the box width
    assert a0.sum() > 0 and np.allclose(H.opening[a0], 0.10)
    assert a90.sum() > 0 and np.allclose(H.opening[a90], 0.20)
    assert np.allclose(H.x[a0], 0.75) and np.allclose(H.y[a90], 0.50)
    # lines whose finger (6.5 cm wide) still overlaps the box: |y - 0.5| < 0.1 + 0.0325
    assert np.all(np.abs(H.y[a0] - 0.5) < 0.1 + 0.0325)
    assert np.all(np.abs(H.x[a90] - 0.75) < 0.05 + 0.0325)
    assert np.allclose(H.z, 0.0) and np.allclose(H.weight, 0.2)
    # no handle is wider than the gripper opens
    assert H.opening.max() <= GRIPPER.max_opening + 1e-9


def test_too_wide_box_has_no_handle_across_it():
    box = Box(0.75, 0.50, lx=0.40, ly=0.10, h=0.10)      # 40 cm > 30 cm max opening
    H = find_handles(true_heightmap([box], GRID), GRID, GRIPPER)
    assert not np.any(np.isclose(H.angle, 0.0))
    assert np.any(np.isclose(H.angle, np.pi / 2))


def test_weight_on_a_hand_computed_line():
    # one row heightmap profile: belt 0, step 0.03, top 0.05, step down 0.02, belt 0.01
    g = Grid(nx=60, ny=40)
    hm = np.zeros(g.shape, np.float32)
    hm[:, 20:40] = 0.05
    hm[:, 20] = 0.03
    hm[:, 40:] = 0.01
    hm[:, 39] = 0.02
    H = find_handles(hm, g, GRIPPER, n_angles=1)
    # max filter (5 cells along): h(s0)=0 at s0=17, h(s0+1)=0.03 at 18;
    # h(s1)=0.01 at s1=42, h(s1-1)=0.02 at 41
    main = H.take(np.isclose(H.opening, (42 - 17 - 5) * g.cell))
    assert len(main) > 0
    np.testing.assert_allclose(main.weight, (0.03 - 0.0) + (0.02 - 0.01), atol=1e-6)
    np.testing.assert_allclose(main.z, 0.01, atol=1e-6)


def test_sampling_prefers_heavy_handles_and_is_seeded():
    n = 1000
    w = np.where(np.arange(n) < 10, 1.0, 1e-3)
    hs = Handles(x=np.arange(n), y=np.zeros(n), z=np.zeros(n), angle=np.zeros(n),
                 opening=np.full(n, 0.1), extra=np.zeros(n), weight=w)
    s1 = sample_handles(hs, 20, np.random.default_rng(3), weight_cap=None)
    s2 = sample_handles(hs, 20, np.random.default_rng(3), weight_cap=None)
    np.testing.assert_array_equal(s1.x, s2.x)
    assert len(np.unique(s1.x)) == 20                     # without replacement
    assert np.count_nonzero(s1.x < 10) >= 8               # the 10 heavy ones dominate
    assert len(sample_handles(hs.take(np.arange(5)), 20, np.random.default_rng(0))) == 5


def test_extra_openings_respect_max_opening_and_neighbours():
    box = Box(0.75, 0.50, lx=0.10, ly=0.10, h=0.10)
    hm = true_heightmap([box], GRID)
    H = find_handles(hm, GRID, GRIPPER, n_angles=2)
    H = H.take(np.isclose(H.angle, 0.0) & np.isclose(H.y, 0.5, atol=0.003))
    E = expand_extra_openings(H, hm, GRID, GRIPPER)
    assert set(np.round(E.extra, 3)) == set(GRIPPER.extra_openings)   # free all round
    # a 4 cm tall neighbour 2.5 cm beside the box's right side: the finger's
    # sweep from a wide opening would come down on it
    near = Box(0.75 + 0.05 + 0.025 + 0.02, 0.50, lx=0.04, ly=0.10, h=0.04)
    hm2 = true_heightmap([box, near], GRID)
    E2 = expand_extra_openings(H, hm2, GRID, GRIPPER)
    assert 0.0 in E2.extra and 0.08 not in E2.extra
    assert np.all(E2.opening + E2.extra <= GRIPPER.max_opening + 1e-9)
    # a wide handle only gets the extras that still fit the max opening
    wide = Box(0.75, 0.50, lx=0.27, ly=0.10, h=0.10)
    hw = true_heightmap([wide], GRID)
    Hw = find_handles(hw, GRID, GRIPPER, n_angles=2)
    Hw = Hw.take(np.isclose(Hw.angle, 0.0) & np.isclose(Hw.opening, 0.27))
    Ew = expand_extra_openings(Hw, hw, GRID, GRIPPER)
    assert set(np.round(Ew.extra, 3)) == {0.0, 0.02}


def test_vectorised_extras_match_the_per_handle_rule():
    hm = true_heightmap(random_pile(np.random.default_rng(7), 20, GRID), GRID)
    H = sample_handles(find_handles(hm, GRID, GRIPPER), 100, np.random.default_rng(1))
    prof, s0, s1 = line_profiles(H, hm, GRID, GRIPPER, margin=9)
    mask = GRIPPER.allowed_extra_mask(prof, s0, s1, H.z)
    for k in range(len(H)):
        e = GRIPPER.allowed_extra_openings(prof[k], int(s0[k]), int(s1[k]), float(H.z[k]))
        np.testing.assert_allclose(np.asarray(GRIPPER.extra_openings)[mask[k]], e)
    # every handle's profile puts its contacts where find_handles saw them
    np.testing.assert_allclose(np.maximum(prof[np.arange(len(H)), s0],
                                          prof[np.arange(len(H)), s1]), H.z, atol=1e-6)


def test_pile_handles_are_inside_and_sane():
    hm = true_heightmap(random_pile(np.random.default_rng(8), 25, GRID), GRID)
    H = find_handles(hm, GRID, GRIPPER)
    assert len(H) > 1000
    x_lo, x_hi, y_lo, y_hi = GRID.extent
    assert np.all((H.x > x_lo) & (H.x < x_hi) & (H.y > y_lo) & (H.y < y_hi))
    assert np.all(H.weight > 0) and np.all((H.angle >= 0) & (H.angle < np.pi))
    unknown = np.zeros(GRID.shape, bool)
    unknown[:, :150] = True
    Hk = find_handles(hm, GRID, GRIPPER, unknown=unknown)
    assert 0 < len(Hk) < len(H) and np.all(Hk.x > 0.745)


# --- the rise filter: material must rise between the fingers ---------------


def rise_filtered_brute_force(h, min_rise):
    h = np.asarray(h, float)
    pairs = brute_force(h)
    keep = [(i, j) for i, j in pairs if h[i + 1:j].max() - max(h[i], h[j]) >= min_rise]
    return np.asarray(keep, dtype=np.int64).reshape(-1, 2)


@settings(max_examples=400, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=0, max_size=40), st.integers(0, 5))
def test_rise_filter_equals_brute_force_plus_filter(h, r):
    np.testing.assert_array_equal(closed_handles_on_line(np.asarray(h, float), min_rise=r),
                                  rise_filtered_brute_force(h, r))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 1, allow_nan=False, width=32), min_size=0, max_size=60),
       st.floats(0, 0.5))
def test_rise_filter_equals_brute_force_floats(h, r):
    np.testing.assert_array_equal(closed_handles_on_line(np.asarray(h, float), min_rise=r),
                                  rise_filtered_brute_force(h, r))


def test_rise_filter_zero_is_the_plain_definition():
    h = np.random.default_rng(0).random(200)
    np.testing.assert_array_equal(closed_handles_on_line(h, min_rise=0.0), brute_force(h))


def _noisy_heightmap(boxes, seed):
    from synthetic import oblique_camera, render_boxes

    from zenpickd.perception.heightmap import HeightmapProjector

    cam = oblique_camera()
    depth = render_boxes(boxes, cam, noise_rng=np.random.default_rng(seed))
    return HeightmapProjector(cam.calibration(), GRID, cam.shape)(depth)


@pytest.mark.parametrize("seed", [1, 2])
def test_flat_noisy_belt_has_almost_no_handles_but_a_box_on_it_has(seed):
    from zenpickd.perception.denoise import median3

    hm, unk = _noisy_heightmap([], seed)
    plain = find_handles(hm, GRID, GRIPPER, unknown=unk, min_rise=0.0)
    assert len(plain) > 100_000                  # every noise ripple closes a handle
    flat = find_handles(median3(hm), GRID, GRIPPER, unknown=unk)
    assert len(flat) <= 20
    box = Box(0.75, 0.50, lx=0.10, ly=0.20, h=0.10)
    hb, ub = _noisy_heightmap([box], seed)
    H = find_handles(median3(hb), GRID, GRIPPER, unknown=ub)
    assert len(H) > 2000
    # they grasp the box or its shadow (unknown cells at their maximum
    # possible height, ~9 cm behind the box, away from the camera at y < 0)
    on_box = ((np.abs(H.x - 0.75) < 0.05 + 0.04) & (H.y > 0.4 - 0.04)
              & (H.y < 0.6 + 0.09 + 0.04))
    assert on_box.mean() > 0.95
    a0 = np.isclose(H.angle, 0.0)
    # the box is 10 cm along x; noisy edge points spill a cell or two beyond its faces
    assert 0.09 <= np.median(H.opening[a0]) <= 0.13
    assert np.all(H.z < 0.1)


def test_median3_equals_scipy():
    from scipy import ndimage

    from zenpickd.perception.denoise import median3

    a = np.random.default_rng(3).random((37, 23)).astype(np.float32)
    np.testing.assert_array_equal(median3(a), ndimage.median_filter(a, 3, mode="nearest"))


def test_merge_rows_keeps_one_per_run_of_the_same_grasp():
    box = Box(0.75, 0.50, lx=0.10, ly=0.20, h=0.10)
    hm = true_heightmap([box], GRID)
    H = find_handles(hm, GRID, GRIPPER, n_angles=2)
    M = find_handles(hm, GRID, GRIPPER, n_angles=2, merge_rows=True)
    # noise-free box: one grasp per angle, at the box's centre line
    for a, w in ((0.0, 0.10), (np.pi / 2, 0.20)):
        m = np.isclose(M.angle, a)
        assert m.sum() == 1 and np.isclose(M.opening[m][0], w)
        assert np.isclose(M.x[m][0], 0.75, atol=0.003) and np.isclose(M.y[m][0], 0.5, atol=0.003)
    assert len(H) > 30 * len(M)


def test_sampling_caps_shadow_cliff_weights():
    """A contact beside an unknown cell (0.6 m max-possible height) must not
    outweigh real edges: capped, 10 cliffs among 990 edges get ~1 % of draws."""
    n = 1000
    w = np.where(np.arange(n) < 10, 1.2, 0.10)
    hs = Handles(x=np.arange(n), y=np.zeros(n), z=np.zeros(n), angle=np.zeros(n),
                 opening=np.full(n, 0.1), extra=np.zeros(n), weight=w)
    capped = sample_handles(hs, 200, np.random.default_rng(0))
    plain = sample_handles(hs, 200, np.random.default_rng(0), weight_cap=None)
    assert np.count_nonzero(capped.x < 10) <= 6
    assert np.count_nonzero(plain.x < 10) >= 7
    assert capped.weight.max() == pytest.approx(1.2)   # handles keep their weights


# --- the compiled search against a plain per-angle reference ---------------


def reference_find_handles(hm, grid, gripper, n_angles, unknown, min_rise, min_weight):
    """The documented search, written plainly: per angle, the nearest-cell
    rotated grid (off-map cells at OFF_MAP), a scipy max filter with the
    finger footprint, the brute-force-tested line search on every row, the
    span / off-map / rise / weight filters, then the unknown filter.
    Returns sorted rows (angle index, x, y, z, opening, weight)."""
    import math

    from scipy import ndimage

    from zenpickd.perception.handles import OFF_MAP, HandleFinder

    hf = HandleFinder(grid, gripper, n_angles)         # for rotated_to_gantry only
    flat = np.append(np.nan_to_num(np.asarray(hm, np.float32).ravel(), nan=OFF_MAP), OFF_MAP)
    T, Wc = gripper.thickness_cells, gripper.width_cells
    rows = []
    for a, theta in enumerate(hf.angles):
        c, s = math.cos(theta), math.sin(theta)
        S = math.ceil(grid.nx * abs(c) + grid.ny * abs(s) - 1e-9)
        R = math.ceil(grid.nx * abs(s) + grid.ny * abs(c) - 1e-9)
        x, y = hf.rotated_to_gantry(theta, *np.meshgrid(np.arange(R), np.arange(S),
                                                        indexing="ij"), R, S)
        i, j = grid.to_cell(x, y)
        i, j = np.rint(i).astype(np.int64), np.rint(j).astype(np.int64)
        inside = (i >= 0) & (i < grid.ny) & (j >= 0) & (j < grid.nx)
        img = flat[np.where(inside, i * grid.nx + j, grid.ny * grid.nx)]
        line = ndimage.maximum_filter(img, size=(Wc, T), mode="constant", cval=OFF_MAP)
        for r in range(R):
            h = line[r]
            for s0, s1 in closed_handles_on_line(h.astype(np.float64)):
                if s1 - s0 > gripper.max_span() or np.any(h[s0:s1 + 1] >= OFF_MAP):
                    continue
                z = max(h[s0], h[s1])
                if h[s0 + 1:s1].max() - z < np.float32(min_rise):
                    continue
                w = (h[s0 + 1] - h[s0]) + (h[s1 - 1] - h[s1])
                if w < np.float32(min_weight):
                    continue
                ds = (0.5 * (s0 + s1) - 0.5 * (S - 1)) * grid.cell
                dr = (r - 0.5 * (R - 1)) * grid.cell
                rows.append((a, hf.centre[0] + ds * c - dr * s, hf.centre[1] + ds * s + dr * c,
                             z, gripper.opening_of_span(s1 - s0), w))
    out = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    if unknown is not None and len(out):
        ci, cj = grid.to_cell(out[:, 1], out[:, 2])
        ci = np.clip(np.rint(ci).astype(np.int64), 0, grid.ny - 1)
        cj = np.clip(np.rint(cj).astype(np.int64), 0, grid.nx - 1)
        out = out[~np.asarray(unknown)[ci, cj]]
    return out[np.lexsort(out.T[::-1])]


def as_rows(H: Handles, n_angles: int) -> np.ndarray:
    a = np.rint(H.angle / (np.pi / n_angles))
    out = np.stack([a, H.x, H.y, H.z, H.opening, H.weight], axis=1)
    return out[np.lexsort(out.T[::-1])]


def small_scene(seed: int, grid: Grid):
    rng = np.random.default_rng(seed)
    hm = true_heightmap(random_pile(rng, int(rng.integers(1, 8)), grid, margin=0.02),
                        grid).astype(np.float32)
    hm += rng.normal(0, 0.003, hm.shape).astype(np.float32)
    if rng.random() < 0.5:
        hm[rng.integers(0, grid.ny), :] = np.nan              # a line of NaN cells
    unknown = rng.random(grid.shape) < 0.05 if rng.random() < 0.5 else None
    return hm, unknown


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_angles=st.sampled_from([1, 2, 3, 5, 16]),
       nx=st.integers(20, 90), ny=st.integers(20, 70),
       min_rise=st.sampled_from([0.0, 0.004, 0.01]),
       min_weight=st.sampled_from([0.0, 0.003]))
def test_search_equals_the_plain_reference(seed, n_angles, nx, ny, min_rise, min_weight):
    """The compiled search (valid cells only, van Herk across, runs of equal
    heights, branch-free emission, angles in parallel) finds exactly what the
    plain definition finds: the same handles, bit for bit."""
    grid = Grid(nx=nx, ny=ny)
    hm, unknown = small_scene(seed, grid)
    got = find_handles(hm, grid, GRIPPER, n_angles=n_angles, unknown=unknown,
                       min_rise=min_rise, min_weight=min_weight)
    want = reference_find_handles(hm, grid, GRIPPER, n_angles, unknown, min_rise, min_weight)
    np.testing.assert_array_equal(as_rows(got, n_angles), want)


def test_search_on_the_full_grid_equals_the_reference_and_any_thread_count():
    import numba

    hm = true_heightmap(random_pile(np.random.default_rng(4), 25, GRID), GRID)
    hm = (hm + np.random.default_rng(5).normal(0, 0.002, hm.shape)).astype(np.float32)
    want = reference_find_handles(hm, GRID, GRIPPER, 16, None, 0.01, 0.0)
    assert len(want) > 1000
    before = numba.get_num_threads()
    try:
        for threads in range(1, numba.config.NUMBA_NUM_THREADS + 1):
            numba.set_num_threads(threads)
            got = find_handles(hm, GRID, GRIPPER, min_rise=0.01)
            np.testing.assert_array_equal(as_rows(got, 16), want)
    finally:
        numba.set_num_threads(before)


def test_a_barrier_cell_splits_the_line():
    from zenpickd.perception.handles import OFF_MAP

    h = np.array([0, 2, 0, 1, 3, float(OFF_MAP), 0, 5, 1, 0, 2, 0], float)
    want = np.concatenate([brute_force(h[:5]), brute_force(h[6:]) + 6])
    want = want[np.lexsort(want.T[::-1])]
    np.testing.assert_array_equal(closed_handles_on_line(h), want)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), min_rise=st.sampled_from([0.0, 0.01]))
def test_compiled_row_merge_equals_the_sorted_reference(seed, min_rise):
    from zenpickd.perception.handles import _finder, _merge_runs_nb, merge_row_runs

    grid = Grid(nx=80, ny=60)
    hm, _ = small_scene(seed, grid)
    f = _finder(grid, GRIPPER, 4)
    c = f.search(hm, None, min_rise=min_rise)
    for dz in (0.0, 0.002, 0.005):
        np.testing.assert_array_equal(
            _merge_runs_nb(c["ang"], c["row"], c["s0"], c["s1"], c["z"], f._cols,
                           GRIPPER.max_span(), dz),
            merge_row_runs(c["ang"], c["row"], c["s0"], c["s1"], c["z"], dz))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), tol=st.sampled_from([0.0, 0.003]))
def test_compiled_extras_equal_the_vectorised_rule(seed, tol):
    """allowed_extras (one compiled pass) equals allowed_extra_mask on
    line_profiles for every handle, also beside the map's edges."""
    from zenpickd.gripper import GripperModel
    from zenpickd.perception.handles import allowed_extras

    rng = np.random.default_rng(seed)
    hm = true_heightmap(random_pile(rng, 20, GRID, margin=0.0), GRID)
    H = sample_handles(find_handles(hm, GRID, GRIPPER, min_rise=0.0), 150, rng)
    for gm in (GRIPPER, GripperModel(extra_openings=(0.0, 0.01, 0.05, 0.12))):
        margin = int(np.ceil(max(gm.extra_openings) / (2 * GRID.cell))) + 1
        prof, s0, s1 = line_profiles(H, hm, GRID, gm, margin=margin)
        np.testing.assert_array_equal(allowed_extras(H, hm, GRID, gm, tol=tol),
                                      gm.allowed_extra_mask(prof, s0, s1, H.z, tol=tol))


def test_with_top_reports_the_interior_maximum():
    box = Box(0.75, 0.50, lx=0.10, ly=0.20, h=0.10)
    hm = true_heightmap([box], GRID).astype(np.float32)
    H, top = find_handles(hm, GRID, GRIPPER, n_angles=4, with_top=True)
    assert len(top) == len(H) > 0
    np.testing.assert_allclose(top, 0.10, atol=1e-6)       # the box top between the fingers
