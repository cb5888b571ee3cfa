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
