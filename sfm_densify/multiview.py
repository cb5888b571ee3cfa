"""Multi-view photometric depth: refine a view's depth against its neighbours' images.

The stage takes a view's current depth (the aligned prior, or the refiner's output)
and improves it where the other views' images say otherwise, on the CPU.

Method
------
* **Source views.** For each view, the K best neighbours in the SfM model: many shared
  points, and a triangulation angle (the 75th percentile over those points) between
  ``min_angle`` and ``max_angle`` (:func:`select_sources`). Any registered view may
  serve as a source.
* **Hypotheses as whole maps.** A hypothesis is a depth map of the view. The search
  tests, per pixel, the current estimate, the current estimate scaled by a few factors
  (refinement) and the current estimate shifted by a few pixels up, down, left and right
  (propagation: at a depth edge that interpolation smeared, the depth of the region a
  few pixels away, on either side, is a candidate). A window's pixels each take their
  own depth from the hypothesis map, so a window follows the surface's shape (slanted
  floors) instead of being fronto-parallel.
* **Wide hypotheses.** Where the input is far off (a wall that interpolation between
  the SfM points of a foreground object pulled forward), no scale or shift reaches the
  true depth: a coarse fronto-parallel plane sweep at a quarter of the resolution
  (:func:`plane_sweep`) proposes, per pixel, the best of 48 planes over the view's depth
  range, refined by a parabola, as one more hypothesis map of the first round; like
  every depth brought from elsewhere it must beat the kept one by the margin.
* **View planes.** Planes fitted to the depths the sweep accepted in the view
  (:func:`view_planes`; walls, not floors) give one more first-round hypothesis map
  each: a plain wall with too few SfM points for a scene plane still has sweep matches
  on its faintly textured patches, and its plane carries their depth across the rest.
* **Scene planes.** Dominant planes of the SfM points (:func:`scene_planes`: floors,
  walls, facades) give one more first-round hypothesis map each: the depth at which
  the pixel's ray meets the plane, where that lies within the SfM points' height range.
* **Thin structures** (opt-in: ``thin_random``). A pole a few pixels wide before a
  textured wall loses every square window to the wall. Where a window holds a colour
  edge and matches poorly, a PatchMatch (random depths, the neighbours' depths along
  four scans, small steps) with bilateral-weighted NCC (each window pixel weighted by
  its colour's likeness to the centre's, as in COLMAP) finds nearer depths that the
  structure's own pixels confirm (:func:`_thin_structures`).
* **Cost.** Each source image is warped into the view through the hypothesis depth;
  the normalised cross-correlation (NCC) over a square window is computed with box
  filters (so a hypothesis map costs one warp per pixel and source, whatever the window
  size). Per pixel, the cost is 1 - NCC averaged over the best 2 sources (occlusions;
  where only one source sees the window, its cost plus ``few_sources_penalty``),
  plus a truncated prior term ``prior_weight * min(|log(d / d_prior)|, 0.1) / 0.1`` so
  that without texture (reference window variance below ``min_texture``) the prior
  wins, as in planar-prior PatchMatch (ACMP).
* **Resolution.** The search runs at half the view's resolution; the result is brought
  back to full resolution as a ratio to the full-resolution input depth, each pixel
  taking the ratio of the half-resolution neighbour whose colour is closest to its own
  (edges follow image edges).

Outputs, per view: the refined depth and a photometric score in [0, 1] (the NCC of
the chosen hypothesis, 0 where the window had no texture), which the fusion stage
combines with the geometric consistency across views into the confidence map.

Units: depth in the input depth's units; pixels of the undistorted view; poses
``cam_from_world`` (COLMAP) in the same units as the depth.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numba as nb
import numpy as np

logger = logging.getLogger(__name__)

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@dataclass(frozen=True)
class MultiViewParams:
    """Settings of the photometric search (see the module docstring).

    Attributes
    ----------
    window : side of the square NCC window of the sub-step refinement at the working
        resolution, pixels of that resolution.
    min_texture : reference window standard deviation (grey levels of 0-255) below which
        a window counts as texture-less.
    prior_weight : weight of the truncated prior term (cost units; the photometric cost
        1 - NCC lies in [0, 2]).
    best_k : sources averaged per pixel (the lowest costs).
    few_sources_penalty : cost added where fewer than ``best_k`` sources see a window (the
        mean over those that do counts then); 1.5 or more: such a window carries no
        evidence. Surfaces seen by the view and one source only (a floor behind objects,
        the ends of a street) get a depth from that pair instead of keeping the prior.
    min_valid : share of a window that must fall inside a source image (with a depth) for
        that source to count. The reference mean and variance are the whole window's, so
        a partly covered window's NCC is biased: 0.9 measured better than 0.75 on every
        generated scene but the standard one (recall -0.002) and on lund.
    min_ncc : a hypothesis replaces the current estimate only with at least this NCC, so
        that without photometric evidence (unrelated images, blur) the input stays.
    margin : a shifted or extra hypothesis (depth brought from elsewhere) replaces the kept
        one only if its cost is lower by this much; scaled copies compete without it.
    scale : working resolution of the search, a fraction of the view's.
    round_scales : per search round, the factors the current estimate is scaled by.
    round_shifts : per search round, the distances (pixels of the working resolution) the
        current estimate is shifted by.
    round_directions : per search round, the directions of those shifts: 4 (up, down,
        left, right) or 8 (and the diagonals). Diagonals cost 8 evaluations per round and
        measured no better (see the README).
    sfm_directions : directions (4 or 8) in which the nearest SfM point's depth map is
        also shifted by 3 pixels.
    round_windows : per search round, the NCC window (the first wider: fewer ambiguous
        matches on smooth texture; the last narrower: depth edges placed more precisely).
    subsample_steps : relative depth changes whose costs a parabola is fitted through after
        the rounds, for precision below the rounds' steps (empty: off).
    full_steps, full_window : the same at the view's full resolution, with that window
        (empty: off, the default: on the generated scenes it lowered REL by 1e-4 to 7e-4
        and cost 0.1 s per 640x480 view, a sixth of the stage).
    full_edge_window : window of the full-resolution choice between the 4 nearest
        half-resolution estimates (0: off).
    ratio_median : side (3 or 5; 0: off) of a median filter over the ratio of the searched
        to the input depth, at the working resolution: winner-take-all leaves isolated
        wrong choices on grazing, finely textured surfaces (floors), which it removes
        while depth edges, wider than its half side, stay.
    sweep_planes, sweep_scale, sweep_window, sweep_range, sweep_min_ncc, sweep_min_change, sweep_max_change, sweep_unique :
        the coarse plane sweep whose result is one more hypothesis map of the first round
        (see :func:`plane_sweep`; 0 planes: off), which must beat the kept hypothesis by
        ``sweep_margin``. On 4 views each of two generated
        scenes it lowered REL from 0.1023 to 0.0940 (weak_room) and 0.0296 to 0.0242
        (object) for 0.04 s per 640x480 view.
    plane_margin, plane_min_change, plane_max_change : the scene planes (:func:`scene_planes`,
        given to :func:`refine_depth`) are hypotheses of the first round where they differ
        from the current depth by more than ``plane_min_change`` and at most
        ``plane_max_change`` (both in log depth; 0.75 is a factor 2.1); each must beat the
        kept hypothesis by ``plane_margin``. The view planes likewise.
    long_range_passes, long_range_shifts, long_range_window, poor_ncc, long_range_min_ncc :
        after the first round (with more than one round), ``long_range_passes`` passes of
        long-range propagation (:func:`_propagate_to_poor_matches`): a pixel whose current
        depth matches poorly (a cost above 1 - ``poor_ncc`` in a textured
        ``long_range_window`` window, also where no source sees it) takes the depth of
        the pixel ``long_range_shifts`` pixels away (working resolution; up, down, left, right)
        with the lowest cost, where that is at most 1 - ``long_range_min_ncc`` (0 passes:
        off). Costs are 1 - NCC plus ``few_sources_penalty`` where one source sees the
        window.
    edge_shifts, edge_window, edge_margin, edge_min_ncc, edge_ratio : after the rounds,
        pixels near a depth edge (the depth within 3 pixels of them, working resolution,
        varies by more than a factor ``edge_ratio``) may take the depth of the pixel
        ``edge_shifts`` away (up, down, left, right) where its cost in a small
        ``edge_window`` window is lower by ``edge_margin`` at an NCC of at least
        ``edge_min_ncc`` (:func:`_sharpen_depth_edges`; empty shifts: off), and only
        where its own surface goes on :data:`EDGE_BACKING` pixels the other way (thin
        structures keep their depth). The rounds' windows (7 and 5 at half resolution)
        straddle a depth edge over several pixels, and the better textured side wins
        them: silhouettes grew or shrank by up to 4 full-resolution pixels.
    distinct_factors : factors the final depth is scaled by to measure how distinct its
        cost minimum is (:attr:`MultiViewResult.distinct`, window of the last round, at
        the working resolution); empty: not measured (3 more evaluations of the cost).
    view_planes, view_plane_share : at most ``view_planes`` planes fitted to the plane
        sweep's accepted depths of the view (:func:`view_planes`), each with at least
        ``view_plane_share`` of them as inliers, are hypotheses of the first round (0: off).
        A wall with too few SfM points for a scene plane still has sweep matches on its
        textured patches; its plane carries their depth across the rest of it.
    thin_random, thin_window, thin_sigma_colour, thin_mixed, thin_poor_ncc, thin_keep_ncc, thin_min_ncc, thin_margin, thin_unique :
        after the rounds and the edge pass, structures thinner than the windows
        (:func:`_thin_structures`; off by default): a pixel whose NCC is below
        ``thin_poor_ncc`` and whose ``thin_window`` window holds a colour edge (the mean of
        its pixels' colour weights exp(-|c_q - c_p|^2 / (2 ``thin_sigma_colour``^2)), RGB
        0-255, below ``thin_mixed``) is searched again with bilateral-weighted NCC, unless
        that NCC at its own depth reaches ``thin_keep_ncc``: ``thin_random`` random nearer
        depths per pixel (0: off), its neighbours' along scans, small steps; it takes a
        nearer depth that reaches ``thin_min_ncc``, costs ``thin_margin`` less than its own
        and ``thin_unique`` less than at 0.8x and 1.25x that depth. With 4 random depths, on
        the object scene's 4 views with the pole, the pole's pixels within 2% went from
        0.21 / 0.39 / 0.26 / 0.15 to 0.49 / 0.45 / 0.68 / 0.77 and the views' REL from
        0.0147 / 0.0132 / 0.0151 / 0.0200 to 0.0109 / 0.0133 / 0.0111 / 0.0119, for 0.04 s
        of a 640x480 object view and 0.07 s of a weak_room view (2 cores); on the lund
        photos it changed REL by -0.0033 / +0.0013 / +0.0019 at holdout seeds 0 / 1 / 2
        and took 0.3-1 s more per view (see the README), hence off by default.
    """

    window: int = 7
    min_texture: float = 2.0
    prior_weight: float = 0.05
    best_k: int = 2
    min_valid: float = 0.9
    min_ncc: float = 0.3
    margin: float = 0.02
    scale: float = 0.5
    round_scales: tuple = ((0.9, 0.95, 1.05, 1.1), (0.985, 1.015))
    round_shifts: tuple = ((1, 3, 8), (1, 2, 3))
    round_directions: tuple = (4, 4)
    sfm_directions: int = 4
    round_windows: tuple = (7, 5)
    subsample_steps: tuple = (-0.01, -0.005, 0.0, 0.005, 0.01)
    full_steps: tuple = ()
    full_window: int = 9
    full_edge_window: int = 5
    ratio_median: int = 5
    sweep_planes: int = 48
    sweep_scale: float = 0.25
    sweep_window: int = 7
    sweep_range: tuple = (0.6, 1.6)
    sweep_min_ncc: float = 0.4
    sweep_min_change: float = 0.05
    sweep_max_change: float = 1.0
    sweep_margin: float = 0.05
    sweep_unique: float = 0.05
    plane_margin: float = 0.02
    plane_min_change: float = 0.05
    plane_max_change: float = 0.75
    few_sources_penalty: float = 0.2
    view_planes: int = 5
    view_plane_share: float = 0.05
    long_range_passes: int = 2
    long_range_shifts: tuple = (4, 12, 32)
    long_range_window: int = 5
    poor_ncc: float = 0.5
    long_range_min_ncc: float = 0.7
    edge_shifts: tuple = (1, 2, 3)
    edge_window: int = 3
    edge_margin: float = 0.02
    edge_min_ncc: float = 0.5
    edge_ratio: float = 1.1
    distinct_factors: tuple = ()
    thin_random: int = 0
    thin_window: int = 7
    thin_sigma_colour: float = 25.0
    thin_mixed: float = 0.75
    thin_poor_ncc: float = 0.8
    thin_keep_ncc: float = 0.6
    thin_min_ncc: float = 0.6
    thin_margin: float = 0.1
    thin_unique: float = 0.25

    def __post_init__(self) -> None:
        per_round = (self.round_scales, self.round_shifts, self.round_directions, self.round_windows)
        if len({len(t) for t in per_round}) != 1:
            raise ValueError("round_scales, round_shifts, round_directions and round_windows must give one entry "
                             f"per search round, got {[len(t) for t in per_round]} entries")
        if self.long_range_window < 3 or self.long_range_window % 2 == 0:
            raise ValueError(f"long_range_window must be odd and at least 3, got {self.long_range_window}")
        if self.long_range_passes < 0:
            raise ValueError(f"long_range_passes must be 0 (off) or more, got {self.long_range_passes}")
        if self.long_range_passes and not (self.long_range_shifts and all(
                isinstance(k, (int, np.integer)) and k > 0 for k in self.long_range_shifts)):
            raise ValueError(f"long_range_shifts must be positive whole pixels, got {self.long_range_shifts}")
        if not 0.0 <= self.poor_ncc <= self.long_range_min_ncc <= 1.0:
            raise ValueError(f"need 0 <= poor_ncc <= long_range_min_ncc <= 1, got {self.poor_ncc} and "
                             f"{self.long_range_min_ncc}")
        for n in tuple(self.round_directions) + (self.sfm_directions,):
            if n not in (4, 8):
                raise ValueError(f"shift directions must be 4 or 8, got {n}")
        if self.edge_shifts:
            if not all(isinstance(k, (int, np.integer)) and k > 0 for k in self.edge_shifts):
                raise ValueError(f"edge_shifts must be positive whole pixels, got {self.edge_shifts}")
            if self.edge_window < 3 or self.edge_window % 2 == 0:
                raise ValueError(f"edge_window must be odd and at least 3, got {self.edge_window}")
            if not self.edge_ratio > 1.0:
                raise ValueError(f"edge_ratio must be above 1, got {self.edge_ratio}")
        if self.thin_random < 0:
            raise ValueError(f"thin_random must be 0 (off) or more, got {self.thin_random}")
        if self.thin_window < 3 or self.thin_window % 2 == 0:
            raise ValueError(f"thin_window must be odd and at least 3, got {self.thin_window}")
        if not self.thin_sigma_colour > 0:
            raise ValueError(f"thin_sigma_colour must be positive, got {self.thin_sigma_colour}")
        for name in ("thin_mixed", "thin_poor_ncc", "thin_keep_ncc", "thin_min_ncc"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("thin_margin", "thin_unique"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be 0 or more, got {getattr(self, name)}")


@dataclass
class SourceView:
    """A neighbouring view as the search needs it.

    Attributes
    ----------
    grey : (H, W) float32 grey image of the undistorted view, 0-255.
    K : (3, 3) undistorted intrinsics, pixels.
    cam_from_world : (3, 4) pose, the depth's units.
    """

    grey: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


@dataclass
class MultiViewResult:
    """Per-view output: ``depth`` (H, W) float32 (0 = none), ``score`` (H, W) float32
    photometric score in [0, 1], ``timings`` (s) and ``info`` (counts); ``distinct`` (H, W)
    float32 where ``MultiViewParams.distinct_factors`` asks for it (else None): how much
    more the cost is at the depth scaled by those factors (the lowest of them) than at
    the depth itself, in cost units (1 - NCC); small or negative where the photos match
    other depths about as well (uniform paint, repeated texture)."""

    depth: np.ndarray
    score: np.ndarray
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    distinct: Optional[np.ndarray] = None


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) float32 grey, 0-255 (Rec. 601 weights)."""
    rgb = np.asarray(rgb, dtype=np.float32)
    return (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.float32)


