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


def _two_surfaces(H=120, W=160, edge=65):
    """A bright near box (columns < ``edge``, depth 2) in front of a dark wall (depth 5),
    with sparse samples on a grid that puts triangles across the edge."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    gt = np.where(u < edge, 2.0, 5.0)
    image = np.where((u < edge)[..., None], 200, 40).astype(np.uint8).repeat(3, axis=2)
    sparse = np.zeros((H, W))
    sparse[5::22, 5::17] = gt[5::22, 5::17]
    return gt, image, sparse, u


def test_edge_gated_interpolation_keeps_each_surface_behind_an_image_edge():
    from sfm_densify.priors import planar_interpolation

    gt, image, sparse, u = _two_surfaces()
    H, W = gt.shape
    rows, cols = np.nonzero(sparse)
    uv = np.stack([cols + 0.5, rows + 0.5], 1)
    linear = planar_interpolation(uv, sparse[rows, cols], H, W)
    gated = planar_interpolation(uv, sparse[rows, cols], H, W, image=image, edge_softness=3.0)
    np.testing.assert_array_equal(np.isnan(gated), np.isnan(linear))
    inside = ~np.isnan(linear)
    # the columns between the last samples left of the edge (56) and the first right of it (73)
    gap = inside & (u > 56.5) & (u < 73.5)
    lin_err = np.abs(linear - gt)[gap]
    gated_err = np.abs(gated - gt)[gap]
    assert np.median(lin_err) > 0.7  # linear interpolation bridges the two depths (2 and 5)
    # most pixels take their own surface; the rest are within a few pixels of the edge
    assert np.median(gated_err) < 0.05 and gated_err.mean() < 0.2 * lin_err.mean()
    # away from the edge, on one surface, it is linear interpolation (exact here)
    away = inside & (np.abs(u - 65) > 12)
    np.testing.assert_allclose(gated[away], gt[away], atol=1e-9)


def test_edge_gated_interpolation_is_linear_on_a_plain_image():
    from sfm_densify.priors import planar_interpolation

    H, W = 90, 120
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [W, H], (60, 2))
    values = rng.uniform(1.0, 10.0, 60)
    plain = np.full((H, W, 3), 128, np.uint8)
    linear = planar_interpolation(uv, values, H, W)
    gated = planar_interpolation(uv, values, H, W, image=plain, edge_softness=3.0)
    np.testing.assert_array_equal(np.isnan(gated), np.isnan(linear))
    m = ~np.isnan(linear)
    np.testing.assert_allclose(gated[m], linear[m], rtol=1e-9)
    with pytest.raises(ValueError, match="image"):
        planar_interpolation(uv, values, H, W, image=plain[:-1], edge_softness=3.0)


def test_planar_edge_softness_option_reaches_the_prior():
    from sfm_densify.config import DensifyConfig
    from sfm_densify.errors import ConfigError
    from sfm_densify.pipeline import make_prior

    gt, image, sparse, u = _two_surfaces()
    gap = (u > 56.5) & (u < 73.5) & (np.arange(gt.shape[0])[:, None] < 93)
    errs = {}
    for softness in (0.0, 3.0):
        prior = make_prior(DensifyConfig.from_preset("fast", planar_edge_softness=softness).resolved())
        assert prior.edge_softness == softness
        errs[softness] = np.abs(prior.predict(image, sparse).values - gt)[gap].mean()
    assert errs[0.0] > 0.7 and errs[3.0] < 0.2 * errs[0.0]
    # the presets: edge-aware in fast, plain linear in default
    assert make_prior(DensifyConfig.from_preset("fast").resolved()).edge_softness == 5.0
    assert make_prior(DensifyConfig.from_preset("default").resolved()).edge_softness == 0.0
    with pytest.raises(ConfigError, match="planar_edge_softness"):
        DensifyConfig.from_preset("default", planar_edge_softness=-1)
    with pytest.raises(ValueError, match="edge_softness"):
        PlanarPrior(edge_softness=-1)
