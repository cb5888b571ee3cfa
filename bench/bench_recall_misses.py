"""Why the fused cloud misses part of a generated scene's surface: depth or fusion.

Usage::

    python bench/bench_recall_misses.py SCENE_DIR OUT [--fraction 0.02]

``SCENE_DIR`` is a generated scene (``runs/scenes/<kind>/scene``, as
``bench/bench_scenes.py`` builds it) and ``OUT`` a finished output densified from it
(``runs/scenes/<kind>/default``). A ground-truth surface sample is *missed* when no fused
point lies within ``--fraction`` of the GT diagonal (the F-score's recall at 2%). Per
surface part (ground / walls / objects) the missed samples are sorted by what the depth
maps of the views that see them (GT visibility) hold at their pixel:

- *no depth*: no view that sees the sample has a depth there;
- *a right depth*: some view's depth is within 2% of the sample's camera z, so fusion
  dropped it (its checks and filters) or the TSDF lost it;
- *too near* / *too far*: every depth there is more than 2% off, all nearer (a surface
  bridged in front of it: interpolation across objects) / all farther / some each way
  (*both*).

Also prints how many views see a missed sample, on average, against all samples. Needs
no data set: the scene is the project's own generator.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: a view's depth is "right" at a sample within this share of the sample's camera z
DEPTH_TOL = 0.02
#: a view sees a sample where its GT depth at the pixel is within this share of the
#: sample's camera z
VISIBLE_TOL = 0.01


def classify_misses(scene, out: Path, fraction: float = 0.02) -> dict:
    """Per part name: counts of the samples, the missed ones, each class (module
    docstring), and the mean number of views that see a sample (all / missed)."""
    from scipy.spatial import cKDTree

    from sfm_densify.demo.evaluate import Evaluator, load_points

    ev = Evaluator(scene)
    gt = ev.gt
    fused = ev.sim3.apply(load_points(out / "fused.ply"))
    if len(fused):
        missed = cKDTree(fused).query(gt.points, workers=-1)[0] >= fraction * gt.diagonal
    else:
        missed = np.ones(len(gt.points), bool)
    n = len(gt.points)
    seen = np.zeros(n, np.int32)
    with_depth = np.zeros(n, np.int32)
    right = np.zeros(n, np.int32)
    nearer = np.zeros(n, np.int32)
    farther = np.zeros(n, np.int32)
    for name, cam in sorted(scene.gt_cameras().items()):
        path = out / "depth" / f"{name}.npy"
        if not path.exists():
            continue
        depth = np.load(path).astype(np.float64) * ev.sim3.scale  # SfM units -> GT metres
        gt_depth = scene.gt_depth(name)
        K, T = cam["K"], cam["cam_from_world"]
        Xc = gt.points @ T[:, :3].T + T[:, 3]
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(Xc[:, 0] / z * K[0, 0] + K[0, 2])
            v = np.floor(Xc[:, 1] / z * K[1, 1] + K[1, 2])
        h, w = gt_depth.shape
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
        g = np.zeros(n)
        d = np.zeros(n)
        g[inside] = gt_depth[vi, ui]
        if depth.shape == gt_depth.shape:
            d[inside] = depth[vi, ui]
        vis = inside & (np.abs(g - z) <= VISIBLE_TOL * z)
        has = vis & (d > 0)
        seen += vis
        with_depth += has
        right += has & (np.abs(d - z) <= DEPTH_TOL * z)
        nearer += has & (d < z * (1 - DEPTH_TOL))
        farther += has & (d > z * (1 + DEPTH_TOL))
    labels = gt.labels if gt.labels is not None else np.zeros(n, np.int64)
    names = gt.part_names if gt.labels is not None else ("surface",)
    out_rows = {}
    for k, part in list(enumerate(names)) + [(-1, "all")]:
        sel = np.ones(n, bool) if k < 0 else labels == k
        m = sel & missed
        wrong = m & (with_depth > 0) & (right == 0)
        out_rows[part] = dict(
            samples=int(sel.sum()), missed=int(m.sum()),
            no_depth=int((m & (with_depth == 0)).sum()),
            right_depth=int((m & (right > 0)).sum()),
            too_near=int((wrong & (nearer > 0) & (farther == 0)).sum()),
            too_far=int((wrong & (farther > 0) & (nearer == 0)).sum()),
            both=int((wrong & (nearer > 0) & (farther > 0)).sum()),
            views_all=float(seen[sel].mean()) if sel.any() else float("nan"),
            views_missed=float(seen[m].mean()) if m.any() else float("nan"))
    return out_rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene", type=Path, help="a generated scene's folder (bench_scenes.py's <kind>/scene)")
    ap.add_argument("out", type=Path, help="a finished output densified from it")
    ap.add_argument("--fraction", type=float, default=0.02, help="recall threshold, share of the GT diagonal")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from sfm_densify.demo.example import ExampleScene

    if not (args.out / "fused.ply").is_file():
        raise SystemExit(f"{args.out}: no fused.ply, not a finished output")
    scene = ExampleScene.at(args.scene)
    rows = classify_misses(scene, args.out, args.fraction)
    print(f"{args.out}: recall misses at {100 * args.fraction:g}% of the GT diagonal, by what the depth maps hold")
    print(f"{'part':8s} {'samples':>8s} {'recall':>7s}  share of the missed:  {'no depth':>8s} {'right':>6s} "
          f"{'near':>6s} {'far':>6s} {'both':>6s}   views seeing: all / missed")
    for part, r in rows.items():
        m = max(r["missed"], 1)
        print(f"{part:8s} {r['samples']:8d} {1 - r['missed'] / max(r['samples'], 1):7.3f}  {'':20s} "
              f"{r['no_depth'] / m:8.3f} {r['right_depth'] / m:6.3f} {r['too_near'] / m:6.3f} "
              f"{r['too_far'] / m:6.3f} {r['both'] / m:6.3f}   {r['views_all']:.1f} / {r['views_missed']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
