"""Sparse-depth patterns sampled from a dense ground-truth depth (LDCM paper, sec. 4).

The paper's depth-completion experiments and ablation feed the model noisy random
points, image keypoints (SIFT, ORB) and LiDAR-like scan lines. Each function here
takes an (H, W) ground-truth depth (0 or non-finite = no value) and returns an (H, W)
float32 sparse depth in the same units, 0 = no observation. Only pixels with a valid
ground truth are ever sampled. Everything is deterministic given ``seed``.
"""

from __future__ import annotations

import logging
import math
import re
from typing import Optional

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "random_points",
    "keypoints",
    "sift_points",
    "orb_points",
    "lidar_lines",
    "make_pattern",
    "PAPER_PATTERNS",
]

#: The pattern names of the paper's ablation, in the order of the benchmark tables.
PAPER_PATTERNS = (
    "random:100", "random:500", "random:1%", "random:5%",
    "sift", "orb",
    "lidar:64", "lidar:32", "lidar:16", "lidar:8",
)


def _gt_valid(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0)


def _apply_noise(values: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """values * (1 + noise * e), e ~ N(0, 1) clipped to [-3, 3] (keeps depths positive)."""
    if noise <= 0:
        return values
    e = np.clip(rng.standard_normal(values.shape), -3.0, 3.0)
    return values * (1.0 + noise * e)


def _to_map(depth: np.ndarray, ys: np.ndarray, xs: np.ndarray, noise: float,
            rng: np.random.Generator) -> np.ndarray:
    out = np.zeros(depth.shape, dtype=np.float32)
    vals = _apply_noise(np.asarray(depth, dtype=np.float64)[ys, xs], noise, rng)
    out[ys, xs] = vals.astype(np.float32)
    return out


def random_points(
    depth: np.ndarray,
    *,
    count: Optional[int] = None,
    fraction: Optional[float] = None,
    noise: float = 0.01,
    seed: int = 0,
) -> np.ndarray:
    """Uniformly random pixels of the valid ground truth, with multiplicative noise.

    Parameters
    ----------
    depth : (H, W) float, ground-truth depth (any units), 0 / non-finite = invalid.
    count : int, optional
        Number of points (capped at the number of valid pixels).
    fraction : float, optional
        Share of *all* H * W pixels, e.g. 0.01 for "1%" (rounded, capped likewise).
        Exactly one of ``count`` and ``fraction`` must be given.
    noise : float
        Relative noise sigma: S = D * (1 + noise * e), e ~ N(0, 1) clipped to +-3.
    seed : int
        Seed of the point choice and the noise.

    Returns
    -------
    (H, W) float32 sparse depth, 0 = no point.
    """
    if (count is None) == (fraction is None):
        raise ValueError("give exactly one of count and fraction")
    depth = np.asarray(depth)
    valid = _gt_valid(depth)
    n_valid = int(valid.sum())
    n = int(count) if count is not None else int(round(float(fraction) * depth.size))
    if n < 0:
        raise ValueError(f"point count must be >= 0, got {n}")
    if n > n_valid:
        logger.info("random_points: %d points asked, only %d valid pixels", n, n_valid)
        n = n_valid
    rng = np.random.default_rng(seed)
    flat = np.flatnonzero(valid)
    pick = np.sort(rng.choice(flat, size=n, replace=False)) if n else flat[:0]
    ys, xs = np.unravel_index(pick, depth.shape)
    return _to_map(depth, ys, xs, noise, rng)


def keypoints(
    image: np.ndarray,
    depth: np.ndarray,
    *,
    detector: str = "sift",
    max_points: Optional[int] = None,
    noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """Ground-truth depth at the image's SIFT or ORB keypoints (as SfM would observe).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB or (H, W) uint8 grey, same size as ``depth``.
    depth : (H, W) float ground-truth depth, 0 / non-finite = invalid.
    detector : {"sift", "orb"}
        OpenCV detector with its default settings (ORB: at most 500 features unless
        ``max_points`` is given; SIFT: no limit unless given).
    max_points : int, optional
        Detector feature budget (strongest responses kept).
    noise : float
        Relative noise sigma, as in :func:`random_points`.
    seed : int
        Seed of the noise (the detectors are deterministic).

    Returns
    -------
    (H, W) float32 sparse depth; keypoint positions are rounded to the nearest pixel,
    duplicates merged, keypoints on invalid ground truth dropped.
    """
    import cv2

    image = np.asarray(image)
    depth = np.asarray(depth)
    if image.shape[:2] != depth.shape:
        raise ValueError(f"image {image.shape[:2]} and depth {depth.shape} differ in size")
    gray = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image[..., :3]),
                                                      cv2.COLOR_RGB2GRAY)
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    if detector == "sift":
        det = cv2.SIFT_create(nfeatures=int(max_points or 0))
    elif detector == "orb":
        det = cv2.ORB_create(nfeatures=int(max_points or 500))
    else:
        raise ValueError(f"detector must be 'sift' or 'orb', got {detector!r}")
    kps = det.detect(gray, None)
    H, W = depth.shape
    if kps:
        pts = np.array([kp.pt for kp in kps], dtype=np.float64)
        xs = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, W - 1)
        ys = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, H - 1)
        flat = np.unique(ys * W + xs)
    else:
        flat = np.zeros(0, dtype=np.int64)
    ys, xs = np.unravel_index(flat, (H, W))
    keep = _gt_valid(depth)[ys, xs]
    return _to_map(depth, ys[keep], xs[keep], noise, np.random.default_rng(seed))


