"""Writing outputs. Every file is written to a temporary name in its folder and then
renamed into place, so an interrupted run never leaves a half-written output.

The layout of an output folder is documented in :mod:`sfm_densify.workspace` and
the README ("Outputs"). Units: SfM units, or metres when the run was given a scale.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from .geometry import scale_pose
from .imageio import encode_png  # noqa: F401  (re-exported for writers of PNGs)

PNG_SCALE_FILE = "png_scale.json"


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it over ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path | str, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def depth_paths(out_dir: Path, image_name: str) -> tuple[Path, Path]:
    """(npy, png) paths of a view's depth."""
    base = Path(out_dir) / "depth" / image_name
    return base.with_name(base.name + ".npy"), base.with_name(base.name + ".png")


def write_depth(out_dir: Path, image_name: str, depth: np.ndarray, depth_unit: float) -> Path:
    """Write a view's depth as .npy (float32) and 16-bit PNG (value * depth_unit = depth).

    The PNG is written first and the .npy last: the .npy marks the view as finished.
    Depths above 65535 * depth_unit are stored as 0 in the PNG only.
    """
    npy, png = depth_paths(out_dir, image_name)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    q = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0) / depth_unit)
    q[(q > 65535) | (q < 0)] = 0
    write_bytes(png, encode_png(q.astype(np.uint16)))
    with atomic_path(npy) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, depth)
    return npy


def write_png_scale(out_dir: Path, depth_unit: float, units: str) -> None:
    write_json(Path(out_dir) / "depth" / PNG_SCALE_FILE, {
        "depth_unit": depth_unit, "units": units,
        "meaning": "depth = png_value * depth_unit; png_value 0 = no depth",
    })


def encode_ply(vertices: np.ndarray, *, normals: Optional[np.ndarray] = None,
               colors: Optional[np.ndarray] = None, triangles: Optional[np.ndarray] = None) -> bytes:
    """Binary little-endian PLY of points or a triangle mesh.

    Parameters
    ----------
    vertices : (N, 3) float, written as float32.
    normals : (N, 3) float or None.
    colors : (N, 3) float in [0, 1] or None, written as uint8 RGB.
    triangles : (M, 3) int vertex indices or None (a point cloud).
    """
    v = np.asarray(vertices, dtype="<f4").reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [v]
    if normals is not None and len(normals) == len(v):
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.append(np.asarray(normals, dtype="<f4").reshape(-1, 3))
    rec = np.zeros(len(v), dtype=fields + ([("red", "u1"), ("green", "u1"), ("blue", "u1")]
                                         if colors is not None and len(colors) == len(v) else []))
    flat = np.concatenate(cols, axis=1) if cols else np.zeros((len(v), 0))
    for i, (name, _) in enumerate(fields):
        rec[name] = flat[:, i]
    if colors is not None and len(colors) == len(v):
        c = np.clip(np.round(np.asarray(colors, dtype=np.float64) * 255), 0, 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    ply_type = {"<f4": "float", "|u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}"]
    header += [f"property {ply_type[t]} {n}" for n, t in rec.dtype.descr]
    body = rec.tobytes()
    if triangles is not None:
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        header += [f"element face {len(t)}", "property list uchar int vertex_indices"]
        faces = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        faces["n"] = 3
        faces["i"] = t
        body += faces.tobytes()
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + body


def write_point_cloud(path: Path | str, pcd) -> None:
    """Write a legacy Open3D point cloud (points, normals, colours) as binary PLY."""
    write_bytes(path, encode_ply(np.asarray(pcd.points),
                                 normals=np.asarray(pcd.normals) if pcd.has_normals() else None,
                                 colors=np.asarray(pcd.colors) if pcd.has_colors() else None))


def write_mesh(path: Path | str, mesh) -> None:
    """Write a legacy Open3D triangle mesh (vertices, normals, colours, faces) as binary PLY."""
    write_bytes(path, encode_ply(
        np.asarray(mesh.vertices), triangles=np.asarray(mesh.triangles),
        normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
        colors=np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None))


def camera_records(views: list, scale: float = 1.0) -> dict:
    """The ``OUT/cameras.json`` content of the output views, in order.

    Parameters
    ----------
    views : list of :class:`sfm_densify.scene.View` (poses in SfM units).
    scale : output units per SfM unit; translations are multiplied by it.

    Returns
    -------
    image name -> ``{"image_id", "width", "height", "K" (3x3, pixels, undistorted),
    "cam_from_world" (3x4, output units), "camera" (the original camera: model, width,
    height, params)}``.
    """
    return {view.name: {"image_id": view.image_id, "width": view.width, "height": view.height,
                        "K": view.K.tolist(), "cam_from_world": scale_pose(view.cam_from_world, scale).tolist(),
                        "camera": view.source_camera_record()}
            for view in views}


def write_cameras(out_dir: Path, views: list, scale: float = 1.0) -> None:
    """Write the output views' undistorted cameras and poses: ``OUT/cameras.json`` and the
    COLMAP binary model ``OUT/sparse/`` (PINHOLE cameras, poses, no points).

    Parameters
    ----------
    views : list of :class:`sfm_densify.scene.View`.
    scale : output units per SfM unit; translations are multiplied by it.
    """
    import pycolmap

    out_dir = Path(out_dir)
    entries = camera_records(views, scale)
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for view in views:
        T = np.asarray(entries[view.name]["cam_from_world"])
        key = (view.width, view.height, *np.round(view.K[[0, 1, 0, 1], [0, 1, 2, 2]], 9))
        if key not in cam_ids:
            cam = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height,
                                  params=list(view.K[[0, 1, 0, 1], [0, 1, 2, 2]]))
            cam.camera_id = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cam.camera_id
        im = pycolmap.Image(name=view.name, camera_id=cam_ids[key], image_id=view.image_id)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
    write_json(out_dir / "cameras.json", entries)
    tmp = Path(tempfile.mkdtemp(prefix=".sparse.", dir=out_dir))
    rec.write_binary(str(tmp))
    final = out_dir / "sparse"
    # move the old model aside before the new one takes its name, so that one of the
    # two is always complete on disk
    old = None
    if final.exists():
        old = Path(tempfile.mkdtemp(prefix=".sparse-old.", dir=out_dir))
        os.replace(final, old / "sparse")
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old)
