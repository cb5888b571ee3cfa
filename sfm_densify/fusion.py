"""TSDF fusion of per-view metric depth with Open3D's tensor VoxelBlockGrid.

Units: every length here (voxel size, truncation, depth_max) is in the depth
maps' units: SfM units, or metres when the pipeline runs with a scale. COLMAP's
units are arbitrary, so the defaults come from the scene's SfM depth statistics
(:func:`fusion_params_from_stats`), never from Open3D's metric defaults.

Frames: ``cam_from_world`` (3, 4) maps world to camera (COLMAP convention);
intrinsics ``K`` follow COLMAP's pixel convention (centre of the top-left pixel at
(0.5, 0.5)) and are shifted by half a pixel for Open3D, whose pixel centres are
at integers.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import shutil
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

import numba as nb

from .config import FusionConfig
from .errors import DensifyError
from .mcubes import extract_block_mesh
from .parallel import JobFailed, run_ordered, thread_plan

logger = logging.getLogger(__name__)


@dataclass
class FusionParams:
    """TSDF settings, lengths in scene units.

    Attributes
    ----------
    voxel_size : edge of one voxel.
    trunc_voxels : truncation distance in voxels (SDF truncation = trunc_voxels * voxel_size).
    depth_max : depths beyond this are not integrated.
    weight_threshold : a surface is extracted where the accumulated weight (the number
        of views that saw it, each adding 1) is strictly above this.
    block_resolution : voxels per block edge.
    """

    voxel_size: float
    trunc_voxels: float = 4.0
    depth_max: float = 1e9
    weight_threshold: float = FusionConfig().weight_threshold
    block_resolution: int = 16

    def __post_init__(self) -> None:
        for name in ("voxel_size", "trunc_voxels", "depth_max"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"fusion {name} must be a positive number, got {v}")
            setattr(self, name, float(v))


def fusion_params_from_stats(
    stats: dict, *, scale: float = 1.0, voxel_size: Optional[float] = None,
    depth_max: Optional[float] = None, weight_threshold: float = FusionConfig().weight_threshold,
    pixels_per_voxel: float = 2.0,
    max_voxels_per_axis: Optional[int] = None,
) -> FusionParams:
    """Choose TSDF settings from the SfM depth statistics.

    The default voxel is the footprint of ``pixels_per_voxel`` pixels at the median
    observation depth (median_depth / median_focal * pixels_per_voxel), whatever the
    scene's extent (large scenes are fused in tiles); ``max_voxels_per_axis`` enlarges it
    where the point extent would need more voxels than that.

    Parameters
    ----------
    stats : from :func:`sfm_densify.scene.scene_depth_statistics` (SfM units).
    scale : output units per SfM unit (metres per SfM unit, or 1).
    voxel_size, depth_max : overrides, in output units.
    """
    if voxel_size is None:
        voxel_size = stats["median_depth"] / stats["median_focal"] * pixels_per_voxel
        if max_voxels_per_axis:
            voxel_size = max(voxel_size, stats["extent"] / max_voxels_per_axis)
        voxel_size *= scale
    if depth_max is None:
        depth_max = stats["p98_depth"] * 1.5 * scale
    return FusionParams(voxel_size=float(voxel_size), depth_max=float(depth_max),
                        weight_threshold=float(weight_threshold))


def fusion_params_from_depths(
    depth_maps: list[tuple[np.ndarray, np.ndarray]], *, voxel_size: Optional[float] = None,
    depth_max: Optional[float] = None, weight_threshold: float = FusionConfig().weight_threshold,
    samples_per_view: int = 2000,
) -> FusionParams:
    """Choose TSDF settings from depth maps alone (for folders without SfM statistics).

    The same rule as :func:`fusion_params_from_stats`, with the statistics taken from
    the depth maps: the median and 98th percentile of their valid depths (a regular
    subsample of ``samples_per_view`` pixels per view), the median focal length of their
    intrinsics; the extent is not known, so no cap on voxels per axis applies.

    Parameters
    ----------
    depth_maps : list of ``(K (3, 3), depth (H, W))``, depth in output units, 0 = none.
    """
    zs, focals = [], []
    for K, d in depth_maps:
        v = d[np.isfinite(d) & (d > 0)]
        if v.size:
            step = max(1, v.size // samples_per_view)
            zs.append(v[::step].astype(np.float64))
        focals.append(0.5 * (K[0, 0] + K[1, 1]))
    if not zs:
        raise ValueError("no depth map has a valid depth")
    z = np.concatenate(zs)
    stats = {"median_depth": float(np.median(z)), "p98_depth": float(np.percentile(z, 98)),
             "median_focal": float(np.median(focals)), "extent": 0.0}
    return fusion_params_from_stats(stats, voxel_size=voxel_size, depth_max=depth_max,
                                    weight_threshold=weight_threshold)


@nb.njit(cache=True, nogil=True)
def _position_keys(v, lo, scale):
    """(V,) int64: the position quantised to ``scale`` per unit from ``lo``, clipped to
    21 bits per axis, x then y then z."""
    top = (1 << 21) - 1
    key = np.empty(v.shape[0], np.int64)
    for n in range(v.shape[0]):
        qx = min(np.int64((v[n, 0] - lo[0]) * scale), top)
        qy = min(np.int64((v[n, 1] - lo[1]) * scale), top)
        qz = min(np.int64((v[n, 2] - lo[2]) * scale), top)
        key[n] = (qx << 42) | (qy << 21) | qz
    return key


@nb.njit(cache=True, nogil=True)
def _merge_sorted(v, c, order):
    """Vertices and colours in ``order`` with equal neighbours merged: (merged v, merged
    c, rank: each input vertex's index in the merged arrays)."""
    n = order.shape[0]
    rank = np.empty(n, np.int64)
    vo = np.empty((n, 3), v.dtype)
    co = np.empty((n, c.shape[1]), c.dtype)
    m = -1
    for i in range(n):
        o = order[i]
        same = i > 0
        if same:
            p = order[i - 1]
            for d in range(3):
                if v[o, d] != v[p, d]:
                    same = False
            for d in range(c.shape[1]):
                if c[o, d] != c[p, d]:
                    same = False
        if not same:
            m += 1
            for d in range(3):
                vo[m, d] = v[o, d]
            for d in range(c.shape[1]):
                co[m, d] = c[o, d]
        rank[o] = m
    return vo[:m + 1], co[:m + 1], rank


def _position_colour_order(v: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(V,) a fixed order of the vertices that depends only on their values: by one int64
    key per vertex (the position quantised to 2^-21 of the bounding box's longest side,
    x then y then z), and, among the few that share a key, by exact position, then
    colour. Equal vertices end up next to each other. One argsort of the key instead of
    a lexsort of three float columns (2.8 M vertices: 1.1 s instead of 11 s)."""
    if not len(v):
        return np.zeros(0, np.int64)
    v = np.ascontiguousarray(v, dtype=np.float64)
    lo = v.min(axis=0)
    extent = float((v.max(axis=0) - lo).max())
    scale = (1 << 21) / extent if extent > 0 else 0.0
    key = _position_keys(v, lo, scale)
    order = np.argsort(key)
    ks = key[order]
    tie = ks[1:] == ks[:-1]
    if not tie.any():
        return order
    starts = np.flatnonzero(np.r_[True, ~tie])
    ends = np.r_[starts[1:], len(order)]
    long = ends - starts > 1
    for a, b in zip(starts[long], ends[long]):
        run = order[a:b]
        order[a:b] = run[np.lexsort(np.concatenate([v[run], c[run]], axis=1).T[::-1])]
    return order


@nb.njit(cache=True, nogil=True)
def _sort_triangles(t, n_vertices):
    """(F, 3) rows of ``t`` in lexicographic order (as ``t[np.lexsort(t.T[::-1])]``):
    a counting sort by the first corner, then an insertion sort of each bucket (a few
    triangles start at each vertex) by the other two. 4.3 M triangles: 1 s instead of
    4 s for the lexsort."""
    start = np.zeros(n_vertices + 1, np.int64)
    for f in range(t.shape[0]):
        start[t[f, 0] + 1] += 1
    for k in range(n_vertices):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    out = np.empty_like(t)
    for f in range(t.shape[0]):
        p = fill[t[f, 0]]
        fill[t[f, 0]] += 1
        out[p, 0], out[p, 1], out[p, 2] = t[f, 0], t[f, 1], t[f, 2]
    for k in range(n_vertices):
        a, b = start[k], start[k + 1]
        for i in range(a + 1, b):
            x1, x2 = out[i, 1], out[i, 2]
            j = i - 1
            while j >= a and (out[j, 1] > x1 or (out[j, 1] == x1 and out[j, 2] > x2)):
                out[j + 1, 1], out[j + 1, 2] = out[j, 1], out[j, 2]
                j -= 1
            out[j + 1, 1], out[j + 1, 2] = x1, x2
    return out


@nb.njit(cache=True, nogil=True)
def _normal_sums(v, t, out):
    for f in range(t.shape[0]):
        a, b, c = t[f, 0], t[f, 1], t[f, 2]
        e1x, e1y, e1z = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        e2x, e2y, e2z = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        for k in (a, b, c):
            out[k, 0] += nx
            out[k, 1] += ny
            out[k, 2] += nz
    for k in range(out.shape[0]):
        n = math.sqrt(out[k, 0] * out[k, 0] + out[k, 1] * out[k, 1] + out[k, 2] * out[k, 2])
        if n > 0:
            out[k, 0] /= n
            out[k, 1] /= n
            out[k, 2] /= n
        else:
            out[k, 0] = out[k, 1] = out[k, 2] = 0.0


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the area-weighted sum of the normals of the triangles at
    each vertex, normalised (Open3D's rule), summed in triangle order so that the result
    does not depend on thread counts (Open3D's own differs between 1 and 2 threads)."""
    v = np.ascontiguousarray(vertices, np.float64)
    t = np.ascontiguousarray(triangles, np.int64).reshape(-1, 3)
    out = np.zeros_like(v)
    if len(t):
        _normal_sums(v, t, out)
    return out


def set_vertex_normals(mesh) -> None:
    """Give a legacy mesh the :func:`vertex_normals` of its triangles (in place)."""
    import open3d as o3d

    mesh.vertex_normals = o3d.utility.Vector3dVector(vertex_normals(np.asarray(mesh.vertices),
                                                                    np.asarray(mesh.triangles)))


@dataclass
class MeshArrays:
    """A triangle mesh as arrays (fusion frame, scene units).

    Attributes
    ----------
    vertices : (V, 3) float64.
    colors : (V, 3) float64 RGB in [0, 1], or None.
    triangles : (F, 3) int64 vertex indices.
    normals : (V, 3) float64 unit vertex normals, or None.
    """

    vertices: np.ndarray
    colors: Optional[np.ndarray]
    triangles: np.ndarray
    normals: Optional[np.ndarray] = None

    def to_legacy(self):
        """The legacy ``open3d.geometry.TriangleMesh``."""
        import open3d as o3d

        out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                        o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        if self.colors is not None:
            out.vertex_colors = o3d.utility.Vector3dVector(self.colors)
        if self.normals is not None:
            out.vertex_normals = o3d.utility.Vector3dVector(self.normals)
        return out


@nb.njit(cache=True, nogil=True)
def _renumber_triangles(rank, t):
    """Triangles with their vertices renumbered by ``rank`` and rotated to start at their
    smallest index (orientation kept); those that renumbering made degenerate (two
    corners one vertex) are dropped."""
    out = np.empty_like(t)
    n = 0
    for f in range(t.shape[0]):
        a, b, c = rank[t[f, 0]], rank[t[f, 1]], rank[t[f, 2]]
        if a == b or b == c or a == c:
            continue
        if b < a and b <= c:
            a, b, c = b, c, a
        elif c < a and c < b:
            a, b, c = c, a, b
        out[n, 0], out[n, 1], out[n, 2] = a, b, c
        n += 1
    return out[:n]


def canonical_arrays(v: np.ndarray, c: Optional[np.ndarray], t: np.ndarray):
    """``(v, c, t)`` with the vertices in a fixed order of position and colour
    (:func:`_position_colour_order`), vertices of equal
    position and colour merged into one, and the triangles rotated to start at their
    smallest index (orientation kept), sorted, those that merging made degenerate
    dropped.

    Marching cubes emits a few vertices twice (about 1 in 100,000, at block borders);
    two equal vertices would be ordered by Open3D's own order, which varies with its
    threads, so they are merged.
    """
    v = np.ascontiguousarray(v, dtype=np.float64).reshape(-1, 3)
    cc = np.ascontiguousarray(c, dtype=np.float64) if c is not None else np.zeros((len(v), 0))
    order = _position_colour_order(v, cc)
    v_out, c_out, rank = _merge_sorted(v, cc, order)
    c_out = c_out if c is not None else None
    if not len(t):
        return v_out, c_out, np.zeros((0, 3), np.int64)
    t = _renumber_triangles(rank, np.ascontiguousarray(t, dtype=np.int64))
    return v_out, c_out, _sort_triangles(t, len(v_out))


def canonical_mesh(mesh):
    """The same mesh with vertices and triangles in a fixed order.

    Open3D's parallel marching cubes emits vertices in an order that varies from run
    to run; sorting them (by position, then colour) and the triangles makes the
    output files identical for identical input.
    """
    v = np.asarray(mesh.vertices)
    c = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    v, c, t = canonical_arrays(v, c, np.asarray(mesh.triangles).reshape(-1, 3))
    return MeshArrays(v, c, t).to_legacy()


#: camera centres farther than this from the world origin (output units) make fusion
#: work in a shifted frame (:func:`fusion_origin`)
FAR_FROM_ORIGIN = 1.0e4


def fusion_origin(centers) -> np.ndarray:
    """(3,) float64 origin for fusion: zero for ordinary scenes; for camera centres beyond
    :data:`FAR_FROM_ORIGIN`, their mean rounded to whole units (georeferenced models)."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if not len(c) or np.abs(c).max() < FAR_FROM_ORIGIN:
        return np.zeros(3)
    return np.round(c.mean(axis=0))


def shift_pose(cam_from_world: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The (3, 4) pose in the world frame moved by ``-origin`` (X' = X - origin)."""
    T = np.array(cam_from_world, dtype=np.float64)
    T[:, 3] = T[:, 3] + T[:, :3] @ np.asarray(origin, dtype=np.float64)
    return T


def shift_geometry(point_cloud, mesh, origin: np.ndarray) -> None:
    """Add ``origin`` back to a legacy point cloud's and mesh's vertices (float64, in place)."""
    import open3d as o3d

    o = np.asarray(origin, dtype=np.float64)
    point_cloud.points = o3d.utility.Vector3dVector(np.asarray(point_cloud.points) + o)
    if mesh is not None and len(mesh.vertices):
        mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) + o)


