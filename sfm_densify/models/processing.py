"""Pre- and post-processing for the model adapters: pure array functions.

Everything here is numpy / OpenCV on arrays, no model and no state, so each
step can be tested on its own. Conventions: images are (H, W, 3) RGB; network
tensors are NCHW float32; sizes are ``(height, width)`` in pixels; depths are
in the scene's units (those of the sparse depth), 0 = no value.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry

logger = logging.getLogger(__name__)

IMAGENET_MEAN = np.array(geometry.IMAGENET_MEAN, dtype=np.float32)
IMAGENET_STD = np.array(geometry.IMAGENET_STD, dtype=np.float32)
PATCH = geometry.VIT_PATCH_SIZE


# ----------------------------------------------------------------- sizes


def round_to_multiple(x: float, multiple: int = PATCH, min_val: int = 0) -> int:
    """``round(x / multiple) * multiple``, raised to the next multiple when below ``min_val``."""
    y = int(round(x / multiple) * multiple)
    if y < min_val:
        y = int(math.ceil(x / multiple) * multiple)
    return max(y, multiple)


def depth_anything_size(h: int, w: int, short_side: int = 518, multiple: int = PATCH) -> tuple:
    """Network input size for Depth Anything V2 with dynamic axes (upstream rule).

    The image is scaled keeping its aspect ratio so that the shorter side is
    ``short_side`` (both sides at least ``short_side``), then each side is
    rounded to a multiple of ``multiple`` (never below ``short_side``).

    Parameters
    ----------
    h, w : int
        Image size in pixels.

    Returns
    -------
    (int, int)
        (height, width) of the network input. 480x640 gives (518, 686).
    """
    scale = max(short_side / h, short_side / w)
    return (
        round_to_multiple(scale * h, multiple, short_side),
        round_to_multiple(scale * w, multiple, short_side),
    )


def multiple_size(h: int, w: int, multiple: int = PATCH, max_pixels: int | None = None) -> tuple:
    """Nearest size with both sides multiples of ``multiple`` (the LDCM authors' rule).

    With ``max_pixels`` the image is first scaled down (aspect kept) so that
    h * w <= max_pixels.
    """
    if max_pixels and h * w > max_pixels:
        s = math.sqrt(max_pixels / (h * w))
        h, w = h * s, w * s
    return round_to_multiple(h, multiple), round_to_multiple(w, multiple)


@dataclass(frozen=True)
class Placement:
    """Where an (h, w) image sits inside a fixed (height, width) network input.

    The image is scaled by ``scale`` (aspect ratio kept) to ``(inner_h,
    inner_w)`` and placed at ``(top, left)``; the rest is padding.
    """

    height: int
    width: int
    inner_h: int
    inner_w: int
    top: int
    left: int
    scale: float


def fit_and_pad(h: int, w: int, height: int, width: int) -> Placement:
    """Scale (h, w) to fit inside (height, width) keeping aspect, centre, pad the rest.

    When one side already fits exactly (h == height and w <= width, or the
    other way round) the scale is exactly 1 and the image is only padded.
    """
    scale = min(height / h, width / w)
    ih = min(height, max(1, int(round(h * scale))))
    iw = min(width, max(1, int(round(w * scale))))
    return Placement(height, width, ih, iw, (height - ih) // 2, (width - iw) // 2, float(scale))


def pad_to_multiple(h: int, w: int, multiple: int, max_pixels: int | None = None) -> Placement:
    """Keep (h, w) at scale 1 and pad it, centred, up to the next multiples of ``multiple``.

    Only when ``max_pixels`` is given and h * w exceeds it is the image first scaled down
    (aspect kept) to fit.
    """
    scale = 1.0
    if max_pixels and h * w > max_pixels:
        scale = math.sqrt(max_pixels / (h * w))
    ih, iw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    height = -(-ih // multiple) * multiple
    width = -(-iw // multiple) * multiple
    return Placement(height, width, ih, iw, (height - ih) // 2, (width - iw) // 2, float(scale))


# --------------------------------------------------------------- resizing


def resize_image(image: np.ndarray, size: tuple, interpolation: int = cv2.INTER_CUBIC) -> np.ndarray:
    """Resize (H, W, C) or (H, W) float32 to ``size`` = (height, width); a no-op at the same size."""
    if image.shape[:2] == tuple(size):
        return image
    return cv2.resize(image, (int(size[1]), int(size[0])), interpolation=interpolation)


def resize_map(values: np.ndarray, size: tuple) -> np.ndarray:
    """Bilinear resize of an (h, w) or (h, w, C) float map back to ``size``; no-op at same size."""
    values = np.ascontiguousarray(values, dtype=np.float32)
    if values.shape[:2] == tuple(size):
        return values
    if values.ndim == 3 and values.shape[2] > 4:
        return np.stack([resize_map(values[..., c], size) for c in range(values.shape[2])], axis=-1)
    return cv2.resize(values, (int(size[1]), int(size[0])), interpolation=cv2.INTER_LINEAR)


def resize_sparse_depth(depth: np.ndarray, size: tuple) -> np.ndarray:
    """Move each valid sparse depth to the pixel that holds its centre at ``size``.

    No sample is lost to interpolation (nearest-neighbour resizing would drop
    most of them when shrinking); where several land on one pixel the nearest
    (smallest) depth wins. Identity at the same size.

    Parameters
    ----------
    depth : (H, W) float32, 0 = missing
    size : (height, width)

    Returns
    -------
    (height, width) float32, 0 = missing
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape == tuple(size):
        return depth.copy()
    h, w = depth.shape
    th, tw = int(size[0]), int(size[1])
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    d = depth[v, u]
    tv = np.minimum(((v + 0.5) * (th / h)).astype(np.int64), th - 1)
    tu = np.minimum(((u + 0.5) * (tw / w)).astype(np.int64), tw - 1)
    out = np.full(th * tw, np.inf, dtype=np.float32)
    np.minimum.at(out, tv * tw + tu, d)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(th, tw)


def resize_dense_depth(depth: np.ndarray, size: tuple) -> np.ndarray:
    """Resize a dense depth with holes (0 = no value) without mixing holes in.

    Normalised bilinear (area when shrinking) interpolation: resize depth*valid
    and valid, divide; pixels whose support is less than half valid become 0.
    Identity at the same size.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape == tuple(size):
        return depth.copy()
    valid = (np.isfinite(depth) & (depth > 0)).astype(np.float32)
    num = np.where(valid > 0, depth, 0.0).astype(np.float32)
    shrink = size[0] < depth.shape[0] or size[1] < depth.shape[1]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    dsize = (int(size[1]), int(size[0]))
    n = cv2.resize(num, dsize, interpolation=interp)
    m = cv2.resize(valid, dsize, interpolation=interp)
    return np.where(m >= 0.5, n / np.maximum(m, 1e-12), 0.0).astype(np.float32)


def pad_to(arr: np.ndarray, placement: Placement, value: float = 0.0) -> np.ndarray:
    """Put an (inner_h, inner_w, ...) array into a (height, width, ...) canvas filled with ``value``."""
    p = placement
    out = np.full((p.height, p.width) + arr.shape[2:], value, dtype=arr.dtype)
    out[p.top : p.top + p.inner_h, p.left : p.left + p.inner_w] = arr
    return out


def crop_from(arr: np.ndarray, placement: Placement) -> np.ndarray:
    """Inverse of :func:`pad_to`: the (inner_h, inner_w, ...) region."""
    p = placement
    return arr[p.top : p.top + p.inner_h, p.left : p.left + p.inner_w]


# ----------------------------------------------------------- normalisation


def to_unit_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float32 in [0, 1]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    return np.asarray(image, dtype=np.float32)


def imagenet_normalize(rgb01: np.ndarray) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1] -> (H, W, 3) float32 ``(x - mean) / std`` (ImageNet)."""
    return ((rgb01 - IMAGENET_MEAN) / IMAGENET_STD).astype(np.float32)


def to_nchw(hwc: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (1, C, H, W) float32, contiguous; (H, W) -> (1, 1, H, W)."""
    if hwc.ndim == 2:
        hwc = hwc[..., None]
    return np.ascontiguousarray(hwc.transpose(2, 0, 1)[None], dtype=np.float32)


def preprocess_depth_anything(image: np.ndarray, size: tuple) -> np.ndarray:
    """Depth Anything V2 input: RGB/255, bicubic resize to ``size``, ImageNet mean/std.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    size : (height, width) of the network input

    Returns
    -------
    (1, 3, height, width) float32
    """
    x = resize_image(to_unit_rgb(image), size, cv2.INTER_CUBIC)
    return to_nchw(imagenet_normalize(x))


def preprocess_unit_rgb(image: np.ndarray, size: tuple, normalize: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 -> (1, 3, height, width) float32 in [0, 1] (bilinear), optionally ImageNet-normalised."""
    x = resize_image(to_unit_rgb(image), size, cv2.INTER_LINEAR)
    x = np.clip(x, 0.0, 1.0)
    return to_nchw(imagenet_normalize(x) if normalize else x)


# ----------------------------------------------------------- post-processing


def squeeze_map(raw: np.ndarray) -> np.ndarray:
    """A single-channel network output (1,H,W), (1,1,H,W), (H,W,1) or (H,W) -> (H, W) float32."""
    a = np.asarray(raw, dtype=np.float32)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"expected a single-channel map, got shape {np.shape(raw)}")
    return a


def disparity_output(raw: np.ndarray, size: tuple, min_disparity: float = 0.0):
    """Network disparity -> ((H, W) float32 disparity, (H, W) bool valid).

    Resized bilinearly back to ``size``; pixels with disparity <= ``min_disparity``
    (Depth Anything gives the sky 0) or non-finite are invalid.
    """
    d = resize_map(squeeze_map(raw), size)
    valid = np.isfinite(d) & (d > min_disparity)
    return d.astype(np.float32), valid


def pointmap_hwc(raw: np.ndarray) -> np.ndarray:
    """A point map (1,H,W,3), (1,3,H,W), (H,W,3) -> (H, W, 3) float32."""
    a = np.asarray(raw, dtype=np.float32)
    while a.ndim > 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[-1] != 3 and a.shape[0] == 3:
        a = a.transpose(1, 2, 0)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"expected a point map (H, W, 3), got shape {np.shape(raw)}")
    return np.ascontiguousarray(a)


def pointmap_to_depth(points: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points -> (H, W) depth = z."""
    return np.ascontiguousarray(points[..., 2], dtype=np.float32)


def points_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 camera-frame points of a (H, W) z-depth with pinhole K (3, 3), pixels.

    COLMAP's pixel convention (the centre of the top-left pixel is at (0.5, 0.5)); see
    :func:`sfm_densify.geometry.depth_to_camera_points`.
    """
    return geometry.depth_to_camera_points(np.asarray(depth, dtype=np.float32),
                                           np.asarray(K, dtype=np.float64)).astype(np.float32)


def sparse_median(sparse: np.ndarray, default: float = 1.0) -> float:
    """The LDCM depth scale: lower median of the valid sparse depths (:func:`sfm_densify.geometry.lower_median`)."""
    return geometry.lower_median(sparse, default)
