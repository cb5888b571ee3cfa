"""The embedded prior and the prior-to-depth conversion, against closed-form answers."""

import numpy as np
import pytest

from sfm_densify.priors import PlanarPrior, PriorOutput, nearest_fill, plane_fill, relative_depth_from_prior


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


def test_beyond_the_triangulation_a_slanted_floor_goes_on_along_its_plane():
    # a floor seen at a slant (1/z affine in the pixel), SfM points only in the middle
    H, W = 120, 160
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    gt = 1.0 / (0.05 + 0.004 * v + 0.0005 * u)
    rng = np.random.default_rng(0)
    sparse = np.zeros((H, W))
    r, c = rng.integers(40, 80, 60), rng.integers(50, 110, 60)
    sparse[r, c] = gt[r, c]
    out = PlanarPrior(max_extrapolation=0.15).predict(None, sparse)
    beyond = out.valid & (out.extrapolation > 0)
    assert beyond.sum() > 2000
    np.testing.assert_allclose(out.values[beyond], gt[beyond], rtol=0.005)
    # the nearest value, as before, was off by more than 10% at the band's far side
    nearest = nearest_fill(sparse, sparse > 0)
    assert np.max(np.abs(nearest[beyond] / gt[beyond] - 1)) > 0.1


def test_plane_fill_keeps_the_nearest_value_where_no_plane_fits():
    H, W = 60, 80
    known = np.zeros((H, W), bool)
    values = np.zeros((H, W))
    # two surfaces side by side (a depth edge): no plane fits a point's neighbours
    known[20:40:3, 20:40:3] = True
    values[20:40:3, 20:40:3] = np.where(np.arange(20, 40, 3)[None, :] < 30, 2.0, 4.0)
    fill = ~known
    out = plane_fill(values, known, fill)
    # beside the edge the fit fails; inside each surface it is flat (to rounding)
    np.testing.assert_allclose(out[fill], nearest_fill(values, known)[fill], rtol=1e-12)
    np.testing.assert_array_equal(out[known], values[known])
    # points on one line fix no plane either
    line = np.zeros((H, W), bool)
    line[30, 10:70:4] = True
    ramp = np.where(line, 1.0 + 0.01 * np.arange(W)[None, :], 0.0)
    np.testing.assert_allclose(plane_fill(ramp, line, ~line)[~line], nearest_fill(ramp, line)[~line])
    with pytest.raises(ValueError, match="no known pixel"):
        plane_fill(values, np.zeros((H, W), bool), fill)
    with pytest.raises(ValueError, match="one"):
        plane_fill(values, known[:, :10], fill)
    with pytest.raises(ValueError, match="finite depth above 0"):
        plane_fill(np.where(known, 0.0, 1.0), known, fill)
    with pytest.raises(ValueError, match="neighbours >= 2"):
        plane_fill(values, known, fill, neighbours=0)
    with pytest.raises(ValueError, match="max_factor >= 1"):
        plane_fill(values, known, fill, max_factor=0.5)
    # no more known pixels than a plane's neighbours: the nearest value, even on a ramp
    few = np.zeros((H, W), bool)
    few[10:50:10, 10:70:20] = True  # 4 x 3 = 12 points, 8 neighbours needed besides each
    ramp = np.where(few, 1.0 + 0.01 * np.arange(W)[None, :], 0.0)
    np.testing.assert_allclose(plane_fill(ramp, few, ~few, neighbours=12)[~few], nearest_fill(ramp, few)[~few])


