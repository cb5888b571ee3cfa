"""The LDCM-small refiner on real frames: coarse depth vs coarse + refiner vs linear interpolation.

Usage::

    python bench/bench_refiner.py [--refiner ldcm-small|PATH.onnx] [--seeds 0,1,2,3,4]
                                  [--sets ldcm,redwood,lund,kermit] [--out runs/refiner]

Depths compared on every frame and sparse draw (single views, no multi-view stage):

* ``coarse``: the embedded planar prior + Poisson alignment (the pipeline's
  :func:`~sfm_densify.pipeline.densify_view` with the pass-through refiner);
* ``refined``: the same coarse depth through the refiner (same call, the refiner given);
* ``linear``: linear interpolation of the sparse depth over its Delaunay triangulation,
  nearest sparse value outside the hull.

Frames (``../shared/data/rgbd``):

* ``ldcm_sample_{1,2,3,5}``: no intrinsics come with them; fx = 518.8, fy = 519.5 and
  the principal point at the image centre are used. Sparse inputs: uniformly random
  valid pixels and SIFT keypoints (the SfM-like pattern), 100 and 1000 points, fresh
  draws with seeds 0-4; and the samples' own ``sparse_depth.npy``.
* ``redwood_open3d``: 5 frames, fx = fy = 525 (its camera file); keypoints at 100 / 500 /
  1000 points and random at 100 / 1000, seeds 0-4.

Scores (the LDCM paper's protocol): REL, RMSE, MAE (metres), delta1 over the pixels with
ground truth where all three depths have a value; mean over frames and seeds, and the
standard deviation of the per-draw REL. Timing: milliseconds per view of the Poisson
alignment and of the refiner, from the same calls.

``lund`` / ``kermit`` (``../shared/data/photos``): the ``fast`` preset (single views, no
multi-view stage) with and without the refiner, 10% of the SfM tracks withheld at holdout
seeds 0-2; REL and delta1 at the withheld observations.

Absent data sets print a skip line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"

LDCM_K = (518.8, 519.5)  # fx, fy for the LDCM samples (the decision)
REDWOOD_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])  # COLMAP pixel centres
METHODS = ("coarse", "refined", "linear")


def load_frames(sets: list[str]) -> list[dict]:
    import cv2

    frames = []
    root = DATA / "rgbd"
    if "ldcm" in sets:
        dirs = sorted(root.glob("ldcm_sample_*"))
        if not dirs:
            print(f"skip ldcm: {root}/ldcm_sample_* absent")
        for d in dirs:
            gt = np.load(d / "gt_depth.npy").astype(np.float32)
            img = cv2.cvtColor(cv2.imread(str(d / "image.png")), cv2.COLOR_BGR2RGB)
            h, w = gt.shape
            K = np.array([[LDCM_K[0], 0, w / 2], [0, LDCM_K[1], h / 2], [0, 0, 1.0]])
            own = np.load(d / "sparse_depth.npy").astype(np.float32)
            frames.append(dict(set="ldcm", name=d.name, gt=gt, image=img, K=K, own=own))
    if "redwood" in sets:
        rw = root / "redwood_open3d" / "RGBD"
        files = sorted((rw / "depth").glob("*.png"))
        if not files:
            print(f"skip redwood: {rw} absent")
        for p in files:
            gt = (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) / 1000.0).astype(np.float32)
            img = cv2.cvtColor(cv2.imread(str(rw / "color" / (p.stem + ".jpg"))), cv2.COLOR_BGR2RGB)
            frames.append(dict(set="redwood", name=p.stem, gt=gt, image=img, K=REDWOOD_K.copy(), own=None))
    return frames


def linear_interpolation(sparse: np.ndarray) -> np.ndarray:
    """Delaunay-linear interpolation of a sparse map, nearest value outside the hull; (H, W) float32."""
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    ys, xs = np.nonzero(sparse > 0)
    pts = np.stack([xs, ys], 1).astype(np.float64)
    vals = sparse[ys, xs].astype(np.float64)
    H, W = sparse.shape
    gy, gx = np.mgrid[0:H, 0:W]
    q = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    lin = LinearNDInterpolator(pts, vals)(q)
    out = np.where(np.isfinite(lin), lin, NearestNDInterpolator(pts, vals)(q))
    return out.reshape(H, W).astype(np.float32)


def sparse_input(depth_map: np.ndarray):
    """The pipeline's SparseDepth of a sparse map: each sample an observation at its pixel
    centre, with full weight (track length 8, no reprojection error)."""
    from sfm_densify.sparse import sparse_depth_from_observations

    ys, xs = np.nonzero(depth_map > 0)
    n = len(ys)
    obs = (np.stack([xs + 0.5, ys + 0.5], 1).astype(np.float64), depth_map[ys, xs].astype(np.float64),
           np.arange(n, dtype=np.int64), np.full(n, 8, np.int64), np.zeros(n))
    return sparse_depth_from_observations(obs, *depth_map.shape)


def draws(frame: dict, seeds: list[int]) -> list[tuple]:
    """(pattern label, sparse map) of every draw for a frame."""
    from sfm_densify.demo.patterns import keypoints, random_points

    gt, img = frame["gt"], frame["image"]
    counts = {"ldcm": {"random": (100, 1000), "keypoints": (100, 1000)},
              "redwood": {"random": (100, 1000), "keypoints": (100, 500, 1000)}}[frame["set"]]
    out = []
    for pattern, ns in counts.items():
        for n in ns:
            for s in seeds:
                if pattern == "random":
                    sp = random_points(gt, count=n, noise=0.0, seed=s)
                else:
                    sp = keypoints(img, gt, detector="sift", max_points=n, seed=s)
                out.append((f"{pattern}@{n}", sp.astype(np.float32)))
    if frame["own"] is not None:
        out.append(("own", frame["own"]))
    return out


def score(depths: dict, gt: np.ndarray) -> dict:
    from sfm_densify.metrics import depth_metrics

    common = gt > 0
    for d in depths.values():
        common &= np.isfinite(d) & (d > 0)
    g = np.where(common, gt, 0)
    return {m: depth_metrics(d, g) for m, d in depths.items()}


def rgbd(frames: list[dict], refiner, seeds: list[int]) -> dict:
    from sfm_densify.priors import PlanarPrior
    from sfm_densify.pipeline import densify_view
    from sfm_densify.refine import PassThroughRefiner

    prior, passthrough = PlanarPrior(), PassThroughRefiner()
    rows = {}  # (set, pattern) -> list of per-draw metrics
    times = {"align": [], "refine": []}
    for fr in frames:
        for pattern, sp in draws(fr, seeds):
            if (sp > 0).sum() < 4:
                continue
            sd = sparse_input(sp)
            base = densify_view(fr["image"], sd, fr["K"], prior=prior, refiner=passthrough)
            ref = densify_view(fr["image"], sd, fr["K"], prior=prior, refiner=refiner)
            times["align"].append(ref.timings["align"])
            times["refine"].append(ref.timings["refine"])
            m = score({"coarse": base.depth, "refined": ref.depth, "linear": linear_interpolation(sp)}, fr["gt"])
            rows.setdefault((fr["set"], pattern), []).append(m)
    table = {}
    print("\n== real RGB-D frames: mean over frames and seeds (REL spread: std over draws)")
    print(f"{'set':8s} {'pattern':14s} {'n':>3s} | " + " | ".join(f"{m:^31s}" for m in METHODS) + " | ratio")
    print(f"{'':8s} {'':14s} {'':>3s} | " + " | ".join(f"{'REL':>7s} {'RMSE':>7s} {'MAE':>7s} {'d1':>6s}"
                                                      for _ in METHODS) + " | ref/coarse")
    for (set_, pattern), ms in rows.items():
        agg = {}
        for meth in METHODS:
            agg[meth] = {k: float(np.mean([m[meth][k] for m in ms])) for k in ("rel", "rmse", "mae", "delta1")}
            agg[meth]["rel_std"] = float(np.std([m[meth]["rel"] for m in ms]))
        ratio = agg["refined"]["rel"] / agg["coarse"]["rel"]
        table[f"{set_}/{pattern}"] = dict(n=len(ms), ratio=ratio, **agg)
        print(f"{set_:8s} {pattern:14s} {len(ms):3d} | " + " | ".join(
            f"{agg[m]['rel']:7.4f} {agg[m]['rmse']:7.4f} {agg[m]['mae']:7.4f} {agg[m]['delta1']:6.3f}"
            for m in METHODS) + f" | {ratio:5.2f}")
    if times["align"]:
        ta, tr = 1000 * np.median(times["align"]), 1000 * np.median(times["refine"])
        print(f"\nmedian ms per view (mostly 640x480): Poisson alignment {ta:.0f} ms, refiner {tr:.0f} ms "
              f"(ratio {tr / ta:.2f})")
        table["ms_per_view"] = dict(poisson=ta, refiner=tr)
    return table


def inference_ms(refiner, repeat: int = 10) -> float:
    """Median ms of the refiner on one 640x480 view (preprocess, onnxruntime, postprocess)."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:480, 0:640]
    coarse = (2 + np.sin(xx / 100.0) + 0.5 * np.cos(yy / 80.0)).astype(np.float32)
    sparse = np.where(rng.random((480, 640)) < 0.003, coarse, 0).astype(np.float32)
    K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    refiner.refine(img, sparse, coarse, K)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        refiner.refine(img, sparse, coarse, K)
        ts.append(time.perf_counter() - t0)
    return 1000 * float(np.median(ts))


