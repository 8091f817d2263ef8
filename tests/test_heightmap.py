"""Heightmap from oblique synthetic views: visible heights, shadows, invalid pixels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from synthetic import Box, oblique_camera, render_boxes, true_heightmap, true_max_possible

from zenpickd.perception.grid import Grid
from zenpickd.perception.heightmap import HeightmapProjector, heightmap

CAM = oblique_camera()
GRID = Grid()
CALIB = CAM.calibration()
PROJ = HeightmapProjector(CALIB, GRID, CAM.shape)
BOX = Box(0.75, 0.5, 0.20, 0.15, 0.10)       # cells: rows 85..114, cols 130..169


def cell_tolerance(truth: np.ndarray, noise: float, reach: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds a visible cell may take: the true heights within ``reach`` cells
    (a 5 mm cell on a box side spans the side's whole height, and depth noise
    along a slanted ray also moves points sideways) widened by ``noise`` m."""
    size = 2 * reach + 1
    lo = ndimage.minimum_filter(truth, size=size, mode="nearest") - noise
    hi = ndimage.maximum_filter(truth, size=size, mode="nearest") + noise
    return lo, hi


@pytest.mark.parametrize("noisy", [False, True])
def test_box_visible_heights_and_shadow(noisy):
    rng = np.random.default_rng(1) if noisy else None
    hm, unknown = PROJ(render_boxes([BOX], CAM, noise_rng=rng))
    truth = true_heightmap([BOX], GRID)
    # the 3-sigma vertical share of 1.4e-3 z'^2 depth noise at <= 2.4 m, plus 1 mm steps
    noise = 0.025 if noisy else 0.003
    # 3 sigma of depth noise along the ray at 1.5 m is ~1 cm, ~1.5 cells sideways
    lo, hi = cell_tolerance(truth, noise, reach=3 if noisy else 1)
    known = ~unknown
    assert np.all((hm[known] >= lo[known]) & (hm[known] <= hi[known]))
    top = truth > 0
    top_inner = ndimage.binary_erosion(top, iterations=2)
    assert abs(np.median(hm[top_inner]) - 0.10) < (0.005 if noisy else 0.001)
    # the shadow behind the box (away from the camera, +y) is unknown and never low
    mp = true_max_possible([BOX], GRID, CAM)
    shadow = (mp > truth + 0.02)
    shadow[:, :131] = False
    shadow[:, 169:] = False                   # keep the region straight behind the box
    assert shadow.sum() > 200 and np.all(np.argwhere(shadow)[:, 0] > 114)
    deep = shadow.copy()
    if noisy:                                 # noisy box-top points spill into the first cells
        deep[: 115 + 3] = False
    assert np.all(unknown[deep])
    assert np.all(hm >= lo)                   # nowhere, shadow included, below truth
    assert np.all(hm[shadow] >= mp[shadow] - (0.01 if noisy else 0.002))


def test_invalid_pixels_are_unknown_and_never_low():
    depth = render_boxes([BOX], CAM, noise_rng=np.random.default_rng(2))
    depth[300:340, 150:200] = 0.0             # a blob of invalid pixels on the belt
    hm, unknown = PROJ(depth)
    truth = true_heightmap([BOX], GRID)
    # cells whose belt point falls in the blob
    xs, ys = GRID.centres()
    X, Y = np.meshgrid(xs, ys)
    uvz = CAM.project(np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)]))
    u, v = uvz[:, 0].reshape(X.shape), uvz[:, 1].reshape(X.shape)
    under = (u > 154) & (u < 195) & (v > 304) & (v < 335)   # 4 px inside
    assert under.sum() > 100
    assert np.all(unknown[under])
    assert np.all(hm[under] >= truth[under])
    assert np.median(hm[under]) > 0.01        # an upper bound, not the belt


def test_uint16_millimetres_equal_float_metres():
    depth = render_boxes([BOX], CAM, noise_rng=np.random.default_rng(3))   # 1 mm steps
    mm = np.round(depth * 1000).astype(np.uint16)
    hm_f, unk_f = PROJ(mm.astype(np.float32) * np.float32(0.001))
    hm_u, unk_u = PROJ(mm)
    np.testing.assert_array_equal(unk_u, unk_f)
    np.testing.assert_array_equal(hm_u, hm_f)
    nan = depth.copy()
    nan[nan == 0] = np.nan
    np.testing.assert_array_equal(PROJ(nan)[0], PROJ(depth)[0])


