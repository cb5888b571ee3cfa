"""Model files: dense priors and the LDCM refiner through onnxruntime.

Public entry points
-------------------
``load_prior(spec, *, sha256=None, providers=None) -> Prior``
    A Depth Anything V2 (disparity) or MoGe (point map) ONNX file.
``load_refiner(spec, *, sha256=None, providers=None) -> Refiner``
    An ONNX file following the LDCM refiner contract (``docs/models.md``),
    e.g. written by ``sfm-densify export-onnx``.
``resolve_model_path(spec, env_var)``
    Path, or name in the cache folder (``$SFM_DENSIFY_CACHE``, default
    ``~/.cache/sfm-densify/models``), or the environment variable
    (``SFM_DENSIFY_PRIOR_MODEL`` / ``SFM_DENSIFY_REFINER_MODEL``).

This package imports neither torch nor onnx: the network definition
(:mod:`.ldcm`) and the exporter (:mod:`.export`) need torch and are imported
only when exporting. Tiny models with known outputs for the tests are built by
``tests/helpers/onnx_models.py`` (needs onnx).
"""

from __future__ import annotations

import logging
import os
from typing import Optional, Sequence

from .onnx_model import (
    CACHE_ENV,
    PRIOR_ENV,
    REFINER_ENV,
    ModelError,
    ModelNotFoundError,
    OnnxModel,
    cache_dir,
    default_providers,
    file_sha256,
    resolve_model_path,
)
from .prior_adapters import DepthAnythingV2Prior, MoGePrior, make_prior
from .refiner_adapter import LDCMRefiner

logger = logging.getLogger(__name__)

__all__ = [
    "load_prior",
    "load_refiner",
    "resolve_model_path",
    "cache_dir",
    "default_providers",
    "file_sha256",
    "ModelError",
    "ModelNotFoundError",
    "OnnxModel",
    "DepthAnythingV2Prior",
    "MoGePrior",
    "LDCMRefiner",
    "PRIOR_ENV",
    "REFINER_ENV",
    "CACHE_ENV",
]


def _resolve(spec, env_var: str, what: str):
    path = resolve_model_path(spec, env_var)
    if path is None:
        raise ModelNotFoundError(
            f"no {what} model given: pass a path or a name, or set ${env_var} "
            f"(names are looked up in {cache_dir()}, set by ${CACHE_ENV})"
        )
    return path


def load_prior(spec: "str | os.PathLike | None" = None, *, sha256: Optional[str] = None,
               providers: Optional[Sequence[str]] = None, family: Optional[str] = None):
    """Open a dense-prior ONNX model and wrap it as a :class:`sfm_densify.priors.Prior`.

    Parameters
    ----------
    spec : path, name or None
        See :func:`resolve_model_path`; None uses ``$SFM_DENSIFY_PRIOR_MODEL``.
    sha256 : str, optional
        Expected hex digest of the file.
    providers : list of str, optional
        onnxruntime providers (default: CUDA when available, else CPU).
    family : {"depth_anything_v2", "moge"}, optional
        Force the adapter; default from metadata, else from the output shapes.

    Returns
    -------
    DepthAnythingV2Prior or MoGePrior

    Raises
    ------
    ModelNotFoundError, ModelError
    """
    path = _resolve(spec, PRIOR_ENV, "prior")
    return make_prior(OnnxModel(path, sha256=sha256, providers=providers), family=family)


def load_refiner(spec: "str | os.PathLike | None" = None, *, sha256: Optional[str] = None,
                 providers: Optional[Sequence[str]] = None, **options):
    """Open an LDCM-contract ONNX model as a :class:`sfm_densify.refine.Refiner`.

    Parameters are as for :func:`load_prior` (``spec`` None uses
    ``$SFM_DENSIFY_REFINER_MODEL``); ``options`` go to :class:`LDCMRefiner`
    (``points_from``, ``keep_holes``, ``max_pixels``).
    """
    path = _resolve(spec, REFINER_ENV, "refiner")
    return LDCMRefiner(OnnxModel(path, sha256=sha256, providers=providers), **options)
