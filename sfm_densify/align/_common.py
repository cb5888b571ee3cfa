"""Input checks shared by the alignment methods (pure functions over (H, W) arrays)."""

from __future__ import annotations

from typing import Optional

import numpy as np


def sparse_mask(sparse_depth: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    """(H, W) bool: pixels with a sparse depth (> 0, finite), inside ``valid`` if given."""
    with np.errstate(invalid="ignore"):
        m = np.isfinite(sparse_depth) & (sparse_depth > 0)
    if valid is not None:
        m &= valid
    return m


def check_pair(relative_depth: np.ndarray, sparse_depth: np.ndarray) -> None:
    """Raise ValueError unless both maps are (H, W) of the same shape."""
    if relative_depth.ndim != 2 or relative_depth.shape != sparse_depth.shape:
        raise ValueError(
            f"relative_depth {relative_depth.shape} and sparse_depth {sparse_depth.shape} "
            "must both be (H, W)"
        )


def valid_mask(relative_depth: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    """(H, W) bool: pixels where the prior is finite, inside ``valid`` if given."""
    m = np.isfinite(relative_depth)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != relative_depth.shape:
            raise ValueError(f"valid {valid.shape} must match relative_depth {relative_depth.shape}")
        m &= valid
    return m


def point_weights(weights: Optional[np.ndarray], shape, m: np.ndarray) -> np.ndarray:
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

