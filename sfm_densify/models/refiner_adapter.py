"""LDCM point-map refiner over an ONNX file (the contract in ``docs/models.md``).

Inputs (NCHW float32): ``image`` (1, 3, h, w) RGB in [0, 1]; ``sparse_depth``
(1, 1, h, w) scene units, 0 = missing; ``sparse_mask`` (1, 1, h, w) 1 = valid;
``coarse_depth`` (1, 1, h, w) scene units, 0 = none; ``depth_scale`` (1,) the
lower median of the valid sparse depths (1 if none). Output ``points``
(1, h, w, 3), camera frame, scene units; depth = z.

Any view size: a model with a static (h, w) gets the view scaled to fit
(aspect kept), centred and zero-padded; a dynamic model gets the view resized
to the nearest multiples of its ``patch_size`` (the authors' rule, 14), or, when it
declares ``resize = pad`` (LDCM-small), kept at its size and zero-padded, centred, to
the next multiples. Sparse depths are moved to
their pixel at the new size (none dropped), the coarse depth is resized with
normalised interpolation (holes kept), the point map is cropped and resized
back bilinearly.
"""

from __future__ import annotations

import logging
from typing import Optional

import cv2
import numpy as np

from ..refine import RefinerOutput
from . import processing as P
from .onnx_model import META_FAMILY, META_OUTPUT_KIND, OnnxModel

logger = logging.getLogger(__name__)

REFINER_INPUTS = ("image", "sparse_depth", "sparse_mask", "coarse_depth", "depth_scale")
REFINER_OUTPUT = "points"


