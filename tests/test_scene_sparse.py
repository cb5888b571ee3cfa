"""Scene reading, undistortion and sparse depth against analytic answers."""

import numpy as np
import pycolmap
import pytest

from scenes import plane_depth, plane_project
from sfm_densify.scene import (SceneError, find_model_dir, iter_views, load_view_image, read_reconstruction,
                               undistortion_maps)
from sfm_densify.sparse import behind_surface, heldout_point_ids, rasterize_sparse, sparse_depth_for_view


@pytest.mark.parametrize("model", ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
def test_sparse_depth_matches_pinhole_projection(tmp_path, model):
    p = plane_project(tmp_path, model=model)
    rec = read_reconstruction(p.sparse_dir)
    for view, _, reason in iter_views(rec):
        assert reason is None
        sp = sparse_depth_for_view(rec, view)
        assert sp.count > 50
        X = np.array([rec.points3D[i].xyz for i in sp.point3D_ids])
        Xc = X @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
        proj = Xc[:, :2] / Xc[:, 2:] * np.diag(view.K)[:2] + view.K[:2, 2]
        # the keypoint mapped to the undistorted grid is the pinhole projection
        np.testing.assert_allclose(sp.uv, proj, atol=1e-6)
        np.testing.assert_allclose(sp.z, Xc[:, 2], rtol=1e-12)
        # and the sparse map's value at that pixel is the point's depth, equal to the plane's
        gt = plane_depth(view.K, view.cam_from_world, view.width, view.height, p.plane_z)
        r, c = np.floor(sp.uv[:, 1]).astype(int), np.floor(sp.uv[:, 0]).astype(int)
        np.testing.assert_allclose(sp.depth[r, c], sp.z, rtol=1e-6)
        np.testing.assert_allclose(sp.depth[r, c], gt[r, c], rtol=0.02)  # pixel-centre vs point offset
        assert np.count_nonzero(sp.depth) == sp.count


def test_only_observed_points_enter(tmp_path):
    """A 3D point in front of the camera but not observed by the image is not used."""
    p = plane_project(tmp_path, model="PINHOLE")
    rec = read_reconstruction(p.sparse_dir)
    view = next(iter_views(rec))[0]
    before = sparse_depth_for_view(rec, view)
    rec.add_point3D(np.array([0.0, 0.0, 1.0]), pycolmap.Track())  # visible, not observed
    after = sparse_depth_for_view(rec, view)
    assert after.count == before.count
    assert np.array_equal(after.depth, before.depth)


def test_collision_keeps_nearest():
    uv = np.array([[3.2, 4.7], [3.9, 4.1], [10.5, 2.5]])
    z = np.array([5.0, 2.0, 7.0])
    depth, w, keep, n = rasterize_sparse(uv, z, np.ones(3), 8, 16)
    assert depth[4, 3] == 2.0 and depth[2, 10] == 7.0
    assert n == 1 and keep.tolist() == [False, True, True]


def test_undistortion_resamples_through_camera_model(tmp_path):
    """A distorted image whose value is a function of the ray comes out as that function
    of the undistorted pixel's ray."""
    p = plane_project(tmp_path, model="OPENCV", width=160, height=120)
    rec = read_reconstruction(p.sparse_dir)
    view = next(iter_views(rec))[0]
    cam = view.camera
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays = np.asarray(cam.cam_from_img(np.stack([u.ravel(), v.ravel()], 1))).reshape(cam.height, cam.width, 2)
    f = lambda r: 128 + 100 * np.sin(2.0 * r[..., 0]) * np.cos(2.0 * r[..., 1])  # noqa: E731
    img = np.repeat(f(rays)[..., None], 3, 2).round().astype(np.uint8)
    from sfm_densify.export import write_bytes
    from sfm_densify.imageio import encode_png
    write_bytes(p.image_dir / view.name, encode_png(img))
    und = load_view_image(view, p.image_dir).astype(float)[..., 0]
    K = view.K
    uu, vv = np.meshgrid(np.arange(view.width) + 0.5, np.arange(view.height) + 0.5)
    expect = f(np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]], -1))
    mx, my = undistortion_maps(cam, view.undistorted_camera)
    inner = (mx > 2) & (mx < cam.width - 3) & (my > 2) & (my < cam.height - 3)
    assert inner.mean() > 0.8
    assert np.abs(und[inner] - expect[inner]).max() < 4.0  # bilinear resampling of a smooth field


