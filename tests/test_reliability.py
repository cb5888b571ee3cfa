"""Hostile and careless use: every defect of the reliability review, reproduced on small
models the tests build, and what must hold instead (README, "Faults")."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import sfm_densify
from scenes import plane_project
from sfm_densify.errors import DensifyError, EmptyResultError, SceneError
from sfm_densify.priors import PriorOutput
from sfm_densify.refine import PassThroughRefiner, RefinerOutput
from sfm_densify.report import read_view_records
from sfm_densify.workspace import Workspace

CLI = [sys.executable, "-m", "sfm_densify_cli"]


def tree_hash(root: Path, skip: Path = None) -> dict:
    """sha256 of every file below ``root`` (and the set of folders), leaving out ``skip``."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if skip is not None and (p == skip or skip in p.parents):
            continue
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def plane(tmp_path):
    return plane_project(tmp_path / "sandbox" / "proj", model="SIMPLE_RADIAL")


def _densify(plane, out, **kw):
    return sfm_densify.densify(plane.sparse_dir, plane.image_dir, out, progress=False, **kw)


# ---------------------------------------------------------------- 1. OUT = the project


def test_out_overlapping_the_inputs_is_refused_and_nothing_is_touched(plane, tmp_path):
    sandbox = tmp_path / "sandbox"
    before = tree_hash(sandbox)
    proj = plane.root
    for out in (proj, proj / "sparse", proj / "sparse" / "0", proj / "images" / "dense", proj / "sparse" / "0" / "x"):
        for overwrite in (False, True):
            with pytest.raises(DensifyError, match="overlaps the input folder"):
                _densify(plane, out, overwrite=overwrite)
    assert tree_hash(sandbox) == before
    # the CLI says the same in one line, exit 1
    r = subprocess.run([*CLI, "run", plane.sparse_dir, plane.image_dir, proj, "--overwrite"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1 and "overlaps the input folder" in r.stderr and "Traceback" not in r.stderr
    assert tree_hash(sandbox) == before
    # a sibling folder is fine
    _densify(plane, proj / "dense")


def test_overwrite_deletes_only_what_the_tool_wrote(plane, tmp_path):
    out = tmp_path / "out"
    _densify(plane, out)
    (out / "notes.txt").write_text("mine")
    (out / "depth" / "my_depth.npy").write_bytes(b"mine too")
    (out / "mine").mkdir()
    (out / "mine" / "a.txt").write_text("x")
    res = _densify(plane, out, overwrite=True, lam=2.0)
    assert res.report["depth"]["done"] == len(plane.names)
    assert (out / "notes.txt").read_text() == "mine" and (out / "depth" / "my_depth.npy").read_bytes() == b"mine too"
    assert (out / "mine" / "a.txt").exists()


# ---------------------------------------------------------------- 2. hostile image names


def _rename_images(plane, names):
    rec = pycolmap.Reconstruction(str(plane.sparse_dir))
    for image_id, name in names.items():
        rec.images[image_id].name = name
    rec.write_binary(str(plane.sparse_dir))


@pytest.mark.parametrize("names,match", [
    ({1: "../../escape.png"}, r"'../../escape.png' leaves the image folder"),
    ({1: "/tmp/x/abs.png"}, r"'/tmp/x/abs.png' is absolute"),
    ({1: "./a.png", 2: "a.png"}, r"'./a.png', 'a.png' collide"),
    ({1: "A.png", 2: "a.png"}, r"'A.png', 'a.png' collide"),
    ({1: "sub\\..\\..\\x.png"}, r"leaves the image folder"),
])
def test_hostile_or_colliding_names_refuse_the_run_before_any_work(plane, tmp_path, names, match):
    _rename_images(plane, names)
    sandbox = tmp_path / "sandbox"
    (tmp_path / "x").mkdir()
    before, before_tmp = tree_hash(sandbox), tree_hash(tmp_path, skip=sandbox)
    out = sandbox / "out"
    with pytest.raises(SceneError, match=match):
        _densify(plane, out)
    assert not (out / "depth").exists()
    after = tree_hash(sandbox)
    assert {k: v for k, v in after.items() if not k.startswith("out")} == before
    assert tree_hash(tmp_path, skip=sandbox) == before_tmp


def test_symlinks_inside_out_are_not_followed(plane, tmp_path):
    import shutil

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "confidence").symlink_to(outside, target_is_directory=True)
    with pytest.raises(DensifyError, match="holds confidence that sfm-densify did not record"):
        _densify(plane, out)
    # a finished run whose confidence folder was replaced by a link: refused, nothing written through it
    out2 = tmp_path / "out2"
    _densify(plane, out2)
    shutil.rmtree(out2 / "confidence")
    (out2 / "confidence").symlink_to(outside, target_is_directory=True)
    with pytest.raises(DensifyError, match="out2/confidence is a symbolic link"):
        _densify(plane, out2, consistency_tol=0.05)
    assert list(outside.iterdir()) == []
    # an OUT that is itself a link is resolved once and works
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real, target_is_directory=True)
    res = _densify(plane, tmp_path / "link")
    assert res.out_dir == real.resolve() and (real / "fused.ply").exists()


