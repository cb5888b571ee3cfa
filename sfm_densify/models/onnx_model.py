"""Finding, checking and opening ONNX model files (onnxruntime).

* :func:`resolve_model_path` turns a path, a model name (looked up in the
  cache folder) or an environment variable into a file, or says where it looked.
* :class:`OnnxModel` opens a file with onnxruntime, CPU by default and the CUDA
  execution provider when the installed onnxruntime has it, and exposes the
  inputs, outputs and ``sfm_densify.*`` metadata the adapters check against.

Errors are :class:`ModelNotFoundError` (nothing at the path / name) and
:class:`ModelError` (a file that is not a usable model); both name the file.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..config import PRIOR_ENV, REFINER_ENV  # noqa: F401  (re-exported by sfm_densify.models)
from ..errors import ModelError, ModelNotFoundError

logger = logging.getLogger(__name__)

CACHE_ENV = "SFM_DENSIFY_CACHE"
DEFAULT_CACHE = "~/.cache/sfm-densify/models"

META_PREFIX = "sfm_densify."
META_OUTPUT_KIND = META_PREFIX + "output_kind"  # "disparity" | "depth" | "pointmap"
META_ROLE = META_PREFIX + "role"  # "prior" | "refiner"
META_FAMILY = META_PREFIX + "family"  # "depth_anything_v2" | "moge" | "ldcm" | ...
META_METRIC = META_PREFIX + "metric"  # "true" | "false"
META_CONTRACT = META_PREFIX + "contract"  # "1"
META_NORMALIZATION = META_PREFIX + "input_normalization"  # "imagenet" | "none"

HOW_TO_GET = (
    "To get one: export the LDCM refiner from the authors' checkpoint with "
    "`sfm-densify export-onnx ldcm.pt ldcm.onnx`; for a prior, download a Depth Anything V2 "
    "(or MoGe) ONNX export by hand and pass its path (--prior PATH), set {env}, "
    "or copy it into the cache folder {cache} (see docs/models.md)."
)




def cache_dir() -> Path:
    """The model cache folder: ``$SFM_DENSIFY_CACHE`` or ``~/.cache/sfm-densify/models``."""
    return Path(os.environ.get(CACHE_ENV) or DEFAULT_CACHE).expanduser()


def _looks_like_path(spec: str) -> bool:
    return any(sep in spec for sep in ("/", "\\")) or spec.lower().endswith(".onnx") or spec.startswith("~")


def resolve_model_path(spec: "str | os.PathLike | None", env_var: Optional[str] = None) -> Optional[Path]:
    """Find the model file for ``spec``.

    Parameters
    ----------
    spec : path, name or None
        A path to an ``.onnx`` file; or a model name, looked up in the cache
        folder (:func:`cache_dir`) as ``NAME``, ``NAME.onnx`` and ``NAME/model.onnx``;
        or None to use the environment variable ``env_var``.
    env_var : str, optional
        e.g. ``"SFM_DENSIFY_PRIOR_MODEL"`` or ``"SFM_DENSIFY_REFINER_MODEL"``.

    Returns
    -------
    Path or None
        The file; None when ``spec`` is None and ``env_var`` is unset or empty
        (no model asked for).

    Raises
    ------
    ModelNotFoundError
        Naming every place looked at and how to get a model.
    """
    source = "argument"
    if spec is None or str(spec) == "":
        if not env_var or not os.environ.get(env_var):
            return None
        spec, source = os.environ[env_var], f"${env_var}"
    spec = str(spec)
    hint = HOW_TO_GET.format(env=env_var or PRIOR_ENV, cache=cache_dir())
    p = Path(spec).expanduser()
    if p.is_file():
        return p
    if p.is_dir() and (p / "model.onnx").is_file():
        return p / "model.onnx"
    if _looks_like_path(spec) or p.is_absolute():
        raise ModelNotFoundError(f"model file {str(p)!r} (from {source}) does not exist. {hint}")
    cache = cache_dir()
    candidates = [cache / spec, cache / f"{spec}.onnx", cache / spec / "model.onnx"]
    for c in candidates:
        if c.is_file():
            return c
    looked = ", ".join(str(c) for c in candidates)
    raise ModelNotFoundError(
        f"model {spec!r} (from {source}) not found: looked at {looked} "
        f"(cache folder from ${CACHE_ENV}, default {DEFAULT_CACHE}). {hint}"
    )


def file_sha256(path: "str | os.PathLike", chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def check_sha256(path: Path, expected: Optional[str]) -> None:
    """Raise :class:`ModelError` when ``expected`` is given and differs from the file's sha256."""
    if not expected:
        return
    got = file_sha256(path)
    if got.lower() != expected.strip().lower():
        raise ModelError(f"{path}: sha256 is {got}, expected {expected.strip().lower()}; wrong or damaged file")


