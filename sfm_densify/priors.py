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
import math
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numba as nb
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


def nearest_fill(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Give every pixel the value of its nearest known pixel (Euclidean distance).

    Parameters
    ----------
    values : (H, W) float map; only pixels where ``known`` is True are read.
    known : (H, W) bool, at least one True.
    """
    import cv2

    # distance transform with labels: each zero pixel of the input is a seed with its own label
    _, labels = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    seeds = np.flatnonzero(known.ravel())
    # labels are numbered 1.. in raster order of the seed pixels
    return values.ravel()[seeds][labels.ravel() - 1].reshape(values.shape)


@nb.njit(cache=True, nogil=True)
def _rasterize_triangles(simplices, uv, values, out):
    """Barycentric interpolation of ``values`` over each triangle, at the pixel centres
    inside it (COLMAP convention: pixel (i, j) has its centre at (j + 0.5, i + 0.5)).
    A pixel on an edge shared by two triangles gets the same value from either."""
    H, W = out.shape
    for t in range(simplices.shape[0]):
        a, b, c = simplices[t, 0], simplices[t, 1], simplices[t, 2]
        xa, ya = uv[a, 0], uv[a, 1]
        xb, yb = uv[b, 0], uv[b, 1]
        xc, yc = uv[c, 0], uv[c, 1]
        det = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
        if det == 0.0:
            continue
        j0 = max(0, int(math.ceil(min(xa, xb, xc) - 0.5)))
        j1 = min(W - 1, int(math.floor(max(xa, xb, xc) - 0.5)))
        i0 = max(0, int(math.ceil(min(ya, yb, yc) - 0.5)))
        i1 = min(H - 1, int(math.floor(max(ya, yb, yc) - 0.5)))
        va, vb, vc = values[a], values[b], values[c]
        tol = -1e-12
        for i in range(i0, i1 + 1):
            py = i + 0.5
            for j in range(j0, j1 + 1):
                px = j + 0.5
                l1 = ((yb - yc) * (px - xc) + (xc - xb) * (py - yc)) / det
                l2 = ((yc - ya) * (px - xc) + (xa - xc) * (py - yc)) / det
                l3 = 1.0 - l1 - l2
                if l1 >= tol and l2 >= tol and l3 >= tol:
                    out[i, j] = l1 * va + l2 * vb + l3 * vc


def planar_interpolation(uv: np.ndarray, values: np.ndarray, height: int, width: int) -> np.ndarray:
    """Piecewise-linear interpolation over the Delaunay triangulation of ``uv``.

    The triangles are rasterised (numba): each pixel centre inside a triangle takes the
    barycentric blend of its vertices' values.

    Parameters
    ----------
    uv : (N, 2) pixel coordinates (COLMAP convention) of the samples.
    values : (N,) sample values.
    height, width : output size in pixels.

    Returns
    -------
    (H, W) float64 at pixel centres; NaN outside the convex hull (and everywhere when
    fewer than 3 samples, or all on one line).
    """
    from scipy.spatial import Delaunay, QhullError

    out = np.full((height, width), np.nan)
    if len(uv) < 3:
        return out
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    try:
        tri = Delaunay(uv)
    except QhullError:  # all points on one line
        return out
    _rasterize_triangles(np.ascontiguousarray(tri.simplices, dtype=np.int64), uv,
                         np.ascontiguousarray(values, dtype=np.float64), out)
    return out


class PlanarPrior:
    """The embedded default prior: piecewise-planar completion of the sparse depth.

    Needs no model file. The sparse depth is interpolated linearly in depth over the
    Delaunay triangulation of the observed pixels. Pixels outside the triangulation
    take the nearest observed value, up to ``max_extrapolation`` (a fraction of the
    image diagonal) beyond it; farther pixels are invalid.

    Inside the triangulation this *is* linear interpolation, so an alignment has
    nothing to correct there; the prior's contribution is the short extrapolation band.
    Interpolating in depth (rather than in log depth or disparity) keeps grazing
    surfaces, such as a floor seen at a low angle, from being pulled towards the
    foreground across depth edges; the variants that measured worse are listed in
    ``docs/embedded-prior.md``.

    Parameters
    ----------
    max_extrapolation : how far beyond the triangulation the nearest value is used,
        as a fraction of the image diagonal (inf = everywhere).
    """

    name = "planar"

    def __init__(self, max_extrapolation: float = 0.03):
        if not max_extrapolation >= 0:
            raise ValueError(f"max_extrapolation must be >= 0, got {max_extrapolation}")
        self.max_extrapolation = max_extrapolation

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray) -> PriorOutput:
        """Dense relative (here: already metric) depth of one view.

        Parameters
        ----------
        image : (H, W, 3) uint8 RGB (unused: the planar prior looks at the depth only).
        sparse_depth : (H, W) camera z, 0 = no observation.

        Returns
        -------
        :class:`PriorOutput` of kind "depth", in the sparse depth's units.
        """
        sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
        H, W = sparse_depth.shape
        known = np.isfinite(sparse_depth) & (sparse_depth > 0)
        rows, cols = np.nonzero(known)
        if len(rows) == 0:
            raise ValueError("planar prior: the view has no sparse depth")
        values = np.zeros((H, W))
        values[known] = sparse_depth[known]
        uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
        dense = planar_interpolation(uv, values[rows, cols], H, W)
        miss = ~np.isfinite(dense)
        valid = np.ones((H, W), dtype=bool)
        if miss.any():
            dense[miss] = nearest_fill(values, known)[miss]
            if np.isfinite(self.max_extrapolation) and (~miss).any():
                import cv2

                dist = cv2.distanceTransform(miss.astype(np.uint8), cv2.DIST_L2, 5)
                valid = dist <= self.max_extrapolation * np.hypot(H, W)
        return PriorOutput(values=dense.astype(np.float32), kind="depth", valid=valid)


def default_prior() -> Prior:
    """The prior used when no model is given: :class:`PlanarPrior`."""
    return PlanarPrior()


def relative_depth_from_prior(
    prior: PriorOutput, sparse_depth: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Turn a prior into a relative *depth* map ready for Poisson alignment.

    A depth prior is returned as it is. A disparity prior is fitted affinely to the
    sparse disparity (1 / S) in disparity space (paper eq. 2 applied there) and
    inverted there (:func:`sfm_densify.align.disparity_to_depth`).

    Returns
    -------
    relative_depth : (H, W) float64 (metric for disparity priors), valid : (H, W) bool.
    """
    from .align import disparity_to_depth

    values = prior.values.astype(np.float64)
    if prior.kind == "depth":
        return values, prior.valid.copy()
    depth = disparity_to_depth(values, sparse_depth, weights=weights, valid=prior.valid)
    return depth, prior.valid & (depth > 0)
