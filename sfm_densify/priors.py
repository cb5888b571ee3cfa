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
from typing import Literal, Optional, Protocol, runtime_checkable

import numba as nb
import numpy as np

from .config import DepthConfig

logger = logging.getLogger(__name__)

#: Default image-edge softness of the planar prior (CIELAB units, 8-bit scale): the
#: ``planar_edge_softness`` option's.
EDGE_SOFTNESS = DepthConfig.planar_edge_softness
#: Default reach beyond the triangulation (fraction of the image diagonal): the
#: ``planar_extrapolation`` option's.
MAX_EXTRAPOLATION = DepthConfig.planar_extrapolation
#: Side of the window (pixels at half resolution) of the planar prior's texture level.
TEXTURE_WINDOW = 15
#: Beyond the triangulation (:func:`plane_fill`): the SfM points a local inverse-depth
#: plane is fitted to (a point and its nearest neighbours in the image), the largest
#: relative misfit of any of them for the plane to be used, and the most the
#: extrapolated depth may differ from the nearest point's (a factor).
EXTRAPOLATION_NEIGHBOURS = 8
EXTRAPOLATION_MAX_MISFIT = 0.03
EXTRAPOLATION_MAX_FACTOR = 2.0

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
    extrapolation : (H, W) float32 or None
        How far each pixel lies beyond the region where the prior interpolates, in pixels
        (0 inside it): the planar prior's distance from the triangulation of the SfM
        points (0 everywhere where they make no triangle). None for a prior without
        such a region (a network's).
    """

    values: np.ndarray
    kind: PriorKind
    valid: np.ndarray
    extrapolation: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.kind not in ("depth", "disparity"):
            raise ValueError(f"prior kind must be 'depth' or 'disparity', got {self.kind!r}")
        self.values = np.asarray(self.values, dtype=np.float32)
        self.valid = np.asarray(self.valid, dtype=bool) & np.isfinite(self.values)
        if self.values.shape != self.valid.shape or self.values.ndim != 2:
            raise ValueError(
                f"prior values {self.values.shape} and valid {self.valid.shape} must be equal (H, W)"
            )
        if self.extrapolation is not None:
            self.extrapolation = np.asarray(self.extrapolation, dtype=np.float32)
            if self.extrapolation.shape != self.values.shape:
                raise ValueError(f"prior extrapolation {self.extrapolation.shape} and values "
                                 f"{self.values.shape} must be equal (H, W)")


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
    seeds = np.flatnonzero(known.ravel())
    return values.ravel()[seeds][_nearest_known(known)]


def _nearest_known(known: np.ndarray) -> np.ndarray:
    """(H, W) int64: for every pixel, the index of its nearest known pixel among the
    known pixels in raster order (``np.flatnonzero(known)``), by OpenCV's 5 x 5 chamfer
    approximation of the Euclidean distance (ties and near-ties may pick another of
    the nearest)."""
    import cv2

    # distance transform with labels: each zero pixel of the input is a seed with its own
    # label, numbered 1.. in raster order of the seed pixels
    _, labels = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    return labels.astype(np.int64) - 1


def plane_fill(values: np.ndarray, known: np.ndarray, fill: np.ndarray,
               neighbours: int = EXTRAPOLATION_NEIGHBOURS, max_misfit: float = EXTRAPOLATION_MAX_MISFIT,
               max_factor: float = EXTRAPOLATION_MAX_FACTOR) -> np.ndarray:
    """Extrapolate a sparse depth map along local planes.

    Each pixel of ``fill`` is continued from its nearest known pixel along that point's
    local plane: the inverse depth (linear in the image on any plane) fitted by least
    squares to the point and its ``neighbours`` nearest known pixels. Where the fit
    misses any of them by more than ``max_misfit`` (relative), or their spread across
    the narrower direction is under 2 px (about on one line), or there are no more than
    ``neighbours`` known pixels at all, the plane is flat (the nearest value, as
    :func:`nearest_fill`). The result is
    kept within a factor ``max_factor`` of the nearest value, and at that bound where
    the plane passes behind the camera. A floor or a wall seen at a slant goes on
    coming nearer or receding beyond its last SfM point, instead of keeping that
    point's depth.

    Parameters
    ----------
    values : (H, W) depth (camera z, any units); read where ``known``.
    known : (H, W) bool, the known pixels (at least one).
    fill : (H, W) bool, the pixels to extrapolate.
    neighbours : known pixels besides the nearest one that its plane is fitted to (>= 2).
    max_misfit : largest relative misfit of the plane at those pixels.
    max_factor : bound on the ratio of the result to the nearest value (>= 1).

    Returns
    -------
    (H, W) float64: the extrapolated depth at ``fill``, ``values`` elsewhere.
    """
    from scipy.spatial import cKDTree

    values = np.asarray(values, dtype=np.float64)
    known, fill = np.asarray(known, dtype=bool), np.asarray(fill, dtype=bool)
    if values.ndim != 2 or known.shape != values.shape or fill.shape != values.shape:
        raise ValueError(f"plane_fill: values {values.shape}, known {known.shape} and fill {fill.shape} "
                         "must be one (H, W) shape")
    if not known.any():
        raise ValueError("plane_fill: no known pixel")
    if not np.all(np.isfinite(values[known]) & (values[known] > 0)):
        raise ValueError("plane_fill: every known pixel needs a finite depth above 0")
    if neighbours < 2 or max_misfit < 0 or not max_factor >= 1.0:
        raise ValueError(f"plane_fill: needs neighbours >= 2 (got {neighbours}), max_misfit >= 0 "
                         f"(got {max_misfit}) and max_factor >= 1 (got {max_factor})")
    out = values.copy()
    if not fill.any():
        return out
    rows, cols = np.nonzero(known)  # raster order, as the labels below number them
    uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
    z = values[rows, cols]
    inv = 1.0 / z
    n = len(z)
    fi, fj = np.nonzero(fill)
    seed = _nearest_known(known)[fi, fj]
    gradient = np.zeros((n, 2))
    if n > neighbours:
        # planes only for the points some pixel continues from (those near the border)
        used = np.unique(seed)
        m = len(used)
        _, near = cKDTree(uv).query(uv[used], neighbours + 1)
        offset = uv[near] - uv[used][:, None, :]  # (m, k + 1, 2), pixels
        A = np.concatenate([offset, np.ones((m, neighbours + 1, 1))], axis=2)
        normal = np.einsum("nki,nkj->nij", A, A)
        # a spread of at least 2 px across every direction: points on one line fix no plane
        centred = offset - offset.mean(axis=1, keepdims=True)
        spread = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", centred, centred) / (neighbours + 1))[:, 0]
        ok = spread >= 4.0
        normal[~ok] = np.eye(3)
        plane = np.linalg.solve(normal, np.einsum("nki,nk->ni", A, inv[near])[..., None])[..., 0]
        misfit = np.abs(np.einsum("nki,ni->nk", A, plane) - inv[near]) / inv[near]
        ok &= misfit.max(axis=1) <= max_misfit
        gradient[used[ok]] = plane[ok, :2]
    e = inv[seed] + gradient[seed, 0] * (fj + 0.5 - uv[seed, 0]) + gradient[seed, 1] * (fi + 0.5 - uv[seed, 1])
    with np.errstate(divide="ignore"):
        d = np.where(e > 0, 1.0 / np.where(e > 0, e, 1.0), np.inf)
    out[fi, fj] = np.clip(d, z[seed] / max_factor, z[seed] * max_factor)
    return out


@nb.njit(cache=True, nogil=True, inline="always")
def _triangle(simplices, uv, t):
    """Triangle t's vertex indices, their pixel coordinates and the barycentric
    determinant (0 for a degenerate triangle)."""
    a, b, c = simplices[t, 0], simplices[t, 1], simplices[t, 2]
    xa, ya = uv[a, 0], uv[a, 1]
    xb, yb = uv[b, 0], uv[b, 1]
    xc, yc = uv[c, 0], uv[c, 1]
    return a, b, c, xa, ya, xb, yb, xc, yc, (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)


@nb.njit(cache=True, nogil=True)
def _triangle_box(xa, ya, xb, yb, xc, yc, height, width):
    """Rows i0..i1 and columns j0..j1 of the pixel centres a triangle's box holds."""
    j0 = max(0, int(math.ceil(min(xa, xb, xc) - 0.5)))
    j1 = min(width - 1, int(math.floor(max(xa, xb, xc) - 0.5)))
    i0 = max(0, int(math.ceil(min(ya, yb, yc) - 0.5)))
    i1 = min(height - 1, int(math.floor(max(ya, yb, yc) - 0.5)))
    return i0, i1, j0, j1


@nb.njit(cache=True, nogil=True)
def _rasterize_triangle_ids(simplices, uv, ids):
    """Write into ``ids`` (H, W) int64 the index of the triangle that covers each pixel
    centre (COLMAP convention: pixel (i, j) has its centre at (j + 0.5, i + 0.5)); a
    pixel on an edge shared by two triangles goes to the later one; -1 elsewhere."""
    H, W = ids.shape
    for t in range(simplices.shape[0]):
        a, b, c, xa, ya, xb, yb, xc, yc, det = _triangle(simplices, uv, t)
        if det == 0.0:
            continue
        i0, i1, j0, j1 = _triangle_box(xa, ya, xb, yb, xc, yc, H, W)
        tol = -1e-12
        for i in range(i0, i1 + 1):
            py = i + 0.5
            for j in range(j0, j1 + 1):
                px = j + 0.5
                l1 = ((yb - yc) * (px - xc) + (xc - xb) * (py - yc)) / det
                l2 = ((yc - ya) * (px - xc) + (xa - xc) * (py - yc)) / det
                l3 = 1.0 - l1 - l2
                if l1 >= tol and l2 >= tol and l3 >= tol:
                    ids[i, j] = t


@nb.njit(cache=True, nogil=True, inline="always")
def _toward(o, c):
    """The integer offset one Chebyshev ring nearer the origin on the line to offset o
    (o at ring c >= 1)."""
    return int(math.floor(o * (c - 1) / c + 0.5))


@nb.njit(cache=True, nogil=True)
def _edges_from_vertex(lab, inv_texture2, vi, vj, i0, i1, j0, j1, skip2, edge):
    """For every pixel (i, j) of the box i0..i1 x j0..j1, the square of the largest
    colour step on the digital line from the vertex's pixel (vi, vj) to it: each pixel's
    value is the larger of its parent's (the line's pixel one ring nearer the vertex) and
    the colour difference to its grandparent, scaled to a 2 px step (the two rings span
    2 to 2.8 px, by direction) and divided by the texture level there (``inv_texture2``:
    its inverse square); steps whose nearer end lies within sqrt(skip2) px of the vertex
    are left out. Rings are filled outwards, so parents come first.
    ``edge``: (i1 - i0 + 1, j1 - j0 + 1) float32 output."""
    R = max(vi - i0, i1 - vi, vj - j0, j1 - vj)
    edge[vi - i0, vj - j0] = 0.0
    for r in range(1, R + 1):
        for side in range(4):
            # ring r as four runs: top and bottom rows, then left and right columns inside them
            if side < 2:
                i = vi - r if side == 0 else vi + r
                if i < i0 or i > i1:
                    continue
                lo, hi = max(vj - r, j0), min(vj + r, j1)
            else:
                jj = vj - r if side == 2 else vj + r
                if jj < j0 or jj > j1:
                    continue
                lo, hi = max(vi - r + 1, i0), min(vi + r - 1, i1)
            for q in range(lo, hi + 1):
                if side < 2:
                    j = q
                else:
                    i, j = q, jj
                di, dj = i - vi, j - vj
                pi, pj = _toward(di, r), _toward(dj, r)
                if r >= 2:
                    gi, gj = _toward(pi, r - 1), _toward(pj, r - 1)
                else:
                    gi, gj = 0, 0
                e = edge[pi + vi - i0, pj + vj - j0]
                if gi * gi + gj * gj >= skip2:
                    a0 = lab[i, j, 0] - lab[gi + vi, gj + vj, 0]
                    a1 = lab[i, j, 1] - lab[gi + vi, gj + vj, 1]
                    a2 = lab[i, j, 2] - lab[gi + vi, gj + vj, 2]
                    # per 2 px of line: the step to the grandparent spans 2 to 2.8 px
                    span2 = (di - gi) * (di - gi) + (dj - gj) * (dj - gj)
                    d2 = (a0 * a0 + a1 * a1 + a2 * a2) * inv_texture2[i, j] * (4.0 / span2)
                    if d2 > e:
                        e = d2
                edge[i - i0, j - j0] = e


@nb.njit(cache=True, nogil=True, parallel=True)
def _interpolate_triangles(ids, simplices, uv, values, flat, lab, inv_texture2, softness, skip, out):
    """Barycentric blend of each covered pixel's triangle vertices (triangle index in
    ``ids``): linear in the triangles marked in ``flat``; elsewhere each vertex's weight
    is scaled by exp(-(e - e_min) / softness), e the largest colour step on the line to
    it (see :func:`_edges_from_vertex`), e_min the smallest of the three.
    Each triangle writes only its own pixels (``ids``), so the result does not depend
    on the threads' order."""
    H, W = ids.shape
    for t in nb.prange(simplices.shape[0]):
        a, b, c, xa, ya, xb, yb, xc, yc, det = _triangle(simplices, uv, t)
        if det == 0.0:
            continue
        i0, i1, j0, j1 = _triangle_box(xa, ya, xb, yb, xc, yc, H, W)
        if i1 < i0 or j1 < j0:
            continue
        gated = not flat[t]
        if gated:
            # the box is widened to hold each vertex's pixel, where its lines start
            bi0, bi1, bj0, bj1 = i0, i1, j0, j1
            for v in (a, b, c):
                bi0, bi1 = min(bi0, int(uv[v, 1])), max(bi1, int(uv[v, 1]))
                bj0, bj1 = min(bj0, int(uv[v, 0])), max(bj1, int(uv[v, 0]))
            bi0, bi1, bj0, bj1 = max(bi0, 0), min(bi1, H - 1), max(bj0, 0), min(bj1, W - 1)
            edges = np.empty((3, bi1 - bi0 + 1, bj1 - bj0 + 1), dtype=np.float32)
            for k in range(3):
                v = simplices[t, k]
                vi, vj = min(max(int(uv[v, 1]), 0), H - 1), min(max(int(uv[v, 0]), 0), W - 1)
                _edges_from_vertex(lab, inv_texture2, vi, vj, bi0, bi1, bj0, bj1, skip * skip, edges[k])
        for i in range(i0, i1 + 1):
            py = i + 0.5
            for j in range(j0, j1 + 1):
                if ids[i, j] != t:
                    continue
                px = j + 0.5
                l1 = ((yb - yc) * (px - xc) + (xc - xb) * (py - yc)) / det
                l2 = ((yc - ya) * (px - xc) + (xa - xc) * (py - yc)) / det
                l3 = 1.0 - l1 - l2
                if not gated:
                    out[i, j] = l1 * values[a] + l2 * values[b] + l3 * values[c]
                    continue
                e1 = math.sqrt(edges[0, i - bi0, j - bj0])
                e2 = math.sqrt(edges[1, i - bi0, j - bj0])
                e3 = math.sqrt(edges[2, i - bi0, j - bj0])
                # relative to the least-gated vertex, so that no weight underflows
                e0 = min(e1, e2, e3)
                w1 = max(l1, 0.0) * math.exp((e0 - e1) / softness) + 1e-12
                w2 = max(l2, 0.0) * math.exp((e0 - e2) / softness) + 1e-12
                w3 = max(l3, 0.0) * math.exp((e0 - e3) / softness) + 1e-12
                out[i, j] = (w1 * values[a] + w2 * values[b] + w3 * values[c]) / (w1 + w2 + w3)


def planar_interpolation(uv: np.ndarray, values: np.ndarray, height: int, width: int,
                         image: np.ndarray | None = None, edge_softness: float = 0.0) -> np.ndarray:
    """Piecewise-linear interpolation over the Delaunay triangulation of ``uv``.

    The triangles are rasterised (numba): each pixel centre inside a triangle takes the
    barycentric blend of its vertices' values. With an ``image`` and ``edge_softness``
    > 0 the blend is edge-aware: each vertex's barycentric weight is multiplied by
    exp(-(e - e_min) / edge_softness). e is the largest colour step on the digital line
    from the pixel to the vertex (CIELAB, 8-bit scale, image blurred with sigma 1.5 px,
    steps scaled to 2 px, the last 4 px before the vertex left out, as SfM points sit
    on corners), each step divided by 1 + t / 2, t the median colour gradient in the
    window of about 30 px around it (computed at half resolution), so that texture on
    one surface does not count as the edge between two; e_min is the smallest of the
    three. A vertex behind an image edge (another surface) then hardly counts; on a
    plain surface all three weigh as in linear interpolation. Triangles whose vertex
    values lie within 2% of each other are interpolated linearly (gating could move
    them by 2% at most).

    Parameters
    ----------
    uv : (N, 2) pixel coordinates (COLMAP convention) of the samples.
    values : (N,) sample values.
    height, width : output size in pixels.
    image : (height, width, 3) uint8 RGB, or None.
    edge_softness : colour step (CIELAB units, 8-bit scale) that divides a vertex's
        weight by e; 0 = plain linear interpolation.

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
    simplices = np.ascontiguousarray(tri.simplices, dtype=np.int64)
    values = np.ascontiguousarray(values, dtype=np.float64)
    ids = np.full((height, width), -1, dtype=np.int64)
    _rasterize_triangle_ids(simplices, uv, ids)
    if image is None or not edge_softness > 0:
        every = np.ones(len(simplices), dtype=bool)
        _interpolate_triangles(ids, simplices, uv, values, every, np.zeros((1, 1, 3), np.float32),
                               np.ones((1, 1), np.float32), 1.0, 0.0, out)
        return out
    import cv2

    if image.shape[:2] != (height, width):
        raise ValueError(f"planar interpolation: image {image.shape[:2]} and output ({height}, {width}) differ")
    lab = cv2.GaussianBlur(cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2LAB)
                           .astype(np.float32), (0, 0), 1.5)
    # texture level: the median colour gradient (per 4 px) in a window of about 30x30 px,
    # at half resolution (a lone edge leaves it low, texture does not); a step counts
    # 1 / (1 + level / 2) of its size, so the texture on one surface does not read as
    # the edge between two
    half = cv2.resize(lab, ((width + 1) // 2, (height + 1) // 2), interpolation=cv2.INTER_AREA)
    gx = cv2.Sobel(half, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(half, cv2.CV_32F, 0, 1, ksize=3)
    gradient = np.clip(0.25 * np.sqrt((gx * gx + gy * gy).sum(axis=2)), 0, 255).astype(np.uint8)
    level = cv2.resize(cv2.medianBlur(gradient, TEXTURE_WINDOW), (width, height), interpolation=cv2.INTER_LINEAR)
    texture = 1.0 + level.astype(np.float32) / 2.0
    # a triangle whose vertex values lie within 2% is blended linearly: gating could
    # move its pixels by 2% at most, and it spares the walks
    corner = values[simplices]
    flat = corner.max(axis=1) <= 1.02 * corner.min(axis=1)
    _interpolate_triangles(ids, simplices, uv, values, flat, lab, 1.0 / (texture * texture),
                           float(edge_softness), 4.0, out)
    return out


class PlanarPrior:
    """The embedded default prior: piecewise-planar completion of the sparse depth.

    Needs no model file. The sparse depth is interpolated in depth over the Delaunay
    triangulation of the observed pixels, linearly or, with ``edge_softness`` > 0,
    edge-aware (a triangle's vertex behind an image edge hardly counts, see
    :func:`planar_interpolation`). Pixels outside the triangulation continue the local
    plane of the nearest observed pixel (:func:`plane_fill`; its value where the SfM
    points around it fix no plane), up to ``max_extrapolation`` (a fraction of the
    image diagonal) beyond it; farther pixels are invalid.

    The result passes through the sparse depth, so an alignment has nothing to correct.
    Interpolating in depth (rather than in log depth or disparity) keeps grazing
    surfaces, such as a floor seen at a low angle, from being pulled towards the
    foreground across depth edges; the variants that measured worse are listed in
    ``docs/embedded-prior.md``.

    Parameters
    ----------
    max_extrapolation : how far beyond the triangulation the depth is extrapolated,
        as a fraction of the image diagonal (inf = everywhere).
    edge_softness : image-edge gating of the interpolation (see
        :func:`planar_interpolation`), CIELAB units on the 8-bit scale; 0 = plain linear.
    """

    name = "planar"

    def __init__(self, max_extrapolation: float = MAX_EXTRAPOLATION, edge_softness: float = EDGE_SOFTNESS):
        if not max_extrapolation >= 0:
            raise ValueError(f"max_extrapolation must be >= 0, got {max_extrapolation}")
        if not edge_softness >= 0:
            raise ValueError(f"edge_softness must be >= 0, got {edge_softness}")
        self.max_extrapolation = max_extrapolation
        self.edge_softness = edge_softness

    def predict(self, image: np.ndarray, sparse_depth: np.ndarray) -> PriorOutput:
        """Dense relative (here: already metric) depth of one view.

        Parameters
        ----------
        image : (H, W, 3) uint8 RGB (for the edge gating; None = plain linear interpolation).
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
        if image is not None and np.asarray(image).shape[:2] != (H, W):
            raise ValueError(f"planar prior: image {np.asarray(image).shape[:2]} and sparse depth {(H, W)} differ")
        dense = planar_interpolation(uv, values[rows, cols], H, W, image=image, edge_softness=self.edge_softness)
        miss = ~np.isfinite(dense)
        valid = np.ones((H, W), dtype=bool)
        # pixels beyond the triangulation: their distance from it (points that make no
        # triangle fill the whole view by the nearest value, all of it valid: 0 there)
        dist = np.zeros((H, W), np.float32)
        if miss.any():
            dense[miss] = plane_fill(values, known, miss)[miss]
            if (~miss).any():
                import cv2

                dist = cv2.distanceTransform(miss.astype(np.uint8), cv2.DIST_L2, 5)
                if np.isfinite(self.max_extrapolation):
                    valid = dist <= self.max_extrapolation * np.hypot(H, W)
        return PriorOutput(values=dense.astype(np.float32), kind="depth", valid=valid, extrapolation=dist)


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
