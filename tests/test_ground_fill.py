"""Fusion's ground fill: filtered, unconfirmed pixels floating above the ground get the
ground's depth along their ray, inside the SfM points' footprint, unless a neighbour sees
through that point."""

import numpy as np

from helpers.planes import quad, render_views, scene
from sfm_densify.fusion import FilterRule, GroundPlane, check_view, facing_up, ground_fill, ground_plane

GROUND_Z = 5.0
CENTERS = ([-0.35, 0.0, 0.0], [0.0, 0.0, 0.0], [0.35, 0.05, 0.0])


def _ground(half_x=1.2, half_y=0.8):
    """The plane z = 5 seen by cameras at z = 0 looking down +z: "up" points to them
    (n = (0, 0, -1)); SfM points on it fill |x| <= half_x, |y| <= half_y, with a few
    above it (an object) inside that footprint."""
    gx, gy = np.meshgrid(np.linspace(-half_x, half_x, 13), np.linspace(-half_y, half_y, 9))
    on = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND_Z)], 1)
    above = np.array([[0.1, 0.1, 4.0], [0.2, -0.1, 4.2], [-0.3, 0.2, 4.5]])
    g = ground_plane(np.vstack([on, above]), np.array([0.0, 0.0, -1.0]), GROUND_Z, tol=0.01)
    assert g is not None
    return g


def test_a_plane_with_many_points_below_it_is_no_ground():
    """A sloping street: every level plane has points below it. With 4% of the points a
    little below (noise, a drain) it still bounds the scene; with 10% it does not."""
    gx, gy = np.meshgrid(np.linspace(-1, 1, 10), np.linspace(-1, 1, 10))
    on = np.stack([gx.ravel(), gy.ravel(), np.full(100, GROUND_Z)], 1)
    up = np.array([0.0, 0.0, -1.0])
    for below, is_ground in ((4, True), (10, False)):
        X = on.copy()
        X[:below, 2] += 0.2  # farther from the cameras: below the ground
        assert (ground_plane(X, up, GROUND_Z, tol=0.01) is not None) == is_ground


def _views():
    return render_views(scene(quad(-8, 8, -6, 6, GROUND_Z)), CENTERS)


def _ray_x(view, x_pixel):
    return (x_pixel + 0.5 - view.K[0, 2]) / view.K[0, 0] * GROUND_Z


def test_a_floating_patch_gets_the_grounds_depth_inside_the_footprint_only():
    a = _views()[1]
    g = _ground()
    depth = a.depth.copy()
    depth[60:180, :] *= np.float32(0.8)  # floats 20% in front of the ground
    depth[200:, :] *= np.float32(0.97)  # within the 5% gap: not a floating surface
    cand = np.ones(depth.shape, bool)
    fill = ground_fill(depth, cand, a.K, a.cam_from_world, g)

    xs = _ray_x(a, np.arange(depth.shape[1]))
    ys = (np.arange(depth.shape[0]) + 0.5 - a.K[1, 2]) / a.K[1, 1] * GROUND_Z
    inside = (np.abs(xs)[None, :] <= 1.2 - 1e-3) & (np.abs(ys)[:, None] <= 0.8 - 1e-3)
    band = np.zeros(depth.shape, bool)
    band[60:180, :] = True
    assert (band & inside).sum() > 5000
    # the ray meets z = 5 at camera z 5 (identity rotation, centre at the origin)
    np.testing.assert_allclose(fill[band & inside], GROUND_Z, rtol=1e-5)
    outside = (np.abs(xs)[None, :] > 1.2 + 0.05) | (np.abs(ys)[:, None] > 0.8 + 0.05)
    assert (band & outside).sum() > 5000 and not fill[band & outside].any()  # beyond the footprint (outside a room's walls)
    assert not fill[~band].any()  # on the ground already, or within the gap
    # only the candidates
    assert not ground_fill(depth, np.zeros_like(cand), a.K, a.cam_from_world, g).any()


