"""Every option of sfm-densify, in one place: type, default, unit, help and valid range.

A run is described by a :class:`DensifyConfig`, made of a :class:`DepthConfig` (what
changes the per-view depth maps; its fields form the resume signature) and a
:class:`FusionConfig` (how the depth maps are fused). The command line generates its
options from these dataclasses (``sfm_densify_cli.options``), so no option is spelled
twice, and a run's ``OUT/run.json`` records the depth part.

Named presets, in the manner of hloc's ``confs``::

    cfg = DensifyConfig.from_preset("default", lam=2.0, voxel_size=0.01)

Options are addressed by their flat field name (``lam``, ``voxel_size``), which is
unique across the parts; unknown names and out-of-range values raise
:class:`~sfm_densify.errors.ConfigError` naming the option.

Units: "output units" are SfM units, or metres when ``scale`` (metres per SfM unit) is
given; pixels are those of the undistorted views.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import os
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Optional, Union

from .errors import ConfigError

PRIOR_ENV = "SFM_DENSIFY_PRIOR_MODEL"
REFINER_ENV = "SFM_DENSIFY_REFINER_MODEL"

#: Prior names that need no model file.
BUILTIN_PRIORS = ("planar",)
#: Refiner names that need no model file of the user's: "none", and the LDCM-small network
#: shipped in the package.
BUILTIN_REFINERS = ("none", "ldcm-small")


def option(default: Any, help: str, *, unit: Optional[str] = None, choices: Optional[tuple] = None,
           minimum: Optional[float] = None, maximum: Optional[float] = None,
           min_exclusive: bool = False, max_exclusive: bool = False, special: tuple = (),
           flag: Optional[str] = None, hidden_aliases: tuple = (), metavar: Optional[str] = None,
           signature: bool = True, cli: bool = True):
    """A config field with the metadata that validation and the CLI read.

    Parameters
    ----------
    default : the field's default (the ``default`` preset may override it).
    help : one sentence for ``--help``; the unit is appended.
    unit : unit of the value (e.g. "pixels", "output units").
    choices : allowed string values.
    minimum, maximum : numeric range; ``min_exclusive`` / ``max_exclusive`` make it open.
    special : values allowed besides the range (e.g. -1 meaning "native").
    flag : for booleans, the CLI switch pair, e.g. ``"--mesh/--no-mesh"``.
    hidden_aliases : further CLI spellings, accepted but not shown.
    signature : whether the field enters the resume signature (depth options).
    cli : whether the CLI exposes it.
    """
    return field(default=default, metadata=dict(
        help=help, unit=unit, choices=choices, minimum=minimum, maximum=maximum,
        min_exclusive=min_exclusive, max_exclusive=max_exclusive, special=tuple(special), flag=flag,
        hidden_aliases=tuple(hidden_aliases), metavar=metavar, signature=signature, cli=cli))


def cli_flag(name: str) -> str:
    """The command-line spelling of a field name (``voxel_size`` -> ``--voxel-size``)."""
    return "--" + name.replace("_", "-")


def _describe_range(meta: dict) -> str:
    lo, hi = meta["minimum"], meta["maximum"]
    parts = []
    if lo is not None:
        parts.append(f"{'>' if meta['min_exclusive'] else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if meta['max_exclusive'] else '<='} {hi:g}")
    text = " and ".join(parts)
    if meta["special"]:
        text += " (or " + ", ".join(repr(s) for s in meta["special"]) + ")"
    return text


def _check_field(section: str, f: dataclasses.Field, value: Any) -> Any:
    """Validate (and normalise) one field's value; raises ConfigError naming the option."""
    meta = f.metadata
    name = f"{f.name} ({cli_flag(f.name)})"
    optional = "Optional" in str(f.type) or "None" in str(f.type)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"option {name} must be given (got None)")
    kind = str(f.type)
    if kind.startswith("bool"):
        if not isinstance(value, bool):
            raise ConfigError(f"option {name} must be true or false, got {value!r}")
        return value
    if "int" in kind and "Union" not in kind and "float" not in kind:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) and not (
                isinstance(value, numbers.Real) and float(value).is_integer()):
            raise ConfigError(f"option {name} must be an integer, got {value!r}")
        value = int(value)
    elif "float" in kind:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"option {name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"option {name} must be a finite number, got {value!r}")
    if meta["choices"] is not None and isinstance(value, str) and value not in meta["choices"]:
        raise ConfigError(f"option {name} must be one of {', '.join(meta['choices'])}, got {value!r}")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value not in meta["special"]:
        lo, hi = meta["minimum"], meta["maximum"]
        bad = (lo is not None and (value <= lo if meta["min_exclusive"] else value < lo)) or \
              (hi is not None and (value >= hi if meta["max_exclusive"] else value > hi))
        if bad:
            unit = f" {meta['unit']}" if meta["unit"] else ""
            raise ConfigError(f"option {name} must be {_describe_range(meta)}{unit}, got {value!r}")
    return value


