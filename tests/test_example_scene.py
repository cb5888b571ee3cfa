"""Known answers for the embedded example's renderer (no SfM here; see test_example_e2e)."""

import numpy as np
import open3d as o3d
import pytest

from sfm_densify.demo.example import camera_poses, intrinsics
from sfm_densify.demo.scenes import Renderer, look_at, procedural_scene, render_depth


def _plane_mesh(n, d, half=50.0):
    """A big square on the plane n . X = d (world frame), as a legacy TriangleMesh."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = n * d
    V = np.array([c - half * a - half * b, c + half * a - half * b, c + half * a + half * b,
                  c - half * a + half * b])
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                  o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]], np.int32)))
    m.vertex_colors = o3d.utility.Vector3dVector(np.full((4, 3), 0.5))
    return m


def _pixel_rays(K, w, h):
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return (cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]


def test_fronto_parallel_plane_depth_is_its_distance():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    _, depth = render_depth(_plane_mesh([0, 0, 1], 2.5), K, np.eye(3, 4), 80, 60)
    assert depth.dtype == np.float32 and depth.shape == (60, 80)
    np.testing.assert_allclose(depth, 2.5, rtol=1e-5)


def test_tilted_plane_depth_closed_form():
    # camera at the origin with identity pose; plane n . X = d in the camera frame.
    # The ray through pixel (x, y) is t * (x, y, 1); it meets the plane at
    # t = d / (n . (x, y, 1)), which is the z-depth; the Euclidean distance is
    # z * sqrt(x^2 + y^2 + 1) = z / cos(angle to the optical axis).
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 3.0
    K = np.array([[120.0, 0, 50], [0, 110.0, 35], [0, 0, 1]])
    _, depth = render_depth(_plane_mesh(n, d), K, np.eye(3, 4), 100, 70)
    x, y = _pixel_rays(K, 100, 70)
    z = d / (n[0] * x + n[1] * y + n[2])
    np.testing.assert_allclose(depth, z, rtol=1e-5)
    # the perpendicular distance to the plane, through the Euclidean ray length
    cos = 1.0 / np.sqrt(x**2 + y**2 + 1)
    ray_len = depth / cos
    np.testing.assert_allclose(ray_len * (n[0] * x + n[1] * y + n[2]) * cos, d, rtol=1e-5)


def test_posed_camera_plane_depth():
    # floor z = 0, camera 2 m above it looking straight down: depth 2 everywhere
    K = intrinsics("tiny")
    P = look_at([0.3, -0.4, 2.0], [0.3, -0.4, 0.0], up=(0.0, 1.0, 0.0))
    _, depth = render_depth(_plane_mesh([0, 0, 1], 0.0), K, P, 320, 240)
    np.testing.assert_allclose(depth, 2.0, rtol=1e-5)


def test_miss_is_zero_depth_and_background():
    K = np.array([[50.0, 0, 20], [0, 50.0, 20], [0, 0, 1]])
    # plane behind the camera: every ray misses
    rgb, depth = render_depth(_plane_mesh([0, 0, 1], -1.0), K, np.eye(3, 4), 40, 40)
    assert np.all(depth == 0) and np.all(rgb == 0)


def test_look_at_target_projects_to_principal_point():
    K = intrinsics("standard")
    P = look_at([3.0, 1.0, 1.5], [0.2, -0.3, 0.6])
    X = P[:, :3] @ np.array([0.2, -0.3, 0.6]) + P[:, 3]
    uv = (K @ X)[:2] / X[2]
    np.testing.assert_allclose(uv, K[:2, 2], atol=1e-9)
    np.testing.assert_allclose(P[:, :3] @ P[:, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(P[:, :3]) == pytest.approx(1.0)
    # world up (z) maps to image up (-y)
    assert (P[:, :3] @ [0, 0, 1.0])[1] < 0


@pytest.fixture(scope="module")
def scene_renderer():
    return Renderer(procedural_scene(0))


def test_rendered_point_lies_on_mesh_and_projects_back(scene_renderer):
    K = intrinsics("tiny")
    P = camera_poses("tiny", 0)[3]
    w, h = 320, 240
    rgb, depth = scene_renderer.render(K, P, w, h, supersample=1)
    assert (depth > 0).mean() > 0.9
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(depth > 0)
    pick = rng.choice(len(rows), 200, replace=False)
    r, c = rows[pick], cols[pick]
    z = depth[r, c].astype(np.float64)
    x_cam = np.stack([(c + 0.5 - K[0, 2]) / K[0, 0] * z, (r + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    R, t = P[:, :3], P[:, 3]
    X = (x_cam - t) @ R  # world frame
    # on the surface (float32 ray casting: ~1e-6 relative)
    dist = scene_renderer.scene.compute_distance(o3d.core.Tensor(X.astype(np.float32))).numpy()
    assert np.max(dist) < 1e-4 * np.max(z)
    # and back to its pixel centre
    Xc = X @ R.T + t
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]
    np.testing.assert_allclose(uv, np.stack([c + 0.5, r + 0.5], 1), atol=1e-3)


def test_second_view_sees_the_same_depth(scene_renderer):
    # a point seen in view A, projected into view B, has B's depth there when unoccluded
    K = intrinsics("tiny")
    PA, PB = camera_poses("tiny", 0)[2:4]
    w, h = 320, 240
    _, dA = scene_renderer.render(K, PA, w, h, supersample=1)
    _, dB = scene_renderer.render(K, PB, w, h, supersample=1)
    rows, cols = np.nonzero(dA > 0)
    z = dA[rows, cols].astype(np.float64)
    xa = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0] * z, (rows + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    X = (xa - PA[:, 3]) @ PA[:, :3]
    xb = X @ PB[:, :3].T + PB[:, 3]
    uv = (xb @ K.T)[:, :2] / xb[:, 2:]
    cb, rb = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (cb >= 0) & (cb < w) & (rb >= 0) & (rb < h) & (xb[:, 2] > 0)
    zb = dB[rb[inside], cb[inside]]
    rel = np.abs(zb - xb[inside, 2]) / xb[inside, 2]
    # most points are visible in both and agree up to the pixel quantisation of B
    assert np.median(rel) < 5e-3
    assert np.mean(rel < 0.02) > 0.8


def test_deterministic_and_textured(scene_renderer):
    m1, m2, m3 = procedural_scene(0), procedural_scene(0), procedural_scene(1)
    np.testing.assert_array_equal(np.asarray(m1.vertices), np.asarray(m2.vertices))
    v1, v3 = np.asarray(m1.vertices), np.asarray(m3.vertices)
    assert v1.shape != v3.shape or not np.allclose(v1, v3)
    K = intrinsics("tiny")
    P = camera_poses("tiny", 0)[0]
    a = scene_renderer.render(K, P, 160, 120)
    b = render_depth(m2, K, P, 160, 120)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    rgb = a[0]
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
    gray = rgb.mean(-1)
    # rich texture: strong local contrast everywhere
    assert gray.std() > 30
    assert np.abs(np.diff(gray, axis=1)).mean() > 5


def test_trimesh_input_matches_open3d():
    import trimesh

    m = procedural_scene(0)
    tm = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles),
                         vertex_colors=(np.asarray(m.vertex_colors) * 255).astype(np.uint8),
                         process=False)
    K = intrinsics("tiny")
    P = camera_poses("tiny", 0)[1]
    _, d1 = render_depth(m, K, P, 80, 60)
    _, d2 = render_depth(tm, K, P, 80, 60)
    np.testing.assert_allclose(d1, d2, rtol=1e-6)


# ---------------------------------------------------------------- evaluation helpers


def test_linear_interpolation_is_exact_on_a_plane_and_does_not_extrapolate():
    from sfm_densify.demo.evaluate import linear_interpolation

    rng = np.random.default_rng(0)
    uv = rng.uniform([10, 10], [50, 30], (40, 2))
    z = 2.0 + 0.01 * uv[:, 0] - 0.02 * uv[:, 1]
    d = linear_interpolation(uv, z, 40, 60)
    rows, cols = np.nonzero(d > 0)
    np.testing.assert_allclose(d[rows, cols], 2.0 + 0.01 * (cols + 0.5) - 0.02 * (rows + 0.5), rtol=1e-5)
    assert d[0, 0] == 0 and d[39, 59] == 0  # outside the hull
    assert np.all(linear_interpolation(uv[:2], z[:2], 40, 60) == 0)


def test_fit_sim3_and_backproject_known_transform():
    from sfm_densify.demo.evaluate import backproject, camera_center, fit_sim3

    gt = {f"v{k}": P for k, P in enumerate(camera_poses("tiny", 0))}
    s, t = 0.37, np.array([1.0, -2.0, 0.5])
    c, sn = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1.0]])
    # SfM frame: X_sfm = R^T (X_gt - t) / s; a pose maps as [R_c R | (t_c + R_c t) / s]
    sfm = {}
    for n, P in gt.items():
        Rc, tc = P[:, :3], P[:, 3]
        sfm[n] = np.concatenate([Rc @ R, ((tc + Rc @ t) / s)[:, None]], 1)
    sim = fit_sim3(sfm, gt)
    assert sim.scale == pytest.approx(s, rel=1e-9) and sim.rms < 1e-9
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    # a depth map in SfM units back-projects onto the GT points once mapped
    K = intrinsics("tiny")
    r = Renderer(procedural_scene(0))
    _, depth = r.render(K, gt["v0"], 320, 240, supersample=1)
    X_gt = backproject(depth, K, gt["v0"])
    X_sfm = backproject(depth / s, K, sfm["v0"])
    np.testing.assert_allclose(sim.apply(X_sfm), X_gt, atol=1e-6)
    np.testing.assert_allclose(camera_center(gt["v0"]), sim.apply(camera_center(sfm["v0"]))[0], atol=1e-9)


def test_sample_mesh_density_and_visibility():
    from sfm_densify.demo.evaluate import sample_mesh, visible_mask

    m = _plane_mesh([0, 0, 1], 3.0, half=1.0)  # 2 m x 2 m square at z = 3
    pts = sample_mesh(np.asarray(m.vertices), np.asarray(m.triangles), 0.02)
    assert len(pts) == pytest.approx(4.0 / 0.02**2, rel=1e-3)
    np.testing.assert_allclose(pts[:, 2], 3.0)
    assert np.all(np.abs(pts[:, :2]) <= 1.0 + 1e-12)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    _, depth = render_depth(m, K, np.eye(3, 4), 100, 100)
    seen = visible_mask(pts, [(K, np.eye(3, 4), depth)], rel_tol=1e-3)
    # the camera sees |x|, |y| < 1.5 at z = 3: the whole square (up to the pixels on its
    # border whose centre ray misses it)
    inner = np.all(np.abs(pts[:, :2]) < 0.97, axis=1)
    assert seen[inner].all() and seen.mean() > 0.95
    # points 10 cm behind the plane are occluded
    assert not visible_mask(pts + [0, 0, 0.1], [(K, np.eye(3, 4), depth)], rel_tol=1e-3).any()


# ---------------------------------------------------------------- SfM failures are loud


def test_sfm_on_featureless_images_fails_loudly(tmp_path):
    import cv2

    from sfm_densify.demo import example

    img_dir = tmp_path / "images"
    img_dir.mkdir()
    names = [f"grey_{k}.png" for k in range(3)]
    for n in names:
        cv2.imwrite(str(img_dir / n), np.full((48, 64, 3), 128, np.uint8))
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    (tmp_path / "m").mkdir()
    with pytest.raises(RuntimeError, match="SfM failed"):
        example._run_sfm(tmp_path / "db.db", img_dir, names, K, tmp_path / "m", 1, 0)


def test_too_few_registered_images_fails_loudly(tmp_path, monkeypatch):
    from sfm_densify.demo import example

    class FewRegistered:
        def num_reg_images(self):
            return 2

    monkeypatch.setitem(example.SCENES, "tiny", example.SceneSpec(n_views=4, width=64, height=48,
                                                                  arc_deg=40.0, supersample=1))
    monkeypatch.setattr(example, "_run_sfm", lambda *a, **k: FewRegistered())
    with pytest.raises(RuntimeError, match=r"registered only 2 of 4 rendered images"):
        example.build_example(tmp_path / "ex", scene="tiny")
    # nothing marks the folder as a finished example
    assert not (tmp_path / "ex" / "gt" / "cameras.json").exists()
    with pytest.raises(FileNotFoundError):
        example.ExampleScene.at(tmp_path / "ex")