def test_an_upright_surface_is_not_taken_for_a_bridge_over_the_ground():
    """A facade filtered in front of its wall stands upright (the ground behind it lies
    inside the house); a gently sloping bridge over the ground is filled."""
    views = _views()
    a = views[1]
    g = _ground()
    h, w = a.depth.shape
    ys, xs = np.mgrid[0:h, 0:w]
    ray_x = (xs + 0.5 - a.K[0, 2]) / a.K[0, 0]
    ray_y = (ys + 0.5 - a.K[1, 2]) / a.K[1, 1]
    with np.errstate(divide="ignore"):
        sloping = 4.0 / (1 + 0.3 * ray_y)  # the plane z = 4 - 0.3 y: 17 degrees from level
        upright = np.where(ray_x > 0.1, 0.3 / (ray_x - 0.05), 0)  # the plane x = 0.3 + 0.05 z: 87 degrees
    patch = np.zeros((h, w), bool)
    patch[100:140, 205:235] = True  # the upright plane lies 1.5-3 from the camera there
    inner = np.zeros((h, w), bool)
    inner[103:137, 208:232] = True  # the normals at the patch's rim span the depth step
    assert np.all(facing_up(sloping, a.K, a.cam_from_world, g.plane[:3])[inner] > 0.95)
    assert np.all(facing_up(upright, a.K, a.cam_from_world, g.plane[:3])[inner] < 0.06)
    agreeing = [(v.depth, v.K, v.cam_from_world) for v in (views[0], views[2])]
    rule = FilterRule(visibility=True, free_space_tol=0.02, ground_fill=True)
    low = np.full((h, w), 0.2, np.float32)
    for surface, filled in ((sloping, True), (upright, False)):
        depth = a.depth.copy()
        depth[patch] = surface[patch]
        out = check_view(depth, a.K, a.cam_from_world, agreeing, rule, score=low, ground=g)
        assert not out.depth[inner].any()  # seen through: filtered either way
        if filled:
            np.testing.assert_allclose(out.fill[inner], GROUND_Z, rtol=1e-5)
        else:
            assert out.fill is None or not out.fill[patch].any()


def test_check_view_fills_filtered_unconfirmed_pixels_unless_a_neighbour_sees_through_the_ground():
    views = _views()
    a, others = views[1], [views[0], views[2]]
    g = _ground()
    depth = a.depth.copy()
    patch = np.zeros(depth.shape, bool)
    patch[100:140, 140:180] = True  # its ground points lie inside the footprint
    depth[patch] *= np.float32(0.8)
    rule = FilterRule(visibility=True, free_space_tol=0.02, ground_fill=True, ground_fill_score=0.5)
    low = np.full(depth.shape, 0.2, np.float32)
    high = np.full(depth.shape, 0.8, np.float32)
    agreeing = [(v.depth, v.K, v.cam_from_world) for v in others]  # they see the ground behind the patch

    checked = check_view(depth, a.K, a.cam_from_world, agreeing, rule, score=low, ground=g)
    inner = np.zeros(depth.shape, bool)
    inner[103:137, 143:177] = True  # the normals at the patch's rim span the depth step
    assert not checked.depth[patch].any()  # the floating patch is filtered (seen through) ...
    assert checked.fill is not None  # ... and put back on the ground
    np.testing.assert_allclose(checked.fill[inner], GROUND_Z, rtol=1e-5)
    assert not checked.fill[~patch].any()  # kept pixels are never filled
    assert checked.stats["ground_fill"] > 0

    # confirmed by the photos: left as the filters decided
    assert check_view(depth, a.K, a.cam_from_world, agreeing, rule, score=high, ground=g).fill is None
    # the neighbours see 30% behind the ground there: the ground point is in free space
    beyond = [(v.depth * np.float32(1.3), v.K, v.cam_from_world) for v in others]
    out = check_view(depth, a.K, a.cam_from_world, beyond, rule, score=low, ground=g)
    assert out.fill is None or not out.fill[patch].any()
    # the rule off, or no ground: no fill
    off = FilterRule(visibility=True, free_space_tol=0.02)
    assert check_view(depth, a.K, a.cam_from_world, agreeing, off, score=low, ground=g).fill is None
    assert check_view(depth, a.K, a.cam_from_world, agreeing, rule, score=low, ground=None).fill is None


