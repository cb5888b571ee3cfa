"""Marching cubes: sfm_densify.mcubes against Open3D's CPU kernel on the same TSDF grid.

For each generated scene kind (``sfm_densify.demo.example``, seed 0, built or reused under
ROOT/<kind>/scene), its ground-truth depth maps are fused into one Open3D
``VoxelBlockGrid`` (the pipeline's voxel rule: 2 pixels at the median depth, 16^3
blocks, truncation 4 voxels), then the surface is extracted with Open3D's
``extract_triangle_mesh`` and with ``mcubes.extract_block_mesh``, alternating, ``--reps``
times each, in this process. Prints per scene: blocks and voxels, the median wall time of
each and the ratio, whether the vertex sets are identical (they should be, bit for bit),
the triangle counts, how many mesh edges are used by 1 (border), 2 (manifold) and 3 or
more triangles, and the scratch memory each needs per voxel.

Usage: python bench/bench_mcubes.py [--root runs/scenes] [--kinds standard,weak_room,object,street] [--reps 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE))

from sfm_densify.demo.example import build_example  # noqa: E402
from sfm_densify.fusion import FusionParams, TSDFFusion  # noqa: E402
from sfm_densify.mcubes import extract_block_mesh  # noqa: E402


def gt_grid(kind: str, root: Path) -> TSDFFusion:
    """One Open3D grid holding the scene's ground-truth depth maps (metres)."""
    scene = build_example(root / kind / "scene", scene=kind, seed=0)
    cams = scene.gt_cameras()
    depths = {n: scene.gt_depth(n) for n in scene.image_names()}
    z = np.concatenate([d[d > 0][::50] for d in depths.values()])
    focal = float(np.median([c["K"][0, 0] for c in cams.values()]))
    params = FusionParams(voxel_size=float(np.median(z)) / focal * 2.0, depth_max=float(np.percentile(z, 98)) * 1.5)
    probe = TSDFFusion(params, device="cpu", block_count=1)
    blocks = {n: probe.block_coordinates(d, cams[n]["K"], cams[n]["cam_from_world"]) for n, d in depths.items()}
    n_blocks = len(np.unique(np.concatenate(list(blocks.values())), axis=0))
    fusion = TSDFFusion(params, device="cpu", block_count=int(1.5 * n_blocks) + 64)
    for n, d in depths.items():
        fusion.integrate(d, cams[n]["K"], cams[n]["cam_from_world"], blocks[n])
    return fusion


def edge_uses(t: np.ndarray) -> tuple[int, int, int]:
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (int(t.max()) + 1) + e[:, 1], return_counts=True)
    return int((counts == 1).sum()), int((counts == 2).sum()), int((counts >= 3).sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=HERE / "runs" / "scenes")
    ap.add_argument("--kinds", default="standard,weak_room,object,street")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    rows = []
    for kind in args.kinds.split(","):
        fusion = gt_grid(kind, args.root)
        hashmap = fusion.grid.hashmap()
        rows_idx = hashmap.active_buf_indices().numpy().astype(np.int64)
        keys = hashmap.key_tensor().numpy()[rows_idx]
        tsdf, weight = hashmap.value_tensor(0).numpy()[..., 0], hashmap.value_tensor(1).numpy()[..., 0]
        voxel = fusion.params.voxel_size
        extract_block_mesh(keys[:8], tsdf, weight, voxel, 1.0, rows_idx[:8])  # numba cache load
        t_o3d, t_ours = [], []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            ref = fusion.grid.extract_triangle_mesh(weight_threshold=1.0)
            t1 = time.perf_counter()
            v, t = extract_block_mesh(keys, tsdf, weight, voxel, 1.0, rows_idx)
            t2 = time.perf_counter()
            t_o3d.append(t1 - t0)
            t_ours.append(t2 - t1)
        ref_v, ref_t = ref.vertex.positions.numpy(), ref.triangle.indices.numpy()
        order = lambda p: p[np.lexsort(p.T[::-1])]  # noqa: E731
        same = len(ref_v) == len(v) and np.array_equal(order(ref_v), order(v))
        a, b = statistics.median(t_o3d), statistics.median(t_ours)
        n_vox = len(keys) * fusion.params.block_resolution ** 3
        rows.append((kind, len(keys), n_vox, a, b, same, len(ref_t), len(t), edge_uses(ref_t), edge_uses(t)))
        print(f"{kind}: {len(keys)} blocks, Open3D {a:.3f} s, mcubes {b:.3f} s ({a / b:.2f}x), vertices identical: "
              f"{same}", flush=True)
    print("\n| scene | blocks (voxels) | Open3D s | mcubes s | ratio | vertices identical | triangles Open3D / mcubes "
          "| edges used 1 / 2 / 3+ times, Open3D | mcubes |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind, nb_, nv, a, b, same, f0, f1, e0, e1 in rows:
        print(f"| {kind} | {nb_:,} ({nv / 1e6:.1f} M) | {a:.3f} | {b:.3f} | {a / b:.2f}x | {same} | {f0:,} / {f1:,} "
              f"| {e0[0]:,} / {e0[1]:,} / {e0[2]:,} | {e1[0]:,} / {e1[1]:,} / {e1[2]:,} |")
    print("\nScratch per voxel: Open3D 16 bytes (4 int32 per voxel), mcubes 2 bytes (cube code and edge mask) "
          "plus 4 bytes per row of a block.")
    return 0 if all(r[5] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
