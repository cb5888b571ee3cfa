"""``sfm-densify``: the command line, a thin shell over :mod:`sfm_densify`."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from cli.export_onnx import export_onnx
from sfm_densify import __version__
from sfm_densify.pipeline import DEFAULT_OPTIONS as _D

logger = logging.getLogger("sfm_densify")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def densify_options(f):
    """Options shared by ``run`` and ``example``."""
    opts = [
        click.option("--prior", default=None, metavar="NAME|PATH",
                     help="Relative-depth prior: 'planar' (embedded, piecewise-planar completion of the "
                          "sparse depth, no model file) or a Depth Anything V2 / MoGe ONNX file or "
                          "model name in the cache folder. Default: $SFM_DENSIFY_PRIOR_MODEL if set, "
                          "else 'planar'."),
        click.option("--prior-model", "prior_model", default=None, metavar="PATH",
                     help="Same as --prior PATH (an ONNX prior model file)."),
        click.option("--refiner-model", "refiner", default=None, metavar="PATH",
                     help="LDCM point-map refiner ONNX file or cached model name, or 'none'. Default: "
                          "$SFM_DENSIFY_REFINER_MODEL if set, else no refinement (the aligned depth "
                          "is the result)."),
        click.option("--prior-sha256", default=None, metavar="HEX",
                     help="Expected sha256 of the prior model file (checked before loading)."),
        click.option("--refiner-sha256", default=None, metavar="HEX",
                     help="Expected sha256 of the refiner model file (checked before loading)."),
        click.option("--alignment", type=click.Choice(["poisson", "global", "lwlr"]), default=_D["alignment"],
                     show_default=True,
                     help="How the prior is fitted to the SfM depth: Poisson gradient-domain alignment "
                          "(LDCM eqs. 1-4), a global scale and shift (eq. 2), or local weighted linear "
                          "regression."),
        click.option("--lam", type=float, default=_D["lam"], show_default=True,
                     help="Poisson data-term weight per SfM point (unitless; relative to one pixel's "
                          "gradient term)."),
        click.option("--scale", type=float, default=None, metavar="M_PER_UNIT",
                     help="Metres per SfM unit. Given: every output (depth, clouds, poses, voxel size) "
                          "is in metres. Not given: outputs are in SfM units."),
        click.option("--voxel-size", type=float, default=None,
                     help="TSDF voxel edge in output units (SfM units, or metres with --scale). Default: "
                          "the footprint of 2 pixels at the median SfM depth."),
        click.option("--depth-max", type=float, default=None,
                     help="Depths beyond this are not fused, output units. Default: 1.5 x the 98th "
                          "percentile of SfM depths."),
        click.option("--weight-threshold", type=float, default=_D["weight_threshold"], show_default=True,
                     help="TSDF extraction threshold: a surface is kept where its accumulated weight "
                          "(the number of views that saw it) is strictly above this; 1 keeps surfaces "
                          "seen by 2 or more views."),
        click.option("--consistency-views", type=int, default=_D["consistency_views"], show_default=True,
                     help="Each view's depth is checked against this many neighbouring views (those "
                          "sharing the most SfM points); 0 turns the check off."),
        click.option("--min-support", type=int, default=_D["min_support"], show_default=True,
                     help="Only pixels whose depth this many neighbours agree with are fused "
                          "(0 = fuse every pixel). Per-pixel counts go to OUT/confidence/."),
        click.option("--consistency-tol", type=float, default=_D["consistency_tol"], show_default=True,
                     help="Relative depth difference (fraction, 0.02 = 2%) under which a neighbour "
                          "agrees with a pixel."),
        click.option("--max-image-size", type=int, default=_D["max_image_size"], show_default=True,
                     help="Longest side of the undistorted views in pixels (-1 = native resolution)."),
        click.option("--min-points", type=int, default=_D["min_points"], show_default=True,
                     help="Views with fewer SfM points (count) are skipped and reported."),
        click.option("--holdout-fraction", type=float, default=_D["holdout_fraction"], show_default=True,
                     help="Share of SfM tracks (0-1) withheld from the input and scored: REL and delta1 "
                          "at the pixels that observed them go to report.json."),
        click.option("--holdout-seed", type=int, default=_D["holdout_seed"], show_default=True, help="Seed of the holdout split."),
        click.option("--max-views", type=int, default=None,
                     help="Process only the first N views, by image name."),
        click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=_D["device"],
                     show_default=True, help="Device for TSDF fusion and ONNX models (auto: CUDA if available)."),
        click.option("--no-mesh", is_flag=True, help="Do not write OUT/mesh.ply."),
        click.option("--overwrite", is_flag=True,
                     help="Replace a previous run in OUT_DIR. Without it a previous run with the same "
                          "options is resumed (finished views reused)."),
        click.option("--no-progress", is_flag=True, help="Hide progress bars."),
        click.option("-v", "--verbose", count=True, help="-v: info, -vv: debug logging."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _densify_kwargs(kw: dict) -> dict:
    prior_model = kw.pop("prior_model")
    if prior_model:
        kw["prior"] = prior_model
    kw["mesh"] = not kw.pop("no_mesh")
    kw["progress"] = not kw.pop("no_progress")
    _setup_logging(kw.pop("verbose"))
    return kw


def _summary(result) -> str:
    t = result.report.get("totals", {})
    lines = [f"{t.get('done', 0)} of {t.get('views', 0)} views densified "
             f"({t.get('skipped', 0)} skipped, {t.get('resumed', 0)} resumed) in {t.get('wall_s', 0):.1f} s",
             f"point cloud: {result.fused_ply} ({t.get('fused_points', 0)} points)"]
    if result.mesh_ply:
        lines.append(f"mesh: {result.mesh_ply} ({t.get('mesh_triangles', 0)} triangles)")
    if "heldout" in t:
        h = t["heldout"]
        lines.append(f"held-out SfM points: REL {h['rel']:.4f}, delta1 {h['delta1']:.4f} "
                     f"over {h['predicted']} observations")
    lines.append(f"report: {result.out_dir / 'report.json'}")
    return "\n".join(lines)


def _fail(exc: Exception) -> None:
    click.echo(f"error: {exc}", err=True)
    sys.exit(1)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sfm-densify")
def main() -> None:
    """Dense metric depth, point clouds and meshes from a COLMAP reconstruction."""


@main.command()
@click.argument("sparse_dir", type=click.Path(path_type=Path))
@click.argument("image_dir", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
@densify_options
def run(sparse_dir: Path, image_dir: Path, out_dir: Path, **kw) -> None:
    """Densify the COLMAP model in SPARSE_DIR (binary or text; or its parent holding 0/) whose
    images are in IMAGE_DIR, writing OUT_DIR/fused.ply, OUT_DIR/mesh.ply, OUT_DIR/depth/ and
    OUT_DIR/report.json."""
    from sfm_densify import densify

    kw = _densify_kwargs(kw)
    try:
        result = densify(sparse_dir, image_dir, out_dir, **kw)
    except (ValueError, RuntimeError, OSError) as exc:
        _fail(exc)
    click.echo(_summary(result))


@main.command()
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--preset", type=click.Choice(["default", "tiny"]), default="default", show_default=True,
              help="Scene size: 'default' (about 24 views of 640x480 pixels) or 'tiny' (8 views of "
                   "320x240, for a quick check).")
@click.option("--example-seed", type=int, default=0, show_default=True,
              help="Seed of the procedural scene.")
@densify_options
def example(out_dir: Path, preset: str, example_seed: int, **kw) -> None:
    """Build the embedded example in OUT_DIR (a procedural textured scene rendered with Open3D,
    with ground truth, then a real pycolmap SfM on its images) and densify it into OUT_DIR/dense."""
    from sfm_densify.evaluate import format_table
    from sfm_densify.example import run_example

    kw = _densify_kwargs(kw)
    try:
        _, result, metrics = run_example(out_dir, preset=preset, seed=example_seed, **kw)
    except (ValueError, RuntimeError, OSError) as exc:
        _fail(exc)
    click.echo(_summary(result))
    click.echo("\nagainst the ground truth (depth per view; fused points after a Sim3 to the GT frame):")
    click.echo(format_table(metrics["rows"]))


main.add_command(export_onnx)

if __name__ == "__main__":
    main()
