"""The pipeline: stream views through sparse depth, prior, alignment and refinement,
write each view's depth as it finishes, then fuse all finished views.

``densify(sparse_dir, image_dir, out_dir, **options)`` is the whole product;
:func:`densify_view` is the per-view step over arrays, for use inside other tools.
A run over a folder that already holds finished views with the same options
reuses them (resume); ``overwrite=True`` starts afresh.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from . import export
from .align import global_align, poisson_align
from .metrics import depth_metrics
from .priors import Prior, PriorOutput, default_prior, relative_depth_from_prior
from .refine import PassThroughRefiner, Refiner
from .scene import SceneError, View, iter_views, load_view_image, read_reconstruction, scene_depth_statistics
from .sparse import SparseDepth, heldout_point_ids, observations, sparse_depth_for_view

logger = logging.getLogger(__name__)

#: Options of :func:`densify` and their defaults. Lengths are in output units
#: (SfM units, or metres when ``scale`` is given) unless said otherwise.
DEFAULT_OPTIONS: dict[str, Any] = dict(
    prior=None,                # "planar" (embedded, no model file), an ONNX model path/name, or a
                               # Prior; None = $SFM_DENSIFY_PRIOR_MODEL if set, else "planar"
    refiner=None,              # "none" (pass-through), an ONNX model path/name, or a Refiner;
                               # None = $SFM_DENSIFY_REFINER_MODEL if set, else "none"
    prior_sha256=None,         # expected sha256 of the prior model file
    refiner_sha256=None,       # expected sha256 of the refiner model file
    alignment="poisson",       # "poisson", "global" or "lwlr"
    lam=1.0,                   # Poisson data-term weight per sparse point
    holdout_fraction=0.0,      # share of SfM tracks withheld from the input and scored
    holdout_seed=0,            # seed of the holdout split
    min_points=3,              # views with fewer sparse points are skipped
    max_image_size=-1,         # longest side of the undistorted views in pixels, -1 = native
    scale=None,                # metres per SfM unit; None = outputs in SfM units
    voxel_size=None,           # TSDF voxel edge (output units); None = from SfM depth statistics
    depth_max=None,            # TSDF maximum depth (output units); None = from SfM statistics
    weight_threshold=1.0,      # TSDF extraction: accumulated weight (views) strictly above this
    consistency_views=4,       # neighbours (most shared SfM points) each depth is checked against
    min_support=0,             # pixels fused only if this many neighbours agree (0 = fuse all)
    consistency_tol=0.02,      # relative depth difference under which a neighbour agrees
    device="auto",             # "cpu", "cuda" or "auto" for TSDF fusion and ONNX sessions
    mesh=True,                 # write OUT/mesh.ply
    max_views=None,            # process only the first N views (by name), None = all
)

#: Options that change the per-view depth: a resumed run must share them.
_DEPTH_OPTIONS = ("prior", "refiner", "alignment", "lam", "holdout_fraction", "holdout_seed",
                  "min_points", "max_image_size", "scale")

_OUTPUTS = ("depth", "confidence", "sparse", "fused.ply", "mesh.ply", "report.json", "run.json", "cameras.json")


class DensifyError(RuntimeError):
    """A run cannot proceed; the message says which file or option is wrong."""


@dataclass
class Result:
    """What a run produced.

    Attributes
    ----------
    out_dir : the output folder.
    fused_ply, mesh_ply : paths of the fused point cloud and mesh (None if not written).
    report : the content of ``OUT/report.json``.
    """

    out_dir: Path
    fused_ply: Optional[Path]
    mesh_ply: Optional[Path]
    report: dict = field(default_factory=dict)

    @property
    def views(self) -> dict:
        return self.report.get("views", {})

    def depth_path(self, image_name: str) -> Path:
        return export.depth_paths(self.out_dir, image_name)[0]


@dataclass
class ViewDepth:
    """Per-view result: depth (H, W) float32 in SfM units (0 = none), coarse depth, timings (s)."""

    depth: np.ndarray
    coarse: np.ndarray
    timings: dict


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
    """
    t = {}
    t0 = time.perf_counter()
    prior_out: PriorOutput = prior.predict(image, sparse.depth)
    if prior_out.values.shape != sparse.depth.shape:
        raise DensifyError(
            f"prior {prior.name!r} returned {prior_out.values.shape}, expected {sparse.depth.shape}")
    t["prior"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rel, valid = relative_depth_from_prior(prior_out, sparse.depth, sparse.weights)
    if alignment == "poisson":
        coarse = poisson_align(rel, sparse.depth, weights=sparse.weights, valid=valid, lam=lam)
    elif alignment == "global":
        a, b = global_align(rel, sparse.depth, weights=sparse.weights, valid=valid)
        coarse = np.where(valid, np.maximum(a * rel + b, 0), 0).astype(np.float32)
    elif alignment == "lwlr":
        from .align import lwlr_align

        coarse = lwlr_align(rel, sparse.depth, valid=valid).astype(np.float32)
    else:
        raise ValueError(f"unknown alignment {alignment!r} (poisson, global, lwlr)")
    t["align"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    refined = refiner.refine(image, sparse.depth, coarse, K).depth
    depth = np.where(valid & np.isfinite(refined) & (refined > 0), refined, 0).astype(np.float32)
    t["refine"] = time.perf_counter() - t0
    return ViewDepth(depth=depth, coarse=coarse, timings=t)


def _providers(device: str) -> Optional[list[str]]:
    """onnxruntime execution providers for a device choice (None = the loader's default)."""
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device == "cuda":
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return None


def _resolve_spec(spec, env_var: str, builtin: str):
    """An explicit choice wins; else the environment variable; else the built-in stage."""
    if spec is None:
        return os.environ.get(env_var) or builtin
    return spec


def _make_prior(options: dict) -> Prior:
    spec = options["prior"]
    if spec == "planar":
        return default_prior()
    if not isinstance(spec, (str, Path)):
        return spec  # a Prior object given through the API
    from .models import load_prior

    return load_prior(spec, sha256=options["prior_sha256"], providers=_providers(options["device"]))


def _make_refiner(options: dict) -> Refiner:
    spec = options["refiner"]
    if spec == "none":
        return PassThroughRefiner()
    if not isinstance(spec, (str, Path)):
        return spec
    from .models import load_refiner

    return load_refiner(spec, sha256=options["refiner_sha256"], providers=_providers(options["device"]))


def _run_signature(options: dict, sparse_dir: Path, image_dir: Path) -> dict:
    sig = {k: (str(options[k]) if isinstance(options[k], Path) else options[k]) for k in _DEPTH_OPTIONS}
    for k in ("prior", "refiner"):
        if not isinstance(sig[k], (str, type(None))):
            sig[k] = getattr(sig[k], "name", type(sig[k]).__name__)
    sig["sparse_dir"] = str(Path(sparse_dir).resolve())
    sig["image_dir"] = str(Path(image_dir).resolve())
    return sig


def _prepare_out_dir(out_dir: Path, signature: dict, overwrite: bool) -> dict:
    """Create or reuse the output folder; return the previous report's views to reuse."""
    out_dir.mkdir(parents=True, exist_ok=True)
    run_file = out_dir / "run.json"
    if overwrite:
        for name in _OUTPUTS:
            p = out_dir / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    elif run_file.exists():
        try:
            previous = json.loads(run_file.read_text())["signature"]
        except (ValueError, KeyError) as exc:
            raise DensifyError(f"{run_file}: unreadable ({exc}); use --overwrite to start afresh") from exc
        if previous != signature:
            diff = sorted(k for k in set(previous) | set(signature) if previous.get(k) != signature.get(k))
            raise DensifyError(
                f"{out_dir} holds a previous run with other options ({', '.join(diff)}); "
                "use --overwrite to replace it or choose another output folder")
    elif any((out_dir / n).exists() for n in ("depth", "fused.ply", "report.json")):
        raise DensifyError(f"{out_dir} holds files that are not from sfm-densify; use --overwrite")
    export.write_json(run_file, {"signature": signature, "version": 1})
    report_file = out_dir / "report.json"
    if report_file.exists() and not overwrite:
        try:
            return json.loads(report_file.read_text()).get("views", {})
        except ValueError:
            logger.warning("%s: unreadable, finished views are kept but their statistics are lost", report_file)
    return {}


def _heldout_metrics(rec, view: View, depth: np.ndarray, held: set[int], scale: float) -> dict:
    """REL and delta1 of a view's depth at the withheld tracks it observed."""
    uv, z, _, _, _ = observations(rec, view, only=held)
    if len(z) == 0:
        return {"n": 0}
    col = np.floor(uv[:, 0]).astype(int)
    row = np.floor(uv[:, 1]).astype(int)
    ok = (col >= 0) & (col < view.width) & (row >= 0) & (row < view.height)
    pred = np.zeros(len(z))
    pred[ok] = depth[row[ok], col[ok]]
    m = depth_metrics(pred, z * scale)
    if m["n"] == 0:
        return {"n": int(len(z)), "n_predicted": 0}
    # sums as well as means, so that totals weigh every observation alike
    return {"n": int(len(z)), "n_predicted": m["n"], "rel_sum": m["rel"] * m["n"],
            "delta1_count": int(round(m["delta1"] * m["n"])), "rel": m["rel"], "delta1": m["delta1"]}


def densify(sparse_dir: Path | str, image_dir: Path | str, out_dir: Path | str, *,
            overwrite: bool = False, progress: bool = True, **options) -> Result:
    """Densify a COLMAP reconstruction: per-view metric depth, fused point cloud and mesh.

    Parameters
    ----------
    sparse_dir : COLMAP model folder (binary or text), or its parent holding ``0/``.
    image_dir : folder the COLMAP image names are relative to.
    out_dir : output folder (layout in :mod:`sfm_densify.export`).
    overwrite : discard a previous run in ``out_dir`` instead of resuming it.
    progress : show progress bars.
    **options : see :data:`DEFAULT_OPTIONS`.

    Returns
    -------
    :class:`Result`. Raises :class:`DensifyError` / :class:`SceneError` with a one-line
    message naming the file when the input cannot be used.
    """
    from tqdm import tqdm

    unknown = set(options) - set(DEFAULT_OPTIONS)
    if unknown:
        raise TypeError(f"unknown densify option(s): {', '.join(sorted(unknown))}")
    opts = {**DEFAULT_OPTIONS, **options}
    opts["prior"] = _resolve_spec(opts["prior"], "SFM_DENSIFY_PRIOR_MODEL", "planar")
    opts["refiner"] = _resolve_spec(opts["refiner"], "SFM_DENSIFY_REFINER_MODEL", "none")
    sparse_dir, image_dir, out_dir = Path(sparse_dir), Path(image_dir), Path(out_dir)
    if not image_dir.is_dir():
        raise SceneError(f"{image_dir}: image folder not found")
    scale = 1.0 if opts["scale"] is None else float(opts["scale"])
    if not (np.isfinite(scale) and scale > 0):
        raise DensifyError(f"scale must be a positive number of metres per SfM unit, got {opts['scale']}")
    units = "SfM units" if opts["scale"] is None else "metres"
    t_start = time.perf_counter()

    rec = read_reconstruction(sparse_dir)
    stats = scene_depth_statistics(rec)
    signature = _run_signature(opts, sparse_dir, image_dir)
    reused = _prepare_out_dir(out_dir, signature, overwrite)
    prior, refiner = _make_prior(opts), _make_refiner(opts)
    held = heldout_point_ids(rec.points3D.keys(), opts["holdout_fraction"], opts["holdout_seed"])
    # one PNG quantum for the whole run, from the model alone, so resumed views agree
    depth_unit = float(stats["max_depth"] * 4.0 * scale / 65535.0)
    export.write_png_scale(out_dir, depth_unit, units)

    entries = list(iter_views(rec, max_image_size=opts["max_image_size"]))
    if opts["max_views"] is not None:
        entries = entries[: int(opts["max_views"])]
    report_views: dict[str, dict] = {}
    usable: list[View] = []

    def save_report(extra: Optional[dict] = None) -> dict:
        rep = {"units": units, "scale": scale, "scene": stats, "views": report_views}
        if extra:
            rep.update(extra)
        export.write_json(out_dir / "report.json", rep)
        return rep

    bar = tqdm(entries, desc="depth", unit="view", disable=not progress)
    for view, name, reason in bar:
        bar.set_postfix_str(name[-30:])
        if view is None:
            logger.warning("skipping %s: %s", name, reason)
            report_views[name] = {"skipped": True, "reason": reason}
            continue
        npy = export.depth_paths(out_dir, name)[0]
        if npy.exists():
            entry = dict(reused.get(name) or {"skipped": False})
            entry["resumed"] = True
            report_views[name] = entry
            usable.append(view)
            continue
        t0 = time.perf_counter()
        try:
            image = load_view_image(view, image_dir)
        except (SceneError, ValueError) as exc:
            logger.warning("skipping %s: %s", name, exc)
            report_views[name] = {"skipped": True, "reason": str(exc)}
            save_report()
            continue
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        sparse = sparse_depth_for_view(rec, view, exclude=held)
        t_sparse = time.perf_counter() - t0
        if sparse.count < opts["min_points"]:
            reason = f"{sparse.count} SfM point(s) observed, fewer than min_points={opts['min_points']}"
            logger.warning("skipping %s: %s", name, reason)
            report_views[name] = {"skipped": True, "reason": reason, "sparse_points": sparse.count}
            save_report()
            continue
        vd = densify_view(image, sparse, view.K, prior=prior, refiner=refiner,
                          alignment=opts["alignment"], lam=opts["lam"])
        depth = vd.depth * np.float32(scale)
        t0 = time.perf_counter()
        export.write_depth(out_dir, name, depth, depth_unit)
        t_write = time.perf_counter() - t0
        entry = {
            "skipped": False, "sparse_points": sparse.count, "collisions": sparse.n_collisions,
            "coverage": float((depth > 0).mean()), "width": view.width, "height": view.height,
            "timings_s": {"load": t_load, "sparse": t_sparse, **vd.timings, "write": t_write},
        }
        if held:
            entry["heldout"] = _heldout_metrics(rec, view, depth, held, scale)
        report_views[name] = entry
        usable.append(view)
        save_report()
    bar.close()

    if not usable:
        save_report({"totals": _totals(report_views, 0.0)})
        raise DensifyError(f"no usable view in {sparse_dir} (see {out_dir / 'report.json'})")

    export.write_cameras(out_dir, usable, scale)
    fused, mesh_path, fusion_info = _fuse(out_dir, usable, rec, image_dir, stats, scale, opts, progress,
                                          report_views)
    totals = _totals(report_views, time.perf_counter() - t_start)
    totals.update(fusion_info)
    rep = save_report({"totals": totals})
    return Result(out_dir=out_dir, fused_ply=fused, mesh_ply=mesh_path, report=rep)


class _DepthCache:
    """A few views' depth maps read back from ``OUT/depth`` (least recently used dropped)."""

    def __init__(self, out_dir: Path, size: int):
        self.out_dir, self.size, self.items = out_dir, size, {}

    def get(self, name: str) -> np.ndarray:
        if name in self.items:
            self.items[name] = self.items.pop(name)
        else:
            self.items[name] = np.load(export.depth_paths(self.out_dir, name)[0])
            while len(self.items) > self.size:
                self.items.pop(next(iter(self.items)))
        return self.items[name]


def _fuse(out_dir: Path, views: list[View], rec, image_dir: Path, stats: dict, scale: float,
          opts: dict, progress: bool, report_views: dict):
    from tqdm import tqdm

    from .fusion import TSDFFusion, consistency_support, fusion_params_from_stats
    from .scene import covisible_images

    params = fusion_params_from_stats(stats, scale=scale, voxel_size=opts["voxel_size"],
                                      depth_max=opts["depth_max"],
                                      weight_threshold=opts["weight_threshold"])
    k, min_support = int(opts["consistency_views"]), int(opts["min_support"])
    by_id = {v.image_id: v for v in views}
    neighbours = covisible_images(rec, list(by_id), k=k) if k > 0 else {i: [] for i in by_id}
    cache = _DepthCache(out_dir, size=2 * k + 2)
    t0 = time.perf_counter()
    t_consistency = 0.0
    tsdf = TSDFFusion(params, device=opts["device"])
    for view in tqdm(views, desc="fusion", unit="view", disable=not progress):
        depth = cache.get(view.name)
        T = view.cam_from_world.copy()
        T[:, 3] *= scale
        if neighbours[view.image_id]:
            t1 = time.perf_counter()
            nb = []
            for j in neighbours[view.image_id]:
                Tj = by_id[j].cam_from_world.copy()
                Tj[:, 3] *= scale
                nb.append((cache.get(by_id[j].name), by_id[j].K, Tj))
            support = consistency_support(depth, view.K, T, nb, rel_tol=opts["consistency_tol"])
            export.write_bytes(out_dir / "confidence" / f"{view.name}.png", export.encode_png(support))
            if min_support > 0:
                depth = np.where(support >= min_support, depth, 0).astype(np.float32)
            entry = report_views.get(view.name, {})
            entry["consistent_coverage"] = float(((support >= max(min_support, 1)) & (depth > 0)).mean())
            t_consistency += time.perf_counter() - t1
        try:
            color = load_view_image(view, image_dir)
        except (SceneError, ValueError):
            color = None
        tsdf.integrate(depth, color, view.K, T)
    t_integrate = time.perf_counter() - t0 - t_consistency
    t0 = time.perf_counter()
    mesh = tsdf.mesh()
    pcd = tsdf.point_cloud(mesh=mesh)
    fused = out_dir / "fused.ply"
    export.write_point_cloud(fused, pcd)
    mesh_path = None
    if opts["mesh"]:
        mesh_path = out_dir / "mesh.ply"
        export.write_mesh(mesh_path, mesh)
    info = {
        "fusion": {**asdict(params), "units": "metres" if opts["scale"] else "SfM units",
                   "consistency_views": k, "min_support": min_support,
                   "consistency_tol": opts["consistency_tol"]},
        "fused_points": len(pcd.points), "mesh_vertices": len(mesh.vertices),
        "mesh_triangles": len(mesh.triangles),
        "timings_s_fusion": {"consistency": t_consistency, "integrate": t_integrate,
                             "extract_and_write": time.perf_counter() - t0},
    }
    return fused, mesh_path, info


def _totals(views: dict, wall: float) -> dict:
    done = [v for v in views.values() if not v.get("skipped")]
    stages: dict[str, float] = {}
    for v in done:
        for k, s in v.get("timings_s", {}).items():
            stages[k] = stages.get(k, 0.0) + s
    tot = {"views": len(views), "done": len(done), "skipped": len(views) - len(done),
           "resumed": sum(1 for v in done if v.get("resumed")), "timings_s": stages, "wall_s": wall}
    held = [v["heldout"] for v in done if v.get("heldout", {}).get("n_predicted")]
    if held:
        n = sum(h["n_predicted"] for h in held)
        tot["heldout"] = {"observations": sum(h["n"] for h in held), "predicted": n,
                          "rel": sum(h["rel_sum"] for h in held) / n,
                          "delta1": sum(h["delta1_count"] for h in held) / n}
    return tot