def clean_mesh(mesh, *, decimate_faces: Optional[int] = None, clean: bool = False,
               min_component_share: float = 0.01, smooth_iterations: int = 0):
    """Post-process a legacy Open3D triangle mesh; returns (mesh, counts).

    Parameters
    ----------
    mesh : legacy ``TriangleMesh`` (output units).
    decimate_faces : quadric decimation to at most this many triangles (None: keep).
    clean : remove degenerate and duplicated triangles, duplicated and unreferenced
        vertices, and connected components with fewer than ``min_component_share`` of
        the triangles.
    smooth_iterations : Taubin smoothing iterations (0: none; keeps the volume, unlike
        Laplacian smoothing).

    Returns
    -------
    The mesh in :func:`canonical_mesh` order, and a dict of triangle counts before and
    after each step.
    """
    counts = {"triangles_in": len(mesh.triangles)}
    if clean and len(mesh.triangles):
        mesh.remove_degenerate_triangles()
        mesh.remove_duplicated_triangles()
        mesh.remove_duplicated_vertices()
        labels, sizes, _ = mesh.cluster_connected_triangles()
        labels, sizes = np.asarray(labels), np.asarray(sizes)
        small = sizes < min_component_share * max(len(labels), 1)
        mesh.remove_triangles_by_mask(small[labels])
        mesh.remove_unreferenced_vertices()
        counts["components_removed"] = int(small.sum())
        counts["triangles_after_clean"] = len(mesh.triangles)
    if decimate_faces is not None and len(mesh.triangles) > decimate_faces:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(decimate_faces))
        if clean:
            mesh.remove_degenerate_triangles()
            mesh.remove_unreferenced_vertices()
        counts["triangles_after_decimation"] = len(mesh.triangles)
    if smooth_iterations > 0 and len(mesh.triangles):
        mesh = mesh.filter_smooth_taubin(number_of_iterations=int(smooth_iterations))
    mesh = canonical_mesh(mesh)
    counts["triangles_out"] = len(mesh.triangles)
    return mesh, counts


def _device(device: str):
    import open3d.core as o3c

    if device == "auto":
        device = "cuda" if o3c.cuda.is_available() else "cpu"
    return o3c.Device("CUDA:0" if device == "cuda" else "CPU:0")


def _finite_depth(depth: np.ndarray) -> np.ndarray:
    """``depth`` as contiguous float32 with NaN and +inf set to 0 (no value); an array that
    already is one is returned as it is (a tile's views are integrated many times)."""
    d = np.asarray(depth)
    if d.dtype == np.float32 and d.flags.c_contiguous and np.isfinite(d).all():
        return d
    return np.ascontiguousarray(np.nan_to_num(d, nan=0.0, posinf=0.0), dtype=np.float32)