def default_providers() -> list:
    """``["CUDAExecutionProvider", "CPUExecutionProvider"]`` when CUDA is available, else CPU."""
    import onnxruntime as ort

    avail = ort.get_available_providers()
    if "CUDAExecutionProvider" in avail:
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


@dataclass(frozen=True)
class TensorInfo:
    """Name, shape (ints, or None for a symbolic / dynamic axis) and element type of an input or output."""

    name: str
    shape: tuple
    dtype: str

    @property
    def rank(self) -> int:
        return len(self.shape)


def _info(arg) -> TensorInfo:
    shape = tuple(d if isinstance(d, int) and d > 0 else None for d in (arg.shape or []))
    return TensorInfo(arg.name, shape, arg.type)


_NP_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64,
             "tensor(int64)": np.int64, "tensor(int32)": np.int32, "tensor(bool)": np.bool_,
             "tensor(uint8)": np.uint8}


class OnnxModel:
    """An ONNX file opened with onnxruntime, with its inputs, outputs and metadata.

    Parameters
    ----------
    path : path
        The .onnx file.
    sha256 : str, optional
        Expected hex digest, checked before opening.
    providers : list of str, optional
        onnxruntime execution providers; default :func:`default_providers`.
    """

    def __init__(self, path, *, sha256: Optional[str] = None, providers: Optional[Sequence[str]] = None):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelNotFoundError(f"model file {str(self.path)!r} does not exist")
        check_sha256(self.path, sha256)
        with open(self.path, "rb") as f:
            head = f.read(4)
        if not head:
            raise ModelError(f"{self.path}: empty file, not an ONNX model")
        if head.startswith(b"PK"):
            raise ModelError(
                f"{self.path}: looks like a PyTorch checkpoint (zip), not an ONNX model; "
                "convert an LDCM checkpoint with `sfm-densify export-onnx CHECKPOINT OUT.onnx`"
            )
        self.providers = list(providers) if providers else default_providers()
        opts = ort.SessionOptions()
        threads = os.environ.get("SFM_DENSIFY_ORT_THREADS")
        if threads:
            opts.intra_op_num_threads = int(threads)
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=self.providers)
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises several types
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"{self.path}: not an ONNX model onnxruntime can open ({msg})") from exc
        self.inputs = [_info(a) for a in self.session.get_inputs()]
        self.outputs = [_info(a) for a in self.session.get_outputs()]
        meta = self.session.get_modelmeta()
        self.metadata = dict(meta.custom_metadata_map or {})
        logger.info(
            "opened %s on %s: inputs %s outputs %s metadata %s",
            self.path, self.session.get_providers()[0],
            [(i.name, i.shape) for i in self.inputs], [(o.name, o.shape) for o in self.outputs],
            {k: v for k, v in self.metadata.items() if k.startswith(META_PREFIX)},
        )

    def meta(self, key: str, default: Optional[str] = None) -> Optional[str]:
        """Metadata value for ``key`` (with or without the ``sfm_densify.`` prefix)."""
        if key in self.metadata:
            return self.metadata[key]
        return self.metadata.get(META_PREFIX + key, default)

    def meta_bool(self, key: str, default: bool = False) -> bool:
        v = self.meta(key)
        if v is None:
            return default
        return str(v).strip().lower() in ("1", "true", "yes", "on")

    def input(self, name: str) -> Optional[TensorInfo]:
        return next((i for i in self.inputs if i.name == name), None)

    def output(self, name: str) -> Optional[TensorInfo]:
        return next((o for o in self.outputs if o.name == name), None)

    def fail(self, what: str) -> ModelError:
        """A :class:`ModelError` about this file, listing its inputs and outputs."""
        ins = ", ".join(f"{i.name}{list(i.shape)}" for i in self.inputs)
        outs = ", ".join(f"{o.name}{list(o.shape)}" for o in self.outputs)
        return ModelError(f"{self.path}: {what} (model inputs: {ins}; outputs: {outs})")

    def cast_for(self, info: TensorInfo, value: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(value, dtype=_NP_TYPES.get(info.dtype, np.float32))

    def run(self, feeds: dict, outputs: Optional[Sequence[str]] = None) -> list:
        """Run the session; input arrays are cast to the declared types. Errors name the file."""
        typed = {}
        for name, value in feeds.items():
            info = self.input(name)
            typed[name] = self.cast_for(info, value) if info is not None else value
        try:
            res = self.session.run(list(outputs) if outputs else None, typed)
        except Exception as exc:  # noqa: BLE001
            shapes = {k: v.shape for k, v in typed.items()}
            raise ModelError(f"{self.path}: onnxruntime failed on inputs {shapes}: {exc}") from exc
        return [np.asarray(r, dtype=np.float32) if np.asarray(r).dtype != np.bool_ else np.asarray(r) for r in res]
