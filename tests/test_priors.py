"""The embedded prior and the prior-to-depth conversion, against closed-form answers."""

import numpy as np
import pytest

from sfm_densify.priors import PlanarPrior, PriorOutput, nearest_fill, relative_depth_from_prior


def test_planar_prior_is_exact_on_an_affine_depth_and_extrapolates_a_band():
    H, W = 40, 50
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    gt = 2.0 + 0.01 * u + 0.02 * v
    sparse = np.zeros((H, W))
    sparse[::6, ::7] = gt[::6, ::7]
    out = PlanarPrior(max_extrapolation=np.inf).predict(np.zeros((H, W, 3), np.uint8), sparse)
    assert out.kind == "depth" and out.valid.all()
    hull = (u >= 0.5) & (u <= 49.5 - 7 + 0.01) & (v <= 36.5 + 0.01)
    np.testing.assert_allclose(out.values[hull], gt[hull], rtol=1e-5)
    # beyond the hull the nearest value is used, only up to 3% of the diagonal by default
    band = PlanarPrior().predict(np.zeros((H, W, 3), np.uint8), sparse)
    np.testing.assert_array_equal(band.values[hull], out.values[hull])
    # the samples span rows 0-36; 3% of the 64 px diagonal is 1.9 px: row 37 is kept, 38 is not
    assert band.valid[:37].all()
    assert band.valid[37].all() and not band.valid[38:].any()
    with pytest.raises(ValueError, match="max_extrapolation"):
        PlanarPrior(max_extrapolation=-1)


def test_nearest_fill():
    known = np.zeros((5, 7), bool)
    known[0, 0] = known[4, 6] = True
    vals = np.zeros((5, 7))
    vals[0, 0], vals[4, 6] = 1.0, 2.0
    f = nearest_fill(vals, known)
    assert f[0, 1] == 1.0 and f[1, 0] == 1.0 and f[4, 5] == 2.0 and f[3, 6] == 2.0


def test_disparity_prior_fitted_in_disparity_space():
    H, W = 30, 40
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    gt = 1.0 / (0.2 + 0.001 * u - 0.0005 * v)  # a tilted plane: 1/z is affine in the pixel
    rel_disp = 3.0 / gt + 0.7  # affine in disparity, not in depth
    sparse = np.zeros((H, W))
    sparse[::7, ::9] = gt[::7, ::9]
    depth, valid = relative_depth_from_prior(PriorOutput(rel_disp, "disparity", np.ones((H, W), bool)), sparse)
    assert valid.all()
    np.testing.assert_allclose(depth, gt, rtol=1e-6)


def test_prior_invalid_pixels_stay_out():
    H, W = 10, 12
    vals = np.ones((H, W), np.float32)
    vals[0, 0] = np.nan
    valid = np.ones((H, W), bool)
    valid[5, 5] = False
    out = PriorOutput(vals, "depth", valid)
    assert not out.valid[0, 0] and not out.valid[5, 5] and out.valid.sum() == H * W - 2
    with pytest.raises(ValueError, match="kind"):
        PriorOutput(vals, "normals", valid)
    with pytest.raises(ValueError, match="no sparse depth"):
        PlanarPrior().predict(np.zeros((H, W, 3), np.uint8), np.zeros((H, W)))


def _point_location_interpolation(uv, values, H, W):
    """The reference: scipy's point location (Delaunay.find_simplex) and barycentric weights."""
    from scipy.spatial import Delaunay

    tri = Delaunay(uv)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    xy = np.stack([u.ravel(), v.ravel()], axis=1)
    s = tri.find_simplex(xy)
    inside = s >= 0
    T = tri.transform[s[inside]]
    b2 = np.einsum("nij,nj->ni", T[:, :2], xy[inside] - T[:, 2])
    bary = np.concatenate([b2, 1 - b2.sum(1, keepdims=True)], axis=1)
    out = np.full(H * W, np.nan)
    out[np.flatnonzero(inside)] = np.sum(bary * values[tri.simplices[s[inside]]], axis=1)
    return out.reshape(H, W)


@pytest.mark.parametrize("n", [3, 50, 2000, 20000])
def test_rasterised_interpolation_equals_point_location(n):
    from sfm_densify.priors import planar_interpolation

    H, W = 480, 640
    rng = np.random.default_rng(n)
    uv = rng.uniform([0, 0], [W, H], (n, 2))
    values = rng.uniform(1.0, 10.0, n)
    ref = _point_location_interpolation(uv, values, H, W)
    out = planar_interpolation(uv, values, H, W)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(ref))
    m = ~np.isnan(ref)
    np.testing.assert_allclose(out[m], ref[m], rtol=1e-5)


def test_planar_extrapolation_option_sets_the_prior_band():
    from sfm_densify.config import DensifyConfig
    from sfm_densify.errors import ConfigError
    from sfm_densify.pipeline import make_prior

    H, W = 40, 50
    sparse = np.zeros((H, W))
    sparse[:21:4, :26:5] = 3.0  # samples in the top-left quarter only
    image = np.zeros((H, W, 3), np.uint8)
    diag = np.hypot(H, W)
    for fraction in (0.0, 0.1):
        prior = make_prior(DensifyConfig.from_preset("default", planar_extrapolation=fraction).resolved())
        out = prior.predict(image, sparse)
        # the hull spans rows 0-20 and columns 0-25; the band reaches fraction * diagonal beyond it
        assert out.valid[:21, :26].all()
        assert out.valid[20 + int(fraction * diag) - 1, 10]
        assert not out.valid[20 + int(np.ceil(fraction * diag)) + 2:, :].any()
        np.testing.assert_allclose(out.values[out.valid], 3.0)
    with pytest.raises(ConfigError, match="planar_extrapolation"):
        DensifyConfig.from_preset("default", planar_extrapolation=-0.5)
