"""Model and image selection: several models in one sparse folder, --model-index, --image-list."""

import json

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from scenes import plane_depth, plane_project

import sfm_densify
from sfm_densify.errors import ConfigError, SceneError
from sfm_densify.scene import find_model_dir


@pytest.fixture
def two_models(tmp_path):
    """sparse/0: the plane project's model (4 images, 400 points); sparse/1: the same with
    its first 150 points deleted (250 points)."""
    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4, n_points=400)
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    for pid in sorted(rec.points3D.keys())[:150]:
        rec.delete_point3D(pid)
    second = p.sparse_dir.parent / "1"
    second.mkdir()
    rec.write_binary(str(second))
    return p


def test_several_models_are_refused_with_a_listing(two_models):
    sparse = two_models.sparse_dir.parent
    with pytest.raises(SceneError) as err:
        find_model_dir(sparse)
    msg = str(err.value)
    assert "holds 2 models" in msg and "0/ (4 images, 400 points)" in msg and "1/ (4 images, 250 points)" in msg
    assert "--model-index" in msg
    assert find_model_dir(sparse, 1) == sparse / "1"
    with pytest.raises(SceneError, match="no model 2/"):
        find_model_dir(sparse, 2)
    with pytest.raises(SceneError, match="is itself a COLMAP model"):
        find_model_dir(sparse / "0", 0)


def test_model_index_picks_the_second_model(two_models, tmp_path):
    sparse = two_models.sparse_dir.parent
    with pytest.raises(SceneError, match="holds 2 models"):
        sfm_densify.densify(sparse, two_models.image_dir, tmp_path / "out0", preset="fast", progress=False)
    assert not (tmp_path / "out0" / "depth").exists()  # refused before anything was written
    r = sfm_densify.densify(sparse, two_models.image_dir, tmp_path / "out", preset="fast", model_index=1,
                            mesh=False, progress=False)
    assert r.report["depth"]["done"] == 4
    run = json.loads((r.out_dir / "run.json").read_text())
    assert json.dumps(run).count(str((sparse / "1").resolve())) >= 1
    # the views were densified from the second model: no two views share more than its 250 points
    stats = json.loads((r.out_dir / "scene_stats.json").read_text())
    shared = [n for nbrs in stats["neighbours"].values() for _, n in nbrs]
    assert max(shared) <= 250 < 383


def test_image_list_densifies_exactly_the_listed_images(two_models, tmp_path):
    names = two_models.names
    lst = tmp_path / "list.txt"
    lst.write_text(f"# two of four\n{names[2]}\n\n{names[0]}  # first\n{names[2]}\n")
    r = sfm_densify.densify(two_models.sparse_dir, two_models.image_dir, tmp_path / "out", preset="fast",
                            image_list=str(lst), mesh=False, progress=False)
    written = sorted(p.name[: -len(".npy")] for p in (r.out_dir / "depth").glob("*.npy"))
    assert written == sorted([names[0], names[2]])
    assert r.report["depth"]["done"] == 2
    # the depth is right for a listed view: the plane at its known depth
    rec = pycolmap.Reconstruction(str(two_models.sparse_dir))
    im = next(i for i in rec.images.values() if i.name == names[0])
    cam = rec.cameras[im.camera_id]
    gt = plane_depth(cam.calibration_matrix(), im.cam_from_world().matrix(), cam.width, cam.height,
                     two_models.plane_z)
    d = np.load(r.depth_path(names[0]))
    assert (d > 0).mean() > 0.5
    assert np.median(np.abs(d[d > 0] / gt[d > 0] - 1)) < 0.01
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{names[1]}\nnot_there.png\n")
    with pytest.raises(ConfigError, match="not_there.png"):
        sfm_densify.densify(two_models.sparse_dir, two_models.image_dir, tmp_path / "out2", preset="fast",
                            image_list=str(bad), progress=False)
    assert not (tmp_path / "out2" / "depth").exists()


