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
from typing import Literal, Optional, Protocol, runtime_checkable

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


def planar_interpolation(uv: np.ndarray, values: np.ndarray, height: int, width: int,
                         *, image: Optional[np.ndarray] = None, max_ratio: float = np.inf,
                         edge_values: Optional[np.ndarray] = None) -> np.ndarray:
    """Piecewise-linear interpolation over the Delaunay triangulation of ``uv``.

    With an ``image``, triangles whose vertex ``edge_values`` (default: ``values``;
    positive, e.g. depth) differ by more than a factor ``max_ratio`` (they span a depth discontinuity, where a plane through them is
    wrong) are filled edge-aware instead: each pixel takes the value of the vertex
    whose colour is closest to its own.

    Parameters
    ----------
    uv : (N, 2) pixel coordinates (COLMAP convention) of the samples.
    values : (N,) sample values.
    height, width : output size in pixels.
    image : (H, W, 3) uint8 RGB or None.
    max_ratio : vertex-value ratio above which a triangle counts as a discontinuity.

    Returns
    -------
    (H, W) float64 at pixel centres; NaN outside the convex hull.
    """
    from scipy.spatial import Delaunay, QhullError

    out = np.full((height, width), np.nan)
    if len(uv) < 3:
        return out
    try:
        tri = Delaunay(uv)
    except QhullError:  # all points on one line
        return out
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    xy = np.stack([u.ravel(), v.ravel()], axis=1)
    simplex = tri.find_simplex(xy)
    inside = simplex >= 0
    s = simplex[inside]
    T = tri.transform[s]
    b2 = np.einsum("nij,nj->ni", T[:, :2], xy[inside] - T[:, 2])
    bary = np.concatenate([b2, 1 - b2.sum(1, keepdims=True)], axis=1)
    vert = tri.simplices[s]
    vals = values[vert]
    flat = np.sum(bary * vals, axis=1)
    if image is not None and np.isfinite(max_ratio):
        ev = values if edge_values is None else np.asarray(edge_values, dtype=np.float64)
        vmin, vmax = ev[tri.simplices].min(1), ev[tri.simplices].max(1)
        jump = (vmax > max_ratio * vmin)[s]
        if jump.any():
            img = image.reshape(-1, 3).astype(np.float32)
            col = np.clip(np.floor(uv).astype(int), 0, [width - 1, height - 1])
            vert_rgb = img[col[:, 1] * width + col[:, 0]]
            pix = img[np.flatnonzero(inside)[jump]]
            d = np.sum((vert_rgb[vert[jump]] - pix[:, None, :]) ** 2, axis=2)
            d -= 1e-3 * bary[jump]  # ties go to the nearer vertex
            flat[jump] = vals[jump][np.arange(jump.sum()), np.argmin(d, axis=1)]
    out.ravel()[np.flatnonzero(inside)] = flat
    return out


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


#: interpolation spaces of :class:`PlanarPrior`: (from depth, back to depth)
_SPACES = {
    "disparity": (lambda z: 1.0 / z, lambda x: 1.0 / x),
    "depth": (lambda z: z, lambda x: x),
    "log": (np.log, np.exp),
}


class PlanarPrior:
    """The embedded default prior: piecewise-planar completion of the sparse depth.

    Needs no model file. The sparse depth is interpolated linearly over the
    Delaunay triangulation of the observed pixels, in depth (default), log-depth or
    disparity (1 / depth, exact on planar triangles since inverse depth is affine
    in the pixel on a plane). Pixels outside the triangulation take the nearest
    observed value, up to ``max_extrapolation`` (a fraction of the image diagonal)
    beyond it; farther pixels are invalid. A disparity interpolation is returned as
    a disparity prior (alignment fits it in disparity space), the others as depth.

    Why depth space: on the embedded example (24 views), depth / log / disparity
    gave REL 0.074 / 0.067 / 0.063 but F-score at 2% of the diagonal 0.967 / 0.942 /
    0.916: across depth edges disparity interpolation pulls the background (the
    floor, seen at grazing angles) towards the foreground, which REL (divided by
    the true depth) punishes less than the 3D distance does.

    Two image-guided variants are options, off by default because they measured
    worse (README, "Embedded prior"):

    * ``edge_ratio``: triangles whose vertex values differ by more than this factor
      span a depth edge; their pixels take the vertex of the closest colour (default
      example: F at 2% 0.967 -> 0.855).
    * ``guide_radius``: a guided filter on the image smooths the log map (lund's
      withheld SfM points: median relative error 1.5% -> 3.6% at radius 0.01, since
      image edges there are mostly texture).

    Parameters
    ----------
    space : "depth", "log" or "disparity": where the interpolation is linear.
    edge_ratio : vertex depth ratio marking a depth-edge triangle (inf = off).
    max_extrapolation : how far beyond the triangulation the nearest value is used,
        as a fraction of the image diagonal (inf = everywhere).
    guide_radius : guided-filter radius as a fraction of the image diagonal (0 = off).
    guide_eps : guided-filter regularisation (guide values in [0, 1]).
    """

    name = "planar"

    def __init__(self, space: str = "depth", edge_ratio: float = np.inf, max_extrapolation: float = 0.03,
                 guide_radius: float = 0.0, guide_eps: float = 1e-3):
        if space not in _SPACES:
            raise ValueError(f"planar prior space must be one of {sorted(_SPACES)}, got {space!r}")
        self.space = space
        self.edge_ratio = edge_ratio
        self.max_extrapolation = max_extrapolation
        self.guide_radius = guide_radius
        self.guide_eps = guide_eps

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray) -> PriorOutput:
        sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
        H, W = sparse_depth.shape
        known = np.isfinite(sparse_depth) & (sparse_depth > 0)
        rows, cols = np.nonzero(known)
        if len(rows) == 0:
            raise ValueError("planar prior: the view has no sparse depth")
        to_space, from_space = _SPACES[self.space]
        in_space = np.zeros((H, W))
        in_space[known] = to_space(sparse_depth[known])
        uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
        dense = planar_interpolation(uv, in_space[rows, cols], H, W, image=image,
                                     max_ratio=self.edge_ratio, edge_values=sparse_depth[rows, cols])
        miss = ~np.isfinite(dense)
        valid = np.ones((H, W), dtype=bool)
        if miss.any():
            dense[miss] = nearest_fill(in_space, known)[miss]
            if np.isfinite(self.max_extrapolation) and (~miss).any():
                import cv2

                dist = cv2.distanceTransform(miss.astype(np.uint8), cv2.DIST_L2, 5)
                valid = dist <= self.max_extrapolation * np.hypot(H, W)
        depth = from_space(dense)
        r = int(round(self.guide_radius * np.hypot(H, W)))
        if r > 0 and image is not None:
            grey = image.astype(np.float64).mean(axis=2) / 255.0
            # filter the log so that the result stays positive
            depth = np.exp(guided_filter(grey, np.log(np.maximum(depth, 1e-12)), r, self.guide_eps))
        if self.space == "disparity":
            return PriorOutput(values=(1.0 / depth).astype(np.float32), kind="disparity", valid=valid)
        return PriorOutput(values=depth.astype(np.float32), kind="depth", valid=valid)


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
