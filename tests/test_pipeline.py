"""The pipeline on analytic COLMAP projects: depth against ground truth, bad input, resume."""

import json
import os
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

import sfm_densify
from scenes import plane_depth, plane_project
from sfm_densify.errors import ConfigError, DensifyError, EmptyResultError, ModelNotFoundError, SceneError
from sfm_densify.refine import PassThroughRefiner
from sfm_densify.report import read_view_records
from sfm_densify.scene import iter_views, read_reconstruction


def _gt(project, name):
    rec = read_reconstruction(project.sparse_dir)
    view = [v for v, n, _ in iter_views(rec) if n == name][0]
    return view, plane_depth(view.K, view.cam_from_world, view.width, view.height, project.plane_z)


@pytest.fixture
def plane(tmp_path):
    return plane_project(tmp_path / "scene", model="SIMPLE_RADIAL")


def test_plane_depth_of_the_fast_path(plane, tmp_path):
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "fast", preset="fast", progress=False)
    for name in plane.names:
        view, gt = _gt(plane, name)
        d = np.load(res.depth_path(name))
        m = d > 0
        assert m.mean() > 0.95 and np.median(np.abs(d[m] / gt[m] - 1)) < 1e-3
        assert np.abs(d[m] / gt[m] - 1).max() < 0.02


def test_plane_depth_and_outputs(plane, tmp_path):
    """The default preset (with the multi-view stage) on a textured plane with exact SfM points."""
    out = tmp_path / "out"
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, holdout_fraction=0.1)
    assert res.report["depth"]["done"] == len(plane.names)
    for name in plane.names:
        view, gt = _gt(plane, name)
        d = np.load(res.depth_path(name))
        assert d.dtype == np.float32 and d.shape == (view.height, view.width)
        m = d > 0
        assert m.mean() > 0.95  # all but the corners beyond the triangulation
        err = np.abs(d[m] / gt[m] - 1)
        # the multi-view stage keeps the exact input but at a few pixels of this 96 x 72
        # view (48 x 36 at its working resolution), where smooth texture is ambiguous
        assert np.median(err) < 1e-3 and np.percentile(err, 99) < 0.02 and err.max() < 0.15
        # the 16-bit PNG holds the same depth at its documented quantum
        import cv2
        png = cv2.imread(str(out / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        unit = json.loads((out / "depth" / "png_scale.json").read_text())["depth_unit"]
        assert png.dtype == np.uint16
        np.testing.assert_allclose(png * unit, d, atol=unit)
    # output cameras: a COLMAP model of undistorted PINHOLE views with the same poses
    rec_out = pycolmap.Reconstruction(str(out / "sparse"))
    assert {c.model.name for c in rec_out.cameras.values()} == {"PINHOLE"}
    assert rec_out.num_images() == len(plane.names)
    # fused points lie on the plane z = 5
    import open3d as o3d
    pts = np.asarray(o3d.io.read_point_cloud(str(res.fused_ply)).points)
    assert len(pts) > 500
    assert np.percentile(np.abs(pts[:, 2] - plane.plane_z), 95) < res.report["fusion"]["params"]["voxel_size"]
    assert res.mesh_ply.exists()
    held = res.report["depth"]["heldout"]
    assert held["predicted"] > 20 and held["rel"] < 0.01 and held["delta1"] == 1.0


def test_scale_gives_metres(plane, tmp_path):
    a = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "a", progress=False, mesh=False)
    b = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "b", progress=False, mesh=False,
                            scale=0.25)
    da, db = np.load(a.depth_path(plane.names[0])), np.load(b.depth_path(plane.names[0]))
    np.testing.assert_allclose(db, da * 0.25, rtol=1e-6)
    assert b.report["units"] == "metres"
    cams = json.loads((tmp_path / "b" / "cameras.json").read_text())
    ca = json.loads((tmp_path / "a" / "cameras.json").read_text())
    n = plane.names[1]
    np.testing.assert_allclose(np.array(cams[n]["cam_from_world"])[:, 3], np.array(ca[n]["cam_from_world"])[:, 3] * 0.25)


def test_same_input_same_output(plane, tmp_path):
    a = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "a", progress=False)
    b = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "b", progress=False)
    for name in plane.names:
        assert np.load(a.depth_path(name)).tobytes() == np.load(b.depth_path(name)).tobytes()
    assert a.fused_ply.read_bytes() == b.fused_ply.read_bytes()
    assert a.mesh_ply.read_bytes() == b.mesh_ply.read_bytes()


