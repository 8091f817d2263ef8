"""Slices and features of candidate handles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import map_coordinates

from zenpickd.perception.features import (
    FeatureConfig,
    compute_features,
    extract_slices,
    feature_length,
    featurize,
)
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles_types import Handles

GRID = Grid()
CELL = GRID.cell


def handles(x, y, angle, opening=0.1, extra=0.0, z=0.0) -> Handles:
    x = np.atleast_1d(np.asarray(x, float))
    b = [np.broadcast_to(np.asarray(v, float), x.shape) for v in (y, z, angle, opening, extra)]
    return Handles(x, b[0], b[1], b[2], b[3], b[4], np.ones_like(x))


def step_in_x(x_step: float, height: float = 0.1) -> np.ndarray:
    xs, _ = GRID.centres()
    return np.broadcast_to(np.where(xs > x_step, height, 0.0), GRID.shape).astype(np.float32)


def random_scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    hm = np.zeros(GRID.shape, np.float32)
    for _ in range(25):
        i, j = rng.integers(0, GRID.ny - 20), rng.integers(0, GRID.nx - 20)
        h, w = rng.integers(6, 40, size=2)
        hm[i:i + h, j:j + w] = np.maximum(hm[i:i + h, j:j + w], rng.uniform(0.02, 0.3))
    hm += rng.normal(0, 0.002, GRID.shape).astype(np.float32)
    return hm, rng.uniform(size=GRID.shape) < 0.1


def oracle_slices(hm, h: Handles, cfg: FeatureConfig) -> np.ndarray:
    """The documented geometry, evaluated with scipy's bilinear interpolation."""
    R, K, p = cfg.slice_rows, cfg.slice_cols, cfg.pixel
    out = np.empty((len(h), 3, R, K))
    r = (np.arange(R) - (R - 1) / 2)[:, None]
    k = (np.arange(K) - (K - 1) / 2)[None, :]
    for n in range(len(h)):
        u = np.array([np.cos(h.angle[n]), np.sin(h.angle[n])])
        v = np.array([-u[1], u[0]])
        o = np.rint((h.opening[n] + h.extra[n] + cfg.finger_thickness) / (2 * p))
        for s in range(3):
            along = (r + (s - 1) * o) * p
            x = h.x[n] + along * u[0] + k * p * v[0]
            y = h.y[n] + along * u[1] + k * p * v[1]
            row, col = GRID.to_cell(x, y)
            out[n, s] = map_coordinates(hm.astype(np.float64), [row, col], order=1,
                                        mode="nearest") - h.z[n]
    return out


def test_step_lands_where_the_geometry_says_at_angle_zero():
    # Centre on a cell boundary in x and a cell centre in y: every slice pixel
    # sits on a cell centre, so the step is sharp.
    x_step = 0.80
    hm = step_in_x(x_step)
    xc, opening = 0.75, 0.075                     # finger centres 10 px either side
    cfg = FeatureConfig(finger_thickness=0.025)
    s, _ = extract_slices(hm, None, GRID, handles(xc, 0.5025, 0.0, opening), cfg)
    for k, shift in enumerate((-10, 0, 10)):
        x_rows = xc + (np.arange(80) - 39.5 + shift) * CELL
        expect = np.where(x_rows > x_step, 0.1, 0.0)
        np.testing.assert_allclose(s[0, k], np.repeat(expect[:, None], 39, axis=1), atol=1e-6)


def test_step_lands_where_the_geometry_says_at_right_angle():
    # angle pi/2: rows run along +y, columns along -x.
    x_step = 0.80
    hm = step_in_x(x_step)
    xc = 0.8025                                   # a cell centre, the step just below it
    s, _ = extract_slices(hm, None, GRID, handles(xc, 0.5, np.pi / 2))
    x_cols = xc - (np.arange(39) - 19) * CELL
    expect = np.where(x_cols > x_step, 0.1, 0.0)
    for k in range(3):
        np.testing.assert_allclose(s[0, k], np.repeat(expect[None, :], 80, axis=0), atol=1e-6)


def test_step_at_45_degrees_lies_on_the_diagonal():
    hm = step_in_x(0.75)
    s, _ = extract_slices(hm, None, GRID, handles(0.75, 0.5, np.pi / 4, opening=0.0),
                          FeatureConfig(finger_thickness=0.0))
    r = np.arange(80)[:, None] - 39.5
    k = np.arange(39)[None, :] - 19
    x_off = (r - k) * CELL / np.sqrt(2)           # x of each pixel relative to the step
    centre = s[0, 1]
    assert np.all(centre[x_off > CELL] == pytest.approx(0.1, abs=1e-6))
    assert np.all(centre[x_off < -CELL] == pytest.approx(0.0, abs=1e-6))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6))
