"""Outputs in the conventions of the tools users feed: COLMAP's dense workspace, 3D Gaussian
Splatting's depth regularisation, nerfstudio's depth supervision.

Each writer takes the finished run's views (undistorted PINHOLE cameras, poses in output
units), their depth maps (camera z, output units, 0 = none) and the fused points, and
writes one subfolder of ``OUT`` through the :class:`~sfm_densify.workspace.Workspace`
(atomic files, recorded for ``--overwrite``):

``colmap/``
    ``images/`` (the undistorted views), ``sparse/`` (the PINHOLE model, no points),
    ``stereo/depth_maps/<name>.geometric.bin`` and ``stereo/normal_maps/<name>.geometric.bin``
    in COLMAP's array format (:func:`encode_colmap_array`), ``stereo/patch-match.cfg``
    and ``stereo/fusion.cfg``, ``fused.ply`` and ``fused.ply.vis`` (per point: the
    workspace images that see it; image index = position in ``sparse/images.bin``, which
    lists the images by increasing image id).
``3dgs/``
    ``images/``; ``sparse/0/{cameras,images,points3D}.bin`` with the fused points
    (voxel-downsampled to at most ``points`` points) as ``points3D``;
    ``depths/<name without extension>.png`` inverse depth as uint16; ``sparse/0/depth_params.json``
    (:func:`inverse_depth_png`).
``nerfstudio/``
    ``transforms.json`` (OpenGL camera axes and the world axes permuted as nerfstudio's
    own COLMAP converter writes them), ``images/``, ``depths/<name without
    extension>.png`` uint16 millimetres of the output units (set the dataparser's
    ``depth_unit_scale_factor`` to 1e-3).
"""

from __future__ import annotations

import logging
from pathlib import Path, PurePosixPath
from typing import Callable, Optional

import numpy as np

from . import export
from .geometry import depth_to_camera_points
from .errors import DensifyError
from .imageio import encode_png

logger = logging.getLogger(__name__)

FORMATS = ("colmap", "3dgs", "nerfstudio")

#: nerfstudio's converter swaps the world's x and y and flips z; recorded in transforms.json
NERFSTUDIO_APPLIED_TRANSFORM = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])


def parse_formats(spec: str) -> list[str]:
    """``"colmap,3dgs"`` -> ``["colmap", "3dgs"]``; raises ValueError naming an unknown one."""
    out = []
    for part in (spec or "").split(","):
        part = part.strip().lower()
        if not part:
            continue
        if part not in FORMATS:
            raise ValueError(f"unknown export format {part!r} (choose from {', '.join(FORMATS)})")
        if part not in out:
            out.append(part)
    return out


# ------------------------------------------------------------------ pure array helpers


def encode_colmap_array(array: np.ndarray) -> bytes:
    """COLMAP's dense array file (``read_write_dense.py``): the ASCII header
    ``"{width}&{height}&{channels}&"`` then float32 values with x fastest within a row,
    rows within a channel, channel last (column-major over (width, height, channels)).

    Parameters
    ----------
    array : (H, W) depth or (H, W, 3) normal map.
    """
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    body = np.ascontiguousarray(np.transpose(a, (2, 0, 1))).astype("<f4").tobytes()
    return f"{w}&{h}&{c}&".encode("ascii") + body


def decode_colmap_array(data: bytes) -> np.ndarray:
    """Inverse of :func:`encode_colmap_array`: (H, W) or (H, W, C) float32."""
    head = data.split(b"&", 3)
    w, h, c = int(head[0]), int(head[1]), int(head[2])
    a = np.frombuffer(head[3], dtype="<f4", count=w * h * c).reshape(c, h, w).transpose(1, 2, 0)
    return a[..., 0].copy() if c == 1 else a.copy()


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) from a depth map's gradients, facing the camera.

    Central differences of the back-projected points; pixels without depth, or whose
    neighbours lack it, get (0, 0, 0).
    """
    pts = depth_to_camera_points(depth, K)
    ok = depth > 0
    dx = np.zeros_like(pts)
    dy = np.zeros_like(pts)
    dx[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dy[1:-1] = pts[2:] - pts[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    valid = ok & (norm[..., 0] > 0)
    valid[:, 1:-1] &= ok[:, 2:] & ok[:, :-2]
    valid[1:-1] &= ok[2:] & ok[:-2]
    valid[[0, -1], :] = False
    valid[:, [0, -1]] = False
    n = np.where(valid[..., None], n / np.maximum(norm, 1e-30), 0.0)
    facing = np.sum(n * pts, axis=2) > 0  # a normal must point back at the camera
    n[facing] *= -1
    return n.astype(np.float32)


def inverse_depth_p999(depth: np.ndarray) -> float:
    """99.9th percentile of a depth map's inverse depth (0 when it has none)."""
    ok = depth > 0
    return float(np.percentile(1.0 / depth[ok], 99.9)) if ok.any() else 0.0


