"""Embedded example: a procedural, textured scene rendered offline, then a real SfM.

The scene is a room (floor and four walls) holding boxes, spheres, a cylinder and a
free-standing panel, all carrying a solid (3D) procedural noise texture so that SIFT
finds many features that are stable across views. It is rendered with Open3D ray
casting from a ring (``"standard"``) or an arc (``"tiny"``) of pinhole cameras to RGB
images and ground-truth z-depth, and pycolmap runs SIFT extraction, exhaustive
matching and incremental mapping on the images with the (known, fixed) PINHOLE
intrinsics, so the SfM model's views have exactly the ground-truth pixel grid.

Frames and units
----------------
* World / GT frame: z up, units are metres ("GT units"). The SfM model has its own,
  arbitrary similarity frame ("SfM units"); :mod:`sfm_densify.demo.evaluate` fits a Sim3
  between the two from the camera centres.
* Cameras follow COLMAP: x right, y down, z forward; ``cam_from_world`` is a 3x4
  ``[R | t]`` with ``X_cam = R @ X_world + t``; pixel ``(col, row)`` has its centre at
  continuous image coordinates ``(col + 0.5, row + 0.5)``.
* Depth is z-depth (distance along the optical axis), float32, 0 = no surface.

Layout written by :func:`build_example`::

    OUT/images/<name>.png       rendered RGB images
    OUT/sparse/0/               COLMAP binary model (cameras.bin, images.bin, points3D.bin)
    OUT/gt/<name>.npy           GT z-depth, float32 (H, W), metres, 0 = miss
    OUT/gt/cameras.json         per image: K (3x3), cam_from_world (3x4, GT frame), size
    OUT/gt/mesh.ply             GT mesh (GT frame, metres, vertex colours)
    OUT/database.db             the COLMAP feature database (kept for inspection)
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .scenes import Renderer, look_at, make_scene, procedural_scene, room_scene

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)

__all__ = ["ExampleScene", "SCENES", "SceneSpec", "build_example", "camera_poses", "intrinsics", "run_example",
           "view_lighting", "EVAL_SEEDS", "TRAIN_SEED_MIN"]


# --------------------------------------------------------------------------- scene sizes


@dataclass(frozen=True)
class SceneSpec:
    """Rendering and capture settings of an example scene.

    Attributes
    ----------
    n_views : number of rendered images.
    width, height : image size in pixels.
    kind : the scene kind (:data:`sfm_densify.demo.scenes.SCENE_KINDS`).
    path : camera layout: "ring" (an arc or full ring around the z axis, looking inwards)
        or "street" (forward along +x, looking down the street).
    focal_factor : focal length in pixels divided by ``width`` (fx = fy).
    arc_deg : angular span of the camera positions around the scene centre, degrees
        (360 = full ring, the views are then evenly spaced without a duplicate).
    radius : distance of the cameras from the scene's vertical axis, metres.
    height_m : mean camera height above the floor, metres.
    supersample : RGB anti-aliasing, rays per pixel along each axis.
    min_registered_fraction : SfM must register at least this share of the images.
    light_jitter : per-view random change of the light: exposure gain uniform in
        1 +- this, light direction turned by up to 30 degrees x this (0 = the same light
        for every view).
    target_height : height of the points the ring cameras look at, metres (a range).
    """

    n_views: int
    width: int
    height: int
    focal_factor: float = 0.85
    arc_deg: float = 360.0
    radius: float = 3.2
    height_m: float = 1.5
    supersample: int = 2
    min_registered_fraction: float = 0.8
    kind: str = "room"
    path: str = "ring"
    light_jitter: float = 0.0
    target_height: tuple = (0.5, 0.8)
    street_length: float = 14.0


#: The example's scenes: ``standard`` (the textured room, 24 views of 640x480 on a full
#: ring) and ``tiny`` (8 views of 320x240 on a 70 degree arc, for quick checks and tests);
#: and the benchmark kinds, each 24 views of 640x480 with the light and exposure changed
#: a little per view: ``weak_room`` (plain walls, low-contrast floor tiles), ``object``
#: (an object group on a ground plane, far wall, full ring) and ``street`` (facades,
#: parked cars, posts and trees, sky; forward motion).
#: Seeds: evaluation scenes use 0-99; training data for a learned refiner uses seeds of
#: 1000 and up, so that no evaluation scene is ever trained on.
SCENES: dict[str, SceneSpec] = {
    "standard": SceneSpec(n_views=24, width=640, height=480, arc_deg=360.0),
    "tiny": SceneSpec(n_views=8, width=320, height=240, arc_deg=70.0, radius=3.0),
    "weak_room": SceneSpec(n_views=24, width=640, height=480, kind="weak_room", light_jitter=0.15),
    "object": SceneSpec(n_views=24, width=640, height=480, kind="object", radius=3.5, height_m=1.6,
                        light_jitter=0.15, target_height=(0.4, 0.6)),
    "street": SceneSpec(n_views=24, width=640, height=480, kind="street", path="street", height_m=1.6,
                        light_jitter=0.15, min_registered_fraction=0.7),
}
EVAL_SEEDS = range(0, 100)
TRAIN_SEED_MIN = 1000
#: Half the side of the example room, metres (its floor is [-ROOM_HALF, ROOM_HALF]^2).
ROOM_HALF = 4.5


def _spec(scene: "SceneSpec | str") -> SceneSpec:
    if isinstance(scene, SceneSpec):
        return scene
    if scene not in SCENES:
        raise ValueError(f"unknown example scene {scene!r}; choose one of {sorted(SCENES)}")
    return SCENES[scene]


# --------------------------------------------------------------------------- cameras


def intrinsics(scene: SceneSpec | str) -> np.ndarray:
    """(3, 3) pinhole K of a scene spec (pixels; principal point at the image centre)."""
    p = _spec(scene)
    f = p.focal_factor * p.width
    return np.array([[f, 0, p.width / 2.0], [0, f, p.height / 2.0], [0, 0, 1.0]])


def camera_poses(scene: SceneSpec | str, seed: int = 0) -> list[np.ndarray]:
    """Cam_from_world (3, 4) poses of a scene spec, GT frame, deterministic in ``seed``.

    "ring": cameras lie on an arc of radius ``radius`` around the z axis, with a small
    height wobble (so the centres are not coplanar), looking at points near the axis.
    "street": cameras walk along +x at about 1.6 m, swaying sideways, looking down the
    street with a little yaw.
    """
    p = _spec(scene)
    rng = np.random.default_rng(seed + 1000)
    n = p.n_views
    if p.path == "street":
        poses = []
        for k in range(n):
            x = p.street_length * k / max(n - 1, 1)
            c = np.array([x, 0.6 * np.sin(0.9 * k), p.height_m + 0.1 * np.sin(2.3 * k)])
            yaw = np.deg2rad(rng.uniform(-12, 12))
            target = c + [6.0 * np.cos(yaw), 6.0 * np.sin(yaw), rng.uniform(0.0, 0.8)]
            poses.append(look_at(c, target))
        return poses
    if p.arc_deg >= 360.0:
        ang = np.deg2rad(np.arange(n) * 360.0 / n)
    else:
        ang = np.deg2rad(np.linspace(-p.arc_deg / 2, p.arc_deg / 2, n)) - np.pi / 2
    poses = []
    for k, t in enumerate(ang):
        c = np.array([p.radius * np.cos(t), p.radius * np.sin(t),
                      p.height_m + 0.2 * np.sin(2.7 * k + 0.3)])
        target = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(*p.target_height)])
        poses.append(look_at(c, target))
    return poses


def view_lighting(scene: SceneSpec | str, seed: int) -> list:
    """Per-view :class:`~sfm_densify.demo.scenes.Lighting`, deterministic in ``seed``."""
    from .scenes import LIGHT, Lighting

    p = _spec(scene)
    if p.light_jitter <= 0:
        return [Lighting() for _ in range(p.n_views)]
    rng = np.random.default_rng(seed + 2000)
    out = []
    for _ in range(p.n_views):
        d = np.asarray(LIGHT) / np.linalg.norm(LIGHT) + rng.normal(0, 0.5 * p.light_jitter, 3)
        out.append(Lighting(direction=tuple(d / np.linalg.norm(d)),
                            exposure=float(rng.uniform(1 - p.light_jitter, 1 + p.light_jitter))))
    return out


# --------------------------------------------------------------------------- the example


@dataclass
class ExampleScene:
    """Paths of a built example, with helpers to load its ground truth.

    Attributes
    ----------
    root : the example folder. sparse_dir : ``root/sparse/0`` (COLMAP binary model,
    SfM frame and units). image_dir : ``root/images``. gt_dir : ``root/gt``.
    gt_mesh : ``root/gt/mesh.ply`` (GT frame, metres).
    """

    root: Path
    sparse_dir: Path
    image_dir: Path
    gt_dir: Path
    gt_mesh: Path
    scene: str = "standard"
    seed: int = 0
    stats: dict = field(default_factory=dict)
    room_half: float = ROOM_HALF
    part_names: tuple = ("ground", "walls", "objects")

    @classmethod
    def at(cls, root) -> "ExampleScene":
        """The example in ``root`` (raises FileNotFoundError if it is incomplete)."""
        root = Path(root)
        sc = cls(root=root, sparse_dir=root / "sparse" / "0", image_dir=root / "images",
                 gt_dir=root / "gt", gt_mesh=root / "gt" / "mesh.ply")
        missing = [p for p in (sc.sparse_dir / "images.bin", sc.gt_dir / "cameras.json",
                               sc.gt_mesh, sc.image_dir) if not p.exists()]
        if missing:
            raise FileNotFoundError(f"{root} is not a complete example: missing {missing[0]}")
        meta = json.loads((sc.gt_dir / "cameras.json").read_text())
        sc.scene, sc.seed = meta.get("scene", "standard"), meta.get("seed", 0)
        sc.stats = meta.get("stats", {})
        sc.room_half = float(meta.get("room_half", ROOM_HALF))
        sc.part_names = tuple(meta.get("part_names", sc.part_names))
        return sc

    def face_parts(self):
        """(F,) int8 part label of each GT mesh triangle (index into ``part_names``), or None."""
        p = self.gt_dir / "face_parts.npy"
        return np.load(p) if p.exists() else None

    def gt_cameras(self) -> dict[str, dict]:
        """Per image name: ``K`` (3, 3), ``cam_from_world`` (3, 4, GT frame), ``width``, ``height``."""
        meta = json.loads((self.gt_dir / "cameras.json").read_text())
        return {name: dict(K=np.array(v["K"]), cam_from_world=np.array(v["cam_from_world"]),
                           width=int(v["width"]), height=int(v["height"]))
                for name, v in meta["images"].items()}

    def image_names(self) -> list[str]:
        return sorted(self.gt_cameras())

    def gt_depth(self, name: str) -> np.ndarray:
        """(H, W) float32 GT z-depth of image ``name``, metres, 0 = miss."""
        return np.load(self.gt_dir / f"{name}.npy")

    def load_mesh(self):
        """The GT mesh as an open3d.geometry.TriangleMesh (GT frame, metres)."""
        import open3d as o3d

        return o3d.io.read_triangle_mesh(str(self.gt_mesh))

    def load_reconstruction(self):
        import pycolmap

        return pycolmap.Reconstruction(str(self.sparse_dir))


def _run_sfm(db: Path, image_dir: Path, names: list[str], K: np.ndarray, out: Path,
             num_threads: int, seed: int) -> "pycolmap.Reconstruction":
    """SIFT + exhaustive matching + incremental mapping with fixed PINHOLE intrinsics."""
    import pycolmap

    # COLMAP's own log is very chatty; keep it to warnings unless we log at DEBUG
    old_level = pycolmap.logging.minloglevel
    if not logger.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 1
    try:
        return _run_sfm_quiet(db, image_dir, names, K, out, num_threads, seed)
    finally:
        pycolmap.logging.minloglevel = old_level


def _run_sfm_quiet(db, image_dir, names, K, out, num_threads, seed):
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{x:.10g}" for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extract = pycolmap.FeatureExtractionOptions()
    extract.num_threads = num_threads
    extract.use_gpu = False
    extract.sift.max_num_features = 4096
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extract,
                              device=pycolmap.Device.cpu)
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = num_threads
    match.use_gpu = False
    pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.random_seed = seed
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.multiple_models = False
    recs = pycolmap.incremental_mapping(db, image_dir, out, options=opts)
    if not recs:
        raise RuntimeError(f"SfM failed: incremental mapping reconstructed nothing from {len(names)} "
                           f"images in {image_dir} (too few matches?)")
    return max(recs.values(), key=lambda r: r.num_reg_images())


def build_example(out_dir, *, scene: str = "standard", seed: int = 0, overwrite: bool = False,
                  num_threads: int = 2) -> ExampleScene:
    """Render the procedural scene and run a real pycolmap SfM on the images.

    Parameters
    ----------
    out_dir : folder to write (see the module docstring for the layout). An existing
        complete example with the same scene and seed is reused unless ``overwrite``.
    scene : a name of :data:`SCENES`: ``"standard"`` (24 views, 640x480, full ring),
        ``"tiny"`` (8 views, 320x240, 70 degree arc), or a benchmark kind.
    seed : scene layout and camera jitter; the images are a deterministic function of
        (scene, seed).
    num_threads : threads for feature extraction, matching and mapping.

    Returns
    -------
    ExampleScene

    Raises
    ------
    RuntimeError if SfM registers fewer than ``min_registered_fraction`` of the
    images (the message names the counts and the folder).
    """
    p = _spec(scene)
    root = Path(out_dir)
    if root.exists() and not overwrite:
        try:
            sc = ExampleScene.at(root)
            if sc.scene == scene and sc.seed == seed:
                logger.info("reusing the example in %s", root)
                return sc
            raise FileExistsError(f"{root} holds an example with scene={sc.scene!r}, seed={sc.seed}; "
                                  "pass overwrite=True to rebuild it")
        except FileNotFoundError:
            pass  # incomplete: rebuild below
    t0 = time.perf_counter()
    for sub in ("images", "sparse", "gt", "database.db", "_mapper"):
        q = root / sub
        if q.is_dir():
            shutil.rmtree(q)
        elif q.exists():
            q.unlink()
    image_dir, gt_dir = root / "images", root / "gt"
    image_dir.mkdir(parents=True)
    gt_dir.mkdir(parents=True)

    import open3d as o3d

    from ..imageio import encode_png

    if p.kind == "room":
        # the example room renders from its Open3D mesh, as it always has
        mesh = procedural_scene(seed, room_half=ROOM_HALF)
        scene_mesh = room_scene(seed, room_half=ROOM_HALF)
        renderer = Renderer(mesh)
    else:
        scene_mesh = make_scene(p.kind, seed)
        mesh = scene_mesh.to_open3d()
        renderer = Renderer(scene_mesh)
    K = intrinsics(p)
    poses = camera_poses(p, seed)
    lights = view_lighting(p, seed)
    meta = dict(scene=scene, kind=p.kind, seed=seed, room_half=ROOM_HALF, units="metres (GT frame, z up)",
                depth="z-depth float32, 0 = miss", part_names=list(scene_mesh.part_names), images={})
    np.save(gt_dir / "face_parts.npy", scene_mesh.parts)
    names = []
    for k, P in enumerate(poses):
        name = f"view_{k:03d}.png"
        rgb, depth = renderer.render(K, P, p.width, p.height, supersample=p.supersample, lighting=lights[k])
        # our own PNG encoder: cv2.imwrite of a PNG can abort once pycolmap is imported
        (image_dir / name).write_bytes(encode_png(rgb))
        np.save(gt_dir / f"{name}.npy", depth)
        meta["images"][name] = dict(K=K.tolist(), cam_from_world=P.tolist(),
                                    width=p.width, height=p.height)
        names.append(name)
    o3d.io.write_triangle_mesh(str(gt_dir / "mesh.ply"), mesh)
    t_render = time.perf_counter() - t0
    logger.info("rendered %d views of %dx%d in %.1f s", len(names), p.width, p.height, t_render)

    db = root / "database.db"
    mapper_dir = root / "_mapper"
    mapper_dir.mkdir()
    rec = _run_sfm(db, image_dir, names, K, mapper_dir, num_threads, seed)
    n_reg = rec.num_reg_images()
    need = int(np.ceil(p.min_registered_fraction * len(names)))
    if n_reg < need:
        raise RuntimeError(f"SfM registered only {n_reg} of {len(names)} rendered images in {image_dir} "
                           f"(need {need}); the example scene is not reconstructible with these settings")
    sparse_dir = root / "sparse" / "0"
    sparse_dir.mkdir(parents=True)
    rec.write_binary(str(sparse_dir))
    shutil.rmtree(mapper_dir)
    t_total = time.perf_counter() - t0
    meta["stats"] = dict(registered=n_reg, images=len(names), points3D=rec.num_points3D(),
                         mean_track_length=float(rec.compute_mean_track_length()),
                         mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
                         render_s=round(t_render, 2), total_s=round(t_total, 2))
    # cameras.json last: its presence marks a complete example
    tmp = gt_dir / "cameras.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(gt_dir / "cameras.json")
    logger.info("example in %s: %s", root, meta["stats"])
    return ExampleScene(root=root, sparse_dir=sparse_dir, image_dir=image_dir, gt_dir=gt_dir,
                        gt_mesh=gt_dir / "mesh.ply", scene=scene, seed=seed, stats=meta["stats"],
                        part_names=tuple(scene_mesh.part_names))


def run_example(out_dir, *, scene: str = "standard", seed: int = 0, evaluate: bool = True,
                config=None, overwrite: bool = False, progress: bool = True, **options):
    """Build the example in ``out_dir`` (reused if present) and densify it.

    The densified output goes to ``out_dir/dense``. ``config`` / ``options`` are those of
    :func:`sfm_densify.densify`. Returns ``(scene, result, metrics)`` where ``metrics`` is
    :func:`sfm_densify.demo.evaluate.evaluate_output`'s dict (or None if ``evaluate`` is
    False); it is also written to ``out_dir/dense/evaluation.json``.
    """
    from .. import densify

    built = build_example(out_dir, scene=scene, seed=seed)
    result = densify(built.sparse_dir, built.image_dir, Path(out_dir) / "dense", config=config,
                     overwrite=overwrite, progress=progress, **options)
    metrics = None
    if evaluate:
        from .evaluate import evaluate_output

        metrics = evaluate_output(built, Path(result.out_dir))
        (Path(result.out_dir) / "evaluation.json").write_text(json.dumps(metrics, indent=1))
        if result.report.get("fusion", {}).get("fused_points"):
            write_error_preview(built, result)
    return built, result, metrics


def write_error_preview(built: "ExampleScene", result) -> Path:
    """``OUT/preview.jpg`` with a fourth column: |depth - ground truth| / ground truth
    (0-10%, black where either has no depth), the ground truth brought to the output's
    units through the Sim3 of the evaluation."""
    from ..preview import write_preview
    from .evaluate import Evaluator

    gts = Evaluator(built).gt_depths_sfm_units()
    scale = float(result.report.get("scale", 1.0) or 1.0)

    def rel_error_of(name: str) -> np.ndarray:
        d = np.load(result.depth_path(name)).astype(np.float64)
        g = gts[name].astype(np.float64) * scale
        err = np.full(d.shape, np.nan)
        ok = (d > 0) & (g > 0)
        err[ok] = np.abs(d[ok] - g[ok]) / g[ok]
        return err

    return write_preview(result.out_dir, built.image_dir, rel_error_of=rel_error_of)
