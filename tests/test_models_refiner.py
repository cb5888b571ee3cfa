"""LDCM-contract refiner adapter on tiny ONNX models with known outputs."""

import numpy as np
import pytest

pytest.importorskip("onnx")

from sfm_densify.models import LDCMRefiner, load_refiner
from sfm_densify.models import processing as P
from helpers.onnx_models import make_tiny_refiner_onnx
from sfm_densify.refine import Refiner

K = np.array([[30.0, 0, 20.0], [0, 30.0, 14.0], [0, 0, 1]])


def _view(h, w, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    coarse = (1.0 + rng.random((h, w))).astype(np.float32)
    coarse[:3] = 0  # a hole (prior invalid)
    sparse = np.zeros((h, w), np.float32)
    m = rng.random((h, w)) < 0.1
    sparse[m] = coarse[m] + 0.5
    sparse[:3] = 0
    return img, sparse, coarse


def test_identity_same_size_dynamic(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx"))
    assert isinstance(ref, LDCMRefiner) and isinstance(ref, Refiner)
    img, sparse, coarse = _view(28, 42)
    out = ref.refine(img, sparse, coarse, K)
    np.testing.assert_array_equal(out.depth, coarse)  # exact: no resize at multiples of 14
    ok = coarse > 0
    np.testing.assert_allclose(out.points[..., 0][ok], (img[..., 0] / 255.0)[ok], atol=1e-7)
    np.testing.assert_array_equal(out.points[..., 1][ok], (sparse > 0)[ok].astype(np.float32))


def test_identity_pad_only_static(tmp_path):
    # 28x30 view in a 28x42 model: centred, padded 6 columns each side, cropped back: exact
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx", height=28, width=42))
    img, sparse, coarse = _view(28, 30, 1)
    feeds, pl = ref.preprocess(img, sparse, coarse)
    assert feeds["image"].shape == (1, 3, 28, 42) and (pl.left, pl.inner_w) == (6, 30)
    assert feeds["coarse_depth"][..., :6].max() == 0 and feeds["sparse_mask"][..., 36:].max() == 0
    out = ref.refine(img, sparse, coarse, K)
    np.testing.assert_array_equal(out.depth, coarse)


def test_resize_fit_and_back_constant_exact(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx", height=28, width=42))
    h, w = 60, 80
    coarse = np.full((h, w), 2.5, np.float32)
    sparse = np.zeros((h, w), np.float32)
    sparse[::5, ::5] = 2.0
    img = np.full((h, w, 3), 100, np.uint8)
    out = ref.refine(img, sparse, coarse, K)
    assert out.depth.shape == (h, w) and out.points.shape == (h, w, 3)
    np.testing.assert_allclose(out.depth, 2.5, rtol=1e-6)
    np.testing.assert_allclose(out.points[..., 0], 100 / 255.0, rtol=1e-6)


def test_depth_scale_is_lower_median_of_sparse(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx", a=0.0, b=1.0))
    img, sparse, coarse = _view(28, 42, 2)
    out = ref.refine(img, sparse, coarse, K)
    med = P.sparse_median(sparse)
    np.testing.assert_allclose(out.depth[coarse > 0], med, rtol=1e-6)
    assert np.all(out.depth[coarse == 0] == 0)  # holes stay out of fusion


def test_points_from_intrinsics(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx"), points_from="intrinsics")
    img, sparse, coarse = _view(28, 42, 3)
    out = ref.refine(img, sparse, coarse, K)
    np.testing.assert_allclose(out.points, P.points_from_depth(out.depth, K), atol=1e-6)
    np.testing.assert_array_equal(out.points[..., 2], out.depth)


def test_dynamic_model_gets_multiples_of_14(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx"))
    ref.multiple = 14  # as an LDCM export with dynamic axes would declare
    h, w = 30, 40
    feeds, pl = ref.preprocess(np.full((h, w, 3), 9, np.uint8), np.zeros((h, w), np.float32),
                               np.full((h, w), 3.0, np.float32))
    assert feeds["image"].shape == (1, 3, 28, 42) and pl.top == pl.left == 0
    out = ref.refine(np.full((h, w, 3), 9, np.uint8), np.zeros((h, w), np.float32),
                     np.full((h, w), 3.0, np.float32), K)
    np.testing.assert_allclose(out.depth, 3.0, rtol=1e-6)