def sift_points(image: np.ndarray, depth: np.ndarray, **kwargs) -> np.ndarray:
    """:func:`keypoints` with ``detector="sift"``."""
    return keypoints(image, depth, detector="sift", **kwargs)


def orb_points(image: np.ndarray, depth: np.ndarray, **kwargs) -> np.ndarray:
    """:func:`keypoints` with ``detector="orb"``."""
    return keypoints(image, depth, detector="orb", **kwargs)


def lidar_lines(
    depth: np.ndarray,
    n_lines: int,
    *,
    K: Optional[np.ndarray] = None,
    noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """LiDAR-like scan lines: ``n_lines`` beams at evenly spaced elevations.

    With intrinsics, beam k has elevation theta_k = theta_lo + (k + 1/2) (theta_hi -
    theta_lo) / n_lines, where [theta_lo, theta_hi] is the vertical field of view of
    the image's centre column (rows 0 and H - 1), and for every image column u the
    beam hits row v = cy - fy tan(theta_k) sqrt(1 + ((u - cx) / fx)^2) (y down, the
    sensor at the camera centre with a level horizon), so lines curve away from the
    horizon towards the image sides as a spinning LiDAR's do. Without intrinsics the
    lines are the image rows v_k = round((k + 1/2) H / n_lines - 1/2). Every column is
    sampled (azimuth step of one pixel).

    Parameters
    ----------
    depth : (H, W) float ground-truth depth, 0 / non-finite = invalid.
    n_lines : int, number of beams (>= 1).
    K : (3, 3) float, optional pinhole intrinsics in pixels.
    noise : float, relative noise sigma, as in :func:`random_points`.
    seed : int, seed of the noise.

    Returns
    -------
    (H, W) float32 sparse depth; at most ``n_lines * W`` points (rows of different
    beams that round to the same pixel merge).
    """
    depth = np.asarray(depth)
    n_lines = int(n_lines)
    if n_lines < 1:
        raise ValueError(f"n_lines must be >= 1, got {n_lines}")
    H, W = depth.shape
    k = np.arange(n_lines) + 0.5
    if K is None:
        rows = np.rint(k * H / n_lines - 0.5).astype(np.int64)
        ys = np.repeat(rows, W)
        xs = np.tile(np.arange(W), n_lines)
    else:
        K = np.asarray(K, dtype=np.float64)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        hi = math.atan2(cy - 0.0, fy)          # elevation of row 0 (above the horizon)
        lo = math.atan2(cy - (H - 1.0), fy)    # elevation of row H - 1
        theta = lo + k * (hi - lo) / n_lines
        u = np.arange(W, dtype=np.float64)
        stretch = np.sqrt(1.0 + ((u - cx) / fx) ** 2)
        v = cy - fy * np.tan(theta)[:, None] * stretch[None, :]
        ys = np.rint(v).astype(np.int64).ravel()
        xs = np.tile(np.arange(W), n_lines)
        inside = (ys >= 0) & (ys < H)
        ys, xs = ys[inside], xs[inside]
    flat = np.unique(ys * W + xs)
    ys, xs = np.unravel_index(flat, (H, W))
    keep = _gt_valid(depth)[ys, xs]
    return _to_map(depth, ys[keep], xs[keep], noise, np.random.default_rng(seed))


def make_pattern(
    name: str,
    depth: np.ndarray,
    *,
    image: Optional[np.ndarray] = None,
    K: Optional[np.ndarray] = None,
    seed: int = 0,
    noise: Optional[float] = None,
) -> np.ndarray:
    """A pattern by name, as used by the benchmarks.

    Names: ``"random:<count>"`` or ``"random:<percent>%"`` (default noise 0.01),
    ``"sift"``, ``"orb"`` (need ``image``), ``"lidar:<lines>"`` (uses ``K`` when given);
    keypoints and lines default to noise 0. ``noise`` overrides the default.

    Returns
    -------
    (H, W) float32 sparse depth.
    """
    m = re.fullmatch(r"random:(\d+(?:\.\d+)?)(%?)", name)
    if m:
        nz = 0.01 if noise is None else noise
        if m.group(2):
            return random_points(depth, fraction=float(m.group(1)) / 100.0, noise=nz, seed=seed)
        return random_points(depth, count=int(float(m.group(1))), noise=nz, seed=seed)
    nz = 0.0 if noise is None else noise
    if name in ("sift", "orb"):
        if image is None:
            raise ValueError(f"pattern {name!r} needs the image")
        return keypoints(image, depth, detector=name, noise=nz, seed=seed)
    m = re.fullmatch(r"lidar:(\d+)", name)
    if m:
        return lidar_lines(depth, int(m.group(1)), K=K, noise=nz, seed=seed)
    raise ValueError(f"unknown pattern {name!r}")