def photos(name: str, refiner_spec: str, seeds: list[int], out: Path) -> dict:
    import sfm_densify

    root = DATA / "photos" / name
    if not (root / "sparse" / "0").is_dir():
        print(f"skip {name}: {root} is absent")
        return {}
    res = {}
    for label, refiner in (("coarse", "none"), ("refined", refiner_spec)):
        for seed in seeds:
            t0 = time.perf_counter()
            r = sfm_densify.densify(root / "sparse" / "0", root / "images", out / name / f"{label}_s{seed}",
                                    preset="fast", refiner=refiner, holdout_fraction=0.1, holdout_seed=seed,
                                    overwrite=True, progress=False)
            h = r.report["depth"].get("heldout", {})
            res[f"{label}_s{seed}"] = dict(rel=h.get("rel"), delta1=h.get("delta1"), n=h.get("predicted"),
                                           s_per_view=(time.perf_counter() - t0) / max(r.report["depth"]["done"], 1))
    print(f"\n== {name}: fast preset (no multi-view), 10% of tracks withheld")
    print(f"{'depth':8s} {'seed':>4s} {'REL':>8s} {'delta1':>8s} {'obs':>6s} {'s/view':>7s}")
    for k, m in res.items():
        label, seed = k.rsplit("_s", 1)
        print(f"{label:8s} {seed:>4s} {m['rel']:8.4f} {m['delta1']:8.4f} {m['n']:6d} {m['s_per_view']:7.2f}")
    for label in ("coarse", "refined"):
        rel = [res[f"{label}_s{s}"]["rel"] for s in seeds]
        print(f"{label:8s} mean REL {np.mean(rel):.4f}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--refiner", default="ldcm-small", help="'ldcm-small' (the shipped file) or an ONNX path")
    ap.add_argument("--seeds", default="0,1,2,3,4", help="sparse-draw seeds of the RGB-D frames")
    ap.add_argument("--holdout-seeds", default="0,1,2")
    ap.add_argument("--sets", default="ldcm,redwood,lund,kermit")
    ap.add_argument("--out", type=Path, default=Path("runs/refiner"))
    args = ap.parse_args(argv)
    from sfm_densify.config import DensifyConfig
    from sfm_densify.pipeline import make_refiner

    refiner = make_refiner(DensifyConfig.from_preset("fast", refiner=args.refiner).resolved())
    sets = [s for s in args.sets.split(",") if s]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    result = {"refiner": args.refiner}
    print(f"refiner {refiner.name}: {inference_ms(refiner):.0f} ms per 640x480 view (median of 10)")
    frames = load_frames(sets)
    if frames:
        result["rgbd"] = rgbd(frames, refiner, seeds)
    for name in ("lund", "kermit"):
        if name in sets:
            result[name] = photos(name, args.refiner, [int(s) for s in args.holdout_seeds.split(",")], args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_refiner.json").write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
