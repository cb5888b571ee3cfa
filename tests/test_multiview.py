"""The multi-view photometric stage and the fusion checks, against known geometry."""

import dataclasses
import json

import numpy as np
import pycolmap
import pytest

import sfm_densify
from helpers.planes import quad, render_views, scene
from sfm_densify.fusion import FilterRule, check_view
from sfm_densify.multiview import MultiViewParams, SourceView, refine_depth, to_grey
from sfm_densify.report import read_view_records

CENTERS = ([-0.35, 0.0, 0.0], [0.0, 0.0, 0.0], [0.35, 0.05, 0.0])


def _sources(views, ref):
    return [SourceView(to_grey(v.rgb), v.K, v.cam_from_world) for k, v in enumerate(views) if k != ref]


def _inner(a, margin=32):
    return a[margin:-margin, margin:-margin]


def test_a_textured_plane_whose_prior_is_off_by_10_percent_is_corrected():
    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS)
    ref = views[1]
    prior = ref.depth * np.float32(1.1)
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    err = np.abs(_inner(res.depth) / _inner(ref.depth) - 1)
    assert np.median(err) < 0.005 and np.percentile(err, 90) < 0.01
    assert np.median(_inner(res.score)) > 0.8  # the images agree at the found depth
    assert res.info["sources"] == 2


def test_a_plane_seen_by_one_source_only_is_corrected_at_a_penalty():
    # the third camera looks past the plane: of the two sources only one sees it
    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), [CENTERS[0], CENTERS[1], [12.0, 0.0, 0.0]])
    ref = views[1]
    assert not np.any(views[2].depth > 0)
    prior = ref.depth * np.float32(1.1)
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    err = np.abs(_inner(res.depth) / _inner(ref.depth) - 1)
    assert res.info["sources"] == 2
    assert np.median(err) < 0.005 and np.percentile(err, 90) < 0.01
    # the score carries the penalty: one source is weaker evidence than two
    penalty = MultiViewParams().few_sources_penalty
    assert 0.8 - penalty < np.median(_inner(res.score)) <= 1.0 - penalty + 1e-6
    off = dataclasses.replace(MultiViewParams(), few_sources_penalty=1.5)
    res_off = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1), off)
    np.testing.assert_array_equal(res_off.depth, prior)  # one of two sources: no evidence


def test_a_textureless_plane_keeps_its_prior():
    views = render_views(scene(quad(-8, 8, -6, 6, 5.0, strength=0.0)), CENTERS)
    ref = views[1]
    assert to_grey(ref.rgb).std() < 1.0  # truly plain
    prior = ref.depth * np.float32(1.1)
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    np.testing.assert_array_equal(res.depth, prior)
    assert np.all(res.score == 0)


