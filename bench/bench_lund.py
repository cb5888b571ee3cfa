"""Real photos: densify ../shared/data/photos/lund from its sparse/0 with 10% of the SfM
tracks withheld, and score the depth at every image that observed a withheld track.

Usage: python bench/bench_lund.py [--out runs/lund] [--holdout 0.1] [--max-image-size N]
Prints REL and delta1 at the withheld points, for the default pipeline and for plain
global affine alignment (baseline, same process), and per-stage timings.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "photos" / "lund"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("runs/lund"))
    ap.add_argument("--holdout", type=float, default=0.1, help="share of SfM tracks withheld (0-1)")
    ap.add_argument("--max-image-size", type=int, default=-1, help="longest side in pixels, -1 = native")
    args = ap.parse_args()
    if not (args.data / "sparse" / "0").is_dir():
        print(f"skip: {args.data} is absent (the shared data set is not on this machine)")
        return 0
    import sfm_densify

    rows = []
    for label, alignment in (("default (planar prior + Poisson)", "poisson"), ("global affine only", "global")):
        t0 = time.perf_counter()
        res = sfm_densify.densify(args.data / "sparse" / "0", args.data / "images", args.out / alignment,
                                  overwrite=True, holdout_fraction=args.holdout, alignment=alignment,
                                  max_image_size=args.max_image_size)
        wall = time.perf_counter() - t0
        rows.append((label, res.report, wall))
    dep = rows[0][1]["depth"]
    print(f"\nlund: {dep['done']} of {dep['views']} views, {args.holdout:.0%} of tracks withheld")
    print(f"{'pipeline':36s} {'REL':>8s} {'delta1':>8s} {'scored obs':>10s} {'wall s':>8s}")
    for label, rep, wall in rows:
        h = rep["depth"].get("heldout", {})
        print(f"{label:36s} {h.get('rel', float('nan')):8.4f} {h.get('delta1', float('nan')):8.4f} "
              f"{h.get('predicted', 0):10d} {wall:8.1f}")
    rep = rows[0][1]
    n = max(rep["depth"]["done"] - rep["depth"]["resumed"], 1)
    print("\nper-stage time, default pipeline (s per view, mean):")
    for k, v in rep["depth"]["timings_s"].items():
        print(f"  {k:10s} {v / n:8.3f}")
    for k, v in rep["fusion"]["timings_s"].items():
        print(f"  fusion {k:20s} {v:8.2f} s total")
    print(f"  fused points {rep['fusion']['fused_points']}, mesh triangles {rep['fusion']['mesh_triangles']}")
    print(json.dumps({"default": rows[0][1]["depth"].get("heldout"), "global": rows[1][1]["depth"].get("heldout")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
