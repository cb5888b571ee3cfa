"""Local weighted linear regression of a prior onto sparse depth (Prior-Depth-Anything style)."""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ._common import check_pair, point_weights, sparse_mask, valid_mask
from .global_fit import global_align

__all__ = ["lwlr_align"]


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
    check_pair(prior, sparse_depth)
    vm = valid_mask(prior, valid)
    m = sparse_mask(sparse_depth, vm)
    w_full = point_weights(weights, prior.shape, m)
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

