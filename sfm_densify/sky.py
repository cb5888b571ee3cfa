"""Sky: image regions with no surface behind them, which get no depth.

The prior fills the convex hull of a view's SfM points, so the sky between two rows of
houses becomes a ceiling spanned between the roof edges; the views agree on it, and
fusion keeps it (on the generated street it was 38% of the fused points, all wrong).
No SfM point and no photometric match can lie in the sky, so the evidence for that
ceiling is nil. This stage finds the sky from the image, the view's SfM points and the
direction of gravity, with rules that a surface rarely meets all at once:

* **texture-less**: the grey-level standard deviation of every pixel's
  (2 cell + 1)-pixel window is below ``max_texture`` (clear sky is smooth; a rendered
  one is flat), checked on a grid of ``cell``-pixel cells (the maximum over the cell);
* **no SfM point** of the view within one cell;
* a connected region of such cells that **touches the image border on the side gravity
  points away from** (the top border of an upright view), covers at least ``min_area``
  of the image, and
* lies **above the horizon**: at most ``max_below_horizon`` of its cells look below it
  (the sky cannot; a white window frame reaching the floor does);
* and is **bright**: its mean brightness (the largest of R, G, B) is at least the
  image's median (sky is lit; a dark wall in shadow is not sky);
* and is **blue**: its mean blue exceeds its mean red by ``min_blue`` grey levels
  (measured: clear sky 75-126 on the lund photos and the generated street; a white
  office wall at the top of a real indoor frame -14, which the other rules took for sky).

The cells stop a cell or two short of an edge, so the mask then grows pixel by pixel
(up to two cells) over bright pixels whose 3x3 window is texture-less and that are not
next to an SfM point: it reaches the roof edges and tree crowns without crossing them.
Last, what the sky encloses without an SfM point in it is sky too: clouds, which are
textured; a lamp or sign with points of its own keeps its depth.

Gravity comes from the cameras: the mean of their "up" axes (-y in COLMAP's camera
frame, or a portrait view's side axis; see :func:`world_up`). When the cameras disagree
on it (the mean is shorter than ``min_up_agreement``), no view gets a sky mask.

Known misses and risks: clouds that touch a roof or the image border keep their depth;
a grey, overcast sky fails the blue rule and keeps its depth (as without this stage); a
plain, bright, blue-tinted ceiling or wall at the top of a view would be taken for sky.
``--no-sky-mask`` turns the stage off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable, Optional

import cv2
import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["SkyParams", "world_up", "sky_mask"]


@dataclass(frozen=True)
class SkyParams:
    """Thresholds of :func:`sky_mask` (see the module docstring).

    Attributes
    ----------
    max_texture : grey-level standard deviation (0-255 scale) below which a window is
        texture-less.
    cell : cell side in pixels.
    min_area : smallest sky region, as a share of the image.
    max_below_horizon : largest share of a region's cells that may look below the horizon.
    min_blue : least mean blue minus mean red of a region (grey levels of 0-255).
    """

    max_texture: float = 2.5
    cell: int = 4
    min_area: float = 0.01
    max_below_horizon: float = 0.15
    min_blue: float = 10.0


def world_up(cam_from_world: Iterable[np.ndarray], min_up_agreement: float = 0.7,
             min_start_agreement: float = 0.3) -> Optional[np.ndarray]:
    """The world's up direction from camera poses, or None where they disagree.

    Each camera's up is its image's "up" axis (-y in COLMAP's camera frame) or, for a
    view held on its side (portrait photos among landscape ones), its -x or +x axis:
    whichever of the three is nearest the mean of the cameras' -y axes, refined twice.
    Views held upside down are not turned (so that a nadir flight whose lines alternate
    in heading, where -y points north and south by turns, finds no up at all).

    Parameters
    ----------
    cam_from_world : (3, 4) world-to-camera poses (COLMAP convention: camera y points down
        in the image).
    min_up_agreement : the mean of the cameras' unit up axes (turned views taken in) must
        be at least this long.
    min_start_agreement : the mean of their -y axes, the first estimate, at least this.

    Returns
    -------
    (3,) unit vector in the world frame, or None (no pose, or the cameras are not upright
    in a common sense: e.g. a capture rotated about its optical axes).
    """
    R = np.array([np.asarray(T, np.float64)[:3, :3] for T in cam_from_world]).reshape(-1, 3, 3)
    if not len(R):
        return None
    # rows of R are the camera axes in the world: R^T e_i
    candidates = np.stack([-R[:, 1], -R[:, 0], R[:, 0]], axis=1)  # (N, 3 candidates, 3)
    mean = candidates[:, 0].mean(axis=0)
    n = float(np.linalg.norm(mean))
    if n >= min_start_agreement:
        for _ in range(2):
            pick = np.argmax(candidates @ (mean / n), axis=1)
            mean = candidates[np.arange(len(R)), pick].mean(axis=0)
            n = float(np.linalg.norm(mean))
        if n >= min_up_agreement:
            return mean / n
    logger.info("sky mask off: the cameras' up axes disagree (their mean has length %.2f)", n)
    return None


def _window_std(grey: np.ndarray, side: int) -> np.ndarray:
    g = grey.astype(np.float32)
    mean = cv2.boxFilter(g, -1, (side, side), borderType=cv2.BORDER_REFLECT)
    sq = cv2.boxFilter(g * g, -1, (side, side), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(sq - mean * mean, 0.0))


def _cell_max(a: np.ndarray, cell: int) -> np.ndarray:
    """(H // cell, W // cell) maximum of each cell of a float32 map."""
    hc, wc = a.shape[0] // cell, a.shape[1] // cell
    return cv2.dilate(a, np.ones((cell, cell), np.uint8), anchor=(0, 0))[:hc * cell:cell, :wc * cell:cell]


def _cell_mean(a: np.ndarray, cell: int) -> np.ndarray:
    hc, wc = a.shape[0] // cell, a.shape[1] // cell
    return cv2.resize(a[:hc * cell, :wc * cell], (wc, hc), interpolation=cv2.INTER_AREA)


def sky_mask(image: np.ndarray, points_uv: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
             up: Optional[np.ndarray], params: SkyParams = SkyParams()) -> np.ndarray:
    """Pixels of a view that look at the sky (see the module docstring for the rules).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB (undistorted).
    points_uv : (N, 2) pixel coordinates of the view's SfM observations (COLMAP
        convention: the centre of the top-left pixel is (0.5, 0.5)).
    K : (3, 3) pinhole intrinsics in pixels.
    cam_from_world : (3, 4) world-to-camera pose.
    up : (3,) unit up direction in the world frame (:func:`world_up`); None: no pixel is sky.
    params : :class:`SkyParams`.

    Returns
    -------
    (H, W) bool, True where the view sees sky. The cells cover the first ``H // cell``
    rows and ``W // cell`` columns of cells; the pixel growth and the enclosed-hole fill
    may reach the remaining border pixels.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"sky_mask: image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    H, W = image.shape[:2]
    out = np.zeros((H, W), bool)
    cell = int(params.cell)
    hc, wc = H // cell, W // cell
    if up is None or hc < 3 or wc < 3:
        return out
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    smooth = _cell_max(_window_std(grey, 2 * cell + 1), cell) < params.max_texture

    uv = np.asarray(points_uv, np.float64).reshape(-1, 2)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    # the pixel each SfM point falls in (row, column)
    pr = np.clip(uv[:, 1].astype(np.int64), 0, H - 1)
    pc = np.clip(uv[:, 0].astype(np.int64), 0, W - 1)
    occupied = np.zeros((hc, wc), np.uint8)
    if len(uv):
        occupied[np.minimum(pr // cell, hc - 1), np.minimum(pc // cell, wc - 1)] = 1
        occupied = cv2.dilate(occupied, np.ones((3, 3), np.uint8))
    candidate = (smooth & (occupied == 0)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(candidate, connectivity=4)
    if n <= 1:
        return out

    R = np.asarray(cam_from_world, np.float64)[:, :3]
    up_cam = R @ np.asarray(up, np.float64)
    # the border(s) that gravity's "up" points to in the image plane
    ux, uy = up_cam[0], up_cam[1]
    borders = []
    if abs(uy) >= 0.5 * abs(ux):
        borders.append(labels[0] if uy < 0 else labels[-1])
    if abs(ux) >= 0.5 * abs(uy):
        borders.append(labels[:, 0] if ux < 0 else labels[:, -1])
    touching = set(np.unique(np.concatenate(borders)).tolist()) - {0}

    # elevation of each cell centre's ray above the horizon (sign only)
    xs = (np.arange(wc) + 0.5) * cell
    ys = (np.arange(hc) + 0.5) * cell
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    up_pix = Kinv.T @ up_cam  # ray(u, v) . up_cam = (u, v, 1) . up_pix
    above = (xs[None, :] * up_pix[0] + ys[:, None] * up_pix[1] + up_pix[2]) > 0

    brightness = cv2.max(cv2.max(image[..., 0], image[..., 1]), image[..., 2])  # largest of R, G, B
    value = _cell_mean(brightness.astype(np.float32), cell)
    median_value = float(np.median(value))
    blue_excess = _cell_mean(image[..., 2].astype(np.float32) - image[..., 0].astype(np.float32), cell)
    sky = np.zeros((hc, wc), bool)
    for k in sorted(touching):
        if stats[k, cv2.CC_STAT_AREA] < params.min_area * hc * wc:
            continue
        region = labels == k
        if 1.0 - above[region].mean() > params.max_below_horizon:
            continue
        if value[region].mean() < median_value:
            continue
        if blue_excess[region].mean() < params.min_blue:
            continue
        sky |= region
    if not sky.any():
        return out
    out[:hc * cell, :wc * cell] = np.repeat(np.repeat(sky, cell, axis=0), cell, axis=1)
    # the cells stop up to two cells short of an edge (the window, the points' margin):
    # grow the sky over bright pixels whose 3x3 window is smooth, which stops at the edge
    smooth_px = (_window_std(grey, 3) < params.max_texture) & (brightness >= median_value)
    if len(uv):
        near = np.zeros((H, W), np.uint8)
        near[pr, pc] = 1
        smooth_px &= cv2.dilate(near, np.ones((3, 3), np.uint8)) == 0
    grow = smooth_px.astype(np.uint8)
    mask = out.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(2 * cell):
        mask = cv2.dilate(mask, kernel) & grow | mask
    # what the sky encloses without an SfM point in it is sky too: clouds (textured, so
    # not found above); a floating object with points of its own keeps its depth
    n, holes = cv2.connectedComponents(1 - mask, connectivity=8)
    fill = np.ones(n, bool)
    fill[0] = False  # label 0 is the sky itself
    for edge in (holes[0], holes[-1], holes[:, 0], holes[:, -1]):
        fill[edge] = False
    if len(uv):
        fill[holes[pr, pc]] = False
    return mask.astype(bool) | fill[holes]
