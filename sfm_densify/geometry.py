"""Camera geometry as pure array functions: the one copy of each.

Conventions (COLMAP's, used everywhere in sfm-densify)
------------------------------------------------------
* ``cam_from_world`` is a (3, 4) ``[R | t]``: ``X_cam = R @ X_world + t``; the camera
  looks down +z, x right, y down.
* ``K`` is a (3, 3) pinhole matrix in pixels; the centre of the top-left pixel is at
  continuous image coordinates (0.5, 0.5), so pixel (row, col) is the square
  ``[col, col + 1) x [row, row + 1)``.
* Depth is camera z (not the distance along the ray); 0 or a non-finite value means
  "no depth". Lengths are in whatever unit the pose's translation uses (SfM units, or
  metres after :func:`scale_pose`).
"""

from __future__ import annotations

import numpy as np

#: ImageNet channel statistics (RGB in [0, 1]) that ViT-style networks are normalised with.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: ViT patch size of the DINOv2-based networks (Depth Anything V2, LDCM); sides are multiples of it.
VIT_PATCH_SIZE = 14


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) float64 centre of a (3, 4) world-to-camera pose, in the world frame."""
    P = np.asarray(cam_from_world, dtype=np.float64)
    return -P[:, :3].T @ P[:, 3]


def scale_pose(cam_from_world: np.ndarray, scale: float) -> np.ndarray:
    """The (3, 4) pose with its translation multiplied by ``scale`` (a new array).

    Scaling the world by ``scale`` (e.g. metres per SfM unit) leaves the rotation
    unchanged and scales the translation.
    """
    T = np.array(cam_from_world, dtype=np.float64, copy=True)
    T[:, 3] *= scale
    return T


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 camera-frame rays ``(x / z, y / z, 1)`` through every pixel centre."""
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    rays = np.ones((height, width, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    return rays


def depth_to_camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points of every pixel centre of a z-depth map.

    Parameters
    ----------
    depth : (H, W) camera z; pixels without depth give points with z = depth there.
    K : (3, 3) intrinsics, pixels.

    Returns
    -------
    (H, W, 3) float64 ``((u - cx) / fx * z, (v - cy) / fy * z, z)``.
    """
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    z = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def camera_to_world(points_cam: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points to the world frame: ``R.T @ (X - t)``."""
    P = np.asarray(cam_from_world, dtype=np.float64)
    return (points_cam - P[:, 3]) @ P[:, :3]


def backproject(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 world points of every pixel centre of a z-depth map."""
    return camera_to_world(depth_to_camera_points(depth, K), cam_from_world)


def backproject_valid(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 3) float64 world points of the pixels that have depth (> 0 and finite), raster order."""
    depth = np.asarray(depth, dtype=np.float64)
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[rows, cols]
    xc = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0] * z, (rows + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    return camera_to_world(xc, cam_from_world)


def project(points_world: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a pinhole camera.

    Parameters
    ----------
    points_world : (N, 3) world frame.
    K : (3, 3) intrinsics; cam_from_world : (3, 4) pose.

    Returns
    -------
    uv : (N, 2) float64 continuous pixel coordinates (COLMAP convention); NaN or inf
        for points at z = 0.
    z : (N,) float64 camera depth (<= 0: behind the camera).
    """
    P = np.asarray(cam_from_world, dtype=np.float64)
    Xc = np.asarray(points_world, dtype=np.float64) @ P[:, :3].T + P[:, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def pixel_of(uv: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixel (row, col) that holds each continuous coordinate, and which lie inside.

    Returns
    -------
    rows, cols : (N,) int64 (0 where outside), inside : (N,) bool.
    """
    with np.errstate(invalid="ignore"):
        col = np.floor(uv[:, 0])
        row = np.floor(uv[:, 1])
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    rows = np.where(inside, row, 0).astype(np.int64)
    cols = np.where(inside, col, 0).astype(np.int64)
    return rows, cols, inside


def sample_at(values: np.ndarray, uv: np.ndarray, fill: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel samples of an (H, W) map at continuous coordinates.

    Returns
    -------
    samples : (N,) float64, ``fill`` outside the map; inside : (N,) bool.
    """
    H, W = values.shape[:2]
    rows, cols, inside = pixel_of(uv, H, W)
    out = np.full(len(uv), fill, dtype=np.float64)
    out[inside] = values[rows[inside], cols[inside]]
    return out, inside


def lower_median(values: np.ndarray, default: float = 1.0) -> float:
    """Lower median of the valid (> 0, finite) entries: element ``(n - 1) // 2`` of the sorted values.

    This is what ``torch.nanmedian`` returns, the LDCM authors' depth scale; ``default``
    when there is no valid entry.
    """
    v = np.asarray(values, dtype=np.float32).ravel()
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return float(default)
    k = (v.size - 1) // 2
    return float(np.partition(v, k)[k])
