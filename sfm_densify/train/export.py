"""Export a trained LDCM-small run to the refiner's ONNX contract.

``export_run(RUN, OUT.onnx)`` loads ``RUN/model.pt`` (or the latest ``checkpoint.pt``),
exports it with dynamic batch, height and width (sides multiples of
:data:`~.network.MULTIPLE`; the runtime adapter pads a view to them), writes the
``sfm_densify.*`` metadata with the run's provenance (training and data config, commit,
torch version) and checks onnxruntime against PyTorch on random inputs.
"""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..models.export import CONTRACT_VERSION, ExportResult, example_inputs, write_metadata
from ..models.onnx_model import (
    META_CONTRACT,
    META_FAMILY,
    META_NORMALIZATION,
    META_OUTPUT_KIND,
    META_PREFIX,
    META_ROLE,
)
from ..models.refiner_adapter import REFINER_INPUTS, REFINER_OUTPUT
from .network import MULTIPLE, LDCMSmall, LDCMSmallConfig

logger = logging.getLogger(__name__)

FAMILY = "ldcm_small"


def load_run_model(run: "Path | str") -> tuple[LDCMSmall, dict]:
    """The trained network (eval mode) and the run's ``config.json`` (empty if none).

    ``run`` is a run folder (its ``model.pt``, else its ``checkpoint.pt``) or one of those
    files. Raises FileNotFoundError naming the path when there is neither.
    """
    run = Path(run)
    if run.is_file():
        path, name, run = run, run.name, run.parent
    else:
        for name in ("model.pt", "checkpoint.pt"):
            path = run / name
            if path.is_file():
                break
        else:
            raise FileNotFoundError(f"{run}: no model.pt or checkpoint.pt (train first: "
                                    "python -m sfm_densify.train fit)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged file
        raise ValueError(f"{path}: not a readable LDCM-small checkpoint ({exc})") from exc
    if not isinstance(state, dict) or "model" not in state or "network" not in state:
        raise ValueError(f"{path}: not an LDCM-small checkpoint (no 'model' and 'network' entries)")
    model = LDCMSmall(LDCMSmallConfig.from_dict(state["network"]))
    model.load_state_dict(state["model"], strict=True)
    model.eval()
    cfg_path = run / "config.json"
    config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    config["weights_file"] = name
    config["weights_step"] = int(state.get("step", state.get("steps", 0)))
    return model, config


def export_model(model: LDCMSmall, out_path: "Path | str", *, provenance: Optional[dict] = None,
                 opset: int = 17, check: bool = True, check_size: tuple = (224, 320)) -> ExportResult:
    """Write ``model`` as an ONNX refiner file (dynamic batch and sides).

    Parameters
    ----------
    model : LDCMSmall
    out_path : path of the .onnx file (written to a temporary name, then renamed).
    provenance : dict, optional
        Stored as JSON under ``sfm_densify.provenance``.
    check : run onnxruntime and PyTorch on random inputs of ``check_size`` (pixels) and
        of a second size, and report the largest difference.
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    model = model.eval()
    h, w = check_size
    inputs = example_inputs(h, w, seed=0)
    args = tuple(torch.from_numpy(inputs[n]) for n in REFINER_INPUTS)
    dyn = {n: {0: "batch", 2: "height", 3: "width"} for n in REFINER_INPUTS if n != "depth_scale"}
    dyn["depth_scale"] = {0: "batch"}
    dyn[REFINER_OUTPUT] = {0: "batch", 1: "height", 2: "width"}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, args, str(tmp), input_names=list(REFINER_INPUTS), output_names=[REFINER_OUTPUT],
                          dynamic_axes=dyn, opset_version=opset, do_constant_folding=True, dynamo=False)
    meta = {
        META_ROLE: "refiner",
        META_FAMILY: FAMILY,
        META_OUTPUT_KIND: "pointmap",
        META_CONTRACT: CONTRACT_VERSION,
        META_NORMALIZATION: "none",
        META_PREFIX + "patch_size": str(MULTIPLE),
        META_PREFIX + "resize": "pad",
        # the rays are learned without intrinsics; with K at run time the depth is what counts
        META_PREFIX + "points_from": "intrinsics",
        META_PREFIX + "depth_units": "same as sparse_depth",
        META_PREFIX + "depth_scale": "lower median of valid sparse_depth (1 if none)",
        META_PREFIX + "network": json.dumps(model.config.to_dict(), sort_keys=True),
        META_PREFIX + "torch_version": torch.__version__,
        META_PREFIX + "provenance": json.dumps(provenance or {}, sort_keys=True, default=str),
    }
    write_metadata(tmp, meta)
    tmp.replace(out_path)
    result = ExportResult(out_path, meta)
    if check:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out_path), providers=["CPUExecutionProvider"])
        diffs, values = [], []
        for size in (check_size, (check_size[0] + MULTIPLE, check_size[1] + 2 * MULTIPLE)):
            feeds = example_inputs(*size, seed=1)
            ort_out = sess.run([REFINER_OUTPUT], feeds)[0]
            with torch.no_grad():
                ref = model(*[torch.from_numpy(feeds[n]) for n in REFINER_INPUTS]).numpy()
            diffs.append(float(np.max(np.abs(ort_out - ref))))
            values.append(float(np.max(np.abs(ref))))
        result.max_abs_diff, result.max_abs_value = max(diffs), max(values)
        logger.info("onnxruntime vs PyTorch: max abs diff %.3g (max |points| %.3g)", result.max_abs_diff,
                    result.max_abs_value)
    return result


def export_run(run: "Path | str | None", out_path: "Path | str", *, seed: int = 0, **kwargs) -> ExportResult:
    """Export the trained network of ``run`` (a run folder or checkpoint file; see
    :func:`load_run_model` and :func:`export_model`). ``run`` None exports the untrained
    network (weights seeded by ``seed``), for tests and timing."""
    if run is None:
        torch.manual_seed(seed)
        model, config = LDCMSmall().eval(), {"weights": "untrained", "seed": seed}
    else:
        model, config = load_run_model(run)
    return export_model(model, out_path, provenance=config, **kwargs)
