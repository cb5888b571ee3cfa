"""LDCM-small: the shipped refiner file, its use in the pipeline, training, export and failure modes."""

import json
import shutil

import numpy as np
import pytest

import sfm_densify
from sfm_densify.config import DensifyConfig
from sfm_densify.errors import ModelError, ModelNotFoundError
from sfm_densify.models import builtin
from sfm_densify.models import processing as P
from sfm_densify.models.onnx_model import file_sha256
from sfm_densify.pipeline import make_refiner

torch = pytest.importorskip("torch")


def _builtin_refiner():
    return make_refiner(DensifyConfig.from_preset("fast", refiner="ldcm-small").resolved())


def test_pad_placement_keeps_scale_and_centres():
    pl = P.pad_to_multiple(470, 630, 32)
    assert (pl.height, pl.width, pl.inner_h, pl.inner_w, pl.top, pl.left, pl.scale) == (480, 640, 470, 630, 5, 5, 1.0)
    pl = P.pad_to_multiple(480, 640, 32)
    assert (pl.height, pl.width, pl.top, pl.left) == (480, 640, 0, 0)
    # above max_pixels the view is scaled down first, then padded
    pl = P.pad_to_multiple(1536, 2048, 32, max_pixels=768 * 1024)
    assert pl.scale == pytest.approx(0.5) and (pl.height, pl.width) == (768, 1024)


def test_shipped_file_matches_its_sha256_and_declares_the_contract():
    path, sha = builtin.builtin_refiner_file("ldcm-small")
    assert path.stat().st_size < 20 * 2**20
    assert file_sha256(path) == sha
    ref = _builtin_refiner()
    m = ref.model
    assert ref.name == "ldcm-small" and ref.resize == "pad" and ref.multiple == 32 and not ref.static
    assert m.meta("role") == "refiner" and m.meta("family") == "ldcm_small" and m.meta("contract") == "1"
    prov = json.loads(m.meta("provenance"))
    assert prov["train"]["seed"] == 0 and prov["data"]["config"]["seed"] >= 1000 and prov["commit"]


def test_refiner_runs_on_any_size_and_keeps_holes():
    ref = _builtin_refiner()
    rng = np.random.default_rng(0)
    h, w = 101, 150  # not multiples of 32: padded inside the adapter, cropped back
    yy, xx = np.mgrid[0:h, 0:w]
    coarse = (2.0 + 0.002 * xx).astype(np.float32)
    coarse[:10] = 0
    sparse = np.where(rng.random((h, w)) < 0.02, coarse, 0).astype(np.float32)
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    K = np.array([[120.0, 0, w / 2], [0, 120.0, h / 2], [0, 0, 1]])
    out = ref.refine(image, sparse, coarse, K)
    assert out.depth.shape == (h, w) and out.points.shape == (h, w, 3)
    assert np.all(out.depth[:10] == 0) and np.all(out.depth[10:] > 0)
    # on a smooth plane the correction stays small
    assert np.median(np.abs(out.depth[10:] / coarse[10:] - 1)) < 0.05


def test_no_worse_than_its_coarse_input_on_generated_frames_outside_the_training_seeds():
    """The shipped weights change the coarse depth by about 0.1% and do not lower REL
    (measured REL 0.07686 coarse vs 0.07687 refined on these frames): the training runs
    of this version learnt only a global shift (README, LDCM-small). This guards that the
    shipped file never makes the depth worse; the issue's target of lowering REL is not met."""
    from sfm_densify.metrics import depth_metrics
    from sfm_densify.train.data import DataConfig, render_frame

    ref = _builtin_refiner()
    cfg = DataConfig(crop=(224, 320), sizes=((480, 640),))
    rel_c, rel_r = [], []
    for seed in (3, 7):  # evaluation seeds (0-99): never trained on
        for view in range(3):
            fr = render_frame("room", seed, view, cfg, np.random.default_rng([seed, view]))
            if fr is None:
                continue
            out = ref.refine(fr["image"], fr["sparse"], fr["coarse"], fr["K"])
            rel_c.append(depth_metrics(fr["coarse"], fr["gt"])["rel"])
            rel_r.append(depth_metrics(np.where(fr["coarse"] > 0, out.depth, 0), fr["gt"])["rel"])
    assert len(rel_c) >= 4
    assert np.mean(rel_r) < 1.01 * np.mean(rel_c), (rel_c, rel_r)
    np.testing.assert_allclose(rel_r, rel_c, rtol=0.03)


def test_pipeline_with_the_shipped_refiner_on_the_tiny_example(tiny_example, tmp_path):
    from sfm_densify.demo.evaluate import Evaluator

    ev = Evaluator(tiny_example)
    base = sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, tmp_path / "none", preset="fast",
                               refiner="none", mesh=False, progress=False)
    run = sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, tmp_path / "small", preset="fast",
                              refiner="ldcm-small", mesh=False, progress=False)
    rep = json.loads((run.out_dir / "report.json").read_text())
    assert rep["depth"]["done"] == 8
    assert json.loads((run.out_dir / "run.json").read_text())["signature"]["refiner"]["builtin"] == "ldcm-small"
    rel_none, rel_small = ev.output_row(base.out_dir)["rel"], ev.output_row(run.out_dir)["rel"]
    # depth against ground truth: no worse than the coarse depth by more than 5%
    assert rel_small < 1.05 * rel_none, (rel_none, rel_small)
    d0 = np.load(base.depth_path(tiny_example.image_names()[0]))
    d1 = np.load(run.depth_path(tiny_example.image_names()[0]))
    assert not np.array_equal(d0, d1)  # the refiner did change the depth
    np.testing.assert_array_equal(d0 > 0, d1 > 0)  # and kept the coarse depth's holes


