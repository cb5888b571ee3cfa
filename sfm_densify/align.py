"""Alignment of a relative-depth prior to sparse metric depth (LDCM paper, sec. 3.2).

All maps are (H, W) arrays; depths are in the sparse depth's units (SfM units or
metres) and 0 (or a non-finite value) in ``sparse_depth`` means "no observation".

``global_align``    eq. 2: least-squares scale and shift, S ~ alpha * D_r + beta.
``lwlr_align``      local weighted linear regression (Prior-Depth-Anything style).
``poisson_align``   eqs. 1, 3, 4 with the data term in log depth (below).

Poisson objective
-----------------
With x = log D the unknown log depth, f = log(alpha * (D_r + gamma)) the log of the
globally aligned depth (gamma = beta / alpha, so grad f = grad log(D_r + gamma) is
the paper's target field G), and r = x - f the log correction::

    E(x) = sum_{(p,q) edges} c_pq ((x_p - x_q) - (f_p - f_q))^2
         + lam * sum_{i in anchors} w_i (x_i - log S_i)^2
         + eps * sum_p (x_p - f_p)^2

Edges are the 4-neighbour pairs of valid pixels, c_pq = (c_p + c_q) / 2 from the
optional per-pixel ``gradient_confidence`` (default 1), w_i the per-point weights
and eps (default 1e-6 per pixel) pulls pixels that no anchor reaches (a connected
region without any sparse point) to the global fit and makes the system definite.
Its minimiser solves the sparse SPD system::

    (L_c + diag(lam * w) + eps * I) r = lam * w * (log S - f)

with L_c the weighted graph Laplacian. The target field is exactly the discrete
gradient of f, so r is a weighted harmonic membrane interpolation of the log
residuals log S_i - f_i at the anchors and the result is D = exp(f + r).

Units: x, f, r are natural logs of depth (dimensionless); c_pq, lam, w_i and eps are
dimensionless weights, so lam = 1 weighs one anchor like one unit-confidence edge.
The weights are stored in float32 (relative rounding < 6e-8) and that rounded system
is the one both solvers solve.

Solvers
-------
``solver="multigrid"`` (default): conjugate gradients preconditioned by one symmetric
aggregation-multigrid V-cycle per iteration: piecewise-constant 2x2 aggregation,
Galerkin coarse operators (again 5-point stencils; their edges scaled by 0.5, which
undoes the over-stiffness of plain aggregation), one red-black Gauss-Seidel sweep
before and after the coarse correction, a dense Cholesky solve on the coarsest level
(<= 100 pixels). Numba kernels (``cache=True``), each pass fused over the rows;
hierarchy in float32, iterate and residual in float64, stopping on the true float64
residual ||b - A r|| <= rtol ||b||. Memory is linear in the pixel count (about 100
bytes per pixel in all). About 9 iterations for rtol = 1e-6 at 480x640, independent of the
number of anchors (8 for rtol = 1e-5). The first call in a fresh environment compiles the kernels (about
10-15 s on the 2-core CI machine); later processes load them from numba's cache.
``solver="direct"``: ``scipy.sparse.linalg.spsolve`` (SuperLU) on the same system, the
reference.

Isolated anchors and spikes
---------------------------
A single pixel has no capacity in 2D: on a fine grid the harmonic correction around
an isolated anchor is a narrow logarithmic dip ("spike") and decays to the mean of the
other anchors a few pixels away. ``anchor_radius=rho > 0`` splats every anchor over the
disk N_rho(a_i) = {p : |p - a_i| <= rho} of valid pixels and replaces the data term by::

    lam * sum_i w_i sum_{p in N_rho(a_i)} (x_p - f_p - (log S_i - f_{a_i}))^2

i.e. the anchor's log residual (not its raw depth) is asserted over its footprint, so
the prior's relative shape inside the disk is kept while the anchor gains capacity.
Overlapping disks average their residuals. ``anchor_radius=0`` is the point objective.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Optional

import numba as nb
from numba.typed import List
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

__all__ = [
    "global_align",
    "global_align_disparity",
    "disparity_to_depth",
    "lwlr_align",
    "poisson_align",
    "poisson_system",
    "solve_poisson_system",
]


# --------------------------------------------------------------------------- helpers


def _sparse_mask(sparse_depth: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        m = np.isfinite(sparse_depth) & (sparse_depth > 0)
    if valid is not None:
        m &= valid
    return m


def _check_pair(relative_depth: np.ndarray, sparse_depth: np.ndarray) -> None:
    if relative_depth.ndim != 2 or relative_depth.shape != sparse_depth.shape:
        raise ValueError(
            f"relative_depth {relative_depth.shape} and sparse_depth {sparse_depth.shape} "
            "must both be (H, W)"
        )


def _valid_mask(relative_depth: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    m = np.isfinite(relative_depth)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != relative_depth.shape:
            raise ValueError(f"valid {valid.shape} must match relative_depth {relative_depth.shape}")
        m &= valid
    return m


def _point_weights(weights: Optional[np.ndarray], shape, m: np.ndarray) -> np.ndarray:
    """Per-pixel weights (H, W) float64; checks the values at the sparse points."""
    if weights is None:
        return np.ones(shape)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != tuple(shape):
        raise ValueError(f"weights {w.shape} must match the depth maps {tuple(shape)}")
    wm = w[m]
    if not np.all(np.isfinite(wm)) or np.any(wm < 0):
        raise ValueError("weights must be finite and >= 0 at the sparse points")
    return w


# --------------------------------------------------------------------------- global fits


def global_align(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
) -> tuple[float, float]:
    """Scale and shift that best map the relative depth onto the sparse depth (eq. 2).

    Parameters
    ----------
    relative_depth : (H, W) float
        Relative depth D_r (unitless, affine to the truth). Non-finite values are ignored.
    sparse_depth : (H, W) float
        Metric depth S, 0 or non-finite = no value.
    weights : (H, W) float, optional
        Per-point weights w_i >= 0 (weighted least squares); points with w_i = 0 are unused.
    valid : (H, W) bool, optional
        Pixels where D_r may be used.

    Returns
    -------
    (alpha, beta) : floats
        S ~ alpha * D_r + beta, in the units of ``sparse_depth``.

    Notes
    -----
    Fallback to a scale-only fit (beta = 0, alpha = sum w S D_r / sum w D_r^2) when
    there is one usable point, when the used D_r values are all equal, or when the
    affine fit has alpha <= 0 (e.g. all sparse points at one depth, or a prior that is
    anti-correlated with the points), so the result always keeps the prior's shape
    with a positive scale. Raises ``ValueError`` when no point is usable.
    """
    relative_depth = np.asarray(relative_depth, dtype=np.float64)
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    _check_pair(relative_depth, sparse_depth)
    m = _sparse_mask(sparse_depth, valid) & np.isfinite(relative_depth)
    w_full = _point_weights(weights, relative_depth.shape, m)
    m &= w_full > 0
    n = int(m.sum())
    if n == 0:
        raise ValueError("global_align: no sparse point with a valid prior value (and weight > 0)")
    d, s, w = relative_depth[m], sparse_depth[m], w_full[m]
    return _affine_fit(d, s, w)


def _affine_fit(d: np.ndarray, s: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    n = len(d)
    if n >= 2 and np.ptp(d) > 1e-12 * max(float(np.abs(d).max()), 1e-30):
        sw = np.sqrt(w)
        A = np.stack([d, np.ones(n)], axis=1) * sw[:, None]
        alpha, beta = np.linalg.lstsq(A, s * sw, rcond=None)[0]
        if alpha > 0:
            return float(alpha), float(beta)
        logger.info("affine fit has scale %.3g <= 0; using the scale-only fit", alpha)
    alpha = float(np.sum(w * s * d) / max(float(np.sum(w * d * d)), 1e-300))
    return alpha, 0.0


def global_align_disparity(
    disparity: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
) -> tuple[float, float]:
    """Scale and shift of a relative disparity: 1 / S ~ a * disp + b (eq. 2 in disparity).

    Parameters
    ----------
    disparity : (H, W) float, relative disparity (affine to 1 / depth).
    sparse_depth : (H, W) float, metric depth S, 0 = no value.
    weights, valid : as in :func:`global_align`.

    Returns
    -------
    (a, b) : floats, in 1 / (units of ``sparse_depth``). Same fallbacks as
    :func:`global_align`.
    """
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(_sparse_mask(sparse_depth, None), 1.0 / sparse_depth, 0.0)
    return global_align(disparity, inv, weights=weights, valid=valid)


def disparity_to_depth(
    disparity: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    max_depth_factor: float = 10.0,
) -> np.ndarray:
    """Metric depth from a relative disparity: global fit in disparity space, then 1 / x.

    Parameters
    ----------
    disparity : (H, W) float, relative disparity.
    sparse_depth : (H, W) float, metric depth S, 0 = no value.
    weights, valid : as in :func:`global_align`.
    max_depth_factor : float
        The aligned disparity is floored at 1 / (max_depth_factor * max S), so depths
        are capped at that many times the farthest sparse point (the far end of an
        affine disparity is unstable and may cross zero).

    Returns
    -------
    (H, W) float64 depth in the units of ``sparse_depth``; 0 outside ``valid`` and
    where ``disparity`` is not finite.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    _check_pair(disparity, sparse_depth)
    vm = _valid_mask(disparity, valid)
    a, b = global_align_disparity(disparity, sparse_depth, weights=weights, valid=vm)
    smax = float(np.max(sparse_depth[_sparse_mask(sparse_depth, vm)]))
    floor = 1.0 / (max_depth_factor * smax)
    out = np.zeros_like(disparity)
    out[vm] = 1.0 / np.maximum(a * disparity[vm] + b, floor)
    return out


