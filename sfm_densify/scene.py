"""Scene reading: a COLMAP reconstruction, its images, and undistorted pinhole views.

Frames and units
----------------
* World frame: the SfM model's frame, in SfM units (arbitrary scale).
* ``cam_from_world`` (3, 4): x_cam = R @ x_world + t, COLMAP's convention
  (camera looks down +z, x right, y down).
* Pixels: COLMAP's convention, the centre of the top-left pixel is (0.5, 0.5).

Every COLMAP camera model is accepted. Views whose camera is not a plain pinhole
are undistorted to a PINHOLE camera chosen by ``pycolmap.undistort_camera``; the
image is resampled through the original camera's own projection
(``Camera.img_from_cam``), so any model COLMAP supports (radial, OpenCV, fisheye,
...) goes through the same code.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import pycolmap

from .errors import ImageReadError, SceneError
from .geometry import camera_center
from .imageio import read_png, read_rgb

logger = logging.getLogger(__name__)

__all__ = [
    "SceneError", "View", "find_model_dir", "read_reconstruction", "undistorted_pinhole", "pinhole_K",
    "iter_views", "view_from_record", "undistortion_maps", "load_view_image", "scene_depth_statistics",
    "covisibility", "covisible_images", "TrackTable",
]

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
_MODEL_FILES = ("cameras", "images", "points3D")


@dataclass
class View:
    """One registered image, ready for densification.

    Attributes
    ----------
    image_id : COLMAP image id.
    name : COLMAP image name (relative path under the images folder, with extension).
    camera : the original (possibly distorted) pycolmap camera.
    undistorted_camera : PINHOLE pycolmap camera of the undistorted view.
    K : (3, 3) float64 intrinsics of the undistorted view, pixels.
    cam_from_world : (3, 4) float64 pose, world to camera, in the units of the model it
        came from (SfM units from :func:`iter_views`; output units from
        :func:`view_from_record`).
    """

    image_id: int
    name: str
    camera: pycolmap.Camera
    undistorted_camera: pycolmap.Camera
    K: np.ndarray
    cam_from_world: np.ndarray
    _maps: Optional[tuple] = field(default=None, repr=False)

    @property
    def width(self) -> int:
        return int(self.undistorted_camera.width)

    @property
    def height(self) -> int:
        return int(self.undistorted_camera.height)

    @property
    def needs_undistortion(self) -> bool:
        return self.camera.model.name not in PINHOLE_MODELS

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the world frame, in the pose's units."""
        return camera_center(self.cam_from_world)

    def source_camera_record(self) -> dict:
        """The original camera as a JSON-ready dict (model, width, height, params)."""
        c = self.camera
        return {"model": c.model.name, "width": int(c.width), "height": int(c.height),
                "params": [float(x) for x in np.asarray(c.params, dtype=np.float64)]}


