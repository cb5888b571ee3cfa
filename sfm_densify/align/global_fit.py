"""Global fits of a relative prior to sparse metric depth (LDCM paper, eq. 2).

``global_align``           least-squares scale and shift, S ~ alpha * D_r + beta.
``global_align_disparity`` the same in disparity space, 1 / S ~ a * disp + b.
``disparity_to_depth``     a relative disparity made metric depth: the fit above, then 1 / x.

All maps are (H, W) arrays; depths are in the sparse depth's units (SfM units or
metres), and 0 or a non-finite value in ``sparse_depth`` means "no observation".
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ._common import check_pair, point_weights, sparse_mask, valid_mask

logger = logging.getLogger(__name__)

__all__ = ["global_align", "global_align_disparity", "disparity_to_depth", "affine_fit"]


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
    check_pair(relative_depth, sparse_depth)
    m = sparse_mask(sparse_depth, valid) & np.isfinite(relative_depth)
    w_full = point_weights(weights, relative_depth.shape, m)
    m &= w_full > 0
    n = int(m.sum())
    if n == 0:
        raise ValueError("global_align: no sparse point with a valid prior value (and weight > 0)")
    d, s, w = relative_depth[m], sparse_depth[m], w_full[m]
    return affine_fit(d, s, w)


def affine_fit(d: np.ndarray, s: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least-squares ``s ~ alpha * d + beta`` over (N,) samples, with the scale-only
    fallbacks of :func:`global_align`."""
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
        inv = np.where(sparse_mask(sparse_depth, None), 1.0 / sparse_depth, 0.0)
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
    check_pair(disparity, sparse_depth)
    vm = valid_mask(disparity, valid)
    a, b = global_align_disparity(disparity, sparse_depth, weights=weights, valid=vm)
    smax = float(np.max(sparse_depth[sparse_mask(sparse_depth, vm)]))
    floor = 1.0 / (max_depth_factor * smax)
    out = np.zeros_like(disparity)
    out[vm] = 1.0 / np.maximum(a * disparity[vm] + b, floor)
    return out

