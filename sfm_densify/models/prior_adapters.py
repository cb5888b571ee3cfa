"""Dense-prior adapters over ONNX models: Depth Anything V2 and MoGe.

Each adapter implements :class:`sfm_densify.priors.Prior`: it checks the file
once when built (inputs, output shape, declared output kind), then per view
runs pre-processing (:mod:`.processing`), the session, and post-processing.

Declared output kind: the ONNX metadata key ``sfm_densify.output_kind``
(``"disparity"``, ``"depth"`` or ``"pointmap"``) when present; otherwise it is
inferred from the output shapes (a single-channel map -> Depth Anything
disparity; an (N, H, W, 3) output, or one named ``points`` -> MoGe point map).
A declared kind that the output shape contradicts is an error.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ..priors import PriorOutput
from . import processing as P
from .onnx_model import META_FAMILY, META_NORMALIZATION, META_OUTPUT_KIND, OnnxModel, TensorInfo

logger = logging.getLogger(__name__)

KINDS = ("disparity", "depth", "pointmap")


def _is_pointmap_shape(info: TensorInfo) -> bool:
    s = info.shape
    return info.rank == 4 and (s[3] == 3 or (s[1] == 3 and s[3] != 1)) or (info.rank == 3 and s[-1] == 3)


def _is_single_map_shape(info: TensorInfo) -> bool:
    s = info.shape
    if info.rank == 2:
        return True
    if info.rank == 3:
        return s[-1] in (None, 1) or s[0] in (None, 1)
    if info.rank == 4:
        return s[1] == 1 or s[3] == 1 or (s[1] is None and s[3] is None)
    return False


def image_input(model: OnnxModel) -> TensorInfo:
    """The model's (N, 3, H, W) float image input; :class:`ModelError` otherwise."""
    floats = [i for i in model.inputs if i.dtype in ("tensor(float)", "tensor(float16)")]
    named = [i for i in floats if i.name in ("image", "pixel_values", "l_x_", "input", "x", "images")]
    cands = named or floats
    if not cands:
        raise model.fail("no float image input")
    inp = cands[0]
    if inp.rank != 4:
        raise model.fail(f"image input {inp.name!r} has rank {inp.rank}, expected 4 (N, 3, H, W)")
    if inp.shape[1] not in (None, 3):
        raise model.fail(f"image input {inp.name!r} has {inp.shape[1]} channels, expected 3 (N, 3, H, W)")
    if inp.shape[0] not in (None, 1):
        raise model.fail(f"image input {inp.name!r} has batch {inp.shape[0]}, expected 1 or dynamic")
    return inp


def declared_kind(model: OnnxModel) -> Optional[str]:
    """The ``sfm_densify.output_kind`` metadata, checked to be a known kind; None if absent."""
    kind = model.meta(META_OUTPUT_KIND)
    if kind is None:
        return None
    kind = kind.strip().lower()
    if kind in ("point_map", "points"):
        kind = "pointmap"
    if kind not in KINDS:
        raise model.fail(f"metadata {META_OUTPUT_KIND}={kind!r} is not one of {KINDS}")
    return kind