def test_a_smeared_depth_edge_between_two_textured_planes_moves_to_the_true_edge():
    near = quad(-8, 0.0, -6, 6, 4.0, color=(0.8, 0.5, 0.4))
    far = quad(-8, 8, -6, 6, 6.5, color=(0.4, 0.6, 0.8))
    # three sources around the view, so that each side of the edge is seen unoccluded by two
    views = render_views(scene(near, far), CENTERS + ([0.0, 0.3, 0.0],))
    ref = views[1]
    gt = ref.depth
    H, W = gt.shape
    edge = int(np.argmax(gt[H // 2] > 5.0))  # first column of the far plane
    assert 120 < edge < 200
    # the prior: the two planes joined by a linear ramp 30 px wide across the edge, as a
    # triangulation between points on either side would make it
    prior = gt.copy()
    a, b = edge - 15, edge + 15
    ramp = np.linspace(0.0, 1.0, b - a)[None, :]
    prior[:, a:b] = (1 - ramp) * gt[:, a - 1:a] + ramp * gt[:, b:b + 1]
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    rows = range(20, H - 20)
    found = np.array([np.argmax(res.depth[r] > 5.25) for r in rows])
    true = np.array([np.argmax(gt[r] > 5.25) for r in rows])
    assert np.mean(np.abs(found - true) <= 2) > 0.9
    assert np.median(np.abs(found - true)) <= 1
    # and away from the edge the planes are where they were
    assert np.median(np.abs(res.depth[:, 20:a - 10] / gt[:, 20:a - 10] - 1)) < 0.002


def test_a_wall_that_interpolation_pulled_forward_by_30_percent_is_found_by_the_plane_sweep():
    """Far beyond the search's scales (at most 10%) and shifts: only the coarse plane
    sweep proposes the wall's depth; without it the prior stays."""
    from dataclasses import replace

    from sfm_densify.multiview import MultiViewParams

    views = render_views(scene(quad(-8, 8, -6, 6, 7.0)), CENTERS)
    ref = views[1]
    prior = ref.depth * np.float32(0.7)  # the sweep spans 0.6-1.6x the prior's range: 0.42-1.12x the truth
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    err = np.abs(_inner(res.depth) / _inner(ref.depth) - 1)
    assert np.median(err) < 0.005 and np.mean(err < 0.02) > 0.9
    off = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1),
                       replace(MultiViewParams(), sweep_planes=0))
    assert np.median(np.abs(_inner(off.depth) / _inner(ref.depth) - 1)) > 0.25


def test_long_range_propagation_carries_a_depth_across_a_band_the_short_shifts_cannot_cross():
    """A band 200 px wide whose prior is 1.5x too far (a surface that interpolation gave
    another surface's depth), beyond the search's scales, with the sweep off: the short
    shifts (at most 8 + 3 px at half resolution) repair its edges only; one long-range
    pass reaches 32 half-resolution px in from either side, the second the rest. Pixels
    well away from the band, whose depth matched already, are bit-identical with the
    propagation off."""
    from dataclasses import replace

    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS, width=400)
    ref = views[1]
    H, W = ref.depth.shape
    a, b = W // 2 - 100, W // 2 + 100
    prior = ref.depth.copy()
    prior[:, a:b] *= np.float32(1.5)
    rows = slice(32, H - 32)
    two = replace(MultiViewParams(), sweep_planes=0)
    assert two.long_range_passes == 2
    runs = {n: refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1),
                            replace(two, long_range_passes=n)).depth for n in (0, 1, 2)}
    err = {n: np.abs(d[rows, a:b] / ref.depth[rows, a:b] - 1) for n, d in runs.items()}
    assert np.median(err[2]) < 0.005 and np.mean(err[2] < 0.02) > 0.95
    centre = slice(W // 2 - 20, W // 2 + 20)  # more than 32 + 11 half-resolution px from either edge
    for n in (0, 1):
        assert np.median(np.abs(runs[n][rows, centre] / ref.depth[rows, centre] - 1)) > 0.4
    # left of the band by more than the widest window and shift reach at full resolution
    np.testing.assert_array_equal(runs[2][:, : a - 40], runs[0][:, : a - 40])


def test_long_range_propagation_changes_only_pixels_the_images_refute():
    """At the working resolution: every pixel the pass changes had an NCC under
    ``poor_ncc`` under its old depth, and gets the true depth."""
    from sfm_densify.multiview import _Level, _propagate_to_poor_matches, relative_poses

    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS)
    ref = views[1]
    srcs = _sources(views, 1)
    params = MultiViewParams()
    level = _Level(to_grey(ref.rgb), ref.K, srcs, relative_poses(ref.cam_from_world, srcs), 0.5,
                   params.long_range_window)
    truth = np.full((level.h, level.w), 5.0, np.float32)
    current = truth.copy()
    current[:, level.w // 2 - 25: level.w // 2 + 25] *= np.float32(1.5)
    cost = np.empty_like(current)
    ncc = np.empty_like(current)
    textured = np.empty(current.shape, np.bool_)
    level.evaluate(current, params, cost, ncc, textured)
    poor = textured & (cost > 1.0 - params.poor_ncc)
    out = _propagate_to_poor_matches(level, current, params)
    changed = out != current
    assert changed.sum() > 0.8 * (current != truth).sum()
    assert not np.any(changed & ~poor)
    np.testing.assert_allclose(out[changed], 5.0, rtol=1e-6)


def test_a_silhouette_grown_by_3_pixels_is_put_back_on_the_true_edge_by_the_small_window():
    """At the working resolution: a near plane before a far one, the near depth carried 3
    pixels onto the far plane (as a straddling window leaves it). The edge pass gives
    most of those pixels the far plane's depth again and changes no pixel farther from
    the edge than the zone reaches; with the pass off nothing changes."""
    from dataclasses import replace

    from sfm_densify.multiview import _Level, _sharpen_depth_edges, _resize_depth, relative_poses

    near = quad(-8, 0.0, -6, 6, 4.0, color=(0.8, 0.5, 0.4))
    far = quad(-8, 8, -6, 6, 6.5, color=(0.4, 0.6, 0.8))
    views = render_views(scene(near, far), CENTERS + ([0.0, 0.3, 0.0],))
    ref = views[1]
    srcs = _sources(views, 1)
    params = MultiViewParams()
    level = _Level(to_grey(ref.rgb), ref.K, srcs, relative_poses(ref.cam_from_world, srcs), 0.5, 3)
    truth = _resize_depth(ref.depth, (level.h, level.w))
    h = level.h
    rows = slice(12, h - 12)
    edge = int(np.argmax(truth[h // 2] > 5.0))
    grown = truth.copy()
    grown[:, edge:edge + 3] = truth[:, edge - 1:edge]  # the near plane's depth, 3 px too far right
    out, score = _sharpen_depth_edges(level, grown, params)
    assert np.all(score[out != grown] >= params.edge_min_ncc)
    band = np.abs(out[rows, edge:edge + 3] / truth[rows, edge:edge + 3] - 1) < 0.01
    assert band.mean() > 0.8
    # away from the edge (beyond the 7 x 7 zone of any changed depth) nothing moves
    np.testing.assert_array_equal(out[:, : edge - 8], grown[:, : edge - 8])
    np.testing.assert_array_equal(out[:, edge + 12:], grown[:, edge + 12:])
    # the near plane keeps its depth up to the edge
    assert np.mean(np.abs(out[rows, edge - 6:edge] / truth[rows, edge - 6:edge] - 1) < 0.01) > 0.95
    np.testing.assert_array_equal(_sharpen_depth_edges(level, grown, replace(params, edge_shifts=()))[0], grown)
    # a pole (a near strip 2-4 px wide at this resolution) keeps its depth
    pole = quad(-0.04, 0.04, -6, 6, 4.0, color=(0.8, 0.5, 0.4))
    views = render_views(scene(pole, far), CENTERS + ([0.0, 0.3, 0.0],))
    ref = views[1]
    srcs = _sources(views, 1)
    level = _Level(to_grey(ref.rgb), ref.K, srcs, relative_poses(ref.cam_from_world, srcs), 0.5, 3)
    truth = _resize_depth(ref.depth, (level.h, level.w))
    on_pole = truth < 5.0
    assert 2 <= on_pole[h // 2].sum() <= 4
    out, _ = _sharpen_depth_edges(level, truth, params)
    np.testing.assert_array_equal(out[on_pole], truth[on_pole])
    with pytest.raises(ValueError, match="edge_window"):
        MultiViewParams(edge_window=4)
    with pytest.raises(ValueError, match="edge_shifts"):
        MultiViewParams(edge_shifts=(0,))


def test_a_pole_thinner_than_the_windows_gets_its_depth_from_the_colour_weighted_search():
    """A textured pole 9 px wide (4-5 px at the working resolution) 4 m away before a
    textured wall at 8 m; the prior is the wall's depth everywhere (no SfM point on the
    pole). The square windows straddle the pole and the wall, and the wall wins them;
    the colour-weighted PatchMatch finds the pole, and leaves the wall as it was."""
    from dataclasses import replace

    pole = quad(-0.06, 0.06, -6, 6, 4.0, color=(0.8, 0.3, 0.2))
    wall = quad(-16, 16, -12, 12, 8.0, color=(0.3, 0.5, 0.8))
    box = quad(-1.5, -0.9, 0.4, 1.4, 3.0, color=(0.5, 0.8, 0.4))  # a near box: the view's depth range
    views = render_views(scene(pole, wall, box), CENTERS + ([0.0, 0.3, 0.0],))
    ref = views[1]
    gt = ref.depth
    on_pole = (gt > 3.5) & (gt < 6.0)
    assert 8 <= on_pole[120].sum() <= 10
    prior = np.where(on_pole, np.float32(8.0), gt)  # the wall's depth across the pole
    rows = slice(20, 220)
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1),
                       replace(MultiViewParams(), thin_random=4))
    err = np.abs(res.depth / np.where(gt > 0, gt, 1) - 1)[rows][on_pole[rows]]
    assert np.mean(err < 0.02) > 0.4 and np.mean(err < 0.05) > 0.65  # was at 100% (8 m for 4 m)
    off = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))  # off by default
    off_err = np.abs(off.depth / np.where(gt > 0, gt, 1) - 1)[rows][on_pole[rows]]
    assert np.mean(off_err < 0.05) < 0.4 and np.mean(off_err < 0.02) < 0.25
    err = np.abs(res.depth / np.where(gt > 0, gt, 1) - 1)
    # the wall 12 px and more from the pole is where the search without the pass leaves it
    cols = np.abs(np.arange(gt.shape[1]) - np.flatnonzero(on_pole[120]).mean()) > 12
    wall_px = (gt > 6.0)[rows] & cols[None, :]
    assert wall_px.mean() > 0.5
    assert np.median(err[rows][wall_px]) < 0.005
    assert np.mean(np.abs(res.depth[rows][wall_px] / off.depth[rows][wall_px] - 1) < 1e-3) > 0.98


def test_a_wall_interpolation_pulled_forward_gets_the_depth_of_its_scene_plane():
    """The same wall with the sweep off: the plane fitted to its SfM points (given in the
    world frame) is tested as a hypothesis and wins; without it the prior stays."""
    from dataclasses import replace

    from sfm_densify.multiview import MultiViewParams, scene_planes

    views = render_views(scene(quad(-8, 8, -6, 6, 7.0)), CENTERS)
    ref = views[1]
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-8, 8, 300), rng.uniform(-6, 6, 300), 7.0 + rng.normal(0, 0.005, 300)]
    planes = scene_planes(wall, tol=0.03)
    assert len(planes) == 1
    prior = ref.depth * np.float32(0.7)
    params = replace(MultiViewParams(), sweep_planes=0)
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1), params, planes=planes)
    err = np.abs(_inner(res.depth) / _inner(ref.depth) - 1)
    assert np.median(err) < 0.005 and np.mean(err < 0.02) > 0.9
    assert res.info["planes"] == 1
    off = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1), params)
    assert np.median(np.abs(_inner(off.depth) / _inner(ref.depth) - 1)) > 0.25


