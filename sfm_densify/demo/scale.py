"""Synthetic COLMAP projects of any size, for speed and memory benchmarks.

A long procedural street (:func:`~sfm_densify.demo.scenes.street_scene`) is captured
by a camera pair walking down its middle, one camera looking at each facade with a
little forward yaw, so that each view overlaps only with its neighbours along the path,
as in a real large capture. No SfM runs: the COLMAP model is written straight from the
ground truth. 3D points are sampled on the surfaces each view sees; a point is observed
in every view where it is inside the image and not occluded (its depth agrees with
that view's rendered depth), with Gaussian noise on the 2D observation.

Frames and units: the world frame is the scene's (z up, metres), and the model's SfM
units are metres. Poses follow COLMAP (``cam_from_world``, x right, y down, z forward).

Layout written by :func:`build_scale_project`::

    OUT/images/<name>.jpg   rendered RGB (JPEG quality 95, to keep 5,000 views small)
    OUT/sparse/0/           COLMAP binary model
    OUT/scale.json          the settings and counts
"""

from __future__ import annotations

import json
import logging
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .scenes import Lighting, Renderer, look_at, street_scene

logger = logging.getLogger(__name__)

__all__ = ["ScaleSpec", "build_scale_project", "scale_poses"]


@dataclass(frozen=True)
class ScaleSpec:
    """Settings of a synthetic scale project.

    Attributes
    ----------
    n_views : registered images (two per station).
    width, height : image size, pixels. focal_factor : focal length / width.
    spacing : metres between consecutive stations along the street.
    points_per_view : new 3D points sampled in each view (each is then observed by
        every view that sees it, about 5 on average).
    noise_px : standard deviation of the 2D observation noise, pixels.
    window : views before and after a view that can observe its points (the overlap).
    supersample : rays per pixel per axis for the colour (1 keeps 5,000 views quick).
    seed : generator seed (scene, sampling, noise, exposure).
    forward : every view looks down the street (sky above the roofs), one station per view,
        instead of two views per station at the facades.
    """

    n_views: int = 300
    width: int = 640
    height: int = 480
    focal_factor: float = 0.85
    spacing: float = 1.0
    points_per_view: int = 100
    noise_px: float = 0.5
    window: int = 12
    supersample: int = 1
    seed: int = 0
    forward: bool = False


def scale_poses(spec: ScaleSpec) -> list[np.ndarray]:
    """(3, 4) cam_from_world of every view, world frame: station ``k`` at
    ``x = 4 + k * spacing``, 1.6 m high; view ``2k`` looks at the +y facade and ``2k+1`` at
    the -y one, each yawed 25 degrees forward and swaying a little. With ``spec.forward``,
    view ``k`` stands at station ``k`` and looks down the street, a little upwards."""
    rng = np.random.default_rng(spec.seed + 1000)
    poses = []
    if spec.forward:
        for i in range(spec.n_views):
            c = np.array([4.0 + i * spec.spacing, 0.3 * np.sin(0.7 * i), 1.6 + 0.1 * np.sin(1.9 * i)])
            poses.append(look_at(c, c + [10.0, rng.uniform(-0.5, 0.5), 1.0 + rng.uniform(-0.3, 0.3)]))
        return poses
    for i in range(spec.n_views):
        k, side = i // 2, (1.0 if i % 2 == 0 else -1.0)
        c = np.array([4.0 + k * spec.spacing, 0.3 * np.sin(0.7 * k), 1.6 + 0.1 * np.sin(1.9 * k)])
        yaw = np.deg2rad(25.0 + rng.uniform(-5, 5))
        target = c + [6.0 * np.sin(yaw), side * 6.0 * np.cos(yaw), rng.uniform(0.5, 2.0)]
        poses.append(look_at(c, target))
    return poses


