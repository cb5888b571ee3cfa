"""Tests of sfm_densify.align: exactness, solver agreement, weights, degenerate inputs, LWLR."""

import numpy as np
import pytest

from sfm_densify.align import (
    disparity_to_depth,
    global_align,
    global_align_disparity,
    lwlr_align,
    poisson_align,
    poisson_system,
    solve_poisson_system,
)


def _scene(H=48, W=64, seed=0):
    """A smooth positive depth with a step edge, in metres."""
    yy, xx = np.mgrid[:H, :W].astype(np.float64)
    d = 2.0 + 0.6 * np.sin(xx / 9.0) * np.cos(yy / 13.0) + 1.5 * yy / H
    d[:, W // 2:] += 0.8
    return d


def _points(H, W, n, seed=0):
    rng = np.random.default_rng(seed)
    flat = rng.choice(H * W, size=n, replace=False)
    return np.unravel_index(flat, (H, W))


def _sparse(depth, ys, xs, noise=0.0, seed=0):
    s = np.zeros_like(depth)
    rng = np.random.default_rng(seed)
    s[ys, xs] = depth[ys, xs] * (1 + noise * rng.standard_normal(len(ys)))
    return s


def _logdiff(a, b):
    return float(np.max(np.abs(np.log(a) - np.log(b))))


# ------------------------------------------------------------------ exactness


@pytest.mark.parametrize("solver", ["multigrid", "direct"])
def test_integrable_field_recovered_from_own_log_gradients(solver):
    truth = _scene()
    H, W = truth.shape
    ys, xs = np.array([3, 40, 25]), np.array([5, 60, 30])
    sparse = _sparse(truth, ys, xs)
    # G = grad log D_r = grad log truth exactly (pure scale, no global fit).
    out = poisson_align(0.37 * truth, sparse, global_fit=False, solver=solver)
    assert _logdiff(out, truth) < 1e-6
    # The same with the global affine fit: D_r affine to the truth, three anchors.
    out = poisson_align((truth - 0.9) / 2.5, sparse, solver=solver)
    assert _logdiff(out, truth) < 1e-6


def test_integrable_field_with_weights_lam_and_confidence():
    # Any weights, lam, confidence: the exact field has zero energy, so it is the minimiser.
    truth = _scene(40, 56)
    ys, xs = _points(40, 56, 30, seed=3)
    rng = np.random.default_rng(1)
    w = np.zeros_like(truth)
    w[ys, xs] = rng.uniform(0.1, 10.0, len(ys))
    conf = rng.uniform(0.0, 2.0, truth.shape)
    out = poisson_align(2.0 * truth, _sparse(truth, ys, xs), weights=w, lam=7.0,
                        gradient_confidence=conf, global_fit=False)
    assert _logdiff(out, truth) < 1e-6


# ------------------------------------------------------------------ fast vs direct


@pytest.mark.parametrize(
    "shape, n, kwargs",
    [
        ((48, 64), 5, {}),
        ((37, 53), 60, {}),
        ((64, 80), 600, {}),
        ((50, 70), 40, {"anchor_radius": 2.5}),
        ((50, 70), 40, {"lam": 50.0}),
        ((45, 66), 80, {"holes": True}),
        ((45, 66), 80, {"confidence": True}),
        ((45, 66), 80, {"global_fit": False}),
        # odd widths at several levels (the solver's column-split halves differ in length)
        ((41, 75), 80, {"holes": True}),
        ((23, 9), 12, {"confidence": True}),
        ((1, 131), 6, {}),
        ((97, 1), 6, {}),
    ],
)
def test_multigrid_matches_direct(shape, n, kwargs):
    kwargs = dict(kwargs)
    H, W = shape
    truth = _scene(H, W)
    rng = np.random.default_rng(n)
    # a prior that is wrong at low frequencies, so the correction is far from constant
    yy, xx = np.mgrid[:H, :W]
    prior = truth * np.exp(0.2 * np.sin(xx / 11.0 + yy / 17.0)) + 0.3
    ys, xs = _points(H, W, n, seed=n)
    sparse = _sparse(truth, ys, xs, noise=0.02, seed=n)
    if kwargs.pop("holes", False):
        prior[10:20, 5:30] = np.nan      # masked out via non-finite prior
        kwargs["valid"] = np.ones((H, W), bool)
        kwargs["valid"][30:, 50:] = False  # and via valid
    if kwargs.pop("confidence", False):
        kwargs["gradient_confidence"] = rng.uniform(0.0, 1.0, (H, W))
    fast = poisson_align(prior, sparse, solver="multigrid", rtol=1e-8, **kwargs)
    ref = poisson_align(prior, sparse, solver="direct", **kwargs)
    assert np.all(np.isfinite(fast))
    np.testing.assert_array_equal(fast > 0, ref > 0)
    m = ref > 0
    assert _logdiff(fast[m], ref[m]) < 1e-5


def test_solver_reports_iterations_and_converges():
    truth = _scene(96, 128)
    ys, xs = _points(96, 128, 200, seed=5)
    prior = truth ** 1.3
    out, info = poisson_align(prior, _sparse(truth, ys, xs), return_info=True)
    assert info["solver"] == "multigrid"
    assert 0 < info["iterations"] < 40
    system = poisson_system(prior, _sparse(truth, ys, xs))
    r, _ = solve_poisson_system(system, rtol=1e-6)
    # relative residual of the returned correction in the full (padded) system
    A_r = (system.d + np.pad(system.cx, ((0, 0), (1, 0)))[:, :-1] + system.cx
           + np.pad(system.cy, ((1, 0), (0, 0)))[:-1] + system.cy) * r[1:-1, 1:-1]
    rr = r[1:-1, 1:-1]
    A_r -= system.cx * np.roll(rr, -1, 1) + np.roll(system.cx * rr, 1, 1)
    A_r -= system.cy * np.roll(rr, -1, 0) + np.roll(system.cy * rr, 1, 0)
    res = np.linalg.norm(system.b - A_r) / np.linalg.norm(system.b)
    assert res < 2e-6


# ------------------------------------------------------------------ weights


def test_zero_weight_equals_dropping_the_point():
    truth = _scene()
    H, W = truth.shape
    ys, xs = _points(H, W, 20, seed=2)
    prior = np.sqrt(truth)
    sparse = _sparse(truth, ys, xs, noise=0.05)
    w = np.ones_like(truth)
    w[ys[0], xs[0]] = 0.0
    dropped = sparse.copy()
    dropped[ys[0], xs[0]] = 0.0
    a = poisson_align(prior, sparse, weights=w, solver="direct")
    b = poisson_align(prior, dropped, solver="direct")
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_heavy_weight_pins_its_point():
    truth = _scene()
    H, W = truth.shape
    ys, xs = _points(H, W, 10, seed=4)
    sparse = _sparse(truth, ys, xs)
    sparse[ys[0], xs[0]] *= 1.3  # an outlier
    prior = truth.copy()
    w = np.ones_like(truth)
    light = poisson_align(prior, sparse, weights=w)
    w[ys[0], xs[0]] = 1e4
    heavy = poisson_align(prior, sparse, weights=w)
    target = np.log(sparse[ys[0], xs[0]])
    # with lam * w = 1 the anchor is a soft constraint that its 4 neighbours outvote
    assert abs(np.log(light[ys[0], xs[0]]) - target) > 0.1
    assert abs(np.log(heavy[ys[0], xs[0]]) - target) < 1e-3


def test_global_align_weighted_least_squares():
    rng = np.random.default_rng(0)
    d = rng.uniform(1, 5, (20, 30))
    s = np.zeros_like(d)
    w = np.zeros_like(d)
    ys, xs = _points(20, 30, 50)
    s[ys, xs] = 2.0 * d[ys, xs] + 0.5 + 0.1 * rng.standard_normal(50)
    w[ys, xs] = rng.uniform(0.5, 3, 50)
    alpha, beta = global_align(d, s, weights=w)
    A = np.stack([d[ys, xs], np.ones(50)], 1) * np.sqrt(w[ys, xs])[:, None]
    ref = np.linalg.lstsq(A, s[ys, xs] * np.sqrt(w[ys, xs]), rcond=None)[0]
    np.testing.assert_allclose([alpha, beta], ref, rtol=1e-10)
    # disparity space: 1 / S = a * disp + b exactly
    disp = 1.0 / d
    s2 = np.zeros_like(d)
    s2[ys, xs] = 1.0 / (0.25 * disp[ys, xs] + 0.1)
    a, b = global_align_disparity(disp, s2)
    np.testing.assert_allclose([a, b], [0.25, 0.1], rtol=1e-9)
    dd = disparity_to_depth(disp, s2)
    np.testing.assert_allclose(dd, 1.0 / (0.25 * disp + 0.1), rtol=1e-9)


# ------------------------------------------------------------------ degenerate inputs


@pytest.mark.parametrize("fn", [poisson_align, lwlr_align, global_align])
def test_no_sparse_point_raises(fn):
    with pytest.raises(ValueError, match="no sparse point"):
        fn(np.ones((10, 12)), np.zeros((10, 12)))
    sparse = np.zeros((10, 12))
    sparse[3, 3] = np.nan
    sparse[4, 4] = -1.0
    with pytest.raises(ValueError, match="no sparse point"):
        fn(np.ones((10, 12)), sparse)


@pytest.mark.parametrize("solver", ["multigrid", "direct"])
def test_one_point_is_scale_only(solver):
    prior = _scene(30, 40)
    sparse = np.zeros_like(prior)
    sparse[10, 20] = 5.0
    out = poisson_align(prior, sparse, solver=solver)
    np.testing.assert_allclose(out, prior * 5.0 / prior[10, 20], rtol=1e-6)
    assert global_align(prior, sparse) == (pytest.approx(5.0 / prior[10, 20]), 0.0)
    out = lwlr_align(prior, sparse)
    np.testing.assert_allclose(out, prior * 5.0 / prior[10, 20], rtol=1e-5)


def test_all_points_at_one_depth():
    prior = _scene(40, 50)
    ys, xs = _points(40, 50, 30, seed=7)
    sparse = np.zeros_like(prior)
    sparse[ys, xs] = 3.0
    alpha, beta = global_align(prior, sparse)
    assert alpha > 0 and beta == 0.0  # scale-only fallback keeps the prior's shape
    for kw in ({}, {"anchor_radius": 2.0}):
        out = poisson_align(prior, sparse, lam=100.0, **kw)
        assert np.all(np.isfinite(out)) and np.all(out > 0)
        assert np.max(np.abs(np.log(out[ys, xs] / 3.0))) < 0.02
    out = lwlr_align(prior, sparse)
    assert np.all(np.isfinite(out)) and np.all(out > 0)


def test_nan_and_inf_in_prior_are_masked():
    truth = _scene(40, 50)
    prior = truth.copy()
    prior[5:9, 5:9] = np.nan
    prior[20, :] = np.inf
    prior[30, 30] = -np.inf
    ys, xs = _points(40, 50, 40, seed=1)
    sparse = _sparse(truth, ys, xs)
    sparse[6, 6] = 2.0   # a point on a NaN prior pixel is ignored
    bad = ~np.isfinite(prior)
    for out in (poisson_align(prior, sparse), poisson_align(prior, sparse, anchor_radius=2),
                poisson_align(prior, sparse, solver="direct"), lwlr_align(prior, sparse)):
        assert np.all(np.isfinite(out))
        assert np.all(out[bad] == 0) and np.all(out[~bad] > 0)
        assert _logdiff(out[~bad], truth[~bad]) < 1e-3


def test_prior_crossing_zero_after_fit_stays_finite():
    # A shifted fit can send D_r + gamma below 0 far from the points: floored, finite.
    truth = _scene(40, 50)
    prior = truth.copy()
    prior[:, :5] = -10.0
    ys, xs = _points(40, 50, 30, seed=2)
    ys, xs = ys[xs >= 5], xs[xs >= 5]
    out = poisson_align(prior, _sparse(truth, ys, xs))
    assert np.all(np.isfinite(out)) and np.all(out > 0)


def test_bad_weights_raise():
    prior = np.ones((10, 10))
    sparse = np.zeros((10, 10))
    sparse[2, 2] = sparse[7, 7] = 1.0
    w = np.ones((10, 10))
    w[2, 2] = np.nan
    with pytest.raises(ValueError, match="weights"):
        poisson_align(prior, sparse, weights=w)
    with pytest.raises(ValueError, match="must both be"):
        poisson_align(prior, sparse[:5])


# ------------------------------------------------------------------ anchors


def test_anchor_radius_reduces_spikes():
    truth = _scene(64, 80)
    prior = truth * np.exp(0.15 * np.linspace(-1, 1, 80))[None, :]
    ys, xs = _points(64, 80, 25, seed=11)
    sparse = _sparse(truth, ys, xs)
    pt = poisson_align(prior, sparse)
    disk = poisson_align(prior, sparse, anchor_radius=3.0)
    rel = lambda d: np.mean(np.abs(d - truth) / truth)  # noqa: E731
    assert rel(disk) < rel(pt)
    # the disk objective also agrees between solvers: within the default rtol's bound of
    # 1e-4 in log depth, and to 1e-5 with a tighter rtol
    ref = poisson_align(prior, sparse, anchor_radius=3.0, solver="direct")
    assert _logdiff(disk, ref) < 1e-4
    assert _logdiff(poisson_align(prior, sparse, anchor_radius=3.0, rtol=1e-6), ref) < 1e-5


# ------------------------------------------------------------------ LWLR


def test_lwlr_recovers_affine_field():
    truth = _scene(40, 60)
    prior = (truth - 0.7) / 3.0
    ys, xs = _points(40, 60, 50, seed=9)
    out = lwlr_align(prior, _sparse(truth, ys, xs))
    np.testing.assert_allclose(out, truth, rtol=1e-5)
    # disparity space
    disp = 0.5 / truth + 0.2
    out = lwlr_align(disp, _sparse(truth, ys, xs), space="disparity")
    np.testing.assert_allclose(out, truth, rtol=1e-5)


def test_lwlr_adapts_locally():
    truth = _scene(40, 60)
    prior = truth.copy()
    prior[:, :30] = (truth[:, :30] - 0.5) / 2.0   # two different affine maps
    prior[:, 30:] = (truth[:, 30:] + 0.4) / 0.5
    ys, xs = _points(40, 60, 400, seed=10)
    out = lwlr_align(prior, _sparse(truth, ys, xs), k=5)
    far = np.abs(np.arange(60) - 29.5) > 6
    err = np.abs(out - truth) / truth
    assert np.median(err[:, far]) < 1e-6
    glob = global_align(prior, _sparse(truth, ys, xs))
    assert np.median(np.abs(glob[0] * prior + glob[1] - truth) / truth) > 0.05


def test_solve_skipped_when_the_prior_passes_through_the_points():
    # a prior that the sparse points lie on (up to float32 rounding, as the embedded
    # interpolation gives): the correction is bounded by the largest anchor residual, so
    # the solve is skipped and the result equals the direct solve to that bound
    truth = _scene(64, 80).astype(np.float32)
    ys, xs = _points(64, 80, 40, seed=3)
    sparse = _sparse(truth, ys, xs)
    out, info = poisson_align(truth, sparse, return_info=True)
    assert info["iterations"] == 0 and info["solver"].startswith("none (anchors within")
    ref = poisson_align(truth, sparse, solver="direct")
    assert _logdiff(out, ref) < 1e-6
    # a prior 1% off at one point: residuals above the bound, the solver runs and agrees
    bent = truth.copy()
    bent[ys[0], xs[0]] *= 1.01
    out, info = poisson_align(bent, sparse, return_info=True)
    assert info["iterations"] > 0
    assert _logdiff(out, poisson_align(bent, sparse, solver="direct")) < 1e-4
