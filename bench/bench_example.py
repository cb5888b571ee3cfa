"""Benchmark on the embedded example: default pipeline vs linear interpolation vs SfM points.

Usage::

    python bench/bench_example.py [OUT_DIR] [--scene standard|tiny] [--seed 0]
                                  [--preset default|fast] [--sweep 0.5,1,2,3]

Builds (or reuses) the example in ``OUT_DIR/scene`` (default ``./runs/example``),
densifies it into ``OUT_DIR/dense`` (resumed if already there) and prints

1. the table: rows = default pipeline, linear interpolation of the sparse depth
   (fused by the pipeline's own fusion stage with the run's settings), SfM points; columns = mean per-view REL, delta1, coverage, precision /
   recall / F at 1% and 2% of the GT diagonal; then REL / delta1 on the pixels both
   dense methods predict, and recall by surface (floor, walls, objects);
2. a sweep of the TSDF extraction weight threshold (``weight_threshold``, Open3D keeps
   weight > threshold) for the pipeline's depth maps, the same with the multi-view
   consistency filter on (``min_support=1``), the baseline, and ground-truth depth (the
   fusion's ceiling), all through the pipeline's fusion stage.

Everything is also written to ``OUT_DIR/bench.json``. See
:mod:`sfm_densify.demo.evaluate` for the protocol.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfm_densify.demo.evaluate import (Evaluator, depth_scores, format_table, load_output_depths,  # noqa: E402
                                       load_points, recall_by_part)
from sfm_densify.demo.example import build_example  # noqa: E402

logger = logging.getLogger("bench_example")


def _sweep_table(sweep: dict[str, dict[float, dict]]) -> str:
    head = (f"{'method':<9} {'wt':>4} {'views':>5} | {'P@1%':>6} {'R@1%':>6} {'F@1%':>6} | "
            f"{'P@2%':>6} {'R@2%':>6} {'F@2%':>6} | {'points':>8}")
    lines = [head, "-" * len(head)]
    for method, rows in sweep.items():
        for wt, r in sorted(rows.items()):
            a, b = r["1%"], r["2%"]
            views = f">={int(np.floor(wt)) + 1}"
            lines.append(f"{method:<9} {wt:4g} {views:>5} | {a['precision']:6.3f} {a['recall']:6.3f} {a['fscore']:6.3f} | "
                         f"{b['precision']:6.3f} {b['recall']:6.3f} {b['fscore']:6.3f} | {r['n_points']:8d}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", nargs="?", default="runs/example", type=Path)
    ap.add_argument("--scene", default="standard", choices=("standard", "tiny"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="default", help="pipeline preset (sfm_densify.config.PRESETS)")
    ap.add_argument("--weight-threshold", type=float, default=None,
                    help="TSDF extraction weight for the main table (default: the preset's)")
    ap.add_argument("--sweep", default="0.5,1,2,3",
                    help="comma-separated extraction weight thresholds to sweep ('' = none); Open3D "
                         "keeps weight > threshold, so 0.5 = seen by >= 1 view, 1 = >= 2, 2 = >= 3")
    ap.add_argument("--overwrite", action="store_true", help="redo densify (do not resume OUT_DIR/dense)")
    ap.add_argument("--rebuild-example", action="store_true", help="render and reconstruct the example again")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s: %(message)s")

    import sfm_densify

    timings = {}
    t0 = time.perf_counter()
    scene = build_example(args.out_dir / "scene", scene=args.scene, seed=args.seed,
                          overwrite=args.rebuild_example)
    timings["example_s"] = time.perf_counter() - t0
    opts = {}
    if args.weight_threshold is not None:
        opts["weight_threshold"] = args.weight_threshold
    t0 = time.perf_counter()
    dense = args.out_dir / "dense"
    try:
        result = sfm_densify.densify(scene.sparse_dir, scene.image_dir, dense, preset=args.preset,
                                     overwrite=args.overwrite or args.rebuild_example,
                                     progress=args.verbose, **opts)
    except sfm_densify.DensifyError as exc:
        if "previous run" not in str(exc) and "unreadable" not in str(exc):
            raise
        # the bench owns OUT_DIR/dense: a run with other options (or an older version) is redone
        logger.warning("%s; redoing it", exc)
        result = sfm_densify.densify(scene.sparse_dir, scene.image_dir, dense, preset=args.preset,
                                     overwrite=True, progress=args.verbose, **opts)
    timings["densify_s"] = time.perf_counter() - t0
    wt = float(result.report["fusion"]["params"]["weight_threshold"])

    t0 = time.perf_counter()
    ev = Evaluator(scene)
    hdr = ev.header()
    sweep_wts = [float(x) for x in args.sweep.split(",") if x.strip()]
    work = args.out_dir / "fusions"  # copies of the run, re-fused with other depth maps / thresholds
    _, lin_depth = ev.baselines()
    pipe_depth = load_output_depths(result.out_dir, scene.image_names())

    def fuse(depths, tag, wts, **o):
        """Scores of ``depths`` fused by the pipeline's own fusion at each threshold."""
        return ev.fused_scores(depths, result.out_dir, work / tag, wts, **o)

    lin_d = depth_scores(lin_depth, scene, ev.sim3)
    rows = {
        "default pipeline": ev.output_row(result.out_dir),
        "linear interpolation": dict(rel=lin_d["rel"], delta1=lin_d["delta1"], coverage=lin_d["coverage"],
                                     **fuse(lin_depth, "linear", [wt])[wt]),
        "SfM points": ev.sfm_row(),
    }
    parts = {
        "default pipeline": recall_by_part(ev.sim3.apply(load_points(result.out_dir / "fused.ply")), ev.gt),
        "linear interpolation": recall_by_part(ev.sim3.apply(load_points(work / "linear" / "fused.ply")), ev.gt),
        "SfM points": recall_by_part(ev.sfm_points(), ev.gt),
    }
    # depth on the pixels that both the pipeline and the interpolation predict
    common = {n: (d > 0) for n, d in lin_depth.items()}
    common_scores = {
        "default pipeline": depth_scores(pipe_depth, scene, ev.sim3, common),
        "linear interpolation": depth_scores(lin_depth, scene, ev.sim3, common),
    }
    sweep = {}
    if sweep_wts:
        sweep["pipeline"] = fuse(pipe_depth, "pipeline", sweep_wts)
        sweep["pipe,cons"] = fuse(pipe_depth, "pipeline_cons", sweep_wts, min_support=1)
        sweep["linear"] = fuse(lin_depth, "linear", sweep_wts)
        # the fusion's ceiling: ground-truth depth maps through the same fusion
        sweep["GT depth"] = fuse(ev.gt_depths_sfm_units(), "gt_depth", sweep_wts)
    timings["evaluate_s"] = time.perf_counter() - t0

    print(f"example: {scene.root} (scene {args.scene}, seed {args.seed}, pipeline preset {args.preset}); SfM: "
          f"{scene.stats.get('registered')}/{scene.stats.get('images')} images, "
          f"{scene.stats.get('points3D')} points, reprojection error "
          f"{scene.stats.get('mean_reprojection_error', float('nan')):.3f} px")
    print(f"Sim3 SfM->GT: scale {hdr['sim3']['scale']:.5f} m/unit, camera-centre rms "
          f"{hdr['sim3']['rms'] * 1000:.2f} mm over {hdr['sim3']['n']} cameras")
    print(f"GT: {hdr['gt_points']} visible surface samples, diagonal {hdr['gt_diagonal_m']:.3f} m; "
          f"thresholds 1% = {hdr['thresholds_m']['1%']:.4f} m, 2% = {hdr['thresholds_m']['2%']:.4f} m")
    print(f"TSDF extraction weight threshold: {wt:g}; voxel "
          f"{result.report['fusion']['params']['voxel_size']:.4f} SfM units\n")
    print(format_table(rows))
    print("\ndepth on the pixels both predict (inside the sparse points' convex hull):")
    for k, d in common_scores.items():
        print(f"  {k:<22} REL {d['rel']:.4f}  delta1 {d['delta1']:.3f}")
    print("\nrecall at 2% of the diagonal by surface:")
    for k, d in parts.items():
        print(f"  {k:<22} " + "  ".join(f"{n} {v:.3f}" for n, v in d.items()))
    if sweep:
        print("\nTSDF extraction weight threshold sweep, every row fused by the pipeline's own fusion "
              "(consistency filter + TSDF)\n'pipe,cons' = the pipeline's depth with min_support=1 (the "
              "consistency filter on); 'GT depth' = ground-truth depth maps (the fusion's ceiling):")
        print(_sweep_table(sweep))
    print("\ntimings: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))

    for r in rows.values():
        r.pop("per_view", None)
    out = dict(header=hdr, weight_threshold=wt, rows=rows,
               recall_2pct_by_part=parts,
               depth_common_pixels={k: {"rel": d["rel"], "delta1": d["delta1"]}
                                    for k, d in common_scores.items()},
               sweep={m: {str(k): v for k, v in s.items()} for m, s in sweep.items()},
               timings=timings, densify_report={k: result.report.get(k) for k in ("depth", "fusion")})
    (args.out_dir / "bench.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
