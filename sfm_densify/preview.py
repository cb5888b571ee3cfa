"""Pictures to judge a run by eye: a contact sheet of views and renders of the fused cloud.

``OUT/preview.jpg`` (written by the fusion stage unless ``--no-preview``): one row per
sampled view, image | depth (colour-mapped, near = warm) | confidence (grey) [| error,
where ground truth exists]; below, the fused cloud rendered from two of the SfM cameras
(z-buffered point splats, no display needed). JPEG through OpenCV, which needs no zlib.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numba as nb
import numpy as np


def depth_colormap(depth: np.ndarray, lo: Optional[float] = None, hi: Optional[float] = None) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 RGB (OpenCV's turbo, near = red); no depth = black.

    ``lo`` / ``hi`` default to the 2nd and 98th percentiles of the valid depths.
    """
    import cv2

    ok = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not ok.any():
        return out
    lo = float(np.percentile(depth[ok], 2)) if lo is None else lo
    hi = float(np.percentile(depth[ok], 98)) if hi is None else hi
    t = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    grey = np.round(255 * (1 - t)).astype(np.uint8)
    rgb = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)[..., ::-1]
    out[ok] = rgb[ok]
    return out


def error_colormap(rel_error: np.ndarray, vmax: float = 0.1) -> np.ndarray:
    """(H, W) relative error (0 = none / not scored as NaN) -> (H, W, 3) uint8 RGB, 0 to
    ``vmax`` from dark to bright (OpenCV's inferno); NaN = black."""
    import cv2

    ok = np.isfinite(rel_error)
    grey = np.round(255 * np.clip(np.where(ok, rel_error, 0) / vmax, 0, 1)).astype(np.uint8)
    rgb = cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    rgb[~ok] = 0
    return rgb


@nb.njit(cache=True, nogil=True)
def _splat(points, col, K, P, radius, zbuf, img):
    h, w = zbuf.shape
    for n in range(points.shape[0]):
        x = P[0, 0] * points[n, 0] + P[0, 1] * points[n, 1] + P[0, 2] * points[n, 2] + P[0, 3]
        y = P[1, 0] * points[n, 0] + P[1, 1] * points[n, 1] + P[1, 2] * points[n, 2] + P[1, 3]
        z = P[2, 0] * points[n, 0] + P[2, 1] * points[n, 1] + P[2, 2] * points[n, 2] + P[2, 3]
        if not z > 1e-9:
            continue
        u = math.floor(K[0, 0] * x / z + K[0, 2])
        v = math.floor(K[1, 1] * y / z + K[1, 2])
        if u < -radius or u >= w + radius or v < -radius or v >= h + radius:
            continue
        for vv in range(max(v - radius, 0), min(v + radius + 1, h)):
            for uu in range(max(u - radius, 0), min(u + radius + 1, w)):
                if z < zbuf[vv, uu]:
                    zbuf[vv, uu] = z
                    img[vv, uu, 0] = col[n, 0]
                    img[vv, uu, 1] = col[n, 1]
                    img[vv, uu, 2] = col[n, 2]


def render_points(points: np.ndarray, colors: Optional[np.ndarray], K: np.ndarray, cam_from_world: np.ndarray,
                  height: int, width: int, radius: int = 1) -> np.ndarray:
    """Z-buffered splats of (N, 3) world points seen by a pinhole camera; (H, W, 3) uint8.

    ``colors`` (N, 3) in [0, 1] (None: shaded by depth). Each point covers a
    (2 radius + 1)^2 square; the nearest point wins each pixel (of equally near ones, the
    first). White background.
    """
    img = np.full((height, width, 3), 255, np.uint8)
    if len(points) == 0:
        return img
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    P = np.ascontiguousarray(cam_from_world, dtype=np.float64)
    if colors is not None and len(colors) == len(pts):
        col = np.clip(np.round(np.asarray(colors) * 255), 0, 255).astype(np.uint8)
    else:
        z = pts @ P[2, :3] + P[2, 3]
        front = z > 1e-9
        col = np.zeros((len(pts), 3), np.uint8)
        if front.any():
            col[front] = depth_colormap(z[front][None, :])[0]
    _splat(pts, np.ascontiguousarray(col), np.asarray(K, dtype=np.float64), P, int(radius),
           np.full((height, width), np.inf), img)
    return img


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    import cv2

    if img.shape[0] == height:
        return img
    w = max(1, int(round(img.shape[1] * height / img.shape[0])))
    return cv2.resize(img, (w, height), interpolation=cv2.INTER_AREA)


