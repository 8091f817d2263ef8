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
