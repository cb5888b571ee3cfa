"""``python -m sfm_densify.train {data,fit,export}``: see :mod:`sfm_densify.train`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sfm_densify.train",
                                 description="Generate data for, train and export LDCM-small.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data", help="generate the training frames (offline, deterministic, resumable)")
    d.add_argument("out", type=Path, help="folder for the shards (kept out of git)")
    d.add_argument("--scenes", type=int, default=96, help="training scenes (seeds 1000 and up)")
    d.add_argument("--val-scenes", type=int, default=4, help="validation scenes (the next seeds)")
    d.add_argument("--views", type=int, default=24, help="views per scene")
    d.add_argument("--sfm-every", type=int, default=16, help="every n-th scene uses a real pycolmap SfM (0: none)")
    f = sub.add_parser("fit", help="train, or resume a run")
    f.add_argument("data", type=Path, help="folder written by `data`")
    f.add_argument("run", type=Path, help="run folder (config, checkpoint, losses.csv/png, model.pt)")
    f.add_argument("--steps", type=int, default=None, help="optimiser steps in all (default: the config's)")
    f.add_argument("--batch", type=int, default=None, help="frames per step")
    f.add_argument("--max-steps", type=int, default=None, help="stop at this step (resume later)")
    f.add_argument("--seed", type=int, default=None, help="seed of weights, batches and loss anchors")
    e = sub.add_parser("export", help="write the ONNX file (refiner contract, dynamic sides)")
    e.add_argument("run", type=Path, help="run folder with model.pt (or checkpoint.pt)")
    e.add_argument("out", type=Path, help="the .onnx file to write")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.cmd == "data":
        from .data import DataConfig, generate

        cfg = DataConfig(scenes=args.scenes, val_scenes=args.val_scenes, views_per_scene=args.views,
                         sfm_every=args.sfm_every)
        print(json.dumps(generate(args.out, cfg, progress=not args.quiet), indent=1))
    elif args.cmd == "fit":
        from dataclasses import replace

        from .trainer import TrainConfig, fit

        cfg = TrainConfig()
        over = {k: v for k, v in (("steps", args.steps), ("batch", args.batch), ("seed", args.seed)) if v is not None}
        cfg = replace(cfg, **over)
        print(json.dumps(fit(args.data, args.run, cfg, max_steps=args.max_steps, progress=not args.quiet), indent=1))
    else:
        from .export import export_run

        res = export_run(args.run, args.out)
        print(json.dumps({"path": str(res.path), "max_abs_diff": res.max_abs_diff,
                          "max_abs_value": res.max_abs_value, "metadata": res.metadata}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