def view_from_record(name: str, record: dict) -> View:
    """Rebuild a :class:`View` from its ``OUT/cameras.json`` entry.

    Parameters
    ----------
    name : the image name.
    record : ``{"image_id", "width", "height", "K", "cam_from_world", "camera"}`` with the
        undistorted intrinsics, the pose in output units and the original camera
        (``{"model", "width", "height", "params"}``), as :func:`sfm_densify.export.write_cameras`
        writes them.
    """
    K = np.asarray(record["K"], dtype=np.float64)
    src = record.get("camera") or {"model": "PINHOLE", "width": record["width"],
                                   "height": record["height"], "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    camera = pycolmap.Camera(model=src["model"], width=int(src["width"]), height=int(src["height"]),
                             params=list(src["params"]))
    ucam = pycolmap.Camera(model="PINHOLE", width=int(record["width"]), height=int(record["height"]),
                           params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    return View(image_id=int(record.get("image_id", 0)), name=name, camera=camera, undistorted_camera=ucam,
                K=K, cam_from_world=np.asarray(record["cam_from_world"], dtype=np.float64))


def find_model_dir(sparse_dir: Path | str, model_index: Optional[int] = None) -> Path:
    """Return the folder that holds the COLMAP model files.

    Parameters
    ----------
    sparse_dir : the model folder itself, or COLMAP's ``sparse/`` holding numbered models
        ``0/``, ``1/``, ...
    model_index : which numbered model to take. Not given: ``sparse_dir`` itself when it
        is a model, else its only numbered model.

    Raises
    ------
    SceneError : naming the folder: not a model; several models and no ``model_index``
        (the message lists each with its image and point counts); no model of that number.
    """
    from .model_files import model_counts

    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise SceneError(f"{sparse_dir}: not a folder (expected a COLMAP model folder)")

    def has_model(d: Path) -> bool:
        return all((d / f"{n}.bin").is_file() for n in _MODEL_FILES) or all(
            (d / f"{n}.txt").is_file() for n in _MODEL_FILES
        )

    if has_model(sparse_dir):
        if model_index is not None:
            raise SceneError(f"{sparse_dir}: is itself a COLMAP model; --model-index applies to a folder "
                             "holding numbered models (0/, 1/, ...)")
        return sparse_dir
    numbered = sorted((d for d in sparse_dir.iterdir() if d.name.isdigit() and d.is_dir() and has_model(d)),
                      key=lambda d: int(d.name))

    def listing() -> str:
        parts = []
        for d in numbered:
            try:
                n_img, n_pts = model_counts(d)
                parts.append(f"{d.name}/ ({n_img} images, {n_pts} points)")
            except OSError:
                parts.append(f"{d.name}/ (unreadable)")
        return ", ".join(parts)

    if model_index is not None:
        for d in numbered:
            if int(d.name) == model_index:
                return d
        raise SceneError(f"{sparse_dir}: no model {model_index}/" + (f"; it holds {listing()}" if numbered else ""))
    if len(numbered) == 1:
        logger.info("using the model in %s", numbered[0])
        return numbered[0]
    if len(numbered) > 1:
        raise SceneError(f"{sparse_dir}: holds {len(numbered)} models: {listing()}; choose one with "
                         "--model-index N (model_index=N)")
    raise SceneError(
        f"{sparse_dir}: not a COLMAP model (expected cameras, images and points3D as .bin or .txt)"
    )


def read_reconstruction(sparse_dir: Path | str, model_index: Optional[int] = None) -> pycolmap.Reconstruction:
    """Read a COLMAP model (binary or text) and drop 3D points with non-finite coordinates.

    Parameters
    ----------
    sparse_dir : the model folder (or its parent ``sparse/`` holding ``0/``, ...).
    model_index : see :func:`find_model_dir`.

    Returns
    -------
    pycolmap.Reconstruction in SfM units.

    Raises
    ------
    SceneError : naming the folder or file: not a model, a file empty, truncated or
        malformed (checked before pycolmap reads it, see :mod:`sfm_densify.model_files`),
        or no registered image.
    """
    from .model_files import check_model_files

    model_dir = find_model_dir(sparse_dir, model_index)
    check_model_files(model_dir)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError with C++ text
        raise SceneError(f"{model_dir}: cannot read the COLMAP model ({exc})") from exc
    if rec.num_reg_images() == 0:
        raise SceneError(f"{model_dir}: the COLMAP model has no registered image")
    bad = [pid for pid, p in rec.points3D.items() if not np.all(np.isfinite(p.xyz))]
    for pid in bad:
        rec.delete_point3D(pid)
    if bad:
        logger.warning("%s: dropped %d 3D points with NaN/inf coordinates", model_dir, len(bad))
    return rec


def undistorted_pinhole(camera: pycolmap.Camera, max_image_size: int = -1) -> pycolmap.Camera:
    """The PINHOLE camera of the undistorted view (pinhole models are kept, maybe rescaled).

    Parameters
    ----------
    camera : pycolmap camera of any model.
    max_image_size : longest side of the output in pixels, -1 = no limit.
    """
    if camera.model.name in PINHOLE_MODELS:
        fx, fy = camera.focal_length_x, camera.focal_length_y
        out = pycolmap.Camera(
            model="PINHOLE", width=camera.width, height=camera.height,
            params=[fx, fy, camera.principal_point_x, camera.principal_point_y],
        )
    else:
        opts = pycolmap.UndistortCameraOptions()
        out = pycolmap.undistort_camera(opts, camera)
    if max_image_size > 0 and max(out.width, out.height) > max_image_size:
        s = max_image_size / max(out.width, out.height)
        out.rescale(s)
    return out


def camera_is_finite(camera: pycolmap.Camera) -> bool:
    return bool(np.all(np.isfinite(np.asarray(camera.params))))


def pinhole_K(camera: pycolmap.Camera) -> np.ndarray:
    """(3, 3) intrinsics of a PINHOLE pycolmap camera, pixels (COLMAP pixel convention)."""
    fx, fy, cx, cy = np.asarray(camera.params, dtype=np.float64)[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def iter_views(
    rec: pycolmap.Reconstruction, *, max_image_size: int = -1
) -> Iterator[tuple[Optional[View], str, Optional[str]]]:
    """Yield ``(view, name, skip_reason)`` for every registered image, sorted by name.

    A view that cannot be used (non-finite camera or pose) is yielded as ``None``
    with the reason; the caller logs and reports it.
    """
    undist_cache: dict[int, pycolmap.Camera] = {}
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    for im in images:
        cam = rec.cameras[im.camera_id]
        if not camera_is_finite(cam):
            yield None, im.name, f"camera {im.camera_id} has non-finite parameters"
            continue
        pose = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        if not np.all(np.isfinite(pose)):
            yield None, im.name, "pose has non-finite values"
            continue
        if im.camera_id not in undist_cache:
            undist_cache[im.camera_id] = undistorted_pinhole(cam, max_image_size)
        ucam = undist_cache[im.camera_id]
        yield View(
            image_id=int(im.image_id), name=im.name, camera=cam, undistorted_camera=ucam,
            K=pinhole_K(ucam), cam_from_world=pose,
        ), im.name, None


def undistortion_maps(camera: pycolmap.Camera, undistorted: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel source coordinates for resampling a distorted image.

    Returns
    -------
    map_x, map_y : (H_u, W_u) float32, the distorted image's pixel (OpenCV
    convention, pixel centres at integers) seen by each undistorted pixel.
    """
    Ku = pinhole_K(undistorted)
    H, W = undistorted.height, undistorted.width
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack(
        [(u.ravel() - Ku[0, 2]) / Ku[0, 0], (v.ravel() - Ku[1, 2]) / Ku[1, 1], np.ones(H * W)], axis=1
    )
    src = camera.img_from_cam(rays, check_cheirality=False)
    src = np.asarray(src, dtype=np.float64).reshape(H, W, 2) - 0.5
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32)


def load_view_image(view: View, image_dir: Path | str) -> np.ndarray:
    """Read a view's image and return it undistorted.

    Parameters
    ----------
    view : the view.
    image_dir : folder the COLMAP image names are relative to.

    Returns
    -------
    (H, W, 3) uint8 RGB at the undistorted camera's resolution.
    """
    import cv2

    path = Path(image_dir) / view.name
    rgb = read_rgb(path)
    if (rgb.shape[1], rgb.shape[0]) != (view.camera.width, view.camera.height):
        raise SceneError(
            f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]} but its COLMAP camera is "
            f"{view.camera.width}x{view.camera.height}"
        )
    return to_undistorted_grid(view, rgb, cv2.INTER_LINEAR)


def to_undistorted_grid(view: View, array: np.ndarray, interpolation: int) -> np.ndarray:
    """An (h, w[, c]) array on the original image's grid resampled onto the view's
    undistorted grid (OpenCV ``interpolation``; outside the original image: 0). Returned
    as is when the view needs no undistortion."""
    import cv2

    ucam = view.undistorted_camera
    if not view.needs_undistortion and (ucam.width, ucam.height) == (array.shape[1], array.shape[0]):
        return array
    if view._maps is None:
        view._maps = undistortion_maps(view.camera, ucam)
    map_x, map_y = view._maps
    return cv2.remap(array, map_x, map_y, interpolation=interpolation, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


def mask_path(mask_dir: Path | str, image_name: str) -> Path:
    """COLMAP's mask naming: ``<mask_dir>/<image name>.png`` (``sub/a.jpg`` -> ``sub/a.jpg.png``)."""
    return Path(mask_dir) / f"{image_name}.png"


def load_view_mask(view: View, mask_dir: Path | str) -> Optional[np.ndarray]:
    """A view's mask on the undistorted grid, or None when it has no mask file.

    Parameters
    ----------
    view : the view.
    mask_dir : folder of masks (:func:`mask_path`); any grey or colour image at the
        original image's size, zero = ignore (COLMAP's and nerfstudio's convention).

    Returns
    -------
    (H, W) bool at the undistorted camera's resolution, True = use the pixel. Pixels of
    the undistorted grid that come from outside the original image are False.

    Raises
    ------
    SceneError : naming the file: unreadable, or not at the original image's size.
    """
    import cv2

    path = mask_path(mask_dir, view.name)
    if not path.is_file():
        return None
    try:
        raw = read_png(path)
    except (ImageReadError, OSError) as exc:
        raise SceneError(f"{path}: cannot read the mask ({exc})") from exc
    keep = (raw > 0) if raw.ndim == 2 else np.any(raw[..., :3] > 0, axis=2)
    if keep.shape != (view.camera.height, view.camera.width):
        raise SceneError(f"{path}: mask is {keep.shape[1]}x{keep.shape[0]} but its image's COLMAP camera is "
                         f"{view.camera.width}x{view.camera.height}")
    return to_undistorted_grid(view, keep.astype(np.uint8), cv2.INTER_NEAREST) > 0


@dataclass
class TrackTable:
    """Every SfM observation of a reconstruction as flat arrays (one pass over the tracks),
    so that scene-wide statistics are array operations instead of loops over tracks.

    Attributes
    ----------
    point_ids : (P,) int64 point3D ids, ascending. xyz : (P, 3) float64, world frame,
        SfM units.
    obs_point : (M,) int64 index into ``point_ids`` of each observation, grouped by point
        (ascending), and within a point by image id.
    obs_image : (M,) int64 image id of each observation. An image that observes a point
        twice (a COLMAP model may hold that) has two rows; :meth:`unique` merges them.
    point_start : (P + 1,) offsets of each point's observations in the ``obs_*`` arrays.
    """

    point_ids: np.ndarray
    xyz: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray
    point_start: np.ndarray

    @classmethod
    def from_reconstruction(cls, rec: pycolmap.Reconstruction) -> "TrackTable":
        ids = np.fromiter(rec.points3D.keys(), dtype=np.int64, count=rec.num_points3D())
        ids.sort()
        xyz = np.empty((len(ids), 3))
        images, lengths = [], np.empty(len(ids), np.int64)
        for k, pid in enumerate(ids.tolist()):
            p = rec.points3D[pid]
            xyz[k] = p.xyz
            im = sorted(el.image_id for el in p.track.elements)
            images.append(im)
            lengths[k] = len(im)
        start = np.zeros(len(ids) + 1, np.int64)
        np.cumsum(lengths, out=start[1:])
        obs_image = np.fromiter((i for im in images for i in im), dtype=np.int64, count=int(start[-1]))
        return cls(point_ids=ids, xyz=xyz, obs_point=np.repeat(np.arange(len(ids)), lengths),
                   obs_image=obs_image, point_start=start)

    def restricted(self, image_ids) -> "TrackTable":
        """The table with the observations of ``image_ids`` only (points keep their index)."""
        return self._kept(np.isin(self.obs_image, np.fromiter(image_ids, dtype=np.int64)))

    def unique(self) -> "TrackTable":
        """The table with one row per (point, image)."""
        dup = np.r_[False, (self.obs_point[1:] == self.obs_point[:-1]) & (self.obs_image[1:] == self.obs_image[:-1])]
        return self._kept(~dup)

    def _kept(self, keep: np.ndarray) -> "TrackTable":
        counts = np.bincount(self.obs_point[keep], minlength=len(self.point_ids))
        start = np.zeros(len(self.point_ids) + 1, np.int64)
        np.cumsum(counts, out=start[1:])
        return TrackTable(self.point_ids, self.xyz, self.obs_point[keep], self.obs_image[keep], start)

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every ordered pair of distinct observations of the same point: (image a, image b,
        point index), each (Q,) int64. Call on :meth:`unique` for pairs of distinct images
        (an image that observes a point twice would otherwise pair with itself)."""
        lengths = np.diff(self.point_start)
        per_obs = lengths[self.obs_point]
        first = np.repeat(np.arange(len(self.obs_image)), per_obs)
        offset = np.arange(len(first)) - np.repeat(np.cumsum(per_obs) - per_obs, per_obs)
        second = self.point_start[self.obs_point[first]] + offset
        keep = first != second
        first, second = first[keep], second[keep]
        return self.obs_image[first], self.obs_image[second], self.obs_point[first]


def scene_depth_statistics(rec: pycolmap.Reconstruction, tracks: Optional[TrackTable] = None) -> dict:
    """Depth statistics of the SfM observations, in SfM units.

    ``tracks``: the model's :class:`TrackTable`, when the caller has one.

    Returns
    -------
    dict with ``median_depth``, ``p02_depth``, ``p98_depth`` and ``max_depth`` (camera
    z of every observation with a 3D point); ``p999_depth``: the 99.9th percentile (the
    lower order statistic) over the 3D points of their farthest observation, so that
    one outlier point cannot set it however many views observed it; ``median_focal``
    (pixels) and ``extent`` (diagonal of the 1-99 percentile box of the 3D points).
    """
    posed = sorted(i for i, im in rec.images.items() if im.has_pose)
    if not posed or rec.num_points3D() == 0:
        raise SceneError("the model has no 3D point in front of any camera")
    tracks = (tracks or TrackTable.from_reconstruction(rec)).restricted(posed)
    # per image, as ``X @ r + t``, so that the figures do not depend on the summation order
    by_image = np.argsort(tracks.obs_image, kind="stable")
    bounds = np.searchsorted(tracks.obs_image[by_image], posed + [max(posed) + 1])
    z = np.empty(len(by_image))
    for i, lo, hi in zip(posed, bounds[:-1], bounds[1:]):
        T = np.asarray(rec.images[i].cam_from_world().matrix())
        sel = by_image[lo:hi]
        z[sel] = tracks.xyz[tracks.obs_point[sel]] @ T[2, :3] + T[2, 3]
    ok = np.isfinite(z) & (z > 0)
    if not ok.any():
        raise SceneError("the model has no 3D point in front of any camera")
    seen = np.unique(tracks.obs_image[ok])
    focals = [rec.cameras[rec.images[int(i)].camera_id].mean_focal_length() for i in seen]
    farthest = np.full(len(tracks.point_ids), -np.inf)
    np.maximum.at(farthest, tracks.obs_point[ok], z[ok])
    farthest = farthest[np.isfinite(farthest)]
    z = z[ok]
    lo, hi = np.percentile(tracks.xyz, [1, 99], axis=0)
    return dict(
        median_depth=float(np.median(z)), p02_depth=float(np.percentile(z, 2)),
        p98_depth=float(np.percentile(z, 98)), p999_depth=float(np.percentile(farthest, 99.9, method="lower")),
        max_depth=float(z.max()),
        median_focal=float(np.median(focals)), extent=float(np.linalg.norm(hi - lo)),
    )


def covisibility(rec: pycolmap.Reconstruction, image_ids: list[int], *, min_shared: int = 10,
                 max_neighbours: Optional[int] = None, tracks: Optional[TrackTable] = None
                 ) -> dict[int, list[tuple[int, int]]]:
    """For each image, the images (among ``image_ids``) that share SfM points with it.

    Computed as the sparse product ``A @ A.T`` of the image-by-point incidence matrix.
    ``tracks``: the model's :class:`TrackTable`, when the caller has one.

    Returns
    -------
    image id -> list of ``(neighbour id, shared point count)``, most shared first (ties
    by id), only neighbours sharing at least ``min_shared`` points, at most
    ``max_neighbours`` of them.
    """
    import scipy.sparse as sp

    image_ids = [int(i) for i in image_ids]
    out: dict[int, list[tuple[int, int]]] = {i: [] for i in image_ids}
    if not image_ids:
        return out
    tracks = (tracks or TrackTable.from_reconstruction(rec)).restricted(image_ids).unique()
    order = np.array(sorted(set(image_ids)), np.int64)
    rows = np.searchsorted(order, tracks.obs_image)
    A = sp.csr_matrix((np.ones(len(rows), np.int64), (rows, tracks.obs_point)),
                      shape=(len(order), len(tracks.point_ids)))
    C = (A @ A.T).tocoo()
    keep = (C.row != C.col) & (C.data >= min_shared)
    a, b, n = order[C.row[keep]], order[C.col[keep]], C.data[keep]
    idx = np.lexsort((b, -n, a))  # by image, then most shared, then neighbour id
    a, b, n = a[idx], b[idx], n[idx]
    bounds = np.searchsorted(a, order, side="left"), np.searchsorted(a, order, side="right")
    for i, lo, hi in zip(order.tolist(), *bounds):
        if max_neighbours is not None:
            hi = min(hi, lo + max_neighbours)
        out[i] = list(zip(b[lo:hi].tolist(), n[lo:hi].tolist()))
    return out


def covisible_images(rec: pycolmap.Reconstruction, image_ids: list[int], k: int = 4,
                     min_shared: int = 10) -> dict[int, list[int]]:
    """The ``k`` images (among ``image_ids``) that share the most SfM points with each
    (at least ``min_shared``), most shared first, ties by id."""
    return {i: [j for j, _ in nb][:k] for i, nb in covisibility(rec, image_ids, min_shared=min_shared).items()}