def test_view_planes_recovers_a_wall_from_swept_depths_and_leaves_the_floor_to_the_scene_planes():
    """A sweep map (camera frame: y down) holding a wall at z = 6, a floor at y = 1.2 and
    scattered wrong depths: the wall's plane comes back within the depths' noise; with
    the world's up given, the floor does not."""
    from sfm_densify.multiview import plane_depths, view_planes

    h, w = 60, 80
    xv = (np.arange(w) + 0.5 - w / 2) / 60.0
    yv = (np.arange(h) + 0.5 - h / 2) / 60.0
    rng = np.random.default_rng(2)
    swept = np.zeros((h, w), np.float32)
    wall = np.zeros((h, w), bool)
    wall[:25, :] = True
    swept[wall] = 6.0 * (1 + rng.normal(0, 0.002, wall.sum()))
    floor_rows = np.arange(35, h)
    swept[35:, :] = (1.2 / yv[floor_rows])[:, None]  # the ray (x, y, 1) z meets y = 1.2 at z = 1.2 / y
    wrong = rng.random((h, w)) < 0.15
    swept[wrong] = rng.uniform(2, 10, wrong.sum())
    both = view_planes(swept, xv, yv, max_planes=4, min_share=0.1)
    assert len(both) == 2
    walls_only = view_planes(swept, xv, yv, max_planes=4, min_share=0.1, up=np.array([0.0, -1.0, 0.0]))
    assert len(walls_only) == 1
    n, c = walls_only[0, :3], walls_only[0, 3]
    assert abs(abs(n[2]) - 1) < 1e-3 and abs(-c / n[2] - 6.0) < 0.01
    z = plane_depths(walls_only, np.c_[np.eye(3), np.zeros(3)], xv, yv)[0]
    np.testing.assert_allclose(z, 6.0, rtol=0.005)
    assert len(view_planes(np.zeros((h, w), np.float32), xv, yv, 4, 0.1)) == 0  # nothing swept


