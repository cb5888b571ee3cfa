"""``sfm-densify export-onnx``: the LDCM PyTorch checkpoint -> the refiner ONNX contract."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import click

logger = logging.getLogger("sfm_densify.export_onnx")


@click.command("export-onnx")
@click.argument("checkpoint", type=click.Path(path_type=Path), metavar="CHECKPOINT")
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path), metavar="OUT.onnx")
@click.option("--arch", type=click.Choice(["ldcm-vitb", "ldcm-small"]), default="ldcm-vitb", show_default=True,
              help="'ldcm-vitb': the authors' network (CHECKPOINT is their ldcm.pt; fixed input size, see "
                   "--height/--width). 'ldcm-small': the project's own network (CHECKPOINT is a training run "
                   "folder of `python -m sfm_densify.train fit`, or its model.pt / checkpoint.pt); dynamic "
                   "sides, padded at run time to multiples of 32 pixels; --config, --height, --width and "
                   "--dynamic-batch do not apply.")
@click.option("--config", type=click.Choice(["vitb", "small"]), default="vitb", show_default=True,
              help="ldcm-vitb network size: 'vitb' is the published LDCM checkpoint (ViT-B image encoder); "
                   "'small' a tiny variant of the same architecture, for tests.")
@click.option("--height", type=int, default=476, show_default=True,
              help="Fixed network input height in pixels (a multiple of 14, at least 56). Views of any size are "
                   "scaled to fit and padded to height x width at run time.")
@click.option("--width", type=int, default=644, show_default=True,
              help="Fixed network input width in pixels (a multiple of 14). 476 x 644 suits 480 x 640 "
                   "views; the authors trained at 250k-500k pixels per image.")
@click.option("--opset", type=int, default=17, show_default=True,
              help="ONNX opset version (17 or later).")
@click.option("--random-weights", is_flag=True,
              help="Ignore CHECKPOINT (pass '-') and export random weights, for timing and tests.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the random weights (with --random-weights).")
@click.option("--dynamic-batch", is_flag=True,
              help="Make the batch axis dynamic (sfm-densify always feeds one view).")
@click.option("--no-check", is_flag=True,
              help="Skip the onnxruntime-vs-PyTorch comparison on random inputs after export.")
@click.option("--tolerance", type=float, default=1e-3, show_default=True,
              help="Largest accepted |onnxruntime - PyTorch| on the check, in the sparse depth's units "
                   "(the check inputs have depths of 1-10 units); above it the command fails.")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def export_onnx(checkpoint, out, arch, config, height, width, opset, random_weights, seed, dynamic_batch,
                no_check, tolerance, verbose):
    """Export the LDCM refiner CHECKPOINT (the authors' ldcm.pt, or an LDCM-small run) to OUT.onnx.

    The ONNX file takes image (1,3,H,W) RGB in [0,1], sparse_depth (1,1,H,W) (0 = missing),
    sparse_mask (1,1,H,W), coarse_depth (1,1,H,W) (0 = none) and depth_scale (1,) (median of
    the sparse depth), and returns points (1,H,W,3) in the camera frame, in the sparse
    depth's units; see docs/models.md. Use it with `sfm-densify run --refiner OUT.onnx`.
    Needs PyTorch (pip install torch==2.13.0) and onnx.
    """
    logging.basicConfig(level=logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise click.ClickException(f"export-onnx needs torch and onnx ({exc}); pip install torch==2.13.0 onnx")
    small = arch == "ldcm-small"
    if random_weights:
        ckpt = None
    else:
        if not (checkpoint.exists() if small else checkpoint.is_file()):
            raise click.ClickException(
                f"{checkpoint}: {'training run' if small else 'checkpoint'} not found ("
                + ("train one with `python -m sfm_densify.train fit`" if small else
                   "download ldcm.pt from the authors' release") + ", or use --random-weights)")
        ckpt = checkpoint
    t0 = time.perf_counter()
    try:
        if small:
            from sfm_densify.train.export import export_run

            res = export_run(ckpt, out, seed=seed, opset=opset, check=not no_check)
            what = "ldcm-small, dynamic sides (multiples of 32)"
        else:
            from sfm_densify.models.export import export_ldcm_onnx

            res = export_ldcm_onnx(ckpt, out, config=config, height=height, width=width, opset=opset,
                                   seed=seed, dynamic_batch=dynamic_batch, check=not no_check)
            what = f"{config}, {height}x{width}"
    except (ValueError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc))
    size_mb = out.stat().st_size / 2**20
    click.echo(f"wrote {out} ({size_mb:.1f} MiB, {what}, opset {opset}) in {time.perf_counter() - t0:.1f} s")
    if res.max_abs_diff is not None:
        click.echo(f"onnxruntime vs PyTorch: max abs diff {res.max_abs_diff:.3g} "
                   f"(max |points| {res.max_abs_value:.3g})")
        if res.max_abs_diff > tolerance:
            raise click.ClickException(f"max abs diff {res.max_abs_diff:.3g} above --tolerance {tolerance}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(export_onnx())
