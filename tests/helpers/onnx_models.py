"""Tiny ONNX models with known outputs, for tests and end-to-end runs.

Built with ``onnx.helper`` (needs the ``onnx`` package; no torch, no
downloads), written to a path the caller chooses, a few kB each:

* :func:`make_tiny_prior_onnx` - a Depth Anything V2-like prior (a 1x1
  convolution of the normalised image: a known linear map) or a MoGe-like
  point-map prior;
* :func:`make_tiny_refiner_onnx` - an LDCM-contract refiner whose point map is
  ``[R, sparse_mask, a * coarse_depth + b * depth_scale]``; with the defaults
  (a = 1, b = 0) the refined depth is the coarse depth: the pipeline's output
  is unchanged by the refiner, so it can be checked end to end.

Use :func:`sfm_densify.models.export.export_ldcm_onnx` (``config="small"``)
for a tiny model with the real LDCM architecture (needs torch).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

logger = logging.getLogger(__name__)

OPSET = 17
IR_VERSION = 8


def _dims(height: Optional[int], width: Optional[int]):
    return ["N", 3, height or "H", width or "W"]


def save_model(path, nodes, inputs, outputs, initializers=(), metadata: Optional[dict] = None) -> Path:
    """Assemble and save an ONNX model (opset 17); returns the path.

    ``inputs`` / ``outputs``: lists of ``(name, elem_type, shape)`` with
    ``elem_type`` an ``onnx.TensorProto`` value and shape entries ints or
    strings (symbolic axes).
    """
    import onnx
    from onnx import helper

    graph = helper.make_graph(
        list(nodes),
        "sfm_densify_tiny",
        [helper.make_tensor_value_info(n, t, s) for n, t, s in inputs],
        [helper.make_tensor_value_info(n, t, s) for n, t, s in outputs],
        initializer=list(initializers),
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="sfm-densify-tests")
    model.ir_version = IR_VERSION
    for k, v in (metadata or {}).items():
        model.metadata_props.add(key=str(k), value=str(v))
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def _init(name, array):
    from onnx import numpy_helper

    return numpy_helper.from_array(np.asarray(array, dtype=np.float32), name)


def make_tiny_prior_onnx(
    path,
    kind: str = "disparity",
    *,
    height: Optional[int] = None,
    width: Optional[int] = None,
    input_name: Optional[str] = None,
    weights: Sequence[float] = (0.1, 0.1, 0.1),
    bias: float = 1.0,
    output_rank: int = 3,
    metadata: bool = True,
    metric: bool = False,
    family: Optional[str] = None,
) -> Path:
    """Write a tiny prior model.

    Parameters
    ----------
    path : path
        Where to write the .onnx file.
    kind : {"disparity", "depth", "pointmap"}
        "disparity" / "depth": input ``input_name`` (default ``pixel_values``)
        (N, 3, H, W), ImageNet-normalised; output ``predicted_depth`` =
        ``sum_c weights[c] * x[:, c] + bias``, shape (N, H, W) (``output_rank``
        3) or (N, 1, H, W) (4). The defaults keep it positive.
        "pointmap": MoGe-like; input ``image`` (N, 3, H, W) RGB in [0, 1];
        outputs ``points`` (N, H, W, 3) = ``(G, B, 2 + R)``, ``mask`` (N, H, W)
        = sigmoid(50 (R - 0.5)) (valid where R > 0.5) and, with ``metric``,
        ``metric_scale`` (1,) = 2.
    height, width : int, optional
        Static spatial size; None gives dynamic axes.
    metadata : bool
        Write ``sfm_densify.output_kind`` (and family / metric) metadata.

    Returns
    -------
    Path
    """
    from onnx import TensorProto, helper

    F = TensorProto.FLOAT
    meta = {}
    if kind in ("disparity", "depth"):
        name = input_name or "pixel_values"
        w = np.asarray(weights, dtype=np.float32).reshape(1, 3, 1, 1)
        nodes = [helper.make_node("Conv", [name, "w", "b"], ["conv"])]
        inits = [_init("w", w), _init("b", [bias])]
        hh, ww = height or "H", width or "W"
        if output_rank == 3:
            inits.append(helper.make_tensor("axes", TensorProto.INT64, [1], [1]))
            nodes.append(helper.make_node("Squeeze", ["conv", "axes"], ["predicted_depth"]))
            out_shape = ["N", hh, ww]
        else:
            nodes.append(helper.make_node("Identity", ["conv"], ["predicted_depth"]))
            out_shape = ["N", 1, hh, ww]
        inputs = [(name, F, _dims(height, width))]
        outputs = [("predicted_depth", F, out_shape)]
        if metadata:
            meta = {"sfm_densify.output_kind": kind, "sfm_densify.family": family or "depth_anything_v2",
                    "sfm_densify.role": "prior"}
    elif kind == "pointmap":
        name = input_name or "image"
        wp = np.zeros((3, 3, 1, 1), np.float32)
        wp[0, 1] = wp[1, 2] = wp[2, 0] = 1.0
        inits = [
            _init("wp", wp), _init("bp", [0.0, 0.0, 2.0]),
            _init("wm", np.array([50.0, 0, 0], np.float32).reshape(1, 3, 1, 1)), _init("bm", [-25.0]),
            helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
        ]
        nodes = [
            helper.make_node("Conv", [name, "wp", "bp"], ["p_nchw"]),
            helper.make_node("Transpose", ["p_nchw"], ["points"], perm=[0, 2, 3, 1]),
            helper.make_node("Conv", [name, "wm", "bm"], ["m_logit"]),
            helper.make_node("Sigmoid", ["m_logit"], ["m4"]),
            helper.make_node("Squeeze", ["m4", "axes"], ["mask"]),
        ]
        hh, ww = height or "H", width or "W"
        outputs = [("points", F, ["N", hh, ww, 3]), ("mask", F, ["N", hh, ww])]
        if metric:
            inits.append(_init("scale_const", [2.0]))
            nodes.append(helper.make_node("Identity", ["scale_const"], ["metric_scale"]))
            outputs.append(("metric_scale", F, [1]))
        inputs = [(name, F, _dims(height, width))]
        if metadata:
            meta = {"sfm_densify.output_kind": "pointmap", "sfm_densify.family": family or "moge",
                    "sfm_densify.metric": "true" if metric else "false", "sfm_densify.role": "prior"}
    else:
        raise ValueError(f"kind must be 'disparity', 'depth' or 'pointmap', got {kind!r}")
    return save_model(path, nodes, inputs, outputs, inits, meta)


def make_tiny_refiner_onnx(
    path,
    *,
    height: Optional[int] = None,
    width: Optional[int] = None,
    a: float = 1.0,
    b: float = 0.0,
    metadata: bool = True,
) -> Path:
    """Write a tiny LDCM-contract refiner: ``points = [R, sparse_mask, a * coarse + b * depth_scale]``.

    Inputs and output follow ``docs/models.md`` (``image``, ``sparse_depth``,
    ``sparse_mask``, ``coarse_depth``, ``depth_scale`` -> ``points``
    (N, H, W, 3)); ``height`` / ``width`` None gives dynamic spatial axes (and, as the
    model is pointwise, metadata ``sfm_densify.patch_size=1``: views are fed at their
    own size, so the refined depth is exactly ``a * coarse + b * median``). The
    sparse depth enters with weight 0 (kept so that every input is used).
    """
    from onnx import TensorProto, helper

    F = TensorProto.FLOAT
    hh, ww = height or "H", width or "W"
    img = ["N", 3, hh, ww]
    one = ["N", 1, hh, ww]
    inits = [
        _init("a", [a]), _init("b", [b]), _init("zero", [0.0]),
        helper.make_tensor("shape4", TensorProto.INT64, [4], [-1, 1, 1, 1]),
        helper.make_tensor("s0", TensorProto.INT64, [1], [0]),
        helper.make_tensor("s1", TensorProto.INT64, [1], [1]),
        helper.make_tensor("ax1", TensorProto.INT64, [1], [1]),
    ]
    nodes = [
        helper.make_node("Slice", ["image", "s0", "s1", "ax1"], ["red"]),
        helper.make_node("Mul", ["coarse_depth", "a"], ["ac"]),
        helper.make_node("Reshape", ["depth_scale", "shape4"], ["scale4"]),
        helper.make_node("Mul", ["scale4", "b"], ["bs"]),
        helper.make_node("Mul", ["sparse_depth", "zero"], ["s_zero"]),
        helper.make_node("Add", ["ac", "bs"], ["z0"]),
        helper.make_node("Add", ["z0", "s_zero"], ["z"]),
        helper.make_node("Concat", ["red", "sparse_mask", "z"], ["p_nchw"], axis=1),
        helper.make_node("Transpose", ["p_nchw"], ["points"], perm=[0, 2, 3, 1]),
    ]
    inputs = [("image", F, img), ("sparse_depth", F, one), ("sparse_mask", F, one),
              ("coarse_depth", F, one), ("depth_scale", F, ["N"])]
    outputs = [("points", F, ["N", hh, ww, 3])]
    meta = {}
    if metadata:
        meta = {"sfm_densify.output_kind": "pointmap", "sfm_densify.family": "tiny_linear_refiner",
                "sfm_densify.role": "refiner", "sfm_densify.contract": "1",
                # pointwise: any size works, so dynamic-size inputs need no resize
                "sfm_densify.patch_size": "1"}
    return save_model(path, nodes, inputs, outputs, inits, meta)