def test_the_ground_scaled_shifted_and_read_back_meets_the_rays_at_the_same_points():
    a = _views()[1]
    g = _ground()
    depth = a.depth * np.float32(0.8)
    cand = np.ones(depth.shape, bool)
    ref = ground_fill(depth, cand, a.K, a.cam_from_world, g)
    s, origin = 2.5, np.array([3.0, -1.0, 7.0])
    T = a.cam_from_world.copy()
    T[:, 3] *= s  # the same camera with the scene scaled by s ...
    T[:, 3] += T[:, :3] @ origin  # ... and in a frame whose origin sits at world point `origin`
    moved = GroundPlane.from_record(g.to_record()).scaled(s).shifted(origin)
    out = ground_fill(depth * np.float32(s), cand, a.K, T, moved)
    assert (ref > 0).sum() > 5000
    np.testing.assert_array_equal(out > 0, ref > 0)
    np.testing.assert_allclose(out[ref > 0], ref[ref > 0] * s, rtol=1e-5)


def test_with_a_rotated_camera_the_fill_lies_on_the_plane_and_faces_up():
    """A camera looking down at the ground at 40 degrees, turned about its axis: every
    filled point lies on the plane, at the depth where its ray meets it."""
    from scipy.spatial.transform import Rotation

    g = _ground(half_x=30.0, half_y=30.0)
    R = Rotation.from_euler("xyz", [40.0, 10.0, 25.0], degrees=True).as_matrix()
    centre = np.array([0.3, -0.2, 0.0])
    T = np.hstack([R, (-R @ centre)[:, None]])  # cam_from_world
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    h, w = 240, 320
    ys, xs = np.mgrid[0:h, 0:w]
    rays_c = np.stack([(xs + 0.5 - 160) / 300.0, (ys + 0.5 - 120) / 300.0, np.ones((h, w))], -1)
    rays_w = rays_c @ R  # R^T ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hit = (GROUND_Z - centre[2]) / rays_w[..., 2]  # world: C + t ray_w on z = 5
    truth = np.where(np.isfinite(t_hit) & (t_hit > 0), t_hit, 0)  # camera z = t (ray z = 1)
    assert (truth > 0).mean() > 0.3
    depth = (truth * 0.7).astype(np.float32)
    fill = ground_fill(depth, np.ones((h, w), bool), K, T, g)
    on = fill > 0
    assert on.sum() > 0.3 * h * w
    np.testing.assert_allclose(fill[on], truth[on], rtol=1e-5)
    X = centre + fill[on][:, None] * rays_w[on]
    np.testing.assert_allclose(X[:, 2], GROUND_Z, atol=1e-4)
    cos = facing_up(truth.astype(np.float32), K, T, g.plane[:3])
    inner = np.zeros((h, w), bool)
    inner[5:-5, 5:-5] = True
    assert np.all(cos[inner & (truth > 0)] > 0.999)


