"""Tests of sfm_densify.patterns: counts, validity, determinism."""

import numpy as np
import pytest

from sfm_densify.demo.patterns import (
    PAPER_PATTERNS,
    keypoints,
    lidar_lines,
    make_pattern,
    random_points,
)

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def _depth(holes=False):
    yy, xx = np.mgrid[:H, :W]
    d = 1.0 + 0.01 * xx + 0.02 * yy
    if holes:
        d[:20, :] = 0.0
        d[50:60, 50:60] = np.nan
    return d


def _image(seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:H, :W]
    img = ((xx // 10 + yy // 10) % 2 * 180 + 30).astype(np.uint8)  # checkerboard corners
    img = np.clip(img + rng.integers(-20, 20, (H, W)), 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def _valid(s):
    return s > 0


def test_random_count_and_fraction():
    d = _depth(holes=True)
    s = random_points(d, count=500, seed=1)
    assert _valid(s).sum() == 500
    assert np.all(np.isfinite(d[_valid(s)])) and np.all(d[_valid(s)] > 0)
    s = random_points(d, fraction=0.05, seed=1)
    assert _valid(s).sum() == round(0.05 * H * W)
    n_valid = int((np.nan_to_num(d) > 0).sum())
    assert _valid(random_points(d, count=10**6)).sum() == n_valid
    with pytest.raises(ValueError):
        random_points(d)


def test_random_noise_is_multiplicative_and_seeded():
    d = _depth()
    a = random_points(d, count=2000, noise=0.01, seed=3)
    b = random_points(d, count=2000, noise=0.01, seed=3)
    np.testing.assert_array_equal(a, b)
    m = _valid(a)
    ratio = a[m] / d[m]
    assert abs(np.std(ratio - 1) - 0.01) < 0.001
    assert np.max(np.abs(ratio - 1)) <= 0.03 + 1e-6
    exact = random_points(d, count=2000, noise=0.0, seed=3)
    np.testing.assert_array_equal(_valid(exact), m)
    np.testing.assert_allclose(exact[m], d[m], rtol=1e-6)
    assert not np.array_equal(_valid(random_points(d, count=2000, seed=4)), m)


def test_lidar_rows_without_intrinsics():
    d = _depth()
    for n in (64, 16, 8):
        s = lidar_lines(d, n)
        rows = np.unique(np.nonzero(s)[0])
        assert len(rows) == n
        assert _valid(s).sum() == n * W
        np.testing.assert_allclose(np.diff(rows), H / n, atol=1)


def test_lidar_beams_with_intrinsics():
    d = _depth()
    for n in (32, 8):
        s = lidar_lines(d, n, K=K)
        centre = np.nonzero(s[:, 80])[0]
        assert len(centre) == n  # one point per beam on the centre column
        # evenly spaced elevations at the centre column
        elev = np.arctan2(K[1, 2] - centre, K[1, 1])
        # rows are rounded: +-0.5 px at each end of a difference
        np.testing.assert_allclose(np.diff(elev), np.diff(elev).mean(), atol=1.05 / 150)
        assert _valid(s).sum() <= n * W
        assert _valid(s).sum() >= 0.9 * n * W
        # beams above the horizon bend upwards (smaller row) towards the image sides
        # (the outermost beams leave the image there)
        col0 = np.nonzero(s[:, 0])[0]
        assert len(col0) <= len(centre)
        assert col0.min() <= np.sort(centre)[1] and col0.max() >= np.sort(centre)[-2]


def test_lidar_skips_invalid_gt():
    d = _depth(holes=True)
    s = lidar_lines(d, 60)
    assert np.all(np.nan_to_num(d)[_valid(s)] > 0)
    assert _valid(s).sum() < 60 * W


@pytest.mark.parametrize("det", ["sift", "orb"])
def test_keypoints(det):
    d = _depth(holes=True)
    img = _image()
    s = keypoints(img, d, detector=det)
    n = _valid(s).sum()
    assert n > 20
    assert np.all(np.nan_to_num(d)[_valid(s)] > 0)
    np.testing.assert_array_equal(s, keypoints(img, d, detector=det))
    assert _valid(keypoints(img, d, detector=det, max_points=10)).sum() <= 10


def test_make_pattern_names():
    d = _depth()
    img = _image()
    for name in PAPER_PATTERNS:
        s = make_pattern(name, d, image=img, K=K, seed=0)
        assert s.shape == d.shape and s.dtype == np.float32
        assert _valid(s).sum() > 0
    assert _valid(make_pattern("random:100", d)).sum() == 100
    assert _valid(make_pattern("random:1%", d)).sum() == round(0.01 * H * W)
    assert _valid(make_pattern("lidar:16", d)).sum() == 16 * W
    with pytest.raises(ValueError):
        make_pattern("grid:3", d)
    with pytest.raises(ValueError):
        make_pattern("sift", d)
