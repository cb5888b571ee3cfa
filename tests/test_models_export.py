"""Export of the LDCM refiner (small config, random weights): onnxruntime vs PyTorch."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from sfm_densify.models import load_refiner
from sfm_densify.models.export import example_inputs, export_ldcm_onnx
from sfm_densify.models.ldcm import LDCM, load_ldcm_checkpoint


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("ldcm") / "ldcm_small.onnx"
    res = export_ldcm_onnx(None, out, config="small", height=56, width=84, seed=3)
    return res


def test_export_matches_torch(exported):
    assert exported.max_abs_diff is not None and exported.max_abs_diff < 1e-4
    assert exported.max_abs_value > 0.5  # not trivially zero
    meta = exported.metadata
    assert meta["sfm_densify.output_kind"] == "pointmap" and meta["sfm_densify.role"] == "refiner"


def test_refiner_adapter_matches_torch_on_a_view(exported):
    # a 56x84 view needs no resize: the adapter's output is the network's point map
    ref = load_refiner(exported.path)
    model = load_ldcm_checkpoint(None, "small", seed=3)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (56, 84, 3), dtype=np.uint8)
    inp = example_inputs(56, 84, seed=1)
    sparse, coarse = inp["sparse_depth"][0, 0], inp["coarse_depth"][0, 0]
    out = ref.refine(img, sparse, coarse, np.eye(3))
    with torch.no_grad():
        pts = model(torch.from_numpy(img.astype(np.float32).transpose(2, 0, 1)[None] / 255.0),
                    torch.from_numpy(sparse[None, None]), torch.from_numpy((sparse > 0).astype(np.float32)[None, None]),
                    torch.from_numpy(coarse[None, None]),
                    torch.tensor([float(np.partition(sparse[sparse > 0], ((sparse > 0).sum() - 1) // 2)[((sparse > 0).sum() - 1) // 2])]))
    ok = coarse > 0
    assert np.max(np.abs(out.points[ok] - pts[0].numpy()[ok])) < 1e-4
    np.testing.assert_array_equal(out.depth[~ok], 0)


def test_checkpoint_roundtrip_and_mismatch(tmp_path):
    m = load_ldcm_checkpoint(None, "small", seed=1)
    sd = {k: v for k, v in m.state_dict().items()}
    sd["moge.encoder.weight"] = torch.zeros(1)  # the authors' file carries the frozen MoGe: dropped
    p = tmp_path / "ldcm.pt"
    torch.save(sd, p)
    m2 = load_ldcm_checkpoint(p, "small")
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k])
    with pytest.raises(ValueError, match="ldcm.pt: does not match LDCM config 'vitb'"):
        load_ldcm_checkpoint(p, "vitb")


def test_vitb_key_layout():
    # the published checkpoint's layout: 628 tensors under pretrained / depth_encoder / head
    with torch.device("meta"):
        keys = list(LDCM("vitb").state_dict())
    assert len(keys) == 628
    assert {k.split(".")[0] for k in keys} == {"pretrained", "depth_encoder", "head", "image_mean", "image_std"}
    for k in ("pretrained.register_tokens", "pretrained.blocks.11.ls2.gamma",
              "depth_encoder.layer3.27.block.1.conv.weight", "head.scratch.refinenet1_depth.resConfUnit_prompt.4.bias",
              "head.resize_layers.0.1.weight", "head.scratch.output_conv2_ray.2.weight"):
        assert k in keys


def test_cli_help_and_small_export(tmp_path):
    from click.testing import CliRunner

    from cli.export_onnx import export_onnx

    r = CliRunner().invoke(export_onnx, ["--help"])
    assert r.exit_code == 0 and "multiple of 14" in r.output and "--random-weights" in r.output
    out = tmp_path / "s.onnx"
    r = CliRunner().invoke(export_onnx, ["-", str(out), "--random-weights", "--config", "small",
                                         "--height", "56", "--width", "70"])
    assert r.exit_code == 0, r.output
    assert out.is_file() and "max abs diff" in r.output
    r = CliRunner().invoke(export_onnx, ["-", str(out), "--random-weights", "--height", "50"])
    assert r.exit_code != 0 and "multiples of 14" in r.output
    r = CliRunner().invoke(export_onnx, [str(tmp_path / "missing.pt"), str(out)])
    assert r.exit_code != 0 and "missing.pt: checkpoint not found" in r.output


def test_dynamic_batch_export(tmp_path):
    import onnxruntime as ort

    from sfm_densify.models.export import build_model, torch_points

    res = export_ldcm_onnx(None, tmp_path / "b.onnx", config="small", height=56, width=70, dynamic_batch=True)
    a, b = example_inputs(56, 70, seed=1), example_inputs(56, 70, seed=2)
    x = {k: np.concatenate([a[k], b[k]]) for k in a}
    out = ort.InferenceSession(str(res.path), providers=["CPUExecutionProvider"]).run(None, x)[0]
    ref = torch_points(build_model(None, "small", height=56, width=70), x)
    assert out.shape == (2, 56, 70, 3) and np.abs(out - ref).max() < 1e-4
