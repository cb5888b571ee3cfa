"""Speed and memory against the number of views, beside the code of an earlier commit.

Scenes (built offline and deterministically, nothing downloaded):

* the example's standard scene (24 views, 640x480, real pycolmap SfM);
* synthetic street projects (:mod:`sfm_densify.demo.scale`): 300 and 1,000 views at
  640x480, 5,000 views at 320x240 (``fast`` only, ``--no-mesh``), and 30 views at
  1024x768 for the per-stage table. Their COLMAP models are written from the ground
  truth (about 300 observations per image), not by SfM.

Every run is a fresh process (``python bench/bench_scale.py run ...``) that reports its
import time apart from the densify wall time, the per-stage timings from
``report.json``, its peak RSS (the coordinating process, and the largest worker), and
the machine-wide peak: the largest rise of the memory in use on the machine
(MemTotal - MemAvailable, /proc/meminfo, every 0.25 s) over its value at the start,
which holds every process of the run with shared pages (libraries) counted once, where
a sum of RSS would count them in every process.
The baseline is the same runner importing the package from another checkout
(``--baseline DIR``, e.g. a ``git worktree`` of the commit before the change), on the
same scenes, in the same invocation.

Usage::

    python bench/bench_scale.py --root runs/scale --baseline ../base
    python bench/bench_scale.py --root runs/scale --only 300 --presets fast   # one row

It also checks that ``--workers 1`` and ``--workers 2`` give bit-identical outputs (depth
maps, confidence, fused cloud, mesh) and times 1 worker x 2 threads against 2 workers x
1 thread. Nothing here is a unit test: figures print, with ratios to the baseline.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


# ---------------------------------------------------------------------------- one run (child)


def run_one(args) -> None:
    t0 = time.perf_counter()
    import resource

    import sfm_densify  # noqa: F401 - imported first (zlib order), timed as import
    import open3d  # noqa: F401
    import pycolmap  # noqa: F401

    t_import = time.perf_counter() - t0
    options = json.loads(args.options)
    t0 = time.perf_counter()
    res = sfm_densify.densify(Path(args.project) / "sparse" / "0", Path(args.project) / "images", args.out,
                              preset=args.preset, overwrite=True, progress=False, **options)
    wall = time.perf_counter() - t0
    rep = res.report
    views = rep["depth"]["done"]
    per_view = {}
    for name in ("load", "sparse", "prior", "align", "refine", "multiview", "write"):
        if name in rep["depth"]["timings_s"]:
            per_view[name] = rep["depth"]["timings_s"][name] / max(views, 1)
    fusion = {k: v for k, v in rep["fusion"]["timings_s"].items()}
    out = dict(views=views, import_s=t_import, wall_s=wall, depth_wall_s=rep["depth"]["wall_s"],
               fusion_s=fusion, per_view_s=per_view, fused_points=rep["fusion"]["fused_points"],
               tiles=rep["fusion"].get("tiles", 1),
               rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               worker_rss_mb=resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
               package=str(Path(sfm_densify.__file__).parent))
    print("RESULT " + json.dumps(out), flush=True)


# ---------------------------------------------------------------------------- driver


def _used_mb() -> float:
    """Memory in use on the machine (MB): MemTotal - MemAvailable of /proc/meminfo, which
    leaves out the page cache the kernel can reclaim (the files a run writes)."""
    info = {}
    for line in Path("/proc/meminfo").read_text().splitlines():
        key, value = line.split(":", 1)
        info[key] = int(value.split()[0])
    return (info["MemTotal"] - info["MemAvailable"]) / 1024


class _MemorySampler:
    """The machine's peak memory in use above what it was at the start (MB), sampled from
    /proc/meminfo every 0.25 s on a thread (reading it costs microseconds; summing the
    processes' PSS instead took 60% of a core and slowed the runs it measured). It is
    every process of the run together, with the pages they share counted once; other
    jobs on the machine would add to it (none ran here). 0 where /proc is missing."""

    def __init__(self):
        import threading

        self.ok = Path("/proc/meminfo").exists()
        self.start = _used_mb() if self.ok else 0.0
        self.peak, self._stop = 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while self.ok and not self._stop.is_set():
            self.peak = max(self.peak, _used_mb() - self.start)
            self._stop.wait(0.25)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak


def launch(code_dir: Path, project: Path, out: Path, preset: str, options: dict, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code_dir))
    cmd = [sys.executable, str(HERE / "bench_scale.py"), "run", "--project", str(project), "--out", str(out),
           "--preset", preset, "--options", json.dumps(options)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(HERE))
    sampler = _MemorySampler()
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
        machine_mb = sampler.stop()
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        return {"error": (stderr.strip().splitlines() or ["?"])[-1], "process_s": time.perf_counter() - t0}
    r = json.loads(lines[-1][len("RESULT "):])
    r["process_s"] = time.perf_counter() - t0
    r["machine_mb"] = machine_mb
    return r


def digest_outputs(out: Path) -> dict:
    h = {}
    for p in sorted(out.rglob("*")):
        if p.is_file() and (p.suffix in (".npy", ".ply") or p.parent.name in ("confidence", "photometric")):
            h[str(p.relative_to(out))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return h


def fmt_row(label: str, r: dict, base: dict | None) -> str:
    if "error" in r:
        return f"| {label} | failed: {r['error']} |"
    vps = r["views"] / r["wall_s"]
    ratio = ""
    if base and "error" not in base:
        ratio = f" ({base['wall_s'] / r['wall_s']:.2f}x)"
    return (f"| {label} | {r['views']} | {r['wall_s']:.1f}{ratio} | {vps:.2f} | {r['import_s']:.1f} | "
            f"{r['rss_mb']:.0f} / {r['worker_rss_mb']:.0f} | {r.get('machine_mb', 0):.0f} | {r['fused_points']} | "
            f"{r['tiles']} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    one = sub.add_parser("run")
    one.add_argument("--project", required=True)
    one.add_argument("--out", required=True)
    one.add_argument("--preset", default="fast")
    one.add_argument("--options", default="{}")
    ap.add_argument("--root", type=Path, default=REPO / "runs" / "scale", help="where the projects are built")
    ap.add_argument("--baseline", type=Path, default=None, help="checkout of the baseline commit")
    ap.add_argument("--only", default="24,300,1000,5000", help="comma-separated view counts (24 = the example)")
    ap.add_argument("--presets", default="fast,default")
    ap.add_argument("--default-max", type=int, default=1000, help="largest scene run with the default preset")
    ap.add_argument("--baseline-max", type=int, default=1000, help="largest scene run with the baseline")
    ap.add_argument("--baseline-default-max", type=int, default=300,
                    help="largest scene run with the baseline's default preset")
    ap.add_argument("--stage-table", action="store_true", help="also the per-stage table at 640x480 and 1024x768")
    ap.add_argument("--identity", action="store_true", help="also workers 1 vs 2 identity and 1x2 vs 2x1 threads")
    ap.add_argument("--timeout", type=float, default=3600)
    args = ap.parse_args(argv)
    if args.cmd == "run":
        run_one(args)
        return 0

    from sfm_densify.demo.example import build_example
    from sfm_densify.demo.scale import ScaleSpec, build_scale_project

    root = args.root
    root.mkdir(parents=True, exist_ok=True)
    projects = {}
    for n in [int(x) for x in args.only.split(",") if x]:
        if n == 24:
            ex = build_example(root / "example", scene="standard", seed=0)
            projects[n] = ex.root
        elif n == 5000:
            projects[n] = build_scale_project(root / "s5000_320", ScaleSpec(n_views=5000, width=320, height=240))
        else:
            projects[n] = build_scale_project(root / f"s{n}", ScaleSpec(n_views=n))
    # numba compiles into each checkout's cache on its first run: warm both up first
    warm = build_scale_project(root / "s30", ScaleSpec(n_views=30))
    for code in [REPO] + ([args.baseline] if args.baseline is not None else []):
        for preset in [p for p in args.presets.split(",") if p]:
            launch(code, warm, root / "out" / "warmup", preset, {}, args.timeout)
    results = {}
    header = ("| run | views | wall s (vs baseline) | views/s | import s | peak RSS MB coordinator / worker | "
              "machine peak MB (all processes) | fused points | tiles |\n|---|---|---|---|---|---|---|---|---|")
    rows = []
    for n, project in projects.items():
        for preset in [p for p in args.presets.split(",") if p]:
            if preset != "fast" and n > args.default_max:
                continue
            opts = {"mesh": False} if n == 5000 else {}
            base = None
            limit = args.baseline_max if preset == "fast" else args.baseline_default_max
            if args.baseline is not None and n <= limit:
                base = launch(args.baseline, project, root / "out" / f"base_{n}_{preset}", preset, opts, args.timeout)
                results[f"base {n} {preset}"] = base
                rows.append(fmt_row(f"baseline {preset} {n}", base, None))
                print(rows[-1], flush=True)
            new = launch(REPO, project, root / "out" / f"new_{n}_{preset}", preset, opts, args.timeout)
            results[f"new {n} {preset}"] = new
            rows.append(fmt_row(f"new {preset} {n}", new, base))
            print(rows[-1], flush=True)
    print("\n" + header + "\n" + "\n".join(rows))

    if args.stage_table:
        hi = build_scale_project(root / "s30_1024", ScaleSpec(n_views=30, width=1024, height=768))
        lo = build_scale_project(root / "s30", ScaleSpec(n_views=30))
        print("\nper-stage, fast preset, ms per view (depth stage per view; fusion per view; extract per run)")
        print("| stage | 640x480 | 1024x768 |\n|---|---|---|")
        stage = {}
        for label, proj in (("640x480", lo), ("1024x768", hi)):
            stage[label] = launch(REPO, proj, root / "out" / f"stage_{label}", "fast", {"workers": 1}, args.timeout)
        results["stages"] = stage
        keys = ["load", "sparse", "prior", "align", "refine", "write"]
        for k in keys:
            print(f"| {k} | " + " | ".join(f"{1000 * stage[s]['per_view_s'].get(k, 0):.1f}" for s in stage) + " |")
        for k in ("checks", "blocks", "integrate"):
            print(f"| fusion {k} | " + " | ".join(
                f"{1000 * stage[s]['fusion_s'].get(k, 0) / stage[s]['views']:.1f}" for s in stage) + " |")
        print("| fusion extract (s, per run) | " + " | ".join(
            f"{stage[s]['fusion_s'].get('extract', 0):.2f}" for s in stage) + " |")

    if args.identity:
        proj = projects.get(300) or build_scale_project(root / "s300", ScaleSpec(n_views=300))
        runs = {}
        for w in (1, 2):
            runs[w] = launch(REPO, proj, root / "out" / f"workers{w}", "fast", {"workers": w}, args.timeout)
        same = digest_outputs(root / "out" / "workers1") == digest_outputs(root / "out" / "workers2")
        n_files = len(digest_outputs(root / "out" / "workers1"))
        print(f"\nworkers 1 (x2 threads) vs 2 (x1 thread) on 300 views, fast: depth stage "
              f"{runs[1]['depth_wall_s']:.1f} s vs {runs[2]['depth_wall_s']:.1f} s "
              f"({runs[1]['depth_wall_s'] / runs[2]['depth_wall_s']:.2f}x); outputs bit-identical: {same} "
              f"({n_files} files)")
        results["identity"] = {"same": same, "files": n_files, "workers1": runs[1], "workers2": runs[2]}
    (root / "bench_scale.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
