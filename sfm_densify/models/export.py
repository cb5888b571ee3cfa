"""Export the LDCM refiner (PyTorch) to the project's ONNX contract.

``export_ldcm_onnx(checkpoint, out_path, config="vitb", height=476, width=644)``
builds :class:`sfm_densify.models.ldcm.LDCM`, loads the authors' checkpoint
(``strict=True``; None = random weights), traces it at a fixed input size and
writes an ONNX file with inputs ``image, sparse_depth, sparse_mask,
coarse_depth, depth_scale``, output ``points`` and ``sfm_densify.*`` metadata
(``docs/models.md``). Optionally compares onnxruntime against PyTorch.

Needs torch and onnx (``pip install torch==2.13.0 onnx``).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..geometry import lower_median
from .onnx_model import (
    META_CONTRACT,
    META_FAMILY,
    META_NORMALIZATION,
    META_OUTPUT_KIND,
    META_PREFIX,
    META_ROLE,
    file_sha256,
)
from .refiner_adapter import REFINER_INPUTS, REFINER_OUTPUT

logger = logging.getLogger(__name__)

CONTRACT_VERSION = "1"


@dataclass
class ExportResult:
    """What :func:`export_ldcm_onnx` wrote.

    Attributes
    ----------
    path : Path
    metadata : dict
        The ``sfm_densify.*`` metadata written.
    max_abs_diff : float or None
        max |onnxruntime - PyTorch| over the point map on the check inputs
        (scene units), None when not checked.
    max_abs_value : float or None
        max |PyTorch points| on the same inputs, for scale.
    """

    path: Path
    metadata: dict = field(default_factory=dict)
    max_abs_diff: Optional[float] = None
    max_abs_value: Optional[float] = None


def example_inputs(height: int, width: int, *, seed: int = 0, density: float = 0.01,
                   depth_range: tuple = (1.0, 10.0)) -> dict:
    """Random contract inputs (numpy, float32) for checks and timing.

    A smooth random depth field; ``density`` of its pixels as the sparse depth;
    the coarse depth is the field with 1 % multiplicative noise and a hole in
    the top rows (0).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    lo, hi = depth_range
    field_ = lo + (hi - lo) * (0.5 + 0.25 * np.sin(xx / width * 6.0) + 0.25 * np.cos(yy / height * 4.0))
    mask = rng.random((height, width)) < density
    sparse = np.where(mask, field_, 0).astype(np.float32)
    coarse = (field_ * (1 + 0.01 * rng.standard_normal((height, width)))).astype(np.float32)
    coarse[: max(1, height // 10)] = 0
    image = rng.random((1, 3, height, width), dtype=np.float32)
    med = lower_median(sparse)
    return {
        "image": image,
        "sparse_depth": sparse[None, None],
        "sparse_mask": mask.astype(np.float32)[None, None],
        "coarse_depth": coarse[None, None],
        "depth_scale": np.array([med], dtype=np.float32),
    }


def write_metadata(path: "str | Path", meta: dict) -> None:
    """Replace an ONNX file's ``metadata_props`` with ``meta`` (producer: sfm-densify)."""
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    proto.producer_name = "sfm-densify"
    onnx.save(proto, str(path))


def _check_size(height: int, width: int) -> None:
    # multiples of the ViT patch; >= 56 so the depth encoder's stride-32 stage has a pixel
    if height % 14 or width % 14 or height < 56 or width < 56:
        raise ValueError(f"height and width must be multiples of 14 and >= 56, got {height}x{width}")


def build_model(checkpoint, config: str = "vitb", *, height: int, width: int, seed: int = 0):
    """The LDCM network with weights, eval mode, position embedding frozen for (height, width)."""
    from .ldcm import PATCH_SIZE, load_ldcm_checkpoint

    _check_size(height, width)
    model = load_ldcm_checkpoint(checkpoint, config, seed=seed)
    model.pretrained.freeze_position_embedding(height // PATCH_SIZE, width // PATCH_SIZE)
    return model


def torch_points(model, inputs: dict) -> np.ndarray:
    """Run the PyTorch model on numpy contract inputs; (B, H, W, 3) float32."""
    import torch

    with torch.no_grad():
        out = model(*[torch.from_numpy(np.ascontiguousarray(inputs[n])) for n in REFINER_INPUTS])
    return out.numpy()


def export_ldcm_onnx(
    checkpoint_path: "str | Path | None",
    out_path: "str | Path",
    *,
    config: str = "vitb",
    height: int = 476,
    width: int = 644,
    opset: int = 17,
    seed: int = 0,
    dynamic_batch: bool = False,
    check: bool = True,
    extra_metadata: Optional[dict] = None,
) -> ExportResult:
    """Export LDCM to an ONNX file following the refiner contract.

    Parameters
    ----------
    checkpoint_path : path or None
        The authors' ``ldcm.pt`` (keys ``pretrained.*``, ``depth_encoder.*``,
        ``head.*``; ``moge.*`` is dropped); None exports random weights
        (seeded by ``seed``), for tests and timing.
    out_path : path
        The .onnx file to write (parent folders are created).
    config : {"vitb", "small"}
        "vitb" is the published model; "small" a tiny one for tests.
    height, width : int
        Fixed network input size in pixels, multiples of 14. The runtime
        adapter fits and pads any view into it. Default 476 x 644 (34 x 46
        patches) for 480 x 640 views.
    opset : int
        ONNX opset (>= 17 for LayerNormalization).
    dynamic_batch : bool
        Make the batch axis dynamic (the adapter always feeds 1).
    check : bool
        Run onnxruntime on random inputs and compare with PyTorch.

    Returns
    -------
    ExportResult
    """
    import torch

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    model = build_model(checkpoint_path, config, height=height, width=width, seed=seed)
    inputs = example_inputs(height, width, seed=seed)
    args = tuple(torch.from_numpy(inputs[n]) for n in REFINER_INPUTS)
    dyn = None
    if dynamic_batch:
        dyn = {n: {0: "batch"} for n in (*REFINER_INPUTS, REFINER_OUTPUT)}
    logger.info("exporting LDCM %s at %dx%d, opset %d -> %s", config, height, width, opset, out_path)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about fixed sizes: intended (static export)
        torch.onnx.export(
            model,
            args,
            str(out_path),
            input_names=list(REFINER_INPUTS),
            output_names=[REFINER_OUTPUT],
            dynamic_axes=dyn,
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )
    meta = {
        META_ROLE: "refiner",
        META_FAMILY: "ldcm",
        META_OUTPUT_KIND: "pointmap",
        META_CONTRACT: CONTRACT_VERSION,
        META_NORMALIZATION: "none",
        META_PREFIX + "config": config,
        META_PREFIX + "patch_size": "14",
        META_PREFIX + "input_height": str(height),
        META_PREFIX + "input_width": str(width),
        META_PREFIX + "depth_units": "same as sparse_depth",
        META_PREFIX + "depth_scale": "lower median of valid sparse_depth (1 if none)",
        META_PREFIX + "weights": "random" if checkpoint_path is None else Path(checkpoint_path).name,
        META_PREFIX + "torch_version": torch.__version__,
    }
    if checkpoint_path is not None:
        meta[META_PREFIX + "checkpoint_sha256"] = file_sha256(checkpoint_path)
    meta.update({str(k): str(v) for k, v in (extra_metadata or {}).items()})
    write_metadata(out_path, meta)
    result = ExportResult(out_path, meta)
    if check:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out_path), providers=["CPUExecutionProvider"])
        ort_out = sess.run([REFINER_OUTPUT], inputs)[0]
        ref = torch_points(model, inputs)
        result.max_abs_diff = float(np.max(np.abs(ort_out - ref)))
        result.max_abs_value = float(np.max(np.abs(ref)))
        logger.info("onnxruntime vs PyTorch: max abs diff %.3g (max |points| %.3g)",
                    result.max_abs_diff, result.max_abs_value)
    return result
