"""Evaluation of a densify output against the embedded example's ground truth.

Protocol (issue 2, "Must show"):

* **Frame alignment**: a Sim3 ``X_gt = s * R @ X_sfm + t`` fitted (Umeyama) from the
  SfM camera centres to the ground-truth ones. Depth in SfM units times ``s`` is depth
  in GT units (metres); points map through the whole Sim3.
* **Depth**: per view, REL and delta1 over pixels where both ground truth and
  prediction exist, coverage = share of ground-truth pixels that got a prediction
  (:func:`sfm_densify.metrics.depth_metrics`); the table reports the mean over views.
* **Reconstruction**: precision / recall / F-score (:func:`sfm_densify.metrics.fscore`)
  of a point set mapped into the GT frame against points sampled densely (uniformly
  by area) on the GT mesh and kept where at least one GT view sees them (the part of
  the surface that can be reconstructed at all), at 1% and 2% of the diagonal of the
  bounding box of that visible GT surface.

Rows: the pipeline's ``OUT/fused.ply`` and depth maps; the SfM points alone (their
3D points, and per view the sparse depth of its own observations); and a baseline of
plain linear interpolation of each view's sparse depth (Delaunay, no extrapolation),
fused with the same TSDF settings as the pipeline.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from .metrics import depth_metrics, fscores, umeyama_sim3

logger = logging.getLogger(__name__)

#: F-score thresholds as fractions of the GT bounding-box diagonal.
THRESHOLDS = (0.01, 0.02)


# --------------------------------------------------------------------------- frames


@dataclass
class Sim3:
    """``X_gt = scale * R @ X_sfm + t``; ``rms`` = camera-centre residual (GT units)."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    rms: float = float("nan")
    n: int = 0

    def apply(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) SfM-frame points -> (N, 3) GT-frame points."""
        X = np.asarray(X, np.float64).reshape(-1, 3)
        return self.scale * X @ self.R.T + self.t

    def todict(self) -> dict:
        return dict(scale=self.scale, R=self.R.tolist(), t=self.t.tolist(), rms=self.rms, n=self.n)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) centre of a (3, 4) world->camera pose, in the world frame."""
    P = np.asarray(cam_from_world, np.float64)
    return -P[:, :3].T @ P[:, 3]


def fit_sim3(sfm_poses: dict[str, np.ndarray], gt_poses: dict[str, np.ndarray]) -> Sim3:
    """Sim3 from SfM camera centres to GT camera centres over the images both have.

    Parameters
    ----------
    sfm_poses, gt_poses : image name -> (3, 4) cam_from_world (SfM / GT frame).
    """
    names = sorted(set(sfm_poses) & set(gt_poses))
    if len(names) < 3:
        raise ValueError(f"need >= 3 images with both SfM and GT poses to fit a Sim3, got {len(names)}")
    A = np.array([camera_center(sfm_poses[n]) for n in names])
    B = np.array([camera_center(gt_poses[n]) for n in names])
    s, R, t = umeyama_sim3(A, B)
    rms = float(np.sqrt(np.mean(np.sum((s * A @ R.T + t - B) ** 2, 1))))
    return Sim3(s, R, t, rms, len(names))


def backproject(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points of the valid pixels of a z-depth map.

    Parameters
    ----------
    depth : (H, W) z-depth, 0 / non-finite = none, in the pose's units.
    K : (3, 3) pinhole intrinsics (COLMAP pixel convention, centres at +0.5).
    cam_from_world : (3, 4) world->camera.

    Returns
    -------
    (N, 3) float64 world-frame points.
    """
    depth = np.asarray(depth, np.float64)
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[rows, cols]
    xc = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0] * z, (rows + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    P = np.asarray(cam_from_world, np.float64)
    return (xc - P[:, 3]) @ P[:, :3]


# --------------------------------------------------------------------------- ground truth


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, spacing: float,
                seed: int = 0) -> np.ndarray:
    """Points sampled uniformly by area on a triangle mesh, about one per ``spacing**2``.

    Parameters
    ----------
    vertices : (V, 3); triangles : (F, 3) int; spacing : mean point spacing (same units).

    Returns
    -------
    (N, 3) float64 points, deterministic in ``seed``.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(triangles, np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(np.ceil(area.sum() / spacing**2))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])


