"""Ecosystem outputs (--export colmap,3dgs,nerfstudio), read back with the readers those tools use."""

import json

import cv2
import numpy as np
import pycolmap
import pytest
from scenes import plane_project

import sfm_densify
from sfm_densify.errors import ConfigError
from sfm_densify.formats import (NERFSTUDIO_APPLIED_TRANSFORM, decode_colmap_array, encode_colmap_array,
                                 inverse_depth_png, normals_from_depth)
from sfm_densify.geometry import camera_center


def test_colmap_array_format_is_what_pycolmap_reads(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 5, (7, 11)).astype(np.float32)
    normals = rng.normal(size=(7, 11, 3)).astype(np.float32)
    (tmp_path / "d.bin").write_bytes(encode_colmap_array(depth))
    (tmp_path / "n.bin").write_bytes(encode_colmap_array(normals))
    dm, nm = pycolmap.DepthMap(), pycolmap.NormalMap()
    dm.read(str(tmp_path / "d.bin"))
    nm.read(str(tmp_path / "n.bin"))
    np.testing.assert_array_equal(dm.to_array(), depth)
    # COLMAP's Mat stores channel planes (slice * W * H + row * W + col, as read_write_dense.py
    # reads them); pycolmap 4.2's to_array hands out that buffer shaped (H, W, 3) without
    # reordering it, so its raw values are our planes in order
    np.testing.assert_array_equal(nm.to_array().ravel(), np.transpose(normals, (2, 0, 1)).ravel())
    np.testing.assert_array_equal(decode_colmap_array(encode_colmap_array(normals)), normals)


def test_normals_of_a_tilted_plane_face_the_camera():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    v, u = np.mgrid[0:60, 0:80] + 0.5
    x, y = (u - 40) / 100, (v - 30) / 100
    # plane z = 4 + 0.5 x_cam: depth = 4 / (1 - 0.5 x)
    depth = (4 / (1 - 0.5 * x)).astype(np.float32)
    n = normals_from_depth(depth, K)
    expect = np.array([0.5, 0, -1]) / np.linalg.norm([0.5, 0, -1])
    inner = n[2:-2, 2:-2].reshape(-1, 3)
    assert np.degrees(np.arccos(np.clip(inner @ expect, -1, 1))).max() < 0.1
    assert np.all(n[0] == 0) and np.all(n[:, -1] == 0)
    del y


def test_inverse_depth_png_decodes_as_3dgs_reads_it():
    depth = np.linspace(1.0, 10.0, 1000, dtype=np.float32).reshape(20, 50)
    depth[0, :5] = 0
    png, scale = inverse_depth_png(depth)
    inv = png.astype(np.float64) / 2**16 * scale
    ok = depth > 0
    # everything but the clipped top 0.1% decodes to the inverse depth within one quantum
    rel = np.abs(inv[ok] * depth[ok] - 1)
    assert np.mean(rel < 2e-4) > 0.99
    assert np.all(png[~ok] == 0)


def test_unknown_export_format_names_the_option():
    with pytest.raises(ConfigError, match="export.*'ply2'"):
        sfm_densify.DensifyConfig.from_preset("fast", export="colmap,ply2")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("formats")
    p = plane_project(root / "scene", model="SIMPLE_RADIAL", n_views=4, n_points=400)
    r = sfm_densify.densify(p.sparse_dir, p.image_dir, root / "out", preset="fast", mesh=False, progress=False,
                            export="colmap,3dgs,nerfstudio", gs_points=500)
    return p, r


