"""Evaluation metrics (the LDCM paper's protocol, appendix "Evaluation protocol").

Depth metrics compare a predicted depth map against ground truth over pixels where
both exist (> 0 and finite). Reconstruction metrics compare point sets in one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def _both_valid(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.isfinite(pred) & np.isfinite(gt) & (pred > 0) & (gt > 0)


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    """REL, delta1, RMSE, MAE, coverage and the share within 2% of a depth map.

    Parameters
    ----------
    pred, gt : (H, W) or (N,) float arrays, same units; 0 or non-finite = no value.

    Returns
    -------
    dict with ``rel`` (mean |pred - gt| / gt), ``delta1`` (share with
    max(pred/gt, gt/pred) < 1.25), ``rmse``, ``mae`` (units of the input),
    ``coverage`` (share of ground-truth pixels that got a prediction), ``within_2pct``
    (share of ground-truth pixels whose prediction is within 2% of it: coverage and
    accuracy in one figure, the share of the surface a depth map gets right) and ``n``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    gt_valid = np.isfinite(gt) & (gt > 0)
    m = _both_valid(pred, gt)
    n_gt = int(gt_valid.sum())
    if m.sum() == 0:
        return dict(rel=float("nan"), delta1=float("nan"), rmse=float("nan"), mae=float("nan"),
                    coverage=0.0, within_2pct=0.0, n=0)
    p, g = pred[m], gt[m]
    err = np.abs(p - g)
    ratio = np.maximum(p / g, g / p)
    return dict(
        rel=float(np.mean(err / g)),
        delta1=float(np.mean(ratio < 1.25)),
        rmse=float(np.sqrt(np.mean(err**2))),
        mae=float(np.mean(err)),
        coverage=float(m.sum() / max(n_gt, 1)),
        within_2pct=float((err <= 0.02 * g).sum() / max(n_gt, 1)),
        n=int(m.sum()),
    )


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s * R @ src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : (N, 3) corresponding points, N >= 3, not collinear.

    Returns
    -------
    s : float scale, R : (3, 3) rotation, t : (3,) translation.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two (N>=3, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


@dataclass
class FScore:
    threshold: float
    precision: float
    recall: float
    fscore: float


def fscores(pred_points: np.ndarray, gt_points: np.ndarray, thresholds, *,
            gt_tree: "cKDTree | None" = None) -> list[FScore]:
    """Precision, recall and F-score of a reconstructed point set (Knapitsch et al. 2017).

    Parameters
    ----------
    pred_points : (N, 3) reconstructed points, same frame and units as ``gt_points``.
    gt_points : (M, 3) dense samples of the ground-truth surface.
    thresholds : distances (same units) under which a point counts as correct.
    gt_tree : a cKDTree of ``gt_points`` to reuse across calls (built if None).

    Returns
    -------
    one :class:`FScore` per threshold, from one pair of nearest-neighbour queries.
    """
    pred_points = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    gt_points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(pred_points) == 0 or len(gt_points) == 0:
        return [FScore(float(t), 0.0, 0.0, 0.0) for t in thresholds]
    tree = cKDTree(gt_points) if gt_tree is None else gt_tree
    d_pred = tree.query(pred_points, workers=-1)[0]
    d_gt = cKDTree(pred_points).query(gt_points, workers=-1)[0]
    out = []
    for t in thresholds:
        p, r = float(np.mean(d_pred < t)), float(np.mean(d_gt < t))
        out.append(FScore(float(t), p, r, 0.0 if p + r == 0 else 2 * p * r / (p + r)))
    return out


def fscore(pred_points: np.ndarray, gt_points: np.ndarray, threshold: float) -> FScore:
    """:func:`fscores` at one threshold."""
    return fscores(pred_points, gt_points, [threshold])[0]