# ---------------------------------------------------------------------------- source selection


def select_sources(rec, image_ids: list[int], k: int = 4, *, candidates: Optional[list[int]] = None,
                   min_angle_deg: float = 2.0, max_angle_deg: float = 45.0, min_shared: int = 10,
                   angle_percentile: float = 75.0, tracks=None) -> dict[int, list[int]]:
    """The ``k`` best source views of each view, from the SfM model.

    A pair's score is its number of shared points times an angle weight: the
    ``angle_percentile`` percentile of the shared points' triangulation angles (the angle
    at the point between the two camera centres) counts fully between ``min_angle_deg``
    and ``max_angle_deg``, less below (down to 0 at half of it), and not at all above
    twice the maximum. A high percentile rather than the median: a camera walking down a
    street sees most shared points far ahead, near the direction of travel, at well under
    a degree, while the facades and signs beside it are seen at several degrees; with the
    median, lund's view 20 lost its two neighbours (median 0.55 and 1.0 degrees, 75th
    percentile 2.6 and 5.3) and its sources were views that do not see a sign in front of
    it. Pairs whose whole baseline is small (all angles under a degree) stay out.

    Parameters
    ----------
    rec : pycolmap.Reconstruction.
    image_ids : the views that need sources.
    k : sources per view.
    candidates : the images that may serve as sources (default: every registered one).
    tracks : the model's :class:`~sfm_densify.scene.TrackTable`, when the caller has one.

    Returns
    -------
    image id -> up to ``k`` source image ids, best first (ties by id).
    """
    from .geometry import camera_center
    from .scene import TrackTable

    if not 0.0 <= angle_percentile <= 100.0:
        raise ValueError(f"angle_percentile must lie in [0, 100], got {angle_percentile}")
    cand = set(candidates) if candidates is not None else {i for i, im in rec.images.items() if im.has_pose}
    wanted = set(image_ids)
    out: dict[int, list[int]] = {i: [] for i in image_ids}
    everyone = sorted(cand | wanted)
    if not wanted or not everyone:
        return out
    tracks = (tracks or TrackTable.from_reconstruction(rec)).restricted(everyone).unique()
    a, b, pt = tracks.pairs()
    keep = np.isin(a, np.fromiter(wanted, np.int64)) & np.isin(b, np.fromiter(cand, np.int64))
    a, b, pt = a[keep], b[keep], pt[keep]
    if not len(a):  # no view shares a point with a candidate
        return out
    rows = np.full(max(everyone) + 1, -1, np.int64)
    rows[everyone] = np.arange(len(everyone))
    centers = np.array([camera_center(np.asarray(rec.images[i].cam_from_world().matrix())) for i in everyone])
    P = tracks.xyz[pt]
    va, vb = centers[rows[a]] - P, centers[rows[b]] - P
    cosang = np.sum(va * vb, 1) / np.maximum(np.linalg.norm(va, axis=1) * np.linalg.norm(vb, axis=1), 1e-12)
    angle = np.arccos(np.clip(cosang, -1, 1))
    # per pair: the count of shared points and the percentile of their angles
    # (np.percentile's linear convention)
    key = rows[a] * len(everyone) + rows[b]
    order = np.lexsort((angle, key))
    key, angle = key[order], angle[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[first, len(key)])
    at = angle_percentile / 100.0 * (count - 1)
    below = np.floor(at).astype(np.int64)
    above = np.minimum(below + 1, count - 1)
    pair_angle = angle[first + below] + (at - below) * (angle[first + above] - angle[first + below])
    pair_a = np.asarray(everyone)[key[first] // len(everyone)]
    pair_b = np.asarray(everyone)[key[first] % len(everyone)]
    scored: dict[int, list] = {i: [] for i in image_ids}
    for ia, ib, n, m in zip(pair_a.tolist(), pair_b.tolist(), count.tolist(), pair_angle.tolist()):
        if n < min_shared:
            continue
        ang = float(np.degrees(m))
        if ang < min_angle_deg:
            w = max(0.0, (ang - 0.5 * min_angle_deg) / (0.5 * min_angle_deg))
        elif ang > max_angle_deg:
            w = max(0.0, 1.0 - (ang - max_angle_deg) / max_angle_deg)
        else:
            w = 1.0
        if w > 0:
            scored[ia].append((-(n * w), ib))
    for ia in image_ids:
        out[ia] = [ib for _, ib in sorted(scored[ia])[:k]]
    return out


# ---------------------------------------------------------------------------- kernels


@nb.njit(parallel=True, **_JIT)
def _select(cost, ncc, hyp, prior, prior_weight, max_cost, margin, best_cost, best_depth, best_ncc):
    """Keep, per pixel, the hypothesis with the lowest cost + truncated prior term; a later
    hypothesis must beat the kept one by ``margin`` (the current estimate, tested first,
    stays unless the images clearly prefer another), and one whose photometric cost exceeds
    ``max_cost`` (too little evidence) is only taken where nothing was taken yet."""
    h, w = cost.shape
    for i in nb.prange(h):
        for j in range(w):
            d = hyp[i, j]
            if not (d > 0.0):
                continue
            if cost[i, j] > max_cost and best_cost[i, j] < 1e30:
                continue
            p = prior[i, j]
            pen = 0.0
            if p > 0.0:
                r = abs(math.log(d / p))
                pen = prior_weight * min(r, 0.1) / 0.1
            c = cost[i, j] + pen
            m = margin if best_cost[i, j] < 1e30 else 0.0
            if c + m < best_cost[i, j]:
                best_cost[i, j] = c
                best_depth[i, j] = d
                best_ncc[i, j] = ncc[i, j]


def _parabola_refine(level, depth: np.ndarray, steps, window: int, params: "MultiViewParams", ncc: np.ndarray,
                     textured: np.ndarray) -> np.ndarray:
    """``depth`` moved to the minimum of a parabola through the costs (window ``window``)
    of ``depth * (1 + step)`` for each of ``steps``; ``ncc`` / ``textured`` are scratch."""
    level.set_window(window)
    steps = np.asarray(steps, dtype=np.float64)
    costs = np.empty((len(steps),) + depth.shape, np.float32)
    for k, st in enumerate(steps):
        level.evaluate(depth * np.float32(1.0 + st), params, costs[k], ncc, textured)
    refined = np.empty(depth.shape, np.float32)
    _parabola(costs, steps, depth, 1.0 - params.min_ncc, refined)
    return refined


@nb.njit(parallel=True, **_JIT)
def _parabola(costs, steps, current, valid_cost, out):
    """Sub-step refinement: per pixel, the vertex of the parabola through the lowest of the
    scaled copies current * (1 + steps[k]) and its two neighbours in ``steps`` (ascending),
    when that minimum is inside the range and the costs carry evidence (< valid_cost)."""
    n, h, w = costs.shape
    for i in nb.prange(h):
        for j in range(w):
            b = current[i, j]
            out[i, j] = b
            if not (b > 0.0):
                continue
            kb = 0
            for k in range(1, n):
                if costs[k, i, j] < costs[kb, i, j]:
                    kb = k
            if kb == 0 or kb == n - 1 or costs[kb, i, j] >= valid_cost:
                continue
            x0, x1, x2 = steps[kb - 1], steps[kb], steps[kb + 1]
            d0 = (costs[kb, i, j] - costs[kb - 1, i, j]) / (x1 - x0)
            d1 = (costs[kb + 1, i, j] - costs[kb, i, j]) / (x2 - x1)
            a = (d1 - d0) / (x2 - x0)
            if a <= 0.0:
                continue
            xv = 0.5 * (x0 + x1) - d0 / (2.0 * a)  # vertex of the parabola (Newton form)
            if x0 < xv < x2:
                out[i, j] = b * (1.0 + xv)


@nb.njit(parallel=True, **_JIT)
def _neighbour_ratio(ratio_lo, base_hi, dy, dx, out):
    """Full-resolution depth = base x the ratio of one of the 4 nearest half-resolution
    pixels (offset dy, dx in {0, 1} from the one at or before the pixel)."""
    H, W = base_hi.shape
    h, w = ratio_lo.shape
    for i in nb.prange(H):
        for j in range(W):
            b = base_hi[i, j]
            y = (i + 0.5) * h / H - 0.5
            x = (j + 0.5) * w / W - 0.5
            yy = min(max(int(math.floor(y)), 0) + dy, h - 1)
            xx = min(max(int(math.floor(x)), 0) + dx, w - 1)
            r = ratio_lo[yy, xx]
            out[i, j] = b * r if (b > 0.0 and 1e-3 < r < 1e3) else 0.0


@nb.njit(parallel=True, **_JIT)
def _upsample_ratio(ratio_lo, grey_lo, grey_hi, base_hi, out):
    """Full-resolution depth = base x the ratio of the half-resolution neighbour (of the 4
    nearest) whose grey value is closest to the pixel's own (joint-bilateral selection)."""
    H, W = base_hi.shape
    h, w = ratio_lo.shape
    for i in nb.prange(H):
        for j in range(W):
            b = base_hi[i, j]
            if not (b > 0.0):
                out[i, j] = 0.0
                continue
            y = (i + 0.5) * h / H - 0.5
            x = (j + 0.5) * w / W - 0.5
            y0 = min(max(int(math.floor(y)), 0), h - 1)
            x0 = min(max(int(math.floor(x)), 0), w - 1)
            g = grey_hi[i, j]
            best = 1e30
            r_best = 0.0
            for dy in range(2):
                for dx in range(2):
                    yy = min(y0 + dy, h - 1)
                    xx = min(x0 + dx, w - 1)
                    r = ratio_lo[yy, xx]
                    if not (1e-3 < r < 1e3):  # a factor of 1000 between neighbours: not a depth
                        continue
                    dist = abs(grey_lo[yy, xx] - g) + 2.0 * (abs(yy - y) + abs(xx - x))
                    if dist < best:
                        best = dist
                        r_best = r
            out[i, j] = b * r_best if r_best > 0.0 else 0.0


# ---------------------------------------------------------------------------- search


@nb.njit(**_JIT)
def _warp_row(drow, y, xv, M, e, src, hs, ws, rrow, U, V, inside, prow):
    """One row of products: sample ``src`` (its top-left (hs, ws) part) at the projection
    of every pixel of the depth row ``drow``; prow[j, 0..3] = the sample S, S * S,
    S * ref and the validity (1 inside the source and in front of it).

    Pixel (i, j) has its centre at (xv[j], y) = ((j + 0.5 - cx) / fx, (i + 0.5 - cy) / fy)
    on the normalised image plane; its 3D point d * (xv, y, 1) maps to the source by
    x = M @ X + e (M = K_s R, e = K_s t), which along a row is d * (M[:, 0] xv + a) + e
    with a per-row ``a``; bilinear sampling at x - 0.5 (COLMAP pixel centres). Two
    loops: the projections, branch-free arithmetic that vectorises, then the samples.
    """
    w = drow.shape[0]
    umax = ws - 1.001
    vmax = hs - 1.001
    au = M[0, 1] * y + M[0, 2]
    av = M[1, 1] * y + M[1, 2]
    az = M[2, 1] * y + M[2, 2]
    m00, m10, m20 = M[0, 0], M[1, 0], M[2, 0]
    e0, e1, e2 = e[0], e[1], e[2]
    for j in range(w):
        d = np.float64(drow[j])
        x = xv[j]
        z = d * (m20 * x + az) + e2
        front = z > 1e-9
        iz = 1.0 / (z if front else 1.0)
        u = (d * (m00 * x + au) + e0) * iz - 0.5
        v = (d * (m10 * x + av) + e1) * iz - 0.5
        inside[j] = (d > 0.0) & front & (u >= 0.0) & (v >= 0.0) & (u <= umax) & (v <= vmax)
        U[j] = u
        V[j] = v
    for j in range(w):
        S = 0.0
        ok = 0.0
        if inside[j]:
            u0 = int(U[j])
            v0 = int(V[j])
            a = U[j] - u0
            b = V[j] - v0
            r0 = src[v0]
            r1 = src[v0 + 1]
            top = r0[u0] + a * (r0[u0 + 1] - r0[u0])
            bottom = r1[u0] + a * (r1[u0 + 1] - r1[u0])
            S = top + b * (bottom - top)
            ok = 1.0
        o = prow[j]
        o[0] = S
        o[1] = S * S
        o[2] = S * rrow[j]
        o[3] = ok


@nb.njit(**_JIT)
def _reflect(p, n):
    """OpenCV's BORDER_REFLECT index (fedcba|abcdefgh|hgfedcb), repeated for short sides."""
    if n == 1:
        return 0
    while p < 0 or p >= n:
        p = -p - 1 if p < 0 else 2 * n - p - 1
    return p


@nb.njit(**_JIT)
def _row_sums(pad, k, D):
    """D[j] = the sum of pad[j .. j + k - 1] in float64 for each of the 4 channels, in
    OpenCV's order (``RowSum<float, double>``: direct sums for k = 3 and 5, else a
    running sum per channel). Over the flattened rows (channels interleaved): the direct
    sums vectorise, and the running sums, written as d[q + 4] = d[q] + ..., ran 2.4x
    faster than with four scalar accumulators."""
    p = pad.ravel()
    d = D.ravel()
    n = d.shape[0]  # 4 w
    if k == 3:
        for q in range(n):
            d[q] = np.float64(p[q]) + np.float64(p[q + 4]) + np.float64(p[q + 8])
    elif k == 5:
        for q in range(n):
            d[q] = (np.float64(p[q]) + np.float64(p[q + 4]) + np.float64(p[q + 8]) + np.float64(p[q + 12])
                    + np.float64(p[q + 16]))
    else:
        for ch in range(4):
            s0 = 0.0
            for t in range(k):
                s0 += np.float64(p[4 * t + ch])
            d[ch] = s0
        for q in range(n - 4):  # each channel's running sum: + the entering - the leaving sample
            d[q + 4] = d[q] + (np.float64(p[q + 4 * k]) - np.float64(p[q]))


@nb.njit(parallel=True, **_JIT)
def _warp_box(depth, xv, yv, Ms, es, srcs, sizes, ref, k, sums):
    """sums[s] = the k x k window means (BORDER_REFLECT) of source s's products
    (:func:`_warp_row`), for every source: the warp and ``cv2.boxFilter`` in one pass
    over the rows, the products never stored whole.

    The window sums follow OpenCV's box filter operation for operation (float64 row
    sums, a float64 running column sum, the mean rounded to float32), so the means are
    bit-identical to ``cv2.boxFilter(products, CV_32F, (k, k), normalize=True,
    borderType=BORDER_REFLECT)`` (checked in the tests). Sources run in parallel, each
    one's rows in order (the running sum's rounding depends on it), so the result does
    not depend on the thread count.

    depth : (h, w) float32; xv (w,), yv (h,) normalised pixel centres; Ms (n, 3, 3), es
    (n, 3) the sources' K_s R and K_s t; srcs (n, Hs, Ws) float32 grey images, source s
    in its top-left sizes[s] = (hs, ws); ref (h, w) float32; sums (n, h, w, 4) float32.
    """
    n = sums.shape[0]
    h, w = depth.shape
    r = k // 2
    scale = 1.0 / (k * k)
    for s in nb.prange(n):
        ring = np.empty((k, w, 4))  # row sums of the last k padded rows
        total = np.zeros((w, 4))
        pad = np.empty((w + 2 * r, 4), np.float32)  # a row of products, padded by reflection
        U = np.empty(w)
        V = np.empty(w)
        inside = np.empty(w, np.bool_)
        M = Ms[s]
        e = es[s]
        src = srcs[s]
        hs = sizes[s, 0]
        ws = sizes[s, 1]
        out = sums[s]
        cols = np.empty(2 * r, np.int64)  # the border columns' sources (reflected)
        for t in range(r):
            cols[t] = _reflect(t - r, w)
            cols[r + t] = _reflect(w + t, w)
        flat_total = total.ravel()
        for ip in range(h + 2 * r):
            i = _reflect(ip - r, h)
            _warp_row(depth[i], yv[i], xv, M, e, src, hs, ws, ref[i], U, V, inside, pad[r:r + w])
            for t in range(r):
                pad[t] = pad[r + cols[t]]
                pad[r + w + t] = pad[r + cols[r + t]]
            D = ring[ip % k]
            _row_sums(pad, k, D)
            d = D.ravel()
            if ip < k - 1:
                for q in range(4 * w):
                    flat_total[q] += d[q]
                continue
            sm = ring[(ip + 1) % k].ravel()  # padded row ip - k + 1, the one that leaves the window
            o = out[ip - (k - 1)].ravel()
            for q in range(4 * w):
                s0 = flat_total[q] + d[q]
                o[q] = s0 * scale
                flat_total[q] = s0 - sm[q]


@nb.njit(parallel=True, **_JIT)
def _cost(mean_r, var_r, sums, best_k, min_valid, min_var, border, few_penalty, out_cost, out_ncc, textured):
    """Per-pixel photometric cost from the box means of each source.

    sums : (n_src, h, w, 4) window means of S, S*S, S*ref and the validity mask.
    out_cost : the mean of the ``best_k`` lowest (1 - NCC); where fewer sources see enough
    of the window, the mean over those that do plus ``few_penalty`` (>= 1.5: off); 1.5
    where none does (or the window leaves the image): no evidence; 1.0 where the
    reference window is texture-less (no information).
    out_ncc : the matching mean NCC (0 without evidence).

    float32 arithmetic, one source's row at a time in a loop without branches (so that
    it vectorises), then the best ``best_k`` per pixel (branch-free for the default 2).
    """
    n_src = sums.shape[0]
    h, w = mean_r.shape
    k = min(best_k, n_src)
    one = np.float32(1.0)
    tiny = np.float32(1e-6)
    none = np.float32(1.5)
    for i in nb.prange(h):
        c = np.empty((n_src, w), np.float32)
        top = np.empty(max(k, 1), np.float32)
        mr = mean_r[i]
        vr = var_r[i]
        for s in range(n_src):
            row = sums[s, i]
            cs = c[s]
            for j in range(w):
                vm = row[j, 3]
                inv = one / max(vm, tiny)
                ms = row[j, 0] * inv
                vs = row[j, 1] * inv - ms * ms
                cov = row[j, 2] * inv - ms * mr[j]
                ncc = cov / np.sqrt(max(vs, tiny) * max(vr[j], tiny))
                v = one - min(one, max(-one, ncc))
                cs[j] = v if ((vm >= min_valid) & (vs > tiny)) else none  # & (not and): no branch
        oc = out_cost[i]
        on = out_ncc[i]
        tx = textured[i]
        inside = border <= i < h - border
        for j in range(w):
            tex = vr[j] >= min_var
            tx[j] = tex
            if not (inside and border <= j < w - border):
                oc[j] = none
                on[j] = 0.0
                continue
            if not tex:
                oc[j] = one
                on[j] = 0.0
                continue
            if k == 2:  # the two lowest (below none), branch-free
                m1 = none
                m2 = none
                for s in range(n_src):
                    v = c[s, j]
                    m2 = min(m2, max(m1, v))
                    m1 = min(m1, v)
                top[0] = m1
                top[1] = m2
            else:
                for t in range(k):
                    top[t] = none
                for s in range(n_src):  # insertion into the k lowest
                    v = c[s, j]
                    if v < top[k - 1]:
                        b = k - 1
                        while b > 0 and top[b - 1] > v:
                            top[b] = top[b - 1]
                            b -= 1
                        top[b] = v
            n_ok = 0  # sources (of the best k) that see the window
            acc = np.float32(0.0)
            while n_ok < k and top[n_ok] < none:
                acc += top[n_ok]
                n_ok += 1
            if n_ok == 0 or (n_ok < k and few_penalty >= 1.5):
                oc[j] = none
                on[j] = 0.0
                continue
            # fewer sources than best_k see the window: the ones that do, at a penalty
            acc = acc / n_ok + (np.float32(few_penalty) if n_ok < k else np.float32(0.0))
            oc[j] = acc
            on[j] = max(np.float32(0.0), one - acc)


class _Level:
    """The view and its sources at one resolution, with the reference window statistics."""

    def __init__(self, ref_grey: np.ndarray, K: np.ndarray, sources: list[SourceView], rel_poses: list,
                 scale: float, window: int):
        H, W = ref_grey.shape
        self.h, self.w = max(1, int(round(H * scale))), max(1, int(round(W * scale)))
        sx, sy = self.w / W, self.h / H
        self.fx, self.fy = K[0, 0] * sx, K[1, 1] * sy
        self.cx, self.cy = K[0, 2] * sx, K[1, 2] * sy
        self.ref = _resize(ref_grey, (self.h, self.w))
        self._stats: dict[int, tuple] = {}
        self.set_window(window)
        images, Ms, es = [], [], []
        for s, (R, t) in zip(sources, rel_poses):
            Hs, Ws = s.grey.shape
            hs, ws = max(1, int(round(Hs * scale))), max(1, int(round(Ws * scale)))
            Ks = s.K.copy()
            Ks[0] *= ws / Ws
            Ks[1] *= hs / Hs
            images.append(_resize(s.grey, (hs, ws)))
            Ms.append(Ks @ R)
            es.append(Ks @ t)
        n = len(images)
        # the sources (of any sizes) in one array, each in its top-left corner
        self.src_sizes = np.array([im.shape for im in images], dtype=np.int64).reshape(n, 2)
        self.src_images = np.zeros((n, *self.src_sizes.max(0)), np.float32) if n else np.zeros((0, 1, 1), np.float32)
        for s, im in enumerate(images):
            self.src_images[s, :im.shape[0], :im.shape[1]] = im
        self.src_M = np.array(Ms, dtype=np.float64).reshape(n, 3, 3)
        self.src_e = np.array(es, dtype=np.float64).reshape(n, 3)
        self.xv = (np.arange(self.w) + 0.5 - self.cx) / self.fx
        self.yv = (np.arange(self.h) + 0.5 - self.cy) / self.fy
        self.sums = np.zeros((n, self.h, self.w, 4), np.float32)

    def set_window(self, window: int) -> None:
        """Use a ``window`` x ``window`` NCC window (reference statistics cached per size)."""
        import cv2

        self.ksize = (window, window)
        if window not in self._stats:
            box = lambda a: cv2.boxFilter(a, cv2.CV_32F, self.ksize, normalize=True,  # noqa: E731
                                          borderType=cv2.BORDER_REFLECT)
            mean_r = box(self.ref)
            var_r = np.maximum(box(self.ref * self.ref) - mean_r ** 2, 0.0).astype(np.float32)
            self._stats[window] = (mean_r, var_r)
        self.mean_r, self.var_r = self._stats[window]

    def evaluate(self, hyp: np.ndarray, params: MultiViewParams, cost: np.ndarray, ncc: np.ndarray,
                 textured: np.ndarray) -> None:
        _warp_box(hyp, self.xv, self.yv, self.src_M, self.src_e,
                  self.src_images, self.src_sizes, self.ref, self.ksize[0], self.sums)
        _cost(self.mean_r, self.var_r, self.sums, params.best_k, params.min_valid, params.min_texture ** 2,
              self.ksize[0] // 2, params.few_sources_penalty, cost, ncc, textured)



def _resize(a: np.ndarray, size: tuple) -> np.ndarray:
    import cv2

    if a.shape == tuple(size):
        return np.ascontiguousarray(a, dtype=np.float32)
    interp = cv2.INTER_AREA if size[0] < a.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(a, dtype=np.float32), (size[1], size[0]), interpolation=interp)


def _resize_depth(d: np.ndarray, size: tuple) -> np.ndarray:
    """Nearest-neighbour resize of a depth map (no mixing across depth edges)."""
    import cv2

    if d.shape == tuple(size):
        return np.ascontiguousarray(d, dtype=np.float32)
    return cv2.resize(np.ascontiguousarray(d, dtype=np.float32), (size[1], size[0]),
                      interpolation=cv2.INTER_NEAREST)


# the 4 axis directions first: ``_DIRECTIONS[:4]`` are the shifts without diagonals
_DIRECTIONS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def _shifted(d: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """d moved by (dy, dx): out[i, j] = d[i + dy, j + dx] (0 outside)."""
    out = np.zeros_like(d)
    h, w = d.shape
    ys, ye = max(0, -dy), min(h, h - dy)
    xs, xe = max(0, -dx), min(w, w - dx)
    if ys < ye and xs < xe:
        out[ys:ye, xs:xe] = d[ys + dy:ye + dy, xs + dx:xe + dx]
    return out


def _median_ratio(ratio: np.ndarray, ksize: int) -> np.ndarray:
    """Median of a (h, w) float32 ratio map over ``ksize`` x ``ksize`` windows; 0 (no
    depth) stays 0 and counts as 1 (no change) for its neighbours."""
    import cv2

    filled = np.where(ratio > 0, ratio, 1.0).astype(np.float32)
    return np.where(ratio > 0, cv2.medianBlur(filled, ksize), 0.0).astype(np.float32)


def _search(level: _Level, init: np.ndarray, prior: np.ndarray, params: MultiViewParams,
            extra: tuple = (), colour: Optional[np.ndarray] = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Winner-take-all over hypothesis maps built from the current estimate, one round per
    entry of ``params.round_scales``; ``extra`` ``(map, margin)`` pairs are tested in the
    first round too, each to beat the kept hypothesis by its own margin. The long-range
    propagation (:func:`_propagate_to_poor_matches`) runs after the first round when
    there is a later one, which refines what it brings (and gives the score). With
    ``colour`` ((h, w, 3) RGB at the level's resolution) and ``params.thin_random``, the
    thin-structure pass (:func:`_thin_structures`) runs after the edge pass.

    Returns (depth, score, textured, thin): (h, w) maps; ``thin`` the bool mask of the
    pixels the thin-structure pass changed, or None.
    """
    h, w = level.h, level.w
    cost = np.empty((h, w), np.float32)
    ncc = np.empty((h, w), np.float32)
    textured = np.empty((h, w), np.bool_)
    current = init.astype(np.float32)
    best_ncc = np.zeros((h, w), np.float32)
    for r, (scales, shifts, n_dirs, window) in enumerate(zip(params.round_scales, params.round_shifts,
                                                             params.round_directions, params.round_windows)):
        level.set_window(window)
        best_cost = np.full((h, w), np.inf, np.float32)
        best_depth = current.copy()
        # scaled copies refine the estimate in place; shifted copies and the extra maps bring
        # depths from elsewhere and must beat the kept hypothesis by the margin
        hyps = [(current, 0.0)] + [(current * np.float32(s), 0.0) for s in scales]
        hyps += [(_shifted(current, dy * k, dx * k), params.margin) for k in shifts
                 for dy, dx in _DIRECTIONS[:n_dirs]]
        if r == 0:
            hyps += list(extra)
        for hyp, margin in hyps:
            level.evaluate(hyp, params, cost, ncc, textured)
            _select(cost, ncc, hyp, prior, params.prior_weight, 1.0 - params.min_ncc, margin, best_cost,
                    best_depth, best_ncc)
        current = best_depth
        if r == 0 and params.long_range_passes and len(params.round_scales) > 1:
            # before a later round, which refines what it brings and scores it
            current = _propagate_to_poor_matches(level, current, params)
    if params.edge_shifts:
        # a moved pixel keeps the score of its window before the move: in the last round's
        # window an edge pixel matches poorly whichever side it takes (measured again there,
        # standard recall at 2% fell 0.992 -> 0.989), and the small window's NCC, higher,
        # let more edge pixels through fusion's single-view rule (precision 0.985 -> 0.975)
        current = _sharpen_depth_edges(level, current, params)[0]
    thin = None
    if params.thin_random and colour is not None:
        current, thin = _thin_structures(level, colour, current, best_ncc, params)
    if params.subsample_steps:
        # sub-step precision: a parabola through the costs of small scale changes
        refined = _parabola_refine(level, current, params.subsample_steps, params.window, params, ncc, textured)
        # the thin structures keep their own sub-step depth: a square window mixes the background
        current = refined if thin is None else np.where(thin, current, refined)
    return current, best_ncc, textured, thin


#: edge sharpening: a pixel moves only where the depth EDGE_BACKING px on its other side
#: is within EDGE_SAME_SURFACE (relative) of its own; without it the object scene's thin
#: pole (3 px at half resolution) lost its edge columns (objects' recall at 2% 0.995 ->
#: 0.971); 4 px within 5% kept the pole but blocked most moves (weak_room REL 0.0565
#: against 0.0560)
EDGE_BACKING = 3
EDGE_SAME_SURFACE = 0.1


def _sharpen_depth_edges(level: _Level, current: np.ndarray,
                         params: MultiViewParams) -> tuple[np.ndarray, np.ndarray]:
    """Depth edges moved to where a small window places them.

    A pixel near a depth edge (the depth in the 7 x 7 pixels around it varies by more
    than a factor ``params.edge_ratio``) takes the depth of the pixel
    ``params.edge_shifts`` away (up, down, left, right) whose cost in an
    ``params.edge_window`` window (3 x 3) is the lowest, where that cost undercuts its own
    by ``params.edge_margin`` at an NCC of at least ``params.edge_min_ncc``. The search's
    windows straddle the edge, and the better textured side wins them; a small window
    straddles it over fewer pixels but is noisy, hence the edge zone and the margin. A
    pixel moves only where its own surface goes on :data:`EDGE_BACKING` pixels the other
    way, so that a structure thinner than that is not eaten from both sides.

    Parameters
    ----------
    level : the working resolution's :class:`_Level`.
    current : (h, w) float32 depth at that resolution (camera z), 0 = none.
    params : :class:`MultiViewParams` (the ``edge_*`` fields).

    Returns
    -------
    (h, w) float32 depth, pixels away from depth edges as they were; (h, w) float32 NCC
    in the small window at the depths taken (0 elsewhere).
    """
    import cv2

    current = np.ascontiguousarray(current, dtype=np.float32)
    valid = current > 0
    square = np.ones((7, 7), np.uint8)
    highest = cv2.dilate(np.where(valid, current, np.float32(0)), square)
    lowest = cv2.erode(np.where(valid, current, np.float32(1e30)), square)  # 1e30: no depth (inf overflows x ratio)
    zone = valid & (highest > np.float32(params.edge_ratio) * lowest)
    h, w = current.shape
    best_ncc = np.zeros((h, w), np.float32)
    if not zone.any():
        return current, best_ncc
    cost = np.empty((h, w), np.float32)
    ncc = np.empty((h, w), np.float32)
    textured = np.empty((h, w), np.bool_)
    level.set_window(params.edge_window)
    level.evaluate(current, params, cost, ncc, textured)
    best_cost = np.where(zone, cost, -np.inf).astype(np.float32)  # -inf: outside the zone nothing wins
    best = current.copy()
    for dy, dx in _DIRECTIONS[:4]:
        # the pixel's own surface must go on behind it (EDGE_BACKING px the other way): a
        # pixel of a structure thinner than that (a pole) keeps its depth
        behind = _shifted(current, -dy * EDGE_BACKING, -dx * EDGE_BACKING)
        backed = np.abs(behind - current) <= np.float32(EDGE_SAME_SURFACE) * current
        for k in params.edge_shifts:
            hyp = _shifted(current, dy * k, dx * k)
            level.evaluate(hyp, params, cost, ncc, textured)
            take = (backed & (hyp > 0) & (cost + np.float32(params.edge_margin) < best_cost)
                    & (ncc >= params.edge_min_ncc))
            best_cost[take] = cost[take]
            best[take] = hyp[take]
            best_ncc[take] = ncc[take]
    return best, best_ncc


def _propagate_to_poor_matches(level: _Level, current: np.ndarray, params: MultiViewParams) -> np.ndarray:
    """Long-range propagation, only into pixels whose depth the images refute.

    A pixel is poorly matched where its window (``params.long_range_window``) is
    textured and its cost under the current depth is above 1 - ``params.poor_ncc``
    (cost: 1 - NCC over the best sources, plus the one-source penalty; 1.5 where no
    source sees the window at that depth, which a wrong depth can cause: leaving those
    out lowered the pixels within 2% on 3 weak_room views from 0.7187 to 0.7165). That
    is a surface that interpolation gave another surface's depth (a box without SfM
    points of its own, given the depth of the wall behind it), which the search's short
    shifts and small scales cannot leave. Such a pixel takes the depth of the
    pixel ``params.long_range_shifts`` away (4, 12 and 32 px, up, down, left and right)
    with the lowest cost, where that cost is at most 1 - ``params.long_range_min_ncc``
    (so lower than its own); ``params.long_range_passes`` passes carry a depth across a
    surface, and a pass that takes nothing ends them. Well-matched pixels keep their
    depth: long-range shifts open to every pixel matched the repeated bricks of the lund
    facades 30-60 px away (see the README).

    Parameters
    ----------
    level : the working resolution's :class:`_Level`.
    current : (h, w) depth at that resolution (camera z), 0 = none.
    params : :class:`MultiViewParams` (the ``long_range_*`` and ``poor_ncc`` fields).

    Returns
    -------
    (h, w) float32 depth.
    """
    current = np.ascontiguousarray(current, dtype=np.float32)
    level.set_window(params.long_range_window)
    h, w = level.h, level.w
    cost = np.empty((h, w), np.float32)
    shifted_cost = np.empty((h, w), np.float32)
    ncc = np.empty((h, w), np.float32)
    textured = np.empty((h, w), np.bool_)
    max_cost = np.float32(1.0 - params.long_range_min_ncc)
    valid = current > 0
    for _ in range(params.long_range_passes):
        level.evaluate(current, params, cost, ncc, textured)
        poor = valid & textured & (cost > 1.0 - params.poor_ncc)
        if not poor.any():
            break
        # a hypothesis must reach max_cost (below a poor pixel's own cost) and undercut the
        # best so far (ties keep the first)
        best_cost = np.where(poor, np.inf, -np.inf).astype(np.float32)
        best_depth = current.copy()
        taken = False
        for k in params.long_range_shifts:
            for dy, dx in _DIRECTIONS[:4]:
                hyp = np.where(valid, _shifted(current, dy * k, dx * k), np.float32(0))
                level.evaluate(hyp, params, shifted_cost, ncc, textured)
                take = (hyp > 0) & (shifted_cost <= max_cost) & (shifted_cost < best_cost)
                if take.any():
                    taken = True
                    best_cost[take] = shifted_cost[take]
                    best_depth[take] = hyp[take]
        current = best_depth
        if not taken:
            break
    return current


# ---------------------------------------------------------------------------- thin structures


@nb.njit(**_JIT)
def _hash_uniform(i, j, k, seed):
    """A uniform number in [0, 1) from the integers (i, j, k, seed) (SplitMix64 finaliser):
    the same for a pixel whatever the thread that draws it."""
    x = np.uint64(i) * np.uint64(0x9E3779B97F4A7C15) ^ np.uint64(j) * np.uint64(0xBF58476D1CE4E5B9)
    x ^= np.uint64(k) * np.uint64(0x94D049BB133111EB) ^ np.uint64(seed)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return np.float64(x >> np.uint64(11)) / 9007199254740992.0


@nb.njit(**_JIT)
def _window_weights(i, j, ref, colour, r, colour_lut, spatial, wt, rv):
    """Bilateral weights of pixel (i, j)'s window into wt, its grey values into rv; returns
    (sum of weights, weighted mean, weighted variance, mean colour weight: 1 where the
    window holds one colour, small where it holds a colour edge or colourful texture).
    ``colour_lut[k]``: the colour weight at a squared RGB distance of k (0 beyond its
    end); ``spatial`` ((2r + 1)^2,): the distance weights."""
    c0, c1, c2 = colour[i, j, 0], colour[i, j, 1], colour[i, j, 2]
    n_lut = colour_lut.shape[0]
    sw = 0.0
    sr = 0.0
    srr = 0.0
    sc = 0.0
    q = 0
    for a in range(-r, r + 1):
        for b in range(-r, r + 1):
            d0 = colour[i + a, j + b, 0] - c0
            d1 = colour[i + a, j + b, 1] - c1
            d2 = colour[i + a, j + b, 2] - c2
            k = int(d0 * d0 + d1 * d1 + d2 * d2)
            wc = colour_lut[k] if k < n_lut else 0.0
            w = wc * spatial[q]
            sc += wc
            g = ref[i + a, j + b]
            wt[q] = w
            rv[q] = g
            sw += w
            sr += w * g
            srr += w * g * g
            q += 1
    mr = sr / sw
    return sw, mr, srr / sw - mr * mr, sc / q


@nb.njit(**_JIT)
def _bilateral_cost(i, j, d, wt, rv, sw, mr, var_r, xv, yv, Ms, es, srcs, sizes, r, best_k, few_penalty, c):
    """The bilateral-weighted photometric cost of depth ``d`` (a fronto-parallel window)
    at pixel (i, j): 1 - NCC over the best ``best_k`` sources that see the whole window,
    with :func:`_cost`'s one-source penalty; 1.5 without evidence. ``c``: (n_src,) scratch.

    The window's projection into a source is affine in the window offsets before the
    division (the rays xv, yv are evenly spaced), so each sample costs a few additions."""
    n_src = Ms.shape[0]
    x0 = xv[j]
    y0 = yv[i]
    dx = xv[1] - xv[0] if xv.shape[0] > 1 else 0.0
    dy = yv[1] - yv[0] if yv.shape[0] > 1 else 0.0
    for s in range(n_src):
        M = Ms[s]
        e = es[s]
        src = srcs[s]
        umax = sizes[s, 1] - 1.001
        vmax = sizes[s, 0] - 1.001
        # numerators and denominator at the window's centre, and their steps per row / column
        u0 = d * (M[0, 0] * x0 + M[0, 1] * y0 + M[0, 2]) + e[0]
        v0 = d * (M[1, 0] * x0 + M[1, 1] * y0 + M[1, 2]) + e[1]
        z0 = d * (M[2, 0] * x0 + M[2, 1] * y0 + M[2, 2]) + e[2]
        ua, va, za = d * M[0, 1] * dy, d * M[1, 1] * dy, d * M[2, 1] * dy
        ub, vb, zb = d * M[0, 0] * dx, d * M[1, 0] * dx, d * M[2, 0] * dx
        ss = 0.0
        sss = 0.0
        ssr = 0.0
        ok = True
        q = 0
        for a in range(-r, r + 1):
            ur = u0 + a * ua
            vr = v0 + a * va
            zr = z0 + a * za
            for b in range(-r, r + 1):
                z = zr + b * zb
                if z <= 1e-9:
                    ok = False
                    break
                iz = 1.0 / z
                u = (ur + b * ub) * iz - 0.5
                v = (vr + b * vb) * iz - 0.5
                if not (u >= 0.0 and v >= 0.0 and u <= umax and v <= vmax):
                    ok = False
                    break
                iu = int(u)
                iv = int(v)
                fa = u - iu
                fb = v - iv
                top = src[iv, iu] + fa * (src[iv, iu + 1] - src[iv, iu])
                bottom = src[iv + 1, iu] + fa * (src[iv + 1, iu + 1] - src[iv + 1, iu])
                S = top + fb * (bottom - top)
                w = wt[q]
                ss += w * S
                sss += w * S * S
                ssr += w * S * rv[q]
                q += 1
            if not ok:
                break
        c[s] = 1.5
        if ok:
            ms = ss / sw
            var_s = sss / sw - ms * ms
            if var_s > 1e-6:
                ncc = (ssr / sw - ms * mr) / math.sqrt(var_s * var_r)
                c[s] = 1.0 - min(1.0, max(-1.0, ncc))
    k = min(best_k, n_src)
    c.sort()
    n_ok = 0
    acc = 0.0
    while n_ok < k and c[n_ok] < 1.5:
        acc += c[n_ok]
        n_ok += 1
    if n_ok == 0 or (n_ok < k and few_penalty >= 1.5):
        return 1.5
    return acc / n_ok + (few_penalty if n_ok < k else 0.0)


@nb.njit(parallel=True, **_JIT)
def _thin_search(index, ys, xs, current, ref, colour, xv, yv, Ms, es, srcs, sizes, r, colour_lut, spatial,
                 best_k, few_penalty, lo, near, n_random, n_scans, keep_cost, take_cost, out_depth, out_cost,
                 own_cost, out_distinct):
    """PatchMatch for nearer depths over the zone pixels (ys, xs) (``index``: (h, w) their
    position in the list, -1 elsewhere), with bilateral-weighted costs
    (:func:`_bilateral_cost`, (2r + 1)^2 windows).

    The pixels are :func:`_thin_candidates` (a colour edge and texture in the window).
    ``own_cost``: the cost at the current depth; a pixel whose own cost is at most
    ``keep_cost`` is left as it is (out_cost 9). The others test
    ``n_random`` depths drawn log-uniformly between ``lo`` and ``near`` times their own,
    then, along ``n_scans`` rounds of scans down, up, right and left, the depth of the
    previous pixel where it is under ``near`` times their own and, for a listed pixel,
    costs at most ``take_cost`` (a pole's depth carried along it); a pixel whose best is
    such a depth is refined by 1% steps either side of it and a parabola through 0.5%
    either side, and ``out_distinct`` is how much more the cost is at 0.8x and 1.25x that
    depth (the lower of the two; -1 where either has no evidence, 0 for the others).
    out_depth / out_cost: the best found (the current depth / 9 for those left)."""
    m = len(ys)
    h, w = current.shape
    side = 2 * r + 1
    n_src = Ms.shape[0]
    wts = np.empty((m, side * side), np.float32)  # float32: a listed pixel costs 392 bytes
    rvs = np.empty((m, side * side), np.float32)
    stats = np.empty((m, 3))
    for t in nb.prange(m):
        i = ys[t]
        j = xs[t]
        c = np.empty(n_src)
        stats[t, 0], stats[t, 1], stats[t, 2], _ = _window_weights(i, j, ref, colour, r, colour_lut, spatial,
                                                                   wts[t], rvs[t])
        d0 = np.float64(current[i, j])
        out_depth[t] = d0
        out_cost[t] = 9.0  # left as it is
        own = _bilateral_cost(i, j, d0, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms,
                              es, srcs, sizes, r, best_k, few_penalty, c)
        own_cost[t] = own
        if own <= keep_cost:
            continue
        out_cost[t] = own
        top = d0 * near
        if top <= lo:
            continue
        for k in range(n_random):
            d = lo * math.exp(_hash_uniform(i, j, k, 0) * math.log(top / lo))
            cc = _bilateral_cost(i, j, d, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms, es,
                                 srcs, sizes, r, best_k, few_penalty, c)
            if cc < out_cost[t]:
                out_cost[t] = cc
                out_depth[t] = d
    for scan in range(4 * n_scans):  # down, up (over columns); right, left (over rows); repeated
        direction = scan % 4
        n_lines = w if direction < 2 else h
        length = h if direction < 2 else w
        for ln in nb.prange(n_lines):
            line = np.int64(ln)  # prange's index may be unsigned: keep the pixel indices int64
            c = np.empty(n_src)
            for pos in range(1, length):
                p = np.int64(pos if direction % 2 == 0 else length - 1 - pos)
                q = p - 1 if direction % 2 == 0 else p + 1
                si, sj, pi, pj = (p, line, q, line) if direction < 2 else (line, p, line, q)
                ts = index[si, sj]
                if ts < 0 or out_cost[ts] >= 9.0:
                    continue
                tp = index[pi, pj]
                if tp >= 0 and out_cost[tp] > take_cost:
                    continue  # a zone pixel that found nothing to give
                d = out_depth[tp] if tp >= 0 else np.float64(current[pi, pj])
                if not (0.0 < d < current[si, sj] * near) or d == out_depth[ts]:
                    continue
                cc = _bilateral_cost(si, sj, d, wts[ts], rvs[ts], stats[ts, 0], stats[ts, 1], stats[ts, 2], xv, yv,
                                     Ms, es, srcs, sizes, r, best_k, few_penalty, c)
                if cc < out_cost[ts]:
                    out_cost[ts] = cc
                    out_depth[ts] = d
    for t in nb.prange(m):
        i = ys[t]
        j = xs[t]
        out_distinct[t] = 0.0
        if out_cost[t] > take_cost or not (out_depth[t] < current[i, j] * near):
            continue
        c = np.empty(n_src)
        base = out_depth[t]
        for f in (0.99, 1.01):
            d = base * f
            cc = _bilateral_cost(i, j, d, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms, es,
                                 srcs, sizes, r, best_k, few_penalty, c)
            if cc < out_cost[t]:
                out_cost[t] = cc
                out_depth[t] = d
        # below the steps: the vertex of a parabola through the costs 0.5% either side
        d = out_depth[t]
        cm = _bilateral_cost(i, j, d * 0.995, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms,
                             es, srcs, sizes, r, best_k, few_penalty, c)
        cp = _bilateral_cost(i, j, d * 1.005, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms,
                             es, srcs, sizes, r, best_k, few_penalty, c)
        curv = cm + cp - 2.0 * out_cost[t]
        if curv > 0.0 and cm < 1.5 and cp < 1.5:
            out_depth[t] = d * (1.0 + 0.005 * min(1.0, max(-1.0, 0.5 * (cm - cp) / curv)))
        d = out_depth[t]
        lower = _bilateral_cost(i, j, d * 0.8, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms,
                                es, srcs, sizes, r, best_k, few_penalty, c)
        upper = _bilateral_cost(i, j, d * 1.25, wts[t], rvs[t], stats[t, 0], stats[t, 1], stats[t, 2], xv, yv, Ms,
                                es, srcs, sizes, r, best_k, few_penalty, c)
        # 1.5: the window leaves every source there, no evidence of a distinct minimum
        out_distinct[t] = min(lower, upper) - out_cost[t] if max(lower, upper) < 1.5 else -1.0


@nb.njit(parallel=True, **_JIT)
def _thin_candidates(ys, xs, ref, colour, r, colour_lut, spatial, min_var, max_mixed, out):
    """out[t]: whether the window of pixel (ys[t], xs[t]) holds a colour edge (mean
    colour weight, :func:`_window_weights`, below ``max_mixed``) and texture (weighted
    variance of at least ``min_var``); nothing is kept, so that only these pixels' windows
    are stored for the search."""
    side = 2 * r + 1
    for t in nb.prange(len(ys)):
        wt = np.empty(side * side, np.float32)
        rv = np.empty(side * side, np.float32)
        _, _, var, mixed = _window_weights(ys[t], xs[t], ref, colour, r, colour_lut, spatial, wt, rv)
        out[t] = (mixed < max_mixed) & (var >= min_var)


#: thin structures: a connected patch of changed pixels (8-neighbours, working resolution)
#: smaller than this is put back (a random depth that matched by chance)
THIN_MIN_PIXELS = 8
#: thin structures: rounds of the four scans
THIN_SCANS = 2


def _thin_structures(level: _Level, colour: np.ndarray, current: np.ndarray, box_ncc: np.ndarray,
                     params: MultiViewParams) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Depths for structures thinner than the search's windows (poles, pipes, a sign's
    post), by PatchMatch with colour-weighted windows.

    The search's square windows straddle a structure a few pixels wide and the
    background behind it, and the better textured background wins them: such a pole
    keeps the wall's depth. A pixel whose window holds a colour edge (mean colour weight
    below ``params.thin_mixed``) and matches poorly at its depth (the search's NCC below
    ``params.thin_poor_ncc``) is searched again with bilateral-weighted NCC (each window
    pixel weighted by its colour's likeness to the centre's and its distance, as in
    COLMAP), which sees the structure's pixels only, unless that NCC at its own depth
    reaches ``params.thin_keep_ncc``: ``params.thin_random`` random nearer depths per
    pixel, the depths of the previous pixel along four scans (down, up, right, left),
    then small steps (:func:`_thin_search`). A pixel takes the depth found where its NCC
    is at least ``params.thin_min_ncc``, its cost is lower than at its own depth by
    ``params.thin_margin`` and than at 0.8x and 1.25x the depth found by
    ``params.thin_unique`` (a distinct minimum: on the lund photos, brick and ivy matched
    nearer depths by chance), it is nearer than its own by more than
    ``params.sweep_min_change`` (log depth; no upper bound: the object scene's pole
    stands at a third of the wall's depth behind it), in a connected patch of at least
    :data:`THIN_MIN_PIXELS` such pixels.

    Parameters
    ----------
    level : the working resolution's :class:`_Level`.
    colour : (h, w, 3) float32 RGB of the view at that resolution, 0-255.
    current : (h, w) float32 depth (camera z), 0 = none.
    box_ncc : (h, w) float32 the search's NCC at that depth; the taken pixels' is replaced.
    params : :class:`MultiViewParams` (the ``thin_*`` fields).

    Returns
    -------
    (h, w) float32 depth, and the (h, w) bool mask of the pixels that changed (None:
    no pixel qualified for the search).
    """
    import cv2

    r = params.thin_window // 2
    # the colour weight by squared RGB distance (to 1e-6), and the distance weights
    two_sc2 = 2.0 * params.thin_sigma_colour ** 2
    colour_lut = np.exp(-np.arange(int(np.ceil(two_sc2 * np.log(1e6))) + 1) / two_sc2)
    a, b = np.mgrid[-r:r + 1, -r:r + 1]
    spatial = np.exp(-(a * a + b * b) / (2.0 * r ** 2)).ravel()
    h, w = current.shape
    valid = current > 0
    if not valid.any() or h <= 2 * r or w <= 2 * r:
        return current, None
    zone = valid & (box_ncc < params.thin_poor_ncc)
    zone[:r] = zone[h - r:] = False
    zone[:, :r] = zone[:, w - r:] = False
    ys, xs = np.nonzero(zone)
    listed = np.empty(len(ys), np.bool_)
    _thin_candidates(ys, xs, level.ref, colour, r, colour_lut, spatial, params.min_texture ** 2, params.thin_mixed,
                     listed)
    ys, xs = ys[listed], xs[listed]
    if not len(ys):
        return current, None
    index = np.full((h, w), -1, np.int64)
    index[ys, xs] = np.arange(len(ys))
    lo = float(np.percentile(current[valid], 1) * params.sweep_range[0])
    near = math.exp(-params.sweep_min_change)  # a depth taken is nearer than this times the pixel's
    depth = np.empty(len(ys), np.float64)
    cost = np.empty(len(ys), np.float64)
    own = np.empty(len(ys), np.float64)
    distinct = np.empty(len(ys), np.float64)
    _thin_search(index, ys, xs, current, level.ref, colour, level.xv, level.yv, level.src_M, level.src_e,
                 level.src_images, level.src_sizes, r, colour_lut, spatial, params.best_k,
                 params.few_sources_penalty, lo, near, params.thin_random, THIN_SCANS, 1.0 - params.thin_keep_ncc,
                 1.0 - params.thin_min_ncc, depth, cost, own, distinct)
    # nearer only: a structure in front of what the window saw; farther changes were wrong
    # more often than right (object scene, view_003: 16% right, against 61% before)
    take = ((cost <= 1.0 - params.thin_min_ncc) & (cost + params.thin_margin < own) & (depth < near * current[ys, xs])
            & (distinct >= params.thin_unique))
    mask = np.zeros((h, w), np.uint8)
    mask[ys[take], xs[take]] = 1
    _, label, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    take &= (stats[:, cv2.CC_STAT_AREA] >= THIN_MIN_PIXELS)[label[ys, xs]]
    out = current.copy()
    out[ys[take], xs[take]] = depth[take].astype(np.float32)
    box_ncc[ys[take], xs[take]] = (1.0 - cost[take]).astype(np.float32)
    taken = np.zeros((h, w), np.bool_)
    taken[ys[take], xs[take]] = True
    return out, taken


def plane_sweep(grey: np.ndarray, depth: np.ndarray, K: np.ndarray, sources: list[SourceView], rel: list,
                params: MultiViewParams) -> Optional[np.ndarray]:
    """Depths far from the current estimate that the images prefer, from a coarse
    fronto-parallel plane sweep, as a hypothesis map for the search (0 = none).

    At ``params.sweep_scale`` of the view's resolution, ``sweep_planes`` constant-depth
    maps, log-spaced over ``sweep_range`` times the 1st-99th percentile of the current
    depth, are scored as every hypothesis is (best-k NCC over a ``sweep_window`` window);
    per pixel the best plane is refined by a parabola through its neighbours' costs (in
    log depth). A pixel gets the swept depth where its NCC is at least ``sweep_min_ncc``,
    every plane 20% or more away costs ``sweep_unique`` more (a distinct minimum),
    and it differs from the current depth by more than ``sweep_min_change`` (relative):
    the search's own scales cover smaller changes; but by at most ``sweep_max_change`` in
    log depth (a factor 2.7): on lund a plane 25 times farther than a near object's depth
    won one pixel at the image border. Interpolation across a depth edge
    (a wall behind a foreground object) is often off by more than any of those scales.

    Returns
    -------
    (h, w) float32 depth at the sweep's resolution, or None where no pixel qualifies.
    """
    level = _Level(grey, K, sources, rel, params.sweep_scale, params.sweep_window)
    current = _resize_depth(depth, (level.h, level.w))
    valid = current > 0
    if not valid.any():
        return None
    lo, hi = np.percentile(current[valid], [1, 99])
    lo, hi = lo * params.sweep_range[0], hi * params.sweep_range[1]
    n = params.sweep_planes
    planes = np.exp(np.linspace(np.log(lo), np.log(hi), n)).astype(np.float32)
    costs = np.empty((n, level.h, level.w), np.float32)
    ncc = np.empty((level.h, level.w), np.float32)
    textured = np.empty((level.h, level.w), np.bool_)
    for k, z in enumerate(planes):
        level.evaluate(np.where(valid, z, np.float32(0)).astype(np.float32), params, costs[k], ncc, textured)
    best = np.argmin(costs, axis=0)
    c0 = np.take_along_axis(costs, best[None], 0)[0]
    inner = (best > 0) & (best < n - 1)
    cm = np.take_along_axis(costs, np.clip(best - 1, 0, n - 1)[None], 0)[0]
    cp = np.take_along_axis(costs, np.clip(best + 1, 0, n - 1)[None], 0)[0]
    curv = cm + cp - 2 * c0
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(inner & (curv > 0), 0.5 * (cm - cp) / curv, 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    step = np.log(planes[1] / planes[0]) if n > 1 else 0.0
    z = planes[best] * np.exp(offset * step).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        change = np.abs(np.log(z / current))
    take = (valid & inner & (c0 <= 1.0 - params.sweep_min_ncc) & (change > params.sweep_min_change)
            & (change <= params.sweep_max_change))
    if params.sweep_unique > 0:
        # a distinct minimum: every plane 20% or more from the best in depth (and two
        # steps) costs more by sweep_unique (repeated texture and sky match several
        # depths about as well; on the lund photos a sweep without this test raised REL
        # at a holdout seed by half)
        apart = np.abs(np.arange(n)[:, None, None] - best[None])  # planes from the best
        far = (apart >= 2) & (apart * step >= np.log(1.2))
        second = np.where(far, costs, np.inf).min(axis=0)
        take &= second - c0 >= params.sweep_unique
    if not take.any():
        return None
    return np.where(take, z, 0).astype(np.float32)


# ---------------------------------------------------------------------------- scene planes


@dataclass
class ScenePlanes:
    """Dominant planes of a scene (:func:`scene_planes`).

    Attributes
    ----------
    planes : (P, 4) float64 rows ``(n, c)`` with unit normal n: ``n . X + c = 0`` (world
        frame, SfM units).
    up : (3,) unit up vector of the world: the normal of the first plane within 25 degrees
        of the cameras' up axis (the ground), else that axis; or None.
    heights : (2,) lowest and highest height (along ``up``) a plane's point may have: the
        SfM points' range (0.5th to 99.5th percentile), widened by 2% of the scene's
        extent; a plane is a hypothesis only where a ray meets it within that range, not
        wherever its infinite extension does (a facade continued under the road). None:
        no bound.
    """

    planes: np.ndarray
    up: Optional[np.ndarray] = None
    heights: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.planes)


def scene_planes(points: np.ndarray, tol: float, *, max_planes: int = 8, min_inliers: int = 50,
                 min_share: float = 0.03, iterations: int = 400, seed: int = 0,
                 up: Optional[np.ndarray] = None) -> ScenePlanes:
    """Dominant planes of a scene's SfM points (floors, walls, facades), by sequential RANSAC.

    Interpolating the SfM depth bridges a floor seen between objects with the objects'
    depths; a plane fitted to the floor's own points carries its depth there, and the
    photometric search (:func:`refine_depth`) tests it as a hypothesis.

    Parameters
    ----------
    points : (N, 3) world coordinates (SfM units), in a fixed order.
    tol : inlier distance to a plane (SfM units).
    max_planes : at most this many planes.
    min_inliers, min_share : a plane needs at least ``max(min_inliers, min_share * N)`` inliers.
    iterations : random triples tried per plane (seeded: the same points give the same planes).
    up : (3,) the world's up vector (e.g. :func:`sfm_densify.sky.world_up`), or None: the
        points' height range bounds where a plane is a hypothesis.

    Returns
    -------
    :class:`ScenePlanes`.
    """
    X = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    need = max(int(min_inliers), int(np.ceil(min_share * len(X))), 3)
    rng = np.random.default_rng(seed)
    pool = np.arange(len(X))
    planes = []
    while len(planes) < max_planes and len(pool) >= need:
        P = X[pool]
        tri = rng.integers(0, len(P), (iterations, 3))
        a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-12
        if not ok.any():
            break
        n = n[ok] / norm[ok, None]
        off = -np.einsum("ij,ij->i", n, a[ok])
        counts = (np.abs(P @ n.T + off) <= tol).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] < need:
            break
        normal, c0 = n[k], off[k]
        for _ in range(2):  # least-squares refit on the inliers
            inl = np.abs(P @ normal + c0) <= tol
            centre = P[inl].mean(axis=0)
            normal = np.linalg.svd(P[inl] - centre, full_matrices=False)[2][-1]
            c0 = -float(normal @ centre)
        inl = np.abs(P @ normal + c0) <= tol
        if inl.sum() < need:
            break
        planes.append(np.r_[normal, c0])
        pool = pool[~inl]
    heights = None
    if up is not None and len(X):
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        # the cameras' mean up tilts with their pitch (2 m over a 40 m street at 3
        # degrees): the first plane within 25 degrees of it (a floor, the ground) gives it
        for pl in planes:
            if abs(pl[:3] @ up) > math.cos(math.radians(LEVEL_MAX_TILT_DEG)):
                up = pl[:3] * np.sign(pl[:3] @ up)
                break
        h = X @ up
        lo, hi = np.percentile(h, [0.5, 99.5])
        x_lo, x_hi = np.percentile(X, [0.5, 99.5], axis=0)
        extent = float(np.linalg.norm(x_hi - x_lo))
        heights = np.array([lo - 0.02 * extent, hi + 0.02 * extent])
    return ScenePlanes(np.array(planes, dtype=np.float64).reshape(-1, 4), up, heights)


def lowest_level_plane(planes: np.ndarray, points: np.ndarray, up: np.ndarray,
                       tol: float) -> Optional[tuple[np.ndarray, float]]:
    """Of ``planes`` (P, 4) ``n . X + c = 0`` (world), the one within
    :data:`LEVEL_MAX_TILT_DEG` of ``up`` with the fewest of the (N, 3) ``points`` more than
    ``tol`` below it (the first level plane can be a table or a box top), as ``(n, c)``
    with n pointing up; None when no plane is level."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    X = np.asarray(points, np.float64).reshape(-1, 3)
    best = None
    for row in np.asarray(planes, np.float64).reshape(-1, 4):
        cos = float(row[:3] @ up)
        if abs(cos) < math.cos(math.radians(LEVEL_MAX_TILT_DEG)):
            continue
        n, c = row[:3] * np.sign(cos), float(row[3]) * np.sign(cos)
        below = float(np.mean(X @ n + c < -tol))
        if best is None or below < best[0]:
            best = (below, n, c)
    return None if best is None else (best[1], best[2])


def plane_support(planes: ScenePlanes, depth: np.ndarray, cam_from_world: np.ndarray, xv: np.ndarray,
                  yv: np.ndarray) -> np.ndarray:
    """(h, w) bool: the pixels whose point at camera z ``depth`` (h, w; 0 = none) on the
    rays ``(xv[j], yv[i], 1)`` lies within ``planes.heights`` (all with a depth when there
    is no bound)."""
    if planes.heights is None or planes.up is None:
        return depth > 0
    T = np.asarray(cam_from_world, dtype=np.float64)
    up_c = T[:, :3] @ planes.up  # height = up . R^T (z ray - t) = (R up) . (z ray) - (R up) . t
    h = depth * (up_c[0] * xv[None, :] + up_c[1] * yv[:, None] + up_c[2]) - float(up_c @ T[:, 3])
    return (depth > 0) & (h >= planes.heights[0]) & (h <= planes.heights[1])


def plane_depths(planes: np.ndarray, cam_from_world: np.ndarray, xv: np.ndarray, yv: np.ndarray) -> np.ndarray:
    """(P, h, w) float32 camera z at which each pixel's ray meets each plane (0 behind the
    camera or parallel); ``planes`` (P, 4) world ``n . X + c = 0``, pixel rays
    ``(xv[j], yv[i], 1)`` on the normalised image plane, ``cam_from_world`` (3, 4)."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    R, t = T[:, :3], T[:, 3]
    out = np.zeros((len(planes), len(yv), len(xv)), np.float32)
    for k, pl in enumerate(np.asarray(planes, dtype=np.float64).reshape(-1, 4)):
        n_c = R @ pl[:3]  # camera frame: n_c . X_c + c_c = 0
        c_c = pl[3] - n_c @ t
        denom = n_c[0] * xv[None, :] + n_c[1] * yv[:, None] + n_c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = -c_c / denom
        out[k] = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return out


#: a plane within this many degrees of level counts as a floor or the ground (scene planes'
#: up axis, view planes left to the scene planes, fusion's ground)
LEVEL_MAX_TILT_DEG = 25.0
#: the pose of the camera frame in itself: planes fitted in the camera frame
_CAMERA = np.hstack([np.eye(3), np.zeros((3, 1))])
#: planes (scene and view planes): inlier distance as a share of the median depth of the
#: points fitted
PLANE_TOL = 0.01
#: view planes: at most this many sweep depths are fitted, with this many RANSAC triples
#: per plane
VIEW_PLANE_POINTS = 4000
VIEW_PLANE_ITERATIONS = 400


def view_planes(swept: np.ndarray, xv: np.ndarray, yv: np.ndarray, max_planes: int, min_share: float,
                up: Optional[np.ndarray] = None) -> np.ndarray:
    """Planes through a view's plane-sweep depths, in the camera frame.

    Parameters
    ----------
    swept : (h, w) depth that the sweep accepted (camera z, 0 = none).
    xv, yv : (w,) and (h,) pixel rays ``(xv[j], yv[i], 1)`` on the normalised image plane.
    max_planes, min_share : at most this many planes (sequential RANSAC, seeded, inliers
        within 1% of the median swept depth), each holding at least ``min_share`` of the
        fitted depths.
    up : (3,) the world's up axis in the camera frame, or None. Planes within 25 degrees
        of horizontal are dropped then: the scene planes carry floors and the ground
        from the SfM points, more precisely than a quarter-resolution sweep, whose
        slightly tilted ground planes measured a loss of ground recall.

    Returns
    -------
    (P, 4) float64 rows ``(n, c)``, ``n . X_c + c = 0``; (0, 4) when fewer than 200
    pixels were swept.
    """
    ys, xs = np.nonzero(swept > 0)
    if len(ys) < 200:
        return np.zeros((0, 4))
    step = max(1, len(ys) // VIEW_PLANE_POINTS)
    ys, xs = ys[::step], xs[::step]
    z = swept[ys, xs].astype(np.float64)
    X = np.stack([xv[xs] * z, yv[ys] * z, z], 1)
    fitted = scene_planes(X, PLANE_TOL * float(np.median(z)), max_planes=max_planes, min_inliers=100,
                          min_share=min_share, iterations=VIEW_PLANE_ITERATIONS).planes
    if up is not None and len(fitted):
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        fitted = fitted[np.abs(fitted[:, :3] @ up) <= math.cos(math.radians(LEVEL_MAX_TILT_DEG))]
    return fitted.reshape(-1, 4)


def _plane_hypotheses(rows: np.ndarray, pose: np.ndarray, prior: np.ndarray, xv: np.ndarray, yv: np.ndarray,
                      params: MultiViewParams, support=None) -> list:
    """First-round ``(map, margin)`` hypotheses, one per plane: the depth at which each
    pixel's ray meets the plane, where it moves the ``prior`` (h, w) by more than
    ``params.plane_min_change`` and at most ``params.plane_max_change`` (log depth) and
    ``support(z)`` (an (h, w) bool, optional) allows it; a plane that would cover less
    than 1% of the view is left out. ``rows`` (P, 4) planes in the frame that ``pose``
    (3, 4) maps to the camera's."""
    out = []
    valid = prior > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        for z in plane_depths(rows, pose, xv, yv):
            change = np.abs(np.log(z / prior))
            take = valid & (change > params.plane_min_change) & (change <= params.plane_max_change)
            if support is not None:
                take &= support(z)
            if take.mean() >= 0.01:
                out.append((np.where(take, z, 0).astype(np.float32), params.plane_margin))
    return out


def relative_poses(cam_from_world: np.ndarray, sources: list[SourceView]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each source's (R, t) from the view's camera frame: x_source = R x_view + t.

    cam_from_world : (3, 4) the view's pose; the sources' poses in the same world frame.
    """
    T = np.asarray(cam_from_world, dtype=np.float64)
    rel = []
    for s in sources:
        Ts = np.asarray(s.cam_from_world, dtype=np.float64)
        R = Ts[:, :3] @ T[:, :3].T
        rel.append((R, Ts[:, 3] - R @ T[:, 3]))
    return rel


def _distinctness(level: _Level, depth: np.ndarray, params: MultiViewParams) -> np.ndarray:
    """(h, w) float32: the lowest cost of ``depth`` scaled by each of
    ``params.distinct_factors``, less the cost of ``depth`` itself (the last round's
    window), at the level's resolution."""
    level.set_window(params.round_windows[-1])
    h, w = level.h, level.w
    own = np.empty((h, w), np.float32)
    cost = np.empty((h, w), np.float32)
    ncc = np.empty((h, w), np.float32)
    textured = np.empty((h, w), np.bool_)
    level.evaluate(depth, params, own, ncc, textured)
    lowest = np.full((h, w), np.inf, np.float32)
    for f in params.distinct_factors:
        level.evaluate((depth * np.float32(f)).astype(np.float32), params, cost, ncc, textured)
        np.minimum(lowest, cost, out=lowest)
    return (lowest - own).astype(np.float32)


def refine_depth(ref_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                 sources: list[SourceView], params: MultiViewParams = MultiViewParams(),
                 sparse_depth: Optional[np.ndarray] = None, planes: Optional[ScenePlanes] = None) -> MultiViewResult:
    """Photometric refinement of one view's depth against its source views.

    Parameters
    ----------
    ref_rgb : (H, W, 3) uint8 RGB of the undistorted view.
    depth : (H, W) float32 current depth (camera z), 0 = none; it is also the prior.
    sparse_depth : (H, W) the view's SfM depth (0 = none), optional: the depth of the
        nearest SfM point (and of the points a few pixels away) becomes a hypothesis, so
        that thin structures between points of the background can be found.
    planes : :class:`ScenePlanes` (world frame, the poses' units), optional: each plane's
        depth is a hypothesis of the first round, where its point lies within the planes'
        height range (a floor seen between objects, a wall behind them). Its up axis also
        keeps horizontal planes out of the view planes (:func:`view_planes`).
    K : (3, 3) undistorted intrinsics, pixels. cam_from_world : (3, 4) pose.
    sources : the source views (any sizes and intrinsics), poses in the depth's units.
    params : :class:`MultiViewParams`.

    Returns
    -------
    :class:`MultiViewResult`; with no source the input depth comes back unchanged and
    the score is 0.
    """
    t0 = time.perf_counter()
    depth = np.asarray(depth, dtype=np.float32)
    H, W = depth.shape
    if not sources:
        return MultiViewResult(depth.copy(), np.zeros((H, W), np.float32), info={"sources": 0})
    grey = to_grey(ref_rgb)
    T = np.asarray(cam_from_world, dtype=np.float64)
    rel = relative_poses(T, sources)
    timings = {}
    half = _Level(grey, K, sources, rel, params.scale, params.window)
    prior_h = _resize_depth(depth, (half.h, half.w))
    extra = []
    if sparse_depth is not None and np.any(sparse_depth > 0):
        from .priors import nearest_fill

        known = np.isfinite(sparse_depth) & (sparse_depth > 0)
        nearest = _resize_depth(np.where(depth > 0, nearest_fill(sparse_depth, known), 0).astype(np.float32),
                                (half.h, half.w))
        maps = [nearest] + [_shifted(nearest, dy * 3, dx * 3) for dy, dx in _DIRECTIONS[:params.sfm_directions]]
        extra = [(m, params.margin) for m in maps]
    n_view_planes = 0
    if params.sweep_planes:
        t1 = time.perf_counter()
        swept = plane_sweep(grey, depth, K, sources, rel, params)
        if swept is not None:
            swept_h = _resize_depth(swept, (half.h, half.w))
            extra.append((swept_h, params.sweep_margin))
            if params.view_planes:  # fitted here, so the sweep's time includes them
                up_c = None if planes is None or planes.up is None else T[:, :3] @ planes.up
                vp = view_planes(swept_h, half.xv, half.yv, params.view_planes, params.view_plane_share, up_c)
                hyps = _plane_hypotheses(vp, _CAMERA, prior_h, half.xv, half.yv, params)
                extra += hyps
                n_view_planes = len(hyps)
        timings["sweep"] = time.perf_counter() - t1
    n_planes = 0
    if planes is not None and len(planes):
        hyps = _plane_hypotheses(planes.planes, T, prior_h, half.xv, half.yv, params,
                                 support=lambda z: plane_support(planes, z, T, half.xv, half.yv))
        extra += hyps
        n_planes = len(hyps)
    colour_h = _resize(np.asarray(ref_rgb, dtype=np.float32), (half.h, half.w)) if params.thin_random else None
    d_h, ncc_h, textured_h, thin_h = _search(half, prior_h, prior_h, params, extra=extra, colour=colour_h)
    timings["search"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where((prior_h > 0) & (d_h > 0), d_h / prior_h, 0.0).astype(np.float32)
    if params.ratio_median:
        # the thin structures' pixels keep theirs: a pole a few pixels wide is a minority
        # of most 5 x 5 windows
        median = _median_ratio(ratio, params.ratio_median)
        ratio = median if thin_h is None else np.where(thin_h, ratio, median)
    out = np.empty((H, W), np.float32)
    _upsample_ratio(ratio, half.ref, grey, depth, out)
    import cv2

    timings["upsample"] = time.perf_counter() - t1
    if params.full_edge_window or params.full_steps:
        t1 = time.perf_counter()
        full = _Level(grey, K, sources, rel, 1.0, params.full_edge_window or params.full_window)
        cost_f = np.empty((H, W), np.float32)
        ncc_f = np.empty((H, W), np.float32)
        tex_f = np.empty((H, W), np.bool_)
        if params.full_edge_window:
            # full resolution, first: each pixel may take the ratio of any of its 4 nearest
            # half-resolution pixels, whichever the images prefer (depth edges to the pixel,
            # with a small window so that they do not fatten)
            best_cost = np.full((H, W), np.inf, np.float32)
            best_depth = out.copy()
            best_ncc = np.zeros((H, W), np.float32)
            cand = np.empty((H, W), np.float32)
            for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
                _neighbour_ratio(ratio, depth, dy, dx, cand)
                full.evaluate(cand, params, cost_f, ncc_f, tex_f)
                _select(cost_f, ncc_f, cand, depth, params.prior_weight, 1.0 - params.min_ncc, 0.0, best_cost,
                        best_depth, best_ncc)
            out = best_depth
        if params.full_steps:
            # then the same parabola through small scale changes, for precision
            out = _parabola_refine(full, out, params.full_steps, params.full_window, params, ncc_f, tex_f)
        timings["full"] = time.perf_counter() - t1
    score = cv2.resize(np.where(textured_h, ncc_h, 0.0).astype(np.float32), (W, H),
                       interpolation=cv2.INTER_NEAREST)
    score[out <= 0] = 0.0
    distinct = None
    if params.distinct_factors:
        distinct = cv2.resize(_distinctness(half, d_h, params), (W, H), interpolation=cv2.INTER_NEAREST)
    timings["total"] = time.perf_counter() - t0
    return MultiViewResult(out, score, timings=timings,
                           info={"sources": len(sources), "textured_share": float(textured_h.mean()),
                                 "planes": n_planes, "view_planes": n_view_planes}, distinct=distinct)