def test_the_view_planes_of_a_swept_wall_are_tested_and_horizontal_ones_are_not():
    """The wall of the sweep test: a plane through its swept depths is a hypothesis, and
    the depth is corrected; given a world up axis along the wall's normal (so the wall
    counts as horizontal), it is dropped; along the world's y axis (the wall vertical),
    it stays."""
    from sfm_densify.multiview import ScenePlanes

    views = render_views(scene(quad(-8, 8, -6, 6, 7.0)), CENTERS)
    ref = views[1]
    prior = ref.depth * np.float32(0.7)
    no_planes = np.zeros((0, 4))
    res = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1))
    assert res.info["view_planes"] >= 1  # the noisy swept depths may hold it as parallel slabs
    assert np.median(np.abs(_inner(res.depth) / _inner(ref.depth) - 1)) < 0.005
    flat = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1),
                        planes=ScenePlanes(no_planes, up=np.array([0.0, 0.0, 1.0])))
    assert flat.info["view_planes"] == 0 and flat.info["planes"] == 0
    upright = refine_depth(ref.rgb, prior, ref.K, ref.cam_from_world, _sources(views, 1),
                           planes=ScenePlanes(no_planes, up=np.array([0.0, -1.0, 0.0])))
    assert upright.info["view_planes"] == res.info["view_planes"]
    np.testing.assert_array_equal(upright.depth, res.depth)


