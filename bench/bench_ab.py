"""Whole runs of generated scenes, this checkout against an earlier one, alternating.

Usage::

    python bench/bench_ab.py --baseline ../base [--root runs/ab] [--kinds weak_room,standard]
                             [--preset default] [--reps 2]

Builds (or reuses) each scene kind of :data:`sfm_densify.demo.example.SCENES` in
``ROOT/<kind>/scene`` (real pycolmap SfM, seed 0), then densifies it ``reps`` times with
each checkout, the two alternating, every run a fresh process with that checkout first
on ``sys.path`` (one warm-up run of each checkout first, for the numba caches). Prints
the wall time of every run, seconds per view and the ratio of the medians, so that a
machine whose speed drifts during the day affects both sides alike.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "bench"))

from bench_scale import launch  # noqa: E402

def run(checkout: Path, scene, out: Path, preset: str) -> dict:
    """One whole run in a fresh process with ``checkout`` first on the path
    (:func:`bench_scale.launch`); its wall time leaves out the imports."""
    r = launch(checkout, scene.root, out, preset, {}, timeout=3600)
    if "error" in r:
        raise SystemExit(f"run with {checkout} failed: {r['error']}")
    return {"wall": r["wall_s"], "views": r["views"], "points": r["fused_points"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", type=Path, required=True, help="checkout of the earlier commit")
    ap.add_argument("--root", type=Path, default=Path("runs/ab"))
    ap.add_argument("--kinds", default="weak_room,standard")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    from sfm_densify.demo.example import build_example

    sides = {"baseline": args.baseline.resolve(), "new": HERE}
    print("| scene | side | runs: wall s | s/view (median) | fused points | new vs baseline |")
    print("|---|---|---|---|---|---|")
    for kind in [k for k in args.kinds.split(",") if k]:
        scene = build_example(args.root / kind / "scene", scene=kind, seed=0)
        for side, checkout in sides.items():  # warm-up: numba caches of each checkout
            (args.root / kind).mkdir(parents=True, exist_ok=True)
            run(checkout, scene, args.root / kind / f"{side}_warm", args.preset)
        walls = {side: [] for side in sides}
        info = {}
        for rep in range(args.reps):
            for side, checkout in sides.items():
                r = run(checkout, scene, args.root / kind / f"{side}_{rep}", args.preset)
                walls[side].append(r["wall"])
                info[side] = r
        med = {side: statistics.median(w) for side, w in walls.items()}
        for side in sides:
            ratio = f"{med['baseline'] / med['new']:.2f}x" if side == "new" else ""
            print(f"| {kind} | {side} | {' / '.join(f'{w:.1f}' for w in walls[side])} | "
                  f"{med[side] / info[side]['views']:.3f} | {info[side]['points']:,} | {ratio} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
