"""End to end on the tiny embedded example: render -> pycolmap SfM -> densify -> score vs GT.

Bands: measured on the tiny scene (seed 0) with the default preset, over four fresh
builds of the scene (pycolmap's threaded SfM varies by a point or two): F@2% 0.783,
F@1% 0.638-0.640, P@2% 0.897-0.908, mean per-view REL 0.094, coverage 0.932. The bands
allow 0.05 below the measured F-scores and precision, 0.03 below the coverage and 10%
above the REL, so a real regression of a stage fails while SfM jitter does not.
"""

import json

import numpy as np
import pytest

import sfm_densify
from sfm_densify.demo.evaluate import Evaluator

F2_MIN = 0.783 - 0.05
F1_MIN = 0.638 - 0.05
P2_MIN = 0.897 - 0.05
REL_MAX = 0.094 * 1.10
COVERAGE_MIN = 0.932 - 0.03


@pytest.fixture(scope="module")
def densified(tiny_example, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_dense")
    result = sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, out, progress=False)
    return result


@pytest.fixture(scope="module")
def evaluator(tiny_example):
    return Evaluator(tiny_example)


def test_sfm_registered_every_view_in_the_gt_frame(tiny_example, evaluator):
    assert tiny_example.stats["registered"] == 8
    assert evaluator.sim3.n == 8
    # camera centres agree with GT after the Sim3 to well under 1 cm (scene ~ 10 m)
    assert evaluator.sim3.rms < 0.01
    # the known PINHOLE camera was kept fixed
    rec = tiny_example.load_reconstruction()
    (cam,) = rec.cameras.values()
    K = tiny_example.gt_cameras()["view_000.png"]["K"]
    np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def test_outputs_written(densified, tiny_example):
    out = densified.out_dir
    assert (out / "fused.ply").exists() and (out / "mesh.ply").exists()
    rep = json.loads((out / "report.json").read_text())
    assert rep["depth"]["done"] == 8
    for name in tiny_example.image_names():
        d = np.load(out / "depth" / f"{name}.npy")
        assert d.dtype == np.float32 and d.shape == tiny_example.gt_depth(name).shape


def test_fscore_and_depth_against_ground_truth(densified, evaluator):
    row = evaluator.output_row(densified.out_dir)
    print({k: row[k] for k in ("rel", "delta1", "coverage", "1%", "2%", "n_points")})
    assert row["2%"]["fscore"] > F2_MIN
    assert row["1%"]["fscore"] > F1_MIN
    assert row["2%"]["precision"] > P2_MIN
    assert row["rel"] < REL_MAX
    assert row["coverage"] > COVERAGE_MIN


def test_example_writes_a_preview_with_an_error_column(tiny_example):
    import cv2

    from sfm_densify.demo.example import run_example

    _, result, metrics = run_example(tiny_example.root, scene="tiny", seed=0, preset="fast", progress=False)
    sheet = cv2.imread(str(result.out_dir / "preview.jpg"))
    # 4 views of 320x240 shown 180 px high (240 px wide): image | depth | confidence | error
    assert sheet.shape[1] == 4 * 240 + 3 * 4
    assert sheet.shape[0] == 5 * 180 + 4 * 4
    error_tile = sheet[:180, 3 * 244:3 * 244 + 240, ::-1].astype(float)
    # the tile is the relative error of the first view against the ground truth, colour-mapped
    from sfm_densify.demo.evaluate import Evaluator
    from sfm_densify.preview import _fit, error_colormap

    first = next(iter(json.loads((result.out_dir / "cameras.json").read_text())))
    d = np.load(result.depth_path(first)).astype(float)
    g = Evaluator(tiny_example).gt_depths_sfm_units()[first].astype(float)
    err = np.full(d.shape, np.nan)
    ok = (d > 0) & (g > 0)
    err[ok] = np.abs(d[ok] - g[ok]) / g[ok]
    expect = _fit(error_colormap(err), 180).astype(float)
    assert np.mean(np.abs(error_tile - expect)) < 12  # JPEG-level differences only
    assert metrics["rows"]


def test_the_ground_plane_for_fusions_ground_fill_is_the_scenes_floor(densified, evaluator, tiny_example):
    """scene_stats.json's ground (SfM units), mapped to the GT frame by the Sim3, is the
    generator's floor z = 0 with its normal up (+z), not the box top that scene_planes
    finds first; the footprint holds the SfM points and not a point far outside. The
    default preset's fusion reports the share it filled per view."""
    from sfm_densify.fusion import GroundPlane

    out = densified.out_dir
    g = GroundPlane.from_record(json.loads((out / "scene_stats.json").read_text())["ground"])
    sim3 = evaluator.sim3
    n_gt = sim3.R @ g.plane[:3]
    c_gt = g.plane[3] * sim3.scale - n_gt @ sim3.t
    assert np.degrees(np.arccos(np.clip(n_gt[2], -1, 1))) < 2.0
    assert abs(c_gt) < 0.02  # metres: the plane z = -c_gt
    X = np.array([p.xyz for p in tiny_example.load_reconstruction().points3D.values()])
    inside = np.all((X @ g.basis.T) @ g.footprint[:, :2].T + g.footprint[:, 2] <= 1e-9, axis=1)
    assert inside.mean() > 0.97  # the hull of all but the outermost 1% of the SfM points
    far = X.mean(axis=0) + 10 * np.ptp(X, axis=0).max() * g.basis[0]
    assert np.any((far @ g.basis.T) @ g.footprint[:, :2].T + g.footprint[:, 2] > 0)
    per_view = json.loads((out / "report.json").read_text())["fusion"]["per_view"]
    assert all("ground_fill" in v for v in per_view.values())
