"""The batched DTCWT against the reference library, image by image."""

from __future__ import annotations

import logging

import dtcwt
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenpickd.perception import wavelets
from zenpickd.perception.wavelets import forward_batch

# dtcwt itself calls the deprecated logging.warn for odd-sized images.
pytestmark = pytest.mark.filterwarnings("ignore:The 'warn' function is deprecated")

PAIRS = [
    ("near_sym_a", "qshift_a"),
    ("near_sym_b", "qshift_b"),
    ("legall", "qshift_06"),
    ("antonini", "qshift_d"),
    ("near_sym_b_bp", "qshift_b_bp"),   # separate diagonal band-pass filters
]


@pytest.fixture(autouse=True)
def _quiet_dtcwt():
    # dtcwt warns through the root logger for every odd-sized image.
    logging.disable(logging.WARNING)
    yield
    logging.disable(logging.NOTSET)


def assert_matches_reference(images, nlevels, biort, qshift):
    lo, hi = forward_batch(images, nlevels=nlevels, biort=biort, qshift=qshift)
    ref = dtcwt.Transform2d(biort=biort, qshift=qshift)
    assert lo.dtype == np.float64
    assert len(hi) == nlevels
    for i, image in enumerate(images):
        p = ref.forward(image, nlevels=nlevels)
        assert lo[i].shape == p.lowpass.shape
        np.testing.assert_allclose(lo[i], p.lowpass, rtol=0, atol=1e-9)
        for mine, theirs in zip(hi, p.highpasses):
            assert mine.dtype == np.complex128
            assert mine[i].shape == theirs.shape
            np.testing.assert_allclose(mine[i], theirs, rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(1, 45),
    w=st.integers(1, 45),
    n=st.integers(1, 4),
    nlevels=st.integers(1, 4),
    pair=st.sampled_from(PAIRS),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_dtcwt_on_random_shapes(h, w, n, nlevels, pair, seed):
    images = np.random.default_rng(seed).normal(scale=0.3, size=(n, h, w))
    assert_matches_reference(images, nlevels, *pair)


@pytest.mark.parametrize("shape", [(20, 10), (40, 20), (80, 39), (21, 11)])
@pytest.mark.parametrize("nlevels", [0, 1, 2, 3])
def test_matches_dtcwt_at_slice_sizes(shape, nlevels):
    images = np.random.default_rng(1).uniform(-0.2, 0.4, size=(6, *shape))
    assert_matches_reference(images, nlevels, "near_sym_a", "qshift_a")


def test_chunking_does_not_change_the_result(monkeypatch):
    images = np.random.default_rng(2).normal(size=(37, 20, 10))
    whole = forward_batch(images, nlevels=3)
    monkeypatch.setattr(wavelets, "CHUNK_PIXELS", 3 * 200)   # chunks of 3 images
    parts = forward_batch(images, nlevels=3)
    np.testing.assert_allclose(whole[0], parts[0], rtol=0, atol=1e-12)
    for a, b in zip(whole[1], parts[1]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_images_are_independent():
    rng = np.random.default_rng(3)
    images = rng.normal(size=(5, 16, 12))
    lo, hi = forward_batch(images, nlevels=2)
    changed = images.copy()
    changed[2] += rng.normal(size=(16, 12))
    lo2, hi2 = forward_batch(changed, nlevels=2)
    keep = [0, 1, 3, 4]
    np.testing.assert_array_equal(lo[keep], lo2[keep])
    assert not np.allclose(lo[2], lo2[2])
    for a, b in zip(hi, hi2):
        np.testing.assert_array_equal(a[keep], b[keep])


def test_one_image_is_a_batch_of_one():
    image = np.random.default_rng(4).normal(size=(12, 8))
    lo, hi = forward_batch(image, nlevels=2)
    assert lo.shape[0] == 1 and all(h.shape[0] == 1 for h in hi)


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros((2, 3, 4, 5)), 2), r"\(N, H, W\)"),
        ((np.zeros((2, 0, 4)), 2), r"H, W >= 1"),
        ((np.zeros((2, 4, 4)), -1), "nlevels"),
        ((np.zeros((2, 4, 4)), 1.5), "nlevels"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(args, match):
    with pytest.raises(ValueError, match=match):
        forward_batch(*args)


def reference_magnitudes(images, nlevels, biort, qshift):
    lo, hi = forward_batch(images, nlevels=nlevels, biort=biort, qshift=qshift)
    n = images.shape[0]
    return np.concatenate([np.abs(h).reshape(n, -1) for h in hi] + [lo.reshape(n, -1)], axis=1)


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 45),
    w=st.integers(1, 45),
    n=st.integers(1, 300),
    nlevels=st.integers(0, 4),
    pair=st.sampled_from(PAIRS),
    seed=st.integers(0, 2**31 - 1),
)
def test_magnitudes_equal_those_of_the_batched_transform(h, w, n, nlevels, pair, seed):
    """forward_magnitudes (sparse operators, float32, images innermost) gives the
    features' layout of forward_batch's magnitudes and lowpass, to float32
    rounding of the images' scale."""
    from zenpickd.perception.wavelets import forward_magnitudes

    images = np.random.default_rng(seed).normal(scale=0.3, size=(n, h, w))
    want = reference_magnitudes(images, nlevels, *pair)
    got = forward_magnitudes(images, nlevels, *pair)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * (1 + np.abs(want).max()))


def test_magnitudes_chunks_and_threads_do_not_change_the_result(monkeypatch):
    import numba

    from zenpickd.perception.wavelets import forward_magnitudes

    images = np.random.default_rng(5).normal(size=(301, 20, 10))
    whole = forward_magnitudes(images)
    monkeypatch.setattr(wavelets, "MAG_CHUNK", 7)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        np.testing.assert_array_equal(forward_magnitudes(images), whole)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        np.testing.assert_array_equal(forward_magnitudes(images), whole)
    finally:
        numba.set_num_threads(before)
    out = np.empty(whole.shape, np.float32)
    assert forward_magnitudes(images, out=out) is out
    with pytest.raises(ValueError, match="out must be"):
        forward_magnitudes(images, out=np.empty((3, 3)))