def test_plane_fill_is_bounded_where_the_plane_recedes_behind_the_camera():
    H, W = 40, 200
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    inv = 1.0 - 0.008 * u  # 1/z reaches 0 at u = 125: the plane is seen up to its horizon
    known = (u < 60) & (np.arange(H)[:, None] % 4 == 0) & (np.arange(W)[None, :] % 4 == 0)
    values = np.where(known, 1.0 / inv, 0.0)
    out = plane_fill(values, known, ~known)
    near = nearest_fill(values, known)
    ratio = out / near
    assert np.all(ratio <= 2.0 + 1e-9) and np.all(ratio >= 0.5 - 1e-9)
    # up to the bound it follows the plane; beyond the horizon it stays at the bound
    ok = (u > 70) & (u < 100) & (np.abs(1.0 / inv / near) < 1.9)
    np.testing.assert_allclose(out[ok], 1.0 / inv[ok], rtol=1e-6)
    np.testing.assert_allclose(ratio[u > 130], 2.0)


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
        prior = make_prior(DensifyConfig.from_preset("fast", planar_extrapolation=fraction).resolved())
        out = prior.predict(image, sparse)
        # the hull spans rows 0-20 and columns 0-25; the band reaches fraction * diagonal beyond it
        assert out.valid[:21, :26].all()
        assert out.valid[20 + int(fraction * diag) - 1, 10]
        assert not out.valid[20 + int(np.ceil(fraction * diag)) + 2:, :].any()
        np.testing.assert_allclose(out.values[out.valid], 3.0)
    # with the multi-view stage the prior reaches --mv-extrapolation, which confirms the rest
    assert make_prior(DensifyConfig.from_preset("default").resolved()).max_extrapolation == 0.15
    assert make_prior(DensifyConfig.from_preset("default", mv_extrapolation=0.0).resolved()).max_extrapolation == 0.03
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
    # the presets: edge-aware in both, with a sharper gate in default; its prior mends
    # the smeared gap as well
    assert make_prior(DensifyConfig.from_preset("fast").resolved()).edge_softness == 5.0
    default_prior = make_prior(DensifyConfig.from_preset("default").resolved())
    assert default_prior.edge_softness == 4.0
    assert np.abs(default_prior.predict(image, sparse).values - gt)[gap].mean() < 0.2 * errs[0.0]
    with pytest.raises(ConfigError, match="planar_edge_softness"):
        DensifyConfig.from_preset("default", planar_edge_softness=-1)
    with pytest.raises(ValueError, match="edge_softness"):
        PlanarPrior(edge_softness=-1)


def _edges_by_rule(lab, inv_texture2, vi, vj, i, j, skip2):
    """The edge rule of ``_edges_from_vertex`` for one pixel, by recursion over parents."""
    from sfm_densify.priors import _toward

    di, dj = i - vi, j - vj
    r = max(abs(di), abs(dj))
    if r == 0:
        return 0.0
    pi, pj = _toward(di, r), _toward(dj, r)
    gi, gj = (_toward(pi, r - 1), _toward(pj, r - 1)) if r >= 2 else (0, 0)
    e = _edges_by_rule(lab, inv_texture2, vi, vj, vi + pi, vj + pj, skip2)
    if gi * gi + gj * gj >= skip2:
        d = lab[i, j].astype(np.float64) - lab[vi + gi, vj + gj]
        span2 = (di - gi) ** 2 + (dj - gj) ** 2
        e = max(e, float(d @ d) * inv_texture2[i, j] * 4.0 / span2)
    return e


def test_edge_walk_follows_its_rule_over_the_whole_box():
    from sfm_densify.priors import _edges_from_vertex

    rng = np.random.default_rng(5)
    H, W = 30, 40
    lab = rng.uniform(0, 255, (H, W, 3)).astype(np.float32)
    inv_texture2 = rng.uniform(0.1, 1.0, (H, W)).astype(np.float32)
    for _ in range(20):
        i0, j0 = rng.integers(0, 10), rng.integers(0, 15)
        i1, j1 = rng.integers(i0, H), rng.integers(j0, W)
        vi, vj = rng.integers(i0, i1 + 1), rng.integers(j0, j1 + 1)  # corners and borders included
        edge = np.full((i1 - i0 + 1, j1 - j0 + 1), -1.0, np.float32)
        _edges_from_vertex(lab, inv_texture2, vi, vj, i0, i1, j0, j1, 16.0, edge)
        ref = np.array([[_edges_by_rule(lab, inv_texture2, vi, vj, i, j, 16.0) for j in range(j0, j1 + 1)]
                        for i in range(i0, i1 + 1)])
        np.testing.assert_allclose(edge, ref, rtol=1e-5)


