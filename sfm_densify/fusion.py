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

import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .config import FusionConfig
from .geometry import backproject, project, sample_at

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
    max_voxels_per_axis: int = 768,
) -> FusionParams:
    """Choose TSDF settings from the SfM depth statistics.

    The default voxel is the footprint of ``pixels_per_voxel`` pixels at the median
    observation depth (median_depth / median_focal * pixels_per_voxel), enlarged if
    the point extent would need more than ``max_voxels_per_axis`` voxels.

    Parameters
    ----------
    stats : from :func:`sfm_densify.scene.scene_depth_statistics` (SfM units).
    scale : output units per SfM unit (metres per SfM unit, or 1).
    voxel_size, depth_max : overrides, in output units.
    """
    if voxel_size is None:
        voxel_size = stats["median_depth"] / stats["median_focal"] * pixels_per_voxel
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


def canonical_mesh(mesh):
    """The same mesh with vertices and triangles in a fixed order.

    Open3D's parallel marching cubes emits vertices in an order that varies from run
    to run; sorting them (by position, then colour) and the triangles makes the
    output files identical for identical input.
    """
    import open3d as o3d

    v = np.asarray(mesh.vertices)
    c = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.zeros((len(v), 0))
    t = np.asarray(mesh.triangles)
    keys = np.concatenate([v, c], axis=1)
    order = np.lexsort(keys.T[::-1]) if len(v) else np.zeros(0, int)
    rank = np.empty(len(v), dtype=np.int64)
    rank[order] = np.arange(len(v))
    t = rank[t] if len(t) else t.reshape(0, 3)
    # rotate each triangle to start at its smallest index (keeps orientation), then sort
    shift = np.argmin(t, axis=1) if len(t) else np.zeros(0, int)
    t = np.stack([t[np.arange(len(t)), (shift + k) % 3] for k in range(3)], axis=1) if len(t) else t
    t = t[np.lexsort(t.T[::-1])] if len(t) else t
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v[order]),
                                    o3d.utility.Vector3iVector(t.astype(np.int32)))
    if c.shape[1]:
        out.vertex_colors = o3d.utility.Vector3dVector(c[order])
    return out


def _device(device: str):
    import open3d.core as o3c

    if device == "auto":
        device = "cuda" if o3c.cuda.is_available() else "cpu"
    return o3c.Device("CUDA:0" if device == "cuda" else "CPU:0")


class TSDFFusion:
    """Accumulates depth maps into a TSDF; extracts a point cloud and a mesh.

    Parameters
    ----------
    params : :class:`FusionParams` (scene units).
    device : "cpu", "cuda" or "auto" (CUDA when Open3D has it).
    """

    def __init__(self, params: FusionParams, device: str = "auto"):
        import open3d as o3d
        import open3d.core as o3c

        self.params = params
        self.device = _device(device)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=params.voxel_size,
            block_resolution=params.block_resolution,
            block_count=20000,
            device=self.device,
        )
        self.n_integrated = 0

    def integrate(self, depth: np.ndarray, color: Optional[np.ndarray], K: np.ndarray,
                  cam_from_world: np.ndarray) -> None:
        """Fuse one view.

        Parameters
        ----------
        depth : (H, W) float32 camera z in scene units, 0 = no value.
        color : (H, W, 3) uint8 RGB or None.
        K : (3, 3) pinhole intrinsics, COLMAP pixel convention.
        cam_from_world : (3, 4) world-to-camera pose, scene units.
        """
        import open3d as o3d
        import open3d.core as o3c

        depth = np.ascontiguousarray(np.nan_to_num(depth, nan=0.0, posinf=0.0), dtype=np.float32)
        if not np.any((depth > 0) & (depth < self.params.depth_max)):
            logger.info("a view has no depth within depth_max: nothing to integrate")
            return  # Open3D aborts on a frame that touches no block
        Ko = np.asarray(K, dtype=np.float64).copy()
        Ko[0, 2] -= 0.5
        Ko[1, 2] -= 0.5
        intr = o3c.Tensor(Ko, o3c.float64)
        ext = np.eye(4)
        ext[:3, :] = cam_from_world
        extr = o3c.Tensor(ext, o3c.float64)
        d_img = o3d.t.geometry.Image(o3c.Tensor(depth).to(self.device))
        p = self.params
        blocks = self.grid.compute_unique_block_coordinates(
            d_img, intr, extr, 1.0, p.depth_max, p.trunc_voxels)
        if color is None:
            self.grid.integrate(blocks, d_img, intr, extr, 1.0, p.depth_max, p.trunc_voxels)
        else:
            c = np.ascontiguousarray(color, dtype=np.float32) / 255.0
            c_img = o3d.t.geometry.Image(o3c.Tensor(c).to(self.device))
            self.grid.integrate(blocks, d_img, c_img, intr, intr, extr, 1.0, p.depth_max, p.trunc_voxels)
        self.n_integrated += 1

    def mesh(self, weight_threshold: Optional[float] = None):
        """Marching-cubes surface (legacy ``open3d.geometry.TriangleMesh``) with vertex colours and normals."""
        import open3d as o3d

        wt = self.params.weight_threshold if weight_threshold is None else weight_threshold
        if self.n_integrated == 0:  # Open3D aborts on an empty grid
            return o3d.geometry.TriangleMesh()
        mesh = canonical_mesh(self.grid.extract_triangle_mesh(weight_threshold=wt).to_legacy())
        if len(mesh.vertices) == 0:
            logger.warning("no surface has a TSDF weight above %.3g: the mesh is empty", wt)
        mesh.compute_vertex_normals()
        return mesh

    def point_cloud(self, weight_threshold: Optional[float] = None, mesh=None):
        """Surface points (legacy ``open3d.geometry.PointCloud``) with colours and normals.

        The points are the TSDF's zero crossings, taken as the marching-cubes
        vertices: ``VoxelBlockGrid.extract_point_cloud`` returns no point on the CPU
        in Open3D 0.20 (seen here), and the vertices are the same crossings.
        """
        import open3d as o3d

        mesh = self.mesh(weight_threshold) if mesh is None else mesh
        pcd = o3d.geometry.PointCloud(mesh.vertices)
        if mesh.has_vertex_colors():
            pcd.colors = mesh.vertex_colors
        if mesh.has_vertex_normals():
            pcd.normals = mesh.vertex_normals
        return pcd