def test_scene_planes_finds_a_floor_and_a_wall_among_outliers():
    from sfm_densify.multiview import plane_depths, scene_planes

    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(-5, 5, 600), np.full(600, -1.5), rng.uniform(2, 12, 600)]
    wall = np.c_[rng.uniform(-5, 5, 300), rng.uniform(-1.5, 3, 300), np.full(300, 12.0)]
    clutter = rng.uniform([-5, -1.5, 2], [5, 3, 12], (150, 3))
    pts = np.concatenate([floor, wall, clutter]) + rng.normal(0, 0.01, (1050, 3))
    found = scene_planes(pts, tol=0.05, max_planes=4, min_share=0.1)
    assert len(found) == 2  # the clutter holds no plane with 10% of the points
    planes = found.planes
    normals = {tuple(np.round(np.abs(pl[:3]), 2)) for pl in planes}
    assert normals == {(0.0, 1.0, 0.0), (0.0, 0.0, 1.0)}
    for pl in planes:  # each at its height / distance, within the noise
        n, c = pl[:3], pl[3]
        target = -1.5 if abs(n[1]) > 0.9 else 12.0
        assert abs(-c / n[np.argmax(np.abs(n))] - target) < 0.01
    again = scene_planes(pts, tol=0.05, max_planes=4, min_share=0.1)
    np.testing.assert_array_equal(planes, again.planes)
    # the depth at which a camera's rays meet the plane y = -1.5 (camera y points down, so
    # the rays that go up, y < 0 on the normalised plane): z = 1.5 / -y
    T = np.c_[np.eye(3), np.zeros(3)]
    xv, yv = np.linspace(-0.5, 0.5, 5), np.array([0.2, -0.1, -0.3])
    floor_plane = [pl for pl in planes if abs(pl[1]) > 0.9]
    z = plane_depths(np.array(floor_plane), T, xv, yv)[0]
    assert np.all(z[0] == 0)  # rays that go down never meet it
    np.testing.assert_allclose(z[1:], np.repeat((1.5 / -yv[1:])[:, None], 5, axis=1), rtol=0.01)
    # with the world's up (+y, camera y points down: up = -y here), a plane is a hypothesis
    # only where its point lies within the points' heights, widened by 2% of the extent:
    # the wall continued below the floor (a facade under the road) is not
    from sfm_densify.multiview import plane_support

    bounded = scene_planes(pts, tol=0.05, max_planes=4, min_share=0.1, up=np.array([0.0, -1.0, 0.0]))
    assert np.allclose(np.abs(bounded.up), [0, 1, 0], atol=0.01)  # the floor's normal, pointing up
    assert bounded.up[1] < 0
    lo, hi = np.percentile(pts @ bounded.up, [0.5, 99.5])
    extent = np.linalg.norm(np.percentile(pts, 99.5, axis=0) - np.percentile(pts, 0.5, axis=0))
    np.testing.assert_allclose(bounded.heights, [lo - 0.02 * extent, hi + 0.02 * extent])
    k = [i for i, pl in enumerate(planes) if abs(pl[2]) > 0.9][0]
    yv = np.array([-0.4, 0.0, 0.1, 0.2, 0.4])  # at z = 12: y = 12 yv
    z = plane_depths(planes[k:k + 1], T, np.zeros(1), yv)[0]
    inside = plane_support(bounded, z, T, np.zeros(1), yv)[:, 0]
    lo, hi = -bounded.heights[1], -bounded.heights[0]  # in y
    np.testing.assert_array_equal(inside, (12 * yv >= lo) & (12 * yv <= hi))
    assert inside.tolist() == [False, True, True, True, False]


def test_sources_of_other_sizes_and_intrinsics_work():
    mesh = scene(quad(-8, 8, -6, 6, 5.0))
    views = render_views(mesh, CENTERS[:2])
    big = render_views(mesh, [CENTERS[2]], width=640, height=480, focal=640.0)[0]
    ref = views[1]
    srcs = [SourceView(to_grey(views[0].rgb), views[0].K, views[0].cam_from_world),
            SourceView(to_grey(big.rgb), big.K, big.cam_from_world)]
    res = refine_depth(ref.rgb, ref.depth * np.float32(0.92), ref.K, ref.cam_from_world, srcs)
    assert np.median(np.abs(_inner(res.depth) / _inner(ref.depth) - 1)) < 0.005


def test_the_geometric_check_rejects_a_view_whose_depth_is_wrong():
    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS + ([0.0, 0.3, 0.0],))
    rule = FilterRule(min_support=1, visibility=True)
    good = views[1]
    others = [(v.depth, v.K, v.cam_from_world) for k, v in enumerate(views) if k != 1]
    ok = check_view(good.depth, good.K, good.cam_from_world, others, rule)
    assert ok.stats["kept"] > 0.9
    assert np.median(ok.confidence[good.depth > 0]) >= 0.5
    for factor in (0.8, 1.25):  # in front of the true surface (seen through), and behind it
        bad = check_view(good.depth * np.float32(factor), good.K, good.cam_from_world, others, rule)
        assert bad.stats["kept"] < 0.05 and bad.stats["supported"] < 0.05
        assert np.all(bad.confidence[bad.depth == 0] == 0)