def contact_sheet(rows: Sequence[Sequence[np.ndarray]], tile_height: int = 180, gap: int = 4) -> np.ndarray:
    """Tiles (each (h, w, 3) uint8 RGB or (h, w) uint8 grey) laid out row by row at one
    height; (H, W, 3) uint8 RGB on white."""
    lines = []
    for row in rows:
        tiles = [_fit(np.repeat(t[..., None], 3, 2) if t.ndim == 2 else t, tile_height) for t in row]
        parts = []
        for t in tiles:
            parts += [t, np.full((tile_height, gap, 3), 255, np.uint8)]
        lines.append(np.concatenate(parts[:-1], axis=1) if parts else np.zeros((tile_height, 1, 3), np.uint8))
    width = max(line.shape[1] for line in lines)
    out = []
    for line in lines:
        pad = np.full((line.shape[0], width - line.shape[1], 3), 255, np.uint8)
        out += [np.concatenate([line, pad], axis=1), np.full((gap, width, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=0)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def sample_views(names: Sequence[str], count: int = 4) -> list[str]:
    """``count`` names spread evenly over ``names`` (first and last included)."""
    if len(names) <= count:
        return list(names)
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, count)).astype(int))
    return [names[i] for i in idx]


def cloud_views(names: Sequence[str], views: int = 4) -> list[str]:
    """The two views whose cameras render the fused cloud in the preview (of the
    ``views`` rows that :func:`sample_views` picks: the first and the middle one)."""
    picked = sample_views(names, views)
    return [picked[0], picked[len(picked) // 2]]


def in_view(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int,
            depth_max: float = np.inf) -> np.ndarray:
    """(N,) bool: the (N, 3) world points in front of the camera, inside its image and
    nearer than ``depth_max``."""
    P = np.asarray(cam_from_world, np.float64)
    X = points @ P[:, :3].T + P[:, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
    return (z > 0) & (z < depth_max) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def write_preview(out_dir, image_dir=None, *, rel_error_of=None, views: int = 4, tile_height: int = 180,
                  points: Optional[np.ndarray] = None, colors: Optional[np.ndarray] = None):
    """Write ``OUT/preview.jpg`` from a finished run's files; returns its path (None when
    the run has no depth map).

    Parameters
    ----------
    out_dir : the run's output folder (``cameras.json``, ``depth/``, ``confidence/``,
        ``fused.ply``).
    image_dir : the images (None: the folder recorded in ``run.json``; without images the
        image column is grey).
    rel_error_of : optional ``name -> (H, W)`` relative depth error (NaN where not scored),
        e.g. against ground truth; adds an error column (0-10%).
    views : rows of the sheet.
    points, colors : the fused cloud (N, 3) and its colours in [0, 1], when the caller holds
        it; otherwise ``fused.ply`` is read.
    """
    import open3d as o3d

    from .imageio import read_png
    from .scene import SceneError, load_view_image, view_from_record
    from .workspace import CAMERAS_FILE, RUN_FILE, Workspace

    ws = Workspace(out_dir)
    cameras = ws.read_json(CAMERAS_FILE) or {}
    names = [n for n in cameras if ws.depth_paths(n)[0].exists()]
    if not names:
        return None
    if image_dir is None:
        run = ws.read_json(RUN_FILE, {}) or {}
        image_dir = (run.get("inputs") or {}).get("image_dir") if isinstance(run.get("inputs"), dict) else None
    rows, picked = [], sample_views(names, views)
    render_names = cloud_views(names, views)
    for name in picked:
        view = view_from_record(name, cameras[name])
        depth = np.load(ws.depth_paths(name)[0])
        try:
            rgb = load_view_image(view, image_dir) if image_dir else None
        except SceneError:
            rgb = None
        row = [rgb if rgb is not None else np.full(depth.shape + (3,), 128, np.uint8), depth_colormap(depth)]
        conf = ws.confidence_path(name)
        row.append(read_png(conf) if conf.exists() else np.zeros(depth.shape, np.uint8))
        if rel_error_of is not None:
            row.append(error_colormap(rel_error_of(name)))
        rows.append(row)
    fused = ws / "fused.ply"
    if points is None and fused.exists():
        pcd = o3d.io.read_point_cloud(str(fused))
        points, colors = np.asarray(pcd.points), (np.asarray(pcd.colors) if pcd.has_colors() else None)
    if points is not None:
        pts, cols = points, colors
        renders = []
        for name in render_names:
            v = view_from_record(name, cameras[name])
            renders.append(render_points(pts, cols, v.K, np.asarray(v.cam_from_world), v.height, v.width))
        rows.append(renders)
    return ws.write_bytes("preview.jpg", encode_jpeg(contact_sheet(rows, tile_height)))
