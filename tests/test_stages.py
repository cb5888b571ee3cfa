"""The public stages: depth and fusion apart give what run gives; fusion of a bare folder."""

import json
import shutil

import numpy as np
import pytest

import sfm_densify
from scenes import plane_project
from sfm_densify import DensifyConfig, depth_stage, fuse_stage
from sfm_densify.errors import DensifyError
from sfm_densify.report import read_view_records


@pytest.fixture
def plane(tmp_path):
    return plane_project(tmp_path / "scene", model="SIMPLE_RADIAL")


def test_fuse_stage_on_a_depth_stage_folder_equals_run(plane, tmp_path):
    cfg = DensifyConfig.from_preset("default")
    whole = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "run", config=cfg, progress=False)
    d = depth_stage(cfg, plane.sparse_dir, plane.image_dir, tmp_path / "staged", progress=False)
    assert not (tmp_path / "staged" / "fused.ply").exists()
    assert set(d.views) == set(plane.names) and all(r.status == "done" for r in d.views.values())
    f = fuse_stage(cfg, tmp_path / "staged", progress=False)
    assert f.fused_ply.read_bytes() == whole.fused_ply.read_bytes()
    assert f.mesh_ply.read_bytes() == whole.mesh_ply.read_bytes()
    assert f.summary["fused_points"] == whole.report["fusion"]["fused_points"] > 500
    # one JSON line per view, written as each finished; report.json holds totals and settings only
    records = read_view_records(tmp_path / "staged" / "views.jsonl")
    assert list(records) == plane.names
    rep = json.loads((tmp_path / "staged" / "report.json").read_text())
    assert set(rep) == {"units", "scale", "scene", "settings", "depth", "fusion"}
    assert "views" not in rep and "rel_sum" not in json.dumps(rep)
    # a second fusion with other fusion options needs no depth run
    g = fuse_stage(cfg.with_options(weight_threshold=0.5, mesh=False), tmp_path / "staged", progress=False)
    assert g.mesh_ply is None and g.summary["fused_points"] > f.summary["fused_points"]


def test_fuse_stage_on_a_bare_folder_derives_its_settings(plane, tmp_path):
    run = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "run", progress=False)
    bare = tmp_path / "bare"
    (bare / "depth").mkdir(parents=True)
    shutil.copy(tmp_path / "run" / "cameras.json", bare / "cameras.json")
    for name in plane.names:
        shutil.copy(run.depth_path(name), bare / "depth" / f"{name}.npy")
    f = fuse_stage(None, bare, progress=False)
    assert f.summary["params_from"].startswith("the depth maps")
    assert f.summary["consistency_views"] == 4
    assert all(v["unchecked"] == 1.0 for v in f.summary["per_view"].values())  # no neighbours known
    # the voxel follows the same rule (2 pixels at the median depth) from the depth maps
    v_run = run.report["fusion"]["params"]["voxel_size"]
    assert f.summary["params"]["voxel_size"] == pytest.approx(v_run, rel=0.05)
    import open3d as o3d
    pts = np.asarray(o3d.io.read_point_cloud(str(f.fused_ply)).points)
    assert len(pts) > 500 and np.percentile(np.abs(pts[:, 2] - plane.plane_z), 95) < v_run


def test_fuse_stage_needs_cameras(tmp_path):
    (tmp_path / "depth").mkdir()
    with pytest.raises(DensifyError, match="cameras.json: missing"):
        fuse_stage(None, tmp_path)


def test_in_memory_reconstruction(plane, tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(plane.sparse_dir))
    a = sfm_densify.densify(rec, plane.image_dir, tmp_path / "mem", progress=False, mesh=False)
    b = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "path", progress=False, mesh=False)
    for name in plane.names:
        assert np.load(a.depth_path(name)).tobytes() == np.load(b.depth_path(name)).tobytes()
    sig = json.loads((tmp_path / "mem" / "run.json").read_text())["inputs"]
    assert len(sig["reconstruction_sha256"]) == 64