def test_a_view_without_usable_neighbours_keeps_its_prior_with_the_reason(tmp_path):
    from scenes import plane_project

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4)
    # a fifth image that shares no SfM point with the others: its own points, far away
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    R = np.eye(3)
    t = np.array([40.0, 0.0, 0.0])
    cam = rec.cameras[1]
    rng = np.random.default_rng(1)
    X = np.stack([rng.uniform(-2, 2, 60) - 40.0, rng.uniform(-1.5, 1.5, 60), np.full(60, 5.0)], 1)
    xy = np.asarray(cam.img_from_cam((X + t) @ R.T))
    im = pycolmap.Image(name="lonely.png", camera_id=1, image_id=99,
                        points2D=pycolmap.Point2DList([pycolmap.Point2D(q) for q in xy]))
    rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    for k in range(len(X)):
        tr = pycolmap.Track()
        tr.add_element(99, k)
        rec.add_point3D(X[k], tr)
    rec.write_binary(str(p.sparse_dir))
    import shutil
    shutil.copy(p.image_dir / p.names[0], p.image_dir / "lonely.png")
    res = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", progress=False, mesh=False)
    fast = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "fast", preset="fast", progress=False,
                               mesh=False)
    rec_lonely = read_view_records(tmp_path / "out" / "views.jsonl")["lonely.png"]
    assert rec_lonely.status == "done" and rec_lonely.multiview["sources"] == []
    assert "no usable neighbouring view" in rec_lonely.multiview["note"]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "no usable neighbouring view" in report["depth"]["multiview_notes"]["lonely.png"]
    np.testing.assert_array_equal(np.load(res.depth_path("lonely.png")), np.load(fast.depth_path("lonely.png")))
    # the other views did get sources
    assert all(len(r.multiview["sources"]) >= 2 for n, r in res.views.items() if n != "lonely.png")


def test_a_surface_only_one_depth_map_holds_is_kept_twice_when_the_images_agree():
    from sfm_densify.fusion import FusionParams, FusionView, fuse_views

    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS)
    a = views[1]
    others = [v for k, v in enumerate(views) if k != 1]
    occluded = [(v.depth * np.float32(0.7), v.K, v.cam_from_world) for v in others]  # something in front
    seen_through = [(v.depth * np.float32(1.3), v.K, v.cam_from_world) for v in others]  # they see behind it
    agreeing = [(v.depth, v.K, v.cam_from_world) for v in others]
    rule = FilterRule(single_view_twice=True, single_view_score=0.5)
    high = np.full(a.depth.shape, 0.8, np.float32)
    low = np.full(a.depth.shape, 0.3, np.float32)
    inner = np.zeros(a.depth.shape, bool)
    inner[40:-40, 60:-60] = True  # seen by both neighbours

    kept = check_view(a.depth, a.K, a.cam_from_world, occluded, rule, score=high)
    assert kept.twice is not None
    np.testing.assert_array_equal(kept.twice[inner], a.depth[inner])
    assert check_view(a.depth, a.K, a.cam_from_world, occluded, rule, score=low).twice is None
    for nb in (seen_through, agreeing):  # contradicted, or already fused by the others
        t = check_view(a.depth, a.K, a.cam_from_world, nb, rule, score=high).twice
        assert t is None or not t[inner].any()

    # end to end through the TSDF: alone, the view's surface is below the weight threshold
    # of 1 unless the rule integrates it twice; then it lands on the plane
    params = FusionParams(voxel_size=0.05, depth_max=20.0, weight_threshold=1.0)
    for twice, expect_points in ((False, False), (True, True)):
        out = fuse_views([FusionView("a", a.K, a.cam_from_world)], params, load_depth=lambda n: a.depth,
                         load_color=lambda n: None, neighbours={"a": []},
                         rule=FilterRule(single_view_twice=twice), load_score=lambda n: high, device="cpu",
                         progress=False)
        pts = np.asarray(out.point_cloud.points)
        assert (len(pts) > 1000) == expect_points
        if expect_points:
            assert np.percentile(np.abs(pts[:, 2] - 5.0), 95) < 0.05


def test_shift_directions_other_than_4_or_8_are_refused():
    assert MultiViewParams(round_directions=(8, 4)).round_directions == (8, 4)
    with pytest.raises(ValueError, match="4 or 8"):
        MultiViewParams(round_directions=(4, 6))
    with pytest.raises(ValueError, match="4 or 8"):
        MultiViewParams(sfm_directions=2)


