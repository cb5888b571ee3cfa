"""The training loop of LDCM-small: reproducible, resumable, logged (PyTorch).

``RUN/`` holds ``config.json`` (this config, the network's, the data summary, the
commit), ``checkpoint.pt`` (model, optimiser, step; written atomically every
``ckpt_every`` steps and at the end), ``losses.csv`` (one row per ``log_every`` steps;
validation columns every ``val_every``), ``losses.png`` (the curves) and ``model.pt``
(the final weights). The batch of step ``t`` is drawn from ``numpy.random.default_rng(
[seed, t])`` and the loss's anchors from a torch generator seeded with ``(seed, t)``, so a
resumed run draws exactly what an uninterrupted one would.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .data import FrameSet
from .losses import total_loss
from .network import LDCMSmall, LDCMSmallConfig, count_parameters

logger = logging.getLogger(__name__)

CSV_FIELDS = ("step", "lr", "loss", "global", "local", "normal", "ray", "log_l2", "seconds", "val_rel_coarse",
              "val_rel_refined")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    Attributes
    ----------
    steps : optimiser steps in all.
    batch : frames per step.
    lr : peak learning rate (AdamW), reached after ``warmup`` of the steps, then cosine to
        ``lr_min``.
    weight_decay, grad_clip : AdamW decoupled weight decay; gradient-norm clip.
    w_local, w_normal, w_ray, w_log_l2 : loss weights (``global`` has 1; ``log_l2`` is the
        auxiliary squared log-depth error, :func:`.losses.log_depth_l2`).
    seed : seeds the initial weights, the batches and the loss's anchors.
    log_every, val_every, ckpt_every : steps between CSV rows, validation passes, checkpoints.
    threads : CPU threads for torch (0: torch's default).
    crop : (h, w) random window of each stored frame per step (None: the whole frame);
        smaller windows give more frames per step for the same compute.
    """

    steps: int = 4000
    batch: int = 8
    lr: float = 2e-3
    lr_min: float = 2e-5
    warmup: float = 0.05
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    w_local: float = 1.0
    w_normal: float = 0.1
    w_ray: float = 0.1
    w_log_l2: float = 2.0
    crop: Optional[tuple] = (160, 224)
    seed: int = 0
    log_every: int = 10
    val_every: int = 250
    ckpt_every: int = 100
    threads: int = 2


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine from ``lr`` to ``lr_min``."""
    warm = max(1, int(cfg.warmup * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(t, 1.0)))


def _device() -> torch.device:
    if torch.cuda.is_available():
        logger.info("training on CUDA: %s", torch.cuda.get_device_name(0))
        return torch.device("cuda")
    logger.info("training on the CPU with %d threads (no CUDA device)", torch.get_num_threads())
    return torch.device("cpu")


def _tensors(batch: dict, device) -> dict:
    return {k: torch.from_numpy(v).to(device) for k, v in batch.items()}


def git_commit() -> str:
    """The project's git commit (with ``-dirty`` for uncommitted changes), or ``unknown``."""
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def validation_rel(model: LDCMSmall, frames: FrameSet, device, batch: int = 8) -> tuple[float, float]:
    """Mean per-frame REL of the coarse and of the refined depth over the validation
    frames, on the pixels with ground truth and coarse depth."""
    model.eval()
    rel_c, rel_r = [], []
    with torch.no_grad():
        for s in range(0, len(frames), batch):
            b = _tensors(frames.batch(range(s, min(s + batch, len(frames)))), device)
            log_depth, _ = model.forward_parts(b["image"], b["sparse_depth"], b["sparse_mask"], b["coarse_depth"],
                                               b["depth_scale"])
            z = torch.exp(log_depth.clamp(-10, 10)) * b["depth_scale"].view(-1, 1, 1, 1)
            gt, co = b["gt_depth"], b["coarse_depth"]
            m = (gt > 0) & (co > 0)
            for i in range(len(gt)):
                mi = m[i]
                if mi.any():
                    rel_c.append(float(((co[i][mi] - gt[i][mi]).abs() / gt[i][mi]).mean()))
                    rel_r.append(float(((z[i][mi] - gt[i][mi]).abs() / gt[i][mi]).mean()))
    model.train()
    return float(np.mean(rel_c)), float(np.mean(rel_r))