def test_missing_and_corrupt_images_are_skipped(plane, tmp_path):
    os.remove(plane.image_dir / plane.names[0])
    (plane.image_dir / plane.names[1]).write_bytes(b"not an image at all")
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "out", progress=False)
    v = res.views
    assert v[plane.names[0]].skipped and "image file not found" in v[plane.names[0]].reason
    assert plane.names[0] in v[plane.names[0]].reason
    assert v[plane.names[1]].skipped and "cannot decode" in v[plane.names[1]].reason
    assert res.report["depth"]["skipped_views"] == {n: v[n].reason for n in plane.names[:2]}
    assert res.report["depth"]["done"] == len(plane.names) - 2
    assert not res.depth_path(plane.names[0]).exists()


def test_views_with_too_few_points_are_skipped(tmp_path):
    p = plane_project(tmp_path / "s", n_points=400)
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    # leave image 1 with one observation and image 2 with none
    for image_id, keep in ((1, 1), (2, 0)):
        im = rec.images[image_id]
        obs = [i for i, q in enumerate(im.points2D) if q.has_point3D()]
        for i in obs[keep:]:
            rec.delete_observation(image_id, i)
    rec.write_binary(str(p.sparse_dir))
    res = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", progress=False)
    assert res.views[p.names[0]].skipped and res.views[p.names[0]].sparse_points == 1
    assert res.views[p.names[1]].skipped and "0 SfM point" in res.views[p.names[1]].reason
    assert res.report["depth"]["done"] == len(p.names) - 2


def test_nan_in_model(tmp_path):
    p = plane_project(tmp_path / "s")
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    pid = next(iter(rec.points3D.keys()))
    rec.points3D[pid].xyz = np.array([np.nan, 0.0, np.inf])
    rec.write_binary(str(p.sparse_dir))
    res = sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", progress=False)
    assert res.report["depth"]["done"] == len(p.names)
    for name in p.names:
        assert np.isfinite(np.load(res.depth_path(name))).all()
    # a camera with NaN parameters: every view of it is skipped with the reason
    cam = rec.cameras[1]
    cam.params = np.array([np.nan, 48.0, 36.0, 0.0])
    rec.write_binary(str(p.sparse_dir))
    with pytest.raises(EmptyResultError, match="no usable view"):
        sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out2", progress=False)
    records = read_view_records(tmp_path / "out2" / "views.jsonl")
    assert len(records) == len(p.names) and all("non-finite" in r.reason for r in records.values())
    rep = json.loads((tmp_path / "out2" / "report.json").read_text())
    assert rep["depth"]["done"] == 0 and rep["depth"]["skipped"] == len(p.names)


def test_previous_run_and_resume(plane, tmp_path):
    out = tmp_path / "out"

    class Interrupt(Exception):
        pass

    class FailingRefiner(PassThroughRefiner):
        calls = 0

        def refine(self, *a):
            FailingRefiner.calls += 1
            if FailingRefiner.calls == 3:
                raise Interrupt()
            return super().refine(*a)

    with pytest.raises(Interrupt):
        sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, refiner=FailingRefiner())
    done = sorted(p for p in (out / "depth").glob("*.npy"))
    assert len(done) == 2
    assert not list(out.rglob("*.tmp*")), "no temporary file is left behind"
    mtimes = {p: p.stat().st_mtime_ns for p in done}
    # the same options (the refiner is named "none" either way) resume: finished views are reused
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False)
    assert res.report["depth"]["resumed"] == 2 and res.report["depth"]["done"] == len(plane.names)
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())
    # other options on the same folder: a clear error, nothing lost
    with pytest.raises(DensifyError, match="previous run with other options.*lam"):
        sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, lam=5.0)
    assert all(p.exists() for p in done)
    # --overwrite starts afresh
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, lam=5.0, overwrite=True)
    assert res.report["depth"]["resumed"] == 0


def test_foreign_output_folder_is_refused(plane, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "fused.ply").write_text("someone else's file")
    for overwrite in (False, True):
        with pytest.raises(DensifyError, match="fused.ply that sfm-densify did not record as its own"):
            sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, overwrite=overwrite)
        assert (out / "fused.ply").read_text() == "someone else's file"


def test_bad_input_errors_name_the_file(tmp_path):
    (tmp_path / "imgs").mkdir()
    with pytest.raises(SceneError, match="not a COLMAP model"):
        sfm_densify.densify(tmp_path / "imgs", tmp_path / "imgs", tmp_path / "out", progress=False)
    p = plane_project(tmp_path / "s")
    with pytest.raises(SceneError, match="nowhere: image folder not found"):
        sfm_densify.densify(p.sparse_dir, tmp_path / "nowhere", tmp_path / "out", progress=False)
    with pytest.raises(ConfigError, match=r"unknown option.*'voxelsize' \(did you mean 'voxel_size'\?\)"):
        sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / "out", progress=False, voxelsize=1)