# --------------------------------------------------------------------------- LWLR


def lwlr_align(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    k: int = 5,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    space: str = "depth",
    power: float = 1.0,
    ridge: float = 1e-6,
    keep_sparse: bool = True,
) -> np.ndarray:
    """Local weighted linear regression of the prior onto the sparse depth.

    As in Prior-Depth-Anything's KNN alignment: a global fit first, then for every
    valid pixel p a weighted least-squares scale and shift over its ``k`` nearest
    sparse points (image-plane distance d_pk, in pixels)::

        (s_p, t_p) = argmin sum_k omega_pk (T_k - s g_k - t)^2 + ridge * W_p * var_p * (s - 1)^2

    with omega_pk = w_k / d_pk^(2 power), g = the globally aligned prior, T = the sparse
    target (depth, or 1 / depth with ``space="disparity"``), W_p = sum_k omega_pk and
    var_p the omega-weighted variance of the g_k. The ridge only pulls the local slope
    towards the global one (s = 1); it is scale-free and keeps the fit defined when the
    neighbours have (nearly) one prior value (then s = 1 and t fits the local level).
    The default ``power=1`` (residual weight 1 / d, squared-residual weight 1 / d^2)
    matches the reference implementation, which multiplies both sides of the system
    by 1 / d. d is floored at 0.5 px (a pixel's own sparse point).

    Parameters
    ----------
    relative_depth : (H, W) float
        Prior D_r: relative depth (``space="depth"``) or disparity (``"disparity"``).
    sparse_depth : (H, W) float
        Metric depth S, 0 = no value.
    k : int
        Neighbours per pixel (capped at the number of sparse points).
    weights : (H, W) float, optional
        Per-point weights w_i >= 0.
    valid : (H, W) bool, optional
        Pixels to fill; the result is 0 elsewhere and where the prior is not finite.
    space : {"depth", "disparity"}
        Space in which the prior is affine to the truth.
    power : float
        Distance exponent of the residual weight.
    ridge : float
        Pull of the local slope towards the global one (dimensionless).
    keep_sparse : bool
        Return S itself at the sparse pixels (as the reference does).

    Returns
    -------
    (H, W) float32 depth in the units of ``sparse_depth``.
    """
    if space not in ("depth", "disparity"):
        raise ValueError(f"space must be 'depth' or 'disparity', got {space!r}")
    prior = np.asarray(relative_depth, dtype=np.float64)
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    _check_pair(prior, sparse_depth)
    vm = _valid_mask(prior, valid)
    m = _sparse_mask(sparse_depth, vm)
    w_full = _point_weights(weights, prior.shape, m)
    m &= w_full > 0
    if not m.any():
        raise ValueError("lwlr_align: no sparse point with a valid prior value (and weight > 0)")
    target = sparse_depth if space == "depth" else np.where(m, 1.0 / np.where(m, sparse_depth, 1.0), 0.0)
    a, b = global_align(prior, target, weights=w_full, valid=m)
    g = a * prior + b  # globally aligned prior, in the target space

    ys, xs = np.nonzero(m)
    g_s, t_s, w_s = g[ys, xs], target[ys, xs], w_full[ys, xs]
    qy, qx = np.nonzero(vm)
    kk = int(min(k, len(ys)))
    tree = cKDTree(np.stack([ys, xs], axis=1).astype(np.float64))
    dist, nn = tree.query(np.stack([qy, qx], axis=1).astype(np.float64), k=kk, workers=-1)
    if kk == 1:
        dist, nn = dist[:, None], nn[:, None]
    omega = w_s[nn] / np.maximum(dist, 0.5) ** (2.0 * power)  # (N, k) squared-residual weights
    gk, tk = g_s[nn], t_s[nn]
    W0 = omega.sum(1)
    mg = (omega * gk).sum(1) / W0
    mt = (omega * tk).sum(1) / W0
    dg, dt = gk - mg[:, None], tk - mt[:, None]
    var = (omega * dg * dg).sum(1) / W0
    cov = (omega * dg * dt).sum(1) / W0
    # centred normal equations; the ridge acts on the slope only
    reg = ridge * np.maximum(var, 1e-12 * mg * mg + 1e-300)
    s = (cov + reg) / (var + reg)
    t = mt - s * mg
    est = s * g[qy, qx] + t
    out = np.zeros(prior.shape)
    if space == "depth":
        out[qy, qx] = est
        floor = 0.1 * float(sparse_depth[m].min())
        out[qy, qx] = np.maximum(out[qy, qx], floor)
    else:
        floor = 1.0 / (10.0 * float(sparse_depth[m].max()))
        out[qy, qx] = 1.0 / np.maximum(est, floor)
    if keep_sparse:
        out[m] = sparse_depth[m]
    return out.astype(np.float32)


