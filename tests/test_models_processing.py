"""Pure pre/post-processing functions of sfm_densify.models (no model files)."""

import numpy as np
import pytest

from sfm_densify.models import processing as P


def test_depth_anything_size_upstream_rule():
    # shorter side 518, both sides multiples of 14, never below 518
    assert P.depth_anything_size(480, 640) == (518, 686)
    assert P.depth_anything_size(640, 480) == (686, 518)
    assert P.depth_anything_size(518, 518) == (518, 518)
    h, w = P.depth_anything_size(300, 1000)
    assert h == 518 and w % 14 == 0 and abs(w - 1000 * 518 / 300) <= 7


def test_multiple_size_and_cap():
    assert P.multiple_size(480, 640) == (476, 644)
    h, w = P.multiple_size(960, 1280, max_pixels=480 * 640)
    assert h % 14 == 0 and w % 14 == 0 and h * w <= 490 * 660


def test_fit_and_pad_pad_only_when_one_side_fits():
    p = P.fit_and_pad(28, 30, 28, 42)
    assert (p.inner_h, p.inner_w, p.top, p.left, p.scale) == (28, 30, 0, 6, 1.0)
    p = P.fit_and_pad(480, 640, 476, 644)
    assert p.inner_h == 476 and p.inner_w == 635 and p.left == 4


def test_pad_crop_roundtrip():
    a = np.arange(28 * 30 * 3, dtype=np.float32).reshape(28, 30, 3)
    p = P.fit_and_pad(28, 30, 28, 42)
    padded = P.pad_to(a, p)
    assert padded.shape == (28, 42, 3) and padded[:, :6].max() == 0 and padded[:, 36:].max() == 0
    np.testing.assert_array_equal(P.crop_from(padded, p), a)


def test_imagenet_normalize_exact():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = (255, 0, 128)
    x = P.preprocess_depth_anything(img, (2, 2))
    assert x.shape == (1, 3, 2, 2) and x.dtype == np.float32
    expect = (np.array([1.0, 0.0, 128 / 255]) - P.IMAGENET_MEAN) / P.IMAGENET_STD
    np.testing.assert_allclose(x[0, :, 0, 0], expect, rtol=1e-6)
    np.testing.assert_allclose(x[0, :, 1, 1], -P.IMAGENET_MEAN / P.IMAGENET_STD, rtol=1e-6)


def test_resize_sparse_keeps_every_sample_and_prefers_nearest():
    d = np.zeros((100, 100), np.float32)
    d[10, 10], d[11, 11], d[50, 70] = 5.0, 3.0, 7.0
    r = P.resize_sparse_depth(d, (25, 25))
    assert r[2, 2] == 3.0 and r[12, 17] == 7.0 and np.count_nonzero(r) == 2
    np.testing.assert_array_equal(P.resize_sparse_depth(d, (100, 100)), d)  # identity


def test_resize_dense_keeps_holes_and_constants():
    d = np.full((40, 60), 4.0, np.float32)
    d[:10] = 0
    r = P.resize_dense_depth(d, (20, 30))
    assert np.all(r[:4] == 0) and np.allclose(r[6:], 4.0)
    r2 = P.resize_dense_depth(d, (80, 120))
    assert np.all(r2[:18] == 0) and np.allclose(r2[22:], 4.0)


def test_sparse_median_is_lower_median_like_torch_nanmedian():
    s = np.zeros((4, 4), np.float32)
    s[0, :4] = [1, 2, 3, 4]
    assert P.sparse_median(s) == 2.0
    assert P.sparse_median(np.zeros((3, 3), np.float32)) == 1.0


def test_disparity_output_zero_is_invalid():
    raw = np.ones((1, 4, 4), np.float32)
    raw[0, 0, :] = 0
    d, v = P.disparity_output(raw, (4, 4))
    assert not v[0].any() and v[1:].all()


def test_pointmap_layouts_and_depth():
    nhwc = np.random.default_rng(0).random((1, 5, 6, 3)).astype(np.float32)
    np.testing.assert_array_equal(P.pointmap_hwc(nhwc), nhwc[0])
    np.testing.assert_array_equal(P.pointmap_hwc(nhwc.transpose(0, 3, 1, 2)), nhwc[0])
    np.testing.assert_array_equal(P.pointmap_to_depth(nhwc[0]), nhwc[0, ..., 2])
    with pytest.raises(ValueError):
        P.pointmap_hwc(np.zeros((1, 5, 6, 4)))


def test_points_from_depth_colmap_convention():
    K = np.array([[10.0, 0, 2.0], [0, 20.0, 1.0], [0, 0, 1]])
    z = np.full((2, 4), 2.0, np.float32)
    pts = P.points_from_depth(z, K)
    np.testing.assert_allclose(pts[0, 0], [(0.5 - 2) / 10 * 2, (0.5 - 1) / 20 * 2, 2.0], rtol=1e-6)