class TSDFFusion:
    """Accumulates depth maps into a TSDF; extracts a point cloud and a mesh.

    Parameters
    ----------
    params : :class:`FusionParams` (scene units).
    device : "cpu", "cuda" or "auto" (CUDA when Open3D has it).
    """

    def __init__(self, params: FusionParams, device: str = "auto", block_count: int = 20000):
        import open3d as o3d
        import open3d.core as o3c

        self.params = params
        self.device = _device(device)
        # Open3D allocates every block up front (32 KiB each at 16^3 voxels), and a grid
        # that fills up rehashes slowly: callers that know the block count pass it. No
        # colour channel: colours are sampled from the views afterwards (vertex_colours),
        # which cut integration by a third (measured: 61 -> 42 ms per 640x480 view)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)),
            voxel_size=params.voxel_size,
            block_resolution=params.block_resolution,
            block_count=int(block_count),
            device=self.device,
        )
        self.capacity = int(block_count)
        self.n_integrated = 0

    def clear(self) -> bool:
        """Empty the grid for another tile, keeping its memory: a new grid costs about
        20 ms per 1,000 blocks (Open3D allocates and zeroes them), zeroing the blocks
        that were used costs a few. Returns False where this is not possible (a CUDA
        grid, whose buffers numpy cannot reach); the caller then makes a new grid."""
        if self.device.get_type() != self.device.DeviceType.CPU:
            return False
        import open3d.core as o3c

        hashmap = self.grid.hashmap()
        if hashmap.size():
            used = hashmap.active_buf_indices().numpy().astype(np.int64)
            for k in range(2):  # tsdf, weight: a reused block starts from zero
                hashmap.value_tensor(k).numpy()[used] = 0
            hashmap.erase(o3c.Tensor(hashmap.key_tensor().numpy()[used]))
        self.n_integrated = 0
        return True

    def _frame(self, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray):
        import open3d as o3d
        import open3d.core as o3c

        Ko = np.asarray(K, dtype=np.float64).copy()
        Ko[0, 2] -= 0.5
        Ko[1, 2] -= 0.5
        ext = np.eye(4)
        ext[:3, :] = cam_from_world
        return (o3d.t.geometry.Image(o3c.Tensor(depth).to(self.device)), o3c.Tensor(Ko, o3c.float64),
                o3c.Tensor(ext, o3c.float64))

    def block_coordinates(self, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
        """(N, 3) int32 coordinates of the TSDF blocks a depth map touches (within the
        truncation band); empty when it touches none. Nothing is allocated."""
        depth = _finite_depth(depth)
        if not np.any((depth > 0) & (depth < self.params.depth_max)):
            return np.zeros((0, 3), np.int32)
        d_img, intr, extr = self._frame(depth, K, cam_from_world)
        p = self.params
        try:
            blocks = self.grid.compute_unique_block_coordinates(d_img, intr, extr, 1.0, p.depth_max, p.trunc_voxels)
        except RuntimeError as exc:
            # Open3D samples the depth sparsely when it looks for blocks: a map with only a
            # few scattered pixels can touch none, and Open3D aborts the frame
            if "No block is touched" not in str(exc):
                raise
            return np.zeros((0, 3), np.int32)
        return blocks.cpu().numpy().astype(np.int32).reshape(-1, 3)

    def integrate(self, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                  blocks: Optional[np.ndarray] = None) -> None:
        """Fuse one view's depth.

        Parameters
        ----------
        depth : (H, W) float32 camera z in scene units, 0 = no value.
        K : (3, 3) pinhole intrinsics, COLMAP pixel convention.
        cam_from_world : (3, 4) world-to-camera pose, scene units.
        blocks : (N, 3) int32 block coordinates to update (a subset of what
            :meth:`block_coordinates` gives, for a spatial tile); None: all it touches.
        """
        import open3d.core as o3c

        depth = _finite_depth(depth)
        if blocks is None:
            blocks = self.block_coordinates(depth, K, cam_from_world)
            if not len(blocks):
                logger.info("a depth map with %d pixels touched no TSDF block: nothing to integrate",
                            int(np.count_nonzero(depth)))
        if not len(blocks):
            return  # Open3D aborts on a frame that touches no block
        d_img, intr, extr = self._frame(depth, K, cam_from_world)
        coords = o3c.Tensor(np.ascontiguousarray(blocks, dtype=np.int32)).to(self.device)
        p = self.params
        self.grid.integrate(coords, d_img, intr, extr, 1.0, p.depth_max, p.trunc_voxels)
        self.n_integrated += 1

    def mesh_arrays(self, weight_threshold: Optional[float] = None,
                    colorize: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> MeshArrays:
        """Marching-cubes surface as :class:`MeshArrays` in canonical order (see
        :func:`canonical_mesh`), with vertex normals, and colours where ``colorize`` is
        given: ``colorize((V, 3) vertices)`` returns their (V, 3) RGB in [0, 1] (e.g.
        :func:`vertex_colours`)."""
        wt = self.params.weight_threshold if weight_threshold is None else weight_threshold
        v, t = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        if self.n_integrated and self.device.get_type() == self.device.DeviceType.CPU:
            # marching cubes in numba over the grid's own arrays: Open3D's vertices, 5-7x
            # faster than its CPU kernel (bench/bench_mcubes.py)
            hashmap = self.grid.hashmap()
            rows = hashmap.active_buf_indices().numpy().astype(np.int64)
            v32, t = extract_block_mesh(hashmap.key_tensor().numpy()[rows], hashmap.value_tensor(0).numpy()[..., 0],
                                        hashmap.value_tensor(1).numpy()[..., 0], self.params.voxel_size, wt, rows)
            v = v32.astype(np.float64)
        elif self.n_integrated:  # Open3D aborts on an empty grid
            try:
                tm = self.grid.extract_triangle_mesh(weight_threshold=wt).cpu()
                v = tm.vertex.positions.numpy().astype(np.float64)
                t = tm.triangle.indices.numpy().astype(np.int64).reshape(-1, 3)
            except RuntimeError as exc:
                # Open3D 0.20 fails on a grid without colours whose surface is empty (it
                # sets an empty colour tensor): that is an empty mesh
                if "SetVertexColors" not in str(exc):
                    raise
        if not len(v):
            logger.info("no surface has a TSDF weight above %.3g: the mesh (of this grid or tile) is empty", wt)
        c = colorize(v) if colorize is not None and len(v) else None
        v, c, t = canonical_arrays(v, c, t)
        return MeshArrays(v, c, t, vertex_normals(v, t))

    def mesh(self, weight_threshold: Optional[float] = None,
             colorize: Optional[Callable[[np.ndarray], np.ndarray]] = None):
        """:meth:`mesh_arrays` as a legacy ``open3d.geometry.TriangleMesh``."""
        return self.mesh_arrays(weight_threshold, colorize).to_legacy()

    def point_cloud(self, weight_threshold: Optional[float] = None, mesh=None):
        """Surface points (legacy ``open3d.geometry.PointCloud``) with normals (and the
        colours of ``mesh``, where given).

        The points are the TSDF's zero crossings, taken as the marching-cubes
        vertices: ``VoxelBlockGrid.extract_point_cloud`` returns no point on the CPU
        in Open3D 0.20 (seen here), and the vertices are the same crossings.
        """
        return point_cloud_of(self.mesh(weight_threshold) if mesh is None else mesh)


@nb.njit(parallel=True, cache=True, nogil=True)
def _accumulate_colours(V, sel, member, depth, color, K, R, t, trunc, sums, counts, best_err, best_col):
    """Adds one view's colour to the vertices it may colour (``member[sel[n]]``, ``sel[n]``
    >= 0) and sees: a vertex (fusion frame) is seen when
    it projects into the image in front of the camera and the depth at its pixel is
    within ``trunc`` of its own z; the colour is sampled bilinearly (pixel centres at
    +0.5, COLMAP's convention). Vertices outside that band keep the sample of the view
    whose depth came closest (``best_*``), the fallback of a vertex no view sees. Each
    vertex is its own (the views are added in order): the result does not depend on the
    thread count."""
    H, W = depth.shape
    for n in nb.prange(V.shape[0]):
        if sel[n] < 0 or not member[sel[n]]:
            continue
        x = R[0, 0] * V[n, 0] + R[0, 1] * V[n, 1] + R[0, 2] * V[n, 2] + t[0]
        y = R[1, 0] * V[n, 0] + R[1, 1] * V[n, 1] + R[1, 2] * V[n, 2] + t[1]
        z = R[2, 0] * V[n, 0] + R[2, 1] * V[n, 1] + R[2, 2] * V[n, 2] + t[2]
        if z <= 0.0:
            continue
        u = (K[0, 0] * x + K[0, 1] * y) / z + K[0, 2]
        v = K[1, 1] * y / z + K[1, 2]
        if not (u >= 0.0 and v >= 0.0 and u < W and v < H):
            continue
        d = depth[int(v), int(u)]
        if d <= 0.0:
            continue
        err = abs(d - z)
        if err > trunc and err >= best_err[n]:
            continue
        su = min(max(u - 0.5, 0.0), W - 1.0)
        sv = min(max(v - 0.5, 0.0), H - 1.0)
        j0 = min(int(su), W - 2) if W > 1 else 0
        i0 = min(int(sv), H - 2) if H > 1 else 0
        j1 = min(j0 + 1, W - 1)
        i1 = min(i0 + 1, H - 1)
        a = su - j0
        b = sv - i0
        for k in range(3):
            c = ((1 - a) * (1 - b) * color[i0, j0, k] + a * (1 - b) * color[i0, j1, k]
                 + (1 - a) * b * color[i1, j0, k] + a * b * color[i1, j1, k]) / 255.0
            if err <= trunc:
                sums[n, k] += c
            else:
                best_col[n, k] = c
        if err <= trunc:
            counts[n] += 1
        else:
            best_err[n] = err


def vertex_colours(vertices: np.ndarray, views, trunc: float,
                   masks: Optional[Callable[[int], np.ndarray]] = None) -> np.ndarray:
    """Colours of surface points, sampled from the views that see them.

    Parameters
    ----------
    vertices : (V, 3) float points, the frame of the poses (fusion frame).
    views : iterable of ``(depth (H, W) float32 camera z, colour (H, W, 3) uint8 RGB or
        None, K (3, 3), cam_from_world (3, 4))``, in a fixed order.
    trunc : a view sees a point when the depth at its pixel is within this distance of
        the point's own z (scene units; the TSDF truncation distance).
    masks : ``masks(k) -> (V,) bool``, the points view k may colour (default all).

    Returns
    -------
    (V, 3) float64 RGB in [0, 1]: the mean of the bilinear samples of the views that see
    each point; where none does, the sample of the view whose depth came closest; 0.5
    where no view has the point in its image.
    """
    V = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    if masks is None:
        sel, every = np.zeros(len(V), np.int64), np.ones(1, bool)
        return _colour_views(V, ((d, c, K, T, every) for d, c, K, T in views), trunc, sel)
    sel = np.arange(len(V), dtype=np.int64)
    return _colour_views(V, ((d, c, K, T, np.asarray(masks(k), bool)) for k, (d, c, K, T) in enumerate(views)),
                         trunc, sel)


def _colour_views(V: np.ndarray, views, trunc: float, sel: np.ndarray) -> np.ndarray:
    """:func:`vertex_colours` with view k colouring vertex n where ``member_k[sel[n]]``
    (``sel[n]`` >= 0); ``views`` yields ``(depth, colour, K, T, member_k)``."""
    sums = np.zeros((len(V), 3))
    counts = np.zeros(len(V))
    best_err = np.full(len(V), np.inf)
    best_col = np.full((len(V), 3), 0.5)
    for depth, colour, K, T, member in views:
        if colour is None:
            continue
        T = np.asarray(T, dtype=np.float64)
        _accumulate_colours(V, sel, member, np.ascontiguousarray(depth, dtype=np.float32),
                            np.ascontiguousarray(colour), np.asarray(K, dtype=np.float64),
                            np.ascontiguousarray(T[:, :3]), np.ascontiguousarray(T[:, 3]), float(trunc),
                            sums, counts, best_err, best_col)
    seen = counts > 0
    out = best_col
    out[seen] = sums[seen] / counts[seen, None]
    return out


def point_cloud_of(mesh):
    """The vertices of a legacy mesh as a legacy point cloud, with colours and normals."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(mesh.vertices)
    if mesh.has_vertex_colors():
        pcd.colors = mesh.vertex_colors
    if mesh.has_vertex_normals():
        pcd.normals = mesh.vertex_normals
    return pcd


@nb.njit(parallel=True, cache=True, nogil=True)
def _check_against(depth, K, T, dj, Kj, Tj, rel_tol, free_tol, support, violation, checked):
    """Compare every pixel's depth with one neighbour's depth map (accumulates counts)."""
    H, W = depth.shape
    Hj, Wj = dj.shape
    # neighbour-from-view transform: x_j = A x_cam + b
    A = np.ascontiguousarray(Tj[:, :3]) @ np.ascontiguousarray(T[:, :3].T)
    b = Tj[:, 3] - A @ np.ascontiguousarray(T[:, 3])
    for i in nb.prange(H):
        for j in range(W):
            d = depth[i, j]
            if not (d > 0.0):
                continue
            x = (j + 0.5 - K[0, 2]) / K[0, 0] * d
            y = (i + 0.5 - K[1, 2]) / K[1, 1] * d
            X0 = A[0, 0] * x + A[0, 1] * y + A[0, 2] * d + b[0]
            X1 = A[1, 0] * x + A[1, 1] * y + A[1, 2] * d + b[1]
            z = A[2, 0] * x + A[2, 1] * y + A[2, 2] * d + b[2]
            if not (z > 0.0):
                continue
            u = np.floor(Kj[0, 0] * X0 / z + Kj[0, 2])
            v = np.floor(Kj[1, 1] * X1 / z + Kj[1, 2])
            if u < 0 or v < 0 or u >= Wj or v >= Hj:
                continue
            dn = dj[int(v), int(u)]
            if not (dn > 0.0):
                continue
            checked[i, j] += 1
            if abs(z - dn) <= rel_tol * dn:
                support[i, j] += 1
            elif z < dn * (1.0 - free_tol):
                violation[i, j] += 1


def geometric_consistency(
    depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
    neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray]], rel_tol: float = 0.02,
    free_tol: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How the neighbouring views' depth maps agree with each pixel's depth.

    A pixel's 3D point is projected into each neighbour and compared with the
    neighbour's own depth at that pixel:

    * **support**: the depths agree within ``rel_tol`` (relative);
    * **violation**: the point lies in front of what the neighbour sees by more than
      ``free_tol``: the neighbour looks through it, so one of the two depths is wrong
      (smeared interpolation across a depth edge floats points in mid-air);
    * a point behind the neighbour's surface is occluded there: no evidence either way;
    * **checked**: the neighbours that have a depth where the point projects.

    Parameters
    ----------
    depth : (H, W) float32 camera z of the view, scene units, 0 = none.
    K, cam_from_world : the view's (3, 3) intrinsics and (3, 4) pose.
    neighbours : list of (depth_j (H_j, W_j), K_j, cam_from_world_j), same units.

    Returns
    -------
    support, violation, checked : (H, W) uint8 counts (0 where the view has no depth).
    """
    shape = depth.shape
    support = np.zeros(shape, np.uint8)
    violation = np.zeros(shape, np.uint8)
    checked = np.zeros(shape, np.uint8)
    d = np.ascontiguousarray(depth, dtype=np.float32)
    Kf, Tf = np.asarray(K, np.float64), np.asarray(cam_from_world, np.float64)
    for d_j, K_j, T_j in neighbours:
        _check_against(d, Kf, Tf, np.ascontiguousarray(d_j, dtype=np.float32), np.asarray(K_j, np.float64),
                       np.asarray(T_j, np.float64), float(rel_tol), float(free_tol), support, violation, checked)
    return support, violation, checked


def consistency_support(
    depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
    neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray]], rel_tol: float = 0.01,
) -> np.ndarray:
    """(H, W) uint8: how many neighbouring views agree with each pixel's depth within
    ``rel_tol`` (the support count of :func:`geometric_consistency`)."""
    return geometric_consistency(depth, K, cam_from_world, neighbours, rel_tol=rel_tol)[0]


