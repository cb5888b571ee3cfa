"""Per-view sparse depth from SfM tracks.

For a view, the sparse depth comes from the image's own observations (its
``points2D`` that carry a ``point3D_id``), not from projecting every 3D point:
a point that the image did not observe may be occluded there. Each observation's
keypoint is mapped into the undistorted pixel grid through the original camera
(``cam_from_img``) and the undistorted pinhole ``K``; its depth is the camera-frame
z of the triangulated point, in SfM units.

Collisions: when several observations fall in one pixel, the nearest (smallest z)
is kept, since it is the surface the pixel sees; the others are counted.

Points seen through a surface: a point of 2 images far behind the surface of the
better-seen points around it (a reflection, a match on repeated structure) is dropped
by the pipeline (:func:`behind_surface`, ``behind_surface_ratio``).

Weights: ``w = min(track_length, 8) / 8 / (1 + (reprojection_error / 1 px)^2)``,
so long, consistent tracks count more. Weights lie in (0, 1].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np
import pycolmap

from .scene import View

logger = logging.getLogger(__name__)


@dataclass
class SparseDepth:
    """Sparse depth of one view.

    Attributes
    ----------
    depth : (H, W) float32 camera z in SfM units, 0 = no observation.
    weights : (H, W) float32 per-point weight in (0, 1], 0 where no observation.
    uv : (N, 2) float64 undistorted pixel coordinates (COLMAP convention) of the kept points.
    z : (N,) float64 camera-frame depth of the kept points, SfM units.
    point3D_ids : (N,) int64 ids of the kept points.
    n_collisions : observations dropped because a nearer one fell in the same pixel.
    """

    depth: np.ndarray
    weights: np.ndarray
    uv: np.ndarray
    z: np.ndarray
    point3D_ids: np.ndarray
    n_collisions: int = 0

    @property
    def count(self) -> int:
        return int(len(self.z))


def point_weights(track_length: np.ndarray, reprojection_error: np.ndarray) -> np.ndarray:
    """Per-point weights from track length (count) and reprojection error (pixels)."""
    tl = np.minimum(np.asarray(track_length, dtype=np.float64), 8.0) / 8.0
    err = np.nan_to_num(np.asarray(reprojection_error, dtype=np.float64), nan=1.0, posinf=1e3)
    return tl / (1.0 + err**2)


def heldout_point_ids(point3D_ids: Iterable[int], fraction: float, seed: int = 0) -> set[int]:
    """Choose a fraction of tracks to withhold for validation, deterministically.

    Parameters
    ----------
    point3D_ids : all 3D point ids of the model.
    fraction : share of tracks to withhold, in [0, 1).
    seed : random seed; the same ids, fraction and seed give the same set.
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"holdout fraction must be in [0, 1), got {fraction}")
    ids = np.array(sorted(point3D_ids), dtype=np.int64)
    if fraction == 0 or len(ids) == 0:
        return set()
    rng = np.random.default_rng(seed)
    n = int(round(fraction * len(ids)))
    return set(int(i) for i in rng.choice(ids, size=n, replace=False))