# --------------------------------------------------------------------------- numba kernels
#
# Every grid level is a padded (h + 2, w + 2) array: pixel (i, j) of the level is at
# [i + 1, j + 1]. CX[i, j] is the weight of the edge (i, j) -- (i, j + 1) and CY[i, j]
# of (i, j) -- (i + 1, j) in padded indices; padding and invalid pixels have zero
# weights and a zero diagonal, so they never couple. The multigrid hierarchy is kept
# in float32 (it is only a preconditioner); the outer CG runs in float64 on the exact
# fine operator. Kernels index rows through views so that the inner loops vectorise.

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def _rb_sweep(X, B, CX, CY, INVD, color):
    """Gauss-Seidel relaxation of the pixels with (i + j) % 2 == color."""
    w = X.shape[1] - 2
    for i in range(1, X.shape[0] - 1):
        _row_relax(X, B, CX, CY, INVD, i, w, color)


@nb.njit(**_JIT)
def _rb_first(X, B, INVD, color):
    """First half-sweep from a zero guess (only the diagonal term survives)."""
    w = X.shape[1] - 2
    for i in range(1, X.shape[0] - 1):
        _row_first(X, B, INVD, i, w, color)


@nb.njit(**_JIT)
def _restrict_residual(X, B, CX, CY, DG, Bc, color):
    """Bc = sum over each 2x2 aggregate of (B - A X). The residual is evaluated at the
    ``color`` pixels only: it is exactly zero at the other colour right after that
    colour was relaxed."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    Bc[:, :] = 0.0
    for i in range(1, h + 1):
        j0 = 1 if ((i + 1) & 1) == color else 2
        x0 = X[i]
        xm = X[i - 1]
        xp = X[i + 1]
        b = B[i]
        cx = CX[i]
        cy = CY[i]
        cym = CY[i - 1]
        dg = DG[i]
        bc = Bc[(i + 1) >> 1]
        for t in range((w - j0) // 2 + 1):
            j = j0 + 2 * t
            bc[(j + 1) >> 1] += b[j] - (dg[j] * x0[j] - cx[j - 1] * x0[j - 1] - cx[j] * x0[j + 1]
                                        - cym[j] * xm[j] - cy[j] * xp[j])


@nb.njit(**_JIT)
def _prolong_add(X, Xc):
    """X += P Xc with P the piecewise-constant prolongation of 2x2 aggregation."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    wc = Xc.shape[1] - 2
    for i in range(1, h + 1):
        x0 = X[i]
        xc = Xc[(i + 1) >> 1]
        for J in range(1, wc + 1):
            v = xc[J]
            x0[2 * J - 1] += v
            if 2 * J <= w:
                x0[2 * J] += v


@nb.njit(**_JIT)
def _diag(CX, CY, D, DG, INVD):
    h = CX.shape[0] - 2
    w = CX.shape[1] - 2
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            g = D[i, j] + CX[i, j - 1] + CX[i, j] + CY[i - 1, j] + CY[i, j]
            DG[i, j] = g
            INVD[i, j] = 1.0 / g if g > 0.0 else 0.0


@nb.njit(**_JIT)
def _coarsen(CX, CY, D, CXc, CYc, Dc, escale):
    """Coarse operator of 2x2 aggregation: the Galerkin product P^T A P is again a
    5-point stencil (edge weights = sums of the fine edges crossing between aggregates,
    diagonal term = sum of the fine ones); its edges are scaled by ``escale`` (0.5 undoes
    the factor-2 over-stiffness of piecewise-constant aggregation on a 2D Laplacian)."""
    h = CX.shape[0] - 2
    w = CX.shape[1] - 2
    hc = CXc.shape[0] - 2
    wc = CXc.shape[1] - 2
    for I in range(1, hc + 1):
        i0 = 2 * I - 1
        for J in range(1, wc + 1):
            j0 = 2 * J - 1
            dsum = D[i0, j0] + D[i0, j0 + 1] + D[i0 + 1, j0] + D[i0 + 1, j0 + 1]
            Dc[I, J] = dsum  # padding rows/cols of D are zero
            cx = 0.0
            cy = 0.0
            if J < wc:
                cx = CX[i0, j0 + 1] + CX[i0 + 1, j0 + 1]
            if I < hc:
                cy = CY[i0 + 1, j0] + CY[i0 + 1, j0 + 1]
            CXc[I, J] = cx * escale
            CYc[I, J] = cy * escale


