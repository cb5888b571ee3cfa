"""Evaluation of a densify output against the embedded example's ground truth.

Protocol:

* **Frame alignment**: a Sim3 ``X_gt = s * R @ X_sfm + t`` fitted (Umeyama) from the
  SfM camera centres to the ground-truth ones. Depth in SfM units times ``s`` is depth
  in GT units (metres); points map through the whole Sim3.
* **Depth**: per view, REL and delta1 over pixels where both ground truth and
  prediction exist, coverage = share of ground-truth pixels that got a prediction
  (:func:`sfm_densify.metrics.depth_metrics`); the table reports the mean over views.
* **Reconstruction**: precision / recall / F-score (:func:`sfm_densify.metrics.fscores`)
  of a point set mapped into the GT frame against points sampled densely (uniformly
  by area) on the GT mesh and kept where at least one GT view sees them (the part of
  the surface that can be reconstructed at all), at 1% and 2% of the diagonal of the
  bounding box of that visible GT surface.

Rows: the pipeline's ``OUT/fused.ply`` and depth maps; the SfM points alone (their
3D points, and per view the sparse depth of its own observations); and a baseline of
plain linear interpolation of each view's sparse depth (Delaunay, no extrapolation),
fused by the pipeline's own fusion stage (:func:`sfm_densify.fuse_stage`) with the
output's settings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from ..geometry import backproject_valid, camera_center, project, sample_at
from ..metrics import depth_metrics, fscores, umeyama_sim3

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


#: World points of the valid pixels of a z-depth map (the one implementation, in the core).
backproject = backproject_valid


# --------------------------------------------------------------------------- ground truth


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, spacing: float,
                seed: int = 0, return_triangles: bool = False):
    """Points sampled uniformly by area on a triangle mesh, about one per ``spacing**2``.

    Parameters
    ----------
    vertices : (V, 3); triangles : (F, 3) int; spacing : mean point spacing (same units).
    return_triangles : also return the (N,) index of each point's triangle.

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
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    return (pts, tri) if return_triangles else pts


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
        uv, z = project(pts, K, P)
        d, inside = sample_at(depth, uv)
        ok = inside & (z > 1e-9) & (d > 0) & (np.abs(z - d) <= rel_tol * z + abs_tol)
        seen |= ok
    return seen


