"""Writing outputs. Every file is written to a temporary name in its folder and then
renamed into place, so an interrupted run never leaves a half-written output.

The layout of an output folder is documented in :mod:`sfm_densify.workspace` and
the README ("Outputs"). Units: SfM units, or metres when the run was given a scale.
"""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from .errors import DensifyError
from .geometry import scale_pose
from .imageio import encode_png  # noqa: F401  (re-exported for writers of PNGs)

PNG_SCALE_FILE = "png_scale.json"
#: Prefix of every temporary file and folder this tool creates; a later run removes the
#: ones a killed run left behind.
TMP_PREFIX = ".sfmd-tmp."
#: PNG depth range: depths up to this factor times the 99.9th percentile of the SfM
#: depths are encoded; farther ones are stored as 0 (no value) in the PNG only.
PNG_RANGE_FACTOR = 1.5
PNG_RANGE_PERCENTILE = 99.9


def current_umask() -> int:
    """The process umask, read without changing it where Linux reports it (thread-safe)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permissions of a new file under the process umask (what ``open`` would give)."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """Permissions of a new folder under the process umask (what ``mkdir`` would give)."""
    return 0o777 & ~current_umask()


def _disk_full(exc: OSError, where: Optional[Path] = None) -> bool:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    if exc.errno is None and where is not None:  # e.g. numpy's "N requested and M written"
        try:
            return os.statvfs(where).f_bavail == 0
        except OSError:
            return False
    return False


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it over ``path`` on success.

    The temporary file gets the permissions ordinary file creation gives under the
    process umask. A full disk raises :class:`~sfm_densify.errors.DensifyError` naming
    the file; the temporary file is removed on any failure.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{path.stem}.", suffix=f".tmp{path.suffix}",
                                   dir=path.parent)
    except OSError as exc:
        if _disk_full(exc):
            raise DensifyError(f"disk full: cannot create a file beside {path} ({exc.strerror})") from exc
        raise
    os.close(fd)
    tmp = Path(tmp)
    try:
        os.chmod(tmp, file_mode())
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        if _disk_full(exc, path.parent):
            raise DensifyError(f"disk full while writing {path} ({exc.strerror}); free some space and run "
                               "the same command again to resume") from exc
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def stage_bytes(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to a new temporary file beside ``path`` (flushed to disk) and return it;
    the caller renames it into place (see :meth:`sfm_densify.workspace.Workspace.commit`)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{path.stem}.", suffix=f".tmp{path.suffix}",
                                   dir=path.parent)
        try:
            os.fchmod(fd, file_mode())
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError as exc:
        if _disk_full(exc):
            raise DensifyError(f"disk full while writing {path} ({exc.strerror}); free some space and run "
                               "the same command again to resume") from exc
        raise
    return Path(tmp)


def write_json(path: Path | str, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def png_depth_unit(sfm_depths_max_robust: float) -> float:
    """The PNG quantum (output units per PNG step) for a robust maximum depth (output units)."""
    return float(sfm_depths_max_robust * PNG_RANGE_FACTOR / 65535.0)


def encode_depth_png(depth: np.ndarray, depth_unit: float) -> bytes:
    """16-bit PNG of a depth map: value = round(depth / depth_unit); 0 where there is no depth
    or the depth lies beyond 65535 steps (never a wrong value)."""
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.round(np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0) / depth_unit)
    q[(q > 65535) | (q < 0)] = 0
    return encode_png(q.astype(np.uint16))


def write_depth(npy: Path, png: Path, depth: np.ndarray, depth_unit: float,
                png_bytes: Optional[bytes] = None) -> None:
    """Write a view's depth as 16-bit PNG (value * depth_unit = depth), then as .npy (float32).

    ``png_bytes``: the PNG, when a worker has already encoded it with
    :func:`encode_depth_png`. The .npy is written last: with its record in
    ``views.jsonl`` it marks the view finished.
    """
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    write_bytes(png, png_bytes if png_bytes is not None else encode_depth_png(depth, depth_unit))
    buf = io.BytesIO()
    np.save(buf, depth)
    write_bytes(npy, buf.getvalue())


def png_scale_record(depth_unit: float, units: str) -> dict:
    """The content of ``depth/png_scale.json``."""
    return {"depth_unit": depth_unit, "units": units, "max_depth": 65535 * depth_unit,
            "meaning": "depth = png_value * depth_unit; png_value 0 = no depth (none, or beyond max_depth)",
            "range_rule": f"max_depth = {PNG_RANGE_FACTOR} x the {PNG_RANGE_PERCENTILE}th percentile of the "
                          "SfM observation depths"}


#: PLY vertex coordinates are written as float64 when any |coordinate| reaches this
#: (output units), else as float32
FLOAT64_FROM = 1.0e4


def encode_ply(vertices: np.ndarray, *, normals: Optional[np.ndarray] = None,
               colors: Optional[np.ndarray] = None, triangles: Optional[np.ndarray] = None) -> bytes:
    """Binary little-endian PLY of points or a triangle mesh.

    Parameters
    ----------
    vertices : (N, 3) float, written as float32, or as float64 when any |coordinate| is
        at least :data:`FLOAT64_FROM` (georeferenced scenes).
    normals : (N, 3) float or None.
    colors : (N, 3) float in [0, 1] or None, written as uint8 RGB.
    triangles : (M, 3) int vertex indices or None (a point cloud).
    """
    v64 = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    # float32 keeps ~7 digits: coordinates far from the origin (georeferenced) go out as double
    far = bool(len(v64) and np.abs(v64).max() >= FLOAT64_FROM)
    rec = _vertex_records(v64, normals if normals is not None and len(normals) == len(v64) else None,
                          colors if colors is not None and len(colors) == len(v64) else None, far)
    if triangles is None:
        return _ply_header(rec.dtype, len(rec)) + rec.tobytes()
    faces = _face_records(triangles)
    return _ply_header(rec.dtype, len(rec), len(faces)) + rec.tobytes() + faces.tobytes()


#: PLY property types of the numpy dtypes written here
_PLY_TYPES = {"<f4": "float", "<f8": "double", "|u1": "uchar", "<i4": "int"}


def _vertex_dtype(normals: bool, colors: bool, double: bool) -> np.dtype:
    f = "<f8" if double else "<f4"
    fields = [("x", f), ("y", f), ("z", f)]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _vertex_records(xyz: np.ndarray, normals: Optional[np.ndarray], colors: Optional[np.ndarray], double: bool,
                    dtype: Optional[np.dtype] = None) -> np.ndarray:
    """PLY vertex records: (N, 3) positions, optional (N, 3) normals and colours in [0, 1]
    (uint8 RGB), in ``dtype`` (default: the fields the arguments hold)."""
    dtype = dtype or _vertex_dtype(normals is not None, colors is not None, double)
    rec = np.zeros(len(xyz), dtype=dtype)
    rec["x"], rec["y"], rec["z"] = np.asarray(xyz, np.float64).reshape(-1, 3).T
    if "nx" in dtype.names and normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = np.asarray(normals, np.float64).reshape(-1, 3).T
    if "red" in dtype.names and colors is not None:
        c = np.clip(np.round(np.asarray(colors, dtype=np.float64) * 255), 0, 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    return rec


def _face_records(triangles: np.ndarray) -> np.ndarray:
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    faces = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = t
    return faces


def _ply_header(vertex_dtype: np.dtype, n_vertices: int, n_faces: Optional[int] = None) -> bytes:
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n_vertices}"]
    header += [f"property {_PLY_TYPES[t]} {n}" for n, t in vertex_dtype.descr]
    if n_faces is not None:
        header += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii")


class PlyStreamWriter:
    """A point cloud and a mesh sharing their vertices, written in pieces for surfaces that
    are not held in memory (the layouts are :func:`encode_ply`'s: x, y, z, normals,
    colours; faces as a uchar count and int indices).

    Vertex and face records go to temporary files beside ``points_path``;
    :meth:`finish` writes each final file (header, then records) to a temporary file
    beside it, ready to be renamed into place.

    Parameters
    ----------
    points_path : the final point cloud (not touched here).
    mesh_path : the final mesh, or None (faces are then refused).
    origin : (3,) added to every vertex (the fusion frame's shift, output units).
    double : coordinates as float64 (georeferenced scenes) instead of float32.
    """

    def __init__(self, points_path: Path | str, mesh_path: Optional[Path | str] = None, *,
                 origin=(0.0, 0.0, 0.0), double: bool = False):
        self.points_path = Path(points_path)
        self.mesh_path = Path(mesh_path) if mesh_path is not None else None
        self.origin, self.double = np.asarray(origin, np.float64), double
        self.n_vertices = self.n_faces = 0
        self._dtype = None
        self._files = {}
        for part in ("vertices", "faces"):
            fd, tmp = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{self.points_path.stem}.", suffix=f".{part}",
                                       dir=self.points_path.parent)
            self._files[part] = (Path(tmp), os.fdopen(fd, "wb"))

    def add_vertices(self, points: np.ndarray, normals: Optional[np.ndarray], colors: Optional[np.ndarray]) -> None:
        """Append (N, 3) points (fusion frame) with (N, 3) normals and colours in [0, 1] (or None)."""
        if self._dtype is None:  # the first piece fixes the layout
            self._dtype = _vertex_dtype(normals is not None, colors is not None, self.double)
        xyz = np.asarray(points, np.float64).reshape(-1, 3) + self.origin
        self._files["vertices"][1].write(_vertex_records(xyz, normals, colors, self.double, self._dtype).tobytes())
        self.n_vertices += len(points)

    def add_faces(self, faces: np.ndarray) -> None:
        """Append (F, 3) triangles (global vertex indices)."""
        if self.mesh_path is None:
            raise ValueError("this writer has no mesh file")
        self._files["faces"][1].write(_face_records(faces).tobytes())
        self.n_faces += len(faces)

    def _header(self, faces: bool) -> bytes:
        return _ply_header(self._dtype or _vertex_dtype(False, False, self.double), self.n_vertices,
                           self.n_faces if faces else None)

    def finish(self) -> dict[Path, Path]:
        """final path -> a complete temporary file beside it (flushed); the record files are removed."""
        for _, fh in self._files.values():
            fh.close()
        out = {}
        try:
            targets = [(self.points_path, ("vertices",))]
            if self.mesh_path is not None:
                targets.append((self.mesh_path, ("vertices", "faces")))
            for final, parts in targets:
                tmp = stage_bytes(final, self._header(faces="faces" in parts))
                out[final] = tmp
                with open(tmp, "ab") as dst:
                    for part in parts:
                        with open(self._files[part][0], "rb") as src:
                            shutil.copyfileobj(src, dst, 1 << 22)
                    dst.flush()
                    os.fsync(dst.fileno())
        except BaseException:
            for tmp in out.values():
                tmp.unlink(missing_ok=True)
            raise
        finally:
            self.discard()
        return out

    def discard(self) -> None:
        """Close and remove the record files (the final files are not touched)."""
        for path, fh in self._files.values():
            if not fh.closed:
                fh.close()
            path.unlink(missing_ok=True)


def read_ply_vertices(path: Path | str, max_points: Optional[int] = None,
                      keep: Optional[Callable[[np.ndarray], np.ndarray]] = None
                      ) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(N, 3) float64 points and (N, 3) float64 colours in [0, 1] (or None) of a binary
    little-endian PLY as :func:`encode_ply` and :class:`PlyStreamWriter` write them, read
    in 64 MB chunks: with ``max_points``, an evenly spaced subset, so that a cloud larger
    than memory can be previewed. ``keep``: ``(N, 3) points -> (N,) bool``, applied to
    every chunk first (e.g. the points a preview camera sees); the subset is then taken
    of the kept points."""
    types = {name: t for t, name in _PLY_TYPES.items()}
    with open(path, "rb") as fh:
        header = b""
        while not header.endswith(b"end_header\n"):
            line = fh.readline()
            if not line:
                raise ValueError(f"{path}: not a PLY file (no end_header)")
            header += line
    fields, count, in_vertex = [], 0, False
    for line in header.decode("ascii").splitlines():
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            count = int(parts[2]) if in_vertex else count
        elif parts[:1] == ["property"] and in_vertex:
            fields.append((parts[2], types[parts[1]]))
        elif parts[:1] == ["format"] and parts[1] != "binary_little_endian":
            raise ValueError(f"{path}: only binary little-endian PLY is read here")
    dtype = np.dtype(fields)
    step = max(1, int(np.ceil(count / max_points))) if max_points and keep is None else 1
    # read in chunks (a memory map would count every page it touches as resident)
    chunk = max(step, (64 << 20) // dtype.itemsize // step * step)
    parts, thin = [], 1
    with open(path, "rb") as fh:
        fh.seek(len(header))
        for start in range(0, count, chunk):
            block = np.fromfile(fh, dtype=dtype, count=min(chunk, count - start))
            if keep is not None:
                block = block[keep(np.stack([block["x"], block["y"], block["z"]], 1).astype(np.float64))][::thin]
                if max_points and sum(len(p) for p in parts) + len(block) > 4 * max_points:
                    # bound memory: thin what is held so far, and what comes, by 2
                    parts, block, thin = [np.concatenate(parts + [block])[::2]], block[:0], 2 * thin
            parts.append(block[::step].copy())
    sub = np.concatenate(parts) if parts else np.zeros(0, dtype)
    if max_points and len(sub) > max_points:
        sub = sub[:: int(np.ceil(len(sub) / max_points))]
    points = np.stack([sub["x"], sub["y"], sub["z"]], 1).astype(np.float64)
    colors = None
    if "red" in sub.dtype.names:
        colors = np.stack([sub["red"], sub["green"], sub["blue"]], 1).astype(np.float64) / 255.0
    return points, colors


def point_cloud_ply(pcd) -> bytes:
    """Binary PLY of a legacy Open3D point cloud (points, normals, colours)."""
    return encode_ply(np.asarray(pcd.points), normals=np.asarray(pcd.normals) if pcd.has_normals() else None,
                      colors=np.asarray(pcd.colors) if pcd.has_colors() else None)


def mesh_ply(mesh) -> bytes:
    """Binary PLY of a legacy Open3D triangle mesh (vertices, normals, colours, faces)."""
    return encode_ply(np.asarray(mesh.vertices), triangles=np.asarray(mesh.triangles),
                      normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
                      colors=np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None)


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


def write_sparse_model(final: Path, views: list, scale: float = 1.0) -> list[Path]:
    """Write the output views' undistorted cameras and poses as a COLMAP binary model
    (PINHOLE cameras, poses, no points) into the folder ``final``, replacing it whole.

    Parameters
    ----------
    final : the model folder (``OUT/sparse``).
    views : list of :class:`sfm_densify.scene.View` (poses in SfM units).
    scale : output units per SfM unit; translations are multiplied by it.

    Returns
    -------
    The files written, inside ``final``.
    """
    import pycolmap

    final = Path(final)
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for view in views:
        T = scale_pose(view.cam_from_world, scale)
        key = (view.width, view.height, *np.round(view.K[[0, 1, 0, 1], [0, 1, 2, 2]], 9))
        if key not in cam_ids:
            cam = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height,
                                  params=list(view.K[[0, 1, 0, 1], [0, 1, 2, 2]]))
            cam.camera_id = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cam.camera_id
        im = pycolmap.Image(name=view.name, camera_id=cam_ids[key], image_id=view.image_id)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
    parent = final.parent
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{final.name}.", dir=parent))
    old = None
    try:
        os.chmod(tmp, dir_mode())
        rec.write_binary(str(tmp))
        for f in tmp.iterdir():
            os.chmod(f, file_mode())
        # move the old model aside before the new one takes its name, so that one of the
        # two is always complete on disk
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{final.name}-old.", dir=parent))
            os.replace(final, old / final.name)
        os.replace(tmp, final)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if _disk_full(exc):
            raise DensifyError(f"disk full while writing {final} ({exc.strerror})") from exc
        raise
    if old is not None:
        shutil.rmtree(old)
    return sorted(final.iterdir())