@nb.njit(**_JIT)
def _build_hierarchy(CX0, CY0, D0, escale, coarsest):
    """Float32 multigrid hierarchy from the fine level (padded float32 arrays); returns
    typed lists (fine first) of CX, CY, DG, INVD, X, B and the coarsest Cholesky factor."""
    CXs = List()
    CYs = List()
    DGs = List()
    IVs = List()
    Xs = List()
    Bs = List()
    CX, CY, D = CX0, CY0, D0
    while True:
        hp, wp = CX.shape
        DG = np.empty((hp, wp), dtype=np.float32)  # padding is never read
        IV = np.empty((hp, wp), dtype=np.float32)
        _diag(CX, CY, D, DG, IV)
        CXs.append(CX)
        CYs.append(CY)
        DGs.append(DG)
        IVs.append(IV)
        Xs.append(np.zeros((hp, wp), dtype=np.float32))
        Bs.append(np.zeros((hp, wp), dtype=np.float32))
        h, w = hp - 2, wp - 2
        if h * w <= coarsest or (h == 1 and w == 1):
            break
        hc, wc = (h + 1) // 2, (w + 1) // 2
        CXc = np.zeros((hc + 2, wc + 2), dtype=np.float32)
        CYc = np.zeros((hc + 2, wc + 2), dtype=np.float32)
        Dc = np.zeros((hc + 2, wc + 2), dtype=np.float32)
        _coarsen(CX, CY, D, CXc, CYc, Dc, escale)
        CX, CY, D = CXc, CYc, Dc
    Lc = _dense_factor(CXs[-1], CYs[-1], DGs[-1])
    return CXs, CYs, DGs, IVs, Xs, Bs, Lc


@nb.njit(**_JIT)
def _dense_factor(CX, CY, DG):
    """Cholesky factor (float64, lower) of the coarsest operator; empty aggregates
    (zero diagonal) get an identity row."""
    h = CX.shape[0] - 2
    w = CX.shape[1] - 2
    n = h * w
    A = np.zeros((n, n))
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            p = (i - 1) * w + (j - 1)
            A[p, p] = DG[i, j] if DG[i, j] > 0.0 else 1.0
            if j < w:
                A[p, p + 1] = -CX[i, j]
                A[p + 1, p] = -CX[i, j]
            if i < h:
                A[p, p + w] = -CY[i, j]
                A[p + w, p] = -CY[i, j]
    Lc = np.zeros((n, n))
    for c in range(n):
        s = A[c, c]
        for q in range(c):
            s -= Lc[c, q] * Lc[c, q]
        Lc[c, c] = math.sqrt(max(s, 1e-300))
        for r_ in range(c + 1, n):
            s = A[r_, c]
            for q in range(c):
                s -= Lc[r_, q] * Lc[c, q]
            Lc[r_, c] = s / Lc[c, c]
    return Lc


@nb.njit(**_JIT)
def _dense_solve(Lc, X, B, DG):
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    n = h * w
    y = np.empty(n)
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            y[(i - 1) * w + (j - 1)] = B[i, j]
    for c in range(n):
        s = y[c]
        for q in range(c):
            s -= Lc[c, q] * y[q]
        y[c] = s / Lc[c, c]
    for c in range(n - 1, -1, -1):
        s = y[c]
        for q in range(c + 1, n):
            s -= Lc[q, c] * y[q]
        y[c] = s / Lc[c, c]
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            X[i, j] = y[(i - 1) * w + (j - 1)] if DG[i, j] > 0.0 else 0.0


@nb.njit(**_JIT)
def _vcycle(CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, l0):
    """Symmetric V-cycle from level l0 with zero initial guess: Xs[l0] ~ A^-1 Bs[l0].
    Pre-smoothing red then black (nu times), post-smoothing black then red (its
    adjoint), so the cycle is a symmetric positive definite preconditioner."""
    L = len(Xs)
    for l in range(l0, L - 1):
        X, B, CX, CY, IV = Xs[l], Bs[l], CXs[l], CYs[l], IVs[l]
        _rb_first(X, B, IV, 0)
        _rb_sweep(X, B, CX, CY, IV, 1)
        for _ in range(nu - 1):
            _rb_sweep(X, B, CX, CY, IV, 0)
            _rb_sweep(X, B, CX, CY, IV, 1)
        _restrict_residual(X, B, CX, CY, DGs[l], Bs[l + 1], 0)
    _dense_solve(Lc, Xs[L - 1], Bs[L - 1], DGs[L - 1])
    for l in range(L - 2, l0 - 1, -1):
        X, B, CX, CY, IV = Xs[l], Bs[l], CXs[l], CYs[l], IVs[l]
        _prolong_add(X, Xs[l + 1])
        for _ in range(nu):
            _rb_sweep(X, B, CX, CY, IV, 1)
            _rb_sweep(X, B, CX, CY, IV, 0)


@nb.njit(**_JIT)
def _row_first(X, B, IV, i, w, color):
    x0 = X[i]
    b = B[i]
    iv = IV[i]
    for j in range(1, w + 1):
        x0[j] = b[j] * iv[j] if ((i + j) & 1) == color else 0.0


