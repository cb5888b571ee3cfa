"""Exactness and speed of the multigrid Poisson alignment against scipy's spsolve.

Prints three tables:

1. Exactness: max |log D_multigrid - log D_direct| over the valid pixels, for sparse
   patterns (uniform random, LiDAR lines, ORB keypoints, one tight cluster) at 1, 2,
   100 and 5000 points, plus variants (anchor footprint, gradient confidence, holes,
   heavy lam, random weights). Pass: <= 1e-4. One point is the documented fallback.
2. Speed at 480x640: median wall time of ``poisson_align`` (multigrid, default rtol)
   per view, and ``scipy.sparse.linalg.spsolve`` on the same assembled system in the
   same run, with the ratio; pyamg (smoothed aggregation + CG) for comparison.
3. Growth: the same at 960x1280.
4. Real priors (issue 11): each real LDCM sample of ../shared/data/rgbd (ldcm_sample_1,
   2, 3, 5), its prior an affine map of the true disparity (holes filled), blurred
   (sigma 2 px), with 2% multiplicative noise, and 1,000 random points of its ground
   truth: median wall time of ``poisson_align`` (default rtol; each call after other
   arrays were made and freed, as in the pipeline), its iterations, the worst |log
   depth| difference to the direct solve; the same at the previous default rtol 1e-5, and
   the same solve allocating fresh arrays on every call (as before the per-thread
   buffers), in the same run. With ``--baseline PATH`` (a ``git worktree`` of an earlier
   commit) the same timing of that code's ``poisson_align`` runs in a subprocess just
   before and just after this table (the mean of the two is its figure, which cancels a
   linear drift of the machine's speed), and the ratio is printed.

The view is ``ldcm_sample_1`` of ../shared/data/rgbd when present (ground truth +
image), otherwise a synthetic scene; the prior is the ground truth bent by a smooth
multiplicative field and blurred (so the correction is far from constant).

Usage: python bench/bench_align_speed.py [--quick] [--data PATH] [--baseline WORKTREE]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sfm_densify.align import poisson_align, poisson_system, solve_poisson_system  # noqa: E402
from sfm_densify.demo.patterns import keypoints, lidar_lines  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "rgbd"


def uptime() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[:3].__str__()
    except OSError:
        return "n/a"


def load_view(data: Path):
    """(gt (H, W) metres, image (H, W, 3) uint8 or None, source name)."""
    s = data / "ldcm_sample_1"
    if (s / "gt_depth.npy").exists():
        import cv2

        gt = np.load(s / "gt_depth.npy").astype(np.float64)
        img = cv2.cvtColor(cv2.imread(str(s / "image.png")), cv2.COLOR_BGR2RGB)
        return gt, img, "ldcm_sample_1"
    print(f"[note] {s} not found: using a synthetic 480x640 scene")
    H, W = 480, 640
    yy, xx = np.mgrid[:H, :W].astype(np.float64)
    gt = 2.0 + 0.8 * np.sin(xx / 40.0) * np.cos(yy / 55.0) + 2.0 * yy / H
    gt[100:300, 200:420] = 1.5 + 0.002 * xx[100:300, 200:420]
    rng = np.random.default_rng(0)
    img = np.clip(127 + 60 * np.sin(xx / 7) * np.sin(yy / 9) + rng.normal(0, 20, (H, W)), 0, 255)
    img = np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)
    return gt, img, "synthetic"


def make_prior(gt: np.ndarray) -> np.ndarray:
    """Dense relative depth: holes filled, smooth multiplicative bend, slight blur."""
    import cv2
    from scipy import ndimage

    H, W = gt.shape
    ok = np.isfinite(gt) & (gt > 0)
    idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    d = gt[tuple(idx)]
    yy, xx = np.mgrid[:H, :W] / max(H, W)
    bend = np.exp(0.15 * np.sin(3.0 * xx + 1.0) * np.cos(2.0 * yy))
    return cv2.GaussianBlur(d * bend, (0, 0), 1.5) * 0.5 + 0.2


def pattern_points(name: str, n: int, gt, img, seed=0):
    """(H, W) sparse depth with about n points of the named pattern (exact GT values)."""
    rng = np.random.default_rng(seed)
    H, W = gt.shape
    ok = np.isfinite(gt) & (gt > 0)
    if name == "random":
        cand = np.flatnonzero(ok)
    elif name == "lidar":
        cand = np.flatnonzero(lidar_lines(gt, 64) > 0)
    elif name == "orb":
        cand = np.flatnonzero(keypoints(img, gt, detector="orb", max_points=max(2 * n, 500)) > 0)
    elif name == "cluster":
        side = int(max(24, np.ceil(np.sqrt(4 * n))))
        box = np.zeros((H, W), bool)
        box[40:40 + side, 60:60 + side] = True
        cand = np.flatnonzero(ok & box)
    else:
        raise ValueError(name)
    pick = rng.choice(cand, size=min(n, len(cand)), replace=False)
    s = np.zeros((H, W))
    s.flat[pick] = gt.flat[pick] * (1 + 0.01 * rng.standard_normal(len(pick)))
    return s


def logdiff(a, b):
    m = (a > 0) & (b > 0)
    if not np.array_equal(a > 0, b > 0):
        return float("inf")
    return float(np.max(np.abs(np.log(a[m].astype(np.float64)) - np.log(b[m].astype(np.float64)))))


def median_time(fn, repeat, cpu=False):
    """(median, min) wall seconds, or with ``cpu`` (median wall, median thread CPU)."""
    ts, cs = [], []
    for _ in range(repeat):
        c = time.thread_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.thread_time() - c)
    if cpu:
        return float(np.median(ts)), float(np.median(cs))
    return float(np.median(ts)), float(np.min(ts))


def compile_time() -> str:
    """First-call time in a fresh interpreter with an empty numba cache, then cached."""
    code = (
        "import time, numpy as np; t=time.perf_counter();"
        "from sfm_densify.align import poisson_align;"
        "d=np.ones((40,50)); s=np.zeros((40,50)); s[3,3]=1; s[30,40]=2; s[20,10]=1.5;"
        "poisson_align(d,s); print('%.1f' % (time.perf_counter()-t))"
    )
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=str(ROOT))
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                               text=True, cwd=ROOT)
            out.append(r.stdout.strip() or "?")
    return f"import + first call: {out[0]} s with an empty numba cache (compile), {out[1]} s cached"


def exactness_table(gt, img, prior, quick):
    print("\n== Exactness: multigrid (default rtol 1e-4) vs direct spsolve, same system ==")
    print(f"{'pattern':<10}{'points':>8}{'variant':>14}{'iters':>7}{'max|dlog|':>12}  result")
    rows = []
    counts = (1, 2, 100, 5000)
    patterns = ("random", "lidar", "orb", "cluster")
    if quick:
        patterns = ("random", "lidar")
    H, W = gt.shape
    rng = np.random.default_rng(1)
    for pat in patterns:
        for n in counts:
            s = pattern_points(pat, n, gt, img, seed=n)
            rows.append((pat, s, "-", {}))
    s500 = pattern_points("random", 500, gt, img, seed=7)
    gx = np.abs(np.gradient(img.astype(np.float64).mean(2))[1])
    conf = 1.0 / (1.0 + gx / 10.0)
    holes = np.ones((H, W), bool)
    holes[150:260, 100:330] = False
    w = np.zeros((H, W))
    w[s500 > 0] = rng.uniform(0.1, 10.0, int((s500 > 0).sum()))
    variants = [("disk r=2", dict(anchor_radius=2.0)), ("confidence", dict(gradient_confidence=conf)),
                ("holes", dict(valid=holes)), ("lam=100", dict(lam=100.0)), ("weights", dict(weights=w))]
    if quick:
        variants = variants[:2]
    for name, kw in variants:
        rows.append(("random", s500, name, kw))
    worst = 0.0
    for pat, s, var, kw in rows:
        n = int((s > 0).sum())
        fast, info = poisson_align(prior, s, return_info=True, **kw)
        ref = poisson_align(prior, s, solver="direct", **kw)
        dl = logdiff(fast, ref)
        worst = max(worst, dl) if n > 1 else worst
        res = "fallback (scale only)" if n == 1 else ("PASS" if dl <= 1e-4 else "FAIL")
        print(f"{pat:<10}{n:>8}{var:>14}{info['iterations']:>7}{dl:>12.2e}  {res}")
    print(f"worst max|dlog| over >= 2 points: {worst:.2e} (target <= 1e-4)")


def speed_rows(gt, img, prior, label, repeat_fast, repeat_direct, use_pyamg=True):
    rows = []
    for pat, n in (("random", 500), ("lidar", 30000)):
        s = pattern_points(pat, n, gt, img, seed=3)
        npts = int((s > 0).sum())
        poisson_align(prior, s)  # warm-up (compiled already; page-in)
        t_fast, t_fast_min = median_time(lambda: poisson_align(prior, s), repeat_fast)
        _, t_cpu = median_time(lambda: poisson_align(prior, s), max(3, repeat_fast // 3), cpu=True)
        _, info = poisson_align(prior, s, return_info=True)
        t_dir_total, _ = median_time(lambda: poisson_align(prior, s, solver="direct"), repeat_direct)
        system = poisson_system(prior, s)
        r_fast, _ = solve_poisson_system(system)
        r_dir, _ = solve_poisson_system(system, solver="direct")
        dl = float(np.max(np.abs(r_fast - r_dir)))
        t_amg = float("nan")
        if use_pyamg:
            t_amg = pyamg_time(system, repeat_direct)
        rows.append((label, pat, npts, t_fast, t_fast_min, t_cpu, info["iterations"], t_dir_total,
                     t_amg, dl))
    return rows


def pyamg_time(system, repeat):
    try:
        import pyamg
    except ImportError:
        return float("nan")
    from sfm_densify.align import poisson_matrix  # the same assembly as the direct solve

    cx, cy, d, b, vm = system.cx, system.cy, system.d, system.b, system.valid

    def run():
        ml = pyamg.smoothed_aggregation_solver(poisson_matrix(cx, cy, d, vm), symmetry="symmetric")
        return ml.solve(b[vm], tol=1e-6, accel="cg", maxiter=200)  # (pyamg's default norm)

    return median_time(run, repeat)[0]


def print_speed(rows):
    print(f"{'size':<10}{'pattern':<8}{'points':>7}{'multigrid median':>17}{'(min)':>8}{'cpu':>7}"
          f"{'iters':>6}{'spsolve':>10}{'ratio':>8}{'pyamg SA':>10}{'max|dr|':>10}")
    for label, pat, n, tf, tfm, tc, it, td, ta, dl in rows:
        print(f"{label:<10}{pat:<8}{n:>7}{tf * 1e3:>14.1f} ms{tfm * 1e3:>6.1f}{tc * 1e3:>7.1f}  {it:>4}"
              f"{td:>9.2f}s{td / tf:>7.0f}x{ta:>9.2f}s{dl:>10.1e}")
    print("(multigrid: median and min wall time of poisson_align over the repeats, and the median"
          " CPU time of its thread; spsolve: median wall time of poisson_align(solver='direct');"
          " ratio = spsolve / multigrid median; pyamg SA: assembly + smoothed-aggregation setup"
          " + CG to 1e-6; max|dr|: largest difference of the log corrections)")


def real_prior_case(data: Path, k: int, n: int = 1000):
    """(prior, sparse depth) of ldcm_sample_k: the issue's realistic relative prior."""
    import cv2
    from scipy import ndimage

    gt = np.load(data / f"ldcm_sample_{k}" / "gt_depth.npy").astype(np.float64)
    rng = np.random.default_rng(k)
    ok = np.isfinite(gt) & (gt > 0)
    disp = np.where(ok, 1.0 / np.where(ok, gt, 1.0), 0.0)
    idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    rel = cv2.GaussianBlur(3.0 * disp[tuple(idx)] + 0.1, (0, 0), 2.0)
    rel *= 1 + 0.02 * rng.standard_normal(rel.shape)
    s = np.zeros_like(gt)
    pick = rng.choice(np.flatnonzero(ok), n, replace=False)
    s.flat[pick] = gt.flat[pick]
    return 1.0 / rel, s