def build_scale_project(out_dir, spec: ScaleSpec = ScaleSpec(), *, overwrite: bool = False,
                        progress: bool = True) -> Path:
    """Render ``spec.n_views`` views of a long street and write a COLMAP project.

    Deterministic in ``spec``. Memory stays bounded: only the depth maps of the last
    ``spec.window`` views and the points they can still observe are held, besides the
    pycolmap model itself (about 300 observations per image).

    Returns
    -------
    The project folder (``images/``, ``sparse/0``, ``scale.json``).
    """
    import cv2
    import pycolmap
    from tqdm import tqdm

    out = Path(out_dir)
    done = out / "scale.json"
    if done.exists() and not overwrite:
        # a project written before a field existed has that field's default
        if {**asdict(ScaleSpec()), **json.loads(done.read_text()).get("spec", {})} == asdict(spec):
            return out
        raise FileExistsError(f"{out} holds a scale project of other settings (overwrite=True replaces it)")
    image_dir, sparse_dir = out / "images", out / "sparse" / "0"
    image_dir.mkdir(parents=True, exist_ok=True)
    sparse_dir.mkdir(parents=True, exist_ok=True)

    stations = spec.n_views if spec.forward else spec.n_views // 2 + 1
    length = 8.0 + stations * spec.spacing + (30.0 if spec.forward else 12.0)
    mesh = street_scene(spec.seed, length=length)
    renderer = Renderer(mesh)
    rng = np.random.default_rng(spec.seed)
    W, H = spec.width, spec.height
    f = spec.focal_factor * W
    K = np.array([[f, 0, W / 2.0], [0, f, H / 2.0], [0, 0, 1.0]])
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[f, f, W / 2.0, H / 2.0])
    cam.camera_id = 1
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)

    # active points: (id, xyz, first view) of the points the next views may still observe
    active_ids: deque = deque()
    active_xyz: deque = deque()
    n_obs = 0
    poses = scale_poses(spec)
    for i, T in enumerate(tqdm(poses, desc="render", unit="view", disable=not progress)):
        light = Lighting(exposure=float(rng.uniform(0.95, 1.05)))
        rgb, depth = renderer.render(K, T, W, H, supersample=spec.supersample, lighting=light)
        name = f"view_{i:05d}.jpg"
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
        (image_dir / name).write_bytes(buf.tobytes())

        # new points on the surfaces this view sees
        rows, cols = np.nonzero(depth > 0)
        pick = rng.choice(len(rows), size=min(spec.points_per_view, len(rows)), replace=False)
        r, c = rows[pick], cols[pick]
        z = depth[r, c].astype(np.float64)
        xyz_cam = np.stack([(c + 0.5 - K[0, 2]) / f * z, (r + 0.5 - K[1, 2]) / f * z, z], 1)
        xyz = (xyz_cam - T[:, 3]) @ T[:, :3]
        ids = [rec.add_point3D(p, pycolmap.Track()) for p in xyz]
        active_ids.append(np.asarray(ids, np.int64))
        active_xyz.append(xyz)
        while len(active_ids) > 2 * spec.window + 1:
            active_ids.popleft()
            active_xyz.popleft()

        # observations in this view of every active point it sees
        P = np.concatenate(active_xyz)
        pid = np.concatenate(active_ids)
        Xc = P @ T[:, :3].T + T[:, 3]
        zc = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * Xc[:, 0] / zc + K[0, 2]
            v = f * Xc[:, 1] / zc + K[1, 2]
        inside = (zc > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ui = np.clip(u, 0, W - 1).astype(np.int64)
        vi = np.clip(v, 0, H - 1).astype(np.int64)
        seen = inside & (np.abs(depth[vi, ui] - zc) <= 0.01 * zc)
        xy = np.stack([u[seen], v[seen]], 1) + rng.normal(0.0, spec.noise_px, (int(seen.sum()), 2))
        xy = np.clip(xy, 0.0, [W - 1e-3, H - 1e-3])
        im = pycolmap.Image(name=name, camera_id=1, image_id=i + 1,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(q) for q in xy]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
        for k, p in enumerate(pid[seen]):
            rec.add_observation(int(p), pycolmap.TrackElement(i + 1, k))
        n_obs += int(seen.sum())

    # points seen once are not SfM points
    lonely = [p for p, pt in rec.points3D.items() if pt.track.length() < 2]
    for p in lonely:
        rec.delete_point3D(p)
    rec.update_point_3d_errors()
    rec.write_binary(str(sparse_dir))
    n_obs = sum(pt.track.length() for pt in rec.points3D.values())
    info = {"spec": asdict(spec), "points": rec.num_points3D(), "observations": n_obs,
            "observations_per_image": n_obs / max(spec.n_views, 1), "street_length_m": length}
    done.write_text(json.dumps(info, indent=1))
    logger.info("scale project %s: %d views, %d points, %.0f observations per image", out, spec.n_views,
                info["points"], info["observations_per_image"])
    return out