def test_long_range_settings_are_checked_and_reach_the_stage_from_the_options():
    from sfm_densify.config import DepthConfig
    from sfm_densify.pipeline import multiview_params

    for bad, match in (({"long_range_window": 4}, "odd and at least 3"), ({"long_range_passes": -1}, "0 .off."),
                       ({"long_range_shifts": (4, 0)}, "positive whole pixels"),
                       ({"long_range_shifts": ()}, "positive whole pixels"),
                       ({"poor_ncc": 0.8}, "poor_ncc <= long_range_min_ncc")):
        with pytest.raises(ValueError, match=match):
            MultiViewParams(**bad)
    assert MultiViewParams(long_range_passes=0, long_range_shifts=()).long_range_passes == 0
    p = multiview_params(DepthConfig(mv_long_range_passes=3, mv_window=7))
    assert (p.long_range_passes, p.long_range_window, p.round_windows) == (3, 7, (9, 7))
    assert multiview_params(DepthConfig()).long_range_passes == 2
    assert multiview_params(DepthConfig(mv_thin_random=4)).thin_random == 4
    assert multiview_params(DepthConfig()).thin_random == MultiViewParams().thin_random == 0
    for bad, match in (({"thin_window": 6}, "thin_window must be odd"), ({"thin_random": -1}, "thin_random"),
                       ({"thin_min_ncc": 1.5}, r"thin_min_ncc must lie in \[0, 1\]"),
                       ({"thin_sigma_colour": 0.0}, "thin_sigma_colour"),
                       ({"thin_unique": -0.1}, "thin_unique must be 0 or more")):
        with pytest.raises(ValueError, match=match):
            MultiViewParams(**bad)


def test_round_settings_of_different_lengths_are_refused():
    with pytest.raises(ValueError, match=r"one entry per search round, got \[2, 2, 3, 2\]"):
        MultiViewParams(round_directions=(4, 4, 4))


@pytest.mark.parametrize("k", [3, 5, 7, 9])
@pytest.mark.parametrize("shape, src_shapes", [((48, 64), [(48, 64), (56, 70), (40, 50)]),
                                                ((5, 4), [(5, 4), (6, 3)])])
def test_fused_window_means_equal_opencv_box_filter_of_the_warped_products(k, shape, src_shapes):
    """The fused warp + window means (one pass, no products map) give OpenCV's box filter
    bit for bit, for sources of other sizes and windows wider than the image; and the
    warped samples are the bilinear samples of the source at the projected pixels."""
    import cv2

    from sfm_densify.multiview import _warp_box

    rng = np.random.default_rng(k)
    h, w = shape
    ref = (rng.random((h, w)) * 200).astype(np.float32)
    srcs = [cv2.GaussianBlur((rng.random(s) * 200).astype(np.float32), (0, 0), 1.0) for s in src_shapes]
    depth = (2 + rng.random((h, w))).astype(np.float32)
    depth[rng.random((h, w)) < 0.1] = 0
    f = 60.0
    xv = (np.arange(w) + 0.5 - w / 2) / f
    yv = (np.arange(h) + 0.5 - h / 2) / f
    Ms, es = [], []
    for n, s in enumerate(src_shapes):
        K = np.array([[f, 0, s[1] / 2], [0, f, s[0] / 2], [0, 0, 1]])
        th = 0.03 * (n + 1)
        R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
        Ms.append(K @ R)
        es.append(K @ np.array([0.05 * (n - 1), 0.01, 0.02]))
    sizes = np.array(src_shapes, dtype=np.int64)
    stack = np.zeros((len(srcs), *sizes.max(0)), np.float32)
    for n, im in enumerate(srcs):
        stack[n, :im.shape[0], :im.shape[1]] = im
    args = (depth, xv, yv, np.array(Ms), np.array(es), stack, sizes, ref)
    products = np.zeros((len(srcs), h, w, 4), np.float32)
    _warp_box(*args, 1, products)  # a 1 x 1 window: the products themselves
    means = np.zeros_like(products)
    _warp_box(*args, k, means)
    for n in range(len(srcs)):
        expect = cv2.boxFilter(products[n], cv2.CV_32F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)
        np.testing.assert_array_equal(means[n], expect)
        # the samples against a direct bilinear interpolation at the projection
        X = np.stack([xv[None, :] * depth, yv[:, None] * depth, depth], -1).astype(np.float64)
        x = X @ Ms[n].T + es[n]
        u, v = x[..., 0] / x[..., 2] - 0.5, x[..., 1] / x[..., 2] - 0.5
        ok = (depth > 0) & (u >= 0) & (v >= 0) & (u <= src_shapes[n][1] - 1.001) & (v <= src_shapes[n][0] - 1.001)
        np.testing.assert_array_equal(products[n, ..., 3] > 0, ok)
        u0, v0 = np.floor(u[ok]).astype(int), np.floor(v[ok]).astype(int)
        a, b = u[ok] - u0, v[ok] - v0
        im = srcs[n].astype(np.float64)
        direct = ((1 - b) * ((1 - a) * im[v0, u0] + a * im[v0, u0 + 1])
                  + b * ((1 - a) * im[v0 + 1, u0] + a * im[v0 + 1, u0 + 1]))
        np.testing.assert_allclose(products[n, ..., 0][ok], direct, atol=1e-3)
        np.testing.assert_allclose(products[n, ..., 2][ok], direct * ref[ok], rtol=1e-5, atol=1e-2)


