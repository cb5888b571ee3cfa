"""sfm-densify: dense metric depth, point clouds and meshes from a COLMAP reconstruction.

Stages, one module each: :mod:`scene` (reading, undistortion), :mod:`sparse`
(per-view sparse depth from SfM tracks), :mod:`priors` (dense relative maps),
:mod:`align` (global affine and Poisson alignment), :mod:`refine` (refinement
networks), :mod:`fusion` (Open3D TSDF), :mod:`export` (files on disk);
:mod:`pipeline` streams views through them.
"""

__version__ = "0.1.0"

# cv2 before pycolmap: in the other order their bundled zlibs clash and a PNG write
# aborts the process (see sfm_densify.imageio; our own PNG writer is safe either way).
import cv2  # noqa: E402, F401

from .pipeline import Result, densify  # noqa: E402

__all__ = ["densify", "Result", "__version__"]