@nb.njit(**_JIT)
def _row_relax(X, B, CX, CY, IV, i, w, color):
    j0 = 1 if ((i + 1) & 1) == color else 2
    x0 = X[i]
    xm = X[i - 1]
    xp = X[i + 1]
    b = B[i]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    iv = IV[i]
    for t in range((w - j0) // 2 + 1):
        j = j0 + 2 * t
        x0[j] = (b[j] + cx[j - 1] * x0[j - 1] + cx[j] * x0[j + 1]
                 + cym[j] * xm[j] + cy[j] * xp[j]) * iv[j]


@nb.njit(**_JIT)
def _pre_fused(X, B, CX, CY, IV, DG, Bc):
    """One red-black pre-smoothing from a zero guess and the restriction of the
    residual, in a single pass over the rows (red row t, black row t - 1 and the red
    residual of row t - 2 depend only on rows already done). Equivalent to
    _rb_first(0), _rb_sweep(1), _restrict_residual(0)."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    Bc[:, :] = 0.0
    for t in range(1, h + 3):
        if t <= h:
            _row_first(X, B, IV, t, w, 0)
        i = t - 1
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 1)
        i = t - 2
        if 1 <= i <= h:
            j0 = 1 if ((i + 1) & 1) == 0 else 2
            x0 = X[i]
            xm = X[i - 1]
            xp = X[i + 1]
            b = B[i]
            cx = CX[i]
            cy = CY[i]
            cym = CY[i - 1]
            dg = DG[i]
            bc = Bc[(i + 1) >> 1]
            for s in range((w - j0) // 2 + 1):
                j = j0 + 2 * s
                bc[(j + 1) >> 1] += b[j] - (dg[j] * x0[j] - cx[j - 1] * x0[j - 1]
                                            - cx[j] * x0[j + 1] - cym[j] * xm[j] - cy[j] * xp[j])


@nb.njit(**_JIT)
def _post_fused(X, Xc, B, CX, CY, IV, r, do_dot):
    """Prolongation, black then red relaxation and (``do_dot``) the dot product r . X
    in a single pass over the rows. Equivalent to _prolong_add, _rb_sweep(1),
    _rb_sweep(0), _dot_rz(r, X); returns r . X (0 without ``do_dot``)."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    wc = Xc.shape[1] - 2
    s = 0.0
    for t in range(1, h + 3):
        if t <= h:
            x0 = X[t]
            xc = Xc[(t + 1) >> 1]
            for J in range(1, wc + 1):
                v = xc[J]
                x0[2 * J - 1] += v
                if 2 * J <= w:
                    x0[2 * J] += v
        i = t - 1
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 1)
        i = t - 2
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 0)
            if do_dot:
                x0 = X[i]
                ri = r[i]
                for j in range(1, w + 1):
                    s += ri[j] * x0[j]
    return s


@nb.njit(**_JIT)
def _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, r):
    """Xs[0] = V-cycle applied to Bs[0] (= float32 r); returns r . Xs[0]."""
    L = len(Xs)
    if nu != 1:
        _vcycle(CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, 0)
        return _dot_rz(r, Xs[0])
    for l in range(L - 1):
        _pre_fused(Xs[l], Bs[l], CXs[l], CYs[l], IVs[l], DGs[l], Bs[l + 1])
    _dense_solve(Lc, Xs[L - 1], Bs[L - 1], DGs[L - 1])
    s = 0.0
    for l in range(L - 2, -1, -1):
        s = _post_fused(Xs[l], Xs[l + 1], Bs[l], CXs[l], CYs[l], IVs[l], r, l == 0)
    if L == 1:
        s = _dot_rz(r, Xs[0])
    return s


@nb.njit(**_JIT)
def _row_matvec(Q, P, CX, CY, D, i, w):
    q = Q[i]
    p0 = P[i]
    pm = P[i - 1]
    pp = P[i + 1]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    d = D[i]
    s = 0.0
    for j in range(1, w + 1):
        pj = np.float64(p0[j])
        v = (np.float64(d[j]) * pj
             + np.float64(cx[j - 1]) * (pj - np.float64(p0[j - 1]))
             + np.float64(cx[j]) * (pj - np.float64(p0[j + 1]))
             + np.float64(cym[j]) * (pj - np.float64(pm[j]))
             + np.float64(cy[j]) * (pj - np.float64(pp[j])))
        q[j] = v
        s += pj * v
    return s


@nb.njit(**_JIT)
def _row_matvec32(Q, P, CX, CY, D, i, w):
    # float32 arithmetic (the differences p_j - p_n are exact for nearby values);
    # only the dot product accumulates in float64
    q = Q[i]
    p0 = P[i]
    pm = P[i - 1]
    pp = P[i + 1]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    d = D[i]
    s = 0.0
    for j in range(1, w + 1):
        pj = p0[j]
        v = (d[j] * pj + cx[j - 1] * (pj - p0[j - 1]) + cx[j] * (pj - p0[j + 1])
             + cym[j] * (pj - pm[j]) + cy[j] * (pj - pp[j]))
        q[j] = v
        s += np.float64(pj) * np.float64(v)
    return s


@nb.njit(**_JIT)
def _matvec_dot(Q, P, CX, CY, D):
    """Q = A P in float64 with the float32-stored weights; returns P . Q."""
    h = P.shape[0] - 2
    w = P.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        s += _row_matvec(Q, P, CX, CY, D, i, w)
    return s


@nb.njit(**_JIT)
def _p_update_matvec(P, Z, beta, Q, CX, CY, D):
    """P = Z + beta P, then Q = A P (all float32); returns P . Q. One pass: row t of
    P is updated before row t - 1 of Q is formed."""
    h = P.shape[0] - 2
    w = P.shape[1] - 2
    s = 0.0
    for t in range(1, h + 2):
        if t <= h:
            pi = P[t]
            zi = Z[t]
            for j in range(1, w + 1):
                pi[j] = zi[j] + beta * pi[j]
        if t >= 2:
            s += _row_matvec32(Q, P, CX, CY, D, t - 1, w)
    return s


@nb.njit(**_JIT)
def _cg_update(x, r, p, q, a, B0):
    """x += a p, r -= a q, B0 = float32(r); returns |r|^2."""
    h = x.shape[0] - 2
    w = x.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        xi = x[i]
        ri = r[i]
        pi = p[i]
        qi = q[i]
        bi = B0[i]
        for j in range(1, w + 1):
            xi[j] += a * np.float64(pi[j])
            v = ri[j] - a * qi[j]
            ri[j] = v
            bi[j] = v
            s += v * v
    return s


@nb.njit(**_JIT)
def _dot_rz(r, Z):
    h = r.shape[0] - 2
    w = r.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        ri = r[i]
        zi = Z[i]
        for j in range(1, w + 1):
            s += ri[j] * zi[j]
    return s