# ---------------------------------------------------------------- 3. truncated model files

# peak RSS from VmHWM: unlike ru_maxrss it starts afresh at exec (ru_maxrss keeps the
# parent's peak across fork + exec)
_RSS_PROBE = r"""
import sys, time
import sfm_densify
from sfm_densify.errors import SceneError
from sfm_densify.scene import read_reconstruction

def status_mb(key):
    for line in open('/proc/self/status'):
        if line.startswith(key + ':'):
            return int(line.split()[1]) / 1024
base = status_mb('VmRSS')
t0 = time.perf_counter()
try:
    read_reconstruction(sys.argv[1])
    print('READ')
except SceneError as exc:
    print('ERROR', exc)
print('SECONDS', time.perf_counter() - t0)
print('RSS_RISE_MB', status_mb('VmHWM') - base)
"""


def _probe(model_dir):
    r = subprocess.run([sys.executable, "-c", _RSS_PROBE, str(model_dir)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    return lines[0], float(lines[1].split()[1]), float(lines[2].split()[1])


def _big_model(tmp_path):
    """A model whose points3D.bin has long tracks: 20,000 points seen by 30 images each."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[500.0, 320, 240, 0.01])
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    n_pts, n_img = 20000, 30
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [640, 480], (n_pts, 2))
    for i in range(n_img):
        im = pycolmap.Image(name=f"im{i:03d}.jpg", camera_id=1, image_id=i + 1,
                            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [0.1 * i, 0, 0]))
    for j in range(n_pts):
        track = pycolmap.Track()
        for i in range(n_img):
            track.add_element(i + 1, j)
        rec.add_point3D(np.array([xy[j, 0] / 500, xy[j, 1] / 500, 5.0]), track)
    d = tmp_path / "big"
    d.mkdir()
    rec.write_binary(str(d))
    return d


def test_truncated_or_empty_binary_files_fail_fast_naming_the_file(tmp_path):
    good = _big_model(tmp_path)
    assert _probe(good)[0] == "READ"
    size = (good / "points3D.bin").stat().st_size
    cases = {"points3D.bin": [0, 8, size // 2, size - 1], "cameras.bin": None, "images.bin": None}
    cam_size = (good / "cameras.bin").stat().st_size
    cases["cameras.bin"] = [0, int(cam_size * 0.75), int(cam_size * 0.9)]
    img_size = (good / "images.bin").stat().st_size
    cases["images.bin"] = [0, img_size // 3, img_size - 10]
    for fname, cuts in cases.items():
        for cut in cuts:
            bad = tmp_path / f"bad_{fname}_{cut}"
            bad.mkdir()
            for f in good.iterdir():
                (bad / f.name).write_bytes(f.read_bytes()[:cut] if f.name == fname else f.read_bytes())
            outcome, seconds, rss_rise = _probe(bad)
            assert outcome.startswith("ERROR") and fname in outcome, (fname, cut, outcome)
            assert "truncated" in outcome or "empty" in outcome
            assert seconds < 2.0, (fname, cut, seconds)
            assert rss_rise < 200, (fname, cut, rss_rise)


def test_truncated_text_model_is_refused(tmp_path):
    src = plane_project(tmp_path / "p", text=True).sparse_dir
    for fname, cut in (("points3D.txt", 0.5), ("images.txt", 0.7), ("cameras.txt", 0.9)):
        d = tmp_path / f"t_{fname}"
        d.mkdir()
        for f in src.iterdir():
            data = f.read_bytes()
            (d / f.name).write_bytes(data[: int(len(data) * cut)] if f.name == fname else data)
        with pytest.raises(SceneError, match=fname):
            sfm_densify.scene.read_reconstruction(d)


# ---------------------------------------------------------------- 4. stale results


def test_changed_inputs_recompute_the_views_they_affect(plane, tmp_path, caplog):
    out = tmp_path / "out"
    a = _densify(plane, out, preset="fast")
    d0 = {n: np.load(a.depth_path(n)) for n in plane.names}
    # the same model rescaled by 2, written at the same path
    rec = pycolmap.Reconstruction(str(plane.sparse_dir))
    for p in rec.points3D.values():
        p.xyz = p.xyz * 2
    for im in rec.images.values():
        T = im.cam_from_world()
        rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(T.rotation, T.translation * 2)
    rec.write_binary(str(plane.sparse_dir))
    with caplog.at_level("WARNING"):
        b = _densify(plane, out, preset="fast")
    assert b.report["depth"]["resumed"] == 0
    assert sum("recomputing" in m and "changed" in m for m in caplog.messages) == len(plane.names)
    for n in plane.names:
        d1 = np.load(b.depth_path(n))
        m = (d0[n] > 0) & (d1 > 0)
        np.testing.assert_allclose(d1[m], 2 * d0[n][m], rtol=1e-3)
    # the PNGs decode to the new depth with the new scale
    import cv2
    unit = json.loads((out / "depth" / "png_scale.json").read_text())["depth_unit"]
    png = cv2.imread(str(out / "depth" / f"{plane.names[0]}.png"), cv2.IMREAD_UNCHANGED)
    d1 = np.load(b.depth_path(plane.names[0]))
    np.testing.assert_allclose(png * unit, d1, atol=unit)
    # one image touched: only its view is redone
    os.utime(plane.image_dir / plane.names[2], ns=(1, 1))
    caplog.clear()
    with caplog.at_level("WARNING"):
        c = _densify(plane, out, preset="fast")
    assert c.report["depth"]["resumed"] == len(plane.names) - 1
    assert [m for m in caplog.messages if "recomputing" in m] == [
        f"recomputing {plane.names[2]}: its image changed since the previous run"]
    # with the multi-view stage, the views that use that image as a source are redone too
    out2 = tmp_path / "out2"
    _densify(plane, out2)
    os.utime(plane.image_dir / plane.names[2], ns=(2, 2))
    caplog.clear()
    with caplog.at_level("WARNING"):
        _densify(plane, out2)
    msgs = [m for m in caplog.messages if "recomputing" in m]
    assert f"recomputing {plane.names[2]}: its image changed since the previous run" in msgs
    assert any("its sources changed" in m for m in msgs)


@pytest.mark.parametrize("damage", ["truncate", "shape", "dtype", "nan"])
def test_damaged_depth_files_are_recomputed(plane, tmp_path, caplog, damage):
    out = tmp_path / "out"
    a = _densify(plane, out)
    npy = a.depth_path(plane.names[1])
    good = np.load(npy)
    if damage == "truncate":
        npy.write_bytes(npy.read_bytes()[:100])
    elif damage == "shape":
        np.save(npy, good[:-1])
    elif damage == "dtype":
        np.save(npy, good.astype(np.float64))
    else:
        bad = good.copy()
        bad[3, 3] = np.nan
        np.save(npy, bad)
    with caplog.at_level("WARNING"):
        b = _densify(plane, out)
    assert b.report["depth"]["resumed"] == len(plane.names) - 1
    assert any(f"recomputing {plane.names[1]}" in m and str(npy) in m for m in caplog.messages)
    assert np.load(npy).tobytes() == good.tobytes()


# ---------------------------------------------------------------- 5. one run at a time

_HOLD = r"""
import sys, time
from sfm_densify.workspace import Workspace
with Workspace(sys.argv[1]).open():
    print('held', flush=True)
    time.sleep(60)
"""


def test_a_second_run_on_a_locked_out_is_refused(plane, tmp_path):
    out = tmp_path / "out"
    _densify(plane, out)
    before = tree_hash(out, skip=out / ".sfm-densify")
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for overwrite in (False, True):
            with pytest.raises(DensifyError, match=rf"in use by another sfm-densify run \(pid {holder.pid} on "):
                _densify(plane, out, overwrite=overwrite, lam=3.0)
    finally:
        holder.kill()
        holder.wait()
    assert tree_hash(out, skip=out / ".sfm-densify") == before
    _densify(plane, out)  # free again once the holder is gone


# ---------------------------------------------------------------- 6. permissions


def test_outputs_follow_the_umask(plane, tmp_path):
    out = tmp_path / "out"
    code = ("import os, sys, sfm_densify; os.umask(0o027); "
            "sfm_densify.densify(sys.argv[1], sys.argv[2], sys.argv[3], progress=False)")
    r = subprocess.run([sys.executable, "-c", code, str(plane.sparse_dir), str(plane.image_dir), str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    modes = {p.relative_to(out).as_posix(): p.stat().st_mode & 0o777 for p in out.rglob("*")}
    assert modes["fused.ply"] == 0o640 and modes["depth"] == 0o750 and modes["sparse"] == 0o750
    assert modes[f"depth/{plane.names[0]}.npy"] == 0o640 and modes["sparse/images.bin"] == 0o640
    assert all(m in (0o640, 0o750) for m in modes.values()), modes


# ---------------------------------------------------------------- 7. PNG range


def test_one_outlier_point_does_not_zero_the_pngs(plane, tmp_path):
    import cv2
    rec = pycolmap.Reconstruction(str(plane.sparse_dir))
    pid = next(iter(rec.points3D))
    el = rec.points3D[pid].track.elements[0]
    im = rec.images[el.image_id]
    ray = np.asarray(im.cam_from_world().inverse().rotation.matrix()) @ np.array([0.0, 0.0, 1.0])
    rec.points3D[pid].xyz = np.asarray(im.projection_center()) + 1e30 * ray
    rec.write_binary(str(plane.sparse_dir))
    res = _densify(plane, tmp_path / "out")
    scale = json.loads((tmp_path / "out" / "depth" / "png_scale.json").read_text())
    assert scale["max_depth"] < 100  # the plane is 5 units away, not 1e30
    for name in plane.names:
        d = np.load(res.depth_path(name))
        png = cv2.imread(str(tmp_path / "out" / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        ok = (d > 0) & (d <= scale["max_depth"])
        assert ok.mean() > 0.5 and (png[ok] > 0).all()
        np.testing.assert_allclose(png[ok] * scale["depth_unit"], d[ok], atol=scale["depth_unit"])
        assert (png[d > scale["max_depth"]] == 0).all()  # beyond the range: no value, never a wrong one


# ---------------------------------------------------------------- 8. stage outputs


class NaNPrior:
    name = "nan-prior"

    def predict(self, image, sparse):
        return PriorOutput(np.full(sparse.shape, np.nan, np.float32), "depth", np.ones(sparse.shape, bool))


class BadRefiner(PassThroughRefiner):
    def __init__(self, mode, views=None):
        self.mode, self.name, self.calls = mode, f"bad-refiner-{mode}", 0

    def refine(self, image, sparse, coarse, K):
        self.calls += 1
        if self.mode == "shape":
            return RefinerOutput(depth=coarse[:-1])
        if self.mode == "negative":
            return RefinerOutput(depth=-coarse)
        if self.mode == "nan-once" and self.calls == 2:
            return RefinerOutput(depth=np.full_like(coarse, np.nan))
        return RefinerOutput(depth=coarse)


def test_a_prior_that_returns_nan_skips_every_view_naming_model_and_view(plane, tmp_path):
    with pytest.raises(EmptyResultError, match="no usable view"):
        _densify(plane, tmp_path / "out", prior=NaNPrior())
    recs = read_view_records(tmp_path / "out" / "views.jsonl")
    for name in plane.names:
        assert recs[name].skipped and "prior 'nan-prior' returned no valid value" in recs[name].reason
        assert f"(view {name})" in recs[name].reason


@pytest.mark.parametrize("mode,match", [("shape", "returned depth of shape (70, 96), expected (71, 96)"),
                                        ("negative", "returned no usable depth")])
def test_a_refiner_with_unusable_output_skips_the_view(plane, tmp_path, mode, match):
    with pytest.raises(EmptyResultError):
        _densify(plane, tmp_path / "out", refiner=BadRefiner(mode))
    recs = read_view_records(tmp_path / "out" / "views.jsonl")
    assert all(r.skipped and match in r.reason and f"bad-refiner-{mode}" in r.reason for r in recs.values())


def test_one_bad_view_is_skipped_and_the_rest_is_fused(plane, tmp_path):
    res = _densify(plane, tmp_path / "out", refiner=BadRefiner("nan-once"))
    assert res.report["depth"]["done"] == len(plane.names) - 1
    assert list(res.report["depth"]["skipped_views"]) == [plane.names[1]]
    assert res.report["fusion"]["fused_points"] > 500


def test_an_onnx_refiner_that_outputs_nan_exits_4(plane, tmp_path):
    pytest.importorskip("onnx")
    from helpers.onnx_models import make_tiny_refiner_onnx

    model = make_tiny_refiner_onnx(tmp_path / "nan.onnx", a=float("nan"))
    r = subprocess.run([*CLI, "run", plane.sparse_dir, plane.image_dir, tmp_path / "out", "--refiner", model,
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 4, r.stderr[-2000:]
    assert "no usable view" in r.stderr and "Traceback" not in r.stderr
    assert "returned no usable depth" in r.stdout + (tmp_path / "out" / "views.jsonl").read_text()


# ---------------------------------------------------------------- 9. malformed state files


@pytest.mark.parametrize("fname,content,match", [
    ("run.json", "[1, 2]", "run.json: holds a list, not a dict"),
    ("run.json", '{"signature": [1]}', "run.json: its signature is not a mapping"),
    ("run.json", "{not json", "run.json: unreadable"),
    ("report.json", '"text"', "report.json: holds a str, not a dict"),
    ("views.jsonl", '[1, 2]\n{"name": "x", "status": "done"}\n', r"views.jsonl, line 1"),
    ("views.jsonl", '{"name": 5, "status": "done"}\n{}\n', r"views.jsonl, line 1"),
])
def test_malformed_state_files_give_a_clear_error(plane, tmp_path, fname, content, match):
    out = tmp_path / "out"
    _densify(plane, out)
    (out / fname).write_text(content)
    with pytest.raises(DensifyError, match=match) as info:
        _densify(plane, out)
    assert "--overwrite" in str(info.value)
    _densify(plane, out, overwrite=True)


def test_bad_options_fail_before_any_work(plane, tmp_path):
    r = subprocess.run([*CLI, "run", plane.sparse_dir, plane.image_dir, tmp_path / "out", "--voxel-size", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "voxel_size (--voxel-size) must be > 0" in r.stderr
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- 10. crashes, disk, signals


def test_an_interrupted_commit_is_finished_by_the_next_run(plane, tmp_path):
    """The state a crash after the commit point leaves (new files staged, commit.json
    written, some renames not done) is rolled forward before anything else."""
    from sfm_densify import export

    out = tmp_path / "out"
    a = _densify(plane, out)
    old_mesh = (out / "mesh.ply").read_bytes()
    ws = Workspace(out)
    staged = {rel: export.stage_bytes(ws.path(rel), data)
              for rel, data in {"fused.ply": b"new cloud", "mesh.ply": b"new mesh"}.items()}
    export.write_json(ws.state_dir / "commit.json",
                      {"renames": [[str(p.relative_to(ws.root)), rel] for rel, p in staged.items()]})
    os.replace(staged["fused.ply"], out / "fused.ply")  # the crash came after the first rename
    assert (out / "mesh.ply").read_bytes() == old_mesh
    with ws.open():
        pass
    assert (out / "fused.ply").read_bytes() == b"new cloud" and (out / "mesh.ply").read_bytes() == b"new mesh"
    assert not (ws.state_dir / "commit.json").exists()
    assert a.fused_ply.exists()


def test_stale_temporaries_are_removed(plane, tmp_path):
    out = tmp_path / "out"
    _densify(plane, out)
    for p in (out / "depth" / ".sfmd-tmp.view_00.png.abc.tmp.npy", out / ".sfmd-tmp.fused.x.tmp.ply"):
        p.write_bytes(b"half")
    (out / ".sfmd-tmp.sparse.abc").mkdir()
    (out / "depth" / ".hidden_user_file").write_text("kept")
    _densify(plane, out)
    assert not list(out.rglob(".sfmd-tmp.*"))
    assert (out / "depth" / ".hidden_user_file").exists()


def _wait_for(pred, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.02)
    return False


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc; empty elsewhere)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _outputs(out):
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and ".sfm-densify" not in p.parts and p.suffix in (".npy", ".ply")}


@pytest.fixture(scope="module")
def slow_project(tmp_path_factory):
    """16 views at 320x240, so that a run lasts long enough to be interrupted."""
    return plane_project(tmp_path_factory.mktemp("slow") / "proj", model="SIMPLE_RADIAL", n_views=16,
                         n_points=2000, width=320, height=240)


@pytest.fixture(scope="module")
def clean_run(slow_project, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "out"
    sfm_densify.densify(slow_project.sparse_dir, slow_project.image_dir, out, progress=False)
    return _outputs(out)


@pytest.mark.parametrize("when", ["depth", "fusion"])
def test_kill_9_then_resume_gives_the_clean_result(slow_project, clean_run, tmp_path, when):
    out = tmp_path / "out"
    args = [*CLI, "run", slow_project.sparse_dir, slow_project.image_dir, out, "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if when == "depth":
        ok = _wait_for(lambda: len(list((out / "depth").glob("*.npy"))) >= 3 if (out / "depth").exists() else False)
    else:
        ok = _wait_for(lambda: (out / "confidence").exists() and len(list((out / "confidence").glob("*.png"))) >= 2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ok, "the run finished before it could be interrupted"
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _outputs(out) == clean_run
    assert not list(out.rglob(".sfmd-tmp.*"))


def test_kill_9_with_worker_processes_then_resume(slow_project, clean_run, tmp_path):
    """Killed while 2 worker processes compute views: the resumed run (in one process) gives
    the clean result; nothing a worker held is trusted, because only the coordinator writes."""
    out = tmp_path / "out"
    args = [*CLI, "run", slow_project.sparse_dir, slow_project.image_dir, out, "--no-progress"]
    proc = subprocess.Popen(args + ["--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ok = _wait_for(lambda: len(list((out / "depth").glob("*.npy"))) >= 2 if (out / "depth").exists() else False)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ok, "the run finished before it could be interrupted"
    # the orphaned workers exit by themselves (they used to wait on their queue for ever)
    if Path("/proc").is_dir():
        assert len(workers) >= 2
        assert _wait_for(lambda: not any(Path(f"/proc/{pid}").exists() for pid in workers), timeout=20), \
            "worker processes outlived their killed coordinator"
    r = subprocess.run(args + ["--workers", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert " resumed)" in r.stdout and "(0 skipped, 0 resumed)" not in r.stdout
    assert _outputs(out) == clean_run
    assert not list(out.rglob(".sfmd-tmp.*"))


def test_sigterm_stops_cleanly_with_143_and_resumes(slow_project, clean_run, tmp_path):
    out = tmp_path / "out"
    args = [*CLI, "run", slow_project.sparse_dir, slow_project.image_dir, out, "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: (out / "depth").exists() and len(list((out / "depth").glob("*.npy"))) >= 2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-2000:]
    assert "terminated: finished views are kept" in err
    assert "Traceback" not in err and "SIGTERM" not in err and "***" not in err
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and " resumed)" in r.stdout and "(0 skipped, 0 resumed)" not in r.stdout
    assert _outputs(out) == clean_run


def test_disk_full_names_the_file_and_a_rerun_resumes(plane, tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=100k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.decode().strip()})")
    try:
        out = mnt / "out"
        with pytest.raises(DensifyError, match=r"disk full .*writing .*small/out/"):
            _densify(plane, out)
        assert not list(out.rglob(".sfmd-tmp.*"))
        done = read_view_records(out / "views.jsonl") if (out / "views.jsonl").exists() else {}
        for name, rec in done.items():  # whatever was finished is whole
            if rec.status == "done":
                assert np.load(out / "depth" / f"{name}.npy").shape == (71, 96)
        subprocess.run(["mount", "-o", "remount,size=20m", str(mnt)], check=True)
        res = _densify(plane, out)
        assert res.report["depth"]["done"] == len(plane.names) and res.fused_ply.exists()
    finally:
        subprocess.run(["umount", str(mnt)])
