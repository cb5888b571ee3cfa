"""TSDF fusion of known geometry."""

import numpy as np
import pytest

from sfm_densify.fusion import FusionParams, TSDFFusion, fusion_params_from_stats, vertex_colours


def _look_at_box_views(angles_deg=(0, 90, 180, 270)):
    """Cameras on a ring around the origin looking at it, radius 3."""
    poses = []
    for a in np.deg2rad(angles_deg):
        c = np.array([3 * np.sin(a), 0.0, -3 * np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        poses.append(np.hstack([R, (-R @ c)[:, None]]))
    return poses


def _box_depth(K, T, w, h, half):
    """Ray-cast camera z of an axis-aligned cube of half-size ``half`` at the origin."""
    R, t = T[:, :3], T[:, 3]
    c = -R.T @ t
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = d_cam @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - c) / d
        t2 = (half - c) / d
    tmin = np.max(np.minimum(t1, t2), -1)
    tmax = np.min(np.maximum(t1, t2), -1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, 0.0).astype(np.float32)  # camera z = ray parameter (z of d_cam is 1)


def test_plane_is_recovered_at_its_depth():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    f = TSDFFusion(FusionParams(voxel_size=0.02, depth_max=5, weight_threshold=0.5), "cpu")
    depth, T = np.full((60, 80), 2.0, np.float32), np.hstack([np.eye(3), np.zeros((3, 1))])
    f.integrate(depth, K, T)
    view = (depth, np.full((60, 80, 3), 200, np.uint8), K, T)
    pcd = f.point_cloud(mesh=f.mesh(colorize=lambda v: vertex_colours(v, [view], 0.08)))
    p = np.asarray(pcd.points)
    assert len(p) > 1000
    np.testing.assert_allclose(p[:, 2], 2.0, atol=0.01)  # half a voxel
    # the extent matches the frustum at z = 2: x in [-0.8, 0.8], y in [-0.6, 0.6]
    assert abs(p[:, 0].min() + 0.8) < 0.06 and abs(p[:, 0].max() - 0.8) < 0.06
    assert abs(p[:, 1].min() + 0.6) < 0.06 and abs(p[:, 1].max() - 0.6) < 0.06
    np.testing.assert_allclose(np.asarray(pcd.colors), 200 / 255, atol=1e-3)
    assert np.abs(np.abs(np.asarray(pcd.normals)[:, 2]) - 1).max() < 1e-3


def test_vertex_colours_are_sampled_where_the_views_see_the_points():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    T = np.hstack([np.eye(3), np.zeros((3, 1))])
    depth = np.full((60, 80), 2.0, np.float32)
    colour = np.zeros((60, 80, 3), np.uint8)
    colour[:, :40] = (255, 0, 0)
    colour[:, 40:] = (0, 0, 255)
    # points on the plane z = 2 at the centres of pixels (x 10 and 70, y 30), and one at
    # the left/right border (u = 40 exactly: halfway between the centres 39.5 and 40.5)
    pts = np.array([[(10.5 - 40) / 50, 0.01, 2.0], [(70.5 - 40) / 50, 0.01, 2.0], [0.0, 0.01, 2.0]])
    far = pts + [0, 0, 0.5]  # 0.5 behind the surface: outside the band, closest-view fallback
    out = vertex_colours(np.vstack([pts, far, [[5.0, 0, 2.0]]]), [(depth, colour, K, T)], trunc=0.08)
    np.testing.assert_allclose(out[0], [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(out[1], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(out[2], [0.5, 0, 0.5], atol=1e-9)
    np.testing.assert_allclose(out[3:5], [[1, 0, 0], [0, 0, 1]], atol=0.02)  # fallback sample
    np.testing.assert_allclose(out[6], [0.5, 0.5, 0.5])  # outside the image: grey
    # a second view that sees the points in green: the mean of the two
    green = np.zeros_like(colour)
    green[..., 1] = 255
    two = vertex_colours(pts[:2], [(depth, colour, K, T), (depth, green, K, T)], trunc=0.08)
    np.testing.assert_allclose(two, [[0.5, 0.5, 0], [0, 0.5, 0.5]], atol=1e-9)
    # a mask keeps a view from colouring a point
    one = vertex_colours(pts[:2], [(depth, colour, K, T), (depth, green, K, T)], trunc=0.08,
                         masks=lambda k: np.array([True, k == 0]))
    np.testing.assert_allclose(one, [[0.5, 0.5, 0], [0, 0, 1]], atol=1e-9)


def test_empty_depth_is_a_no_op():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    f = TSDFFusion(FusionParams(voxel_size=0.02, depth_max=5, weight_threshold=0.5), "cpu")
    f.integrate(np.zeros((60, 80), np.float32), K, np.hstack([np.eye(3), np.zeros((3, 1))]))
    f.integrate(np.full((60, 80), 9.0, np.float32), K, np.hstack([np.eye(3), np.zeros((3, 1))]))
    assert len(f.mesh().vertices) == 0


def test_box_from_four_views():
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    half, vs = 0.5, 0.02
    f = TSDFFusion(FusionParams(voxel_size=vs, depth_max=10, weight_threshold=0.5), "cpu")
    for T in _look_at_box_views():
        f.integrate(_box_depth(K, T, 160, 120, half), K, T)
    p = np.asarray(f.point_cloud().points)
    # every point lies on the cube's surface: max |coordinate| = half
    dist = np.abs(np.abs(p).max(1) - half)
    assert len(p) > 5000
    # faces are exact; the silhouette rims overhang by about a voxel
    assert np.median(dist) < 1e-3 and np.percentile(dist, 80) < vs / 2 and np.percentile(dist, 99.5) < 2 * vs
    # the four side faces are all there
    for axis, sign in [(0, 1), (0, -1), (2, 1), (2, -1)]:
        assert np.sum(np.abs(p[:, axis] - sign * half) < vs) > 500


def test_params_follow_sfm_units():
    stats = dict(median_depth=50.0, p98_depth=80.0, median_focal=500.0, extent=100.0)
    p = fusion_params_from_stats(stats)
    assert p.voxel_size == pytest.approx(50.0 / 500.0 * 2.0)
    assert p.depth_max == pytest.approx(120.0)
    pm = fusion_params_from_stats(stats, scale=0.01)  # 1 SfM unit = 1 cm
    assert pm.voxel_size == pytest.approx(p.voxel_size * 0.01)
    with pytest.raises(ValueError, match="voxel_size"):
        FusionParams(voxel_size=float("nan"))


def test_consistency_support_counts_agreeing_views():
    from sfm_densify.fusion import consistency_support

    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    T0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    T1 = np.hstack([np.eye(3), np.array([[-0.2], [0], [0]])])  # camera moved 0.2 along +x
    plane = np.full((60, 80), 2.0, np.float32)
    wrong = plane.copy()
    wrong[:, 40:50] = 1.5  # a smeared region: neither view sees a surface there
    s = consistency_support(wrong, K, T0, [(plane, K, T1), (plane, K, T0)], rel_tol=0.01)
    assert (s[:, 40:50] == 0).all()
    assert (s[:, 12:38] == 2).all() and (s[:, 52:] == 2).all()
    # view 1 sits 0.2 to the right: the left 10 pixels fall outside it, only view 0 agrees
    assert (s[:, :9] == 1).all()


def test_mesh_clean_and_decimation_keep_the_surface():
    """A sphere of 20k triangles plus a tiny floating triangle: cleaning removes the
    fragment, decimation reaches the target, the surface stays on the sphere."""
    import open3d as o3d

    from sfm_densify.fusion import clean_mesh

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=60)
    frag = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array([[5.0, 0, 0], [5.1, 0, 0], [5, 0.1, 0]])),
                                     o3d.utility.Vector3iVector(np.array([[0, 1, 2]], np.int32)))
    mesh = sphere + frag
    n_in = len(mesh.triangles)
    out, counts = clean_mesh(mesh, decimate_faces=2000, clean=True)
    assert counts["triangles_in"] == n_in and counts["components_removed"] == 1
    assert 1500 <= len(out.triangles) <= 2000 == 2000 and counts["triangles_out"] == len(out.triangles)
    r = np.linalg.norm(np.asarray(out.vertices), axis=1)
    assert np.all(np.abs(r - 1.0) < 0.02)
    # deterministic: the same input gives the same mesh
    again, _ = clean_mesh(sphere + frag, decimate_faces=2000, clean=True)
    np.testing.assert_array_equal(np.asarray(again.triangles), np.asarray(out.triangles))


def test_canonical_arrays_merge_equal_vertices_whatever_their_order():
    from sfm_densify.fusion import canonical_arrays

    # vertices 1 and 3 are one point emitted twice (as marching cubes does at block borders)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]], float)
    c = np.array([[0.1, 0, 0], [0.5, 0, 0], [0.2, 0, 0], [0.5, 0, 0], [0.9, 0, 0]])
    t = np.array([[0, 1, 2], [3, 4, 2], [1, 3, 4]])  # the last one collapses when 1 and 3 merge
    perm = np.array([4, 3, 2, 1, 0])
    inv = np.argsort(perm)
    a = canonical_arrays(v, c, t)
    b = canonical_arrays(v[perm], c[perm], inv[t])
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    vo, co, to = a
    assert len(vo) == 4 and len(to) == 2
    # each triangle keeps its corners' positions and orientation (a rotation of its corners)
    np.testing.assert_array_equal(vo[to[0]], v[[0, 1, 2]])
    assert {tuple(map(tuple, vo[tt])) for tt in to} == {tuple(map(tuple, v[[0, 1, 2]])),
                                                        tuple(map(tuple, v[[2, 3, 4]]))}


def test_canonical_order_is_lexicographic_for_triangles_and_groups_equal_vertices():
    from sfm_densify.fusion import _position_colour_order, _sort_triangles

    rng = np.random.default_rng(3)
    t = rng.integers(0, 50, (4000, 3))
    t[::7] = t[1::7][: len(t[::7])]  # repeated triangles
    np.testing.assert_array_equal(_sort_triangles(t, 50), t[np.lexsort(t.T[::-1])])
    # vertices on a coarse lattice (many equal coordinates), some repeated, some closer
    # together than the key's quantum: equal ones are adjacent, the order is the same for
    # every input order, and it sorts by exact position where keys tie
    v = rng.integers(0, 20, (3000, 3)).astype(float) * 0.1
    v[1::9] = v[::9][: len(v[1::9])]
    v[2::11, 0] += 1e-9
    c = rng.random((3000, 3))
    c[1::9] = c[::9][: len(c[1::9])]
    orders = []
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(len(v))
        o = _position_colour_order(v[perm], c[perm])
        assert np.array_equal(np.sort(o), np.arange(len(v)))
        orders.append(np.c_[v[perm][o], c[perm][o]])
    assert all(np.array_equal(orders[0], x) for x in orders[1:])
    rows = [tuple(r) for r in orders[0]]
    seen, last = set(), None
    for r in rows:  # equal rows form one run
        assert r == last or r not in seen
        seen.add(r)
        last = r


def test_blocks_too_few_views_touch_are_skipped_and_the_surface_is_the_same():
    """Eight views of a cube, and a ninth that alone sees a far wall: the wall's blocks
    (touched once, weight threshold 1) are skipped, and the mesh is exactly the one that
    integrating every block gives; vertices on the face of a skipped block keep a colour."""
    from sfm_densify.fusion import FusionView, fuse_views

    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    params = FusionParams(voxel_size=0.02, depth_max=10, weight_threshold=1.0)
    poses = _look_at_box_views(range(0, 360, 45))
    depths = [_box_depth(K, T, 160, 120, 0.5) for T in poses]
    # the ninth: the first camera's pose, seeing a wall 2 behind the cube where the cube is not
    wall = np.where(depths[0] > 0, 0, 5.0).astype(np.float32)
    poses.append(poses[0])
    depths.append(wall)
    colour = np.full((120, 160, 3), 180, np.uint8)
    views = [FusionView(f"v{i}", K, T) for i, T in enumerate(poses)]
    out = fuse_views(views, params, load_depth=lambda n: depths[int(n[1:])], load_color=lambda n: colour,
                     neighbours={}, progress=False)
    assert out.pruned_blocks > 100 and out.blocks > 20
    plain = TSDFFusion(params, "cpu")
    for d, T in zip(depths, poses):
        plain.integrate(d, K, T)
    a, b = np.asarray(out.mesh.vertices), np.asarray(plain.mesh().vertices)
    assert len(a) > 5000 and np.array_equal(a, b)
    # colours as without skipping: the views' grey level, but for the cube's top rim,
    # which no view's depth reaches within the truncation band (the fallback grey)
    c = np.asarray(out.mesh.vertex_colors)
    seen = np.all(np.abs(c - 180 / 255) < 1e-6, 1)
    assert seen.mean() > 0.99 and np.all(np.abs(c[~seen] - 0.5) < 0.01)


def test_a_vertex_on_a_block_face_belongs_to_a_block_that_is_there():
    from sfm_densify.fusion import _block_keys, _vertex_blocks

    keys = np.sort(_block_keys(np.array([[0, 0, 0], [2, 0, 0]])))
    # in block 0; on the face between blocks 1 (missing) and 2, just below it; in no block
    scaled = np.array([[0.5, 0.5, 0.5], [2.0 - 1e-7, 0.5, 0.5], [1.5, 0.5, 0.5]])
    at = _vertex_blocks(scaled, keys)
    assert keys[at[0]] == _block_keys(np.array([[0, 0, 0]]))[0]
    assert keys[at[1]] == _block_keys(np.array([[2, 0, 0]]))[0]
    assert at[2] == -1


def test_the_vertex_block_lookup_follows_its_rule_on_faces_edges_and_corners():
    """The vertex-to-block lookup (numba) agrees with the rule written out directly: the
    block the vertex lies in, else the first of the 8 blocks within eps of it (x, y, z
    sides in bit order), on faces, edges and corners of blocks, and where the block
    below a face is missing."""
    from sfm_densify.fusion import _block_keys, _vertex_blocks

    rng = np.random.default_rng(3)
    blocks = np.unique(rng.integers(-6, 6, (300, 3)), axis=0)
    keys = np.sort(_block_keys(blocks))
    index = {tuple(b): int(np.searchsorted(keys, k)) for b, k in zip(blocks, _block_keys(blocks))}
    v = rng.uniform(-7, 7, (3000, 3))
    v[::3, 0] = np.round(v[::3, 0])
    v[::7] = np.round(v[::7])
    v[::11, 2] = np.round(v[::11, 2]) - 5e-5
    eps = 1e-4
    expect = []
    for p in v:
        cands = [tuple(np.floor(p).astype(int))]
        cands += [tuple(int(np.floor(p[a] + eps if combo >> a & 1 else p[a] - eps)) for a in range(3))
                  for combo in range(8)]
        expect.append(next((index[c] for c in cands if c in index), -1))
    found = _vertex_blocks(v, keys, eps)
    np.testing.assert_array_equal(found, expect)
    assert 0.1 < (found >= 0).mean() < 0.9  # both cases present
