"""Time the model adapters per 480x640 view on this machine and check the LDCM export.

Rows:

* ``ldcm refiner (onnxruntime)``: the exported LDCM (ViT-B, random weights,
  476x644 network input) through :class:`sfm_densify.models.LDCMRefiner`
  (pre-processing + session + post-processing), and the session alone;
* ``ldcm refiner (pytorch)``: the same network in PyTorch, eager, no grad;
* pre- and post-processing of each adapter alone (Depth Anything V2, MoGe,
  LDCM), without any network.

It also prints max |onnxruntime - PyTorch| over the point map on the same
inputs, and, with ``--authors-repo DIR`` (a checkout of github aigc3d/LDCM,
used only at run time, never copied), max |ours - authors'| at the same random
weights, with strict state-dict loading both ways.

Usage::

    python bench/bench_models.py                 # everything (exports ViT-B once, ~1 min)
    python bench/bench_models.py --skip-ldcm     # pre/post-processing only
    python bench/bench_models.py --authors-repo /tmp/ldcm_ref

Needs torch (pip install torch==2.13.0) and onnx for the LDCM rows.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


logger = logging.getLogger("bench_models")

H, W = 480, 640


def timeit(fn, repeat: int, warmup: int = 1) -> tuple:
    """(median, min) seconds of ``fn()`` over ``repeat`` runs after ``warmup``."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts)


def view(seed: int = 0):
    """A synthetic 480x640 view: image, sparse depth (~0.3 % of pixels), coarse depth, K."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    depth = 2.0 + 3.0 * (xx / W) + np.sin(yy / 40.0)
    sparse = np.where(rng.random((H, W)) < 0.003, depth, 0).astype(np.float32)
    coarse = depth.astype(np.float32)
    coarse[:30] = 0
    K = np.array([[500.0, 0, W / 2], [0, 500.0, H / 2], [0, 0, 1]])
    return img, sparse, coarse, K


class _NoModel:
    """Stands in for OnnxModel so that adapters' pre/post-processing run without a file."""

    def __init__(self, inputs, outputs, meta=None):
        from sfm_densify.models.onnx_model import TensorInfo

        self.inputs = [TensorInfo(n, s, "tensor(float)") for n, s in inputs]
        self.outputs = [TensorInfo(n, s, "tensor(float)") for n, s in outputs]
        self.metadata = meta or {}
        self.path = Path("none.onnx")

    def meta(self, key, default=None):
        return self.metadata.get(key, self.metadata.get("sfm_densify." + key, default))

    def meta_bool(self, key, default=False):
        v = self.meta(key)
        return default if v is None else str(v).lower() in ("1", "true")

    def input(self, name):
        return next((i for i in self.inputs if i.name == name), None)

    def output(self, name):
        return next((o for o in self.outputs if o.name == name), None)

    def fail(self, what):
        return ValueError(what)


def bench_processing(repeat: int) -> list:
    from sfm_densify.models.prior_adapters import DepthAnythingV2Prior, MoGePrior
    from sfm_densify.models.refiner_adapter import LDCMRefiner

    rows = []
    img, sparse, coarse, K = view()
    da = DepthAnythingV2Prior(_NoModel([("pixel_values", (None, 3, None, None))], [("depth", (None, None, None))]))
    th, tw = da.input_size(H, W)
    raw = np.random.default_rng(1).random((1, th, tw)).astype(np.float32)
    rows.append((f"depth-anything-v2 pre  (480x640 -> {th}x{tw})", *timeit(lambda: da.preprocess(img), repeat)))
    rows.append((f"depth-anything-v2 post ({th}x{tw} -> 480x640)", *timeit(lambda: da.postprocess(raw, (H, W)), repeat)))
    mo = MoGePrior(_NoModel([("image", (None, 3, None, None))],
                            [("points", (None, None, None, 3)), ("mask", (None, None, None))]))
    pts = np.random.default_rng(2).random((1, H, W, 3)).astype(np.float32) + 1
    mask = np.ones((1, H, W), np.float32)
    rows.append(("moge pre  (480x640, dynamic)", *timeit(lambda: mo.preprocess(img), repeat)))
    rows.append(("moge post (480x640 points+mask)", *timeit(lambda: mo.postprocess(pts, mask, None, (H, W)), repeat)))
    ins = [("image", (1, 3, 476, 644)), ("sparse_depth", (1, 1, 476, 644)), ("sparse_mask", (1, 1, 476, 644)),
           ("coarse_depth", (1, 1, 476, 644)), ("depth_scale", (1,))]
    rf = LDCMRefiner(_NoModel(ins, [("points", (1, 476, 644, 3))]))
    feeds, pl = rf.preprocess(img, sparse, coarse)
    out = np.random.default_rng(3).random((1, 476, 644, 3)).astype(np.float32) + 1
    rows.append(("ldcm pre  (480x640 -> fit+pad 476x644)", *timeit(lambda: rf.preprocess(img, sparse, coarse), repeat)))
    rows.append(("ldcm post (476x644 -> 480x640)", *timeit(lambda: rf.postprocess(out, pl, (H, W), coarse, K), repeat)))
    return rows


