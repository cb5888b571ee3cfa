"""Finding model files and refusing wrong ones with a clear message naming the file."""

import zipfile

import numpy as np
import pytest

pytest.importorskip("onnx")
from onnx import TensorProto, helper

from sfm_densify.models import (ModelError, ModelNotFoundError, file_sha256, load_prior, load_refiner,
                                resolve_model_path)
from helpers.onnx_models import make_tiny_prior_onnx, make_tiny_refiner_onnx, save_model


def test_resolve_path_name_env_and_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SFM_DENSIFY_CACHE", str(tmp_path / "cache"))
    p = make_tiny_prior_onnx(tmp_path / "cache" / "da2-small.onnx")
    assert resolve_model_path(str(p), "SFM_DENSIFY_PRIOR_MODEL") == p
    assert resolve_model_path("da2-small", "SFM_DENSIFY_PRIOR_MODEL") == p
    monkeypatch.delenv("SFM_DENSIFY_PRIOR_MODEL", raising=False)
    assert resolve_model_path(None, "SFM_DENSIFY_PRIOR_MODEL") is None
    monkeypatch.setenv("SFM_DENSIFY_PRIOR_MODEL", "da2-small")
    assert resolve_model_path(None, "SFM_DENSIFY_PRIOR_MODEL") == p
    assert load_prior(None).kind == "disparity"  # from the environment variable


def test_missing_named_model_says_where_it_looked(tmp_path, monkeypatch):
    cache = tmp_path / "models"
    monkeypatch.setenv("SFM_DENSIFY_CACHE", str(cache))
    with pytest.raises(ModelNotFoundError) as e:
        load_prior("depth-anything-v2-small")
    msg = str(e.value)
    assert str(cache / "depth-anything-v2-small.onnx") in msg
    assert "export-onnx" in msg and "Depth Anything V2" in msg
    with pytest.raises(ModelNotFoundError, match="does not exist"):
        load_refiner(str(tmp_path / "nowhere" / "ldcm.onnx"))


def test_no_model_configured(monkeypatch):
    monkeypatch.delenv("SFM_DENSIFY_REFINER_MODEL", raising=False)
    with pytest.raises(ModelNotFoundError, match="SFM_DENSIFY_REFINER_MODEL"):
        load_refiner(None)


def test_sha256(tmp_path):
    p = make_tiny_prior_onnx(tmp_path / "m.onnx")
    assert load_prior(p, sha256=file_sha256(p)).kind == "disparity"
    with pytest.raises(ModelError, match=r"m\.onnx: sha256"):
        load_prior(p, sha256="0" * 64)


def test_not_onnx(tmp_path):
    t = tmp_path / "notes.onnx"
    t.write_text("this is not a model")
    with pytest.raises(ModelError, match="notes.onnx: not an ONNX model"):
        load_prior(t)
    e = tmp_path / "empty.onnx"
    e.write_bytes(b"")
    with pytest.raises(ModelError, match="empty.onnx: empty file"):
        load_prior(e)
    z = tmp_path / "ldcm.pt"
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("archive/data.pkl", b"x")
    with pytest.raises(ModelError, match="ldcm.pt: looks like a PyTorch checkpoint.*export-onnx"):
        load_refiner(z)


def test_wrong_input_rank(tmp_path):
    F = TensorProto.FLOAT
    p = save_model(tmp_path / "rank3.onnx", [helper.make_node("Identity", ["image"], ["depth"])],
                   [("image", F, [3, "H", "W"])], [("depth", F, [3, "H", "W"])])
    with pytest.raises(ModelError, match=r"rank3\.onnx: image input 'image' has rank 3, expected 4"):
        load_prior(p)
    p2 = save_model(tmp_path / "chan.onnx", [helper.make_node("Identity", ["image"], ["depth"])],
                    [("image", F, [1, 4, 8, 8])], [("depth", F, [1, 4, 8, 8])])
    with pytest.raises(ModelError, match="chan.onnx: image input 'image' has 4 channels"):
        load_prior(p2)


def test_wrong_output_kind(tmp_path):
    # declared disparity, but the output is a point map
    p = make_tiny_prior_onnx(tmp_path / "liar.onnx", kind="pointmap", metadata=False)
    import onnx

    m = onnx.load(str(p))
    m.metadata_props.add(key="sfm_densify.output_kind", value="disparity")
    onnx.save(m, str(p))
    with pytest.raises(ModelError, match="liar.onnx: declared output kind 'disparity' but output 'points'.*is a point map"):
        load_prior(p)
    # unknown kind
    q = make_tiny_prior_onnx(tmp_path / "odd.onnx", metadata=False)
    m = onnx.load(str(q))
    m.metadata_props.add(key="sfm_densify.output_kind", value="normals")
    onnx.save(m, str(q))
    with pytest.raises(ModelError, match="odd.onnx: metadata sfm_densify.output_kind='normals'"):
        load_prior(q)
    # a prior where a refiner is expected and the other way round
    with pytest.raises(ModelError, match="a.onnx: .*prior model, not a refiner"):
        load_refiner(make_tiny_prior_onnx(tmp_path / "a.onnx"))
    with pytest.raises(ModelError, match="r.onnx: this is a refiner"):
        load_prior(make_tiny_refiner_onnx(tmp_path / "r.onnx"))
    # a disparity prior without metadata as a refiner: missing inputs
    with pytest.raises(ModelError, match="b.onnx: not an LDCM refiner: missing inputs"):
        load_refiner(make_tiny_prior_onnx(tmp_path / "b.onnx", metadata=False))


def test_wrong_view_shape_is_a_clear_error(tmp_path):
    ref = load_refiner(make_tiny_refiner_onnx(tmp_path / "r.onnx"))
    with pytest.raises(ValueError, match="coarse_depth shape"):
        ref.refine(np.zeros((28, 42, 3), np.uint8), np.zeros((28, 42), np.float32),
                   np.zeros((20, 42), np.float32), np.eye(3))