@dataclass
class FusionView:
    """One view as fusion sees it.

    Attributes
    ----------
    name : image name.
    K : (3, 3) undistorted intrinsics, pixels.
    cam_from_world : (3, 4) pose, output units.
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray


@nb.njit(parallel=True, cache=True, nogil=True)
def _best_angle(depth, K, T, centers, out):
    """Per pixel: the largest angle (degrees) at its 3D point between the rays to this
    view's centre and to any of ``centers`` (N, 3) (world frame)."""
    H, W = depth.shape
    R = np.ascontiguousarray(T[:, :3])
    t = np.ascontiguousarray(T[:, 3])
    C = -(np.ascontiguousarray(R.T) @ t)
    for i in nb.prange(H):
        for j in range(W):
            d = depth[i, j]
            out[i, j] = 0.0
            if not (d > 0.0):
                continue
            xc = (j + 0.5 - K[0, 2]) / K[0, 0] * d - t[0]
            yc = (i + 0.5 - K[1, 2]) / K[1, 1] * d - t[1]
            zc = d - t[2]
            X0 = R[0, 0] * xc + R[1, 0] * yc + R[2, 0] * zc
            X1 = R[0, 1] * xc + R[1, 1] * yc + R[2, 1] * zc
            X2 = R[0, 2] * xc + R[1, 2] * yc + R[2, 2] * zc
            a0, a1, a2 = C[0] - X0, C[1] - X1, C[2] - X2
            na = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            # the largest angle is the arccos of the smallest cosine: one arccos per pixel
            lowest = 2.0
            for k in range(centers.shape[0]):
                b0, b1, b2 = centers[k, 0] - X0, centers[k, 1] - X1, centers[k, 2] - X2
                nb_ = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
                c = (a0 * b0 + a1 * b1 + a2 * b2) / max(na * nb_, 1e-30)
                c = min(1.0, max(-1.0, c))
                if c < lowest:
                    lowest = c
            out[i, j] = np.degrees(np.arccos(lowest)) if lowest <= 1.0 else 0.0


def triangulation_angle(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                        centers: np.ndarray) -> np.ndarray:
    """(H, W) float32: the best triangulation angle (degrees) that any of the camera
    ``centers`` (N, 3), world frame, offers for each pixel's 3D point (0 without depth).
    A depth seen under less than a degree or two from every other view is poorly
    constrained (far surfaces under forward motion, surfaces at the focus of expansion)."""
    out = np.zeros(depth.shape, np.float32)
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if len(c):
        _best_angle(np.ascontiguousarray(depth, dtype=np.float32), np.asarray(K, np.float64),
                    np.asarray(cam_from_world, np.float64), c, out)
    return out


@dataclass(frozen=True)
class FilterRule:
    """Which pixels of a view are fused (see :func:`fuse_views`).

    Attributes
    ----------
    min_support : at least this many neighbours must agree (0: no such requirement).
    consistency_tol : relative depth difference under which a neighbour agrees.
    visibility : drop a pixel when more neighbours see through it than agree with it.
    free_space_tol : how far in front of a neighbour's surface a point must lie to count
        as seen through (relative depth).
    min_triangulation_deg : drop a pixel when no covisible view sees its point under at
        least this angle (0: off).
    single_view_twice : pixels that no checking neighbour agrees with and none sees
        through (occluded there, or outside its image), with a photometric score of at least
        ``single_view_score``, are integrated twice, so that a surface that only this view's
        depth map holds survives a weight threshold of 1.
    ground_fill : pixels filtered because neighbours see through them, with a score under
        ``ground_fill_score``, get the ground's depth along their ray instead
        (:func:`ground_fill`; needs a :class:`GroundPlane` and the scores).
    """

    min_support: int = 0
    consistency_tol: float = 0.02
    visibility: bool = False
    free_space_tol: float = 0.05
    min_triangulation_deg: float = 0.0
    single_view_twice: bool = False
    single_view_score: float = 0.5
    ground_fill: bool = False
    ground_fill_score: float = 0.5


@dataclass
class ViewCheck:
    """One view's fusion account: the depth to fuse, the confidence map, counts, the
    depth to integrate a second time (single-view rule) or None, and the ground depth to
    integrate twice in place of filtered pixels (ground fill) or None."""

    depth: np.ndarray
    confidence: np.ndarray
    stats: dict
    twice: Optional[np.ndarray] = None
    fill: Optional[np.ndarray] = None


#: ground fill: a filtered pixel's depth must lie this much (relative) in front of the
#: ground plane along its ray (a surface floating above the ground, not the ground)
GROUND_FILL_GAP = 0.05
#: ground fill: the depth map's surface at the pixel must face up at least this much
#: (|cos| of its normal's angle to the ground's normal; 0.7: within about 45 degrees of
#: level): a bridge interpolated across objects over a floor slopes gently, while a
#: facade or a cabinet front, filtered in front of its own wall, stands upright and the
#: ground behind it lies inside the house
GROUND_FILL_MIN_COS = 0.7
#: a plane is the ground only if at most this share of the SfM points lies below it (by
#: more than the inlier distance): a floor or flat ground bounds the scene from below; on
#: a sloping, cambered street (the lund photos) every level plane has 15-60% below it
GROUND_MAX_BELOW = 0.05


@dataclass
class GroundPlane:
    """The scene's ground or floor, for fusion's ground fill (:func:`ground_fill`).

    Attributes
    ----------
    plane : (4,) ``(n, c)`` with unit normal n pointing up: ``n . X + c = 0`` (world
        frame, the units of the poses it is used with).
    basis : (2, 3) orthonormal axes in the plane; a point's in-plane coordinates are
        ``basis @ X``.
    footprint : (F, 3) rows ``(a, b, e)``: the convex hull of the scene's SfM points in
        the plane is where ``a u + b v + e <= 0`` for every row (a room's walls bound it).
    """

    plane: np.ndarray
    basis: np.ndarray
    footprint: np.ndarray

    def scaled(self, s: float) -> "GroundPlane":
        """The same ground in coordinates multiplied by ``s`` (SfM units -> output units)."""
        fp = self.footprint.copy()
        fp[:, 2] *= s
        return GroundPlane(np.r_[self.plane[:3], self.plane[3] * s], self.basis.copy(), fp)

    def shifted(self, origin: np.ndarray) -> "GroundPlane":
        """The same ground in a frame whose origin is at world point ``origin`` (3,)."""
        o = np.asarray(origin, np.float64).reshape(3)
        fp = self.footprint.copy()
        fp[:, 2] += fp[:, :2] @ (self.basis @ o)
        return GroundPlane(np.r_[self.plane[:3], self.plane[3] + self.plane[:3] @ o], self.basis.copy(), fp)

    def to_record(self) -> dict:
        """JSON-ready dict (``scene_stats.json``'s ``ground``)."""
        return {"plane": self.plane.tolist(), "basis": self.basis.tolist(), "footprint": self.footprint.tolist()}

    @classmethod
    def from_record(cls, rec: dict) -> "GroundPlane":
        """The ground of a :meth:`to_record` dict. Raises ValueError (KeyError, TypeError)
        on a record that is not one: non-finite values, a normal not of unit length, or a
        footprint of fewer than 3 sides (an empty one would bound nothing)."""
        plane = np.asarray(rec["plane"], np.float64).reshape(4)
        basis = np.asarray(rec["basis"], np.float64).reshape(2, 3)
        footprint = np.asarray(rec["footprint"], np.float64).reshape(-1, 3)
        if not (np.all(np.isfinite(plane)) and np.all(np.isfinite(basis)) and np.all(np.isfinite(footprint))):
            raise ValueError("non-finite values")
        if abs(np.linalg.norm(plane[:3]) - 1.0) > 1e-6:
            raise ValueError(f"the plane's normal has length {np.linalg.norm(plane[:3]):.6g}, not 1")
        if len(footprint) < 3:
            raise ValueError(f"a footprint of {len(footprint)} sides")
        return cls(plane, basis, footprint)


