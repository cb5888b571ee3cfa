"""``sfm-densify``: the command line, a thin shell over :mod:`sfm_densify`.

Exit status (README, "Exit codes"): 0 ok; 1 an error the tool explains
(:class:`~sfm_densify.errors.SfmDensifyError`); 2 usage; 3 ``--strict`` and some views
were skipped; 4 empty result; 130 interrupted (SIGINT); 143 terminated (SIGTERM).
Any other exception is a bug and shows its traceback.
"""

from __future__ import annotations

import logging
import signal
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import click

from sfm_densify import __version__

from .export_onnx import export_onnx
from .options import config_options, pop_config_overrides

logger = logging.getLogger("sfm_densify")

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_SKIPPED, EXIT_EMPTY = 0, 1, 2, 3, 4
EXIT_SIGINT, EXIT_SIGTERM = 130, 143


class Terminated(BaseException):
    """Raised in the main thread when the process receives SIGTERM."""


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def common_options(f):
    """Options of every command that runs a stage (not part of a config)."""
    for o in reversed([
        click.option("--no-progress", is_flag=True, help="Hide progress bars."),
        click.option("-v", "--verbose", count=True, help="-v: info, -vv: debug logging."),
    ]):
        f = o(f)
    return f


def cluster_option(f):
    return click.option(
        "--scheduler", metavar="ADDRESS", default=None,
        help="Run the per-view depth and the fusion tiles on a Dask cluster: the scheduler's address "
             "(tcp://host:8786). Its workers must see IMAGE_DIR and OUT_DIR at the same paths; this process "
             "holds OUT_DIR's lock and writes every output. Needs the [cluster] extra.")(f)


@contextmanager
def _client(scheduler: Optional[str]):
    if scheduler is None:
        yield None
        return
    from sfm_densify.parallel import dask_client

    client = dask_client(scheduler)
    try:
        yield client
    finally:
        client.close()


def run_options(f):
    for o in reversed([
        click.option("--overwrite", is_flag=True,
                     help="Delete this tool's previous outputs in OUT_DIR first. Without it, a previous run "
                          "with the same options and inputs is resumed (finished views reused)."),
        click.option("--strict", is_flag=True, help="Exit with status 3 when any view was skipped."),
    ]):
        f = o(f)
    return f


def _config(ctx: click.Context, kw: dict, parts=("depth", "fusion", "top")):
    from sfm_densify.config import DensifyConfig

    preset, overrides = pop_config_overrides(ctx, kw, parts)
    return DensifyConfig.from_preset(preset, **overrides)


def _depth_summary(totals: dict) -> list[str]:
    lines = [f"{totals.get('done', 0)} of {totals.get('views', 0)} views densified "
             f"({totals.get('skipped', 0)} skipped, {totals.get('resumed', 0)} resumed) "
             f"in {totals.get('wall_s', 0):.1f} s"]
    for name, reason in (totals.get("skipped_views") or {}).items():
        lines.append(f"  skipped {name}: {reason}")
    h = totals.get("heldout")
    if h and h.get("predicted"):
        lines.append(f"held-out SfM points: REL {h['rel']:.4f}, delta1 {h['delta1']:.4f} "
                     f"over {h['predicted']} observations")
    return lines


def _fusion_summary(res) -> list[str]:
    s = res.summary
    lines = [f"point cloud: {res.fused_ply} ({s['fused_points']} points)"]
    if res.mesh_ply:
        lines.append(f"mesh: {res.mesh_ply} ({s['mesh_triangles']} triangles)")
    return lines


def _strict_status(strict: bool, totals: dict) -> int:
    return EXIT_SKIPPED if strict and totals.get("skipped", 0) else EXIT_OK


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="sfm-densify")
def cli() -> None:
    """Dense metric depth, point clouds and meshes from a COLMAP reconstruction.

    Lengths are in SfM units unless --scale (metres per SfM unit) is given; pixels are
    those of the undistorted views.
    """


