"""Alignment of a relative-depth prior to sparse metric depth (LDCM paper, sec. 3.2).

All maps are (H, W) arrays; depths are in the sparse depth's units (SfM units or
metres), and 0 (or a non-finite value) in ``sparse_depth`` means "no observation".

* :mod:`.global_fit`: ``global_align`` (eq. 2, least-squares scale and shift),
  ``global_align_disparity`` and ``disparity_to_depth`` (the same in disparity space).
* :mod:`.lwlr`: ``lwlr_align``, local weighted linear regression.
* :mod:`.poisson`: ``poisson_align`` (eqs. 1, 3, 4 with the data term in log depth),
  with its system (``poisson_system`` -> :class:`PoissonSystem`) and solvers
  (``solve_poisson_system``: numba multigrid-preconditioned CG, or scipy's direct solve).
"""

from .global_fit import disparity_to_depth, global_align, global_align_disparity
from .lwlr import lwlr_align
from .poisson import PoissonSystem, poisson_align, poisson_matrix, poisson_system, solve_poisson_system

__all__ = [
    "global_align",
    "global_align_disparity",
    "disparity_to_depth",
    "lwlr_align",
    "poisson_align",
    "poisson_system",
    "solve_poisson_system",
    "poisson_matrix",
    "PoissonSystem",
]