def test_damaged_or_missing_shipped_file_is_an_error_never_a_pass_through(tiny_example, tmp_path, monkeypatch):
    path, _ = builtin.builtin_refiner_file("ldcm-small")
    bad = tmp_path / "weights"
    bad.mkdir()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / path.name).write_bytes(bytes(data))
    monkeypatch.setattr(builtin, "WEIGHTS_DIR", bad)
    with pytest.raises(ModelError, match="sha256"):
        _builtin_refiner()
    with pytest.raises(ModelError, match="sha256"):
        sfm_densify.densify(tiny_example.sparse_dir, tiny_example.image_dir, tmp_path / "out", preset="fast",
                            refiner="ldcm-small", max_views=1, progress=False)
    (bad / path.name).unlink()
    with pytest.raises(ModelNotFoundError, match="ldcm_small.onnx"):
        _builtin_refiner()
    # only an explicit `none` runs without the file
    cfg = DensifyConfig.from_preset("fast", refiner="none", max_views=1)
    r = sfm_densify.depth_stage(cfg, tiny_example.sparse_dir, tiny_example.image_dir, tmp_path / "none",
                                progress=False)
    assert r.totals["done"] == 1


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from sfm_densify.train.data import DataConfig, generate

    out = tmp_path_factory.mktemp("ldcm_data")
    cfg = DataConfig(scenes=1, val_scenes=0, views_per_scene=6, sfm_every=0, crop=(64, 96), sizes=((240, 320),),
                     margin=16, seed=1001)
    summary = generate(out, cfg, progress=False)
    assert summary["frames"]["train"] >= 2
    return out


def test_two_training_steps_resume_bit_identically_and_export(tiny_data, tmp_path):
    import onnxruntime as ort

    from sfm_densify.models.export import example_inputs
    from sfm_densify.models.refiner_adapter import REFINER_INPUTS
    from sfm_densify.train.export import export_run, load_run_model
    from sfm_densify.train.trainer import TrainConfig, fit

    cfg = TrainConfig(steps=2, batch=2, val_every=1000, ckpt_every=1, log_every=1)
    fit(tiny_data, tmp_path / "straight", cfg, progress=False)
    fit(tiny_data, tmp_path / "resumed", cfg, max_steps=1, progress=False)
    assert (tmp_path / "resumed" / "checkpoint.pt").exists() and not (tmp_path / "resumed" / "model.pt").exists()
    fit(tiny_data, tmp_path / "resumed", cfg, progress=False)
    a = torch.load(tmp_path / "straight" / "model.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "resumed" / "model.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for name in ("config.json", "losses.csv", "losses.png"):
        assert (tmp_path / "resumed" / name).stat().st_size > 0
    rows = (tmp_path / "resumed" / "losses.csv").read_text().splitlines()
    assert len(rows) == 3  # header and steps 1, 2 (nothing logged twice after the resume)
    res = export_run(tmp_path / "resumed", tmp_path / "small.onnx")
    assert res.max_abs_diff < 1e-3 * max(res.max_abs_value, 1.0)
    prov = json.loads(res.metadata["sfm_densify.provenance"])
    assert prov["train"]["steps"] == 2 and prov["weights_step"] == 2
    # the ONNX file runs at a size other than the export's and agrees with PyTorch there
    feeds = example_inputs(96, 160, seed=3)
    model, _ = load_run_model(tmp_path / "resumed")
    with torch.no_grad():
        ref = model(*[torch.from_numpy(feeds[n]) for n in REFINER_INPUTS]).numpy()
    got = ort.InferenceSession(str(tmp_path / "small.onnx"), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-3)


def test_export_refuses_a_folder_without_weights(tmp_path):
    from sfm_densify.train.export import export_run

    with pytest.raises(FileNotFoundError, match="no model.pt"):
        export_run(tmp_path, tmp_path / "x.onnx")
    (tmp_path / "model.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="model.pt"):
        export_run(tmp_path, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()
    shutil.rmtree(tmp_path)


def test_cli_exports_ldcm_small_that_the_refiner_runs(tmp_path):
    from click.testing import CliRunner

    from sfm_densify.models import load_refiner
    from sfm_densify_cli.main import cli

    out = tmp_path / "untrained.onnx"
    r = CliRunner().invoke(cli, ["export-onnx", "-", str(out), "--arch", "ldcm-small", "--random-weights"])
    assert r.exit_code == 0, r.output
    assert "ldcm-small" in r.output and "max abs diff" in r.output
    ref = load_refiner(out)
    h, w = 70, 90
    coarse = np.full((h, w), 3.0, np.float32)
    sparse = np.zeros((h, w), np.float32)
    sparse[::9, ::9] = 3.0
    image = np.full((h, w, 3), 128, np.uint8)
    res = ref.refine(image, sparse, coarse, np.array([[80.0, 0, 45], [0, 80.0, 35], [0, 0, 1]]))
    # the untrained network's depth correction starts near zero: it returns the coarse depth
    np.testing.assert_allclose(res.depth, coarse, rtol=0.02)
    r = CliRunner().invoke(cli, ["export-onnx", str(tmp_path / "no_run"), str(out), "--arch", "ldcm-small"])
    assert r.exit_code != 0 and "training run" in r.output
