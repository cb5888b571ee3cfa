"""The command line as a user runs it: options reach the library, outputs and exit codes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from scenes import plane_project

EXE = [sys.executable, "-m", "sfm_densify_cli"]


def _run(*args, timeout=300, **kw):
    return subprocess.run([*EXE, *map(str, args)], capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture
def plane(tmp_path):
    return plane_project(tmp_path / "scene", model="SIMPLE_RADIAL")


def test_run_writes_the_outputs_with_the_options_given(plane, tmp_path):
    out = tmp_path / "out"
    r = _run("run", plane.sparse_dir, plane.image_dir, out, "--scale", 0.5, "--no-mesh", "--holdout-fraction",
             0.1, "--consistency-views", 2, "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4 of 4 views densified" in r.stdout and "held-out SfM points" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["units"] == "metres" and rep["settings"]["scale"] == 0.5 and rep["settings"]["mesh"] is False
    assert rep["fusion"]["consistency_views"] == 2 and rep["fusion"]["fused_points"] > 500
    assert (out / "fused.ply").exists() and not (out / "mesh.ply").exists()
    # depth in metres: the plane at z = 5 SfM units is 2.5 m away along the axis
    d = np.load(out / "depth" / f"{plane.names[0]}.npy")
    assert 2.3 < np.median(d[d > 0]) < 2.7
    # the same command again resumes; another option is refused with its name
    r = _run("run", plane.sparse_dir, plane.image_dir, out, "--scale", 0.5, "--no-mesh", "--holdout-fraction",
             0.1, "--consistency-views", 2, "--no-progress")
    assert r.returncode == 0 and "4 resumed" in r.stdout
    r = _run("run", plane.sparse_dir, plane.image_dir, out, "--lam", 3, "--no-progress")
    assert r.returncode == 1 and r.stderr.startswith("error: ") and "lam" in r.stderr
    assert "Traceback" not in r.stderr


def test_depth_then_fuse(plane, tmp_path):
    out = tmp_path / "out"
    r = _run("depth", plane.sparse_dir, plane.image_dir, out, "--no-progress", "--prior-model", "planar")
    assert r.returncode == 0, r.stderr[-3000:]
    assert not (out / "fused.ply").exists()
    r = _run("fuse", out, "--weight-threshold", 0.5, "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "fused.ply").exists()
    assert json.loads((out / "report.json").read_text())["fusion"]["params"]["weight_threshold"] == 0.5


@pytest.mark.parametrize("args,code,message", [
    (["--voxel-size", "0"], 1, "voxel_size (--voxel-size) must be > 0"),
    (["--consistency-views", "-1"], 1, "consistency_views (--consistency-views) must be >= 0"),
    (["--alignment", "magic"], 2, "Invalid value for '--alignment'"),
    (["--no-such-option"], 2, "No such option"),
    (["--min-points", "100000"], 4, "no usable view"),
])
def test_exit_codes(plane, tmp_path, args, code, message):
    r = _run("run", plane.sparse_dir, plane.image_dir, tmp_path / "out", "--no-progress", *args)
    assert r.returncode == code, (r.stdout, r.stderr[-3000:])
    assert message in r.stderr and "Traceback" not in r.stderr


def test_strict_exits_3_when_a_view_is_skipped(plane, tmp_path):
    os.remove(plane.image_dir / plane.names[0])
    r = _run("run", plane.sparse_dir, plane.image_dir, tmp_path / "a", "--no-progress")
    assert r.returncode == 0 and f"skipped {plane.names[0]}: " in r.stdout
    r = _run("run", plane.sparse_dir, plane.image_dir, tmp_path / "b", "--no-progress", "--strict")
    assert r.returncode == 3


def test_missing_input_is_one_line(tmp_path):
    r = _run("run", tmp_path / "nowhere", tmp_path, tmp_path / "out")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "nowhere" in r.stderr


def test_hidden_aliases_and_help_units():
    r = _run("run", "--help")
    assert r.returncode == 0
    for text in ("--voxel-size", "output units", "--max-image-size", "pixels", "--scale", "metres per SfM unit",
                 "--preset [fast|default]"):
        assert text in r.stdout
    assert "--prior-model" not in r.stdout and "--refiner-model" not in r.stdout