def test_kept_pixels_and_pixels_dropped_for_want_of_support_are_not_filled():
    """Only pixels the neighbours see through are bridges: a floating patch that the
    neighbours cannot refute (they see something in front of it) is kept and not filled,
    and with --min-support 1 it is dropped, yet still not filled (a table top the photos
    cannot confirm must not get a floor inside it)."""
    views = _views()
    a, others = views[1], [views[0], views[2]]
    g = _ground()
    depth = a.depth.copy()
    patch = np.zeros(depth.shape, bool)
    patch[100:140, 140:180] = True
    depth[patch] *= np.float32(0.8)
    low = np.full(depth.shape, 0.2, np.float32)
    in_front = [(v.depth * np.float32(0.5), v.K, v.cam_from_world) for v in others]
    kept = check_view(depth, a.K, a.cam_from_world, in_front, FilterRule(visibility=True, ground_fill=True),
                      score=low, ground=g)
    assert kept.depth[patch].all() and (kept.fill is None or not kept.fill.any())
    unsupported = check_view(depth, a.K, a.cam_from_world, in_front,
                             FilterRule(min_support=1, visibility=True, ground_fill=True), score=low, ground=g)
    assert not unsupported.depth[patch].any() and (unsupported.fill is None or not unsupported.fill.any())
    assert unsupported.stats["ground_fill"] == 0.0


def test_the_fill_brings_a_floor_only_one_view_sees_into_the_cloud_tiled_or_not(tmp_path):
    """View 0 alone holds the floor under view 1's floating patch (view 2 has no depth
    there), so its single integration stays under weight threshold 1; view 1's patch is
    seen through by view 0 and filtered. With the fill, the floor is there, at z = 5, and
    a tiled fusion with a scratch folder gives the same points."""
    from sfm_densify.fusion import FusionParams, FusionView, fuse_views

    views = _views()
    g = _ground()
    depths = {}
    for k, v in enumerate(views):
        d = v.depth.copy()
        if k == 1:
            d[100:140, 140:180] *= np.float32(0.8)
        if k == 2:
            d[80:160, 100:220] = 0
        depths[str(k)] = d
    fv = [FusionView(str(k), v.K, v.cam_from_world) for k, v in enumerate(views)]
    neighbours = {"0": ["1", "2"], "1": ["0", "2"], "2": ["0", "1"]}
    params = FusionParams(voxel_size=0.02, depth_max=20.0, weight_threshold=1.0)
    low = np.full(views[0].depth.shape, 0.2, np.float32)

    def fuse(fill, **kw):
        out = fuse_views(fv, params, load_depth=lambda n: depths[n], load_color=lambda n: None,
                         neighbours=neighbours, rule=FilterRule(visibility=True, free_space_tol=0.02, ground_fill=fill),
                         load_score=lambda n: low, device="cpu", progress=False, ground=g if fill else None, **kw)
        return np.asarray(out.point_cloud.points), out

    # the floor under the patch: world x, y within +-0.3 of the origin (view 1 is at it)
    def under_patch(p):
        return (np.abs(p[:, 0]) < 0.25) & (np.abs(p[:, 1]) < 0.25)

    without, _ = fuse(False)
    with_fill, out = fuse(True)
    assert under_patch(without).sum() < 50
    assert under_patch(with_fill).sum() > 500
    np.testing.assert_allclose(with_fill[under_patch(with_fill), 2], GROUND_Z, atol=0.02)
    assert out.view_stats["1"]["ground_fill"] > 0.01 and out.view_stats["0"]["ground_fill"] == 0.0
    tiled, out_t = fuse(True, tile_voxels=32, scratch_dir=tmp_path / "scratch")
    assert out_t.tiles > 1
    a = np.unique(np.round(with_fill, 5), axis=0)
    b = np.unique(np.round(tiled, 5), axis=0)
    assert a.shape == b.shape and np.allclose(a, b, atol=1e-5)


def test_a_ground_record_that_bounds_nothing_is_refused():
    import pytest

    rec = _ground().to_record()
    assert GroundPlane.from_record(rec).footprint.shape[0] >= 3
    for bad, match in (({"footprint": []}, "footprint of 0 sides"), ({"plane": [0, 0, -2.0, 5.0]}, "length 2"),
                       ({"plane": [0, 0, float("nan"), 5.0]}, "non-finite")):
        with pytest.raises(ValueError, match=match):
            GroundPlane.from_record({**rec, **bad})