@dataclass
class GroundTruth:
    """GT points for the reconstruction metrics (GT frame, metres)."""

    points: np.ndarray  # (N, 3) visible mesh samples
    diagonal: float  # of the bounding box of ``points``
    mesh_diagonal: float  # of the whole GT mesh's bounding box
    spacing: float
    labels: Optional[np.ndarray] = None  # (N,) part label of each sample
    part_names: tuple = ()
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
    scene : :class:`sfm_densify.demo.example.ExampleScene`.
    spacing : sample spacing in metres; default 1/5 of 1% of the GT mesh's
        bounding-box diagonal (so well below the tightest F-score threshold).
    """
    mesh = scene.load_mesh()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    mesh_diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    spacing = mesh_diag * 0.002 if spacing is None else float(spacing)
    pts, tri = sample_mesh(V, F, spacing, seed, return_triangles=True)
    cams = scene.gt_cameras()
    seen = visible_mask(pts, ((c["K"], c["cam_from_world"], scene.gt_depth(n)) for n, c in cams.items()),
                        rel_tol=0.005, abs_tol=2 * spacing)
    pts = pts[seen]
    parts = scene.face_parts() if hasattr(scene, "face_parts") else None
    labels = parts[tri[seen]] if parts is not None and len(parts) == len(F) else None
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    logger.info("GT: %d visible surface samples at %.4f m, diagonal %.3f m (mesh %.3f m)",
                len(pts), spacing, diag, mesh_diag)
    return GroundTruth(pts, diag, mesh_diag, spacing, labels, tuple(getattr(scene, "part_names", ())))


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
    from ..priors import planar_interpolation

    vals = planar_interpolation(np.asarray(uv, np.float64), np.asarray(z, np.float64), height, width)
    ok = np.isfinite(vals) & (vals > 0)
    out = np.zeros((height, width), np.float32)
    out[ok] = vals[ok]
    return out


def _sfm_views(sparse_dir):
    from ..scene import iter_views, read_reconstruction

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
    from ..sparse import sparse_depth_for_view

    rec, views = _sfm_views(sparse_dir)
    sparse, linear = {}, {}
    for v in views:
        sd = sparse_depth_for_view(rec, v)
        sparse[v.name] = sd.depth
        linear[v.name] = linear_interpolation(sd.uv, sd.z, v.height, v.width)
    return sparse, linear, views


def run_settings(out_dir) -> dict:
    """The flat options a finished output folder was made with (``report.json["settings"]``)."""
    import json

    rep = json.loads((Path(out_dir) / "report.json").read_text())
    if "settings" not in rep:
        raise ValueError(f"{out_dir}/report.json has no settings: not a densify output of this version")
    return dict(rep["settings"])


def fuse_like_pipeline(depths: dict[str, np.ndarray], template_out, work_dir, **fusion_options) -> Path:
    """Fuse arbitrary per-view depth maps exactly as the pipeline fused its own.

    ``work_dir`` is made a depth folder: ``depths`` as ``depth/<name>.npy`` beside copies
    of the template run's ``cameras.json``, ``scene_stats.json`` and ``run.json`` (for
    the image folder); then :func:`sfm_densify.fuse_stage` fuses it with the template's
    settings, overridden by ``fusion_options``.

    Parameters
    ----------
    depths : image name -> (H, W) float32 z-depth in the run's units, 0 = none; one for
        every view of the template's ``cameras.json``.
    template_out : a finished densify output.
    work_dir : folder to (re)create; its ``fused.ply`` is the result.

    Returns
    -------
    ``work_dir``.
    """
    import json
    import shutil

    from .. import fuse_stage
    from ..config import DensifyConfig, FusionConfig, option_index

    template_out, work_dir = Path(template_out), Path(work_dir)
    settings = run_settings(template_out)
    fusion = {k: v for k, v in settings.items() if option_index().get(k) == "fusion"}
    fusion.update(fusion_options)
    if work_dir.exists():
        shutil.rmtree(work_dir)
    (work_dir / "depth").mkdir(parents=True)
    for f in ("cameras.json", "scene_stats.json", "run.json"):
        shutil.copy2(template_out / f, work_dir / f)
    for name in json.loads((template_out / "cameras.json").read_text()):
        if name not in depths:
            raise KeyError(f"no depth given for view {name} (of {template_out})")
        dst = work_dir / "depth" / f"{name}.npy"
        dst.parent.mkdir(parents=True, exist_ok=True)
        np.save(dst, np.asarray(depths[name], np.float32))
    cfg = DensifyConfig(fusion=FusionConfig(**fusion), device=settings.get("device", "auto"))
    fuse_stage(cfg, work_dir, progress=False)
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


def recall_by_part(points_gt: np.ndarray, gt: GroundTruth, fraction: float = 0.02) -> dict:
    """Recall at ``fraction`` of the GT diagonal on each labelled part of the GT surface
    (e.g. ground / walls / objects; the labels come from the scene generator)."""
    from scipy.spatial import cKDTree

    if gt.labels is None:
        return {}
    pts = np.asarray(points_gt, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return {n: 0.0 for n in gt.part_names}
    d = cKDTree(pts).query(gt.points, workers=-1)[0] < fraction * gt.diagonal
    return {n: float(d[gt.labels == k].mean()) if np.any(gt.labels == k) else float("nan")
            for k, n in enumerate(gt.part_names)}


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
    ``coverage`` and ``within_2pct`` over the views that have GT (a view without any
    prediction counts coverage 0 and is left out of REL / delta1).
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
                coverage=float(np.mean([m["coverage"] for m in vals])),
                within_2pct=float(np.mean([m["within_2pct"] for m in vals])))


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
    scene : :class:`sfm_densify.demo.example.ExampleScene`.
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
        return dict(rel=d["rel"], delta1=d["delta1"], coverage=d["coverage"], within_2pct=d["within_2pct"], **r,
                    per_view=d["per_view"])

    def baselines(self):
        if self._baselines is None:
            self._baselines = sparse_and_linear_depths(self.scene.sparse_dir)[:2]
        return self._baselines

    def sfm_row(self) -> dict:
        sparse, _ = self.baselines()
        pts = np.array([p.xyz for p in self.rec.points3D.values()], np.float64)
        return self.row(sparse, pts)

    def sfm_points(self) -> np.ndarray:
        """(N, 3) SfM points, GT frame."""
        return self.sim3.apply(np.array([p.xyz for p in self.rec.points3D.values()], np.float64))

    def fused_scores(self, depths: dict[str, np.ndarray], template_out, work_dir,
                     weight_thresholds: Iterable[float], **fusion_options) -> dict[float, dict]:
        """Reconstruction scores of ``depths`` (SfM units) fused by the pipeline's fusion stage
        (:func:`fuse_like_pipeline`) with the template run's settings, once per extraction
        threshold. An empty fusion scores 0."""
        from ..errors import EmptyResultError

        out = {}
        for wt in weight_thresholds:
            try:
                fuse_like_pipeline(depths, template_out, work_dir, weight_threshold=float(wt), **fusion_options)
                pts = load_points(Path(work_dir) / "fused.ply")
            except EmptyResultError:
                pts = np.zeros((0, 3))
            out[float(wt)] = reconstruction_scores(self.sim3.apply(pts), self.gt)
        return out

    def gt_depths_sfm_units(self) -> dict[str, np.ndarray]:
        """Ground-truth depth divided by the Sim3 scale (SfM units), per image name."""
        return {n: (self.scene.gt_depth(n) / self.sim3.scale).astype(np.float32)
                for n in self.scene.image_names()}

    def output_row(self, out_dir) -> dict:
        """Scores of a densify output folder (its depth maps and ``fused.ply``)."""
        out_dir = Path(out_dir)
        depths = load_output_depths(out_dir, self.scene.image_names())
        if not depths:
            raise FileNotFoundError(f"{out_dir / 'depth'}: no depth map of any example view")
        pts = load_points(out_dir / "fused.ply") if (out_dir / "fused.ply").exists() else np.zeros((0, 3))
        return self.row(depths, pts)


def evaluate_output(scene, out_dir, *, per_view: bool = False) -> dict:
    """Full table for a densify output folder against an example's GT.

    Parameters
    ----------
    scene : :class:`sfm_densify.demo.example.ExampleScene`.
    out_dir : the densify output (``depth/<name>.npy`` in SfM units, ``fused.ply``).
    per_view : keep the per-view depth metrics in the result.

    The linear-interpolation baseline is fused by the pipeline's fusion stage with the
    output's own settings (:func:`fuse_like_pipeline`).

    Returns
    -------
    dict with the header (Sim3, GT diagonal, thresholds in metres) and ``rows``:
    ``pipeline``, ``linear``, ``sfm_points`` each with ``rel``, ``delta1``,
    ``coverage``, ``within_2pct`` (the first two), ``n_points`` and ``"1%"`` / ``"2%"``
    precision / recall / fscore.
    """
    import tempfile

    out_dir = Path(out_dir)
    weight_threshold = float(run_settings(out_dir)["weight_threshold"])
    ev = Evaluator(scene)
    _, lin_depth = ev.baselines()
    lin = depth_scores(lin_depth, scene, ev.sim3)
    with tempfile.TemporaryDirectory(prefix="linear_") as tmp:
        fused = ev.fused_scores(lin_depth, out_dir, Path(tmp) / "linear", [weight_threshold])[weight_threshold]
    linear = dict(rel=lin["rel"], delta1=lin["delta1"], coverage=lin["coverage"], within_2pct=lin["within_2pct"],
                  **fused)
    rows = dict(pipeline=ev.output_row(out_dir), linear=linear, sfm_points=ev.sfm_row())
    if not per_view:
        for r in rows.values():
            r.pop("per_view", None)
    return dict(**ev.header(), weight_threshold=weight_threshold, rows=rows)


def format_table(rows: dict[str, dict]) -> str:
    """Plain-text table: method | REL | delta1 | coverage | P/R/F @1% | P/R/F @2% | points."""
    head = (f"{'method':<22} {'REL':>7} {'d1':>6} {'cov':>6} | {'P@1%':>6} {'R@1%':>6} {'F@1%':>6} |"
            f" {'P@2%':>6} {'R@2%':>6} {'F@2%':>6} | {'points':>8}")
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        a, b = r["1%"], r["2%"]

        def f(x):
            return "   nan" if np.isnan(x) else f"{x:6.3f}"

        lines.append(f"{name:<22} {r['rel']:7.4f} {f(r['delta1'])} {f(r['coverage'])} | "
                     f"{f(a['precision'])} {f(a['recall'])} {f(a['fscore'])} | "
                     f"{f(b['precision'])} {f(b['recall'])} {f(b['fscore'])} | {r['n_points']:>8d}")
    return "\n".join(lines)