def consistency_support(
    depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
    neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray]], rel_tol: float = 0.01,
) -> np.ndarray:
    """How many neighbouring views agree with each pixel's depth.

    A pixel's 3D point is projected into each neighbour; the neighbour agrees when
    its own depth at that pixel equals the point's depth there within ``rel_tol``
    (relative). Depth edges that interpolation smeared disagree between views,
    because each view's interpolation spans them differently.

    Parameters
    ----------
    depth : (H, W) float32 camera z of the view, scene units, 0 = none.
    K, cam_from_world : the view's (3, 3) intrinsics and (3, 4) pose.
    neighbours : list of (depth_j (H_j, W_j), K_j, cam_from_world_j), same units.
    rel_tol : relative depth tolerance.

    Returns
    -------
    (H, W) uint8 count of agreeing neighbours (0 where the view has no depth).
    """
    X = backproject(depth, K, cam_from_world).reshape(-1, 3)
    has = depth.ravel() > 0
    support = np.zeros(depth.size, np.uint8)
    Xh = X[has]
    for d_j, K_j, T_j in neighbours:
        uv, z = project(Xh, K_j, T_j)
        dj, ok = sample_at(d_j, uv)
        ok &= z > 0
        agree = ok & (dj > 0) & (np.abs(z - dj) <= rel_tol * dj)
        support[np.flatnonzero(has)[agree]] += 1
    return support.reshape(depth.shape)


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


@dataclass
class FusionOutcome:
    """What :func:`fuse_views` produced: legacy Open3D ``mesh`` and ``point_cloud``, per-view
    ``consistent_coverage`` (share of pixels with depth and enough support) and ``timings_s``."""

    mesh: object
    point_cloud: object
    consistent_coverage: dict
    timings_s: dict


def fuse_views(views: list[FusionView], params: FusionParams, *, load_depth: Callable[[str], np.ndarray],
               load_color: Callable[[str], Optional[np.ndarray]], neighbours: dict[str, list[str]],
               consistency_tol: float = 0.02, min_support: int = 0,
               write_support: Optional[Callable[[str, np.ndarray], None]] = None, device: str = "auto",
               progress: bool = True) -> FusionOutcome:
    """Multi-view consistency and TSDF fusion of a set of depth maps, in view order.

    Parameters
    ----------
    views : the views to fuse, in the order they are integrated.
    params : TSDF settings (output units).
    load_depth : name -> (H, W) float32 depth (output units, 0 = none); called a few
        times per view (a small cache keeps the neighbours' maps).
    load_color : name -> (H, W, 3) uint8 RGB of the undistorted view, or None.
    neighbours : name -> the names of the views each depth is checked against (empty:
        no check for that view).
    consistency_tol : relative depth difference under which a neighbour agrees.
    min_support : pixels with fewer agreeing neighbours are not fused (0 = fuse all).
    write_support : called with each view's (H, W) uint8 support counts.
    device : "cpu", "cuda" or "auto" for the TSDF.

    Returns
    -------
    :class:`FusionOutcome`.
    """
    from tqdm import tqdm

    by_name = {v.name: v for v in views}
    k_max = max((len(n) for n in neighbours.values()), default=0)
    cache = _LRU(load_depth, size=2 * k_max + 2)
    t0 = time.perf_counter()
    t_consistency = 0.0
    coverage = {}
    tsdf = TSDFFusion(params, device=device)
    for view in tqdm(views, desc="fusion", unit="view", disable=not progress):
        depth = cache.get(view.name)
        nb = [by_name[n] for n in neighbours.get(view.name, []) if n in by_name]
        if nb:
            t1 = time.perf_counter()
            support = consistency_support(depth, view.K, view.cam_from_world,
                                          [(cache.get(v.name), v.K, v.cam_from_world) for v in nb],
                                          rel_tol=consistency_tol)
            if write_support is not None:
                write_support(view.name, support)
            if min_support > 0:
                depth = np.where(support >= min_support, depth, 0).astype(np.float32)
            coverage[view.name] = float(((support >= max(min_support, 1)) & (depth > 0)).mean())
            t_consistency += time.perf_counter() - t1
        tsdf.integrate(depth, load_color(view.name), view.K, view.cam_from_world)
    t_integrate = time.perf_counter() - t0 - t_consistency
    t0 = time.perf_counter()
    mesh = tsdf.mesh()
    pcd = tsdf.point_cloud(mesh=mesh)
    return FusionOutcome(mesh=mesh, point_cloud=pcd, consistent_coverage=coverage,
                         timings_s={"consistency": t_consistency, "integrate": t_integrate,
                                    "extract": time.perf_counter() - t0})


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
