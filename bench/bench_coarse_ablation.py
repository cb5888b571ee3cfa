"""The LDCM paper's coarse-depth ablation (table tab:coarse_depth, left half).

REL (mean |D - D*| / D* over valid ground truth) of the coarse depth for

* ``global``      global affine fit (eq. 2) in the prior's space (disparity: fit
                  1 / S ~ a * disp + b, invert);
* ``lwlr``        local weighted linear regression, K = 5 (Prior-Depth-Anything style);
* ``poisson``     the global fit, then Poisson alignment (eqs. 1, 3, 4, log data term);
* ``no-global``   Poisson without the global fit: G = grad log D_r with D_r unshifted
                  (for a disparity prior D_r = 1 / disp);
* ``poisson+disk`` Poisson with each anchor splatted over a disk (``anchor_radius``),
                  the spike-handling option;

on the real RGB-D frames of ../shared/data/rgbd (the four LDCM samples, no
intrinsics; the five Redwood frames, fx = fy = 525) and on views rendered from the
procedural scene of :mod:`sfm_densify.demo.example`, for the paper's sparse patterns:
random 100 / 500 / 1% / 5% points with 1% multiplicative noise, SIFT and ORB
keypoints, LiDAR-like scans of 64 / 32 / 16 / 8 beams (image rows where a frame has
no intrinsics).

Two priors, each a run of its own:

(a) ``controlled``: the ground truth (holes filled by the nearest value) through an
    unknown affine map in disparity space, with what a monocular network adds: a
    smooth multiplicative bias (+-``--bias``, low frequency), a Gaussian blur (sigma
    1.5 px) and 0.5% pixel noise. It is a disparity prior.
(b) ``default``: ``sfm_densify.priors.default_prior()`` run on each view's image
    and sparse depth (kind and valid mask as it returns them). Note: that prior is a
    piecewise-planar interpolation of the sparse disparity itself, so it passes
    through every sparse point and all alignments coincide (a tie is reported).

Usage: python bench/bench_coarse_ablation.py [--prior controlled|default|both]
       [--data PATH] [--no-generated] [--views N] [--radius R]
Skips with a message when the data folder is absent.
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

from sfm_densify.align import (  # noqa: E402
    disparity_to_depth,
    global_align,
    lwlr_align,
    poisson_align,
)
from sfm_densify.metrics import depth_metrics  # noqa: E402
from sfm_densify.demo.patterns import PAPER_PATTERNS, make_pattern  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "rgbd"
METHODS = ("global", "lwlr", "poisson", "no-global", "poisson+disk")
REDWOOD_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- data


def load_rgbd(data: Path) -> list[dict]:
    import cv2

    views = []
    for d in sorted(data.glob("ldcm_sample_*")):
        gt = np.load(d / "gt_depth.npy").astype(np.float64)
        img = cv2.cvtColor(cv2.imread(str(d / "image.png")), cv2.COLOR_BGR2RGB)
        views.append(dict(group="ldcm", name=d.name, gt=gt, image=img, K=None))
    rw = data / "redwood_open3d" / "RGBD"
    for p in sorted((rw / "depth").glob("*.png")):
        gt = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        img = cv2.cvtColor(cv2.imread(str(rw / "color" / (p.stem + ".jpg"))), cv2.COLOR_BGR2RGB)
        views.append(dict(group="redwood", name=f"redwood_{p.stem}", gt=gt, image=img,
                          K=REDWOOD_K.copy()))
    return views


def generated_views(n: int) -> list[dict]:
    """Views of the embedded procedural scene (Open3D ray casting), 640x480."""
    from sfm_densify.demo import example, scenes

    views = []
    K = example.intrinsics("standard")
    p = example.SCENES["standard"]
    for seed in range(n):
        mesh = scenes.procedural_scene(seed)
        renderer = scenes.Renderer(mesh)
        pose = example.camera_poses("standard", seed=seed)[(5 * seed) % p.n_views]
        rgb, depth = renderer.render(K, pose, p.width, p.height, supersample=1)
        views.append(dict(group="generated", name=f"scene{seed}", gt=depth.astype(np.float64),
                          image=rgb, K=K))
    return views


# --------------------------------------------------------------------------- priors


def controlled_prior(gt: np.ndarray, seed: int, bias: float = 0.05):
    """A disparity prior from the ground truth: unknown affine map + bias + blur + noise."""
    import cv2
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    H, W = gt.shape
    ok = np.isfinite(gt) & (gt > 0)
    idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    disp = 1.0 / gt[tuple(idx)]
    # low-frequency multiplicative bias, unit std before scaling
    field = cv2.resize(rng.standard_normal((4, 5)), (W, H), interpolation=cv2.INTER_CUBIC)
    field = (field - field.mean()) / max(field.std(), 1e-9)
    disp = disp * np.exp(bias * field)
    disp = cv2.GaussianBlur(disp, (0, 0), 1.5)
    disp = disp * (1.0 + 0.005 * rng.standard_normal((H, W)))
    scale = rng.uniform(0.3, 3.0)
    shift = rng.uniform(-0.4, 0.4) * float(np.min(scale * disp))
    return dict(values=scale * disp + shift, kind="disparity", valid=np.ones((H, W), bool))


def default_prior_output(image, sparse):
    from sfm_densify.priors import default_prior

    out = default_prior().predict(image, sparse.astype(np.float32))
    return dict(values=np.asarray(out.values, np.float64), kind=out.kind,
                valid=np.asarray(out.valid, bool))


# --------------------------------------------------------------------------- methods


def coarse_depths(prior: dict, sparse: np.ndarray, radius: float) -> dict:
    v, kind, valid = prior["values"], prior["kind"], prior["valid"] & np.isfinite(prior["values"])
    out = {}
    if kind == "disparity":
        glob = disparity_to_depth(v, sparse, valid=valid)
        with np.errstate(divide="ignore", invalid="ignore"):
            unshifted = np.where(valid & (v > 0), 1.0 / v, np.nan)
    else:
        a, b = global_align(v, sparse, valid=valid)
        glob = np.where(valid, np.maximum(a * v + b, 1e-6), 0.0)
        unshifted = np.where(valid, v, np.nan)
    out["global"] = glob
    out["lwlr"] = lwlr_align(v, sparse, valid=valid, space=kind)
    gvalid = glob > 0
    out["poisson"] = poisson_align(glob, sparse, valid=gvalid)
    out["no-global"] = poisson_align(unshifted, sparse, global_fit=False)
    out["poisson+disk"] = poisson_align(glob, sparse, valid=gvalid, anchor_radius=radius)
    return out


# --------------------------------------------------------------------------- run


def run(views, prior_name: str, radius: float, bias: float) -> dict:
    """results[group][pattern][method] = list of REL over views (and coverage)."""
    res: dict = {}
    t0 = time.perf_counter()
    for vi, view in enumerate(views):
        gt = view["gt"]
        for pi, pat in enumerate(PAPER_PATTERNS):
            seed = 1000 * vi + pi
            sparse = make_pattern(pat, gt, image=view["image"], K=view["K"], seed=seed)
            if int((sparse > 0).sum()) < 2:
                continue
            if prior_name == "controlled":
                prior = controlled_prior(gt, seed=vi, bias=bias)
            else:
                prior = default_prior_output(view["image"], sparse)
            coarse = coarse_depths(prior, sparse, radius)
            for m, d in coarse.items():
                met = depth_metrics(d, gt)
                cell = res.setdefault(view["group"], {}).setdefault(pat, {}).setdefault(m, [])
                cell.append((met["rel"], met["coverage"], int((sparse > 0).sum())))
        print(f"  [{prior_name}] {view['name']} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    return res


def print_tables(res: dict, title: str):
    groups = [g for g in ("ldcm", "redwood", "generated") if g in res]
    for g in groups + ["all"]:
        print(f"\n-- {title}: REL of the coarse depth, {g} "
              f"({'mean over ' + str(len(next(iter(res[g].values()))['global'])) + ' views' if g != 'all' else 'mean of the group means'}) --")
        print(f"{'pattern':<12}{'points':>8}" + "".join(f"{m:>14}" for m in METHODS) + "   best")
        avg = {m: [] for m in METHODS}
        for pat in PAPER_PATTERNS:
            if g == "all":
                cells = {m: [np.mean([c[0] for c in res[gg][pat][m]]) for gg in groups
                             if pat in res[gg]] for m in METHODS}
                npts = np.mean([np.mean([c[2] for c in res[gg][pat]["global"]]) for gg in groups
                                if pat in res[gg]])
                cov = 1.0
            else:
                if pat not in res[g]:
                    continue
                cells = {m: [c[0] for c in res[g][pat][m]] for m in METHODS}
                npts = np.mean([c[2] for c in res[g][pat]["global"]])
                cov = min(min(c[1] for c in res[g][pat][m]) for m in METHODS)
            means = {m: float(np.mean(v)) for m, v in cells.items()}
            for m in METHODS:
                avg[m].append(means[m])
            best = min(means, key=means.get)
            if max(means.values()) - min(means.values()) < 1e-4:
                best = "tie (< 1e-4)"
            note = "" if cov > 0.999 else f"  (coverage >= {cov:.3f})"
            print(f"{pat:<12}{npts:>8.0f}" + "".join(f"{means[m]:>14.4f}" for m in METHODS)
                  + f"   {best}{note}")
        print(f"{'average':<12}{'':>8}" + "".join(f"{np.mean(avg[m]):>14.4f}" for m in METHODS))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--prior", choices=("controlled", "default", "both"), default="both")
    ap.add_argument("--views", type=int, default=3, help="generated views (0 = none)")
    ap.add_argument("--no-generated", action="store_true")
    ap.add_argument("--radius", type=float, default=2.0, help="anchor_radius of poisson+disk")
    ap.add_argument("--bias", type=float, default=0.05, help="controlled prior's smooth bias")
    ap.add_argument("--json", type=Path, help="also write the raw results here")
    args = ap.parse_args()

    if not args.data.is_dir():
        print(f"[skip] {args.data} not found: the ablation needs ../shared/data/rgbd "
              "(real RGB-D frames); nothing to do.")
        return 0
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else "?"
    print(f"load average at start: {load}")
    views = load_rgbd(args.data)
    if not args.no_generated and args.views > 0:
        views += generated_views(args.views)
    print(f"views: {', '.join(v['name'] for v in views)}")
    print(f"poisson: lam=1, eps=1e-6, rtol=1e-5 (defaults); poisson+disk: anchor_radius={args.radius}")

    priors = ("controlled", "default") if args.prior == "both" else (args.prior,)
    out = {}
    for pr in priors:
        if pr == "default":
            try:
                from sfm_densify.priors import default_prior  # noqa: F401
            except ImportError as e:
                print(f"[skip] default prior unavailable: {e}")
                continue
        print(f"\n== prior ({'a' if pr == 'controlled' else 'b'}): {pr} ==")
        res = run(views, pr, args.radius, args.bias)
        print_tables(res, f"prior {pr}")
        out[pr] = res
    if args.json:
        args.json.write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