def visible_mask(points: np.ndarray, cameras: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 rel_tol: float = 0.01, abs_tol: float = 0.0) -> np.ndarray:
    """Which points a set of depth cameras sees (inside the image, not occluded).

    Parameters
    ----------
    points : (N, 3) world frame.
    cameras : iterable of ``(K (3, 3), cam_from_world (3, 4), depth (H, W))`` with
        z-depth in the points' units (0 = miss).
    rel_tol, abs_tol : a point is seen when ``|z - depth[pixel]| <= rel_tol * z + abs_tol``.

    Returns
    -------
    (N,) bool.
    """
    pts = np.asarray(points, np.float64)
    seen = np.zeros(len(pts), bool)
    for K, P, depth in cameras:
        H, W = depth.shape
        xc = pts @ P[:, :3].T + P[:, 3]
        z = xc[:, 2]
        front = z > 1e-9
        u = np.full(len(pts), -1.0)
        v = np.full(len(pts), -1.0)
        u[front] = K[0, 0] * xc[front, 0] / z[front] + K[0, 2]
        v[front] = K[1, 1] * xc[front, 1] / z[front] + K[1, 2]
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.nonzero(inside)[0]
        d = depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]
        ok = (d > 0) & (np.abs(z[idx] - d) <= rel_tol * z[idx] + abs_tol)
        seen[idx[ok]] = True
    return seen