class _Section:
    """Validation shared by the config dataclasses (frozen; checked on construction)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.metadata.get("help") is None:
                continue
            object.__setattr__(self, f.name, _check_field(type(self).__name__, f, getattr(self, f.name)))


def _model_spec_ok(value: Any, what: str, builtins: tuple) -> None:
    if value is None or isinstance(value, (str, os.PathLike)):
        if isinstance(value, str) and value.strip() == "":
            raise ConfigError(f"option {what} is empty: give a name ({', '.join(builtins)}) or a file path")
        return
    method = "predict" if what.startswith("prior") else "refine"
    if not (hasattr(value, method) and hasattr(value, "name")):
        raise ConfigError(f"option {what} must be a name, a file path or an object with .name and "
                          f".{method}(), got {type(value).__name__}")


@dataclass(frozen=True)
class DepthConfig(_Section):
    """Options that change the per-view depth maps (they form the resume signature)."""

    prior: Union[str, Path, Any, None] = option(
        None, "Relative-depth prior: 'planar' (embedded piecewise-planar completion of the SfM depth, no "
              "model file), or a Depth Anything V2 / MoGe ONNX file path or a model name in the cache "
              f"folder. Not given: ${PRIOR_ENV} if set, else 'planar'.",
        metavar="NAME|PATH", hidden_aliases=("--prior-model",))
    prior_sha256: Optional[str] = option(
        None, "Expected sha256 of the prior model file, checked before it is opened.", metavar="HEX")
    planar_extrapolation: float = option(
        0.03, "Planar prior: how far beyond the triangulation of the view's SfM points the depth is "
              "extrapolated (along the local plane of the nearest points, or at the nearest point's "
              "depth where they fit none); farther pixels get no depth, unless the multi-view stage "
              "confirms them (--mv-extrapolation).", unit="fraction of the image diagonal",
        minimum=0.0)
    planar_edge_softness: float = option(
        5.0, "Planar prior: edge-aware interpolation. Inside each triangle of SfM points, a point's "
              "weight is divided by e for every this much colour step (the largest on the straight "
              "line from the pixel to the point, each step divided by 1 + half the median "
              "gradient around it, so texture counts little), so a point behind an image edge, on "
              "another surface, hardly counts. 0 = plain linear interpolation. 5 in fast; 4 in the "
              "default preset, whose multi-view stage refines the edges further.",
        unit="CIELAB colour difference, 8-bit scale", minimum=0.0)
    refiner: Union[str, Path, Any, None] = option(
        None, "Refiner of the aligned depth: 'none' (the aligned depth is the result), 'ldcm-small' (the "
              "project's own LDCM-small network, shipped in the package, no download), or an LDCM "
              "point-map ONNX file path or model name in the cache folder. Not given: "
              f"${REFINER_ENV} if set, else 'none'.",
        metavar="NAME|PATH", hidden_aliases=("--refiner-model",))
    refiner_sha256: Optional[str] = option(
        None, "Expected sha256 of the refiner model file, checked before it is opened.", metavar="HEX")
    alignment: str = option(
        "poisson", "How the prior is fitted to the SfM depth: Poisson gradient-domain alignment in log "
                   "depth (LDCM eqs. 1-4), a global scale and shift (eq. 2), or local weighted linear "
                   "regression.", choices=("poisson", "global", "lwlr"))
    lam: float = option(
        1.0, "Poisson data-term weight of one SfM point, relative to one pixel's gradient term.",
        unit="dimensionless", minimum=0.0, min_exclusive=True)
    holdout_fraction: float = option(
        0.0, "Share of SfM tracks withheld from the input and scored at every image that observed them "
             "(REL and delta1 in the report).", unit="fraction 0-1", minimum=0.0, maximum=1.0,
        max_exclusive=True)
    holdout_seed: int = option(0, "Seed of the holdout split.", minimum=0)
    behind_surface_ratio: float = option(
        2.0, "Drop an SfM point seen by 2 images only that lies more than this factor farther than every "
             "one of its (up to 8) nearest points of 3+ images within 15% of the image diagonal (at least "
             "4 must be there): the view would see it through their surface, so it is a window's "
             "reflection or a match on repeated structure. Nearer points are kept (poles in front of "
             "walls). 0 = keep every point.", unit="depth factor", minimum=1.0, min_exclusive=True,
        special=(0.0,))
    min_points: int = option(
        3, "Views with fewer SfM points than this are skipped and reported.", unit="points", minimum=1)
    max_image_size: int = option(
        -1, "Longest side of the undistorted views; -1 keeps the native resolution.", unit="pixels",
        minimum=16, special=(-1,))
    scale: Optional[float] = option(
        None, "Metres per SfM unit. Given: every output length (depth, poses, clouds, voxel size) is in "
              "metres. Not given: outputs are in SfM units.", unit="metres per SfM unit", minimum=0.0,
        min_exclusive=True, metavar="M_PER_UNIT")
    max_views: Optional[int] = option(
        None, "Densify only the first N views (by image name), for quick trials.", unit="views",
        minimum=1, signature=False, metavar="N")
    model_index: Optional[int] = option(
        None, "Which model of a sparse folder holding numbered models (0/, 1/, ...). Not given: the folder "
              "itself is a model, or it holds exactly one; several are refused with a listing.",
        minimum=0, signature=False, metavar="N")
    image_list: Optional[str] = option(
        None, "Text file with one image name per line (as in the COLMAP model; '#' starts a comment): "
              "densify only those. The other registered images still serve as multi-view sources.",
        signature=False, metavar="FILE")
    mask_dir: Optional[str] = option(
        None, "Folder of masks named as COLMAP names them, <image name>.png (sub/a.jpg -> sub/a.jpg.png), at "
              "the original image's size; zero pixels are ignored: they get no depth (so they are never "
              "fused) and the SfM points seen there are not used. An image without a mask file is used "
              "whole.", metavar="DIR")
    sky_mask: bool = option(
        True, "Give no depth to the sky: texture-less, bright, blue regions without SfM points that touch the "
              "image border gravity points away from and lie above the horizon (gravity from the cameras' "
              "mean up axis). Without it the prior spans the sky between the roof edges and fusion keeps "
              "that ceiling.", flag="--sky-mask/--no-sky-mask")
    sky_max_texture: float = option(
        2.5, "Sky mask: grey-level standard deviation of a 9x9-pixel window below which it counts as "
             "texture-less.", unit="grey levels of 0-255", minimum=0.0, min_exclusive=True)
    sky_min_blue: float = option(
        10.0, "Sky mask: how much bluer than red a region must be on average (a white or warm wall at "
              "the top of an indoor view is not sky; a grey overcast sky is then not found either).",
        unit="grey levels of 0-255")
    multiview: bool = option(
        False, "Refine each view's depth photometrically against its neighbouring views (multi-view "
               "stage; on in the default preset, off in fast).", flag="--multiview/--no-multiview")
    mv_sources: int = option(
        4, "Neighbouring views each view's depth is checked against photometrically (multi-view stage): "
           "those sharing the most SfM points with it, at a triangulation angle (75th percentile over the "
           "shared points) of 2-45 degrees.",
        unit="views", minimum=1, maximum=16)
    mv_window: int = option(
        5, "Side of the NCC window of the multi-view stage's last search round and of its long-range "
           "propagation, at its working resolution (half the view's); the first round and the refinement "
           "use 2 more.", unit="pixels",
        minimum=3, maximum=15)
    mv_prior_weight: float = option(
        0.05, "Pull of the multi-view stage towards the input depth, in cost units (1 - NCC); reached "
              "at 10% depth difference, so texture-less regions keep their input depth.",
        unit="cost units", minimum=0.0)
    mv_sweep_planes: int = option(
        48, "Constant-depth planes of the multi-view stage's coarse plane sweep (at a quarter of the "
            "view's resolution, log-spaced over 0.6 to 1.6 times the range of the view's input depth): "
            "it finds depths far from the input's where the images prefer them, such as a wall that "
            "interpolation pulled towards a foreground object. 0: off.", unit="planes", minimum=0, maximum=128)
    mv_view_planes: int = option(
        5, "Planes fitted to each view's plane-sweep depths whose depth the multi-view stage tests as a "
           "hypothesis: a plain wall with too few SfM points for a scene plane. Of those fitted, planes within "
           "25 degrees of horizontal are dropped when the scene planes give the up axis (with "
           "--mv-scene-planes 0 they stay); needs the sweep (--mv-sweep-planes). 0: off.", unit="planes",
        minimum=0, maximum=16)
    mv_long_range_passes: int = option(
        2, "Passes of the multi-view stage's long-range propagation, after its first search round: a "
           "pixel whose depth the photos refute (NCC under 0.5 in a textured --mv-window window; where only "
           "one source sees it, under 0.7; or no source sees it at that depth) takes the depth of the pixel "
           "4, 12 or 32 pixels away (at the stage's half resolution; up, down, left, right) that matches it "
           "best, if with an NCC of 0.7 or more (0.9 with one source): a box without SfM points of its own "
           "that interpolation gave the wall's depth. Well-matched pixels keep their depth. 0: off.",
        unit="passes", minimum=0, maximum=8)
    mv_thin_random: int = option(
        0, "Thin structures (poles, pipes, a sign's post) that the multi-view stage's square windows "
           "straddle with the background behind them: where a pixel's search NCC (the last round's window) "
           "is under 0.8 and its 7-pixel window (at the stage's half resolution) holds a colour edge, a "
           "PatchMatch with colour-weighted windows (each window pixel weighted by how like the centre's its "
           "colour is) tests this many random nearer depths per pixel, its neighbours' depths along four "
           "scans, then 1% steps and a parabola through 0.5%; a pixel takes a depth nearer than its own "
           "(by 5% or more) that matches with NCC 0.6 or more, 0.1 better than its own and 0.25 better than "
           "at 0.8x and 1.25x that depth, in a connected patch of 8 or more pixels. 0: off, the default; 4 helps object-centred captures "
           "with thin parts (see the README) and costs 0.04-0.08 s per 640x480 view.",
        unit="depths per pixel", minimum=0, maximum=64)
    mv_scene_planes: int = option(
        8, "Dominant planes fitted to the SfM points (floors, walls, facades; sequential RANSAC, inliers "
           "within 1% of the median SfM depth) whose depth the multi-view stage tests as a hypothesis in "
           "every view, where it moves the depth by 5% to a factor 2.1 and its point lies within the SfM "
           "points' height range: a floor seen between objects, which interpolation bridges with the "
           "objects' depths, gets the floor's own depth where the images agree. 0: off.", unit="planes",
        minimum=0, maximum=32)
    mv_extrapolation: float = option(
        0.15, "Multi-view stage with the built-in planar prior: the prior's depth is carried this far "
              "beyond the triangulation of the view's SfM points (the wider of this and "
              "--planar-extrapolation), and a pixel beyond --planar-extrapolation keeps a depth only where "
              "the photometric search confirms it: a score of at least --mv-extrapolation-ncc at a distinct "
              "cost minimum (0.8x and 1.25x the depth cost at least 0.05 more, in 1 - NCC), in a "
              "connected patch of at least 0.05% of the view. For walls above the objects and ground near "
              "the camera that hold no SfM point. 0 (or at most --planar-extrapolation): off.",
        unit="fraction of the image diagonal", minimum=0.0)
    mv_extrapolation_ncc: float = option(
        0.7, "Photometric score (the multi-view stage's NCC against its best source views, as written "
             "to OUT/photometric/) that a pixel beyond --planar-extrapolation needs to keep the depth "
             "--mv-extrapolation gave it.", unit="NCC", minimum=0.0, maximum=1.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        _model_spec_ok(self.prior, "prior (--prior)", BUILTIN_PRIORS)
        if self.mv_window % 2 == 0:
            raise ConfigError(f"option mv_window (--mv-window) must be odd, got {self.mv_window}")
        if 0 < self.mv_sweep_planes < 3:
            raise ConfigError(f"option mv_sweep_planes (--mv-sweep-planes) must be 0 (off) or at least 3 (a "
                              f"parabola needs a plane on either side of the best), got {self.mv_sweep_planes}")
        for name in ("prior_sha256", "refiner_sha256"):
            v = getattr(self, name)
            if v is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", str(v).strip()):
                raise ConfigError(f"option {name} ({cli_flag(name)}) must be 64 hex digits, got {v!r}")
        _model_spec_ok(self.refiner, "refiner (--refiner)", BUILTIN_REFINERS)

    @property
    def units(self) -> str:
        """"metres" with a scale, else "SfM units"."""
        return "SfM units" if self.scale is None else "metres"

    @property
    def scale_factor(self) -> float:
        """Output units per SfM unit (1 without a scale)."""
        return 1.0 if self.scale is None else float(self.scale)


@dataclass(frozen=True)
class FusionConfig(_Section):
    """Options of the TSDF fusion of the depth maps (they do not change the depth maps)."""

    voxel_size: Optional[float] = option(
        None, "TSDF voxel edge. Not given: the footprint of 2 pixels at the median SfM depth (large scenes "
              "are fused in tiles, see --tile-size).",
        unit="output units (SfM units, or metres with --scale)", minimum=0.0, min_exclusive=True)
    depth_max: Optional[float] = option(
        None, "Depths beyond this are not fused. Not given: 1.5 x the 98th percentile of SfM depths.",
        unit="output units", minimum=0.0, min_exclusive=True)
    weight_threshold: float = option(
        1.0, "TSDF extraction threshold: a surface is kept where its accumulated weight (the number of "
             "views that saw it) is strictly above this; 1 keeps surfaces seen by 2 or more views.",
        unit="views", minimum=0.0)
    consistency_views: int = option(
        4, "Each view's depth is checked against this many neighbouring views (those sharing the most "
           "SfM points); 0 turns the check off.", unit="views", minimum=0, maximum=64)
    min_support: int = option(
        0, "Only pixels whose depth this many neighbours agree with are fused (0 fuses every pixel); "
           "the per-pixel counts go to OUT/confidence/.", unit="views", minimum=0, maximum=64)
    consistency_tol: float = option(
        0.02, "Relative depth difference under which a neighbour agrees with a pixel (0.02 = 2%).",
        unit="fraction", minimum=0.0, maximum=1.0, min_exclusive=True, max_exclusive=True)
    visibility_filter: bool = option(
        False, "Drop pixels that more neighbours see through (the point floats in front of what they "
               "see, by more than --free-space-tol) than agree with. On in the default preset, off in fast.",
        flag="--visibility-filter/--no-visibility-filter")
    free_space_tol: float = option(
        0.05, "How far in front of a neighbour's surface a point must lie to count as seen through "
              "(2% in the default preset, 5% in fast).",
        unit="fraction of depth", minimum=0.0, maximum=1.0, min_exclusive=True, max_exclusive=True)
    min_triangulation_deg: float = option(
        0.0, "Drop pixels whose 3D point none of the checking neighbours (--consistency-views) sees "
             "under at least this angle (far, poorly constrained surfaces); 0 turns the check off.",
        unit="degrees", minimum=0.0, maximum=30.0)
    single_view_twice: bool = option(
        False, "Integrate twice the pixels that no checking neighbour agrees with and none sees through "
               "(each is occluded there or does not see it) whose photometric score is at least "
               "--single-view-score, so that a surface only one depth map holds survives "
               "--weight-threshold 1. Needs the multi-view stage's scores.",
        flag="--single-view-twice/--no-single-view-twice")
    single_view_score: float = option(
        0.5, "Photometric score (windowed NCC against the source views, 0-1) a pixel needs for "
             "--single-view-twice.", unit="NCC", minimum=0.0, maximum=1.0)
    ground_fill: bool = option(
        False, "Ground fill: a pixel that fusion filters out because its neighbours see through it, whose "
               "photometric score is under "
               "--ground-fill-score, whose depth map surface slopes less than about 45 degrees and whose "
               "depth lies more than 5% in front of the scene's ground plane (a surface interpolated across "
               "objects, floating above a floor few views see) has the ground's depth along its ray "
               "integrated twice instead, where that point lies within the footprint of the SfM points "
               "(their convex hull in the plane) and no neighbour sees through it. The depth maps are not "
               "changed. Needs the ground plane that the multi-view stage's scene planes find "
               "(scene_stats.json) and its scores. On in the default preset, off in fast.",
        flag="--ground-fill/--no-ground-fill")
    ground_fill_score: float = option(
        0.5, "Photometric score (windowed NCC, 0-1) under which a filtered pixel counts as unconfirmed "
             "for --ground-fill.", unit="NCC", minimum=0.0, maximum=1.0)
    mesh: bool = option(True, "Write OUT/mesh.ply (marching cubes of the TSDF).", flag="--mesh/--no-mesh")
    tile_size: int = option(
        0, "Edge of a spatial fusion tile (a multiple of 16). Each tile fuses only the views that reach it, "
           "so memory is bounded by the tile; tiles are cut and welded without seams, and give the same "
           "points and triangles as one grid. A tiled run streams fused.ply and mesh.ply to disk instead of "
           "holding them (in tile order; --mesh-clean/--mesh-decimate/--mesh-smooth are then skipped). 0: one grid when the scene needs at most 30,000 TSDF blocks of 16^3 voxels (about 1.5 GB "
           "with the hash map's slack), else tiles of 512.", unit="voxels", minimum=0)
    preview: bool = option(
        True, "Write OUT/preview.jpg: a few views as image | depth | confidence, and the fused cloud "
              "rendered from two SfM cameras.", flag="--preview/--no-preview")
    mesh_clean: bool = option(
        False, "Clean the mesh: remove degenerate and duplicated triangles and connected components with "
               "fewer than 1% of the triangles.", flag="--mesh-clean/--no-mesh-clean")
    mesh_decimate: Optional[int] = option(
        None, "Quadric decimation of the mesh to at most this many triangles (after --mesh-clean). Not "
              "given: no decimation.", unit="triangles", minimum=4, metavar="TARGET_FACES")
    mesh_smooth: int = option(
        0, "Taubin smoothing iterations of the mesh (volume-preserving); 0: none.", unit="iterations",
        minimum=0, maximum=100)
    export: str = option(
        "", "Further outputs, comma-separated: 'colmap' (OUT/colmap: a COLMAP dense workspace with "
            "undistorted images, PINHOLE model, geometric depth and normal maps, fused.ply and fused.ply.vis), "
            "'3dgs' (OUT/3dgs: inverse-depth PNGs and depth_params.json for 3D Gaussian Splatting, the fused "
            "points as points3D), 'nerfstudio' (OUT/nerfstudio: transforms.json with millimetre depth PNGs). "
            "Empty: none.", metavar="LIST")
    gs_points: int = option(
        100000, "Most fused points written as the 3dgs export's points3D (voxel-downsampled to fit).",
        unit="points", minimum=1, hidden_aliases=("--3dgs-points",), metavar="N")

    def __post_init__(self) -> None:
        super().__post_init__()
        from .formats import parse_formats

        try:
            parse_formats(self.export)
        except ValueError as exc:
            raise ConfigError(f"option export (--export): {exc}") from exc
        if self.tile_size % 16:
            raise ConfigError(f"option tile_size (--tile-size) must be a multiple of 16 voxels (the TSDF block "
                              f"edge), got {self.tile_size}")
        if self.min_support > self.consistency_views:
            raise ConfigError(
                f"option min_support (--min-support) is {self.min_support} but only "
                f"consistency_views={self.consistency_views} neighbours are checked; it must be <= that")


@dataclass(frozen=True)
class DensifyConfig(_Section):
    """The whole run: depth options, fusion options and the device.

    Attributes
    ----------
    depth : :class:`DepthConfig`.
    fusion : :class:`FusionConfig`.
    device : "auto" (CUDA when available), "cpu" or "cuda", for ONNX sessions and TSDF fusion.
    preset : the name of the preset it was made from (informational).
    """

    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    device: str = option("auto", "Device for TSDF fusion and ONNX models (auto: CUDA when available).",
                         choices=("auto", "cpu", "cuda"), signature=False)
    workers: int = option(
        0, "Worker processes for the per-view depth stage and for the tiles of a tiled fusion; each gets "
           "cores / workers threads (numba, OpenCV, onnxruntime, BLAS, Open3D). 0: one per core, or this "
           "process alone when fewer than 16 views (8 tiles) need computing. Outputs are the same for any "
           "value.", unit="processes", minimum=0, signature=False)
    preset: str = field(default="default", metadata={})

    # ------------------------------------------------------------ building

    @classmethod
    def from_preset(cls, preset: str = "default", **options) -> "DensifyConfig":
        """The named preset with ``options`` (flat field names) overriding its values."""
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        return PRESETS[preset].with_options(**options)

    def with_options(self, **options) -> "DensifyConfig":
        """A copy with the given flat options replaced (``lam=2``, ``voxel_size=0.01``, ...)."""
        index = option_index()
        unknown = [k for k in options if k not in index]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, list(index), n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ConfigError(f"unknown option(s): {', '.join(hints)}")
        parts: dict[str, dict] = {"depth": {}, "fusion": {}, "top": {}}
        for k, v in options.items():
            parts[index[k]][k] = v
        depth = replace(self.depth, **parts["depth"]) if parts["depth"] else self.depth
        fusion = replace(self.fusion, **parts["fusion"]) if parts["fusion"] else self.fusion
        return replace(self, depth=depth, fusion=fusion, **parts["top"])

    def flat(self) -> dict:
        """Every option by its flat name (what :meth:`with_options` takes)."""
        out = {}
        for section in (self.depth, self.fusion):
            out.update({f.name: getattr(section, f.name) for f in fields(section)})
        out["device"] = self.device
        out["workers"] = self.workers
        return out

    # ------------------------------------------------------------ models

    def resolved(self) -> "DensifyConfig":
        """A copy whose ``prior`` / ``refiner`` are resolved: an explicit choice wins, else the
        environment variable, else the built-in stage; file specs become absolute paths.

        Raises :class:`~sfm_densify.errors.ModelNotFoundError` for a file or name that does not exist.
        """
        prior = _resolve_model(self.depth.prior, PRIOR_ENV, "planar", BUILTIN_PRIORS)
        refiner = _resolve_model(self.depth.refiner, REFINER_ENV, "none", BUILTIN_REFINERS)
        return replace(self, depth=replace(self.depth, prior=prior, refiner=refiner))

    def depth_signature(self) -> dict:
        """The depth options a resumed run must share, JSON-ready.

        Model files enter as path plus sha256, model objects by their ``name``. Call on a
        :meth:`resolved` config.
        """
        sig = {}
        for f in fields(self.depth):
            if not f.metadata.get("signature", True):
                continue
            v = getattr(self.depth, f.name)
            if f.name in ("prior", "refiner"):
                v = model_identity(v)
            elif isinstance(v, Path):
                v = str(v)
            sig[f.name] = v
        return sig


def _resolve_model(spec: Any, env_var: str, builtin: str, builtins: tuple) -> Any:
    if spec is None or (isinstance(spec, str) and spec == ""):
        spec = os.environ.get(env_var) or builtin
    if not isinstance(spec, (str, os.PathLike)):
        return spec  # an object given through the API
    if str(spec) in builtins:
        return str(spec)
    from .models.onnx_model import resolve_model_path

    return str(resolve_model_path(spec).resolve())


def model_identity(spec: Any) -> Any:
    """How a resolved model choice is recorded: a built-in name, ``{"path", "sha256"}``, or an object's name."""
    if isinstance(spec, str) and spec in BUILTIN_REFINERS and spec != "none":
        from .models.builtin import BUILTIN_REFINER_FILES

        return {"builtin": spec, "sha256": BUILTIN_REFINER_FILES[spec][1]}
    if isinstance(spec, str) and (spec in BUILTIN_PRIORS or spec in BUILTIN_REFINERS):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        from .models.onnx_model import file_sha256

        return {"path": str(spec), "sha256": file_sha256(spec)}
    return getattr(spec, "name", type(spec).__name__)


