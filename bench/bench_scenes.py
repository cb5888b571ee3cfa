"""Generated scenes of every kind: presets against linear interpolation and the SfM points.

Usage::

    python bench/bench_scenes.py [OUT_DIR] [--kinds standard,weak_room,object,street]
                                 [--presets fast,default] [--seed 0] [--overwrite]

For each kind (:data:`sfm_densify.demo.example.SCENES`), builds (or reuses) the scene
with a real pycolmap SfM in ``OUT_DIR/<kind>/scene``, saves nothing else from it, and
densifies that one SfM model with each preset into ``OUT_DIR/<kind>/<preset>`` (resumed
when already there). Prints per kind and method: mean per-view REL, delta1, coverage,
precision / recall / F at 1% and 2% of the GT diagonal, the share of ground-truth depth
pixels predicted within 2% (the depth maps' own accuracy and coverage, before fusion
filters them), recall at 2% by surface part,
and seconds per view of each preset (wall time of the whole run / views). The linear
interpolation baseline is fused by the pipeline's own fusion stage with the fast
preset's settings. Everything also goes to ``OUT_DIR/bench_scenes.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfm_densify.demo.evaluate import (Evaluator, depth_scores, format_table, load_points,  # noqa: E402
                                       recall_by_part)
from sfm_densify.demo.example import build_example  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", nargs="?", default="runs/scenes", type=Path)
    ap.add_argument("--kinds", default="standard,weak_room,object,street")
    ap.add_argument("--presets", default="fast,default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true", help="densify again (the scenes are reused)")
    ap.add_argument("--no-linear", action="store_true", help="skip the linear-interpolation baseline")
    args = ap.parse_args(argv)

    import sfm_densify

    summary = {}
    for kind in [k for k in args.kinds.split(",") if k]:
        t0 = time.perf_counter()
        scene = build_example(args.out_dir / kind / "scene", scene=kind, seed=args.seed)
        t_scene = time.perf_counter() - t0
        ev = Evaluator(scene)
        rows, parts, timing = {}, {}, {}
        first_out = None
        for preset in [p for p in args.presets.split(",") if p]:
            out = args.out_dir / kind / preset
            t0 = time.perf_counter()
            res = sfm_densify.densify(scene.sparse_dir, scene.image_dir, out, preset=preset,
                                      overwrite=args.overwrite, progress=False)
            wall = time.perf_counter() - t0
            n = max(res.report["depth"]["done"], 1)
            timing[preset] = {"s_per_view": wall / n, "wall_s": wall, "views": n,
                              "resumed": res.report["depth"]["resumed"]}
            rows[preset] = ev.output_row(out)
            parts[preset] = recall_by_part(ev.sim3.apply(load_points(out / "fused.ply")), ev.gt)
            first_out = first_out or out
        if not args.no_linear and first_out is not None:
            _, lin = ev.baselines()
            d = depth_scores(lin, scene, ev.sim3)
            work = args.out_dir / kind / "linear_fused"
            wt = float(res.report["fusion"]["params"]["weight_threshold"])
            fused = ev.fused_scores(lin, first_out, work, [wt])[wt]
            rows["linear"] = dict(rel=d["rel"], delta1=d["delta1"], coverage=d["coverage"],
                                  within_2pct=d["within_2pct"], **fused)
            parts["linear"] = recall_by_part(ev.sim3.apply(load_points(work / "fused.ply")), ev.gt)
        rows["sfm points"] = ev.sfm_row()
        for r in rows.values():
            r.pop("per_view", None)
        hdr = ev.header()
        print(f"\n== {kind} (seed {args.seed}): SfM {scene.stats.get('registered')}/{scene.stats.get('images')} "
              f"images, {scene.stats.get('points3D')} points; GT diagonal {hdr['gt_diagonal_m']:.2f} m; "
              f"scene built in {t_scene:.0f} s")
        print(format_table(rows))
        print("share of GT depth pixels predicted within 2% (mean over views): " + ", ".join(
            f"{m} {r['within_2pct']:.4f}" for m, r in rows.items() if r.get("within_2pct") is not None))
        print("recall at 2% by part: " + "; ".join(
            f"{m}: " + ", ".join(f"{k} {v:.3f}" for k, v in p.items()) for m, p in parts.items()))
        print("seconds per view (whole run, 2 cores): " + ", ".join(
            f"{p} {t['s_per_view']:.2f}" + (" (resumed)" if t["resumed"] else "") for p, t in timing.items()))
        summary[kind] = dict(header=hdr, rows=rows, recall_by_part=parts, timing=timing)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "bench_scenes.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