def test_text_and_binary_models_read_alike(tmp_path):
    pb = plane_project(tmp_path / "b")
    pt = plane_project(tmp_path / "t", text=True)
    rb, rt = read_reconstruction(pb.sparse_dir), read_reconstruction(pt.sparse_dir)
    assert rb.num_points3D() == rt.num_points3D() and rb.num_reg_images() == rt.num_reg_images()
    # the parent sparse/ folder holding 0/ is accepted too
    assert find_model_dir(pb.sparse_dir.parent) == pb.sparse_dir


def test_not_a_model_names_the_folder(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "cameras.bin").write_bytes(b"\0" * 10)
    with pytest.raises(SceneError, match="junk: not a COLMAP model"):
        read_reconstruction(tmp_path / "junk")
    with pytest.raises(SceneError, match="missing: not a folder"):
        read_reconstruction(tmp_path / "missing")


def test_heldout_split_is_deterministic():
    ids = range(1000)
    a, b = heldout_point_ids(ids, 0.1, seed=3), heldout_point_ids(ids, 0.1, seed=3)
    assert a == b and len(a) == 100
    assert heldout_point_ids(ids, 0.1, seed=4) != a
    with pytest.raises(ValueError):
        heldout_point_ids(ids, 1.0)


def test_heldout_points_leave_the_input(tmp_path):
    p = plane_project(tmp_path)
    rec = read_reconstruction(p.sparse_dir)
    view = next(iter_views(rec))[0]
    held = heldout_point_ids(rec.points3D.keys(), 0.3, seed=0)
    sp = sparse_depth_for_view(rec, view, exclude=held)
    assert sp.count > 0 and not (set(sp.point3D_ids.tolist()) & held)


def _surface_grid(depth=1.0):
    """3-image points on a 9x9 grid of 20 px pitch (pixels 20-180) at one depth."""
    u, v = np.meshgrid(np.arange(20.0, 181.0, 20.0), np.arange(20.0, 181.0, 20.0))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    return uv, np.full(len(uv), depth), np.full(len(uv), 3)


def test_behind_surface_drops_a_two_image_point_seen_through_a_surface():
    uv, z, tl = _surface_grid()
    probe = np.array([[101.0, 99.0], [101.0, 139.0], [61.0, 59.0], [141.0, 101.0], [61.0, 141.0], [400.0, 100.0],
                      [191.0, 100.0]])
    # far behind (x3), slightly behind (x1.5), in front (a pole), far but seen by 3 images,
    # exactly at the factor, outside the surface, at its edge (neighbours on one side only)
    zp = np.array([3.0, 1.5, 0.3, 3.0, 2.0, 3.0, 3.0])
    tp = np.array([2, 2, 2, 3, 2, 2, 2])
    args = np.vstack([uv, probe]), np.concatenate([z, zp]), np.concatenate([tl, tp]), 1000.0
    out = behind_surface(*args)
    assert not out[: len(z)].any()
    assert out[len(z):].tolist() == [True, False, False, False, False, False, True]
    # a stricter factor keeps it; a looser one drops the x1.5 point too
    assert not behind_surface(*args, ratio=3.5)[len(z)]
    assert behind_surface(*args, ratio=1.3)[len(z) + 1]


def test_behind_surface_keeps_a_far_point_next_to_a_far_better_seen_one():
    """A background seen past an edge has 3+-image points of its own: one is enough."""
    uv, z, tl = _surface_grid()
    uv = np.vstack([uv, [[101.0, 99.0], [104.0, 96.0]]])
    z = np.concatenate([z, [3.0, 2.9]])
    assert not behind_surface(uv, z, np.concatenate([tl, [2, 3]]), 1000.0).any()
    assert behind_surface(uv, z, np.concatenate([tl, [2, 2]]), 1000.0)[-2:].all()


def test_behind_surface_needs_enough_surrounding_points_and_valid_settings():
    uv, z, tl = _surface_grid()
    # 3 better-seen points within the radius (10% of a 160 px diagonal) are too few; 4 (230 px) do
    probe_uv, probe_z, probe_tl = np.vstack([uv, [[105.0, 105.0]]]), np.concatenate([z, [3.0]]), np.concatenate([tl, [2]])
    assert not behind_surface(probe_uv, probe_z, probe_tl, 160.0, radius=0.1).any()
    assert behind_surface(probe_uv, probe_z, probe_tl, 230.0, radius=0.1)[-1]
    # fewer than 4 better-seen points in the view
    assert not behind_surface(uv[:3], z[:3] * [1, 1, 5], np.array([3, 3, 2]), 1000.0).any()
    with pytest.raises(ValueError, match="ratio > 1"):
        behind_surface(uv, z, tl, 1000.0, ratio=1.0)
    with pytest.raises(ValueError, match="one row per point"):
        behind_surface(uv, z[:-1], tl, 1000.0)
