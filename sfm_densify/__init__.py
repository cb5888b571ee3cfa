"""sfm-densify: dense metric depth, point clouds and meshes from a COLMAP reconstruction.

Stages, one module each: :mod:`.scene` (reading, undistortion), :mod:`.sparse`
(per-view sparse depth from SfM tracks), :mod:`.priors` (dense relative maps),
:mod:`.align` (global affine and Poisson alignment), :mod:`.refine` (refinement
networks), :mod:`.fusion` (Open3D TSDF), :mod:`.export` (files on disk);
:mod:`.pipeline` streams views through them, :mod:`.config` holds every option.
"""

__version__ = "0.2.0"

# zlib and cv2 before pycolmap: they load the system libz first, so that pycolmap's own
# exported zlib symbols never capture libz's internal calls (the abort explained in
# sfm_densify.imageio; our PNG writer checks the order and stays safe either way).
import zlib  # noqa: E402, F401

import cv2  # noqa: E402, F401
import numba  # noqa: E402

# the parallel kernels need no TBB; trying it first only warns about an old system TBB
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

from .imageio import guard_numba_mangling as _guard_numba_mangling  # noqa: E402

if _guard_numba_mangling():
    import logging as _logging

    _logging.getLogger(__name__).warning(
        "pycolmap was imported before sfm_densify (and before zlib): its bundled zlib captures the "
        "system libz in this process, so zlib compression would abort. sfm_densify works around it "
        "(stored PNG blocks, numba symbol names without zlib); other libraries' zlib use may still "
        "abort. Import sfm_densify (or zlib) before pycolmap to avoid this.")

from .config import PRESETS, DensifyConfig, DepthConfig, FusionConfig  # noqa: E402
from .errors import (ConfigError, DensifyError, EmptyResultError, ImageReadError, ModelError,  # noqa: E402
                     ModelNotFoundError, SceneError, SfmDensifyError)
from .pipeline import Result, densify, densify_view, depth_stage, fuse_stage  # noqa: E402

__all__ = [
    "densify", "depth_stage", "fuse_stage", "densify_view", "Result",
    "DensifyConfig", "DepthConfig", "FusionConfig", "PRESETS",
    "SfmDensifyError", "ConfigError", "SceneError", "ImageReadError", "ModelError", "ModelNotFoundError",
    "DensifyError", "EmptyResultError", "__version__",
]