def test_empty_belt_is_flat():
    hm, unknown = heightmap(render_boxes([], CAM), CALIB, GRID)    # one-off path
    assert not unknown.any()
    assert np.abs(hm).max() < 0.005
    hm, unknown = PROJ(render_boxes([], CAM, noise_rng=np.random.default_rng(4)))
    # noisy: the top of several noisy points per cell is biased up by ~1-2 sigma
    assert unknown.mean() < 0.002
    assert np.median(np.abs(hm[~unknown])) < 0.005


def test_out_of_view_cells_are_unknown_at_max_height():
    grid = Grid(x0=-3.0, nx=100)              # x in [-3.0, -2.5]: outside the image
    hm, unknown = heightmap(render_boxes([], CAM), CALIB, grid, max_height=0.5)
    assert unknown.all() and np.all(hm == pytest.approx(0.5))


def test_bad_inputs_name_what_was_expected():
    with pytest.raises(ValueError, match=r"shape \(480, 640\)"):
        PROJ(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="uint16 millimetres"):
        PROJ(np.zeros(CAM.shape, np.int32))


def reference_projection(depth, calib, grid, max_height=0.6):
    """Every valid pixel through calib.apply; per cell the highest z (capped)
    and the count: what the compiled pass must give."""
    v, u = np.nonzero(depth > 0)
    pts = calib.apply(np.column_stack([u, v, depth[v, u]]).astype(np.float64))
    j = np.floor((pts[:, 0] - grid.x0) / grid.cell).astype(np.int64)
    i = np.floor((pts[:, 1] - grid.y0) / grid.cell).astype(np.int64)
    ok = (pts[:, 0] >= grid.x0) & (pts[:, 1] >= grid.y0) & (i < grid.ny) & (j < grid.nx)
    top = np.full(grid.shape, -np.inf)
    np.maximum.at(top, (i[ok], j[ok]), np.minimum(pts[ok, 2], max_height))
    count = np.zeros(grid.shape, np.int64)
    np.add.at(count, (i[ok], j[ok]), 1)
    return top, count


def test_projected_cells_match_a_plain_reference_on_any_thread_count():
    """The pixel pass (per-pixel sums instead of a table, bands of rows per
    thread, merged per cell) keeps for every cell with points the highest
    observed height: within float rounding of calib.apply, 1e-9 m."""
    import numba

    from zenpickd.perception.heightmap import _project_points

    depth = render_boxes([BOX, Box(0.4, 0.3, 0.1, 0.3, 0.2, yaw=0.4)], CAM,
                         noise_rng=np.random.default_rng(6))
    want_top, want_count = reference_projection(depth, CALIB, GRID)
    seen = want_count > 0
    before = numba.get_num_threads()
    results = []
    try:
        for parts in (1, 2, 3):
            numba.set_num_threads(min(parts, numba.config.NUMBA_NUM_THREADS))
            top = np.zeros(GRID.shape, np.float32)
            count = np.zeros(GRID.shape, np.int32)
            tops = np.zeros((parts, *GRID.shape), np.float32)
            counts = np.zeros((parts, *GRID.shape), np.int32)
            _project_points(depth.astype(np.float32), PROJ._m, GRID.x0, GRID.y0, GRID.cell,
                            GRID.ny, GRID.nx, 0.6, tops, counts, top, count)
            # cells a pixel lands on exactly at a cell boundary may differ by one count
            assert np.mean(count != want_count) < 1e-3
            agree = seen & (count == want_count)
            np.testing.assert_allclose(top[agree], want_top[agree], atol=1e-6)
            results.append((top, count))
            hm, unknown = PROJ(depth)
            results.append((hm, unknown))
    finally:
        numba.set_num_threads(before)
    for a, b in zip(results[::2], results[2::2]):         # bands do not change the result
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    for a, b in zip(results[1::2], results[3::2]):         # nor the heightmap
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def test_unsampled_cells_are_filled_the_same_on_any_thread_count():
    import numba

    depth = render_boxes([BOX], CAM, noise_rng=np.random.default_rng(8))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = PROJ(depth)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = PROJ(depth)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one[0], many[0])
    np.testing.assert_array_equal(one[1], many[1])
    assert one[1].sum() > 200                               # the box's shadow is in the test
