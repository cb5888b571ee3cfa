"""Small COLMAP projects with an analytic answer, built with pycolmap for the tests.

``plane_project`` writes a real COLMAP model (cameras, images with observations,
points3D) of a textured plane seen by a few cameras, and the images. The depth of
every pixel is known in closed form: the plane is z_world = plane_z, cameras look
down +z from z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sfm_densify.export import write_bytes
from sfm_densify.imageio import encode_png


@dataclass
class PlaneProject:
    root: Path
    sparse_dir: Path
    image_dir: Path
    plane_z: float
    names: list


def _rotation_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def plane_depth(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int, plane_z: float) -> np.ndarray:
    """Ground-truth camera z of the plane z_world = plane_z at every pixel centre."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_w = rays_cam @ R  # R.T @ ray, per pixel
    center = -R.T @ t
    s = (plane_z - center[2]) / rays_w[..., 2]  # ray parameter; camera z of the hit = s
    return s


def plane_texture(xy: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB of the plane's texture at world (x, y): smooth value noise, the same
    in every view (so that the images are photo-consistent)."""
    from sfm_densify.demo.scenes import solid_noise

    P = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
    a = solid_noise(P, octaves=(2.0, 4.0, 8.0), salt=3, falloff=0.3)
    b = solid_noise(P, octaves=(1.0, 3.0), salt=4)
    g = np.clip((a - 0.5) * 3.0 + 0.5, 0, 1)
    rgb = np.stack([g, 0.6 * g + 0.4 * b, 0.8 * b + 0.2], 1)
    return np.clip(np.round(255 * rgb), 0, 255).astype(np.uint8)


def _render_plane(cam: pycolmap.Camera, T: np.ndarray, width: int, height: int, plane_z: float) -> np.ndarray:
    """The plane z_world = plane_z seen by a (possibly distorted) camera, one ray per pixel centre."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.asarray(cam.cam_from_img(np.stack([u.ravel(), v.ravel()], 1)), dtype=np.float64)
    rays = np.concatenate([rays, np.ones((len(rays), 1))], 1)
    R, t = T[:, :3], T[:, 3]
    center = -R.T @ t
    rw = rays @ R  # world directions
    s = (plane_z - center[2]) / rw[:, 2]
    hit = center + s[:, None] * rw
    return plane_texture(hit[:, :2]).reshape(height, width, 3)


def plane_project(root: Path, *, model: str = "SIMPLE_RADIAL", n_views: int = 4, n_points: int = 400,
                  width: int = 96, height: int = 72, plane_z: float = 5.0, seed: int = 0,
                  text: bool = False, extra_points: tuple = ()) -> PlaneProject:
    """Write a COLMAP project of a textured plane; observations are exact projections.

    The camera model is ``model`` (distorted unless a pinhole model), shared by all views.
    The images show the plane's texture (:func:`plane_texture`) through that camera, so
    they agree with each other as real photographs of the plane would.
    ``extra_points``: ``(xyz, view indices)`` pairs, world points off the plane observed
    (exactly) by those views only, as a mismatch or a reflection would be.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    image_dir = root / "images"
    sparse_dir = root / "sparse" / "0"
    image_dir.mkdir(parents=True, exist_ok=True)
    sparse_dir.mkdir(parents=True, exist_ok=True)
    f = 1.1 * width
    params = {"SIMPLE_PINHOLE": [f, width / 2, height / 2], "PINHOLE": [f, f * 1.01, width / 2, height / 2],
              "SIMPLE_RADIAL": [f, width / 2, height / 2, -0.08],
              "OPENCV": [f, f, width / 2, height / 2, -0.08, 0.01, 0.001, -0.001]}[model]
    cam = pycolmap.Camera(model=model, width=width, height=height, params=params)
    cam.camera_id = 1
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    poses = []
    for i in range(n_views):
        R = _rotation_y(-6 + 12 * i / max(n_views - 1, 1))
        c = np.array([-0.6 + 1.2 * i / max(n_views - 1, 1), 0.1 * i, 0.0])
        t = -R @ c
        poses.append(np.hstack([R, t[:, None]]))
    # points on the plane, spread over the region the cameras see
    X = np.stack([rng.uniform(-2.3, 2.3, n_points), rng.uniform(-1.7, 1.7, n_points),
                  np.full(n_points, plane_z)], 1)
    seen_by = [None] * n_points + [set(v) for _, v in extra_points]
    if extra_points:
        X = np.concatenate([X, np.array([x for x, _ in extra_points], dtype=np.float64)])
    pids = [rec.add_point3D(X[j], pycolmap.Track()) for j in range(len(X))]
    names = []
    for i, T in enumerate(poses):
        Xc = X @ T[:, :3].T + T[:, 3]
        xy = cam.img_from_cam(Xc)
        inside = np.all(np.isfinite(xy), 1) & (xy[:, 0] > 0) & (xy[:, 0] < width) & (xy[:, 1] > 0) & (xy[:, 1] < height)
        inside &= np.array([s is None or i in s for s in seen_by])
        name = f"view_{i:02d}.png"
        names.append(name)
        im = pycolmap.Image(name=name, camera_id=1, image_id=i + 1,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(xy[j]) for j in np.nonzero(inside)[0]]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3]))
        for k, j in enumerate(np.nonzero(inside)[0]):
            rec.add_observation(pids[j], pycolmap.TrackElement(i + 1, k))
        write_bytes(image_dir / name, encode_png(_render_plane(cam, T, width, height, plane_z)))
    rec.update_point_3d_errors()
    if text:
        rec.write_text(str(sparse_dir))
    else:
        rec.write_binary(str(sparse_dir))
    return PlaneProject(root=root, sparse_dir=sparse_dir, image_dir=image_dir, plane_z=plane_z, names=names)
