"""Marching cubes over TSDF blocks (sfm_densify.mcubes) against known surfaces and Open3D."""

import numpy as np
import pytest

from sfm_densify.mcubes import cube_edges, cube_table, extract_block_mesh


def _sphere_blocks(radius=1.0, voxel=0.05, res=8, trunc=4.0, weight=3.0, drop=()):
    """Blocks of a truncated sphere SDF (tsdf in [-1, 1] in units of trunc voxels), only
    those within the band; ``drop``: block keys left out."""
    span = int(np.ceil((radius + trunc * voxel) / (voxel * res))) + 1
    keys, tsdf = [], []
    g = np.arange(res)
    for kx in range(-span, span):
        for ky in range(-span, span):
            for kz in range(-span, span):
                if (kx, ky, kz) in drop:
                    continue
                z, y, x = np.meshgrid(kz * res + g, ky * res + g, kx * res + g, indexing="ij")
                d = np.sqrt(x * x + y * y + z * z) * voxel - radius
                if np.abs(d).min() > trunc * voxel:
                    continue
                keys.append((kx, ky, kz))
                tsdf.append(np.clip(d / (trunc * voxel), -1, 1).astype(np.float32))
    tsdf = np.stack(tsdf)
    return np.array(keys), tsdf, np.full_like(tsdf, weight)


def _edge_uses(t):
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (t.max() + 1) + e[:, 1], return_counts=True)
    return counts


def test_the_table_joins_exactly_the_crossing_edges():
    table, counts = cube_table()
    edges = cube_edges()
    corner = lambda dx, dy, dz: dx | (dy << 1) | (dz << 2)
    for code in range(256):
        crossing = set()
        for e, (dx, dy, dz, axis) in enumerate(edges):
            lo = corner(dx, dy, dz)
            if ((code >> lo) & 1) != ((code >> (lo | (1 << axis))) & 1):
                crossing.add(e)
        used = set(table[code, :counts[code]].ravel().tolist())
        assert used == crossing, code
        assert np.all(table[code, counts[code]:] == -1)
    assert counts[0] == counts[255] == 0 and counts.max() <= 5


def test_sphere_is_closed_manifold_on_the_surface_and_faces_outwards():
    voxel, radius = 0.05, 1.013  # no voxel exactly on the surface (that would give zero-area triangles)
    keys, tsdf, weight = _sphere_blocks(radius=radius, voxel=voxel)
    v, t = extract_block_mesh(keys, tsdf, weight, voxel, 1.0)
    r = np.linalg.norm(v, axis=1)
    assert len(v) > 3000 and np.abs(r - radius).max() < 0.2 * voxel  # linear interpolation of the SDF
    uses = _edge_uses(t)
    assert np.all(uses == 2)  # no hole at block borders, no non-manifold edge
    assert len(v) - len(uses) + len(t) == 2  # Euler characteristic of a sphere
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c)
    assert np.all(outward > 0)  # counter-clockwise seen from outside (positive tsdf)


def test_output_does_not_depend_on_the_order_of_the_blocks():
    voxel = 0.05
    keys, tsdf, weight = _sphere_blocks(voxel=voxel)
    v, t = extract_block_mesh(keys, tsdf, weight, voxel, 1.0)
    perm = np.random.default_rng(0).permutation(len(keys))
    # the arrays stay in place; rows say where each (permuted) key's block is
    v2, t2 = extract_block_mesh(keys[perm], tsdf, weight, voxel, 1.0, rows=perm)
    assert np.array_equal(v, v2) and np.array_equal(t, t2)


def test_missing_block_or_low_weight_leaves_a_hole_not_a_wrong_surface():
    voxel = 0.05
    keys, tsdf, weight = _sphere_blocks(voxel=voxel)
    v_all, t_all = extract_block_mesh(keys, tsdf, weight, voxel, 1.0)
    # a block whose weight is at the threshold is not meshed: only its cubes go
    k = int(np.argmax(np.abs(tsdf).min(axis=(1, 2, 3)) < 0.1))
    weight[k] = 1.0
    v, t = extract_block_mesh(keys, tsdf, weight, voxel, 1.0)
    assert 0 < len(t) < len(t_all) and np.abs(np.linalg.norm(v, axis=1) - 1.0).max() < 0.2 * voxel
    assert np.all(_edge_uses(t) <= 2)


@pytest.mark.parametrize("block_resolution", [8, 16])
def test_vertices_equal_open3d_marching_cubes_bit_for_bit(block_resolution):
    from sfm_densify.fusion import FusionParams, TSDFFusion

    # a real grid: two views of a slanted plane with a box in front, integrated by Open3D
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(160) + 0.5, np.arange(120) + 0.5)
    depth = (2.0 + 0.004 * u + 0.002 * v).astype(np.float32)
    depth[40:80, 50:100] = 1.4
    params = FusionParams(voxel_size=0.01, depth_max=5.0, block_resolution=block_resolution)
    fusion = TSDFFusion(params, device="cpu", block_count=4000 * (16 // block_resolution) ** 3)
    for shift in (0.0, 0.05, -0.05):
        T = np.hstack([np.eye(3), [[shift], [0.0], [0.0]]])
        fusion.integrate(depth, K, T)
    ref = fusion.grid.extract_triangle_mesh(weight_threshold=1.0)
    ref_v = ref.vertex.positions.numpy()
    hashmap = fusion.grid.hashmap()
    rows = hashmap.active_buf_indices().numpy().astype(np.int64)
    ours_v, ours_t = extract_block_mesh(hashmap.key_tensor().numpy()[rows], hashmap.value_tensor(0).numpy()[..., 0],
                                        hashmap.value_tensor(1).numpy()[..., 0], 0.01, 1.0, rows)
    assert len(ref_v) > 5000
    order = lambda p: p[np.lexsort(p.T[::-1])]
    assert np.array_equal(order(ref_v), order(ours_v))
    assert len(ours_t) == len(ref.triangle.indices)