def ground_plane(points: np.ndarray, normal: np.ndarray, offset: float, tol: float) -> Optional[GroundPlane]:
    """The :class:`GroundPlane` of a plane fitted to a scene's SfM points, if it is one.

    Parameters
    ----------
    points : (N, 3) the SfM points (world frame, SfM units) the plane was fitted to.
    normal, offset : the plane ``normal . X + offset = 0``, normal pointing up.
    tol : the plane fit's inlier distance (SfM units).

    Returns
    -------
    :class:`GroundPlane`, or None when more than :data:`GROUND_MAX_BELOW` of the points
    lie more than ``tol`` below the plane (it does not bound the scene from below) or the
    points span no area in it.
    """
    from scipy.spatial import ConvexHull, QhullError

    X = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    offset = float(offset) / float(np.linalg.norm(normal))
    if len(X) < 3 or np.mean(X @ n + offset < -tol) > GROUND_MAX_BELOW:
        return None
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    basis = np.stack([e1, np.cross(n, e1)])
    uv = X @ basis.T
    if len(uv) < 3:
        return None
    # the hull of all but the 1% of points farthest from the median: an outlier point far
    # out would otherwise stretch the footprint
    dist = np.linalg.norm(uv - np.median(uv, axis=0), axis=1)
    try:
        hull = ConvexHull(uv[dist <= np.percentile(dist, 99)])
    except (QhullError, ValueError):
        return None
    return GroundPlane(np.r_[n, float(offset)], basis, np.asarray(hull.equations, np.float64))


def facing_up(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, up: np.ndarray,
              step: int = 2, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """(H, W) float64 |cos| of the angle between a depth map's surface normal and ``up``.

    The normal comes from the back-projected points ``step`` pixels away on either side
    (camera frame, compared with ``up`` rotated into it); 0 where one of those five pixels
    has no depth, at the border, and outside ``mask``.

    Parameters
    ----------
    depth : (H, W) camera z, 0 = none; K (3, 3), cam_from_world (3, 4): the camera.
    up : (3,) world up vector.
    mask : (H, W) bool, the pixels wanted (None: all).
    """
    H, W = depth.shape
    out = np.zeros((H, W), np.float64)
    inner = np.zeros((H, W), bool)
    inner[step:H - step, step:W - step] = True
    ys, xs = np.nonzero(inner & (depth > 0) & (True if mask is None else mask))
    if not len(ys):
        return out
    z = depth.astype(np.float64)

    def point(y, x):
        d = z[y, x]
        return np.stack([(x + 0.5 - K[0, 2]) / K[0, 0] * d, (y + 0.5 - K[1, 2]) / K[1, 1] * d, d], 1), d > 0

    (left, a), (right, b) = point(ys, xs - step), point(ys, xs + step)
    (top, c), (bottom, e) = point(ys - step, xs), point(ys + step, xs)
    n = np.cross(right - left, bottom - top)
    up_c = np.asarray(cam_from_world, np.float64)[:, :3] @ np.asarray(up, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(n @ up_c) / (np.linalg.norm(n, axis=1) * np.linalg.norm(up_c))
    ok = a & b & c & e & np.isfinite(cos)
    out[ys[ok], xs[ok]] = cos[ok]
    return out


def ground_fill(depth: np.ndarray, candidates: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                ground: GroundPlane) -> np.ndarray:
    """(H, W) float32 camera z where each candidate pixel's ray meets the ground, 0 elsewhere.

    A candidate gets the ground's depth where its own ``depth`` lies more than
    :data:`GROUND_FILL_GAP` in front of the ground (it floats above it) and the ground
    point lies inside the footprint.

    Parameters
    ----------
    depth : (H, W) the view's depth (output units); candidates : (H, W) bool.
    K, cam_from_world : the view's camera (output units); ground : in the same units.
    """
    out = np.zeros(depth.shape, np.float32)
    ys, xs = np.nonzero(candidates & (depth > 0))
    if not len(ys):
        return out
    T = np.asarray(cam_from_world, np.float64)
    R, t = T[:, :3], T[:, 3]
    rays = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0], (ys + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(xs))], 1)
    n_c = R @ ground.plane[:3]  # the plane in the camera frame: n_c . X_c + c_c = 0
    c_c = ground.plane[3] - n_c @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -c_c / (rays @ n_c)
    ok = np.isfinite(z) & (z > 0) & (depth[ys, xs] < z * (1.0 - GROUND_FILL_GAP))
    uv = ((rays[ok] * z[ok, None] - t) @ R) @ ground.basis.T  # world = R^T (X_c - t)
    inside = np.all(uv @ ground.footprint[:, :2].T + ground.footprint[:, 2] <= 0, axis=1)
    idx = np.flatnonzero(ok)[inside]
    out[ys[idx], xs[idx]] = z[idx]
    return out


def check_view(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, neighbours: list, rule: FilterRule,
               *, score: Optional[np.ndarray] = None, angle_centers: Optional[np.ndarray] = None,
               ground: Optional[GroundPlane] = None) -> ViewCheck:
    """Geometric checks of one view's depth and its confidence map.

    Parameters
    ----------
    depth : (H, W) float32, output units; K, cam_from_world : the view's camera.
    neighbours : list of (depth_j, K_j, cam_from_world_j) to check against.
    rule : :class:`FilterRule`.
    score : (H, W) photometric score in [0, 1] from the multi-view stage, or None.
    angle_centers : (N, 3) centres of the covisible views for the triangulation angle.
    ground : the scene's ground (output units) for ``rule.ground_fill``, or None.

    Returns
    -------
    :class:`ViewCheck`. The confidence is ``0.5 * photometric + 0.5 * geometric`` in
    [0, 1], with geometric = supporting / checking neighbours (0.5 when none could
    check: unknown), photometric = the score (0 without one), and 0 for filtered pixels.
    """
    has = depth > 0
    keep = has.copy()
    if neighbours:
        sup, vio, chk = geometric_consistency(depth, K, cam_from_world, neighbours, rel_tol=rule.consistency_tol,
                                              free_tol=rule.free_space_tol)
    else:
        sup = vio = chk = np.zeros(depth.shape, np.uint8)
    if rule.min_support > 0 and neighbours:
        keep &= sup >= rule.min_support
    seen_through = vio.astype(np.int16) > sup.astype(np.int16)
    if rule.visibility:
        keep &= ~seen_through
    if rule.min_triangulation_deg > 0 and angle_centers is not None and len(angle_centers):
        keep &= triangulation_angle(depth, K, cam_from_world, angle_centers) >= rule.min_triangulation_deg
    photometric = np.zeros(depth.shape, np.float32) if score is None else np.asarray(score, np.float32)
    geometric = np.where(chk > 0, sup / np.maximum(chk, 1).astype(np.float32), 0.5).astype(np.float32)
    confidence = np.where(keep, 0.5 * photometric + 0.5 * geometric, 0.0).astype(np.float32)
    fused = np.where(keep, depth, 0).astype(np.float32)
    n = max(int(has.sum()), 1)
    stats = {"kept": float(keep.sum() / n), "supported": float(((sup >= 1) & has).sum() / n),
             "mean_support": float(sup[has].mean()) if has.any() else 0.0, "unchecked": float(((chk == 0) & has).sum() / n)}
    twice = None
    if rule.single_view_twice and score is not None:
        # no neighbour's depth agrees and none sees through the point (each is occluded
        # there or does not see it), yet the images match: a surface one depth map holds
        mask = keep & (sup == 0) & (vio == 0) & (photometric >= rule.single_view_score)
        stats["single_view_twice"] = float(mask.sum() / n)
        if mask.any():
            twice = np.where(mask, depth, 0).astype(np.float32)
    fill = None
    if rule.ground_fill:
        stats["ground_fill"] = 0.0
    if rule.ground_fill and ground is not None and score is not None and neighbours:
        # a pixel the photos do not confirm and the neighbours see through, on a gently
        # sloping surface floating above the ground: between objects, interpolation
        # bridges a floor that few views see. Its ray meets the ground behind it; that
        # point is integrated twice (in its own blocks) unless a neighbour sees through it.
        # Pixels dropped for want of support or angle alone are left out: a real level
        # surface (a table, a box top) must not get a floor inside it
        cand = has & ~keep & seen_through & (photometric < rule.ground_fill_score)
        cand &= facing_up(depth, K, cam_from_world, ground.plane[:3], mask=cand) >= GROUND_FILL_MIN_COS
        fill = ground_fill(depth, cand, K, cam_from_world, ground)
        if fill.any():
            s2, v2, _ = geometric_consistency(fill, K, cam_from_world, neighbours, rel_tol=rule.consistency_tol,
                                              free_tol=rule.free_space_tol)
            fill[v2.astype(np.int16) > s2.astype(np.int16)] = 0
        stats["ground_fill"] = float(np.count_nonzero(fill) / n)
        if not fill.any():
            fill = None
    return ViewCheck(fused, confidence, stats, twice, fill)


def confidence_png(confidence: np.ndarray) -> np.ndarray:
    """(H, W) uint8 of a confidence in [0, 1]: ``round(255 * confidence)`` (0 = not fused)."""
    return np.round(np.clip(confidence, 0.0, 1.0) * 255.0).astype(np.uint8)


@dataclass
class FusionOutcome:
    """What :func:`fuse_views` produced: legacy Open3D ``mesh`` and ``point_cloud`` (both
    None when the tiles went to a ``tile_sink``), per-view ``view_stats`` (shares of kept,
    supported and unchecked pixels), ``timings_s``, the number of ``tiles``, the
    number of ``fused_points``, and the TSDF ``blocks`` integrated and those skipped
    (``pruned_blocks``, see :func:`prune_blocks`)."""

    mesh: object
    point_cloud: object
    view_stats: dict
    timings_s: dict
    tiles: int = 1
    fused_points: int = 0
    blocks: int = 0
    pruned_blocks: int = 0


#: the capacity of a grid, over the blocks it will hold, where the largest integration is
#: not known: Open3D's hash map slows down several-fold when it runs full (measured: 90 ms
#: per view at 1.0, 21 ms at 1.5). It grows (rehashes) when the blocks it holds plus those
#: one integration names exceed its capacity, so where that largest call is known the
#: capacity is the blocks plus that call (weak_room: 28,566 blocks instead of 37,226)
BLOCK_SLACK = 1.5
#: tiles overlap by this many blocks, so that marching cubes at a tile's core border sees
#: the same voxels as in one grid
TILE_MARGIN_BLOCKS = 1
#: the most blocks fused in one grid (32 KiB per block, about 1.5 GB with the hash map's
#: slack): one grid is faster than tiles where it fits (weak_room, 15,055 blocks: 23.4 s
#: against 26.0 s in 25 tiles at 15,000, the same points); above it, tiles bound the memory
ONE_GRID_MAX_BLOCKS = 30000
#: tile edge (voxels) when the scene needs more than ``max_blocks`` blocks
AUTO_TILE_VOXELS = 512
#: with ``workers=0``, fewer tiles than this are fused in the calling process
AUTO_MIN_TILES = 8
_KEY_BIAS = 1 << 20