def bench_ldcm(repeat: int, workdir: Path, authors_repo: str | None, config: str) -> tuple:
    import torch

    from sfm_densify.models import load_refiner
    from sfm_densify.models.export import build_model, export_ldcm_onnx, torch_points

    rows, notes = [], []
    onnx_path = workdir / f"ldcm_{config}_random.onnx"
    t0 = time.perf_counter()
    res = export_ldcm_onnx(None, onnx_path, config=config, height=476, width=644, check=True)
    notes.append(f"export {config} 476x644: {time.perf_counter() - t0:.1f} s, "
                 f"{onnx_path.stat().st_size / 2**20:.0f} MiB")
    notes.append(f"onnxruntime vs PyTorch (export check inputs): max abs diff {res.max_abs_diff:.3g}, "
                 f"max |points| {res.max_abs_value:.3g}")
    ref = load_refiner(onnx_path, providers=["CPUExecutionProvider"])
    img, sparse, coarse, K = view()
    rows.append((f"ldcm {config} refiner onnxruntime, adapter (480x640 view)",
                 *timeit(lambda: ref.refine(img, sparse, coarse, K), repeat)))
    feeds, _ = ref.preprocess(img, sparse, coarse)
    rows.append((f"ldcm {config} refiner onnxruntime, session only (476x644)",
                 *timeit(lambda: ref.model.run(feeds, ["points"]), repeat)))
    model = build_model(None, config, height=476, width=644)
    rows.append((f"ldcm {config} refiner pytorch {torch.__version__} (476x644)",
                 *timeit(lambda: torch_points(model, feeds), repeat)))
    (ort_pts,) = ref.model.run(feeds, ["points"])
    pt = torch_points(model, feeds)
    notes.append(f"onnxruntime vs PyTorch (480x640 view through the adapter's inputs): "
                 f"max abs diff {float(np.abs(ort_pts - pt).max()):.3g}, max |points| {float(np.abs(pt).max()):.3g}")
    if authors_repo:
        notes.extend(compare_with_authors(authors_repo, feeds))
    return rows, notes


def compare_with_authors(repo: str, feeds: dict) -> list:
    """Strict state-dict exchange with the authors' LDCMModel and max |difference| of points."""
    import torch

    sys.path.insert(0, repo)
    os.environ.setdefault("XFORMERS_DISABLED", "1")
    from ldcm.ldcm import LDCMModel  # the authors' code, at run time only
    from ldcm.utils import median

    from sfm_densify.models.ldcm import LDCM

    torch.manual_seed(0)
    theirs = LDCMModel("vitb").eval()
    with torch.no_grad():
        for p in theirs.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    ours = LDCM("vitb").eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    theirs.load_state_dict(ours.state_dict(), strict=True)
    t = {k: torch.from_numpy(v) for k, v in feeds.items()}
    coarse = t["coarse_depth"]

    def prep(image, prior):
        smask = theirs._valid_depth_mask(prior)
        med = median(prior)
        cmask = theirs._valid_depth_mask(coarse)
        enc = torch.cat([theirs._masked_log_depth(prior, smask, med), smask.float(),
                         theirs._masked_log_depth(coarse, cmask, med)], 1)
        return enc, med, None, None, coarse

    theirs.prepare_input = prep
    with torch.no_grad():
        a = theirs(t["image"], t["sparse_depth"])["points_pred"]
        b = ours(t["image"], t["sparse_depth"], t["sparse_mask"], t["coarse_depth"], median(t["sparse_depth"]).reshape(1))
    n = len(ours.state_dict())
    return [f"authors' LDCMModel('vitb') vs ours: {n} state-dict tensors, strict load both ways OK; "
            f"max abs diff of points at 476x644: {float((a - b).abs().max()):.3g} (max |points| {float(a.abs().max()):.3g})"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per row (median and min reported)")
    ap.add_argument("--skip-ldcm", action="store_true", help="skip the LDCM export and network rows")
    ap.add_argument("--config", default="vitb", choices=["vitb", "small"], help="LDCM size (vitb = published)")
    ap.add_argument("--authors-repo", default=None,
                    help="folder holding the authors' `ldcm` package, to compare keys and outputs")
    ap.add_argument("--workdir", default=None, help="where to write the exported ONNX (default: a temp dir)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import onnxruntime as ort

    rows = bench_processing(max(args.repeat, 5) * 4)
    notes = []
    if not args.skip_ldcm:
        with tempfile.TemporaryDirectory() as tmp:
            wd = Path(args.workdir) if args.workdir else Path(tmp)
            wd.mkdir(parents=True, exist_ok=True)
            r, notes = bench_ldcm(args.repeat, wd, args.authors_repo, args.config)
            rows = r + rows
    threads = os.environ.get("OMP_NUM_THREADS", "default")
    print(f"\nper 480x640 view; {os.cpu_count()} CPUs, onnxruntime {ort.__version__} "
          f"(CPUExecutionProvider), OMP_NUM_THREADS={threads}")
    w = max(len(r[0]) for r in rows)
    print(f"{'step':<{w}}  {'median ms':>10}  {'min ms':>9}")
    print("-" * (w + 23))
    for name, med, mn in rows:
        print(f"{name:<{w}}  {med * 1e3:10.1f}  {mn * 1e3:9.1f}")
    for n in notes:
        print("*", n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