@cli.command()
@click.argument("sparse_dir", type=click.Path(path_type=Path))
@click.argument("image_dir", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
@config_options()
@run_options
@cluster_option
@common_options
@click.pass_context
def run(ctx, sparse_dir: Path, image_dir: Path, out_dir: Path, overwrite: bool, strict: bool,
        scheduler: Optional[str], no_progress: bool, verbose: int, **kw) -> int:
    """Both stages: per-view depth of the COLMAP model in SPARSE_DIR (binary or text, or its
    parent holding 0/) whose images are in IMAGE_DIR, then fusion, into OUT_DIR (depth/,
    fused.ply, mesh.ply, report.json)."""
    from sfm_densify.pipeline import depth_stage, fuse_stage

    _setup_logging(verbose)
    cfg = _config(ctx, kw)
    with _client(scheduler) as client:
        depth = depth_stage(cfg, sparse_dir, image_dir, out_dir, overwrite=overwrite, progress=not no_progress,
                            client=client)
        fused = fuse_stage(cfg, out_dir, image_dir=image_dir, progress=not no_progress, client=client)
    click.echo("\n".join(_depth_summary(depth.totals) + _fusion_summary(fused)
                         + [f"report: {out_dir / 'report.json'}"]))
    return _strict_status(strict, depth.totals)


@cli.command()
@click.argument("sparse_dir", type=click.Path(path_type=Path))
@click.argument("image_dir", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
@config_options(("depth", "top"))
@run_options
@cluster_option
@common_options
@click.pass_context
def depth(ctx, sparse_dir: Path, image_dir: Path, out_dir: Path, overwrite: bool, strict: bool,
          scheduler: Optional[str], no_progress: bool, verbose: int, **kw) -> int:
    """The depth stage only: per-view depth maps, cameras and report in OUT_DIR (fuse them later
    with `sfm-densify fuse OUT_DIR`)."""
    from sfm_densify.pipeline import depth_stage

    _setup_logging(verbose)
    cfg = _config(ctx, kw, ("depth", "top"))
    with _client(scheduler) as client:
        res = depth_stage(cfg, sparse_dir, image_dir, out_dir, overwrite=overwrite, progress=not no_progress,
                          client=client)
    click.echo("\n".join(_depth_summary(res.totals) + [f"depth maps: {out_dir / 'depth'}"]))
    return _strict_status(strict, res.totals)


@cli.command()
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--image-dir", type=click.Path(path_type=Path), default=None,
              help="Folder of the original images, for colours. Default: the one the depth stage recorded "
                   "in OUT_DIR/run.json.")
@config_options(("fusion", "top"))
@cluster_option
@common_options
@click.pass_context
def fuse(ctx, out_dir: Path, image_dir: Optional[Path], scheduler: Optional[str], no_progress: bool, verbose: int,
         **kw) -> int:
    """The fusion stage only: fuse the depth maps in OUT_DIR/depth (with OUT_DIR/cameras.json
    beside them) into OUT_DIR/fused.ply and OUT_DIR/mesh.ply."""
    from sfm_densify.pipeline import fuse_stage

    _setup_logging(verbose)
    cfg = _config(ctx, kw, ("fusion", "top"))
    with _client(scheduler) as client:
        res = fuse_stage(cfg, out_dir, image_dir=image_dir, progress=not no_progress, client=client)
    click.echo("\n".join(_fusion_summary(res)))
    return EXIT_OK


@cli.command()
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--scene", type=click.Choice(["standard", "tiny"]), default="standard", show_default=True,
              help="Scene size: 'standard' (24 views of 640x480 pixels) or 'tiny' (8 views of 320x240, "
                   "for a quick check).")
@click.option("--example-seed", type=int, default=0, show_default=True, help="Seed of the procedural scene.")
@config_options()
@click.option("--overwrite", is_flag=True, help="Densify again (the scene itself is reused).")
@common_options
@click.pass_context
def example(ctx, out_dir: Path, scene: str, example_seed: int, overwrite: bool, no_progress: bool,
            verbose: int, **kw) -> int:
    """Build the embedded example in OUT_DIR (a procedural textured scene rendered with Open3D,
    with ground truth, then a real pycolmap SfM on its images), densify it into OUT_DIR/dense
    and print its scores against the ground truth."""
    from sfm_densify.demo.evaluate import format_table
    from sfm_densify.demo.example import run_example

    _setup_logging(verbose)
    cfg = _config(ctx, kw)
    _, result, metrics = run_example(out_dir, scene=scene, seed=example_seed, config=cfg, overwrite=overwrite,
                                     progress=not no_progress)
    fusion = result.report.get("fusion", {})
    click.echo("\n".join(_depth_summary(result.report.get("depth", {})) + [
        f"point cloud: {result.fused_ply} ({fusion.get('fused_points', 0)} points)",
        f"report: {result.out_dir / 'report.json'}",
        f"preview (image | depth | confidence | error vs ground truth; the cloud from two cameras): "
        f"{result.out_dir / 'preview.jpg'}"]))
    click.echo("\nagainst the ground truth (depth per view; fused points after a Sim3 to the GT frame):")
    click.echo(format_table(metrics["rows"]))
    return EXIT_OK


cli.add_command(export_onnx)


def _on_sigterm(signum, frame):  # noqa: ARG001
    raise Terminated()


def main(argv: Optional[list[str]] = None) -> None:
    """Entry point: runs the click group and maps outcomes to the exit codes above."""
    from sfm_densify.errors import EmptyResultError, SfmDensifyError

    # our handler replaces any native one (pycolmap's glog would print a stack dump)
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        status = cli.main(args=argv, prog_name="sfm-densify", standalone_mode=False)
    except Terminated:
        click.echo("terminated: finished views are kept; run the same command again to resume", err=True)
        sys.exit(EXIT_SIGTERM)
    except (KeyboardInterrupt, click.exceptions.Abort):
        click.echo("interrupted: finished views are kept; run the same command again to resume", err=True)
        sys.exit(EXIT_SIGINT)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except EmptyResultError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_EMPTY)
    except SfmDensifyError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_ERROR)
    sys.exit(status if isinstance(status, int) else EXIT_OK)


if __name__ == "__main__":
    main()