def inverse_depth_png(depth: np.ndarray, inv_max: Optional[float] = None) -> tuple[np.ndarray, float]:
    """3DGS depth PNG of a depth map: ``png = round(inv_depth * c * 65535)`` with
    ``c = 1 / inv_max`` (default: the map's own 99.9th percentile; larger values clip).

    Returns
    -------
    png : (H, W) uint16, 0 where there is no depth.
    scale : the ``depth_params.json`` scale, so that ``png / 2**16 * scale`` is the inverse
        depth in 1 / output units (offset 0).
    """
    ok = depth > 0
    inv = np.zeros(depth.shape, np.float64)
    inv[ok] = 1.0 / depth[ok]
    inv_max = inverse_depth_p999(depth) if inv_max is None else inv_max
    if not ok.any() or inv_max <= 0:
        return np.zeros(depth.shape, np.uint16), 1.0
    c = 1.0 / inv_max
    png = np.clip(np.round(inv * c * 65535.0), 0, 65535).astype(np.uint16)
    return png, 65536.0 / (65535.0 * c)


def millimetre_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 of round(depth x 1000); values above 65.535 units (and none) are 0."""
    mm = np.round(np.where(depth > 0, depth, 0) * 1000.0)
    return np.where(mm <= 65535, mm, 0).astype(np.uint16)


def opengl_camera_to_world(cam_from_world: np.ndarray) -> np.ndarray:
    """nerfstudio's 4x4 ``transform_matrix`` from a COLMAP (3, 4) cam_from_world, as its
    COLMAP converter makes it: camera-to-world, y and z axes flipped (OpenGL), world x
    and y swapped and z negated (:data:`NERFSTUDIO_APPLIED_TRANSFORM`)."""
    w2c = np.eye(4)
    w2c[:3] = cam_from_world
    c2w = np.linalg.inv(w2c)
    c2w[0:3, 1:3] *= -1
    c2w = c2w[[1, 0, 2, 3], :]
    c2w[2, :] *= -1
    return c2w


def visibility(points: np.ndarray, views: list, load_depth: Callable, tol: float = 0.02) -> tuple:
    """Which views' depth maps hold each point (within ``tol`` relative depth at its pixel).

    ``views`` as (K, cam_from_world, H, W); ``load_depth(i)`` gives view i's depth.

    Returns
    -------
    counts : (N,) int, views per point. indices : (sum(counts),) int, the view indices,
        point by point, each point's in increasing view order.
    """
    pts_of, view_of = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for idx, (K, T, h, w) in enumerate(views):
        Xc = points @ T[:, :3].T + T[:, 3]
        z = Xc[:, 2]
        front = z > 1e-9
        u = np.full(len(points), -1.0)
        v = np.full(len(points), -1.0)
        u[front] = K[0, 0] * Xc[front, 0] / z[front] + K[0, 2]
        v[front] = K[1, 1] * Xc[front, 1] / z[front] + K[1, 2]
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = load_depth(idx)
        cols, rows = np.floor(u[inside]).astype(int), np.floor(v[inside]).astype(int)
        dz = d[rows, cols]
        hit = np.flatnonzero(inside)[(dz > 0) & (np.abs(dz - z[inside]) <= tol * dz)]
        pts_of.append(hit)
        view_of.append(np.full(len(hit), idx, np.int64))
    pts_of, view_of = np.concatenate(pts_of), np.concatenate(view_of)
    order = np.argsort(pts_of, kind="stable")  # views were appended in increasing order
    return np.bincount(pts_of, minlength=len(points)), view_of[order]


def encode_vis(counts: np.ndarray, indices: np.ndarray) -> bytes:
    """COLMAP's ``fused.ply.vis``: uint64 point count, then per point uint32 count and the
    uint32 image indices (``counts`` and ``indices`` as :func:`visibility` returns them)."""
    counts = np.asarray(counts, dtype=np.int64)
    out = np.empty(len(counts) + len(indices), "<u4")
    starts = np.arange(len(counts)) + np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    is_count = np.zeros(len(out), bool)
    is_count[starts] = True
    out[is_count] = counts
    out[~is_count] = indices
    return np.array([len(counts)], "<u8").tobytes() + out.tobytes()


# ------------------------------------------------------------------ writers


def _image_bytes(rgb: np.ndarray, name: str) -> bytes:
    """The undistorted view in its own format: JPEG (quality 95) for .jpg/.jpeg, PNG
    (the zlib-free encoder) otherwise."""
    import cv2

    if PurePosixPath(name).suffix.lower() in (".jpg", ".jpeg"):
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
        if ok:
            return buf.tobytes()
    return encode_png(rgb)


def _stem(name: str) -> str:
    p = PurePosixPath(name)
    return str(p.with_suffix("")) if p.suffix else name


class FormatWriter:
    """Writes the chosen formats for one finished run.

    Parameters
    ----------
    ws : the run's workspace.
    views : image name -> :class:`~sfm_densify.scene.View` (undistorted K, pose in output units).
    names : the fused views, in order.
    load_depth : name -> (H, W) float32 depth (output units).
    load_image : name -> (H, W, 3) uint8 undistorted RGB, or None (no image folder).
    points, colors : (N, 3) fused points (output units) and colours in [0, 1] (or None).
    neighbours : name -> source view names (for ``patch-match.cfg``).
    """

    def __init__(self, ws, views: dict, names: list, load_depth: Callable, load_image: Callable,
                 points: np.ndarray, colors: Optional[np.ndarray], neighbours: dict):
        self.ws, self.views, self.names = ws, views, list(names)
        self.load_depth, self.load_image = load_depth, load_image
        self.points, self.colors, self.neighbours = points, colors, neighbours
        self._image_files: dict = {}  # name -> the first undistorted copy written

    def _images(self, folder: str) -> int:
        n = 0
        for name in self.names:
            first = self._image_files.get(name)
            if first is not None:  # already undistorted and encoded for another format
                data = first.read_bytes()
            else:
                rgb = self.load_image(name)
                if rgb is None:
                    continue
                data = _image_bytes(rgb, name)
            self._image_files.setdefault(name, self.ws.write_bytes(f"{folder}/images/{name}", data))
            n += 1
        if n < len(self.names):
            logger.warning("%s: %d of %d undistorted images written (no image folder or unreadable images)",
                           folder, n, len(self.names))
        return n

    def _model(self, folder: str, points: Optional[np.ndarray] = None, colors: Optional[np.ndarray] = None):
        import pycolmap

        rec = pycolmap.Reconstruction()
        for name in sorted(self.names, key=lambda n: self.views[n].image_id):
            v = self.views[name]
            cam = pycolmap.Camera(model="PINHOLE", width=v.width, height=v.height,
                                  params=[v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]])
            cam.camera_id = v.image_id
            rec.add_camera_with_trivial_rig(cam)
            im = pycolmap.Image(name=name, camera_id=v.image_id, image_id=v.image_id)
            T = np.asarray(v.cam_from_world, dtype=np.float64)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
        if points is not None:
            cols = np.zeros((len(points), 3), np.uint8) if colors is None else \
                np.clip(np.round(colors * 255), 0, 255).astype(np.uint8)
            for p, c in zip(points, cols):
                rec.add_point3D(np.asarray(p, np.float64), pycolmap.Track(), c)
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            rec.write_binary(tmp)
            for f in sorted(Path(tmp).iterdir()):
                self.ws.write_bytes(f"{folder}/{f.name}", f.read_bytes())
        return rec

    def colmap(self) -> dict:
        self._images("colmap")
        self._model("colmap/sparse")
        order = sorted(self.names, key=lambda n: self.views[n].image_id)
        for name in self.names:
            d = self.load_depth(name)
            self.ws.write_bytes(f"colmap/stereo/depth_maps/{name}.geometric.bin", encode_colmap_array(d))
            self.ws.write_bytes(f"colmap/stereo/normal_maps/{name}.geometric.bin",
                                encode_colmap_array(normals_from_depth(d, self.views[name].K)))
        pm = []
        for name in self.names:
            src = [m for m in self.neighbours.get(name, []) if m in self.views]
            pm += [name, ", ".join(src) if src else "__all__"]  # the model has no points for __auto__
        self.ws.write_bytes("colmap/stereo/patch-match.cfg", ("\n".join(pm) + "\n").encode())
        self.ws.write_bytes("colmap/stereo/fusion.cfg", ("\n".join(self.names) + "\n").encode())
        cams = [(self.views[n].K, np.asarray(self.views[n].cam_from_world), self.views[n].height,
                 self.views[n].width) for n in order]
        counts, indices = visibility(self.points, cams, lambda i: self.load_depth(order[i]))
        self.ws.write_bytes("colmap/fused.ply", export.encode_ply(self.points, colors=self.colors))
        self.ws.write_bytes("colmap/fused.ply.vis", encode_vis(counts, indices))
        return {"images": len(self.names), "points": int(len(self.points)), "points_seen": int((counts > 0).sum())}

    def _check_stems(self, fmt: str) -> None:
        seen: dict[str, str] = {}
        for name in self.names:
            other = seen.setdefault(_stem(name), name)
            if other != name:
                raise DensifyError(f"--export {fmt}: images {other!r} and {name!r} would share the depth file "
                                   f"{_stem(name)}.png; rename one")

    def gaussian_splatting(self, max_points: int) -> dict:
        import open3d as o3d

        self._check_stems("3dgs")
        self._images("3dgs")
        pts, cols = self.points, self.colors
        if len(pts) > max_points:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            if cols is not None:
                pcd.colors = o3d.utility.Vector3dVector(cols)
            lo, hi = 0.0, max(float(np.linalg.norm(pts.max(0) - pts.min(0))), 1e-9)
            best = None
            for _ in range(20):  # the smallest voxel (bisection) that leaves <= max_points
                mid = 0.5 * (lo + hi)
                down = pcd.voxel_down_sample(mid)
                if len(down.points) <= max_points:
                    hi, best = mid, down
                else:
                    lo = mid
            if best is None:  # even one voxel over the whole cloud leaves too many: evenly spaced
                keep = np.round(np.linspace(0, len(pts) - 1, max_points)).astype(int)
                pts, cols = pts[keep], (cols[keep] if cols is not None else None)
            else:
                pts = np.asarray(best.points)
                cols = np.asarray(best.colors) if cols is not None else None
        self._model("3dgs/sparse/0", pts, cols)
        params, scales = {}, []
        # one quantum for every view: 3DGS drops a view's depth when its scale is more than
        # 5x off the median scale, which per-view quanta would cause for close-ups
        inv_max = max(inverse_depth_p999(self.load_depth(n)) for n in self.names)
        for name in self.names:
            png, scale = inverse_depth_png(self.load_depth(name), inv_max)
            # 3DGS looks both up by the image name without its extension (sub-folders kept)
            self.ws.write_bytes(f"3dgs/depths/{_stem(name)}.png", encode_png(png))
            params[_stem(name)] = {"scale": scale, "offset": 0.0}
            scales.append(scale)
        med = float(np.median(scales)) if scales else 1.0
        for p in params.values():
            p["med_scale"] = med
        self.ws.write_json("3dgs/sparse/0/depth_params.json", params)
        return {"images": len(self.names), "points": int(len(pts)), "med_scale": med}

    def nerfstudio(self) -> dict:
        self._check_stems("nerfstudio")
        self._images("nerfstudio")
        frames, too_far = [], 0
        for name in self.names:
            v = self.views[name]
            rel = f"depths/{_stem(name)}.png"
            depth = self.load_depth(name)
            too_far += int((depth > 65.535).sum())
            self.ws.write_bytes(f"nerfstudio/{rel}", encode_png(millimetre_png(depth)))
            frames.append({
                "file_path": f"images/{name}", "depth_file_path": rel,
                "transform_matrix": opengl_camera_to_world(np.asarray(v.cam_from_world)).tolist(),
                "fl_x": float(v.K[0, 0]), "fl_y": float(v.K[1, 1]), "cx": float(v.K[0, 2]), "cy": float(v.K[1, 2]),
                "w": int(v.width), "h": int(v.height), "colmap_im_id": int(v.image_id),
            })
        first = self.views[self.names[0]]
        doc = {"camera_model": "OPENCV", "w": int(first.width), "h": int(first.height),
               "fl_x": float(first.K[0, 0]), "fl_y": float(first.K[1, 1]), "cx": float(first.K[0, 2]),
               "cy": float(first.K[1, 2]), "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
               "frames": frames, "applied_transform": NERFSTUDIO_APPLIED_TRANSFORM.tolist()}
        self.ws.write_json("nerfstudio/transforms.json", doc)
        if too_far:
            logger.warning("nerfstudio export: %d depth pixels beyond 65.535 units stored as 0 (uint16 millimetres); "
                           "pass --scale to write metres, or a smaller unit", too_far)
        return {"frames": len(frames), "pixels_beyond_65535_mm": too_far}