def _save_atomic(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plot_losses(csv_path: Path, png_path: Path) -> None:
    """The training loss (log scale) and the validation REL against the step, as a PNG
    drawn with OpenCV (no plotting library needed)."""
    import cv2

    from ..imageio import encode_png

    rows = list(csv.DictReader(csv_path.open()))
    if not rows:
        return
    W, H, pad = 900, 420, 50
    img = np.full((H, W, 3), 255, np.uint8)
    steps = np.array([float(r["step"]) for r in rows])
    series = {"loss": ((200, 60, 20), [float(r["loss"]) for r in rows])}
    for key, colour in (("val_rel_coarse", (20, 20, 200)), ("val_rel_refined", (20, 160, 20))):
        pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key)]
        if pts:
            series[key] = (colour, pts)
    vals = [v for _, ys in series.values() for v in (ys if not isinstance(ys[0], tuple) else [y for _, y in ys])]
    lo, hi = np.log10(max(min(vals), 1e-6)), np.log10(max(vals))
    hi = hi if hi > lo else lo + 1
    smax = max(steps.max(), 1)

    def xy(s, v):
        x = pad + (W - 2 * pad) * s / smax
        y = H - pad - (H - 2 * pad) * (np.log10(max(v, 1e-6)) - lo) / (hi - lo)
        return int(x), int(y)

    cv2.rectangle(img, (pad, pad), (W - pad, H - pad), (0, 0, 0), 1)
    for k, (name, (colour, ys)) in enumerate(series.items()):
        pts = list(zip(steps, ys)) if not isinstance(ys[0], tuple) else ys
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, xy(*a), xy(*b), colour, 1, cv2.LINE_AA)
        cv2.putText(img, name, (pad + 10, pad + 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    cv2.putText(img, f"step 0..{int(smax)}; log10 y in [{lo:.2f}, {hi:.2f}]", (pad, H - 15),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    tmp = png_path.with_name(png_path.name + ".tmp")
    tmp.write_bytes(encode_png(img))
    os.replace(tmp, png_path)


def fit(data_dir: Path | str, run_dir: Path | str, cfg: TrainConfig = TrainConfig(),
        net: LDCMSmallConfig = LDCMSmallConfig(), *, max_steps: Optional[int] = None,
        progress: bool = True) -> dict:
    """Train (or resume) LDCM-small on the frames in ``data_dir``; outputs in ``run_dir``.

    ``max_steps`` stops early at that step (a checkpoint is written; the run resumes
    later), e.g. for tests. Returns a summary: steps done, seconds, last losses,
    validation REL of the coarse and refined depth, the device.
    """
    from tqdm import tqdm

    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = _device()
    train = FrameSet(data_dir, "train")
    try:
        val = FrameSet(data_dir, "val")
    except FileNotFoundError:
        val = None
    ckpt_path, csv_path = run / "checkpoint.pt", run / "losses.csv"
    config_path = run / "config.json"
    if config_path.exists():
        old = json.loads(config_path.read_text())
        same = json.loads(json.dumps(asdict(cfg))) == old.get("train")
        if not same or old.get("network") != net.to_dict():
            raise ValueError(f"{config_path}: this run was started with other settings; use another run folder")
    torch.manual_seed(cfg.seed)
    model = LDCMSmall(net).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
        logger.info("resuming %s at step %d", run, start)
        if csv_path.exists():  # drop rows logged after the checkpoint
            rows = [r for r in csv.DictReader(csv_path.open()) if int(r["step"]) <= start]
            with csv_path.open("w", newline="") as f:
                w = csv.DictWriter(f, CSV_FIELDS)
                w.writeheader()
                w.writerows(rows)
    data_summary = {}
    if (Path(data_dir) / "data.json").exists():
        data_summary = json.loads((Path(data_dir) / "data.json").read_text())
    if not config_path.exists():
        config_path.write_text(json.dumps({"train": asdict(cfg), "network": net.to_dict(), "data": data_summary,
                                           "data_dir": str(Path(data_dir).resolve()), "frames": len(train),
                                           "parameters": count_parameters(model), "commit": git_commit(),
                                           "torch": torch.__version__}, indent=1))
    if not csv_path.exists():
        with csv_path.open("w", newline="") as f:
            csv.DictWriter(f, CSV_FIELDS).writeheader()
    end = cfg.steps if max_steps is None else min(cfg.steps, max_steps)
    model.train()
    t0 = time.perf_counter()
    acc, last, val_rel = [], {}, (None, None)
    bar = tqdm(range(start, end), desc="training", unit="step", disable=not progress, initial=start,
               total=cfg.steps)
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        b = _tensors(train.batch(rng.integers(0, len(train), cfg.batch), rng,
                                 crop=tuple(cfg.crop) if cfg.crop else None), device)
        gen = torch.Generator(device="cpu").manual_seed(cfg.seed * 1_000_003 + step)
        lr = learning_rate(cfg, step)
        for g in opt.param_groups:
            g["lr"] = lr
        log_depth, rays = model.forward_parts(b["image"], b["sparse_depth"], b["sparse_mask"], b["coarse_depth"],
                                              b["depth_scale"])
        valid = (b["gt_depth"] > 0) & (b["coarse_depth"] > 0)
        loss, parts = total_loss(log_depth, rays, b["gt_depth"], b["gt_rays"], valid, b["depth_scale"],
                                 w_local=cfg.w_local, w_normal=cfg.w_normal, w_ray=cfg.w_ray,
                                 w_log_l2=cfg.w_log_l2, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        acc.append({"loss": float(loss.detach()), **parts})
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            if val is not None:
                val_rel = validation_rel(model, val, device)
        if done % cfg.log_every == 0 or done == end:
            last = {k: float(np.mean([a[k] for a in acc])) for k in acc[0]}
            acc = []
            row = {"step": done, "lr": f"{lr:.3e}", **{k: f"{v:.5f}" for k, v in last.items()},
                   "seconds": f"{time.perf_counter() - t0:.1f}",
                   "val_rel_coarse": "" if val_rel[0] is None else f"{val_rel[0]:.5f}",
                   "val_rel_refined": "" if val_rel[1] is None else f"{val_rel[1]:.5f}"}
            val_rel = (None, None)
            with csv_path.open("a", newline="") as f:
                csv.DictWriter(f, CSV_FIELDS).writerow(row)
            bar.set_postfix(loss=f"{last['loss']:.4f}")
        if done % cfg.ckpt_every == 0 or done == end:
            _save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": done,
                          "train": asdict(cfg), "network": net.to_dict()}, ckpt_path)
    if end == cfg.steps:
        _save_atomic({"model": model.state_dict(), "network": net.to_dict(), "steps": cfg.steps}, run / "model.pt")
    plot_losses(csv_path, run / "losses.png")
    summary = {"steps_done": end, "seconds": time.perf_counter() - t0, "last": last, "device": str(device)}
    if val is not None and end == cfg.steps:
        summary["val_rel_coarse"], summary["val_rel_refined"] = validation_rel(model, val, device)
    return summary