@nb.njit(**_JIT)
def _true_residual(r, x, b, q, CX, CY, D, B0):
    """r = b - A x in float64 (B0 = float32 r); returns |r|^2."""
    _matvec_dot(q, x, CX, CY, D)
    hp, wp = x.shape
    s = 0.0
    for i in range(hp):
        for j in range(wp):
            v = b[i, j] - q[i, j]
            r[i, j] = v
            B0[i, j] = v
            s += v * v
    return s


@nb.njit(**_JIT)
def _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, rtol, maxiter):
    """Multigrid-preconditioned CG on the fine level. x, b: padded float64; CX, CY, D:
    the padded float32 fine weights (the system as stored). Residual and iterate are
    float64; search directions and A p are float32, so the recursive residual may
    drift: on convergence the true residual is recomputed in float64 and CG restarts
    from it unless ||b - A x||_2 <= rtol ||b||_2. Returns the number of iterations."""
    hp, wp = x.shape
    r = np.zeros((hp, wp))
    q = np.zeros((hp, wp))
    q32 = np.zeros((hp, wp), dtype=np.float32)
    p = np.zeros((hp, wp), dtype=np.float32)
    bn2 = _dot_rz(b, b)
    if bn2 == 0.0:
        x[:, :] = 0.0
        return 0
    tol2 = rtol * rtol * bn2
    B0 = Bs[0]
    Z = Xs[0]
    it = 0
    first = True
    while it < maxiter:
        if first and not np.any(x):
            # zero initial guess: r = b without a product
            rn2 = 0.0
            for i in range(hp):
                for j in range(wp):
                    r[i, j] = b[i, j]
                    B0[i, j] = b[i, j]
            rn2 = bn2
        else:
            rn2 = _true_residual(r, x, b, q, CX, CY, D, B0)
        first = False
        if rn2 <= tol2:
            break
        rz = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, r)
        beta = 0.0
        while it < maxiter:
            it += 1
            pq = _p_update_matvec(p, Z, beta, q32, CX, CY, D)
            if not pq > 0.0:
                break
            a = rz / pq
            rn2 = _cg_update(x, r, p, q32, a, B0)
            if rn2 <= tol2:
                break
            rz_new = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, r)
            beta = rz_new / rz
            rz = rz_new
        if not pq > 0.0:
            break
    return it


@nb.njit(**_JIT)
def _solve_mg(CX, CY, D, b, escale, coarsest, nu, rtol, maxiter):
    """Build the hierarchy and run the preconditioned CG, all in compiled code (typed
    lists never cross into Python). Returns (r padded float64, iterations, levels)."""
    CXs, CYs, DGs, IVs, Xs, Bs, Lc = _build_hierarchy(CX, CY, D, escale, coarsest)
    x = np.zeros(b.shape)
    it = _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, nu, rtol, maxiter)
    return x, it, len(Xs)


# --------------------------------------------------------------------------- system


@nb.njit(**_JIT)
def _assemble(vm, conf, has_conf, eps, F, CX, CY, D):
    """Padded edge weights CX, CY (c_pq = (c_p + c_q) / 2 between valid 4-neighbours),
    D = eps on valid pixels (outputs zero-initialised); F (the log prior) is set to 0
    outside ``vm``."""
    H, W = vm.shape
    for i in range(H):
        for j in range(W):
            if not vm[i, j]:
                F[i, j] = 0.0
                continue
            D[i + 1, j + 1] = eps
            c = conf[i, j] if has_conf else 1.0
            if j + 1 < W and vm[i, j + 1]:
                CX[i + 1, j + 1] = 0.5 * (c + (conf[i, j + 1] if has_conf else 1.0))
            if i + 1 < H and vm[i + 1, j]:
                CY[i + 1, j + 1] = 0.5 * (c + (conf[i + 1, j] if has_conf else 1.0))


@nb.njit(**_JIT)
def _scatter_anchors(D, Bp, vm, ys, xs, wa, res, oy, ox):
    """Adds lam w_i over each anchor's footprint to D and lam w_i res_i to Bp (padded)."""
    H, W = vm.shape
    for a in range(len(ys)):
        for t in range(len(oy)):
            i = ys[a] + oy[t]
            j = xs[a] + ox[t]
            if i < 0 or i >= H or j < 0 or j >= W or not vm[i, j]:
                continue
            D[i + 1, j + 1] += wa[a]
            Bp[i + 1, j + 1] += wa[a] * res[a]


@nb.njit(**_JIT)
def _log_result(F, Xp, vm, out):
    """out = float32(F + r) on valid pixels, -inf elsewhere (exp gives 0 there)."""
    H, W = F.shape
    for i in range(H):
        f = F[i]
        x = Xp[i + 1]
        v = vm[i]
        o = out[i]
        for j in range(W):
            o[j] = f[j] + x[j + 1] if v[j] else -np.inf


def _footprint(radius: float) -> tuple[np.ndarray, np.ndarray]:
    r = int(math.floor(radius))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dy * dy + dx * dx <= radius * radius + 1e-9
    return dy[keep].astype(np.int64), dx[keep].astype(np.int64)