@nb.njit(cache=True, nogil=True)
def _block_key(bx, by, bz):
    """The int64 key of block (bx, by, bz) (|coordinate| < 2^20)."""
    return ((bx + _KEY_BIAS) << 42) | ((by + _KEY_BIAS) << 21) | (bz + _KEY_BIAS)


@nb.njit(cache=True, nogil=True)
def _keys_of(b):
    out = np.empty(b.shape[0], np.int64)
    for n in range(b.shape[0]):
        out[n] = _block_key(b[n, 0], b[n, 1], b[n, 2])
    return out


def _block_keys(blocks: np.ndarray) -> np.ndarray:
    """(N,) int64 key of each (N, 3) block coordinate (:func:`_block_key`)."""
    return _keys_of(np.ascontiguousarray(blocks, dtype=np.int64).reshape(-1, 3))


def _key_blocks(keys: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    return (np.stack([keys >> 42, (keys >> 21) & mask, keys & mask], 1) - _KEY_BIAS).astype(np.int32)


def prune_blocks(view_blocks: list, weight_threshold: float) -> tuple[list, np.ndarray, int]:
    """Drop the TSDF blocks that no surface can come from.

    An integration adds at most 1 to a voxel's weight, and only in the blocks it is given,
    so a block that at most ``weight_threshold`` integrations touch holds no voxel of
    weight above it; marching cubes skips every cube with such a corner (or with a corner
    in a missing block), so the mesh is the same without the block. In a scene whose
    views each see much that no other sees (a room seen from its middle) this is a third
    of the blocks.

    Parameters
    ----------
    view_blocks : per integrated view, a tuple of (N, 3) int32 block coordinates (or None),
        one per integration of the view (:data:`INTEGRATIONS`: depth, the single-view
        depth, the ground fill twice).
    weight_threshold : the extraction's threshold (a surface needs a weight above it).

    Returns
    -------
    The per-view blocks without the dropped ones, the sorted (K,) int64 keys of the kept
    blocks (:func:`_block_keys`), and how many were dropped.
    """
    keys = [[None if b is None else _block_keys(b) for b in pair] for pair in view_blocks]
    flat = [k for pair in keys for k in pair if k is not None]
    if not flat:
        return view_blocks, np.zeros(0, np.int64), 0
    uniq, counts = np.unique(np.concatenate(flat), return_counts=True)
    kept = uniq[counts > weight_threshold]
    if len(kept) == len(uniq):
        return view_blocks, uniq, 0
    out = [tuple(None if b is None else b[np.isin(k, kept, assume_unique=True)] for b, k in zip(pair, kpair))
           for pair, kpair in zip(view_blocks, keys)]
    return out, kept, len(uniq) - len(kept)


def tile_block_counts(blocks: np.ndarray, tile_blocks: int,
                      margin: int = TILE_MARGIN_BLOCKS) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unique block coordinates -> the (T, 3) int64 unique indices of the tiles
    whose core (``tile_blocks`` blocks per edge) grown by ``margin`` blocks holds any of
    them, and (T,) how many of the blocks each holds."""
    if not len(blocks):
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    b = blocks.astype(np.int64)
    lo, hi = (b - margin) // tile_blocks, (b + margin) // tile_blocks
    out = []
    for dx in range(int((hi - lo)[:, 0].max()) + 1):
        for dy in range(int((hi - lo)[:, 1].max()) + 1):
            for dz in range(int((hi - lo)[:, 2].max()) + 1):
                t = lo + [dx, dy, dz]
                ok = np.all(t <= hi, axis=1)
                out.append(t[ok])
    tiles, counts = np.unique(np.concatenate(out), axis=0, return_counts=True)
    return tiles, counts


def tiles_of_blocks(blocks: np.ndarray, tile_blocks: int, margin: int = TILE_MARGIN_BLOCKS) -> np.ndarray:
    """(N, 3) block coordinates -> (T, 3) int64 unique indices of the tiles whose core
    (``tile_blocks`` blocks per edge) grown by ``margin`` blocks holds any of them."""
    return tile_block_counts(blocks, tile_blocks, margin)[0]


def _in_tile(blocks: np.ndarray, tile: np.ndarray, tile_blocks: int, margin: int) -> np.ndarray:
    lo = tile * tile_blocks - margin
    hi = (tile + 1) * tile_blocks + margin
    return np.all((blocks >= lo) & (blocks < hi), axis=1)


class _Scratch:
    """The checked depth maps between the two fusion passes: in memory, or as .npy files in
    a folder (for scenes whose maps do not fit)."""

    def __init__(self, folder: Optional[Path]):
        self.folder, self.items = (Path(folder) if folder is not None else None), {}
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)  # a killed run's maps are not this run's
            self.folder.mkdir(parents=True, exist_ok=True)

    def put(self, key: str, array: Optional[np.ndarray]) -> None:
        if array is None:
            return
        if self.folder is None:
            self.items[key] = array
        else:
            np.save(self.folder / f"{key}.npy", array)

    def has(self, key: str) -> bool:
        return key in self.items if self.folder is None else (self.folder / f"{key}.npy").exists()

    def get(self, key: str) -> np.ndarray:
        return self.items[key] if self.folder is None else np.load(self.folder / f"{key}.npy")

    def close(self) -> None:
        self.items.clear()
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)


@dataclass
class TilePart:
    """A tile's share of the surface: the vertices it owns (those in its core box, which
    partition space) and the triangles whose centroid lies in its core.

    Attributes
    ----------
    vertices, normals, colors : (V, 3) float64, fusion frame; colours in [0, 1] or None.
    faces : (F, 3) int64: >= 0, an owned vertex (row of ``vertices``); < 0, ``-(k + 1)``,
        row ``k`` of ``foreign``.
    foreign : (K, 3) float64 positions of the vertices its triangles use that a
        neighbouring tile owns (found there by exact position).
    boundary : (V,) bool, owned vertices within one voxel of the core's faces (the only
        ones a neighbour's triangles can use).
    """

    vertices: np.ndarray
    normals: np.ndarray
    colors: Optional[np.ndarray]
    faces: np.ndarray
    foreign: np.ndarray
    boundary: np.ndarray


@nb.njit(cache=True, nogil=True)
def _tile_cut(v, t, lo, hi, voxel, with_faces):
    """:func:`tile_part`'s arrays: the owned vertices' new indices (-1: not owned), the
    kept triangles with owned corners renumbered and foreign ones as -(slot + 1), the
    foreign vertices in increasing index order, and the boundary flags of the owned."""
    nv = v.shape[0]
    index = np.full(nv, -1, np.int64)
    n_own = 0
    for n in range(nv):
        if (v[n, 0] >= lo[0] and v[n, 0] < hi[0] and v[n, 1] >= lo[1] and v[n, 1] < hi[1]
                and v[n, 2] >= lo[2] and v[n, 2] < hi[2]):
            index[n] = n_own
            n_own += 1
    boundary = np.zeros(n_own, np.bool_)
    for n in range(nv):
        k = index[n]
        if k >= 0:
            for d in range(3):
                if v[n, d] - lo[d] < voxel or hi[d] - v[n, d] <= voxel:
                    boundary[k] = True
    keep = np.zeros(t.shape[0], np.bool_)
    foreign = np.zeros(nv, np.bool_)
    n_keep = 0
    if with_faces:
        for f in range(t.shape[0]):
            inside = True
            for d in range(3):
                c = (v[t[f, 0], d] + v[t[f, 1], d] + v[t[f, 2], d]) / 3.0
                if not (c >= lo[d] and c < hi[d]):
                    inside = False
            if inside:
                keep[f] = True
                n_keep += 1
                for j in range(3):
                    if index[t[f, j]] < 0:
                        foreign[t[f, j]] = True
    slot = np.full(nv, -1, np.int64)
    n_foreign = 0
    for n in range(nv):
        if foreign[n]:
            slot[n] = n_foreign
            n_foreign += 1
    faces = np.empty((n_keep, 3), np.int64)
    k = 0
    for f in range(t.shape[0]):
        if keep[f]:
            for j in range(3):
                q = t[f, j]
                faces[k, j] = index[q] if index[q] >= 0 else -(slot[q] + 1)
            k += 1
    foreign_rows = np.empty(n_foreign, np.int64)
    for n in range(nv):
        if foreign[n]:
            foreign_rows[slot[n]] = n
    return index, faces, foreign_rows, boundary


def tile_part(mesh: MeshArrays, lo: np.ndarray, hi: np.ndarray, voxel: float, with_faces: bool = True) -> TilePart:
    """Cut a tile's mesh to its core ``[lo, hi)`` (fusion frame): the vertices inside it,
    and the triangles whose centroid is inside it."""
    v, c, t = mesh.vertices, mesh.colors, mesh.triangles
    n = mesh.normals if mesh.normals is not None else np.zeros_like(v)
    v = np.ascontiguousarray(v, dtype=np.float64)
    index, faces, foreign_rows, boundary = _tile_cut(
        v, np.ascontiguousarray(t, dtype=np.int64).reshape(-1, 3), np.asarray(lo, np.float64).reshape(3),
        np.asarray(hi, np.float64).reshape(3), float(voxel), bool(with_faces and len(t)))
    own = index >= 0
    return TilePart(vertices=v[own], normals=n[own], colors=c[own] if c is not None else None, faces=faces,
                    foreign=v[foreign_rows], boundary=boundary)


_XYZ = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])


def _as_keys(xyz: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(xyz, dtype="<f8").view(_XYZ).reshape(-1)


class TileAssembler:
    """Joins tile parts into one vertex list and one face list, in tile order: each part's
    vertices get the next global indices, its triangles are resolved at once where they
    use only its own vertices, and the few that use a neighbour's vertex (by exact
    position: both tiles compute the same voxels) once every tile has been added.

    ``on_vertices(vertices, normals, colors)`` and ``on_faces(faces)`` receive the pieces
    (global indices); nothing else is kept but the tile-border vertices.
    """

    def __init__(self, on_vertices: Callable, on_faces: Callable):
        self.on_vertices, self.on_faces = on_vertices, on_faces
        self.count = 0
        self.n_faces = 0
        self._border_keys, self._border_index, self._pending = [], [], []

    def add(self, part: TilePart) -> None:
        offset = self.count
        if len(part.vertices):
            self.on_vertices(part.vertices, part.normals, part.colors)
        self.count += len(part.vertices)
        self._border_keys.append(_as_keys(part.vertices[part.boundary]))
        self._border_index.append(offset + np.flatnonzero(part.boundary))
        if not len(part.faces):
            return
        local = np.all(part.faces >= 0, axis=1)
        if local.any():
            self._faces(part.faces[local] + offset)
        if (~local).any():
            f = part.faces[~local]
            refs = np.where(f >= 0, f + offset, 0)
            self._pending.append((refs, f < 0, part.foreign[np.where(f < 0, -f - 1, 0)]))

    def _faces(self, faces: np.ndarray) -> None:
        self.on_faces(faces)
        self.n_faces += len(faces)

    def finish(self) -> None:
        """Resolve the triangles that cross tile borders (raises if a vertex is missing)."""
        if not self._pending:
            return
        keys = np.concatenate(self._border_keys) if self._border_keys else np.zeros(0, _XYZ)
        index = np.concatenate(self._border_index) if self._border_index else np.zeros(0, np.int64)
        order = np.argsort(keys, kind="stable")
        keys, index = keys[order], index[order]
        for refs, is_foreign, xyz in self._pending:
            want = _as_keys(xyz.reshape(-1, 3)).reshape(xyz.shape[:2])
            pos = np.clip(np.searchsorted(keys, want), 0, max(len(keys) - 1, 0))
            found = (keys[pos] == want) if len(keys) else np.zeros(want.shape, bool)
            if np.any(is_foreign & ~found):
                raise RuntimeError("a triangle at a tile border uses a vertex no tile owns")
            self._faces(np.where(is_foreign, index[pos], refs))
        self._pending.clear()


def assemble_in_memory(parts: list):
    """A legacy mesh (canonical order, vertex normals recomputed) from tile parts."""
    import open3d as o3d

    vs, cs, fs = [], [], []  # the normals are recomputed over the welded mesh
    asm = TileAssembler(lambda v, n, c: (vs.append(v), cs.append(c)), fs.append)
    for p in parts:
        asm.add(p)
    asm.finish()
    if not vs:
        return o3d.geometry.TriangleMesh()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.concatenate(vs)),
                                     o3d.utility.Vector3iVector(np.concatenate(fs).astype(np.int32) if fs
                                                                else np.zeros((0, 3), np.int32)))
    if all(c is not None for c in cs):
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cs))
    mesh = canonical_mesh(mesh)
    set_vertex_normals(mesh)
    return mesh


#: the integrations of a view, as scratch-map suffixes: its checked depth, the single-view
#: depth (a second time) and the ground fill (twice)
INTEGRATIONS = ("", ".twice", ".fill", ".fill")


@dataclass
class TileTask:
    """One tile of the fusion's second pass: its index (in tiles), the views that reach it
    as ``(index, K, cam_from_world, *blocks)``, one block array (or None) per entry of
    :data:`INTEGRATIONS`, with the blocks already
    limited to the tile, and what to return: ``mode`` "mesh" (one grid:
    the whole mesh), "part" (a :class:`TilePart`) or "points" (a TilePart without faces),
    and the block count of the largest tile (``grid_blocks``), the size of the grid that a
    process keeps for its tiles, and the most blocks one integration of the run names
    (``call_blocks``, 0: not known), the grid's headroom."""

    tile: np.ndarray
    tile_blocks: int
    views: list
    mode: str
    grid_blocks: int = 0  # the largest tile's block count: a reused grid is made that large
    call_blocks: int = 0