def test_edge_gating_does_not_depend_on_the_edge_direction_or_underflow():
    """A box before a wall split along a diagonal line does as well as along a column, at
    the shipped softness, and a pixel behind strong edges towards all three vertices
    takes the least-gated one's value (no weight underflows)."""
    from sfm_densify.priors import EDGE_SOFTNESS, planar_interpolation

    H, W = 120, 160
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    errs = {}
    for name, side in (("column", lambda x, y: x - 65), ("diagonal", lambda x, y: (x + y - 125) / np.sqrt(2))):
        rng = np.random.default_rng(2)
        near = side(u, v) < 0
        gt = np.where(near, 2.0, 5.0)
        image = np.where(near[..., None], 200, 40).astype(np.uint8).repeat(3, axis=2)
        uv = np.floor(rng.uniform([0, 0], [W, H], (80, 2))) + 0.5
        uv = uv[np.abs(side(uv[:, 0], uv[:, 1])) > 6]  # SfM points off the edge (4 px are skipped)
        depth = np.where(side(uv[:, 0], uv[:, 1]) < 0, 2.0, 5.0)
        linear = planar_interpolation(uv, depth, H, W)
        gated = planar_interpolation(uv, depth, H, W, image=image, edge_softness=EDGE_SOFTNESS)
        band = ~np.isnan(linear) & (np.abs(linear - gt) > 0.1)  # where linear interpolation smears
        errs[name] = (np.abs(linear - gt)[band].mean(), np.abs(gated - gt)[band].mean())
    for lin_err, gated_err in errs.values():
        assert lin_err > 0.8 and gated_err < 0.05 * lin_err
    assert errs["diagonal"][1] < 2.0 * errs["column"][1]
    # one pixel ringed by a white line: all three vertices lie behind it, the first one
    # least (its line crosses the ring where it is thinnest on the pixel grid). At a small
    # softness every exp(-e / softness) is below 1e-30; taken relative to the least-gated
    # vertex, the weights still single that vertex out, where absolute ones all fell to
    # the same floor and gave the plain mean of the three (2.0)
    N = 161
    image = np.zeros((N, N, 3), np.uint8)
    yy, xx = np.mgrid[0:N, 0:N]
    image[np.abs(np.hypot(yy - 50, xx - 50) - 25) < 1.5] = 255
    uv = np.array([[0.5, 0.5], [160.5, 0.5], [0.5, 160.5]])
    values = np.array([1.0, 2.0, 3.0])
    assert abs(planar_interpolation(uv, values, N, N)[50, 50] - 1.9375) < 1e-9
    gated = planar_interpolation(uv, values, N, N, image=image, edge_softness=0.5)
    assert abs(gated[50, 50] - 1.0) < 1e-3


def test_triangles_within_two_percent_stay_linear():
    from sfm_densify.priors import planar_interpolation

    H, W = 60, 80
    uv = np.array([[0.5, 0.5], [79.5, 0.5], [0.5, 59.5], [79.5, 59.5]])
    image = np.zeros((H, W, 3), np.uint8)
    image[:, 40:] = 255  # a strong edge through every triangle
    values = np.array([3.0, 3.05, 3.02, 3.06])  # within 2% of each other
    gated = planar_interpolation(uv, values, H, W, image=image, edge_softness=5.0)
    linear = planar_interpolation(uv, values, H, W)
    np.testing.assert_array_equal(gated, linear)