def poisson_system(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    gradient_confidence: Optional[np.ndarray] = None,
    lam: float = 1.0,
    eps: float = 1e-6,
    anchor_radius: float = 0.0,
    global_fit: bool = True,
) -> dict:
    """Assemble the Poisson problem of :func:`poisson_align` (same parameters).

    Returns
    -------
    dict with
        ``f`` (H, W) float64: log of the globally aligned depth (0 outside ``valid``);
        ``cx`` (H, W) float32: weight of the edge (i, j)-(i, j+1), 0 on the last column;
        ``cy`` (H, W) float32: weight of the edge (i, j)-(i+1, j), 0 on the last row;
        ``d`` (H, W) float32: diagonal data + eps term; ``b`` (H, W) float64: right-hand
        side; ``valid`` (H, W) bool; ``alpha``, ``beta``: the global fit (depth space);
        ``n_points``: anchors used. The log correction r = x - f solves
        (L_c + diag(d)) r = b, with the weights exactly as stored (float32: a relative
        rounding below 6e-8; both solvers use these values). ``cx``, ``cy``, ``d``, ``b``
        are views into the arrays padded by one pixel, ``cx_p``, ``cy_p``, ``d_p``, ``b_p``.
    """
    relative_depth = np.asarray(relative_depth, dtype=np.float64)
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    _check_pair(relative_depth, sparse_depth)
    if not lam > 0 or not eps > 0:
        raise ValueError(f"lam ({lam}) and eps ({eps}) must be > 0")
    H, W = relative_depth.shape
    vm = _valid_mask(relative_depth, valid)
    m = _sparse_mask(sparse_depth, vm)
    if weights is not None:
        w_full = _point_weights(weights, (H, W), m)
        m &= w_full > 0
    ys, xs = np.nonzero(m)
    n = len(ys)
    if n == 0:
        raise ValueError("poisson_align: no sparse point with a valid prior value (and weight > 0)")
    s_pts = sparse_depth[ys, xs]
    d_pts = relative_depth[ys, xs]
    w_pts = np.ones(n) if weights is None else w_full[ys, xs]

    floor = logscale = 0.0
    if global_fit:
        alpha, beta = _affine_fit(d_pts, s_pts, w_pts)
        # D_r + gamma <= 0 can happen far from the points with a shifted fit: floor the
        # aligned depth at a tenth of the smallest sparse depth so that log stays finite.
        floor = 0.1 * float(s_pts.min())
    else:
        # "Poisson w/o global alignment": G = grad log D_r with D_r unshifted. A constant
        # log scale (weighted mean log ratio) only sets the level the eps term pulls to.
        with np.errstate(invalid="ignore"):
            vm = vm & (relative_depth > 0)
        keep = vm[ys, xs]
        if not keep.any():
            raise ValueError("poisson_align: no sparse point where the prior is positive")
        ys, xs, s_pts, d_pts, w_pts = ys[keep], xs[keep], s_pts[keep], d_pts[keep], w_pts[keep]
        n = len(ys)
        logscale = float(np.sum(w_pts * (np.log(s_pts) - np.log(d_pts))) / np.sum(w_pts))
        alpha, beta = math.exp(logscale), 0.0

    if gradient_confidence is None:
        conf, has_conf = np.ones((1, 1)), False
    else:
        conf = np.asarray(gradient_confidence, dtype=np.float64)
        if conf.shape != (H, W):
            raise ValueError(f"gradient_confidence {conf.shape} must be {(H, W)}")
        conf, has_conf = np.where(np.isfinite(conf), np.maximum(conf, 0.0), 0.0), True

    # Weights are stored in float32 (the multigrid works on them directly); the system
    # both solvers solve is the one with these rounded weights (relative change < 6e-8).
    with np.errstate(invalid="ignore", divide="ignore"):
        if global_fit:
            f = alpha * relative_depth
            f += beta
            np.maximum(f, floor, out=f)
            np.log(f, out=f)
        else:
            f = np.log(relative_depth)
            f += logscale
    cx_p = np.zeros((H + 2, W + 2), dtype=np.float32)
    cy_p = np.zeros((H + 2, W + 2), dtype=np.float32)
    d_p = np.zeros((H + 2, W + 2), dtype=np.float32)
    b_p = np.zeros((H + 2, W + 2))
    _assemble(vm, conf, has_conf, float(eps), f, cx_p, cy_p, d_p)
    res = np.log(s_pts) - f[ys, xs]  # log residuals at the anchors
    oy, ox = _footprint(anchor_radius) if anchor_radius > 0 else (np.zeros(1, np.int64),) * 2
    _scatter_anchors(d_p, b_p, vm, ys.astype(np.int64), xs.astype(np.int64), lam * w_pts, res,
                     oy, ox)
    inner = (slice(1, -1), slice(1, -1))
    return dict(f=f, cx=cx_p[inner], cy=cy_p[inner], d=d_p[inner], b=b_p[inner], valid=vm,
                cx_p=cx_p, cy_p=cy_p, d_p=d_p, b_p=b_p, alpha=float(alpha), beta=float(beta),
                n_points=n)


def solve_poisson_system(
    system: dict,
    *,
    solver: str = "multigrid",
    rtol: float = 1e-5,
    maxiter: int = 200,
    smooth: int = 1,
    coarsest: int = 100,
    edge_scale: float = 0.5,
) -> tuple[np.ndarray, dict]:
    """Solve (L_c + diag(d)) r = b of :func:`poisson_system` for the log correction r.

    Parameters
    ----------
    system : dict from :func:`poisson_system`.
    solver : {"multigrid", "direct"}
        Multigrid-preconditioned CG (numba) or ``scipy.sparse.linalg.spsolve`` (the
        reference: SuperLU on the valid pixels).
    rtol : float
        Multigrid stopping rule ||b - A r||_2 <= rtol ||b||_2 / max(1, max_i lam w_i)
        (checked on the true float64 residual).
    maxiter : int
        PCG iteration cap (a warning is logged when it is reached).
    smooth : int
        Red-black Gauss-Seidel sweeps before and after each coarse correction.
    coarsest : int
        Coarsen until a level has at most this many pixels; that level is solved densely.
    edge_scale : float
        Scale of the coarse-level edge weights (0.5: see ``_coarsen``).

    Returns
    -------
    r_p : (H + 2, W + 2) float64 correction, padded by one pixel (0 there and outside
    ``valid``); info : dict (solver, iterations, levels, seconds).
    """
    vm = system["valid"]
    H, W = vm.shape
    t0 = time.perf_counter()
    if solver == "direct":
        r_p = np.zeros((H + 2, W + 2))
        r_p[1:-1, 1:-1] = _solve_direct(system["cx"], system["cy"], system["d"], system["b"], vm)
        info = dict(solver="direct", iterations=0, levels=1)
    elif solver == "multigrid":
        cx_p, cy_p, d_p, b_p = system["cx_p"], system["cy_p"], system["d_p"], system["b_p"]
        # b scales with the anchor weights while the error of the far field does not:
        # tighten the tolerance by the heaviest anchor so heavy weights keep the accuracy
        rtol_eff = float(rtol) / max(1.0, float(d_p.max()))
        r_p, it, levels = _solve_mg(cx_p, cy_p, d_p, b_p, np.float32(edge_scale), int(coarsest),
                                    int(smooth), rtol_eff, int(maxiter))
        if it >= maxiter:
            logger.warning("poisson multigrid: no convergence to rtol %.1e in %d iterations",
                           rtol, maxiter)
        r_p[1:-1, 1:-1][~vm] = 0.0
        info = dict(solver="multigrid", iterations=int(it), levels=int(levels))
    else:
        raise ValueError(f"solver must be 'multigrid' or 'direct', got {solver!r}")
    info["seconds"] = time.perf_counter() - t0
    return r_p, info


