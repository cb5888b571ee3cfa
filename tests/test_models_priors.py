"""Prior adapters on tiny ONNX models with known outputs: pre/post-processing is exact."""

import numpy as np
import pytest

pytest.importorskip("onnx")

from sfm_densify.models import DepthAnythingV2Prior, MoGePrior, load_prior
from sfm_densify.models import processing as P
from helpers.onnx_models import make_tiny_prior_onnx


def _img(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _norm(img, c):
    return (img[..., c].astype(np.float32) / 255.0 - P.IMAGENET_MEAN[c]) / P.IMAGENET_STD[c]


@pytest.mark.parametrize("name", ["image", "pixel_values", "l_x_"])
@pytest.mark.parametrize("rank", [3, 4])
def test_depth_anything_identity_dynamic_exact(tmp_path, name, rank):
    # dynamic axes, image already at the upstream size: no resize; output = normalised R
    path = make_tiny_prior_onnx(tmp_path / "da.onnx", input_name=name, weights=(1, 0, 0), bias=0.0,
                                output_rank=rank)
    prior = load_prior(path)
    assert isinstance(prior, DepthAnythingV2Prior) and prior.kind == "disparity"
    img = _img(518, 686)
    out = prior.predict(img, np.zeros((518, 686), np.float32))
    expect = _norm(img, 0)
    np.testing.assert_allclose(out.values, expect, atol=1e-6)
    np.testing.assert_array_equal(out.valid, expect > 0)  # zero / negative disparity is invalid


def test_depth_anything_known_linear_map_static(tmp_path):
    w = (0.5, -0.25, 2.0)
    path = make_tiny_prior_onnx(tmp_path / "da.onnx", height=28, width=42, weights=w, bias=3.0)
    prior = load_prior(path)
    img = _img(28, 42, 1)
    out = prior.predict(img, None)
    expect = 3.0 + sum(wc * _norm(img, c) for c, wc in enumerate(w))
    np.testing.assert_allclose(out.values, expect, atol=1e-5)


def test_depth_anything_resize_both_ways(tmp_path):
    # 480x640 goes to 518x686 (dynamic) and comes back at 480x640; a constant image gives
    # back the exact constant, and the network input has the upstream size
    path = make_tiny_prior_onnx(tmp_path / "da.onnx", weights=(1, 1, 1), bias=0.0)
    prior = load_prior(path)
    img = np.full((480, 640, 3), (200, 100, 50), np.uint8)
    assert prior.preprocess(img).shape == (1, 3, 518, 686)
    out = prior.predict(img, None)
    assert out.values.shape == (480, 640)
    expect = sum(_norm(img, c)[0, 0] for c in range(3))
    np.testing.assert_allclose(out.values, expect, atol=1e-5)
    # static model: resized to its fixed input, back to the view size
    spath = make_tiny_prior_onnx(tmp_path / "s.onnx", height=518, width=518, weights=(1, 1, 1), bias=0.0)
    sprior = load_prior(spath)
    assert sprior.preprocess(img).shape == (1, 3, 518, 518)
    np.testing.assert_allclose(sprior.predict(img, None).values, expect, atol=1e-5)


def test_depth_anything_resize_smooth_ramp(tmp_path):
    path = make_tiny_prior_onnx(tmp_path / "da.onnx", weights=(1, 0, 0), bias=0.0)
    prior = load_prior(path)
    ramp = np.tile(np.linspace(20, 230, 640)[None, :, None], (480, 1, 3)).astype(np.uint8)
    out = prior.predict(ramp, None)
    inner = (slice(4, -4), slice(4, -4))
    np.testing.assert_allclose(out.values[inner], _norm(ramp, 0)[inner], atol=0.02)


def test_moge_pointmap_to_depth_and_mask(tmp_path):
    path = make_tiny_prior_onnx(tmp_path / "moge.onnx", kind="pointmap")
    prior = load_prior(path)
    assert isinstance(prior, MoGePrior) and prior.kind == "depth" and prior.metric is False
    img = _img(30, 40, 2)
    out = prior.predict(img, None)
    r = img[..., 0].astype(np.float32) / 255.0
    valid = r > 0.5
    np.testing.assert_array_equal(out.valid, valid)
    np.testing.assert_allclose(out.values[valid], (2.0 + r)[valid], atol=1e-6)
    assert np.all(out.values[~valid] == 0)


def test_moge2_metric_scale(tmp_path):
    path = make_tiny_prior_onnx(tmp_path / "moge2.onnx", kind="pointmap", metric=True, height=30, width=40)
    prior = load_prior(path)
    assert prior.metric is True
    img = _img(30, 40, 3)
    out = prior.predict(img, None)
    r = img[..., 0].astype(np.float32) / 255.0
    np.testing.assert_allclose(out.values[out.valid], (2.0 * (2.0 + r))[r > 0.5], atol=1e-5)


def test_kind_inferred_without_metadata(tmp_path):
    p1 = make_tiny_prior_onnx(tmp_path / "a.onnx", metadata=False)
    p2 = make_tiny_prior_onnx(tmp_path / "b.onnx", kind="pointmap", metadata=False)
    assert isinstance(load_prior(p1), DepthAnythingV2Prior)
    assert isinstance(load_prior(p2), MoGePrior)


def test_declared_depth_kind(tmp_path):
    p = make_tiny_prior_onnx(tmp_path / "d.onnx", kind="depth")
    prior = load_prior(p)
    assert prior.kind == "depth"
    assert prior.predict(_img(14, 28), None).kind == "depth"