def observations(
    rec: pycolmap.Reconstruction, view: View, exclude: Optional[set[int]] = None,
    only: Optional[set[int]] = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The view's SfM observations in the undistorted pixel grid.

    Returns
    -------
    uv : (N, 2) undistorted pixel coordinates, z : (N,) camera depth (SfM units),
    ids : (N,) point3D ids, track_length : (N,), error : (N,) reprojection error (px).
    Points behind the camera or with non-finite coordinates are left out.
    """
    image = rec.images[view.image_id]
    xy, ids = [], []
    for p in image.points2D:
        if not p.has_point3D():
            continue
        pid = int(p.point3D_id)
        if (exclude and pid in exclude) or (only is not None and pid not in only):
            continue
        if not rec.exists_point3D(pid):
            continue
        xy.append(p.xy)
        ids.append(pid)
    if not ids:
        e = np.zeros(0)
        return np.zeros((0, 2)), e, np.zeros(0, np.int64), e, e
    xy = np.asarray(xy, dtype=np.float64)
    ids = np.asarray(ids, dtype=np.int64)
    pts = [rec.points3D[i] for i in ids]
    X = np.array([q.xyz for q in pts], dtype=np.float64)
    tl = np.array([q.track.length() for q in pts], dtype=np.float64)
    err = np.array([q.error for q in pts], dtype=np.float64)
    Xc = X @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
    z = Xc[:, 2]
    # the keypoint, not the reprojection, fixes the pixel: that is where the image saw it
    if view.needs_undistortion:
        nrm = np.asarray(view.camera.cam_from_img(xy), dtype=np.float64).reshape(-1, 2)
    else:
        c = view.camera
        nrm = np.stack([(xy[:, 0] - c.principal_point_x) / c.focal_length_x,
                        (xy[:, 1] - c.principal_point_y) / c.focal_length_y], axis=1)
    K = view.K
    uv = np.stack([K[0, 0] * nrm[:, 0] + K[0, 2], K[1, 1] * nrm[:, 1] + K[1, 2]], axis=1)
    ok = np.isfinite(z) & (z > 0) & np.all(np.isfinite(uv), axis=1)
    return uv[ok], z[ok], ids[ok], tl[ok], err[ok]


def behind_surface(
    uv: np.ndarray, z: np.ndarray, track_length: np.ndarray, image_diagonal: float, *,
    ratio: float = 2.0, neighbours: int = 8, radius: float = 0.15,
) -> np.ndarray:
    """Which 2-image SfM points lie far behind the surface that better-seen points around
    them describe.

    A point seen by 2 images only is unconfirmed: a match on repeated structure (windows,
    dormers, cobbles) or a window's reflection still triangulates, with a small
    reprojection error, somewhere along the two rays. Where such a point lies more than
    ``ratio`` times farther than every one of its ``neighbours`` nearest points of 3+
    images (in the image, within ``radius`` of the diagonal; at least 4 of them), the view
    would see it through their surface. Nearer points are kept: a thin pole in front of a
    wall looks the same. A far point with one far, better-seen point near it is kept too
    (a background seen past an edge has its own 3+-image points).

    Parameters
    ----------
    uv : (N, 2) pixel coordinates of the view's observations (finite).
    z : (N,) their camera depths (any unit; finite and positive, as
        :func:`observations` returns them).
    track_length : (N,) observations in each point's track (COLMAP's
        ``track.length()``; one per image in practice).
    image_diagonal : the view's diagonal, pixels.
    ratio : depth factor over the farthest neighbour (> 1).
    neighbours : 3+-image points compared (at least 4 of them must lie within the radius).
    radius : search radius, a fraction of ``image_diagonal``.

    Returns
    -------
    (N,) bool, True for the points to drop.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    track_length = np.asarray(track_length).reshape(-1)
    if not (len(uv) == len(z) == len(track_length)):
        raise ValueError(f"uv, z and track_length must have one row per point, got {len(uv)}, {len(z)}, "
                         f"{len(track_length)}")
    if not ratio > 1.0 or neighbours < 4 or not radius > 0:
        raise ValueError(f"need ratio > 1, neighbours >= 4 and radius > 0, got {ratio}, {neighbours}, {radius}")
    out = np.zeros(len(z), dtype=bool)
    cand = np.nonzero(track_length == 2)[0]
    good = np.nonzero(track_length >= 3)[0]
    if len(cand) == 0 or len(good) < 4:
        return out
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(uv[good]).query(uv[cand], k=min(neighbours, len(good)),
                                        distance_upper_bound=radius * image_diagonal)
    found = np.isfinite(dist)
    z_far = np.where(found, z[good][np.where(found, idx, 0)], -np.inf).max(axis=1)
    out[cand] = (found.sum(axis=1) >= 4) & (z[cand] > ratio * z_far)
    return out


def rasterize_sparse(
    uv: np.ndarray, z: np.ndarray, weights: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Splat points into a depth map, nearest point per pixel.

    Parameters
    ----------
    uv : (N, 2) pixel coordinates (COLMAP convention: pixel (i, j) covers
        [j, j+1) x [i, i+1)).
    z : (N,) depth; weights : (N,) weights.
    height, width : output size in pixels.

    Returns
    -------
    depth (H, W) float32, weight (H, W) float32, keep (N,) bool (points kept), n_collisions.
    """
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    idx = np.nonzero(inside)[0]
    lin = row[idx] * width + col[idx]
    # sort by pixel, then depth: the first of each pixel run is the nearest
    order = np.lexsort((z[idx], lin))
    lin_sorted = lin[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = lin_sorted[1:] != lin_sorted[:-1]
    kept = idx[order[first]]
    depth = np.zeros(height * width, np.float32)
    wmap = np.zeros(height * width, np.float32)
    depth[lin_sorted[first]] = z[kept]
    wmap[lin_sorted[first]] = weights[kept]
    keep = np.zeros(len(z), dtype=bool)
    keep[kept] = True
    return depth.reshape(height, width), wmap.reshape(height, width), keep, int((~first).sum())


def sparse_depth_for_view(
    rec: pycolmap.Reconstruction, view: View, *, exclude: Optional[set[int]] = None
) -> SparseDepth:
    """Sparse depth map of a view from its own SfM observations.

    Parameters
    ----------
    rec : the reconstruction (SfM units).
    view : the view (undistorted pixel grid).
    exclude : point3D ids withheld from the input (validation tracks).
    """
    return sparse_depth_from_observations(observations(rec, view, exclude=exclude), view.height, view.width)


def sparse_depth_from_observations(obs: tuple, height: int, width: int) -> SparseDepth:
    """Sparse depth map from the output of :func:`observations` (uv, z, ids, track length, error)."""
    uv, z, ids, tl, err = obs
    w = point_weights(tl, err)
    depth, wmap, keep, n_coll = rasterize_sparse(uv, z, w, height, width)
    return SparseDepth(depth=depth, weights=wmap, uv=uv[keep], z=z[keep],
                       point3D_ids=ids[keep], n_collisions=n_coll)