@dataclass
class GroundTruth:
    """GT points for the reconstruction metrics (GT frame, metres)."""

    points: np.ndarray  # (N, 3) visible mesh samples
    diagonal: float  # of the bounding box of ``points``
    mesh_diagonal: float  # of the whole GT mesh's bounding box
    spacing: float
    _tree: object = None

    def tree(self):
        """cKDTree of ``points`` (built on first use)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        return self._tree


def ground_truth_points(scene, spacing: Optional[float] = None, seed: int = 0) -> GroundTruth:
    """Dense GT surface samples that the example's views see.

    Parameters
    ----------
    scene : :class:`sfm_densify.example.ExampleScene`.
    spacing : sample spacing in metres; default 1/5 of 1% of the GT mesh's
        bounding-box diagonal (so well below the tightest F-score threshold).
    """
    mesh = scene.load_mesh()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    mesh_diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    spacing = mesh_diag * 0.002 if spacing is None else float(spacing)
    pts = sample_mesh(V, F, spacing, seed)
    cams = scene.gt_cameras()
    seen = visible_mask(pts, ((c["K"], c["cam_from_world"], scene.gt_depth(n)) for n, c in cams.items()),
                        rel_tol=0.005, abs_tol=2 * spacing)
    pts = pts[seen]
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    logger.info("GT: %d visible surface samples at %.4f m, diagonal %.3f m (mesh %.3f m)",
                len(pts), spacing, diag, mesh_diag)
    return GroundTruth(pts, diag, mesh_diag, spacing)


# --------------------------------------------------------------------------- baselines


def linear_interpolation(uv: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """Piecewise-linear interpolation of sparse depth over the pixel grid (no extrapolation).

    Parameters
    ----------
    uv : (N, 2) sub-pixel positions of the sparse points (COLMAP convention).
    z : (N,) their depths (any units).
    height, width : output size.

    Returns
    -------
    (H, W) float32, evaluated at pixel centres inside the points' convex hull, 0 outside.
    """
    from .priors import planar_interpolation

    vals = planar_interpolation(np.asarray(uv, np.float64), np.asarray(z, np.float64), height, width)
    ok = np.isfinite(vals) & (vals > 0)
    out = np.zeros((height, width), np.float32)
    out[ok] = vals[ok]
    return out


def _sfm_views(sparse_dir):
    from .scene import iter_views, read_reconstruction

    rec = read_reconstruction(sparse_dir)
    views = [v for v, _, _ in iter_views(rec) if v is not None]
    return rec, views


def sparse_and_linear_depths(sparse_dir) -> tuple[dict, dict, list]:
    """Per view: the sparse depth of its own SfM observations and its linear interpolation.

    Returns
    -------
    sparse : name -> (H, W) float32 SfM units; linear : name -> (H, W) float32 SfM units;
    views : the :class:`sfm_densify.scene.View` list (SfM frame).
    """
    from .sparse import sparse_depth_for_view

    rec, views = _sfm_views(sparse_dir)
    sparse, linear = {}, {}
    for v in views:
        sd = sparse_depth_for_view(rec, v)
        sparse[v.name] = sd.depth
        linear[v.name] = linear_interpolation(sd.uv, sd.z, v.height, v.width)
    return sparse, linear, views


def tsdf_from_depths(depths: dict[str, np.ndarray], views: list, sparse_dir, *,
                     voxel_size: Optional[float] = None, device: str = "cpu"):
    """TSDF-fuse depth maps with the pipeline's settings (:mod:`sfm_densify.fusion`).

    Parameters
    ----------
    depths : image name -> (H, W) float32 z-depth, SfM units, 0 = none.
    views : :class:`sfm_densify.scene.View` list (their K and cam_from_world, SfM frame).
    sparse_dir : the model (its depth statistics pick voxel, truncation and depth_max
        exactly as :func:`sfm_densify.densify` does).

    Returns
    -------
    :class:`sfm_densify.fusion.TSDFFusion` (SfM frame); extract with ``.mesh(wt)``.
    """
    from .fusion import TSDFFusion, fusion_params_from_stats
    from .scene import read_reconstruction, scene_depth_statistics

    stats = scene_depth_statistics(read_reconstruction(sparse_dir))
    params = fusion_params_from_stats(stats, voxel_size=voxel_size)
    tsdf = TSDFFusion(params, device=device)
    for v in views:
        d = depths.get(v.name)
        if d is None or not np.any(d > 0):
            continue
        tsdf.integrate(d, None, v.K, v.cam_from_world)
    return tsdf


def extract_points(tsdf, weight_threshold: float) -> np.ndarray:
    """(N, 3) surface points (marching-cubes vertices, as the pipeline's ``fused.ply``).

    Open3D keeps voxels whose accumulated weight is strictly *above* the threshold:
    with one unit of weight per view, 0.5 keeps surfaces seen by >= 1 view, 1 by >= 2,
    2 by >= 3.
    """
    return np.asarray(tsdf.mesh(weight_threshold=float(weight_threshold)).vertices, np.float64)


def fuse_depths(depths: dict[str, np.ndarray], views: list, sparse_dir,
                weight_thresholds: Iterable[float], **kw) -> dict[float, np.ndarray]:
    """:func:`tsdf_from_depths` then :func:`extract_points` at each threshold (SfM frame)."""
    tsdf = tsdf_from_depths(depths, views, sparse_dir, **kw)
    return {float(wt): extract_points(tsdf, wt) for wt in weight_thresholds}


def run_options(out_dir) -> dict:
    """The densify options a finished output folder was made with (to fuse other depths alike).

    Depth options come from ``OUT/run.json``'s signature, fusion options from
    ``OUT/report.json`` (``totals.fusion``). Lengths stay in the run's units.
    """
    import json

    out_dir = Path(out_dir)
    sig = dict(json.loads((out_dir / "run.json").read_text())["signature"])
    sig.pop("sparse_dir", None)
    sig.pop("image_dir", None)
    fusion = json.loads((out_dir / "report.json").read_text()).get("totals", {}).get("fusion", {})
    for k in ("voxel_size", "depth_max", "weight_threshold", "consistency_views", "min_support",
              "consistency_tol"):
        if k in fusion:
            sig[k] = fusion[k]
    return sig


def fuse_with_pipeline(depths: dict[str, np.ndarray], template_out, work_dir, sparse_dir, image_dir,
                       **options) -> Path:
    """Fuse arbitrary per-view depth maps exactly as :func:`sfm_densify.densify` fuses its own.

    A copy of a finished run (``template_out``) gets its ``depth/<name>.npy`` replaced by
    ``depths`` and is resumed: densify reuses every finished view and runs only its
    fusion (multi-view consistency filter, TSDF, extraction) on them. Whatever the
    pipeline's fusion does, the baseline gets the same.

    Parameters
    ----------
    depths : image name -> (H, W) float32 z-depth in the run's units, 0 = none; one
        for every view the template has.
    template_out : a finished densify output of the same ``sparse_dir`` / ``image_dir``.
    work_dir : folder to (re)create for the copy; its ``fused.ply`` is the result.
    **options : densify options; default :func:`run_options` of the template (the
        depth options must match the template's for the resume to be accepted).

    Returns
    -------
    ``work_dir``.
    """
    import shutil

    from . import densify

    template_out, work_dir = Path(template_out), Path(work_dir)
    opts = run_options(template_out)
    opts.update(options)
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    for f in ("run.json", "report.json"):
        shutil.copy2(template_out / f, work_dir / f)
    src = template_out / "depth"
    for npy in src.rglob("*.npy"):
        name = npy.relative_to(src).as_posix()[: -len(".npy")]
        if name not in depths:
            raise KeyError(f"no depth given for view {name} (of {template_out})")
        dst = work_dir / "depth" / f"{name}.npy"
        dst.parent.mkdir(parents=True, exist_ok=True)
        np.save(dst, np.asarray(depths[name], np.float32))
    for f in src.rglob("*.json"):  # e.g. the PNG scale
        dst = work_dir / "depth" / f.relative_to(src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
    densify(sparse_dir, image_dir, work_dir, progress=False, **opts)
    return work_dir


# --------------------------------------------------------------------------- metrics


def reconstruction_scores(points_gt: np.ndarray, gt: GroundTruth,
                          fractions: Iterable[float] = THRESHOLDS) -> dict:
    """Precision / recall / F at each fraction of the GT diagonal.

    :func:`sfm_densify.metrics.fscores` (a point is correct when its distance to the
    other set is below the threshold) with the KD-tree of the GT samples that is built
    once per :class:`GroundTruth`.

    Parameters
    ----------
    points_gt : (N, 3) points already in the GT frame (metres).

    Returns
    -------
    dict ``{"n_points": N, "1%": {"threshold_m", "precision", "recall", "fscore"}, ...}``.
    """
    pts = np.asarray(points_gt, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    fractions = list(fractions)
    scores = fscores(pts, gt.points, [f * gt.diagonal for f in fractions], gt_tree=gt.tree())
    out = {"n_points": int(len(pts))}
    for f, sc in zip(fractions, scores):
        out[f"{100 * f:g}%"] = dict(threshold_m=sc.threshold, precision=sc.precision,
                                    recall=sc.recall, fscore=sc.fscore)
    return out


def surface_parts(points_gt: np.ndarray, room_half: float = 4.5, tol: float = 0.01) -> np.ndarray:
    """Label GT points of the example's room: 0 = floor, 1 = walls, 2 = objects.

    Parameters
    ----------
    points_gt : (N, 3) GT frame, metres; ``room_half`` as in
        :func:`sfm_densify.example.procedural_scene`; ``tol`` metres.
    """
    P = np.asarray(points_gt, np.float64)
    lab = np.full(len(P), 2, np.int64)
    lab[np.max(np.abs(P[:, :2]), axis=1) > room_half - tol] = 1
    lab[P[:, 2] < tol] = 0
    return lab


PART_NAMES = ("floor", "walls", "objects")


def recall_by_part(points_gt: np.ndarray, gt: GroundTruth, fraction: float = 0.02) -> dict:
    """Recall at ``fraction`` of the GT diagonal on each part (floor / walls / objects)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points_gt, np.float64).reshape(-1, 3)
    lab = surface_parts(gt.points)
    if len(pts) == 0:
        return {n: 0.0 for n in PART_NAMES}
    d = cKDTree(pts).query(gt.points, workers=-1)[0] < fraction * gt.diagonal
    return {n: float(d[lab == k].mean()) if np.any(lab == k) else float("nan")
            for k, n in enumerate(PART_NAMES)}


def depth_scores(depths: dict[str, np.ndarray], scene, sim3: Sim3,
                 masks: Optional[dict[str, np.ndarray]] = None) -> dict:
    """Per-view and mean depth metrics of SfM-unit depth maps against GT.

    Parameters
    ----------
    depths : image name -> (H, W) z-depth in SfM units (0 = none), on the GT pixel grid.
    sim3 : SfM -> GT similarity; depths are multiplied by ``sim3.scale``.
    masks : optional image name -> (H, W) bool; predictions outside are ignored (to
        compare two methods on the pixels both predict).

    Returns
    -------
    dict with ``per_view`` (name -> :func:`depth_metrics`) and mean ``rel``, ``delta1``,
    ``coverage`` over the views that have GT (a view without any prediction counts
    coverage 0 and is left out of REL / delta1).
    """
    per_view = {}
    for name in scene.image_names():
        gt = scene.gt_depth(name)
        pred = depths.get(name)
        if pred is None:
            pred = np.zeros_like(gt)
        if pred.shape != gt.shape:
            raise ValueError(f"depth of {name} is {pred.shape}, ground truth is {gt.shape}; "
                             "evaluation needs the views at their native (undistorted) size")
        if masks is not None:
            pred = np.where(masks[name], pred, 0)
        per_view[name] = depth_metrics(np.asarray(pred, np.float64) * sim3.scale, gt)
    vals = list(per_view.values())
    rel = [m["rel"] for m in vals if m["n"] > 0]
    d1 = [m["delta1"] for m in vals if m["n"] > 0]
    return dict(per_view=per_view, rel=float(np.mean(rel)) if rel else float("nan"),
                delta1=float(np.mean(d1)) if d1 else float("nan"),
                coverage=float(np.mean([m["coverage"] for m in vals])))


def load_output_depths(out_dir, names: Iterable[str]) -> dict[str, np.ndarray]:
    """``OUT/depth/<name>.npy`` for each name that has one (SfM units, 0 = none)."""
    out = {}
    for n in names:
        p = Path(out_dir) / "depth" / f"{n}.npy"
        if p.exists():
            out[n] = np.load(p)
    return out


def load_points(ply) -> np.ndarray:
    """(N, 3) float64 points of a PLY point cloud (or mesh vertices)."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(ply))
    return np.asarray(pcd.points, np.float64)


class Evaluator:
    """Caches what all rows share: the Sim3, the GT samples, the SfM views and baselines.

    Parameters
    ----------
    scene : :class:`sfm_densify.example.ExampleScene`.
    """

    def __init__(self, scene, gt_spacing: Optional[float] = None):
        self.scene = scene
        rec, self.views = _sfm_views(scene.sparse_dir)
        self.rec = rec
        gt_cams = scene.gt_cameras()
        self.sim3 = fit_sim3({v.name: v.cam_from_world for v in self.views},
                             {n: c["cam_from_world"] for n, c in gt_cams.items()})
        self.gt = ground_truth_points(scene, gt_spacing)
        logger.info("Sim3 SfM->GT: scale %.5f, centre rms %.2e m over %d cameras",
                    self.sim3.scale, self.sim3.rms, self.sim3.n)
        self._baselines = None
        self._linear_tsdf = None
        self._linear_depth = None

    def header(self) -> dict:
        return dict(sim3=self.sim3.todict(), gt_diagonal_m=self.gt.diagonal,
                    gt_mesh_diagonal_m=self.gt.mesh_diagonal, gt_points=int(len(self.gt.points)),
                    gt_spacing_m=self.gt.spacing,
                    thresholds_m={f"{100 * f:g}%": f * self.gt.diagonal for f in THRESHOLDS},
                    registered_views=len(self.views), gt_views=len(self.scene.image_names()))

    def row(self, depths: dict[str, np.ndarray], points_sfm: np.ndarray) -> dict:
        """Depth and reconstruction scores of one method (SfM units / SfM frame inputs)."""
        d = depth_scores(depths, self.scene, self.sim3)
        r = reconstruction_scores(self.sim3.apply(points_sfm), self.gt)
        return dict(rel=d["rel"], delta1=d["delta1"], coverage=d["coverage"], **r,
                    per_view=d["per_view"])

    def baselines(self):
        if self._baselines is None:
            self._baselines = sparse_and_linear_depths(self.scene.sparse_dir)[:2]
        return self._baselines

    def sfm_row(self) -> dict:
        sparse, _ = self.baselines()
        pts = np.array([p.xyz for p in self.rec.points3D.values()], np.float64)
        return self.row(sparse, pts)

    def linear_rows(self, weight_thresholds: Iterable[float]) -> dict[float, dict]:
        """Linear-interpolation baseline fused once, extracted at each threshold."""
        _, linear = self.baselines()
        weight_thresholds = list(weight_thresholds)
        if self._linear_tsdf is None:
            self._linear_tsdf = tsdf_from_depths(linear, self.views, self.scene.sparse_dir)
            self._linear_depth = depth_scores(linear, self.scene, self.sim3)
        dep = self._linear_depth
        out = {}
        for wt in weight_thresholds:
            pts = extract_points(self._linear_tsdf, wt)
            out[float(wt)] = dict(rel=dep["rel"], delta1=dep["delta1"], coverage=dep["coverage"],
                                  **reconstruction_scores(self.sim3.apply(pts), self.gt))
        return out

    def linear_points(self, weight_threshold: float) -> np.ndarray:
        """(N, 3) fused linear-interpolation baseline, GT frame."""
        if self._linear_tsdf is None:
            self.linear_rows([])
        return self.sim3.apply(extract_points(self._linear_tsdf, weight_threshold))

    def sfm_points(self) -> np.ndarray:
        """(N, 3) SfM points, GT frame."""
        return self.sim3.apply(np.array([p.xyz for p in self.rec.points3D.values()], np.float64))

    def pipeline_fusion_scores(self, depths: dict[str, np.ndarray], template_out, work_dir,
                               weight_thresholds: Iterable[float], **options) -> dict[float, dict]:
        """Reconstruction scores of ``depths`` (SfM units) fused by the pipeline itself
        (:func:`fuse_with_pipeline`), once per extraction threshold."""
        out = {}
        for wt in weight_thresholds:
            fuse_with_pipeline(depths, template_out, work_dir, self.scene.sparse_dir,
                               self.scene.image_dir, weight_threshold=float(wt), **options)
            out[float(wt)] = reconstruction_scores(self.sim3.apply(load_points(Path(work_dir) / "fused.ply")),
                                                   self.gt)
        return out

    def gt_depths_sfm_units(self) -> dict[str, np.ndarray]:
        """Ground-truth depth divided by the Sim3 scale (SfM units), per image name."""
        return {n: (self.scene.gt_depth(n) / self.sim3.scale).astype(np.float32)
                for n in self.scene.image_names()}

    def oracle_sweep(self, weight_thresholds: Iterable[float]) -> dict[float, dict]:
        """Ground-truth depth (divided by the Sim3 scale) fused at the SfM poses: the ceiling
        of TSDF fusion at each extraction threshold, with perfect per-view depth."""
        fused = fuse_depths(self.gt_depths_sfm_units(), self.views, self.scene.sparse_dir, weight_thresholds)
        return {wt: reconstruction_scores(self.sim3.apply(p), self.gt) for wt, p in fused.items()}

    def output_row(self, out_dir) -> dict:
        """Scores of a densify output folder (its depth maps and ``fused.ply``)."""
        out_dir = Path(out_dir)
        depths = load_output_depths(out_dir, self.scene.image_names())
        if not depths:
            raise FileNotFoundError(f"{out_dir / 'depth'}: no depth map of any example view")
        pts = load_points(out_dir / "fused.ply") if (out_dir / "fused.ply").exists() else np.zeros((0, 3))
        return self.row(depths, pts)

    def output_sweep(self, out_dir, weight_thresholds: Iterable[float]) -> dict[float, dict]:
        """Re-fuse an output's depth maps at several extraction thresholds (depth scores are shared)."""
        depths = load_output_depths(out_dir, self.scene.image_names())
        fused = fuse_depths(depths, self.views, self.scene.sparse_dir, weight_thresholds)
        return {wt: reconstruction_scores(self.sim3.apply(p), self.gt) for wt, p in fused.items()}


def evaluate_output(scene, out_dir, *, weight_threshold: Optional[float] = None,
                    per_view: bool = False) -> dict:
    """Full table for a densify output folder against an example's GT.

    Parameters
    ----------
    scene : :class:`sfm_densify.example.ExampleScene`.
    out_dir : the densify output (``depth/<name>.npy`` in SfM units, ``fused.ply``).
    weight_threshold : TSDF extraction threshold for the linear-interpolation baseline;
        default: the one the output's ``report.json`` says it used (else 2.0). The
        baseline is fused by the pipeline's own fusion (:func:`fuse_with_pipeline`),
        or by plain TSDF fusion if that fails (``linear_fusion`` in the result says which).
    per_view : keep the per-view depth metrics in the result.

    Returns
    -------
    dict with the header (Sim3, GT diagonal, thresholds in metres) and ``rows``:
    ``pipeline``, ``linear``, ``sfm_points`` each with ``rel``, ``delta1``,
    ``coverage``, ``n_points`` and ``"1%"`` / ``"2%"`` precision / recall / fscore.
    """
    import json

    out_dir = Path(out_dir)
    if weight_threshold is None:
        weight_threshold = 2.0
        rp = out_dir / "report.json"
        if rp.exists():
            rep = json.loads(rp.read_text())
            weight_threshold = rep.get("totals", {}).get("fusion", {}).get("weight_threshold", 2.0)
    ev = Evaluator(scene)
    linear = ev.linear_rows([weight_threshold])[float(weight_threshold)]
    linear_fusion = "pipeline"
    try:
        import tempfile

        _, lin_depth = ev.baselines()
        with tempfile.TemporaryDirectory(prefix="linear_") as tmp:
            sc = ev.pipeline_fusion_scores(lin_depth, out_dir, Path(tmp) / "linear", [weight_threshold])
        linear.update(sc[float(weight_threshold)])
    except Exception as exc:  # an older/newer output layout: fall back to plain TSDF fusion
        logger.warning("fusing the linear baseline like the pipeline failed (%s); "
                       "using plain TSDF fusion for it", exc)
        linear_fusion = "plain TSDF"
    rows = dict(pipeline=ev.output_row(out_dir), linear=linear, sfm_points=ev.sfm_row())
    if not per_view:
        for r in rows.values():
            r.pop("per_view", None)
    return dict(**ev.header(), weight_threshold=float(weight_threshold), linear_fusion=linear_fusion,
                rows=rows)


def format_table(rows: dict[str, dict]) -> str:
    """Plain-text table: method | REL | delta1 | coverage | P/R/F @1% | P/R/F @2% | points."""
    head = (f"{'method':<22} {'REL':>7} {'d1':>6} {'cov':>6} | {'P@1%':>6} {'R@1%':>6} {'F@1%':>6} |"
            f" {'P@2%':>6} {'R@2%':>6} {'F@2%':>6} | {'points':>8}")
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        a, b = r["1%"], r["2%"]

        def f(x):
            return f"{x:6.3f}" if x == x else "   nan"

        lines.append(f"{name:<22} {r['rel']:7.4f} {f(r['delta1'])} {f(r['coverage'])} | "
                     f"{f(a['precision'])} {f(a['recall'])} {f(a['fscore'])} | "
                     f"{f(b['precision'])} {f(b['recall'])} {f(b['fscore'])} | {r['n_points']:>8d}")
    return "\n".join(lines)
