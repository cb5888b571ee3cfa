"""Dense relative-depth priors.

A prior maps an (undistorted) RGB image, and optionally the view's sparse depth,
to a dense map that is *relative*: correct up to an unknown affine transform in
its own space (depth or disparity). Alignment (:mod:`sfm_densify.align`) turns it
into metric depth.

Interface
---------
``Prior.predict(image, sparse_depth) -> PriorOutput``

* ``image``: (H, W, 3) uint8 RGB, the undistorted view.
* ``sparse_depth``: (H, W) float32 in SfM units (or metres), 0 = no value.
* ``PriorOutput.values``: (H, W) float32 relative map.
* ``PriorOutput.kind``: ``"depth"`` or ``"disparity"`` (inverse depth).
* ``PriorOutput.valid``: (H, W) bool, False where the prior has no opinion
  (sky, masked regions); those pixels are left out of alignment and fusion.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

logger = logging.getLogger(__name__)

PriorKind = Literal["depth", "disparity"]


@dataclass
class PriorOutput:
    """A dense relative map with its kind and validity mask.

    Attributes
    ----------
    values : (H, W) float32
        Relative depth or disparity, up to an unknown affine map.
    kind : {"depth", "disparity"}
        Space in which ``values`` is affine to the truth.
    valid : (H, W) bool
        Pixels where ``values`` can be used.
    """

    values: np.ndarray
    kind: PriorKind
    valid: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in ("depth", "disparity"):
            raise ValueError(f"prior kind must be 'depth' or 'disparity', got {self.kind!r}")
        self.values = np.asarray(self.values, dtype=np.float32)
        self.valid = np.asarray(self.valid, dtype=bool) & np.isfinite(self.values)
        if self.values.shape != self.valid.shape or self.values.ndim != 2:
            raise ValueError(
                f"prior values {self.values.shape} and valid {self.valid.shape} must be equal (H, W)"
            )


@runtime_checkable
class Prior(Protocol):
    """Anything with a ``name`` and ``predict(image, sparse_depth) -> PriorOutput``."""

    name: str

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray) -> PriorOutput: ...


def _interpolate_disparity(uv: np.ndarray, disparity: np.ndarray, height: int, width: int) -> np.ndarray:
    """Piecewise-linear interpolation of disparity over the Delaunay triangulation.

    Inverse depth is an affine function of the pixel coordinates on a 3D plane, so
    interpolating disparity (not depth) is exact on planar triangles. Outside the
    convex hull the nearest point's value is used.
    """
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import cKDTree

    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    grid = np.stack([u.ravel(), v.ravel()], axis=1)
    if len(uv) >= 3 and np.linalg.matrix_rank(uv - uv.mean(0)) == 2:
        out = LinearNDInterpolator(uv, disparity, fill_value=np.nan)(grid)
    else:
        out = np.full(len(grid), np.nan)
    miss = ~np.isfinite(out)
    if miss.any():
        _, nn = cKDTree(uv).query(grid[miss])
        out[miss] = disparity[nn]
    return out.reshape(height, width)


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """Edge-preserving guided filter (He et al. 2010) with a grey guide.

    Parameters
    ----------
    guide : (H, W) float guide image, values in [0, 1].
    src : (H, W) float map to filter.
    radius : box radius in pixels.
    eps : regularisation; larger smooths more across guide edges.
    """
    import cv2

    k = (2 * radius + 1, 2 * radius + 1)
    box = lambda x: cv2.boxFilter(x, cv2.CV_64F, k, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    mean_i, mean_p = box(guide), box(src)
    cov_ip = box(guide * src) - mean_i * mean_p
    var_i = box(guide * guide) - mean_i * mean_i
    a = cov_ip / (var_i + eps)
    b = mean_p - a * mean_i
    return box(a) * guide + box(b)


class GuidedCompletionPrior:
    """The embedded default prior: image-guided completion of the sparse depth.

    Needs no model file. The sparse disparity (1 / depth) is interpolated
    piecewise-linearly over the Delaunay triangulation of the observed pixels
    (exact on planes), extended to the border by the nearest point, and then
    smoothed by a guided filter on the image so that the relative map's gradients
    follow image edges. It is returned as a disparity prior; alignment fits it
    in disparity space.

    Parameters
    ----------
    radius : guided-filter radius in pixels, as a fraction of the image diagonal
        (0 disables the filter).
    eps : guided-filter regularisation (guide in [0, 1]).
    """

    name = "guided"

    def __init__(self, radius: float = 0.01, eps: float = 1e-3):
        self.radius = radius
        self.eps = eps

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray) -> PriorOutput:
        sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
        H, W = sparse_depth.shape
        rows, cols = np.nonzero(np.isfinite(sparse_depth) & (sparse_depth > 0))
        if len(rows) == 0:
            raise ValueError("guided prior: the view has no sparse depth")
        uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
        disp = 1.0 / sparse_depth[rows, cols]
        dense = _interpolate_disparity(uv, disp, H, W)
        r = int(round(self.radius * np.hypot(H, W)))
        if r > 0 and image is not None:
            grey = image.astype(np.float64).mean(axis=2) / 255.0
            # filter log-disparity so the result stays positive
            dense = np.exp(guided_filter(grey, np.log(dense), r, self.eps))
        return PriorOutput(values=dense.astype(np.float32), kind="disparity",
                           valid=np.ones((H, W), dtype=bool))


def default_prior() -> Prior:
    """The prior used when no model is given: :class:`GuidedCompletionPrior`."""
    return GuidedCompletionPrior()


def relative_depth_from_prior(
    prior: PriorOutput, sparse_depth: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Turn a prior into a relative *depth* map ready for Poisson alignment.

    A depth prior is returned as it is. A disparity prior is fitted affinely to the
    sparse disparity (1 / S) in disparity space (paper eq. 2 applied there) and
    inverted there; pixels whose fitted disparity is not positive become invalid.

    Returns
    -------
    relative_depth : (H, W) float64 (metric-ish for disparity priors), valid : (H, W) bool.
    """
    from .align import global_align

    values = prior.values.astype(np.float64)
    valid = prior.valid.copy()
    if prior.kind == "depth":
        return values, valid
    sparse_disp = np.zeros_like(sparse_depth, dtype=np.float64)
    m = np.isfinite(sparse_depth) & (sparse_depth > 0)
    sparse_disp[m] = 1.0 / sparse_depth[m]
    a, b = global_align(values, sparse_disp, weights=weights, valid=valid)
    fitted = a * values + b
    valid &= np.isfinite(fitted) & (fitted > 0)
    depth = np.zeros_like(values)
    depth[valid] = 1.0 / fitted[valid]
    return depth, valid