def test_slices_match_an_independent_bilinear_oracle(seed, n):
    hm, _ = random_scene(seed)
    rng = np.random.default_rng(seed + 1)
    h = handles(rng.uniform(-0.1, 1.6, n), rng.uniform(-0.1, 1.1, n), rng.uniform(0, np.pi, n),
                rng.uniform(0.0, 0.25, n), rng.uniform(0.0, 0.05, n), rng.uniform(0, 0.3, n))
    cfg = FeatureConfig()
    s, _ = extract_slices(hm, None, GRID, h, cfg)
    np.testing.assert_allclose(s, oracle_slices(hm, h, cfg), atol=1e-5)


def test_rotated_twin_swaps_fingers_and_turns_slices_half_round():
    hm, unk = random_scene(3)
    h = handles([0.6, 0.9], [0.4, 0.55], [0.3, 2.0], [0.12, 0.05], [0.02, 0.0], [0.05, 0.1])
    twin = handles(h.x, h.y, h.angle + np.pi, h.opening, h.extra, h.z)
    cfg = FeatureConfig(use_unknown=True)
    s, u = extract_slices(hm, unk, GRID, h, cfg)
    st_, ut = extract_slices(hm, unk, GRID, twin, cfg)
    np.testing.assert_allclose(st_, s[:, ::-1, ::-1, ::-1], atol=1e-5)
    # nearest-cell flags may differ only where a pixel sits on a cell boundary
    assert np.mean(ut != u[:, ::-1, ::-1, ::-1]) < 0.01


def test_features_are_invariant_to_a_constant_height_offset():
    hm, unk = random_scene(4)
    rng = np.random.default_rng(5)
    h = handles(rng.uniform(0.2, 1.3, 20), rng.uniform(0.2, 0.8, 20), rng.uniform(0, np.pi, 20),
                rng.uniform(0.02, 0.2, 20), rng.choice([0, 0.02, 0.04], 20),
                rng.uniform(0, 0.2, 20))
    cfg = FeatureConfig(use_unknown=True)
    f0, _ = compute_features(hm, unk, GRID, h, cfg)
    lifted = handles(h.x, h.y, h.angle, h.opening, h.extra, h.z + 0.25)
    f1, _ = compute_features(hm + np.float32(0.25), unk, GRID, lifted, cfg)
    np.testing.assert_allclose(f1[:, :-1], f0[:, :-1], atol=2e-5)
    np.testing.assert_allclose(f1[:, -1] - f0[:, -1], 0.25, atol=1e-6)   # the height itself


@pytest.mark.parametrize(
    "cfg",
    [FeatureConfig(), FeatureConfig(use_unknown=True), FeatureConfig(downsample=2, nlevels=2),
     FeatureConfig(downsample=1, nlevels=1, slice_rows=40, slice_cols=21)],
)
def test_feature_length_matches_featurize(cfg):
    hm, unk = random_scene(6)
    h = handles([0.5, 1.0, 1.2], [0.3, 0.6, 0.7], [0.1, 1.0, 3.0], [0.05, 0.1, 0.2])
    s, u = extract_slices(hm, unk, GRID, h, cfg)
    f = featurize(s, h, cfg, u)
    assert f.shape == (3, feature_length(cfg)) and f.dtype == np.float32
    assert np.all(np.isfinite(f))
    np.testing.assert_array_equal(f[:, -3:], np.stack([h.opening, h.extra, h.z], 1)
                                  .astype(np.float32))


def test_fast_path_equals_featurizing_the_stored_slices():
    hm, unk = random_scene(7)
    rng = np.random.default_rng(8)
    base = handles(rng.uniform(0, 1.5, 30), rng.uniform(0, 1, 30), rng.uniform(0, np.pi, 30),
                   rng.uniform(0.02, 0.25, 30), 0.0, rng.uniform(0, 0.2, 30))
    # each base handle with three extra openings, as the planner makes them
    idx = np.repeat(np.arange(30), 3)
    h = base.take(idx)
    h.extra = np.tile([0.0, 0.02, 0.05], 30)
    cfg = FeatureConfig(use_unknown=True)
    fast, cand = compute_features(hm, unk, GRID, h, cfg)
    s, u = extract_slices(hm, unk, GRID, h, cfg)
    np.testing.assert_allclose(fast, featurize(s, h, cfg, u), atol=1e-5)
    for i in (0, 44, 89):
        np.testing.assert_array_equal(cand[i], s[i])
        np.testing.assert_array_equal(cand.unknown(i), u[i])
    assert len(cand) == 90