def option_index() -> dict[str, str]:
    """Flat option name -> the part that holds it ("depth", "fusion" or "top")."""
    index = {f.name: "depth" for f in fields(DepthConfig)}
    index.update({f.name: "fusion" for f in fields(FusionConfig)})
    index["device"] = "top"
    index["workers"] = "top"
    return index


def option_fields() -> list[tuple[str, dataclasses.Field]]:
    """(part, field) of every user-facing option, in help order."""
    out = [("depth", f) for f in fields(DepthConfig)]
    out += [("fusion", f) for f in fields(FusionConfig)]
    out += [("top", f) for f in fields(DensifyConfig) if f.metadata.get("help")]
    return out


#: Named presets. ``fast``: the embedded planar prior (edge-aware), Poisson alignment, no
#: refiner, no multi-view stage. ``default`` (what a plain run uses): the planar prior,
#: edge-aware with a sharper gate, the multi-view photometric stage, the
#: triangulation-angle filter and the single-view rule in fusion.
PRESETS: dict[str, DensifyConfig] = {
    "fast": DensifyConfig(preset="fast"),
    # planar_edge_softness 4: where the photos give no evidence (weak texture, surfaces seen
    # by one source) the multi-view stage keeps the prior, so the prior's edges stay; 4
    # measured better than plain interpolation everywhere, 3 and 5 each worse somewhere
    # (README, Measured)
    "default": DensifyConfig(depth=DepthConfig(multiview=True, planar_edge_softness=4.0),
                             fusion=FusionConfig(min_triangulation_deg=2.0, single_view_twice=True,
                                                 visibility_filter=True, free_space_tol=0.02,
                                                 ground_fill=True),
                             preset="default"),
}
