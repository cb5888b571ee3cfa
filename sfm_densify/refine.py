"""Refinement of the coarse (aligned) depth.

Interface
---------
``Refiner.refine(image, sparse_depth, coarse_depth, K) -> RefinerOutput``

* ``image``: (H, W, 3) uint8 RGB, undistorted view.
* ``sparse_depth``: (H, W) float32, 0 = no value, scene units.
* ``coarse_depth``: (H, W) float32 aligned depth, scene units, 0 = no value.
* ``K``: (3, 3) float64 pinhole intrinsics of the undistorted view, pixels.
* ``RefinerOutput.depth``: (H, W) float32 refined depth (camera z), scene units.
* ``RefinerOutput.points``: optional (H, W, 3) float32 point map in the camera frame.

The default, :class:`PassThroughRefiner`, returns the coarse depth unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import numpy as np


@dataclass
class RefinerOutput:
    """Refined depth (H, W) float32, scene units, 0 = no value; optional point map (H, W, 3)."""

    depth: np.ndarray
    points: Optional[np.ndarray] = None


@runtime_checkable
class Refiner(Protocol):
    name: str

    def refine(
        self, image: np.ndarray, sparse_depth: np.ndarray, coarse_depth: np.ndarray, K: np.ndarray
    ) -> RefinerOutput: ...


class PassThroughRefiner:
    """The default refiner: the aligned depth is the result."""

    name = "none"

    def refine(self, image, sparse_depth, coarse_depth, K) -> RefinerOutput:
        return RefinerOutput(depth=np.asarray(coarse_depth, dtype=np.float32))
