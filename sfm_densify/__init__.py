"""sfm-densify: dense metric depth, point clouds and meshes from a COLMAP reconstruction.

Stages, one module each: :mod:`.scene` (reading, undistortion), :mod:`.sparse`
(per-view sparse depth from SfM tracks), :mod:`.priors` (dense relative maps),
:mod:`.align` (global affine and Poisson alignment), :mod:`.refine` (refinement
networks), :mod:`.fusion` (Open3D TSDF), :mod:`.export` (files on disk);
:mod:`.pipeline` streams views through them, :mod:`.config` holds every option.
"""

__version__ = "0.2.0"

# cv2 before pycolmap: in the other order their bundled zlibs clash and a PNG write
# aborts the process (see sfm_densify.imageio; our own PNG writer is safe either way).
import cv2  # noqa: E402, F401
import numba  # noqa: E402

# the parallel kernels need no TBB; trying it first only warns about an old system TBB
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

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