class _TileContext:
    """What a process that fuses tiles keeps between them: the settings, the scratch maps
    and (``keep_grid``) one grid, cleared and reused while it is large enough. A Dask
    worker keeps no grid: its context outlives the run until the next one."""

    def __init__(self, params: FusionParams, device: str, scratch: "_Scratch", keep_grid: bool = True):
        self.params, self.device, self.scratch, self.keep_grid = params, device, scratch, keep_grid
        self.grid: Optional[TSDFFusion] = None

    def empty_grid(self, n_blocks: int, grid_blocks: int = 0, call_blocks: int = 0) -> TSDFFusion:
        """An empty grid for ``n_blocks`` blocks, integrated by calls of at most
        ``call_blocks`` blocks each (0: not known, :data:`BLOCK_SLACK` then sets the
        headroom); a new one is made for the largest tile (``grid_blocks``), so that every
        later tile fits it."""
        def capacity(n: int) -> int:
            return (n + call_blocks if call_blocks > 0 else int(BLOCK_SLACK * n)) + 64

        need = capacity(n_blocks)
        if self.grid is not None and self.grid.capacity >= need and self.grid.clear():
            return self.grid
        self.grid = None  # free the old grid before the new one is allocated
        self.grid = TSDFFusion(self.params, device=self.device, block_count=max(need, capacity(grid_blocks)))
        return self.grid


def _view_block_keys(task: TileTask) -> list[np.ndarray]:
    """Per view of the tile, the sorted unique keys of the blocks it is integrated into."""
    return [np.unique(np.concatenate([_block_keys(b) for b in e[3:] if b is not None] or [np.zeros(0, np.int64)]))
            for e in task.views]


@nb.njit(parallel=True, cache=True, nogil=True)
def _vertex_blocks_in(scaled, keys, eps, out):
    """:func:`_vertex_blocks` into ``out``, one vertex per iteration."""
    for n in nb.prange(scaled.shape[0]):
        x, y, z = scaled[n, 0], scaled[n, 1], scaled[n, 2]
        found = -1
        for combo in range(-1, 8):  # -1: the block the vertex lies in; then the 8 sides
            if combo < 0:
                bx, by, bz = math.floor(x), math.floor(y), math.floor(z)
            else:
                bx = math.floor(x + eps) if combo & 1 else math.floor(x - eps)
                by = math.floor(y + eps) if combo & 2 else math.floor(y - eps)
                bz = math.floor(z + eps) if combo & 4 else math.floor(z - eps)
            k = _block_key(bx, by, bz)
            at = np.searchsorted(keys, k)
            if at < keys.shape[0] and keys[at] == k:
                found = at
                break
        out[n] = found