def poisson_matrix(cx, cy, d, vm) -> sp.csr_matrix:
    """The system matrix over the valid pixels (raster order), in CSR.

    Parameters
    ----------
    cx : (H, W) edge weights to the right neighbour; cy : (H, W) to the one below;
    d : (H, W) diagonal (anchor and eps) terms; vm : (H, W) bool valid pixels.
    """
    cx, cy, d = (np.asarray(a, dtype=np.float64) for a in (cx, cy, d))
    H, W = d.shape
    idx = -np.ones((H, W), dtype=np.int64)
    nv = int(vm.sum())
    idx[vm] = np.arange(nv)
    rows, cols, vals = [], [], []
    diag = d[vm].copy()
    for c, a, bb in (
        (cx[:, :-1], idx[:, :-1], idx[:, 1:]),
        (cy[:-1, :], idx[:-1, :], idx[1:, :]),
    ):
        e = (c > 0) & (a >= 0) & (bb >= 0)
        pa, pb, ce = a[e], bb[e], c[e]
        rows += [pa, pb]
        cols += [pb, pa]
        vals += [-ce, -ce]
        np.add.at(diag, pa, ce)
        np.add.at(diag, pb, ce)
    rows.append(np.arange(nv))
    cols.append(np.arange(nv))
    vals.append(diag)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(nv, nv))


def _solve_direct(cx, cy, d, b, vm) -> np.ndarray:
    """scipy spsolve of the same system over the valid pixels (the reference)."""
    A = poisson_matrix(cx, cy, d, vm).tocsc()
    r = np.zeros(d.shape)
    r[vm] = spla.spsolve(A, np.asarray(b)[vm])
    return r


# --------------------------------------------------------------------------- Poisson


def poisson_align(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    gradient_confidence: Optional[np.ndarray] = None,
    lam: float = 1.0,
    eps: float = 1e-6,
    anchor_radius: float = 0.0,
    global_fit: bool = True,
    solver: str = "multigrid",
    rtol: float = 1e-5,
    return_info: bool = False,
    **solver_options,
):
    """Metric dense depth from a relative prior and sparse depth (eqs. 1-4, log data term).

    Minimises the objective of the module docstring (to ``rtol``; ``solver="direct"``
    exactly).

    Parameters
    ----------
    relative_depth : (H, W) float
        Relative depth D_r, affine to the truth in depth space. Non-finite pixels are
        left out (returned as 0). For a disparity prior use :func:`disparity_to_depth`
        first.
    sparse_depth : (H, W) float
        Metric depth S (SfM units or metres), 0 or non-finite = no value.
    weights : (H, W) float >= 0, optional
        Per-point weights w_i of the data term (default 1); 0 drops a point.
    valid : (H, W) bool, optional
        Pixels to solve for; outside, no edge, no anchor, output 0.
    gradient_confidence : (H, W) float >= 0, optional
        Per-pixel confidence c_p of the gradient term (edge weight (c_p + c_q) / 2);
        c = 0 cuts a pixel from its neighbours (it then follows the global fit).
    lam : float
        Data-term weight relative to one unit-confidence edge (dimensionless: both
        terms are in squared log depth).
    eps : float
        Per-pixel pull towards the global fit (keeps the problem definite).
    anchor_radius : float
        Footprint radius in pixels of each anchor (0 = point anchors); see the module
        docstring ("Isolated anchors and spikes") for the objective.
    global_fit : bool
        False: the ablation "Poisson without global alignment", G = grad log D_r with
        D_r unshifted (pixels where D_r <= 0 are left out).
    solver : {"multigrid", "direct"}
        See :func:`solve_poisson_system`; ``solver_options`` are passed on to it.
    rtol : float
        Relative residual of the multigrid solve (see :func:`solve_poisson_system`);
        the default 1e-5 kept the log depth within 3e-6 of the direct solve on every
        benchmark problem (1e-6: within 6e-7, about one more iteration).
    return_info : bool
        Also return a dict (alpha, beta, n_points, solver info, timings in seconds).

    Returns
    -------
    depth : (H, W) float32 depth in the units of ``sparse_depth``; 0 outside ``valid``.
    info : dict, only with ``return_info``.

    Notes
    -----
    Degenerate inputs: no usable sparse point raises ``ValueError``. One point (with
    point anchors): the scale-only fit passes through it, the correction is 0 and the
    result is (S_1 / D_r,1) * D_r. All points at one depth: the affine fit is
    degenerate (alpha = 0), the scale-only fit is the global fit (see
    :func:`global_align`) and the correction bends it towards the points. Non-finite
    prior values are left out; the output is finite everywhere.
    """
    t0 = time.perf_counter()
    system = poisson_system(relative_depth, sparse_depth, weights=weights, valid=valid,
                            gradient_confidence=gradient_confidence, lam=lam, eps=eps,
                            anchor_radius=anchor_radius, global_fit=global_fit)
    t1 = time.perf_counter()
    vm, f = system["valid"], system["f"]
    H, W = f.shape
    if system["n_points"] == 1 and anchor_radius <= 0 and global_fit:
        r_p = np.zeros((H + 2, W + 2))
        info = dict(solver="none (one point: scale-only fit)", iterations=0, levels=0,
                    seconds=0.0)
    else:
        r_p, info = solve_poisson_system(system, solver=solver, rtol=rtol, **solver_options)
    out = np.empty((H, W), dtype=np.float32)
    _log_result(f, r_p, vm, out)
    np.exp(out, out=out)
    if return_info:
        info = dict(info, alpha=system["alpha"], beta=system["beta"],
                    n_points=system["n_points"], setup_seconds=t1 - t0,
                    total_seconds=time.perf_counter() - t0)
        return out, info
    return out