def test_the_planar_prior_gives_each_pixel_s_distance_beyond_its_triangulation():
    sparse = np.zeros((50, 100))
    for (x, y) in ((20, 10), (60, 10), (60, 40), (20, 40), (40, 25)):
        sparse[y, x] = 2.0
    for reach in (0.03, 0.1):
        out = PlanarPrior(max_extrapolation=reach).predict(None, sparse)
        d = out.extrapolation
        assert d.shape == (50, 100) and d.dtype == np.float32
        assert np.all(d[10:41, 20:61] == 0)
        assert abs(d[25, 80] - 20) < 1 and abs(d[25, 5] - 15) < 1 and abs(d[45, 40] - 5) < 1
        np.testing.assert_array_equal(out.valid, d <= reach * np.hypot(50, 100))
    collinear = np.zeros((20, 30))
    collinear[5, 5] = collinear[5, 15] = collinear[5, 25] = 1.0  # no triangle: all filled, all valid
    out = PlanarPrior().predict(None, collinear)
    assert out.valid.all() and np.all(out.extrapolation == 0)


def test_pixels_beyond_the_prior_s_reach_keep_a_depth_only_where_the_photos_confirm_it():
    from sfm_densify.config import DepthConfig
    from sfm_densify.pipeline import drop_unconfirmed, planar_reach

    d = DepthConfig(multiview=True, planar_extrapolation=0.03, mv_extrapolation=0.15, mv_extrapolation_ncc=0.7)
    assert planar_reach(d) == 0.15 and planar_reach(DepthConfig(planar_extrapolation=0.03)) == 0.03
    assert planar_reach(DepthConfig(multiview=True, mv_extrapolation=0.0, planar_extrapolation=0.03)) == 0.03
    assert planar_reach(DepthConfig(multiview=True, planar_extrapolation=0.2)) == 0.2  # the wider one wins
    H, W = 60, 80  # reach 0.03 x 100 = 3 px
    sparse = np.zeros((H, W))
    sparse[20, 20] = sparse[20, 40] = sparse[40, 40] = sparse[40, 20] = 2.0
    prior = PlanarPrior(max_extrapolation=0.15).predict(None, sparse)
    depth = np.where(prior.valid, prior.values, 0).astype(np.float32)
    score = np.zeros((H, W), np.float32)
    score[:, 50:] = 0.8  # confirmed on the right (the hull ends at x = 40, the wider reach at 55)
    score[30, 8] = 0.9  # and one pixel on the left: a patch smaller than BEYOND_REACH_MIN_AREA
    out, n_beyond = drop_unconfirmed(depth, score, prior.extrapolation, d)
    masked, n_masked = drop_unconfirmed(depth, score, prior.extrapolation, d, keep=np.arange(W) < 52)
    assert n_masked == int(prior.valid[:, 50:52].sum()) and not np.any(masked[:, 52:] > 0)
    # a confirmed pixel whose cost minimum is not distinct (other depths match as well) loses it
    distinct = np.where(np.arange(H)[:, None] < 30, 0.5, 0.01).astype(np.float32) * np.ones((H, W), np.float32)
    flat_min, n_distinct = drop_unconfirmed(depth, score, prior.extrapolation, d, distinct=distinct)
    assert np.all(flat_min[30:, 50:] == 0) and np.all(flat_min[:30, 50:][prior.valid[:30, 50:]] == 2.0)
    assert n_distinct == int(prior.valid[:30, 50:].sum())
    # the pixels the prior reaches with --planar-extrapolation alone, exactly
    np.testing.assert_array_equal(out[:, :50] > 0, PlanarPrior(max_extrapolation=0.03).predict(None, sparse).valid[:, :50])
    assert np.all(out[20:41, 20:41] == 2.0) and out[30, 42] == 2.0  # inside, and 2 px beyond: kept
    assert out[30, 10] == 0 and out[5, 30] == 0 and out[30, 47] == 0  # beyond, not confirmed
    assert prior.valid[30, 8] and out[30, 8] == 0  # confirmed, but alone
    reached = prior.valid[:, 50:]  # beyond, confirmed: kept as far as the wider reach goes
    assert reached.any() and np.all(out[:, 50:][reached] == 2.0) and not np.any(out[:, 50:][~reached])
    assert n_beyond == int(reached.sum())