def test_cli_model_index_and_image_list(two_models, tmp_path):
    from sfm_densify_cli.main import cli

    sparse = two_models.sparse_dir.parent
    r = CliRunner().invoke(cli, ["run", str(sparse), str(two_models.image_dir), str(tmp_path / "o"), "--preset",
                                 "fast"])
    assert r.exit_code != 0 and isinstance(r.exception, SceneError) and "holds 2 models" in str(r.exception)
    lst = tmp_path / "l.txt"
    lst.write_text(two_models.names[1] + "\n")
    r = CliRunner().invoke(cli, ["depth", str(sparse), str(two_models.image_dir), str(tmp_path / "o"), "--preset",
                                 "fast", "--model-index", "0", "--image-list", str(lst)])
    assert r.exit_code == 0, r.output
    assert [p.name for p in (tmp_path / "o" / "depth").glob("*.npy")] == [two_models.names[1] + ".npy"]


def test_masks_blank_their_half_in_every_depth_map_and_in_the_cloud(tmp_path):
    import open3d as o3d

    from sfm_densify.imageio import encode_png

    p = plane_project(tmp_path / "scene", model="SIMPLE_RADIAL", n_views=4, n_points=400)
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    masks = tmp_path / "masks"
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        m = np.full((cam.height, cam.width), 255, np.uint8)
        m[:, : cam.width // 2] = 0  # ignore the left half
        (masks / (im.name + ".png")).parent.mkdir(parents=True, exist_ok=True)
        (masks / (im.name + ".png")).write_bytes(encode_png(m))
    full = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "full", preset="fast", mesh=False,
                               progress=False)
    half = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "half", preset="fast", mask_dir=str(masks),
                               mesh=False, progress=False)
    for name in p.names:
        d = np.load(half.depth_path(name))
        w = d.shape[1]
        # the undistorted grid moves the mask's edge by a pixel or two near the border
        assert np.all(d[:, : w // 2 - 3] == 0), name
        assert (d[:, w // 2 + 3:] > 0).mean() > 0.8
        # the kept half keeps its depth (the SfM points of the other half are not used, so the
        # triangulation's border moves a little)
        d_full = np.load(full.depth_path(name))[:, w // 2 + 3:]
        assert (d[:, w // 2 + 3:] > 0).mean() > 0.95 * (d_full > 0).mean()
    pts_half = np.asarray(o3d.io.read_point_cloud(str(half.fused_ply)).points)
    pts_full = np.asarray(o3d.io.read_point_cloud(str(full.fused_ply)).points)
    assert 0 < len(pts_half) < 0.8 * len(pts_full)
    # every fused point lies where some view kept its pixels: in that view's right half
    out_rec = pycolmap.Reconstruction(str(half.out_dir / "sparse"))
    seen_right = np.zeros(len(pts_half), bool)
    for im in out_rec.images.values():
        cam = out_rec.cameras[im.camera_id]
        T = im.cam_from_world().matrix()
        Xc = pts_half @ T[:, :3].T + T[:, 3]
        K = cam.calibration_matrix()
        u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
        seen_right |= (Xc[:, 2] > 0) & (u >= cam.width / 2 - 4) & (u < cam.width + 1) & (v > -1) & (v < cam.height + 1)
    assert seen_right.all(), int((~seen_right).sum())


def test_a_mask_of_the_wrong_size_skips_its_view_with_the_file_named(tmp_path):
    from sfm_densify.imageio import encode_png

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=3, n_points=300)
    masks = tmp_path / "masks"
    masks.mkdir()
    (masks / (p.names[1] + ".png")).write_bytes(encode_png(np.full((10, 10), 255, np.uint8)))
    r = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", preset="fast", mask_dir=str(masks),
                            mesh=False, progress=False)
    assert r.report["depth"]["done"] == 2
    reason = r.report["depth"]["skipped_views"][p.names[1]]
    assert p.names[1] + ".png" in reason and "10x10" in reason
