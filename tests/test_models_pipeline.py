"""The pipeline end to end on the embedded tiny example with ONNX prior and refiner models."""

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")

import sfm_densify
from helpers.onnx_models import make_tiny_prior_onnx, make_tiny_refiner_onnx

VIEWS = 2


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    return {
        # a constant positive disparity (weights 0): alignment makes it a plane-like coarse depth
        "da2": make_tiny_prior_onnx(d / "da2.onnx", weights=(0.0, 0.0, 0.0), bias=1.0),
        "moge": make_tiny_prior_onnx(d / "moge.onnx", kind="pointmap", metric=True),
        "refiner": make_tiny_refiner_onnx(d / "identity_refiner.onnx"),  # refined depth = coarse
    }


def _run(ex, out, **opts):
    # the fast preset: these tests check the models' wiring, not the multi-view stage after them
    return sfm_densify.densify(ex.sparse_dir, ex.image_dir, out, preset="fast", progress=False, max_views=VIEWS,
                               mesh=False, **opts)


def _depths(out, ex):
    return {n: np.load(out / "depth" / f"{n}.npy") for n in ex.image_names()[:VIEWS]}


def test_prior_and_refiner_models_end_to_end(tiny_example, models, tmp_path):
    a = _run(tiny_example, tmp_path / "prior_only", prior=str(models["da2"]))
    b = _run(tiny_example, tmp_path / "prior_refiner", prior=str(models["da2"]),
             refiner=str(models["refiner"]))
    da, db = _depths(a.out_dir, tiny_example), _depths(b.out_dir, tiny_example)
    for name in da:
        assert da[name].shape == tiny_example.gt_depth(name).shape
        assert np.isfinite(da[name]).all() and (da[name] > 0).mean() > 0.5
        # the identity refiner gives back the aligned depth (up to the iterative solver's rounding)
        np.testing.assert_allclose(db[name], da[name], rtol=1e-4)
        np.testing.assert_array_equal(db[name] > 0, da[name] > 0)
    assert (b.out_dir / "fused.ply").exists()


def test_moge_prior_masked_pixels_stay_out(tiny_example, models, tmp_path):
    r = _run(tiny_example, tmp_path / "moge", prior=str(models["moge"]), refiner=str(models["refiner"]))
    for name, d in _depths(r.out_dir, tiny_example).items():
        img = cv2.imread(str(tiny_example.image_dir / name), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.isfinite(d).all() and (d > 0).any()
        # the tiny MoGe model masks pixels whose red channel is <= 0.5: no depth there
        assert np.all(d[img[..., 0] <= 127] == 0)


def test_exported_ldcm_refiner_end_to_end(tiny_example, models, tmp_path):
    """The exported LDCM network (random weights) in the pipeline gives, at every view, the
    depth that PyTorch computes from the same inputs: the coarse depth of a prior-only run,
    the view's sparse depth and image, through the adapter's documented pre/post-processing."""
    pytest.importorskip("torch")
    from sfm_densify.models import load_refiner
    from sfm_densify.models.export import build_model, export_ldcm_onnx, torch_points
    from sfm_densify.scene import iter_views, load_view_image, read_reconstruction
    from sfm_densify.sparse import sparse_depth_for_view

    res = export_ldcm_onnx(None, tmp_path / "ldcm_small.onnx", config="small", height=238, width=322)
    coarse_run = _run(tiny_example, tmp_path / "coarse", prior=str(models["da2"]))
    r = _run(tiny_example, tmp_path / "ldcm", prior=str(models["da2"]), refiner=str(res.path))
    net = build_model(None, "small", height=238, width=322)
    adapter = load_refiner(res.path)
    rec = read_reconstruction(tiny_example.sparse_dir)
    views = {v.name: v for v, _, _ in iter_views(rec) if v is not None}
    coarse = _depths(coarse_run.out_dir, tiny_example)
    for name, d in _depths(r.out_dir, tiny_example).items():
        view = views[name]
        image = load_view_image(view, tiny_example.image_dir)
        sparse = sparse_depth_for_view(rec, view).depth
        feeds, placement = adapter.preprocess(image, sparse, coarse[name])
        expected = adapter.postprocess(torch_points(net, feeds), placement, image.shape[:2], coarse[name],
                                       view.K).depth
        ok = expected > 0
        assert ok.mean() > 0.5
        np.testing.assert_array_equal(d > 0, ok)
        np.testing.assert_allclose(d[ok], expected[ok], rtol=1e-4)