class DepthAnythingV2Prior:
    """Depth Anything V2 (or any single-map relative prior) from an ONNX file.

    Parameters
    ----------
    model : OnnxModel
    kind : {"disparity", "depth"}, optional
        Output kind; default from metadata, else "disparity" (Depth Anything's).
    short_side : int
        Shorter side of the network input for dynamic-size models (518).
    min_disparity : float
        Values <= this are invalid (Depth Anything gives the sky 0).

    Notes
    -----
    Pre-processing: RGB / 255, bicubic resize (dynamic axes: aspect kept,
    shorter side ``short_side``, sides multiples of 14, upstream's rule; static:
    to the model's input size), ImageNet mean/std, NCHW. Post-processing:
    bilinear resize back to (H, W); invalid where <= ``min_disparity``.
    """

    def __init__(self, model: OnnxModel, *, kind: Optional[str] = None, short_side: int = 518,
                 min_disparity: float = 0.0):
        self.model = model
        self.input = image_input(model)
        declared = kind or declared_kind(model)
        outs = [o for o in model.outputs if o.dtype in ("tensor(float)", "tensor(float16)")]
        if not outs:
            raise model.fail("no float output")
        self.output = outs[0]
        if declared == "pointmap":
            raise model.fail("declared output kind 'pointmap'; the Depth Anything adapter takes disparity/depth")
        if _is_pointmap_shape(self.output) and not _is_single_map_shape(self.output):
            raise model.fail(
                f"declared output kind {declared or 'disparity (default)'!r} but output {self.output.name!r} "
                f"shape {list(self.output.shape)} is a point map (a MoGe model? declare "
                f"sfm_densify.output_kind=pointmap)"
            )
        if not _is_single_map_shape(self.output):
            raise model.fail(
                f"output {self.output.name!r} shape {list(self.output.shape)} is not a single-channel map "
                f"(expected (N, H, W) or (N, 1, H, W)) for declared kind {declared or 'disparity'!r}"
            )
        self.kind = declared or "disparity"
        self.metric = model.meta_bool("metric", False)
        self.normalize = (model.meta(META_NORMALIZATION, "imagenet") or "imagenet").lower() != "none"
        self.short_side = int(model.meta("short_side", short_side))
        self.min_disparity = float(min_disparity)
        self.name = f"onnx:{model.meta(META_FAMILY, 'depth_anything_v2')}:{model.path.name}"

    def input_size(self, h: int, w: int) -> tuple:
        """Network (height, width) for an (h, w) image."""
        sh, sw = self.input.shape[2], self.input.shape[3]
        if sh is not None and sw is not None:
            return int(sh), int(sw)
        th, tw = P.depth_anything_size(h, w, self.short_side)
        return (int(sh) if sh else th), (int(sw) if sw else tw)

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (1, 3, h, w) float32 network input."""
        size = self.input_size(*image.shape[:2])
        if self.normalize:
            return P.preprocess_depth_anything(image, size)
        return P.preprocess_unit_rgb(image, size)

    def postprocess(self, raw: np.ndarray, size: tuple) -> PriorOutput:
        """Network output -> :class:`PriorOutput` at ``size`` = (H, W)."""
        if self.kind == "disparity":
            values, valid = P.disparity_output(raw, size, self.min_disparity)
        else:
            values = P.resize_map(P.squeeze_map(raw), size)
            valid = np.isfinite(values) & (values > 0)
        return PriorOutput(values=values, kind=self.kind, valid=valid)

    def predict(self, image: np.ndarray, sparse_depth: Optional[np.ndarray] = None) -> PriorOutput:
        """Relative map for one view. ``image`` (H, W, 3) uint8 RGB; ``sparse_depth`` is unused."""
        x = self.preprocess(image)
        (raw,) = self.model.run({self.input.name: x}, [self.output.name])
        try:
            return self.postprocess(raw, image.shape[:2])
        except ValueError as exc:
            raise self.model.fail(f"unexpected output: {exc}") from exc


class MoGePrior:
    """MoGe point-map prior (MoGe-1 affine-invariant, MoGe-2 metric) from an ONNX file.

    Outputs used: ``points`` (N, H, W, 3) [or (N, 3, H, W)], optional ``mask``
    (N, H, W) probability or bool, optional ``metric_scale`` (N,) (MoGe-2),
    optional ``depth``. The prior's values are the point map's z (times
    ``metric_scale`` when given), kind "depth"; ``metric`` says whether that z
    is metric (MoGe-2, metadata ``sfm_densify.metric`` or a ``metric_scale``
    output). Valid: mask > 0.5, z > 0, finite.

    Input: RGB in [0, 1] (MoGe normalises inside its graph; metadata
    ``sfm_densify.input_normalization=imagenet`` says otherwise), resized
    bilinearly to the model's static size, or given at the image's own size
    when the axes are dynamic. An int64 ``num_tokens`` input, if present, is fed
    from metadata ``sfm_densify.num_tokens`` (default 2500).
    """

    kind = "depth"

    def __init__(self, model: OnnxModel, *, mask_threshold: float = 0.5):
        self.model = model
        self.input = image_input(model)
        declared = declared_kind(model)
        if declared in ("disparity", "depth"):
            raise model.fail(f"declared output kind {declared!r}; the MoGe adapter takes a point map")
        pts = model.output("points") or next((o for o in model.outputs if _is_pointmap_shape(o)), None)
        if pts is None or not _is_pointmap_shape(pts) and pts.rank not in (3, 4):
            raise model.fail("no point-map output (N, H, W, 3)")
        if pts.rank not in (3, 4):
            raise model.fail(f"point-map output {pts.name!r} has rank {pts.rank}, expected 4 (N, H, W, 3)")
        self.points = pts
        self.mask = model.output("mask")
        self.scale = model.output("metric_scale")
        self.metric = model.meta_bool("metric", self.scale is not None)
        self.tokens = next((i for i in model.inputs if i.dtype in ("tensor(int64)", "tensor(int32)")), None)
        self.num_tokens = int(model.meta("num_tokens", "2500"))
        self.normalize = (model.meta(META_NORMALIZATION, "none") or "none").lower() == "imagenet"
        self.mask_threshold = float(mask_threshold)
        self.name = f"onnx:{model.meta(META_FAMILY, 'moge')}:{model.path.name}"

    def input_size(self, h: int, w: int) -> tuple:
        sh, sw = self.input.shape[2], self.input.shape[3]
        return (int(sh) if sh else h), (int(sw) if sw else w)

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        return P.preprocess_unit_rgb(image, self.input_size(*image.shape[:2]), normalize=self.normalize)

    def postprocess(self, points: np.ndarray, mask: Optional[np.ndarray], scale: Optional[np.ndarray],
                    size: tuple) -> PriorOutput:
        """Point map (+ mask, metric scale) -> :class:`PriorOutput` (z as depth) at ``size``."""
        pts = P.pointmap_hwc(points)
        z = P.pointmap_to_depth(pts)
        if scale is not None and self.metric:
            z = z * float(np.asarray(scale).reshape(-1)[0])
        valid = np.isfinite(z) & (z > 0)
        if mask is not None:
            m = P.squeeze_map(np.asarray(mask, dtype=np.float32))
            valid &= m > self.mask_threshold
        z = np.where(valid, z, 0.0).astype(np.float32)
        if z.shape != tuple(size):
            zr = P.resize_dense_depth(z, size)
            vr = P.resize_map(valid.astype(np.float32), size) >= 0.5
            z, valid = zr, vr & (zr > 0)
        return PriorOutput(values=z, kind="depth", valid=valid)

    def predict(self, image: np.ndarray, sparse_depth: Optional[np.ndarray] = None) -> PriorOutput:
        x = self.preprocess(image)
        feeds = {self.input.name: x}
        if self.tokens is not None:
            feeds[self.tokens.name] = np.array(self.num_tokens, dtype=np.int64)
        names = [self.points.name] + [o.name for o in (self.mask, self.scale) if o is not None]
        res = dict(zip(names, self.model.run(feeds, names)))
        try:
            return self._post(res, image.shape[:2])
        except ValueError as exc:
            raise self.model.fail(f"unexpected output: {exc}") from exc

    def _post(self, res, size):
        return self.postprocess(
            res[self.points.name],
            res.get(self.mask.name) if self.mask is not None else None,
            res.get(self.scale.name) if self.scale is not None else None,
            size,
        )


def make_prior(model: OnnxModel, family: Optional[str] = None):
    """Pick the adapter for ``model``: metadata family / output kind, else the output shapes."""
    fam = (family or model.meta(META_FAMILY) or "").lower()
    kind = declared_kind(model)
    if model.meta("role") == "refiner" or fam == "ldcm":
        raise model.fail("this is a refiner model (LDCM), not a prior; pass it as the refiner model")
    if fam.startswith("moge") or kind == "pointmap":
        return MoGePrior(model)
    if fam.startswith("depth") or kind in ("disparity", "depth"):
        return DepthAnythingV2Prior(model)
    if model.output("points") is not None or any(
        _is_pointmap_shape(o) and not _is_single_map_shape(o) for o in model.outputs
    ):
        return MoGePrior(model)
    return DepthAnythingV2Prior(model)
