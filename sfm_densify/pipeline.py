"""The pipeline: two public stages, each resumable from ``OUT`` and callable alone.

* :func:`depth_stage` streams the views through sparse depth, prior, alignment and
  refinement and writes each view's depth as it finishes, with the cameras, the scene
  statistics and the per-view records.
* :func:`fuse_stage` fuses any folder of depth maps that has ``cameras.json`` beside
  them: multi-view consistency counts, TSDF, point cloud and mesh.
* :func:`densify` runs both; :func:`densify_view` is the per-view step over arrays, for
  use inside other tools.

One view's data flow::

    scene.load_view_image      -> (H, W, 3) uint8 undistorted RGB
    sparse.sparse_depth_for_view -> SparseDepth (camera z at the SfM observations)
    Prior.predict              -> PriorOutput (relative depth or disparity)
    priors.relative_depth_from_prior -> relative depth
    align.poisson_align        -> coarse metric depth
    Refiner.refine             -> refined depth
    sky.sky_mask               -> no depth where the view sees sky
    multiview.refine_depth     -> photometrically refined depth (default preset)
    export.write_depth         -> OUT/depth/<name>.npy + .png

A run over a folder that already holds finished views with the same signature reuses
them (resume); ``overwrite=True`` starts afresh.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Optional, Union

import numpy as np
import pycolmap

from . import export
from .export import PlyStreamWriter
from .align import global_align, lwlr_align, poisson_align
from .config import DensifyConfig, DepthConfig
from .errors import ConfigError, DensifyError, EmptyResultError, SceneError, SfmDensifyError, StageOutputError
from .fusion import (FilterRule, FusionView, GroundPlane, TileAssembler, clean_mesh, confidence_png, fusion_origin, shift_geometry, shift_pose, fuse_views, fusion_params_from_depths,
                     fusion_params_from_stats)
from .geometry import sample_at
from .metrics import depth_metrics
from .priors import PlanarPrior, Prior, PriorOutput, relative_depth_from_prior
from .formats import FormatWriter, parse_formats
from .parallel import JobFailed, run_ordered, thread_plan
from .refine import PassThroughRefiner, Refiner
from .report import DONE, SKIPPED, HeldoutScore, ViewRecord, depth_totals, record_line
from .scene import (TrackTable, View, covisibility, find_model_dir, iter_views, load_view_image, load_view_mask, mask_path,
                    read_reconstruction,
                    scene_depth_statistics, view_from_record)
from .sparse import SparseDepth, behind_surface, heldout_point_ids, observations, sparse_depth_from_observations
from .sky import SkyParams, sky_mask, world_up
from .workspace import (CAMERAS_FILE, REPORT_FILE, RUN_FILE, SCENE_STATS_FILE, VIEWS_FILE, Workspace,
                        check_image_names)

if TYPE_CHECKING:  # multiview imports numba; the stage imports it when it runs
    from .multiview import MultiViewParams

logger = logging.getLogger(__name__)

#: Neighbours kept per view in ``scene_stats.json`` (the fusion stage uses the first
#: ``consistency_views`` of those that have depth).
STORED_NEIGHBOURS = 32
#: Two views count as neighbours when they share at least this many SfM points.
MIN_SHARED_POINTS = 10


# ---------------------------------------------------------------------------- results


@dataclass
class ViewDepth:
    """Per-view result of :func:`densify_view`.

    Attributes
    ----------
    depth : (H, W) float32 depth, the sparse depth's units, 0 = none.
    coarse : (H, W) float32 aligned depth before refinement.
    timings : seconds per step (prior, align, refine).
    extrapolation : (H, W) float32 distance (pixels) beyond the region where the prior
        interpolates, or None (:class:`~sfm_densify.priors.PriorOutput`).
    """

    depth: np.ndarray
    coarse: np.ndarray
    timings: dict
    extrapolation: Optional[np.ndarray] = None


@dataclass
class DepthStageResult:
    """What :func:`depth_stage` produced.

    Attributes
    ----------
    out_dir : the output folder.
    views : image name -> :class:`~sfm_densify.report.ViewRecord`, in name order.
    totals : ``report.json["depth"]`` (see :func:`sfm_densify.report.depth_totals`).
    resumed : names of the views reused from a previous run.
    """

    out_dir: Path
    views: dict
    totals: dict
    resumed: set = field(default_factory=set)


@dataclass
class FuseStageResult:
    """What :func:`fuse_stage` produced: the PLY paths (``mesh_ply`` None without a mesh) and
    ``report.json["fusion"]``."""

    out_dir: Path
    fused_ply: Path
    mesh_ply: Optional[Path]
    summary: dict


@dataclass
class Result:
    """What :func:`densify` produced.

    Attributes
    ----------
    out_dir : the output folder.
    fused_ply, mesh_ply : paths of the fused point cloud and mesh (None if not written).
    report : the content of ``OUT/report.json``.
    views : image name -> :class:`~sfm_densify.report.ViewRecord`.
    """

    out_dir: Path
    fused_ply: Optional[Path]
    mesh_ply: Optional[Path]
    report: dict = field(default_factory=dict)
    views: dict = field(default_factory=dict)

    def depth_path(self, image_name: str) -> Path:
        """``OUT/depth/<image name>.npy``."""
        return Workspace(self.out_dir).depth_paths(image_name)[0]

    def dense_reconstruction(self, max_points: Optional[int] = None) -> pycolmap.Reconstruction:
        """The output cameras and poses (``OUT/sparse``, undistorted PINHOLE, output units)
        with the fused points as ``points3D`` (colours kept, no tracks), for pipelines that
        stay in memory. ``max_points`` keeps an evenly spaced subset."""
        import open3d as o3d

        rec = pycolmap.Reconstruction(str(self.out_dir / "sparse"))
        if self.fused_ply is None or not Path(self.fused_ply).exists():
            return rec
        pcd = o3d.io.read_point_cloud(str(self.fused_ply))
        pts = np.asarray(pcd.points)
        cols = np.asarray(pcd.colors) if pcd.has_colors() else np.zeros((len(pts), 3))
        if max_points is not None and len(pts) > max_points:
            keep = np.round(np.linspace(0, len(pts) - 1, max_points)).astype(int)
            pts, cols = pts[keep], cols[keep]
        rgb = np.clip(np.round(cols * 255), 0, 255).astype(np.uint8)
        for p, c in zip(pts, rgb):
            rec.add_point3D(p, pycolmap.Track(), c)
        return rec


# ---------------------------------------------------------------------------- one view


def densify_view(
    image: np.ndarray, sparse: SparseDepth, K: np.ndarray, *, prior: Prior,
    refiner: Refiner, alignment: str = "poisson", lam: float = 1.0,
) -> ViewDepth:
    """Dense metric depth of one view from its image and sparse depth.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB, undistorted.
    sparse : the view's :class:`SparseDepth` (SfM units).
    K : (3, 3) undistorted intrinsics, pixels.
    prior, refiner : stage objects.
    alignment : "poisson" (paper eqs. 1-4), "global" (eq. 2 only) or "lwlr".
    lam : Poisson data-term weight.

    Returns
    -------
    :class:`ViewDepth` with depth in SfM units, 0 where the prior is invalid.

    Raises
    ------
    StageOutputError : a stage returned something unusable (wrong type or shape, no
        valid value, no valid value at any SfM point); the message names the stage.
    """
    shape = sparse.depth.shape
    t = {}
    t0 = time.perf_counter()
    prior_out = prior.predict(image, sparse.depth)
    if not isinstance(prior_out, PriorOutput):
        raise StageOutputError(f"prior {prior.name!r} returned a {type(prior_out).__name__}, not a PriorOutput")
    if prior_out.values.shape != shape:
        raise StageOutputError(f"prior {prior.name!r} returned shape {prior_out.values.shape}, expected {shape}")
    if not prior_out.valid.any():
        raise StageOutputError(f"prior {prior.name!r} returned no valid value (NaN, inf or masked everywhere)")
    t["prior"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        rel, valid = relative_depth_from_prior(prior_out, sparse.depth, sparse.weights)
        if alignment == "poisson":
            coarse = poisson_align(rel, sparse.depth, weights=sparse.weights, valid=valid, lam=lam)
        elif alignment == "global":
            a, b = global_align(rel, sparse.depth, weights=sparse.weights, valid=valid)
            coarse = np.where(valid, np.maximum(a * rel + b, 0), 0).astype(np.float32)
        elif alignment == "lwlr":
            coarse = lwlr_align(rel, sparse.depth, valid=valid).astype(np.float32)
        else:
            raise ValueError(f"unknown alignment {alignment!r} (poisson, global, lwlr)")
    except ValueError as exc:
        raise StageOutputError(f"aligning prior {prior.name!r} failed: {exc}") from exc
    t["align"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = refiner.refine(image, sparse.depth, coarse, K)
    refined = np.asarray(getattr(out, "depth", None) if out is not None else None)
    if refined.shape != shape:
        raise StageOutputError(f"refiner {refiner.name!r} returned depth of shape {refined.shape}, expected {shape}")
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(refined) & (refined > 0)
    depth = np.where(valid & usable, refined, 0).astype(np.float32)
    t["refine"] = time.perf_counter() - t0
    expected = valid & (coarse > 0)
    bad = int((expected & ~usable).sum())
    if expected.any() and not (depth > 0).any():
        raise StageOutputError(f"refiner {refiner.name!r} returned no usable depth (NaN, inf or <= 0 at every "
                               "pixel)")
    if bad:
        logger.warning("refiner %r returned NaN, inf or <= 0 depth at %.1f%% of the pixels; they get no depth",
                       refiner.name, 100.0 * bad / max(int(expected.sum()), 1))
    return ViewDepth(depth=depth, coarse=coarse, timings=t, extrapolation=prior_out.extrapolation)


# ---------------------------------------------------------------------------- stages setup


def _providers(device: str) -> Optional[list[str]]:
    """onnxruntime execution providers for a device choice (None = the loader's default)."""
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device == "cuda":
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return None


def planar_reach(d: DepthConfig) -> float:
    """How far beyond the triangulation of a view's SfM points the planar prior's depth
    goes (fraction of the image diagonal): with the multi-view stage the wider of
    ``--mv-extrapolation`` and ``--planar-extrapolation``, and the stage then keeps the
    pixels beyond ``--planar-extrapolation`` only where the photos confirm them
    (:func:`drop_unconfirmed`); without it ``--planar-extrapolation``."""
    return max(d.planar_extrapolation, d.mv_extrapolation) if d.multiview else d.planar_extrapolation


def _confirms_beyond_reach(d: DepthConfig) -> bool:
    """Whether the multi-view stage judges pixels beyond ``--planar-extrapolation``
    (:func:`drop_unconfirmed`): the built-in planar prior reaches farther."""
    return d.multiview and d.prior == "planar" and planar_reach(d) > d.planar_extrapolation


#: a confirmed pixel beyond ``--planar-extrapolation`` must cost at least this much less
#: (1 - NCC) at its depth than at its depth scaled by each of BEYOND_REACH_DISTINCT_FACTORS
#: (a distinct minimum, as the plane sweep asks): on lund a parked car's paint, below the
#: SfM points, matched the far street's depth and others about as well
BEYOND_REACH_MIN_DISTINCT = 0.05
BEYOND_REACH_DISTINCT_FACTORS = (0.8, 1.25)

#: a connected patch of confirmed pixels beyond ``--planar-extrapolation`` smaller than this
#: share of the view's pixels loses its depth (on lund a patch of a few hundred pixels at a
#: dormer's edge against the sky took a facade's depth 4x too far)
BEYOND_REACH_MIN_AREA = 0.0005


def beyond_reach(extrapolation: np.ndarray, d: DepthConfig) -> np.ndarray:
    """(H, W) bool: the pixels farther than ``--planar-extrapolation`` from the
    triangulation of the view's SfM points, by the planar prior's own test of its reach
    (``extrapolation``: :attr:`~sfm_densify.priors.PriorOutput.extrapolation`, pixels)."""
    h, w = extrapolation.shape
    return ~(extrapolation <= d.planar_extrapolation * np.hypot(h, w))


def drop_unconfirmed(depth: np.ndarray, score: np.ndarray, extrapolation: np.ndarray, d: DepthConfig,
                     keep: Optional[np.ndarray] = None,
                     distinct: Optional[np.ndarray] = None) -> tuple[np.ndarray, int]:
    """No depth beyond ``--planar-extrapolation`` from the triangulation of the view's SfM
    points, except where the photos confirm it: a multi-view score of at least
    ``--mv-extrapolation-ncc`` at a distinct cost minimum (``distinct`` at least
    :data:`BEYOND_REACH_MIN_DISTINCT`, where given), in connected patches (8-neighbours)
    of at least :data:`BEYOND_REACH_MIN_AREA` of the view. Pixels within
    ``--planar-extrapolation`` are left as they are.

    Parameters
    ----------
    depth : (H, W) float32 depth after the multi-view stage (any units), 0 = none.
    score : (H, W) its photometric score (the search's NCC at half resolution, brought to
        full; 0-1, 0 where texture-less).
    extrapolation : (H, W) each pixel's distance beyond the triangulation, pixels
        (:attr:`~sfm_densify.priors.PriorOutput.extrapolation` of the planar prior).
    keep : (H, W) bool, optional: the pixels that may have a depth at all (a user mask),
        applied before the patches are measured.
    distinct : (H, W) float32, optional: how much more the cost is at the depth scaled
        by :data:`BEYOND_REACH_DISTINCT_FACTORS` than at the depth
        (:attr:`~sfm_densify.multiview.MultiViewResult.distinct`), cost units.

    Returns
    -------
    The (H, W) float32 depth, and how many pixels beyond the reach kept theirs.
    """
    import cv2

    h, w = depth.shape
    beyond = beyond_reach(extrapolation, d)
    if not beyond.any():
        return depth, 0
    kept = beyond & (score >= d.mv_extrapolation_ncc) & (depth > 0)
    if distinct is not None:
        kept &= distinct >= BEYOND_REACH_MIN_DISTINCT
    if keep is not None:
        kept &= keep
    _, label, stats, _ = cv2.connectedComponentsWithStats(kept.astype(np.uint8), connectivity=8)
    large = stats[:, cv2.CC_STAT_AREA] >= BEYOND_REACH_MIN_AREA * h * w
    kept &= large[label]
    out = np.where(beyond & ~kept, np.float32(0), depth).astype(np.float32)
    return out, int(np.count_nonzero(kept))


def make_prior(config: DensifyConfig) -> Prior:
    """The prior stage of a :meth:`~sfm_densify.config.DensifyConfig.resolved` config."""
    spec = config.depth.prior
    if spec == "planar":
        return PlanarPrior(max_extrapolation=planar_reach(config.depth),
                           edge_softness=config.depth.planar_edge_softness)
    if not isinstance(spec, (str, Path)):
        return spec  # a Prior object given through the API
    from .models import load_prior

    return load_prior(spec, sha256=config.depth.prior_sha256, providers=_providers(config.device))


#: largest network input of the built-in LDCM-small (pixels; 1600 x 1200)
LDCM_SMALL_MAX_PIXELS = 1600 * 1200


def make_refiner(config: DensifyConfig) -> Refiner:
    """The refiner stage of a :meth:`~sfm_densify.config.DensifyConfig.resolved` config."""
    spec = config.depth.refiner
    if spec == "none":
        return PassThroughRefiner()
    if not isinstance(spec, (str, Path)):
        return spec
    from .models import load_refiner

    if spec == "ldcm-small":
        from .models.builtin import builtin_refiner_file

        path, sha256 = builtin_refiner_file(spec)
        # a cap on the network input (views above it are scaled down inside the adapter)
        refiner = load_refiner(path, sha256=sha256, providers=_providers(config.device),
                               max_pixels=LDCM_SMALL_MAX_PIXELS)
        refiner.name = "ldcm-small"
        return refiner
    return load_refiner(spec, sha256=config.depth.refiner_sha256, providers=_providers(config.device))


def reconstruction_identity(rec: pycolmap.Reconstruction) -> str:
    """sha256 of a reconstruction's content: cameras, image names and poses, point ids and coordinates."""
    h = hashlib.sha256()
    for cid in sorted(rec.cameras):
        c = rec.cameras[cid]
        h.update(f"cam {cid} {c.model.name} {c.width} {c.height}".encode())
        h.update(np.asarray(c.params, dtype=np.float64).tobytes())
    for iid in sorted(rec.images):
        im = rec.images[iid]
        h.update(f"img {iid} {im.name} {im.camera_id} {im.has_pose}".encode())
        if im.has_pose:
            h.update(np.asarray(im.cam_from_world().matrix(), dtype=np.float64).tobytes())
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    h.update(ids.tobytes())
    if len(ids):
        h.update(np.array([rec.points3D[int(i)].xyz for i in ids], dtype=np.float64).tobytes())
    return h.hexdigest()


def _heldout_score(rec, view: View, depth: np.ndarray, held: set[int], scale: float) -> HeldoutScore:
    """REL and delta1 of a view's depth at the withheld tracks it observed."""
    uv, z, _, _, _ = observations(rec, view, only=held)
    if len(z) == 0:
        return HeldoutScore(observations=0)
    pred, _ = sample_at(depth, uv)
    m = depth_metrics(pred, z * scale)
    if m["n"] == 0:
        return HeldoutScore(observations=int(len(z)))
    return HeldoutScore(observations=int(len(z)), predicted=m["n"], rel=m["rel"], delta1=m["delta1"])


def _observations_in_mask(obs: tuple, mask: np.ndarray) -> tuple:
    """The observations (as :func:`~sfm_densify.sparse.observations` returns them) whose
    pixel is kept by the (H, W) bool mask."""
    uv = obs[0]
    h, w = mask.shape
    col = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    keep = mask[row, col]
    return tuple(a[keep] for a in obs)


def _load_reconstruction(sparse: Union[Path, str, pycolmap.Reconstruction], model_index: Optional[int] = None):
    """(reconstruction, model folder or None, JSON description of the input)."""
    if isinstance(sparse, pycolmap.Reconstruction):
        if sparse.num_reg_images() == 0:
            raise SceneError("the given reconstruction has no registered image")
        return sparse, None, {"reconstruction_sha256": reconstruction_identity(sparse)}
    model_dir = find_model_dir(sparse, model_index)
    return read_reconstruction(model_dir), model_dir, {"sparse_dir": str(model_dir.resolve())}


def read_image_list(path: Path | str, names: Iterable[str]) -> list[str]:
    """The image names listed in ``path`` (one per line, ``#`` comments, blank lines
    ignored), checked against the model's ``names``; in the file's order, duplicates once.

    Raises ConfigError naming the file when it cannot be read, is empty, or lists names
    that the model does not hold (the first few are named).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the image list ({exc})") from exc
    listed = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line and line not in listed:
            listed.append(line)
    if not listed:
        raise ConfigError(f"{path}: the image list names no image")
    known = set(names)
    unknown = [n for n in listed if n not in known]
    if unknown:
        raise ConfigError(f"{path}: {len(unknown)} listed image(s) are not registered in the model: "
                          + ", ".join(repr(n) for n in unknown[:5]) + (" ..." if len(unknown) > 5 else ""))
    return listed


def _config(config: Optional[DensifyConfig], preset: str, options: dict) -> DensifyConfig:
    if config is None:
        return DensifyConfig.from_preset(preset, **options)
    return config.with_options(**options) if options else config


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.tobytes() if isinstance(p, np.ndarray) else repr(p).encode())
        h.update(b"|")
    return h.hexdigest()[:32]


def _file_digest(path: Optional[Path]) -> str:
    if path is None:
        return "none"
    try:
        st = path.stat()
        return _digest(st.st_size, st.st_mtime_ns)
    except OSError:
        return "missing"


def view_fingerprint(view: View, obs: tuple, image_path: Path, depth_unit: float,
                     mask_file: Optional[Path] = None) -> dict:
    """Digests of everything a view's depth is computed from (the depth options aside).

    Parameters
    ----------
    view : the view (camera, undistorted K, pose in SfM units).
    obs : its SfM observations after the holdout (:func:`sfm_densify.sparse.observations`).
    image_path : its image file (size and modification time count, not the content).
    depth_unit : the run's PNG quantum (a change rewrites every PNG).
    mask_file : its mask file when masks are used (size and modification time; a mask
        that appears or goes away counts too).
    """
    out = {"camera": _digest(view.source_camera_record(), view.K, view.width, view.height),
           "pose": _digest(np.asarray(view.cam_from_world, dtype=np.float64)),
           "observations": _digest(*[np.ascontiguousarray(a) for a in obs]),
           "image": _file_digest(image_path), "png": repr(float(depth_unit))}
    if mask_file is not None:
        out["mask"] = _file_digest(mask_file)
    return out


def _depth_file_problem(npy: Path, view: View) -> Optional[str]:
    """Why a finished view's depth file cannot be reused, or None."""
    try:
        d = np.load(npy, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is recomputed
        return f"{npy} is unreadable ({type(exc).__name__}: {exc})"
    if d.dtype != np.float32 or d.shape != (view.height, view.width):
        return f"{npy} holds {d.dtype} {d.shape}, expected float32 {(view.height, view.width)}"
    with np.errstate(invalid="ignore"):
        if not np.isfinite(d).all() or (d < 0).any():
            return f"{npy} holds non-finite or negative values"
    return None


def _changed(old: Optional[dict], new: dict) -> list[str]:
    if not isinstance(old, dict):
        return ["everything (no fingerprint recorded)"]
    return [k for k in new if old.get(k) != new[k]]


# ---------------------------------------------------------------------------- depth stage


def depth_stage(config: Optional[DensifyConfig], reconstruction: Union[Path, str, pycolmap.Reconstruction],
                image_dir: Path | str, out_dir: Path | str, *, overwrite: bool = False,
                progress: bool = True, preset: str = "default", client=None, **options) -> DepthStageResult:
    """Per-view dense depth of a COLMAP reconstruction, written to ``out_dir``.

    Parameters
    ----------
    config : the run's :class:`~sfm_densify.config.DensifyConfig` (None: ``preset``).
    reconstruction : a COLMAP model folder (binary or text, or its parent holding ``0/``)
        or an in-memory ``pycolmap.Reconstruction``.
    image_dir : folder the COLMAP image names are relative to.
    out_dir : output folder (layout and safety rules in :mod:`sfm_densify.workspace`).
    overwrite : delete this tool's previous outputs in ``out_dir`` first instead of
        resuming them.
    progress : show a progress bar.
    preset, **options : a preset name and flat option overrides (when ``config`` is None,
        or on top of it).
    client : a ``distributed.Client``: the views are Dask tasks on its workers (which
        must see ``image_dir``); this process still holds the folder's lock and writes
        every file. The depth maps are the same as a local run's.

    A resumed run reuses a finished view only when its fingerprint (camera, pose,
    observations, image file, PNG scale) is unchanged and its depth file is readable,
    of the right shape and finite; other views are recomputed, each with a log line.

    Writes ``depth/``, ``cameras.json``, ``sparse/``, ``scene_stats.json``,
    ``views.jsonl``, ``run.json`` and the ``depth`` and ``settings`` parts of
    ``report.json``.

    Returns
    -------
    :class:`DepthStageResult`.

    Raises
    ------
    SceneError, ModelError, ConfigError, DensifyError : input or folder that cannot be
        used (the message names it), before any view is computed.
    EmptyResultError : no view could be densified (after writing the report).
    """
    cfg = _config(config, preset, options).resolved()
    image_dir, ws = Path(image_dir), Workspace(out_dir)
    if not image_dir.is_dir():
        raise SceneError(f"{image_dir}: image folder not found")
    rec, model_dir, rec_input = _load_reconstruction(reconstruction, cfg.depth.model_index)
    check_image_names(im.name for im in rec.images.values())
    # option files are checked before OUT is created or locked
    if cfg.depth.mask_dir is not None and not Path(cfg.depth.mask_dir).is_dir():
        raise ConfigError(f"option mask_dir (--mask-dir): {cfg.depth.mask_dir} is not a folder")
    listed = None
    if cfg.depth.image_list is not None:
        listed = set(read_image_list(cfg.depth.image_list, (im.name for im in rec.images.values() if im.has_pose)))
    inputs = [image_dir] + ([model_dir] if model_dir is not None else [])
    with ws.open(inputs):
        return _depth_stage(cfg, rec, rec_input, image_dir, ws, overwrite, progress, listed, client)


def _depth_stage(cfg: DensifyConfig, rec, rec_input: dict, image_dir: Path, ws: Workspace, overwrite: bool,
                 progress: bool, listed: Optional[set] = None, client=None) -> DepthStageResult:
    from tqdm import tqdm

    dcfg = cfg.depth
    scale = dcfg.scale_factor
    t_start = time.perf_counter()
    tracks = TrackTable.from_reconstruction(rec)
    stats = scene_depth_statistics(rec, tracks)
    previous = ws.prepare(cfg.depth_signature(), {**rec_input, "image_dir": str(image_dir.resolve())}, overwrite)
    # built here, before any view: a model file that cannot be used fails the run now
    stages = (make_prior(cfg), make_refiner(cfg))
    held = heldout_point_ids(rec.points3D.keys(), dcfg.holdout_fraction, dcfg.holdout_seed)
    # one PNG quantum for the whole run, from a robust maximum of the SfM depths, so that
    # an outlier point cannot zero every PNG and resumed views agree
    depth_unit = export.png_depth_unit(stats["p999_depth"] * scale)
    ws.write_json("depth/" + export.PNG_SCALE_FILE, export.png_scale_record(depth_unit, dcfg.units))

    all_entries = list(iter_views(rec, max_image_size=dcfg.max_image_size))
    entries = all_entries
    if listed is not None:
        entries = [e for e in all_entries if e[1] in listed]
    entries = entries if dcfg.max_views is None else entries[: dcfg.max_views]
    mv = _MultiViewSources(rec, all_entries, entries, image_dir, dcfg, tracks) if dcfg.multiview else None
    want_planes = dcfg.multiview and dcfg.mv_scene_planes > 0
    # gravity from every registered camera, so that a subset of views gets the same masks
    cam_up = (world_up([v.cam_from_world for v, _, _ in all_entries if v is not None])
              if dcfg.sky_mask or want_planes else None)
    up = cam_up if dcfg.sky_mask else None
    planes, ground = (_scene_planes(tracks, held, stats["median_depth"], dcfg.mv_scene_planes, cam_up)
                      if want_planes else (None, None))
    planes_digest = None if planes is None else _digest(np.round(planes.planes, 9), planes.heights, planes.up)
    records: dict[str, ViewRecord] = {}
    resumed: set[str] = set()
    usable: list[View] = []

    def finish(record: ViewRecord) -> None:
        records[record.name] = record
        ws.append_line(VIEWS_FILE, record_line(record))
        if record.status == SKIPPED:
            logger.warning("skipping %s: %s", record.name, record.reason)

    def items():
        """(is_job, payload) per view, in view order: a _ViewJob to compute, or a finished
        record (skipped, or resumed from the previous run)."""
        for view, name, reason in entries:
            if view is None:
                yield False, ViewRecord(name=name, status=SKIPPED, reason=reason)
                continue
            t0 = time.perf_counter()
            obs = observations(rec, view, exclude=held)
            mask_file = mask_path(dcfg.mask_dir, view.name) if dcfg.mask_dir is not None else None
            fingerprint = view_fingerprint(view, obs, image_dir / view.name, depth_unit, mask_file)
            if mv is not None:
                fingerprint["sources"] = mv.fingerprint(view)
            if planes is not None:
                fingerprint["planes"] = planes_digest
            if dcfg.sky_mask:  # None too: a view masked under an earlier up is recomputed
                fingerprint["sky_up"] = None if up is None else _digest(np.round(up, 9))
            t_obs = time.perf_counter() - t0
            npy, png = ws.depth_paths(name)
            old = previous.get(name)
            if old is not None and old.status == DONE and npy.exists():
                changed = _changed(old.fingerprint, fingerprint)
                problem = None if changed else _depth_file_problem(npy, view)
                if not changed and problem is None:
                    if not png.exists():
                        ws.write_bytes(png, export.encode_depth_png(np.load(npy), depth_unit))
                    yield False, (old, view)
                    continue
                logger.warning("recomputing %s: %s", name,
                               problem or f"its {', '.join(changed)} changed since the previous run")
            yield True, _ViewJob(view=view, name=name, obs=obs, fingerprint=fingerprint, mask_file=mask_file,
                                 sources=mv.sources.get(view.image_id, []) if mv is not None else [],
                                 t_obs=t_obs, sky_up=up, planes=planes)

    workers, threads = thread_plan(cfg.workers, len(entries))
    # stage objects given through the API cannot travel to other processes
    objects = not (isinstance(dcfg.prior, str) and isinstance(dcfg.refiner, str))
    if client is not None:
        if objects:
            raise ConfigError("a Dask client needs the prior and refiner given by name or file path, not as objects")
        # workers may start elsewhere: every path they read is absolute
        wcfg = cfg if dcfg.mask_dir is None else cfg.with_options(mask_dir=str(Path(dcfg.mask_dir).resolve()))
        setup = functools.partial(_DepthContext, wcfg, image_dir.resolve(), mv.views if mv is not None else {},
                                  depth_unit, scale, None)
    else:
        if workers > 1 and objects:
            logger.info("prior or refiner given as an object: the views run in this process (workers=1)")
            workers = 1
        setup = functools.partial(_DepthContext, cfg, image_dir, mv.views if mv is not None else {}, depth_unit,
                                  scale, stages if workers == 1 else None)
    bar = tqdm(total=len(entries), desc="depth", unit="view", disable=not progress)
    for payload, out in run_ordered(_compute_view, items(), setup=setup, workers=workers, threads=threads,
                                    client=client):
        bar.update(1)
        if not isinstance(payload, _ViewJob):
            if isinstance(payload, ViewRecord):
                finish(payload)
            else:
                old, view = payload
                records[old.name] = old
                resumed.add(old.name)
                usable.append(view)
            continue
        job, view, name = payload, payload.view, payload.name
        bar.set_postfix_str(name[-30:])
        if isinstance(out, JobFailed):
            out = _ViewOutcome(status=SKIPPED, reason=f"computing it failed twice: {out.reason}")
        if out.status == SKIPPED:
            finish(ViewRecord(name=name, status=SKIPPED, reason=out.reason, image_id=view.image_id,
                              sparse_points=out.sparse_points, behind_surface=out.behind_surface,
                              fingerprint=job.fingerprint))
            continue
        timings = out.timings
        if out.score_png is not None:
            ws.write_bytes(ws.photometric_path(name), out.score_png)
        t0 = time.perf_counter()
        ws.write_depth(name, out.depth, depth_unit, out.depth_png)
        timings["write"] = timings.pop("encode", 0.0) + time.perf_counter() - t0
        finish(ViewRecord(
            name=name, status=DONE, image_id=view.image_id, width=view.width, height=view.height,
            sparse_points=out.sparse_points, collisions=out.collisions, behind_surface=out.behind_surface,
            coverage=float((out.depth > 0).mean()),
            timings_s=timings, heldout=_heldout_score(rec, view, out.depth, held, scale) if held else None,
            fingerprint=job.fingerprint, multiview=out.mv_info, sky=out.sky))
        usable.append(view)
    bar.close()

    if usable:
        ws.write_json(CAMERAS_FILE, export.camera_records(usable, scale))
        ws.write_sparse_model(usable, scale)
    ids = {v.image_id: v.name for v in usable}
    neighbours = covisibility(rec, [v.image_id for v in usable], min_shared=MIN_SHARED_POINTS,
                              max_neighbours=STORED_NEIGHBOURS, tracks=tracks)
    ws.write_json(SCENE_STATS_FILE, {
        "units": dcfg.units, "scale": scale, "sfm_depth_statistics": stats,
        "sfm_depth_statistics_units": "SfM units",
        "neighbours": {ids[i]: [[ids[j], n] for j, n in nb] for i, nb in neighbours.items()},
        # SfM units, world frame: for fusion's ground fill (--ground-fill); None: no plane
        # bounds the scene from below (or no scene planes: the fast preset)
        "ground": None if ground is None else ground.to_record(),
    })
    totals = depth_totals(records, resumed, time.perf_counter() - t_start)
    if dcfg.sky_mask:
        shares = [r.sky for r in records.values() if r.sky is not None]
        totals["sky"] = {"up": None if up is None else [float(x) for x in up],
                         "mean_share": float(np.mean(shares)) if shares else None}
    ws.update_report(units=dcfg.units, scale=scale, scene=stats, settings=_settings(cfg), depth=totals)
    if not usable:
        raise EmptyResultError(f"no usable view in the reconstruction: all {len(records)} skipped (reasons in "
                               f"{ws / REPORT_FILE})")
    return DepthStageResult(out_dir=ws.root, views=records, totals=totals, resumed=resumed)


@dataclass
class _ViewJob:
    """What a worker needs to compute one view (picklable)."""

    view: View
    name: str
    obs: tuple
    fingerprint: dict
    mask_file: Optional[Path]
    sources: list
    t_obs: float = 0.0
    sky_up: Optional[np.ndarray] = None
    planes: Optional[object] = None  # multiview.ScenePlanes


@dataclass
class _ViewOutcome:
    """One view's result as a worker returns it: the depth (output units, masked) with its
    PNG encoded, or a skip with its reason."""

    status: str
    reason: Optional[str] = None
    sparse_points: Optional[int] = None
    collisions: Optional[int] = None
    behind_surface: Optional[int] = None
    depth: Optional[np.ndarray] = None
    depth_png: Optional[bytes] = None
    score_png: Optional[bytes] = None
    mv_info: Optional[dict] = None
    sky: Optional[float] = None
    timings: dict = field(default_factory=dict)


class _DepthContext:
    """A process's stages for the depth stage: prior, refiner and the source images."""

    def __init__(self, cfg: DensifyConfig, image_dir: Path, source_views: dict, depth_unit: float, scale: float,
                 stages: Optional[tuple] = None):
        self.cfg, self.image_dir, self.depth_unit, self.scale = cfg, image_dir, depth_unit, scale
        self.prior, self.refiner = stages if stages is not None else (make_prior(cfg), make_refiner(cfg))
        self.sources = _SourceImages(source_views, image_dir, 4 * cfg.depth.mv_sources + 4)


def _compute_view(ctx: _DepthContext, job: _ViewJob) -> _ViewOutcome:
    """Image, mask, sparse depth, prior, alignment, refinement and the multi-view stage of
    one view; the PNGs encoded. Runs in a worker or in the calling process."""
    dcfg, view, name = ctx.cfg.depth, job.view, job.name
    t0 = time.perf_counter()
    try:
        image = load_view_image(view, ctx.image_dir)
        mask = load_view_mask(view, dcfg.mask_dir) if job.mask_file is not None else None
    except SceneError as exc:
        return _ViewOutcome(status=SKIPPED, reason=str(exc))
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    obs = _observations_in_mask(job.obs, mask) if mask is not None else job.obs
    n_behind = 0
    if dcfg.behind_surface_ratio > 0:
        behind = behind_surface(obs[0], obs[1], obs[3], float(np.hypot(view.width, view.height)),
                                ratio=dcfg.behind_surface_ratio)
        n_behind = int(behind.sum())
        if n_behind:
            obs = tuple(a[~behind] for a in obs)
    sparse = sparse_depth_from_observations(obs, view.height, view.width)
    t_sparse = time.perf_counter() - t0 + job.t_obs
    if sparse.count < dcfg.min_points:
        dropped = f" ({n_behind} more dropped as seen through a surface)" if n_behind else ""
        return _ViewOutcome(status=SKIPPED, sparse_points=sparse.count, behind_surface=n_behind,
                            reason=f"{sparse.count} SfM point(s) observed{dropped}, fewer than "
                                   f"min_points={dcfg.min_points}")
    try:
        vd = densify_view(image, sparse, view.K, prior=ctx.prior, refiner=ctx.refiner,
                          alignment=dcfg.alignment, lam=dcfg.lam)
    except StageOutputError as exc:
        return _ViewOutcome(status=SKIPPED, sparse_points=sparse.count, reason=f"{exc} (view {name})")
    timings = {"load": t_load, "sparse": t_sparse, **vd.timings}
    depth_sfm, mv_info, score_png, sky_share = vd.depth, None, None, None
    if dcfg.sky_mask:
        t0 = time.perf_counter()
        sky = sky_mask(image, sparse.uv, view.K, view.cam_from_world, job.sky_up,
                       SkyParams(max_texture=dcfg.sky_max_texture, min_blue=dcfg.sky_min_blue))
        depth_sfm = np.where(sky, np.float32(0), depth_sfm)  # before the multi-view stage: it skips them
        sky_share = float(sky.mean())
        timings["sky"] = time.perf_counter() - t0
    if dcfg.multiview:
        t0 = time.perf_counter()
        judged = _confirms_beyond_reach(dcfg) and vd.extrapolation is not None
        # the distinctness is needed only where some pixel lies beyond the reach
        depth_sfm, score, distinct, mv_info = ctx.sources.refine(
            view, image, depth_sfm, sparse.depth, ctx.cfg, job.sources, job.planes,
            distinct=judged and bool(beyond_reach(vd.extrapolation, dcfg).any()))
        if judged:
            depth_sfm, n_beyond = drop_unconfirmed(depth_sfm, score, vd.extrapolation, dcfg, keep=mask,
                                                   distinct=distinct)
            score = np.where(depth_sfm > 0, score, np.float32(0))
            mv_info["beyond_reach"] = n_beyond / depth_sfm.size
        score_png = export.encode_png(np.round(score * 255).astype(np.uint8))
        timings["multiview"] = time.perf_counter() - t0
    if mask is not None:
        depth_sfm = np.where(mask, depth_sfm, 0).astype(np.float32)
    depth = np.ascontiguousarray(depth_sfm * np.float32(ctx.scale), dtype=np.float32)
    t0 = time.perf_counter()
    depth_png = export.encode_depth_png(depth, ctx.depth_unit)
    timings["encode"] = time.perf_counter() - t0
    return _ViewOutcome(status=DONE, sparse_points=sparse.count, collisions=sparse.n_collisions,
                        behind_surface=n_behind, depth=depth,
                        depth_png=depth_png, score_png=score_png, mv_info=mv_info, sky=sky_share, timings=timings)


#: scene planes: at most this many SfM points (evenly spaced) go into the RANSAC
PLANE_MAX_POINTS = 20000


def _scene_planes(tracks: TrackTable, held: set, median_depth: float, max_planes: int, up=None):
    """:class:`~sfm_densify.multiview.ScenePlanes` (world, SfM units) of the points not
    withheld, preferring those seen by 3 or more images (better triangulated) when there
    are enough of them; ``up``: the cameras' up axis or None. Also returns the scene's
    :class:`~sfm_densify.fusion.GroundPlane` (SfM units; None without a ground plane)."""
    from .fusion import ground_plane
    from .multiview import PLANE_TOL, lowest_level_plane, scene_planes

    keep = ~np.isin(tracks.point_ids, np.fromiter(held, np.int64, len(held)))
    long = keep & (np.diff(tracks.point_start) >= 3)
    X = tracks.xyz[long if long.sum() >= 200 else keep]
    X = X[:: max(1, int(np.ceil(len(X) / PLANE_MAX_POINTS)))]
    tol = PLANE_TOL * float(median_depth)
    planes = scene_planes(X, tol, max_planes=max_planes, up=up)
    logger.info("multi-view stage: %d scene plane(s) from %d SfM points", len(planes), len(X))
    level = lowest_level_plane(planes.planes, X, up, tol) if up is not None else None
    ground = None if level is None else ground_plane(X, level[0], level[1], tol)
    return planes, ground


def multiview_params(d: DepthConfig) -> MultiViewParams:
    """The multi-view stage's :class:`~sfm_densify.multiview.MultiViewParams` from the
    depth options: ``--mv-window`` is the last round's and the long-range propagation's
    window, the first round and the refinement use 2 more."""
    from .multiview import MultiViewParams

    rounds = len(MultiViewParams.round_scales)
    return MultiViewParams(window=d.mv_window + 2,
                           distinct_factors=BEYOND_REACH_DISTINCT_FACTORS if _confirms_beyond_reach(d) else (),
                           round_windows=(d.mv_window + 2,) + (d.mv_window,) * (rounds - 1),
                           full_window=d.mv_window + 4, prior_weight=d.mv_prior_weight,
                           sweep_planes=d.mv_sweep_planes, view_planes=d.mv_view_planes,
                           long_range_passes=d.mv_long_range_passes, long_range_window=d.mv_window,
                           thin_random=d.mv_thin_random)


class _MultiViewSources:
    """Source selection of the multi-view stage (in the coordinating process)."""

    def __init__(self, rec, all_entries, entries, image_dir: Path, dcfg, tracks=None):
        from .multiview import select_sources

        self.views = {v.image_id: v for v, _, _ in all_entries if v is not None}
        self.image_dir = image_dir
        wanted = [v.image_id for v, _, _ in entries if v is not None]
        self.sources = select_sources(rec, wanted, dcfg.mv_sources, candidates=list(self.views), tracks=tracks)

    def fingerprint(self, view: View) -> str:
        parts = []
        for i in self.sources.get(view.image_id, []):
            v = self.views[i]
            try:
                st = (self.image_dir / v.name).stat()
                stamp = (st.st_size, st.st_mtime_ns)
            except OSError:
                stamp = "missing"
            parts.append((v.name, v.source_camera_record(), stamp))
            parts.append(np.asarray(v.cam_from_world, dtype=np.float64))
        return _digest(*parts)


class _SourceImages:
    """A small cache of grey source images, and the multi-view refinement of one view."""

    def __init__(self, views: dict, image_dir: Path, cache_size: int):
        self.views, self.image_dir, self._cache_size = views, image_dir, cache_size
        self._grey: dict[int, np.ndarray] = {}

    def _source(self, image_id: int):
        from .multiview import SourceView, to_grey

        if image_id not in self._grey:
            v = self.views[image_id]
            self._grey[image_id] = to_grey(load_view_image(v, self.image_dir))
            while len(self._grey) > self._cache_size:
                self._grey.pop(next(iter(self._grey)))
        else:
            self._grey[image_id] = self._grey.pop(image_id)
        v = self.views[image_id]
        return SourceView(self._grey[image_id], v.K, v.cam_from_world)

    def refine(self, view: View, image: np.ndarray, depth: np.ndarray, sparse_depth: np.ndarray,
               cfg: DensifyConfig, source_ids: list, planes=None, distinct: bool = True):
        """(refined depth (SfM units), photometric score, distinctness of its cost
        minimum or None (:attr:`~sfm_densify.multiview.MultiViewResult.distinct`; not
        measured with ``distinct`` False), report entry)."""
        from .multiview import refine_depth

        sources, names, problems = [], [], []
        for i in source_ids:
            try:
                sources.append(self._source(i))
                names.append(self.views[i].name)
            except SceneError as exc:
                problems.append(str(exc))
        if not sources:
            note = "no usable neighbouring view (too few shared SfM points or triangulation angles out of range)"
            if problems:
                note = "no neighbouring image could be read: " + "; ".join(problems)
            logger.warning("multi-view stage: %s keeps its input depth: %s", view.name, note)
            return depth, np.zeros(depth.shape, np.float32), None, {"sources": [], "note": note}
        params = multiview_params(cfg.depth)
        if not distinct:
            params = replace(params, distinct_factors=())
        res = refine_depth(image, depth, view.K, view.cam_from_world, sources, params,
                           sparse_depth=sparse_depth, planes=planes)
        info = {"sources": names, "textured": res.info.get("textured_share"), "planes": res.info.get("planes", 0),
                "view_planes": res.info.get("view_planes", 0)}
        if problems:
            info["note"] = "unreadable neighbours left out: " + "; ".join(problems)
        return res.depth, res.score, res.distinct, info


def _settings(cfg: DensifyConfig) -> dict:
    """The flat options, JSON-ready (model objects by name)."""
    out = {}
    for k, v in cfg.flat().items():
        if not (v is None or isinstance(v, (str, int, float, bool))):
            v = getattr(v, "name", str(v))
        out[k] = v
    out["preset"] = cfg.preset
    return out


# ---------------------------------------------------------------------------- fusion stage


def fuse_stage(config: Optional[DensifyConfig], out_dir: Path | str, *, image_dir: Optional[Path | str] = None,
               progress: bool = True, preset: str = "default", client=None, **options) -> FuseStageResult:
    """Fuse the depth maps of a folder into ``fused.ply`` and ``mesh.ply``.

    Parameters
    ----------
    config : the run's config (only its fusion part and device are used; None: ``preset``).
    out_dir : a folder with ``cameras.json`` and ``depth/<image name>.npy`` (output units),
        such as :func:`depth_stage` writes.
    image_dir : where the original images are, for colours; default: the one recorded in
        ``run.json``. Without images the cloud has no colours (logged).
    progress : show a progress bar.
    client : a ``distributed.Client``: the tiles of a tiled fusion are Dask tasks on its
        workers (which must see ``out_dir``); the result is the same as a local run's.

    The TSDF voxel size and ``depth_max`` come from ``scene_stats.json`` (the SfM depth
    statistics), or, for a folder without it, from the depth maps themselves: the
    median and 98th percentile of their valid depths and the median focal length; the
    consistency check then has no neighbours (logged). Writes ``confidence/`` and then,
    together (see :meth:`~sfm_densify.workspace.Workspace.commit`), ``fused.ply``,
    ``mesh.ply`` and the ``fusion`` part of ``report.json``.

    Raises
    ------
    DensifyError : the folder has no ``cameras.json`` or no depth map.
    EmptyResultError : nothing was fused (0 points).
    """
    cfg = _config(config, preset, options)
    ws = Workspace(out_dir)
    with ws.open():
        return _fuse_stage(cfg, ws, image_dir, progress, client)


#: points the preview draws of a streamed cloud (an evenly spaced subset)
PREVIEW_POINTS = 300_000


def _read_cloud(ply: Path):
    """A streamed fused.ply back as a legacy point cloud (for the exports, which need it whole)."""
    import open3d as o3d

    return o3d.io.read_point_cloud(str(ply))


def _fuse_stage(cfg: DensifyConfig, ws: Workspace, image_dir, progress: bool, client=None) -> FuseStageResult:
    import json

    fcfg = cfg.fusion
    cameras = ws.read_json(CAMERAS_FILE)
    if not cameras:
        raise DensifyError(f"{ws / CAMERAS_FILE}: missing or empty; fuse needs the cameras written "
                           "beside the depth maps (run the depth stage first)")
    check_image_names(cameras)
    try:
        views = {name: view_from_record(name, rec) for name, rec in cameras.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise DensifyError(f"{ws / CAMERAS_FILE}: malformed camera record ({exc})") from exc
    names = [n for n in views if ws.depth_paths(n)[0].exists()]
    if not names:
        raise DensifyError(f"{ws / 'depth'}: no depth map of any view in {CAMERAS_FILE}")
    missing = len(views) - len(names)
    if missing:
        logger.warning("%d view(s) of %s have no depth map and are left out", missing, CAMERAS_FILE)

    def load_depth(name: str) -> np.ndarray:
        npy = ws.depth_paths(name)[0]
        problem = _depth_file_problem(npy, views[name])
        if problem:
            raise DensifyError(f"{problem}; run the depth stage again to recompute it")
        return np.load(npy)

    stats_file = ws.read_json(SCENE_STATS_FILE)
    if stats_file and "sfm_depth_statistics" in stats_file:
        params = fusion_params_from_stats(stats_file["sfm_depth_statistics"], scale=float(stats_file["scale"]),
                                          voxel_size=fcfg.voxel_size, depth_max=fcfg.depth_max,
                                          weight_threshold=fcfg.weight_threshold)
        stored = stats_file.get("neighbours", {})
        source = "SfM depth statistics (scene_stats.json)"
    else:
        params = fusion_params_from_depths([(views[n].K, load_depth(n)) for n in names],
                                           voxel_size=fcfg.voxel_size, depth_max=fcfg.depth_max,
                                           weight_threshold=fcfg.weight_threshold)
        stored = {}
        source = "the depth maps (no scene_stats.json)"
        logger.warning("%s: no %s; voxel size and depth_max come from the depth maps, and the "
                       "consistency check has no neighbours", ws.root, SCENE_STATS_FILE)
    available = set(names)
    k = fcfg.consistency_views
    neighbours = {n: [m for m, _ in stored.get(n, []) if m in available][:k] if k > 0 else [] for n in names}

    if image_dir is None:
        run = ws.read_json(RUN_FILE, {}) or {}
        image_dir = (run.get("inputs") or {}).get("image_dir") if isinstance(run.get("inputs"), dict) else None
    image_dir = Path(image_dir) if image_dir else None
    if image_dir is None or not image_dir.is_dir():
        logger.warning("no image folder%s: the fused cloud has no colours",
                       f" at {image_dir}" if image_dir else "")
        image_dir = None

    def load_color(name: str) -> Optional[np.ndarray]:
        if image_dir is None:
            return None
        try:
            return load_view_image(views[name], image_dir)
        except SceneError:
            return None

    def write_confidence(name: str, confidence: np.ndarray) -> None:
        ws.write_bytes(ws.confidence_path(name), export.encode_png(confidence_png(confidence)))

    def load_score(name: str) -> Optional[np.ndarray]:
        p = ws.photometric_path(name)
        if not p.exists():
            return None
        from .imageio import read_png

        score = read_png(p)
        if score.shape != (views[name].height, views[name].width):
            logger.warning("%s: wrong size %s, ignored", p, score.shape)
            return None
        return score.astype(np.float32) / 255.0

    from .geometry import camera_center

    centers = {n: camera_center(views[n].cam_from_world) for n in names}
    # the triangulation angle is measured against the views that check the pixel: a depth
    # they cannot constrain is not trusted because some far-away view could have
    # far from the origin (georeferenced scenes) Open3D's float32 grid would lose precision:
    # fuse in a frame shifted by a whole-unit origin, shift the results back in float64
    origin = fusion_origin([centers[n] for n in names])
    angle_centers = {n: (np.array([centers[m] for m in neighbours[n]] or np.zeros((0, 3))).reshape(-1, 3) - origin)
                     for n in names}
    rule = FilterRule(min_support=fcfg.min_support, consistency_tol=fcfg.consistency_tol,
                      visibility=fcfg.visibility_filter, free_space_tol=fcfg.free_space_tol,
                      min_triangulation_deg=fcfg.min_triangulation_deg, single_view_twice=fcfg.single_view_twice,
                      single_view_score=fcfg.single_view_score, ground_fill=fcfg.ground_fill,
                      ground_fill_score=fcfg.ground_fill_score)
    ground = None
    if fcfg.ground_fill and stats_file and stats_file.get("ground") is not None:
        try:
            ground = GroundPlane.from_record(stats_file["ground"]).scaled(float(stats_file["scale"])).shifted(origin)
        except (KeyError, TypeError, ValueError) as exc:
            raise DensifyError(f"{ws / SCENE_STATS_FILE}: malformed ground record ({exc}); run the depth "
                               "stage again") from exc
    elif fcfg.ground_fill and stats_file and "ground" not in stats_file:
        # written before the ground was recorded: the depth stage adds it (resuming every view)
        logger.warning("%s: no ground record (written by an earlier version): no ground fill; run the depth "
                       "stage again (finished views are resumed) to add it", ws / SCENE_STATS_FILE)
    # a tiled run streams its surface to fused.ply and mesh.ply instead of holding it
    writer = PlyStreamWriter(ws / "fused.ply", (ws / "mesh.ply") if fcfg.mesh else None, origin=origin,
                             double=bool(np.any(origin)))
    assembler = TileAssembler(writer.add_vertices, writer.add_faces)
    scratch = ws.state_dir / "fusion-scratch"
    shutil.rmtree(scratch, ignore_errors=True)  # left by a killed run
    try:
        outcome = fuse_views([FusionView(n, views[n].K, shift_pose(views[n].cam_from_world, origin)) for n in names],
                             params,
                             load_depth=load_depth, load_color=load_color, neighbours=neighbours, rule=rule,
                             load_score=load_score, angle_centers=angle_centers, write_confidence=write_confidence,
                             device=cfg.device, progress=progress, tile_voxels=fcfg.tile_size,
                             scratch_dir=scratch, tile_sink=assembler, with_faces=fcfg.mesh, workers=cfg.workers,
                             client=client, ground=ground)
    except BaseException:
        writer.discard()
        raise
    streamed = outcome.point_cloud is None
    staged_files = writer.finish() if streamed else {}
    if not streamed:
        writer.discard()
    try:
        if np.any(origin) and not streamed:
            shift_geometry(outcome.point_cloud, outcome.mesh, origin)
        t0 = time.perf_counter()
        units = stats_file.get("units") if stats_file else None
        summary = {
            "params": {"voxel_size": params.voxel_size, "trunc_voxels": params.trunc_voxels,
                       "depth_max": params.depth_max, "weight_threshold": params.weight_threshold,
                       "block_resolution": params.block_resolution},
            "params_from": source, "units": units or "units of the depth maps",
            "origin": origin.tolist(),
            "consistency_views": k, "rule": asdict(rule),
            "ground": None if ground is None else stats_file["ground"],  # SfM units
            "mesh": fcfg.mesh, "views": len(names), "fused_points": outcome.fused_points, "tiles": outcome.tiles,
            "blocks": outcome.blocks, "pruned_blocks": outcome.pruned_blocks,
            "points_streamed": streamed,
            "mesh_vertices": writer.n_vertices if streamed else len(outcome.mesh.vertices),
            "mesh_triangles": writer.n_faces if streamed else len(outcome.mesh.triangles),
            "per_view": outcome.view_stats,
            "timings_s": dict(outcome.timings_s),
        }
        files, staged = {}, {str(final.relative_to(ws.root)): tmp for final, tmp in staged_files.items()}
        if not streamed:
            files["fused.ply"] = export.point_cloud_ply(outcome.point_cloud)
        if streamed and fcfg.mesh and (fcfg.mesh_clean or fcfg.mesh_decimate is not None or fcfg.mesh_smooth):
            logger.warning("--mesh-clean, --mesh-decimate and --mesh-smooth need the whole mesh in memory: not applied "
                           "to the streamed mesh of a tiled fusion (%d tiles)", outcome.tiles)
            summary["mesh_post"] = "not applied (tiled fusion streams the mesh)"
        if fcfg.mesh and not streamed:
            mesh = outcome.mesh
            if fcfg.mesh_clean or fcfg.mesh_decimate is not None or fcfg.mesh_smooth:
                mesh, summary["mesh_post"] = clean_mesh(mesh, decimate_faces=fcfg.mesh_decimate, clean=fcfg.mesh_clean,
                                                        smooth_iterations=fcfg.mesh_smooth)
                summary["mesh_vertices"], summary["mesh_triangles"] = len(mesh.vertices), len(mesh.triangles)
            files["mesh.ply"] = export.mesh_ply(mesh)
        summary["timings_s"]["encode"] = time.perf_counter() - t0
        report = ws.read_json(REPORT_FILE, {}) or {}
        report["fusion"] = summary
        files[REPORT_FILE] = (json.dumps(report, indent=2) + "\n").encode()
        ws.commit(files, remove=[] if fcfg.mesh else ["mesh.ply"], staged=staged)
        fused = ws / "fused.ply"
        if fcfg.preview and summary["fused_points"] > 0:
            from .preview import cloud_views, in_view, write_preview

            t0 = time.perf_counter()
            # only the points the preview's two cameras can see (at most PREVIEW_POINTS,
            # evenly spaced), read from the file where the cloud is too big to hold
            cams = [views[n] for n in cloud_views(names)]

            def seen(p: np.ndarray) -> np.ndarray:
                return np.any([in_view(p, c.K, c.cam_from_world, c.height, c.width, params.depth_max)
                               for c in cams], axis=0)

            if streamed:
                points, colors = export.read_ply_vertices(fused, PREVIEW_POINTS, keep=seen)
            else:
                pcd = outcome.point_cloud
                points, colors = np.asarray(pcd.points), (np.asarray(pcd.colors) if pcd.has_colors() else None)
                keep = np.flatnonzero(seen(points))
                keep = keep[::max(1, int(np.ceil(len(keep) / PREVIEW_POINTS)))]
                points, colors = points[keep], (colors[keep] if colors is not None else None)
            try:
                write_preview(ws.root, image_dir, points=points, colors=colors)
            except (SfmDensifyError, OSError, ValueError) as exc:  # a picture never fails a finished run
                logger.warning("no preview.jpg: %s", exc)
            summary["timings_s"]["preview"] = time.perf_counter() - t0
            ws.update_report(fusion=summary)
        formats = parse_formats(fcfg.export)
        if formats and summary["fused_points"] > 0:
            t0 = time.perf_counter()
            pcd = outcome.point_cloud if not streamed else _read_cloud(fused)
            formats_writer = FormatWriter(ws, views, names, load_depth, load_color, np.asarray(pcd.points),
                                          np.asarray(pcd.colors) if pcd.has_colors() else None, neighbours)
            done = {}
            for fmt in formats:
                done[fmt] = formats_writer.colmap() if fmt == "colmap" else formats_writer.nerfstudio() \
                    if fmt == "nerfstudio" else formats_writer.gaussian_splatting(fcfg.gs_points)
            summary["exports"] = {**done, "seconds": time.perf_counter() - t0}
            ws.update_report(fusion=summary)
        if summary["fused_points"] == 0:
            raise EmptyResultError(
                f"nothing was fused: 0 points in {fused} (no surface seen by more than "
                f"{params.weight_threshold:g} view(s); see {ws / REPORT_FILE})")
        return FuseStageResult(out_dir=ws.root, fused_ply=fused, mesh_ply=ws / "mesh.ply" if fcfg.mesh else None,
                               summary=summary)
    finally:
        for tmp in staged_files.values():  # renamed by the commit; left only by an error before it
            tmp.unlink(missing_ok=True)


# ---------------------------------------------------------------------------- both


def densify(sparse_dir: Union[Path, str, pycolmap.Reconstruction], image_dir: Path | str, out_dir: Path | str, *,
            config: Optional[DensifyConfig] = None, preset: str = "default", overwrite: bool = False,
            progress: bool = True, client=None, **options) -> Result:
    """Densify a COLMAP reconstruction: per-view metric depth, fused point cloud and mesh.

    Parameters
    ----------
    sparse_dir : COLMAP model folder (binary or text), its parent holding ``0/``, or an
        in-memory ``pycolmap.Reconstruction``.
    image_dir : folder the COLMAP image names are relative to.
    out_dir : output folder (layout and safety rules in :mod:`sfm_densify.workspace`).
    config : a :class:`~sfm_densify.config.DensifyConfig`; None builds one from ``preset``.
    preset : preset name ("default", "fast").
    overwrite : discard a previous run in ``out_dir`` instead of resuming it.
    progress : show progress bars.
    client : a ``distributed.Client`` (the ``[cluster]`` extra): per-view depth tasks,
        then tile-fusion tasks, run on its workers, which must see ``image_dir`` and
        ``out_dir``; this process holds the folder's lock and writes every output. The
        outputs equal a local run's.
    **options : flat option overrides (see :mod:`sfm_densify.config`), e.g. ``lam=2``.

    The output folder is locked for the whole run (both stages).

    Returns
    -------
    :class:`Result`. Raises :class:`~sfm_densify.errors.SfmDensifyError` subclasses with a
    one-line message naming the file or option when the input cannot be used.
    """
    cfg = _config(config, preset, options)
    ws = Workspace(out_dir)
    inputs = [Path(image_dir)]
    if not isinstance(sparse_dir, pycolmap.Reconstruction):
        inputs.append(find_model_dir(sparse_dir, cfg.depth.model_index))
    with ws.open(inputs):
        depth = depth_stage(cfg, sparse_dir, image_dir, ws.root, overwrite=overwrite, progress=progress,
                            client=client)
        fused = fuse_stage(cfg, ws.root, image_dir=image_dir, progress=progress, client=client)
        report = ws.read_json(REPORT_FILE, {})
    return Result(out_dir=ws.root, fused_ply=fused.fused_ply, mesh_ply=fused.mesh_ply, report=report,
                  views=depth.views)