def _timed_between_other_work(fn, repeat: int) -> float:
    """Median wall time of ``fn``, each call after 60 MB of other arrays made and freed (as
    the other stages of a view do): freed memory then goes back to the system, and a
    solver that allocates afresh pays page faults, as it does inside the pipeline."""
    ts = []
    for _ in range(repeat):
        other = np.ones(7_500_000)
        other += 1.0
        del other
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


_BASELINE_CODE = """
import sys
sys.path.insert(0, sys.argv[1])
import sfm_densify.align as A  # the baseline's package, before this bench puts ROOT first
sys.path.insert(0, sys.argv[2])
import bench_align_speed as b
from pathlib import Path
data, repeat = Path(sys.argv[3]), int(sys.argv[4])
for k in (1, 2, 3, 5):
    if (data / f"ldcm_sample_{k}" / "gt_depth.npy").exists():
        prior, s = b.real_prior_case(data, k)
        A.poisson_align(prior, s)
        print(k, b._timed_between_other_work(lambda: A.poisson_align(prior, s), repeat))
"""


def baseline_real_prior_times(baseline: Path, data: Path, repeat: int) -> dict:
    """{sample: median seconds} of ``baseline``'s poisson_align on the real-prior cases."""
    r = subprocess.run([sys.executable, "-c", _BASELINE_CODE, str(baseline), str(ROOT / "bench"),
                        str(data), str(repeat)], capture_output=True, text=True, cwd=baseline)
    if r.returncode != 0:
        raise RuntimeError(f"baseline {baseline} failed:\n{r.stderr[-2000:]}")
    return {int(k): float(t) for k, t in (line.split() for line in r.stdout.split("\n") if line.strip())}