def test_colmap_workspace_reads_back_exactly(exported):
    p, r = exported
    ws = r.out_dir / "colmap"
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    assert sorted(im.name for im in rec.images.values()) == sorted(p.names)
    cams = json.loads((r.out_dir / "cameras.json").read_text())
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model.name == "PINHOLE"
        np.testing.assert_allclose(cam.calibration_matrix(), cams[im.name]["K"])
        np.testing.assert_allclose(im.cam_from_world().matrix(), cams[im.name]["cam_from_world"], atol=1e-9)
        dm = pycolmap.DepthMap()
        dm.read(str(ws / "stereo" / "depth_maps" / f"{im.name}.geometric.bin"))
        np.testing.assert_array_equal(dm.to_array(), np.load(r.depth_path(im.name)))
        n = decode_colmap_array((ws / "stereo" / "normal_maps" / f"{im.name}.geometric.bin").read_bytes())
        nm = pycolmap.NormalMap()
        nm.read(str(ws / "stereo" / "normal_maps" / f"{im.name}.geometric.bin"))
        assert (nm.width, nm.height) == (cam.width, cam.height)
        # the plane z_world = const: its normal in the camera frame is R @ (0, 0, -1) (facing the camera)
        R = im.cam_from_world().rotation.matrix()
        expect = R @ np.array([0, 0, -1.0])
        good = np.linalg.norm(n, axis=2) > 0.5
        assert good.mean() > 0.5
        ang = np.degrees(np.arccos(np.clip(n[good] @ expect, -1, 1)))
        assert np.median(ang) < 1.0
        img = cv2.imread(str(ws / "images" / im.name))
        assert img.shape[:2] == (cam.height, cam.width)
    assert (ws / "stereo" / "fusion.cfg").read_text().split() == p.names
    assert len((ws / "stereo" / "patch-match.cfg").read_text().splitlines()) == 2 * len(p.names)
    # fused.ply.vis: one entry per point of colmap/fused.ply, each image index valid
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(ws / "fused.ply")).points)
    data = (ws / "fused.ply.vis").read_bytes()
    n = int(np.frombuffer(data[:8], "<u8")[0])
    assert n == len(pts) > 0
    vals = np.frombuffer(data[8:], "<u4")
    i, counts = 0, []
    while i < len(vals):
        c = int(vals[i])
        idx = vals[i + 1:i + 1 + c]
        assert np.all(idx < len(p.names))
        counts.append(c)
        i += 1 + c
    assert len(counts) == n and np.mean(np.array(counts) >= 1) > 0.95