class LDCMRefiner:
    """:class:`sfm_densify.refine.Refiner` running an LDCM-contract ONNX model.

    Parameters
    ----------
    model : OnnxModel
    points_from : {"network", "intrinsics"}, optional
        ``RefinerOutput.points``: the network's point map, or the refined depth
        back-projected with K (COLMAP pixel centres). Default: the model's
        ``points_from`` metadata, else "network".
    keep_holes : bool
        Where the coarse depth has no value (0: the prior's invalid regions),
        the refined depth is 0 too (default True), so those pixels stay out of
        fusion.
    max_pixels : int, optional
        For dynamic-size models, cap h * w of the network input.
    """

    def __init__(self, model: OnnxModel, *, points_from: Optional[str] = None, keep_holes: bool = True,
                 max_pixels: Optional[int] = None):
        self.model = model
        if model.meta("role") == "prior":
            raise model.fail("this is a prior model, not a refiner; pass it as the prior model")
        kind = model.meta(META_OUTPUT_KIND)
        if kind is not None and kind.strip().lower() not in ("pointmap", "point_map", "points"):
            raise model.fail(f"declared output kind {kind!r}; a refiner must output a point map")
        missing = [n for n in REFINER_INPUTS if model.input(n) is None]
        if missing:
            raise model.fail(f"not an LDCM refiner: missing inputs {missing} (expected {list(REFINER_INPUTS)})")
        ranks = {"image": 4, "sparse_depth": 4, "sparse_mask": 4, "coarse_depth": 4, "depth_scale": 1}
        for n, r in ranks.items():
            info = model.input(n)
            if info.rank != r:
                raise model.fail(f"input {n!r} has rank {info.rank}, expected {r}")
        img = model.input("image")
        if img.shape[1] not in (None, 3):
            raise model.fail(f"input 'image' has {img.shape[1]} channels, expected 3")
        out = model.output(REFINER_OUTPUT)
        if out is None:
            raise model.fail(f"no output named {REFINER_OUTPUT!r}")
        if out.rank != 4 or out.shape[3] not in (None, 3):
            raise model.fail(f"output 'points' shape {list(out.shape)}, expected (N, H, W, 3)")
        if points_from is None:
            points_from = (model.meta("points_from") or "network").strip().lower()
        if points_from not in ("network", "intrinsics"):
            raise ValueError(f"points_from must be 'network' or 'intrinsics', got {points_from!r}")
        self.static = img.shape[2] is not None and img.shape[3] is not None
        self.size = (img.shape[2], img.shape[3])
        self.points_from = points_from
        self.keep_holes = keep_holes
        self.max_pixels = max_pixels or (int(model.meta("max_pixels")) if model.meta("max_pixels") else None)
        self.multiple = int(model.meta("patch_size", "14"))
        self.resize = (model.meta("resize") or "multiple").strip().lower()
        if self.resize not in ("multiple", "pad"):
            raise model.fail(f"declared resize {self.resize!r}; expected 'multiple' or 'pad'")
        self.name = f"onnx:{model.meta(META_FAMILY, 'ldcm')}:{model.path.name}"

    # ---------------------------------------------------------------- stages

    def placement(self, h: int, w: int) -> P.Placement:
        """Where the (h, w) view sits in the network input."""
        if self.static:
            return P.fit_and_pad(h, w, int(self.size[0]), int(self.size[1]))
        if self.resize == "pad":
            return P.pad_to_multiple(h, w, self.multiple, self.max_pixels)
        th, tw = P.multiple_size(h, w, self.multiple, self.max_pixels)
        return P.Placement(th, tw, th, tw, 0, 0, min(th / h, tw / w))

    def preprocess(self, image, sparse_depth, coarse_depth) -> tuple:
        """Arrays at view size -> (feeds dict, Placement).

        Parameters
        ----------
        image : (H, W, 3) uint8 RGB
        sparse_depth, coarse_depth : (H, W) float32, scene units, 0 = none
        """
        h, w = image.shape[:2]
        for nm, a in (("sparse_depth", sparse_depth), ("coarse_depth", coarse_depth)):
            if np.shape(a) != (h, w):
                raise ValueError(f"{nm} shape {np.shape(a)} differs from the image's {(h, w)}")
        pl = self.placement(h, w)
        inner = (pl.inner_h, pl.inner_w)
        rgb = P.resize_image(P.to_unit_rgb(image), inner, interpolation=cv2.INTER_LINEAR)  # as the authors
        rgb = np.clip(rgb, 0.0, 1.0)
        sparse = np.where(np.isfinite(sparse_depth) & (sparse_depth > 0), sparse_depth, 0).astype(np.float32)
        coarse = np.where(np.isfinite(coarse_depth) & (coarse_depth > 0), coarse_depth, 0).astype(np.float32)
        s = P.resize_sparse_depth(sparse, inner)
        c = P.resize_dense_depth(coarse, inner)
        feeds = {
            "image": P.to_nchw(P.pad_to(rgb, pl)),
            "sparse_depth": P.to_nchw(P.pad_to(s, pl)),
            "sparse_mask": P.to_nchw(P.pad_to((s > 0).astype(np.float32), pl)),
            "coarse_depth": P.to_nchw(P.pad_to(c, pl)),
            "depth_scale": np.array([P.sparse_median(sparse)], dtype=np.float32),
        }
        return feeds, pl

    def postprocess(self, points: np.ndarray, placement: P.Placement, size: tuple, coarse_depth, K) -> RefinerOutput:
        """(1, h, w, 3) network points -> :class:`RefinerOutput` at ``size`` = (H, W)."""
        pts = P.pointmap_hwc(points)
        pts = P.resize_map(P.crop_from(pts, placement), size)
        depth = P.pointmap_to_depth(pts)
        ok = np.isfinite(depth) & (depth > 0)
        if self.keep_holes:
            ok &= np.isfinite(coarse_depth) & (coarse_depth > 0)
        depth = np.where(ok, depth, 0.0).astype(np.float32)
        if self.points_from == "intrinsics":
            pts = P.points_from_depth(depth, K)
        pts = np.where(ok[..., None], pts, 0.0).astype(np.float32)
        return RefinerOutput(depth=depth, points=pts)

    def refine(self, image, sparse_depth, coarse_depth, K) -> RefinerOutput:
        """Refined depth and point map for one view (shapes in :mod:`sfm_densify.refine`)."""
        sparse_depth = np.asarray(sparse_depth, dtype=np.float32)
        coarse_depth = np.asarray(coarse_depth, dtype=np.float32)
        feeds, pl = self.preprocess(image, sparse_depth, coarse_depth)
        (points,) = self.model.run(feeds, [REFINER_OUTPUT])
        try:
            return self.postprocess(points, pl, image.shape[:2], coarse_depth, K)
        except ValueError as exc:
            raise self.model.fail(f"unexpected output: {exc}") from exc