def real_prior_table(data: Path, repeat: int, baseline: Optional[Path] = None) -> None:
    from sfm_densify.align import poisson as P

    base_before = baseline_real_prior_times(baseline, data, repeat) if baseline else {}
    rows = []

    print(f"{'sample':<16}{'size':>9}{'points':>7}{'median ms':>10}{'iters':>6}{'max|dlog|':>11}"
          f"{'rtol 1e-5 ms':>13}{'iters':>6}{'max|dlog|':>11}{'ratio':>7}{'fresh arrays ms':>16}{'ratio':>7}"
          + (f"{'baseline ms':>12}{'ratio':>7}" if baseline else ""))
    for k in (1, 2, 3, 5):
        if not (data / f"ldcm_sample_{k}" / "gt_depth.npy").exists():
            print(f"ldcm_sample_{k}: not found, skipped")
            continue
        prior, s = real_prior_case(data, k)
        out, info = poisson_align(prior, s, return_info=True)
        tight, info_t = poisson_align(prior, s, rtol=1e-5, return_info=True)
        ref = poisson_align(prior, s, solver="direct")
        t_new = _timed_between_other_work(lambda: poisson_align(prior, s), repeat)
        t_tight = _timed_between_other_work(lambda: poisson_align(prior, s, rtol=1e-5), repeat)

        def fresh():  # the same call with new arrays each time (the buffers of 61c4c47)
            P._local.held = None
            poisson_align(prior, s)

        t_fresh = _timed_between_other_work(fresh, repeat)
        rows.append((k, t_new, f"ldcm_sample_{k:<4}{prior.shape[0]:>5}x{prior.shape[1]:<4}{int((s > 0).sum()):>7}"
                     f"{t_new * 1e3:>10.1f}{info['iterations']:>6}{logdiff(out, ref):>11.1e}{t_tight * 1e3:>13.1f}"
                     f"{info_t['iterations']:>6}{logdiff(tight, ref):>11.1e}{t_tight / t_new:>7.2f}x"
                     f"{t_fresh * 1e3:>16.1f}{t_fresh / t_new:>7.2f}x"))
    base_after = baseline_real_prior_times(baseline, data, repeat) if baseline else {}
    for k, t_new, line in rows:
        if k in base_before and k in base_after:
            tb = 0.5 * (base_before[k] + base_after[k])
            line += f"{tb * 1e3:>12.1f}{tb / t_new:>7.2f}x"
        print(line)
    print("(default rtol 1e-4 against the previous default 1e-5, and against fresh arrays per call"
          + (f"; baseline: {baseline}'s poisson_align, mean of a run before and one after this table"
             if baseline else "")
          + "; goal of issue 11: <= 20 ms per view, within 1e-4 in log depth of the direct solve)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--quick", action="store_true", help="fewer patterns and repeats")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a git worktree of earlier code: its poisson_align is timed on the real priors too")
    ap.add_argument("--real-only", action="store_true", help="only the real-prior table")
    args = ap.parse_args()

    print(f"load average at start: {uptime()}  (2 cores shared)")
    if args.real_only:
        print("== Real priors: the real LDCM samples, realistic relative prior, 1,000 points ==")
        real_prior_table(args.data, 5 if args.quick else 15, args.baseline)
        return
    print(compile_time())
    gt, img, src = load_view(args.data)
    prior = make_prior(gt)
    print(f"view: {src} {gt.shape[0]}x{gt.shape[1]}")
    # compile / warm up in this process
    poisson_align(prior, pattern_points("random", 100, gt, img))

    exactness_table(gt, img, prior, args.quick)

    print("\n== Speed per view (wall time; spsolve on the same assembled system, same run) ==")
    print(f"load average: {uptime()}")
    rep = 5 if args.quick else 21
    rows = speed_rows(gt, img, prior, "480x640", rep, 1 if args.quick else 3)
    print_speed(rows)

    print("\n== Growth: 960x1280 (ground truth and prior upsampled x2) ==")
    import cv2

    gt2 = cv2.resize(gt, (gt.shape[1] * 2, gt.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    img2 = cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
    prior2 = make_prior(gt2)
    rows2 = speed_rows(gt2, img2, prior2, "960x1280", 3 if args.quick else 7, 1, use_pyamg=False)
    print_speed(rows2)

    print("\n== Real priors: the real LDCM samples, realistic relative prior, 1,000 points ==")
    real_prior_table(args.data, 5 if args.quick else 15, args.baseline)
    print(f"load average at end: {uptime()}")


if __name__ == "__main__":
    main()