def test_outside_the_grid_is_unknown_and_keeps_the_edge_height():
    hm = np.full(GRID.shape, 0.05, np.float32)
    s, u = extract_slices(hm, np.zeros(GRID.shape, bool), GRID,
                          handles(0.01, 0.5, 0.0, opening=0.0), FeatureConfig(use_unknown=True))
    assert np.all(u[0, 1, :30] == 1) and np.all(u[0, 1, 50:] == 0)
    np.testing.assert_allclose(s[0], 0.05)


def test_no_handles_give_empty_features():
    hm = np.zeros(GRID.shape, np.float32)
    f, cand = compute_features(hm, None, GRID, Handles.empty())
    assert f.shape == (0, feature_length()) and len(cand) == 0


def test_bad_inputs_are_refused():
    h = handles(0.5, 0.5, 0.0)
    with pytest.raises(ValueError, match="grid's shape"):
        extract_slices(np.zeros((10, 10)), None, GRID, h)
    with pytest.raises(ValueError, match="slices must be"):
        featurize(np.zeros((1, 3, 80, 40)), h)
    with pytest.raises(ValueError, match="unknown_slices are required"):
        featurize(np.zeros((1, 3, 80, 39)), h, FeatureConfig(use_unknown=True))
    with pytest.raises(ValueError, match="downsample"):
        FeatureConfig(downsample=3)


def test_every_layout_option_changes_the_schema_version_or_is_refused():
    """A schema version names the whole layout: changing any field that shapes the
    vector gives another version (or a clear refusal), never the same one."""
    import dataclasses

    from zenpickd.perception.features import (
        LAYOUT_FIELDS,
        SCHEMAS,
        FeatureConfig,
        feature_length,
        schema_config,
        schema_version,
    )

    base = FeatureConfig()
    assert schema_version(base) == 1
    changed = {"slice_rows": 40, "slice_cols": 20, "pixel": 0.004, "downsample": 2,
               "nlevels": 2, "biort": "near_sym_b", "qshift": "qshift_b", "use_unknown": True}
    assert set(changed) == set(LAYOUT_FIELDS)
    for f, v in changed.items():
        cfg = dataclasses.replace(base, **{f: v})
        try:
            v2 = schema_version(cfg)
        except ValueError as e:
            assert "no schema version" in str(e)
            continue
        assert v2 != 1, f
    # the finger thickness is the gripper's: it moves the slices, not the layout
    assert schema_version(dataclasses.replace(base, finger_thickness=0.03)) == 1
    lengths = {v: feature_length(schema_config(v)) for v in SCHEMAS}
    assert lengths == {1: 1353, 2: 1953}


def test_candidates_sharing_a_strip_with_other_heights_keep_their_own_slices():
    """Distinct slices are transformed once: candidates on one strip (same
    centre and angle) with other heights or finger offsets must not share."""
    hm, unk = random_scene(9)
    h = handles([0.7] * 4 + [0.9], [0.5] * 4 + [0.4], [1.0] * 4 + [2.0],
                [0.10, 0.10, 0.14, 0.10, 0.1], [0.0, 0.02, 0.0, 0.0, 0.0],
                [0.05, 0.05, 0.08, 0.02, 0.0])
    cfg = FeatureConfig()
    fast, _ = compute_features(hm, unk, GRID, h, cfg)
    s, _ = extract_slices(hm, unk, GRID, h, cfg)
    np.testing.assert_allclose(fast, featurize(s, h, cfg), atol=1e-5)
    # the centre slice: shared by the two extra openings of handle 0, not by the others
    per = (fast.shape[1] - 3) // 3
    np.testing.assert_array_equal(fast[0, per:2 * per], fast[1, per:2 * per])
    assert not np.allclose(fast[0, per:2 * per], fast[3, per:2 * per])     # another z


def test_features_do_not_depend_on_the_thread_count():
    import numba

    hm, unk = random_scene(10)
    rng = np.random.default_rng(11)
    h = handles(rng.uniform(0, 1.5, 300), rng.uniform(0, 1, 300), rng.uniform(0, np.pi, 300),
                rng.uniform(0.02, 0.25, 300), rng.choice([0, 0.02, 0.04], 300),
                rng.uniform(0, 0.2, 300))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = compute_features(hm, unk, GRID, h, FeatureConfig(use_unknown=True))
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many, _ = compute_features(hm, unk, GRID, h, FeatureConfig(use_unknown=True))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one, many)