def test_3dgs_depths_and_params(exported):
    p, r = exported
    gs = r.out_dir / "3dgs"
    params = json.loads((gs / "sparse" / "0" / "depth_params.json").read_text())
    assert sorted(params) == sorted(n.rsplit(".", 1)[0] for n in p.names)
    scales = [v["scale"] for v in params.values()]
    # one quantum for all views, so no view's scale is far from the median (3DGS drops those)
    assert max(scales) == min(scales)
    for name in p.names:
        key = name.rsplit(".", 1)[0]
        assert params[key]["offset"] == 0 and params[key]["med_scale"] == pytest.approx(np.median(scales))
        png = cv2.imread(str(gs / "depths" / f"{key}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        inv = png.astype(np.float64) / 2**16 * params[key]["scale"]
        d = np.load(r.depth_path(name))
        ok = (d > 0) & (png < 65535)
        np.testing.assert_allclose(inv[ok] * d[ok], 1.0, atol=5e-4)
    rec = pycolmap.Reconstruction(str(gs / "sparse" / "0"))
    assert 0 < len(rec.points3D) <= 500 and len(rec.images) == len(p.names)
    # the points lie on the plane z = plane_z
    z = np.array([pt.xyz[2] for pt in rec.points3D.values()])
    assert np.median(np.abs(z - p.plane_z)) < 0.02 * p.plane_z


def test_nerfstudio_transforms_and_depths(exported):
    p, r = exported
    ns = r.out_dir / "nerfstudio"
    doc = json.loads((ns / "transforms.json").read_text())
    assert len(doc["frames"]) == len(p.names)
    A = np.array(doc["applied_transform"])
    np.testing.assert_array_equal(A, NERFSTUDIO_APPLIED_TRANSFORM)
    cams = json.loads((r.out_dir / "cameras.json").read_text())
    for fr in doc["frames"]:
        name = fr["file_path"][len("images/"):]
        T = np.array(cams[name]["cam_from_world"])
        M = np.array(fr["transform_matrix"])
        # the camera centre, in nerfstudio's permuted world; the camera looks along -z (OpenGL)
        np.testing.assert_allclose(M[:3, 3], A[:, :3] @ camera_center(T), atol=1e-9)
        np.testing.assert_allclose(-M[:3, 2], A[:, :3] @ T[2, :3], atol=1e-9)
        assert (ns / fr["file_path"]).exists()
        mm = cv2.imread(str(ns / fr["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        d = np.load(r.depth_path(name))
        assert mm.dtype == np.uint16
        np.testing.assert_array_equal(mm, np.round(d * 1000).astype(np.uint16))
        assert fr["fl_x"] == pytest.approx(cams[name]["K"][0][0])


def test_mesh_decimation_in_the_pipeline_reports_face_counts(tmp_path):
    import open3d as o3d

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4, n_points=400)
    r = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", preset="fast", mesh_clean=True,
                            mesh_decimate=300, progress=False)
    fus = r.report["fusion"]
    mesh = o3d.io.read_triangle_mesh(str(r.mesh_ply))
    assert len(mesh.triangles) == fus["mesh_triangles"] == fus["mesh_post"]["triangles_out"] <= 300
    assert fus["mesh_post"]["triangles_in"] > 300
    z = np.asarray(mesh.vertices)[:, 2]
    assert np.median(np.abs(z - p.plane_z)) < 0.02 * p.plane_z


def test_georeferenced_scene_keeps_millimetres(tmp_path):
    """The plane project moved 4,000 km from the origin: the fused points, shifted back,
    match the unmoved run's to 1e-4 units (float32 would give ~0.5 unit steps there)."""
    import open3d as o3d

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4, n_points=400)
    offset = np.array([4.0e6, 3.0e6, 0.0])
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    for pt in rec.points3D.values():
        pt.xyz = pt.xyz + offset
    for im in rec.images.values():
        T = im.cam_from_world().matrix()
        t = T[:, 3] - T[:, :3] @ offset
        rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), t)
    far = tmp_path / "far"
    far.mkdir()
    rec.write_binary(str(far))
    # with the triangulation-angle filter on: its neighbour centres must move with the frame
    opts = dict(preset="fast", mesh=False, progress=False, min_triangulation_deg=2.0)
    a = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "near_out", **opts)
    b = sfm_densify.densify(far, p.image_dir, tmp_path / "far_out", **opts)
    assert b.report["fusion"]["origin"] != [0.0, 0.0, 0.0] and a.report["fusion"]["origin"] == [0.0, 0.0, 0.0]
    assert b"property double x" in b.fused_ply.read_bytes()[:400]
    pa = np.asarray(o3d.io.read_point_cloud(str(a.fused_ply)).points)
    pb = np.asarray(o3d.io.read_point_cloud(str(b.fused_ply)).points) - offset
    assert len(pa) > 0 and abs(len(pa) - len(pb)) <= 0.01 * len(pa)
    assert np.median(np.abs(pb[:, 2] - p.plane_z)) < 0.02 * p.plane_z
    # same surface: every moved point has an unmoved one within a tenth of a voxel
    from scipy.spatial import cKDTree

    voxel = a.report["fusion"]["params"]["voxel_size"]
    dist, _ = cKDTree(pa).query(pb)
    assert np.quantile(dist, 0.99) < 0.1 * voxel


def test_preview_sheet_and_dense_reconstruction(tmp_path):
    from sfm_densify.preview import depth_colormap, render_points

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4, n_points=400)
    r = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", preset="fast", mesh=False,
                            progress=False)
    sheet = cv2.imread(str(r.out_dir / "preview.jpg"))
    # 4 view rows and a row of two cloud renders, each 180 px high with 4 px gaps
    assert sheet.shape[0] == 5 * 180 + 4 * 4
    rec = r.dense_reconstruction()
    n = r.report["fusion"]["fused_points"]
    assert len(rec.points3D) == n and len(rec.images) == len(p.names)
    z = np.array([pt.xyz[2] for pt in rec.points3D.values()])
    assert np.median(np.abs(z - p.plane_z)) < 0.02 * p.plane_z
    assert len(r.dense_reconstruction(max_points=100).points3D) == 100
    # the render puts a point where its camera projects it
    K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    T = np.hstack([np.eye(3), np.zeros((3, 1))])
    img = render_points(np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]]), np.array([[1, 0, 0], [0, 0, 1.0]]), K, T,
                        30, 40, radius=0)
    assert tuple(img[15, 20]) == (255, 0, 0)  # the nearer (red) point wins the pixel
    assert (img == 255).all(axis=2).sum() == 30 * 40 - 1
    cm = depth_colormap(np.array([[1.0, 2.0, 0.0]]))
    assert tuple(cm[0, 2]) == (0, 0, 0) and not np.array_equal(cm[0, 0], cm[0, 1])