def test_png_writing_survives_pycolmap_first(plane, tmp_path):
    """The whole pipeline, PNGs included, in a process that imported pycolmap before cv2.

    In that order cv2.imwrite, zlib.compress and numba's first compilation abort (the
    cause is in sfm_densify.imageio); our writer and the JIT must not.
    """
    out = tmp_path / "out"
    code = (
        "import sys, pycolmap, cv2, numpy as np\n"
        "import sfm_densify\n"
        "from sfm_densify.imageio import decode_stored_png\n"
        "res = sfm_densify.densify(sys.argv[1], sys.argv[2], sys.argv[3], progress=False)\n"
        "import json, pathlib\n"
        "unit = json.loads((pathlib.Path(sys.argv[3]) / 'depth' / 'png_scale.json').read_text())['depth_unit']\n"
        "for name in res.views:\n"
        "    d = np.load(res.depth_path(name))\n"
        "    png = decode_stored_png((pathlib.Path(sys.argv[3]) / 'depth' / (name + '.png')).read_bytes())\n"
        "    assert png.dtype == np.uint16 and np.abs(png * unit - d).max() <= unit\n"
        "print('ok', len(res.views))\n"
    )
    # a cold numba cache: numba's JIT compresses symbol-name summaries with zlib, which in
    # this order aborted too (sfm_densify.imageio.guard_numba_mangling)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba_cache")}
    r = subprocess.run([sys.executable, "-c", code, str(plane.sparse_dir), str(plane.image_dir), str(out)],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["ok", str(len(plane.names))]
    assert "pycolmap was imported before sfm_densify" in r.stderr
    # that order is detected: the PNGs are written with stored blocks (2 bytes per depth pixel)
    name0 = plane.names[0]
    stored = (out / "depth" / f"{name0}.png").stat().st_size
    assert stored > 2 * 71 * 96
    # and with sfm_densify imported first, zlib is safe and the same PNG is compressed
    code2 = ("import sfm_densify, pycolmap, sys, pathlib, numpy as np\n"
             "from sfm_densify.imageio import zlib_is_safe, encode_png, decode_png\n"
             "from sfm_densify.export import encode_depth_png\n"
             "d = np.load(sys.argv[1]); u = float(sys.argv[2]); b = encode_depth_png(d, u)\n"
             "import zlib; zlib.compress(b'x' * 100000)\n"
             "print(zlib_is_safe(), len(b), int(np.abs(decode_png(b) * u - d).max() <= u))\n")
    import json as _json

    unit = _json.loads((out / "depth" / "png_scale.json").read_text())["depth_unit"]
    r = subprocess.run([sys.executable, "-c", code2, str(out / "depth" / f"{name0}.npy"), str(unit)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    safe, size, exact = r.stdout.split()
    assert safe == "True" and exact == "1" and int(size) < stored
    # and a standard reader (cv2 first, the safe order) reads the same values
    check = (
        "import cv2, sys, numpy as np\n"
        "a = cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED)\n"
        "b = cv2.imread(sys.argv[2], cv2.IMREAD_UNCHANGED)\n"
        "print(a.dtype, a.shape, b.dtype, int(b.max()))\n"
    )
    name = plane.names[0]
    r = subprocess.run([sys.executable, "-c", check, str(out / "depth" / f"{name}.png"),
                        str(out / "confidence" / f"{name}.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("uint16 (71, 96) uint8 ")
    assert 128 <= int(r.stdout.split()[-1]) <= 255  # confidence 0-255: the views agree


def test_model_environment_variables(plane, tmp_path, monkeypatch):
    monkeypatch.setenv("SFM_DENSIFY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("SFM_DENSIFY_PRIOR_MODEL", "no-such-model")
    with pytest.raises(ModelNotFoundError, match="no-such-model") as info:
        sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "a", progress=False)
    assert str(tmp_path / "cache") in str(info.value)  # says where it looked
    # an explicit choice wins over the environment
    res = sfm_densify.densify(plane.sparse_dir, plane.image_dir, tmp_path / "b", progress=False,
                              prior="planar", mesh=False)
    assert res.report["depth"]["done"] == len(plane.names)


def test_the_prior_reaches_past_the_sfm_points_only_where_the_photos_confirm_it(tmp_path):
    """A textured plane whose SfM points cover only its centre: with the multi-view stage,
    pixels farther than --planar-extrapolation from the points' triangulation get the
    plane's depth where the source views confirm it, and the confirmed ones are right; a
    band painted plain grey in every photo (nothing to confirm) gets none."""
    from sfm_densify.export import write_bytes
    from sfm_densify.imageio import encode_png, read_png, read_rgb

    p = plane_project(tmp_path / "scene", model="PINHOLE", n_views=4, width=240, height=180, n_points=800)
    rec = pycolmap.Reconstruction(str(p.sparse_dir))
    for pid in [i for i, pt in rec.points3D.items() if abs(pt.xyz[0]) > 0.8 or abs(pt.xyz[1]) > 0.6]:
        rec.delete_point3D(pid)
    rec.write_binary(str(p.sparse_dir))
    plain = slice(150, 180)  # the bottom rows, beyond the points in every view
    for name in p.names:
        rgb = read_rgb(p.image_dir / name)
        rgb[plain] = 128
        write_bytes(p.image_dir / name, encode_png(rgb))
    runs = {x: sfm_densify.densify(p.sparse_dir, p.image_dir, tmp_path / f"reach_{x}", progress=False, mesh=False,
                                   mv_extrapolation=x) for x in (0.0, 0.15)}
    from sfm_densify.priors import PlanarPrior
    from sfm_densify.sparse import observations, sparse_depth_from_observations

    rec = read_reconstruction(p.sparse_dir)
    gained = beyond_px = 0
    for name in p.names:
        view, gt = _gt(p, name)
        sparse = sparse_depth_from_observations(observations(rec, view), view.height, view.width)
        dist = PlanarPrior().predict(None, sparse.depth).extrapolation
        beyond = dist > 0.03 * np.hypot(view.height, view.width)
        near, far = (np.load(runs[x].depth_path(name)) for x in (0.0, 0.15))
        assert not np.any(near[beyond] > 0)  # without it, nothing there
        np.testing.assert_array_equal(far[~beyond] > 0, near[~beyond] > 0)  # within reach, the same pixels
        kept = beyond & (far > 0)
        assert kept.sum() > 1000
        err = np.abs(far[kept] / gt[kept] - 1)
        assert np.percentile(err, 95) < 0.02 and np.median(err) < 5e-3
        assert not np.any(far[dist > 0.15 * np.hypot(view.height, view.width) + 1] > 0)
        # every pixel kept beyond the 3% has the photometric score the rule asks for
        score = read_png(runs[0.15].out_dir / "photometric" / f"{name}.png")
        assert score[kept].min() >= np.floor(0.7 * 255)
        inner = slice(plain.start + 10, plain.stop)  # its edge rows: windows reaching the texture (4 rows)
        assert beyond[inner].all() and not np.any(far[inner] > 0)
        gained += int(kept.sum())
        beyond_px += int((beyond & (dist <= 0.15 * np.hypot(view.height, view.width)))[:plain.start].sum())
    assert beyond_px > 0.2 * len(p.names) * 240 * 180  # the points leave much of each view bare
    assert gained > 0.8 * beyond_px


@pytest.mark.parametrize("preset", ["fast", "default"])
def test_a_point_seen_through_the_surface_does_not_bend_the_depth(tmp_path, preset):
    """A 2-image point 3x farther than the textured plane around it (a reflection, a
    mismatch) is dropped: the depth where view 0 sees it stays the plane's."""
    c0, on_plane = np.array([-0.6, 0.0, 0.0]), np.array([-0.4, 0.1, 5.0])
    far = c0 + 3.0 * (on_plane - c0)  # on view 0's ray through on_plane, 3x its depth
    plane = plane_project(tmp_path / "scene", model="PINHOLE", extra_points=((far, (0, 1)),))
    view, gt = _gt(plane, "view_00.png")
    T = view.cam_from_world
    xc = T[:, :3] @ on_plane + T[:, 3]
    col, row = (view.K @ (xc / xc[2]))[:2].astype(int)
    errors = {}
    for ratio in (2.0, 0.0):
        out = tmp_path / f"out_{ratio}"
        sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, preset=preset, progress=False, mesh=False,
                            behind_surface_ratio=ratio)
        depth = np.load(out / "depth" / "view_00.png.npy")
        errors[ratio] = abs(depth[row, col] / gt[row, col] - 1)
        dropped = {n: r.behind_surface for n, r in read_view_records(out / "views.jsonl").items()}
        assert dropped == ({"view_00.png": 1, "view_01.png": 1, "view_02.png": 0, "view_03.png": 0} if ratio
                           else {n: 0 for n in plane.names})
    assert errors[2.0] < 0.02
    assert errors[0.0] > 0.2  # the point would have pulled it away