def test_distinctness_is_high_at_the_true_depth_of_a_textured_plane_and_zero_without_texture():
    views = render_views(scene(quad(-8, 8, -6, 6, 5.0)), CENTERS)
    ref = views[1]
    params = MultiViewParams(distinct_factors=(0.8, 1.25))
    res = refine_depth(ref.rgb, ref.depth, ref.K, ref.cam_from_world, _sources(views, 1), params)
    assert res.distinct.shape == ref.depth.shape and res.distinct.dtype == np.float32
    assert np.median(_inner(res.distinct)) > 0.3  # 20% off the plane matches far worse
    assert refine_depth(ref.rgb, ref.depth, ref.K, ref.cam_from_world, _sources(views, 1)).distinct is None
    flat = [dataclasses.replace(v, rgb=np.full_like(v.rgb, 128)) for v in views]
    res = refine_depth(flat[1].rgb, ref.depth, ref.K, ref.cam_from_world, _sources(flat, 1), params)
    assert np.all(res.distinct == 0)  # texture-less: every depth costs the same


def test_the_default_preset_measures_distinctness_only_where_pixels_beyond_reach_are_judged():
    from sfm_densify.config import DensifyConfig, DepthConfig
    from sfm_densify.pipeline import BEYOND_REACH_DISTINCT_FACTORS, multiview_params

    resolved = DensifyConfig.from_preset("default").resolved().depth
    assert multiview_params(resolved).distinct_factors == BEYOND_REACH_DISTINCT_FACTORS
    off = DensifyConfig.from_preset("default", mv_extrapolation=0.0).resolved().depth
    assert multiview_params(off).distinct_factors == ()
    assert multiview_params(DepthConfig()).distinct_factors == ()


def _corridor_model(centres: dict) -> pycolmap.Reconstruction:
    """Views (id -> camera centre, all looking down +z) of a corridor: 70 points far ahead
    near the direction of travel and 30 on the walls 2 units to either side, 2-4 ahead;
    every view observes every point (exact projections)."""
    rng = np.random.default_rng(0)
    far = np.stack([rng.uniform(-0.5, 0.5, 70), rng.uniform(-0.5, 0.5, 70), rng.uniform(20, 30, 70)], 1)
    side = np.stack([np.where(np.arange(30) % 2, 2.0, -2.0), rng.uniform(-1, 1, 30), rng.uniform(2, 4, 30)], 1)
    X = np.concatenate([far, side])
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[200.0, 320.0, 240.0])
    cam.camera_id = 1
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    pids = [rec.add_point3D(x, pycolmap.Track()) for x in X]
    for i, c in centres.items():
        xy = cam.img_from_cam(X - np.asarray(c, dtype=np.float64))
        im = pycolmap.Image(name=f"v{i}.png", camera_id=1, image_id=i,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), -np.asarray(c, float)))
        for k, pid in enumerate(pids):
            rec.add_observation(pid, pycolmap.TrackElement(i, k))
    return rec


def test_source_selection_keeps_a_neighbour_ahead_and_drops_one_without_baseline():
    from sfm_densify.multiview import select_sources

    # 2: 0.5 ahead (the far points at ~0.01 degrees, the walls at ~5): the median angle
    # of the shared points is tiny, their 75th percentile is not; 3: 0.02 to the side (all
    # under 0.5 degrees); 4: 0.6 to the side (far points ~1.4, walls ~8 degrees)
    rec = _corridor_model({1: (0, 0, 0), 2: (0, 0, 0.5), 3: (0.02, 0, 0), 4: (0.6, 0, 0)})
    assert select_sources(rec, [1], 4) == {1: [2, 4]}  # both with full weight: 100 shared points, ties by id
    assert select_sources(rec, [1], 4, angle_percentile=50) == {1: [4]}  # the median drops the one ahead
    with pytest.raises(ValueError, match="angle_percentile"):
        select_sources(rec, [1], 4, angle_percentile=120)
