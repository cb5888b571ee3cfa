"""Writing outputs. Every file is written to a temporary name in its folder and then
renamed into place, so an interrupted run never leaves a half-written output.

Layout of an output folder ``OUT``:

* ``OUT/fused.ply``: dense points with colours and normals.
* ``OUT/mesh.ply``: triangle mesh with vertex colours.
* ``OUT/depth/<image name>.npy``: float32 (H, W) depth (camera z), 0 = no value,
  at the undistorted view's resolution. ``<image name>`` is the COLMAP image name
  with its extension and sub-folders, e.g. ``depth/left/0001.jpg.npy``.
* ``OUT/depth/<image name>.png``: the same depth as a 16-bit PNG;
  depth = value * ``depth_unit`` from ``OUT/depth/png_scale.json`` (0 = no value).
* ``OUT/sparse/``: COLMAP binary model of the output views (PINHOLE undistorted
  cameras, poses; no points), and ``OUT/cameras.json`` with K, cam_from_world,
  width and height per image.
* ``OUT/report.json``: per-view statistics and totals; ``OUT/run.json``: the options.

Units: SfM units, or metres when the run was given a scale (``units`` in run.json).
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from .imageio import encode_png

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


def write_point_cloud(path: Path | str, pcd) -> None:
    import open3d as o3d

    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise OSError(f"{path}: Open3D could not write the point cloud")


def write_mesh(path: Path | str, mesh) -> None:
    import open3d as o3d

    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OSError(f"{path}: Open3D could not write the mesh")


def write_cameras(out_dir: Path, views: list, scale: float = 1.0) -> None:
    """Write the output views' undistorted cameras and poses.

    Parameters
    ----------
    views : list of :class:`sfm_densify.scene.View`.
    scale : output units per SfM unit; translations are multiplied by it.
    """
    import pycolmap

    out_dir = Path(out_dir)
    entries = {}
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for view in views:
        T = view.cam_from_world.copy()
        T[:, 3] *= scale
        key = (view.width, view.height, *np.round(view.K[[0, 1, 0, 1], [0, 1, 2, 2]], 9))
        if key not in cam_ids:
            cam = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height,
                                  params=list(view.K[[0, 1, 0, 1], [0, 1, 2, 2]]))
            cam.camera_id = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cam.camera_id
        im = pycolmap.Image(name=view.name, camera_id=cam_ids[key], image_id=view.image_id)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
        entries[view.name] = {"image_id": view.image_id, "width": view.width, "height": view.height,
                              "K": view.K.tolist(), "cam_from_world": T.tolist()}
    write_json(out_dir / "cameras.json", entries)
    tmp = Path(tempfile.mkdtemp(prefix=".sparse.", dir=out_dir))
    rec.write_binary(str(tmp))
    final = out_dir / "sparse"
    if final.exists():
        for f in final.iterdir():
            f.unlink()
        final.rmdir()
    os.replace(tmp, final)