def _vertex_blocks(scaled: np.ndarray, keys: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """(V,) index in the sorted block ``keys`` of the block holding each (V, 3) vertex
    (coordinates in blocks), -1 where none. A vertex on a block face (a voxel of the next
    block at tsdf 0) is given to the block on either side of the face that is there (the
    one below it may have been pruned, :func:`prune_blocks`): the first of the 8 blocks
    within ``eps`` of it, in a fixed order, so the result does not depend on the tiling."""
    out = np.empty(len(scaled), np.int64)
    _vertex_blocks_in(np.ascontiguousarray(scaled, dtype=np.float64).reshape(-1, 3),
                      np.ascontiguousarray(keys, dtype=np.int64), float(eps), out)
    return out


def _tile_colours(ctx: _TileContext, task: TileTask, view_keys: list[np.ndarray], keys: np.ndarray,
                  vertices: np.ndarray) -> np.ndarray:
    """:func:`vertex_colours` of a tile's vertices from its views, each view colouring only
    the vertices in the TSDF blocks it was integrated into (``view_keys``; ``keys``, their
    union): so a vertex gets the same colour in any tiling (its block's views are all
    members of the tile that owns it)."""
    params = ctx.params
    at = _vertex_blocks(vertices / (params.voxel_size * params.block_resolution), keys)

    def views():
        for (i, K, T, *_), own_keys in zip(task.views, view_keys):
            colour = ctx.scratch.get(f"{i}.color") if ctx.scratch.has(f"{i}.color") else None
            if colour is None:
                continue
            depth = ctx.scratch.get(f"{i}")
            for extra in dict.fromkeys(INTEGRATIONS[1:]):  # the maps besides the checked depth
                if ctx.scratch.has(f"{i}{extra}"):
                    depth = np.where(depth > 0, depth, ctx.scratch.get(f"{i}{extra}"))
            member = np.zeros(len(keys), bool)
            member[np.searchsorted(keys, own_keys)] = True
            yield depth, colour, K, T, member

    return _colour_views(np.ascontiguousarray(vertices, dtype=np.float64), views(),
                         params.trunc_voxels * params.voxel_size, at)


def fuse_tile(ctx: _TileContext, task: TileTask):
    """Integrate one tile's views into a grid sized to its blocks and extract it; runs in
    this process or as a Dask task (the checked depth maps are then read from a scratch
    folder every worker sees). Returns ``(result, seconds)``."""
    t0 = time.perf_counter()
    view_keys = _view_block_keys(task)
    keys = np.unique(np.concatenate(view_keys)) if view_keys else np.zeros(0, np.int64)
    tsdf = ctx.empty_grid(len(keys), task.grid_blocks, task.call_blocks)
    for i, K, T, *per_integration in task.views:
        maps = {}  # the fill is integrated twice: read once
        for suffix, b in zip(INTEGRATIONS, per_integration):
            if b is not None and len(b):
                if suffix not in maps:
                    maps[suffix] = ctx.scratch.get(f"{i}{suffix}")
                tsdf.integrate(maps[suffix], K, T, b)
    t1 = time.perf_counter()
    coloured = any(ctx.scratch.has(f"{e[0]}.color") for e in task.views)
    mesh = tsdf.mesh_arrays(colorize=functools.partial(_tile_colours, ctx, task, view_keys, keys) if coloured
                            else None)
    if not ctx.keep_grid:
        ctx.grid = None
    if task.mode == "mesh":
        out = mesh.to_legacy()
    else:
        side = task.tile_blocks * ctx.params.block_resolution * ctx.params.voxel_size
        out = tile_part(mesh, task.tile * side, (task.tile + 1) * side, ctx.params.voxel_size,
                        with_faces=task.mode == "part")
    return out, {"integrate": t1 - t0, "extract": time.perf_counter() - t1}


def fuse_views(views: list[FusionView], params: FusionParams, *, load_depth: Callable[[str], np.ndarray],
               load_color: Callable[[str], Optional[np.ndarray]], neighbours: dict[str, list[str]],
               rule: FilterRule = FilterRule(), load_score: Optional[Callable[[str], Optional[np.ndarray]]] = None,
               angle_centers: Optional[dict[str, np.ndarray]] = None,
               write_confidence: Optional[Callable[[str, np.ndarray], None]] = None, device: str = "auto",
               progress: bool = True, tile_voxels: int = 0, max_blocks: int = ONE_GRID_MAX_BLOCKS,
               scratch_dir: Optional[Path] = None,
               tile_sink: Optional[TileAssembler] = None, with_faces: bool = True,
               workers: int = 1, client=None, ground: Optional[GroundPlane] = None) -> FusionOutcome:
    """Geometric checks, confidence and TSDF fusion of a set of depth maps, in view order.

    Two passes: the first checks every view against its neighbours and records the TSDF
    blocks its kept depth touches; the second integrates the views into one grid sized
    to exactly those blocks, or, for a large scene, tile by tile, leaving out the blocks
    that too few views touch for a surface to come from them (:func:`prune_blocks`).

    Parameters
    ----------
    views : the views to fuse, in the order they are integrated.
    params : TSDF settings (output units).
    load_depth : name -> (H, W) float32 depth (output units, 0 = none); called a few
        times per view (a small cache keeps the neighbours' maps).
    load_color : name -> (H, W, 3) uint8 RGB of the undistorted view, or None.
    neighbours : name -> the names of the views each depth is checked against.
    rule : :class:`FilterRule`, which pixels are fused.
    load_score : name -> (H, W) photometric score in [0, 1], or None.
    angle_centers : name -> (N, 3) centres of its covisible views (triangulation angle).
    write_confidence : called with each view's (H, W) confidence in [0, 1].
    device : "cpu", "cuda" or "auto" for the TSDF.
    tile_voxels : edge of a spatial tile, voxels (a multiple of the block resolution);
        0: one grid when the scene touches at most ``max_blocks`` blocks, else tiles of
        :data:`AUTO_TILE_VOXELS`. Each tile integrates only the views that reach it and only its own
        blocks (plus a margin of one block), so memory is bounded by the tile; the tile
        meshes are cut at the tile borders and welded, and equal the one-grid mesh.
    max_blocks : the block budget of one grid (32 KiB per block of 16^3 voxels: tsdf and
        weight; 30,000 blocks and the hash map's slack take about 1.5 GB). One grid is
        faster than tiles where it fits: no tile margins and no worker processes to start
        (the 24-view street: 9.7 s against 11.9 in 12 tiles; weak_room: 23.4 s against
        26.0 in 25 tiles).
    scratch_dir : folder for the checked depth maps between the passes (None: memory).
    tile_sink : with tiles, a :class:`TileAssembler` that receives each tile's part
        (streamed to files by the caller) instead of building the mesh and cloud in
        memory; the outcome's mesh and point_cloud are then None.
    with_faces : with ``tile_sink``, False sends the tiles' vertices only (no mesh).
    workers : worker processes for the tiles (0: one per core when there are
        :data:`AUTO_MIN_TILES` tiles or more; the tiles then need ``scratch_dir``); the
        result is the same for any value.
    client : a ``distributed.Client``: with tiles, each tile is a Dask task
        (``scratch_dir`` must then be on storage its workers see). The result is the
        same as here.
    ground : the scene's ground (output units, shifted like the poses) for
        ``rule.ground_fill``, or None.

    Returns
    -------
    :class:`FusionOutcome`.
    """
    from tqdm import tqdm

    by_name = {v.name: v for v in views}
    k_max = max((len(n) for n in neighbours.values()), default=0)
    cache = _LRU(load_depth, size=2 * k_max + 2)
    t0 = time.perf_counter()
    t_check = 0.0
    stats = {}
    scratch = _Scratch(scratch_dir)
    probe = TSDFFusion(params, device=device, block_count=1)
    view_blocks: list[tuple[Optional[np.ndarray], ...]] = []
    try:
        # one thread reads the next view's colour and one writes the finished maps, while this
        # one checks: decoding, PNG encoding and file writes overlap the checks
        io_threads = ThreadPoolExecutor(2, thread_name_prefix="fusion-io")
        writes: deque = deque()

        def store(i: int, name: str, checked: ViewCheck, colour) -> None:
            if write_confidence is not None:
                write_confidence(name, checked.confidence)
            scratch.put(f"{i}", checked.depth)
            scratch.put(f"{i}.twice", checked.twice)
            scratch.put(f"{i}.fill", checked.fill)
            scratch.put(f"{i}.color", colour)

        try:
            colour_next = io_threads.submit(load_color, views[0].name) if views else None
            for i, view in enumerate(tqdm(views, desc="fusion checks", unit="view", disable=not progress)):
                colour_now = colour_next
                if i + 1 < len(views):
                    colour_next = io_threads.submit(load_color, views[i + 1].name)
                depth = cache.get(view.name)
                t1 = time.perf_counter()
                nb = [(cache.get(n), by_name[n].K, by_name[n].cam_from_world)
                      for n in neighbours.get(view.name, []) if n in by_name]
                checked = check_view(depth, view.K, view.cam_from_world, nb, rule,
                                     score=load_score(view.name) if load_score else None,
                                     angle_centers=(angle_centers or {}).get(view.name), ground=ground)
                stats[view.name] = checked.stats
                t_check += time.perf_counter() - t1
                while len(writes) >= 2:  # bounds the maps held for writing
                    writes.popleft().result()
                writes.append(io_threads.submit(store, i, view.name, checked, colour_now.result()))
                fill_blocks = (None if checked.fill is None else
                               probe.block_coordinates(checked.fill, view.K, view.cam_from_world))
                # one entry per integration (INTEGRATIONS): the ground fill is integrated twice,
                # in its own blocks only, so that it does not carve what stands on the ground
                view_blocks.append((probe.block_coordinates(checked.depth, view.K, view.cam_from_world),
                                    None if checked.twice is None else
                                    probe.block_coordinates(checked.twice, view.K, view.cam_from_world),
                                    fill_blocks, fill_blocks))
            while writes:
                writes.popleft().result()
        finally:
            io_threads.shutdown(wait=True, cancel_futures=True)
        t_pass1 = time.perf_counter() - t0
        view_blocks, all_keys, n_pruned = prune_blocks(view_blocks, params.weight_threshold)
        res = params.block_resolution
        tiled = tile_voxels > 0 or len(all_keys) > max_blocks
        tile_blocks = max(1, (tile_voxels or AUTO_TILE_VOXELS) // res) if tiled else 0
        members: dict[tuple, list[int]] = {}
        if tiled:
            tiles, tile_counts = tile_block_counts(_key_blocks(all_keys), tile_blocks)
            grid_blocks = int(tile_counts.max(initial=0))
            for i, pair in enumerate(view_blocks):
                for t in tiles_of_blocks(np.concatenate([b for b in pair if b is not None]), tile_blocks):
                    members.setdefault(tuple(t.tolist()), []).append(i)
        else:
            tiles = np.zeros((1, 3), np.int64)
            grid_blocks = len(all_keys)
            members[(0, 0, 0)] = list(range(len(views)))
        logger.info("fusion: %d blocks in %d tile(s); %d blocks touched by at most %g integrations (no surface "
                    "can come from them) skipped", len(all_keys), len(tiles), n_pruned, params.weight_threshold)
        call_blocks = max((len(b) for pair in view_blocks for b in pair if b is not None), default=0)
        t_integrate, t_extract, parts, n_points = 0.0, 0.0, [], 0
        mode = "mesh" if not tiled else "part" if (tile_sink is None or with_faces) else "points"

        def tasks():
            for tile in tiles:
                entries = []
                for i in members.get(tuple(tile.tolist()), []):
                    kept = []
                    for blocks in view_blocks[i]:
                        if blocks is not None and tiled:
                            blocks = blocks[_in_tile(blocks, tile, tile_blocks, TILE_MARGIN_BLOCKS)]
                        kept.append(blocks)
                    entries.append((i, views[i].K, views[i].cam_from_world, *kept))
                yield True, TileTask(tile=tile, tile_blocks=tile_blocks, views=entries, mode=mode,
                                     grid_blocks=grid_blocks, call_blocks=call_blocks)

        # starting a worker costs about 2 s (imports, numba caches): worth it for many tiles only
        n_workers, threads = (thread_plan(workers, len(tiles), auto_min_jobs=AUTO_MIN_TILES) if tiled
                              else (1, None))
        if scratch.folder is None:
            n_workers = 1
        runner = contextlib.closing(run_ordered(fuse_tile, tasks(),
                                                setup=functools.partial(_TileContext, params, device, scratch,
                                                                  keep_grid=client is None),
                                                workers=n_workers, threads=threads,
                                                client=client if tiled else None))
        with runner as results:  # the workers stop before the scratch folder goes
            for task, result in tqdm(results, total=len(tiles), desc="fusion", unit="tile",
                                     disable=not progress or len(tiles) == 1):
                if isinstance(result, JobFailed):
                    raise DensifyError(f"fusion tile {tuple(task.tile.tolist())} ({len(task.views)} views) failed: "
                                       f"{result.reason}")
                out, seconds = result
                t_integrate += seconds["integrate"]
                t_extract += seconds["extract"]
                if mode == "mesh":
                    parts = out
                elif tile_sink is not None:
                    tile_sink.add(out)
                else:
                    parts.append(out)
        t2 = time.perf_counter()
        if tile_sink is not None and tiled:
            tile_sink.finish()
            mesh = pcd = None
            n_points = tile_sink.count
        else:
            mesh = parts if not tiled else assemble_in_memory(parts)
            pcd = point_cloud_of(mesh)
            n_points = len(pcd.points)
        t_extract += time.perf_counter() - t2
    finally:
        scratch.close()
    return FusionOutcome(mesh=mesh, point_cloud=pcd, view_stats=stats, tiles=len(tiles), fused_points=n_points,
                         blocks=len(all_keys), pruned_blocks=n_pruned,
                         timings_s={"checks": t_check, "blocks": t_pass1 - t_check, "integrate": t_integrate,
                                    "extract": t_extract})


class _LRU:
    """A few views' depth maps (least recently used dropped)."""

    def __init__(self, load: Callable[[str], np.ndarray], size: int):
        self.load, self.size, self.items = load, size, {}

    def get(self, name: str) -> np.ndarray:
        if name in self.items:
            self.items[name] = self.items.pop(name)
        else:
            self.items[name] = self.load(name)
            while len(self.items) > self.size:
                self.items.pop(next(iter(self.items)))
        return self.items[name]
