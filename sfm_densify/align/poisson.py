"""Poisson (gradient-domain) alignment of a relative prior to sparse metric depth.

LDCM paper, sec. 3.2, eqs. 1, 3, 4, with the data term in log depth.

Poisson objective
-----------------
With x = log D the unknown log depth, f = log(alpha * (D_r + gamma)) the log of the
globally aligned depth (gamma = beta / alpha, so grad f = grad log(D_r + gamma) is
the paper's target field G), and r = x - f the log correction::

    E(x) = sum_{(p,q) edges} c_pq ((x_p - x_q) - (f_p - f_q))^2
         + lam * sum_{i in anchors} w_i (x_i - log S_i)^2
         + eps * sum_p (x_p - f_p)^2

Edges are the 4-neighbour pairs of valid pixels, c_pq = (c_p + c_q) / 2 from the
optional per-pixel ``gradient_confidence`` (default 1), w_i the per-point weights
and eps (default 1e-6 per pixel) pulls pixels that no anchor reaches (a connected
region without any sparse point) to the global fit and makes the system definite.
Its minimiser solves the sparse SPD system::

    (L_c + diag(lam * w) + eps * I) r = lam * w * (log S - f)

with L_c the weighted graph Laplacian. The target field is exactly the discrete
gradient of f, so r is a weighted harmonic membrane interpolation of the log
residuals log S_i - f_i at the anchors and the result is D = exp(f + r).

Units: x, f, r are natural logs of depth (dimensionless); c_pq, lam, w_i and eps are
dimensionless weights, so lam = 1 weighs one anchor like one unit-confidence edge.
The weights are stored in float32 (relative rounding < 6e-8) and that rounded system
is the one both solvers solve.

Solvers
-------
``solver="multigrid"`` (default): conjugate gradients preconditioned by one symmetric
aggregation-multigrid V-cycle per iteration: piecewise-constant 2x2 aggregation,
Galerkin coarse operators (again 5-point stencils; their edges scaled by 0.5, which
undoes the over-stiffness of plain aggregation), one red-black Gauss-Seidel sweep
before and after the coarse correction, a dense Cholesky solve on the coarsest level
(<= 100 pixels). Numba kernels (``cache=True``), each pass fused over the rows and
run over column-split rows (even and odd columns apart, so that a red-black colour is
contiguous and vectorises: see ``_multigrid``); hierarchy, residual and search
directions in float32, iterate in float64, stopping on the true residual
||b - A r|| <= rtol ||b|| recomputed in float64 (CG restarts from it when the float32
recursion drifted). Memory is linear in the pixel count, and the
iteration count does not grow with the number of anchors (a V-cycle removes the smooth
error that plain CG would need many iterations for). The first call in a fresh
environment compiles the kernels; later processes load them from numba's cache.
``solver="direct"``: ``scipy.sparse.linalg.spsolve`` (SuperLU) on the same system, the
reference.

Isolated anchors and spikes
---------------------------
A single pixel has no capacity in 2D: on a fine grid the harmonic correction around
an isolated anchor is a narrow logarithmic dip ("spike") and decays to the mean of the
other anchors a few pixels away. ``anchor_radius=rho > 0`` splats every anchor over the
disk N_rho(a_i) = {p : |p - a_i| <= rho} of valid pixels and replaces the data term by::

    lam * sum_i w_i sum_{p in N_rho(a_i)} (x_p - f_p - (log S_i - f_{a_i}))^2

i.e. the anchor's log residual (not its raw depth) is asserted over its footprint, so
the prior's relative shape inside the disk is kept while the anchor gains capacity.
Overlapping disks average their residuals. ``anchor_radius=0`` is the point objective.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Optional

import numba as nb
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _multigrid
from ._common import check_pair, point_weights, sparse_mask, valid_mask
from .global_fit import affine_fit

logger = logging.getLogger(__name__)

__all__ = ["PoissonSystem", "poisson_align", "poisson_system", "solve_poisson_system", "poisson_matrix"]

_JIT = dict(cache=True, nogil=True, error_model="numpy")

# poisson_align keeps one set of buffers per thread for the last view shape: allocating
# ~25 MB afresh per 640x480 view cost up to 10 ms of page faults.
_local = threading.local()


def _buffers(H: int, W: int, coarsest: int):
    """This thread's (system arrays, solver workspace) for (H, W), made on first use."""
    held = getattr(_local, "held", None)
    if held is None or held[0] != (H, W, coarsest):
        split = _multigrid.split_shape(H + 2, W + 2)
        arrays = dict(f=np.empty((H, W)), cx_s=np.zeros(split, dtype=np.float32),
                      cy_s=np.zeros(split, dtype=np.float32), d_s=np.zeros(split, dtype=np.float32),
                      b_s=np.zeros(split))
        held = _local.held = ((H, W, coarsest), arrays, _multigrid.Workspace((H + 2, W + 2), coarsest))
    return held[1], held[2]


@dataclass
class PoissonSystem:
    """The assembled problem of :func:`poisson_align`: (L_c + diag(d)) r = b for the log correction r.

    The weights and the right-hand side are kept in the multigrid solver's column-split
    layout (``_multigrid``: padded by one pixel, even and odd columns apart); the ``cx``,
    ``cy``, ``d``, ``b`` properties give them as (H, W) arrays (new copies).

    Attributes
    ----------
    f : (H, W) float64 log of the globally aligned depth (0 outside ``valid``).
    cx_s : column-split float32 weight of the edge (i, j)-(i, j+1) (0 on the last column).
    cy_s : column-split float32 weight of the edge (i, j)-(i+1, j) (0 on the last row).
    d_s : column-split float32 diagonal data + eps term.
    b_s : column-split float64 right-hand side.
    valid : (H, W) bool pixels solved for.
    alpha, beta : the global fit, depth space (S ~ alpha * D_r + beta).
    n_points : anchors used.
    max_residual : largest |log S_i - f_i| over the anchors: the correction r is bounded by it
        everywhere (the system matrix is a diagonally dominant M-matrix and b = diag(lam w) res,
        so r is a weighted average of the anchor residuals and 0).

    The weights are stored in float32 (relative rounding below 6e-8); both solvers
    solve the system with these rounded values.
    """

    f: np.ndarray
    cx_s: np.ndarray
    cy_s: np.ndarray
    d_s: np.ndarray
    b_s: np.ndarray
    valid: np.ndarray
    alpha: float
    beta: float
    n_points: int
    max_residual: float = math.inf

    def _natural(self, s: np.ndarray) -> np.ndarray:
        H, W = self.valid.shape
        return _multigrid.to_natural(s, H + 2, W + 2)[1:-1, 1:-1]

    @property
    def cx(self) -> np.ndarray:
        return self._natural(self.cx_s)

    @property
    def cy(self) -> np.ndarray:
        return self._natural(self.cy_s)

    @property
    def d(self) -> np.ndarray:
        return self._natural(self.d_s)

    @property
    def b(self) -> np.ndarray:
        return self._natural(self.b_s)


@nb.njit(**_JIT)
def _assemble(vm, rel, a, b, floor, c, conf, has_conf, eps, F, CX, CY, D):
    """F = log(max(a * rel + b, floor)) + c on ``vm`` and 0 elsewhere (the log prior, in one
    pass: numpy's float64 log alone took 3 ms per 480x640 view); column-split edge weights
    CX, CY (c_pq = (c_p + c_q) / 2 between valid 4-neighbours), D = eps on valid pixels.
    Every interior entry is written except CX's last column and CY's last row, which (with
    the padding) must be zero."""
    H, W = vm.shape
    for i in range(H):
        v = vm[i]
        r = rel[i]
        f = F[i]
        for j in range(W):
            f[j] = math.log(max(a * r[j] + b, floor)) + c if v[j] else 0.0
        for h in range(2):  # columns j = 2 k + h sit at [i + 1, h, k + 1]
            n = (W + 1 - h) // 2
            ne = (W - h) // 2  # those with a right neighbour
            d = D[i + 1, h]
            for k in range(n):
                d[k + 1] = eps * v[2 * k + h]
            cx = CX[i + 1, h]
            if has_conf:
                cr = conf[i]
                for k in range(ne):
                    j = 2 * k + h
                    cx[k + 1] = 0.5 * (cr[j] + cr[j + 1]) * (v[j] & v[j + 1])
            else:
                for k in range(ne):
                    j = 2 * k + h
                    cx[k + 1] = np.float32(v[j] & v[j + 1])
            if i + 1 < H:
                vn = vm[i + 1]
                cy = CY[i + 1, h]
                if has_conf:
                    cr = conf[i]
                    cn = conf[i + 1]
                    for k in range(n):
                        j = 2 * k + h
                        cy[k + 1] = 0.5 * (cr[j] + cn[j]) * (v[j] & vn[j])
                else:
                    for k in range(n):
                        j = 2 * k + h
                        cy[k + 1] = np.float32(v[j] & vn[j])


@nb.njit(**_JIT)
def _scatter_anchors(D, Bs, vm, ys, xs, wa, res, oy, ox):
    """Adds lam w_i over each anchor's footprint to D and lam w_i res_i to Bs (column-split)."""
    H, W = vm.shape
    for a in range(len(ys)):
        for t in range(len(oy)):
            i = ys[a] + oy[t]
            j = xs[a] + ox[t]
            if i < 0 or i >= H or j < 0 or j >= W or not vm[i, j]:
                continue
            D[i + 1, j & 1, (j >> 1) + 1] += wa[a]
            Bs[i + 1, j & 1, (j >> 1) + 1] += wa[a] * res[a]


@nb.njit(**_JIT)
def _log_result(F, Xs, vm, out):
    """out = float32(F + r) on valid pixels, -inf elsewhere (exp gives 0 there); r from
    the column-split Xs, or 0 where Xs is None."""
    H, W = F.shape
    for i in range(H):
        f = F[i]
        v = vm[i]
        o = out[i]
        if Xs is not None:
            x0 = Xs[i + 1, 0]
            x1 = Xs[i + 1, 1]
            for k in range((W + 1) // 2):
                j = 2 * k
                o[j] = f[j] + x0[k + 1] if v[j] else -np.inf
            for k in range(W // 2):
                j = 2 * k + 1
                o[j] = f[j] + x1[k + 1] if v[j] else -np.inf
        else:
            for j in range(W):
                o[j] = f[j] if v[j] else -np.inf


def _footprint(radius: float) -> tuple[np.ndarray, np.ndarray]:
    r = int(math.floor(radius))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dy * dy + dx * dx <= radius * radius + 1e-9
    return dy[keep].astype(np.int64), dx[keep].astype(np.int64)


def poisson_system(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    gradient_confidence: Optional[np.ndarray] = None,
    lam: float = 1.0,
    eps: float = 1e-6,
    anchor_radius: float = 0.0,
    global_fit: bool = True,
    _arrays: Optional[dict] = None,
) -> PoissonSystem:
    """Assemble the Poisson problem of :func:`poisson_align` (same parameters).

    ``_arrays`` (private): preallocated f, cx_s, cy_s, d_s, b_s to assemble into.

    Returns
    -------
    :class:`PoissonSystem`.
    """
    relative_depth = np.asarray(relative_depth, dtype=np.float64)
    sparse_depth = np.asarray(sparse_depth, dtype=np.float64)
    check_pair(relative_depth, sparse_depth)
    if not lam > 0 or not eps > 0:
        raise ValueError(f"lam ({lam}) and eps ({eps}) must be > 0")
    H, W = relative_depth.shape
    vm = valid_mask(relative_depth, valid)
    m = sparse_mask(sparse_depth, vm)
    if weights is not None:
        w_full = point_weights(weights, (H, W), m)
        m &= w_full > 0
    ys, xs = np.divmod(np.flatnonzero(m), W)  # np.nonzero of a 2-D mask is 10x slower
    n = len(ys)
    if n == 0:
        raise ValueError("poisson_align: no sparse point with a valid prior value (and weight > 0)")
    s_pts = sparse_depth[ys, xs]
    d_pts = relative_depth[ys, xs]
    w_pts = np.ones(n) if weights is None else w_full[ys, xs]

    floor = logscale = 0.0
    if global_fit:
        alpha, beta = affine_fit(d_pts, s_pts, w_pts)
        # D_r + gamma <= 0 can happen far from the points with a shifted fit: floor the
        # aligned depth at a tenth of the smallest sparse depth so that log stays finite.
        floor = 0.1 * float(s_pts.min())
    else:
        # "Poisson w/o global alignment": G = grad log D_r with D_r unshifted. A constant
        # log scale (weighted mean log ratio) only sets the level the eps term pulls to.
        with np.errstate(invalid="ignore"):
            vm = vm & (relative_depth > 0)
        keep = vm[ys, xs]
        if not keep.any():
            raise ValueError("poisson_align: no sparse point where the prior is positive")
        ys, xs, s_pts, d_pts, w_pts = ys[keep], xs[keep], s_pts[keep], d_pts[keep], w_pts[keep]
        n = len(ys)
        logscale = float(np.sum(w_pts * (np.log(s_pts) - np.log(d_pts))) / np.sum(w_pts))
        alpha, beta = math.exp(logscale), 0.0

    if gradient_confidence is None:
        conf, has_conf = np.ones((1, 1)), False
    else:
        conf = np.asarray(gradient_confidence, dtype=np.float64)
        if conf.shape != (H, W):
            raise ValueError(f"gradient_confidence {conf.shape} must be {(H, W)}")
        conf, has_conf = np.where(np.isfinite(conf), np.maximum(conf, 0.0), 0.0), True

    # Weights are stored in float32 (the multigrid works on them directly); the system
    # both solvers solve is the one with these rounded weights (relative change < 6e-8).
    split = _multigrid.split_shape(H + 2, W + 2)
    if _arrays is None:
        f = np.empty((H, W))
        cx_s, cy_s, d_s = (np.zeros(split, dtype=np.float32) for _ in range(3))
        b_s = np.zeros(split)
    else:
        f, cx_s, cy_s, d_s, b_s = (_arrays[k] for k in ("f", "cx_s", "cy_s", "d_s", "b_s"))
        # _assemble rewrites every interior entry of cx_s, cy_s and d_s that can be
        # non-zero (the last column of cx, the last row of cy and the padding are never
        # written); the anchors only add to b_s
        b_s.fill(0)
    # f = log(max(gain * D_r + shift, floor)) + offset; without the global fit floor is 0,
    # as vm holds only pixels with D_r > 0
    gain, shift, offset = (float(alpha), float(beta), 0.0) if global_fit else (1.0, 0.0, logscale)
    _assemble(vm, relative_depth, gain, shift, float(floor), offset, conf, has_conf, float(eps), f, cx_s, cy_s, d_s)
    res = np.log(s_pts) - f[ys, xs]  # log residuals at the anchors
    oy, ox = _footprint(anchor_radius) if anchor_radius > 0 else (np.zeros(1, np.int64),) * 2
    _scatter_anchors(d_s, b_s, vm, ys.astype(np.int64), xs.astype(np.int64), lam * w_pts, res,
                     oy, ox)
    return PoissonSystem(f=f, cx_s=cx_s, cy_s=cy_s, d_s=d_s, b_s=b_s, valid=vm, alpha=float(alpha),
                         beta=float(beta), n_points=n, max_residual=float(np.abs(res).max()))


def solve_poisson_system(
    system: PoissonSystem,
    *,
    solver: str = "multigrid",
    rtol: float = 1e-4,
    maxiter: int = 200,
    coarsest: int = 100,
    edge_scale: float = 0.5,
    _workspace: Optional[_multigrid.Workspace] = None,
    _natural: bool = True,
) -> tuple[np.ndarray, dict]:
    """Solve (L_c + diag(d)) r = b of :func:`poisson_system` for the log correction r.

    Parameters
    ----------
    system : from :func:`poisson_system`.
    solver : {"multigrid", "direct"}
        Multigrid-preconditioned CG (numba) or ``scipy.sparse.linalg.spsolve`` (the
        reference: SuperLU on the valid pixels).
    rtol : float
        Multigrid stopping rule ||b - A r||_2 <= rtol ||b||_2 / max(1, max_i lam w_i)
        (checked on the true float64 residual).
    maxiter : int
        PCG iteration cap (a warning is logged when it is reached).
    coarsest : int
        Coarsen until a level has at most this many pixels; that level is solved densely.
    edge_scale : float
        Scale of the coarse-level edge weights (0.5: see ``_coarsen``).
    _workspace : private; the solver's buffers (then ``r_p`` is a view into them).
    _natural : private; False: r comes back in the multigrid's column-split layout.

    Returns
    -------
    r_p : (H + 2, W + 2) float64 correction, padded by one pixel (0 there and outside
    ``valid``); info : dict (solver, iterations, levels, seconds).
    """
    vm = system.valid
    H, W = vm.shape
    t0 = time.perf_counter()
    if solver == "direct":
        r_p = np.zeros((H + 2, W + 2))
        r_p[1:-1, 1:-1] = _solve_direct(system.cx, system.cy, system.d, system.b, vm)
        if not _natural:
            r_p = _multigrid.to_split(r_p)
        info = dict(solver="direct", iterations=0, levels=1)
    elif solver == "multigrid":
        ws = _workspace if _workspace is not None else _multigrid.Workspace((H + 2, W + 2), int(coarsest))
        # b scales with the anchor weights while the error of the far field does not:
        # tighten the tolerance by the heaviest anchor so heavy weights keep the accuracy
        rtol_eff = float(rtol) / max(1.0, float(system.d_s.max()))
        r_p, it, levels = _multigrid.solve(system.cx_s, system.cy_s, system.d_s, system.b_s,
                                           np.float32(edge_scale), int(coarsest), rtol_eff, int(maxiter), ws,
                                           natural=_natural)
        if it >= maxiter:
            logger.warning("poisson multigrid: no convergence to rtol %.1e in %d iterations",
                           rtol, maxiter)
        if _natural:  # (the solver leaves invalid pixels at 0 already; kept as a guarantee)
            r_p[1:-1, 1:-1][~vm] = 0.0
        info = dict(solver="multigrid", iterations=int(it), levels=int(levels))
    else:
        raise ValueError(f"solver must be 'multigrid' or 'direct', got {solver!r}")
    info["seconds"] = time.perf_counter() - t0
    return r_p, info


def poisson_matrix(cx, cy, d, vm) -> sp.csr_matrix:
    """The system matrix over the valid pixels (raster order), in CSR.

    Parameters
    ----------
    cx : (H, W) edge weights to the right neighbour; cy : (H, W) to the one below;
    d : (H, W) diagonal (anchor and eps) terms; vm : (H, W) bool valid pixels.
    """
    cx, cy, d = (np.asarray(a, dtype=np.float64) for a in (cx, cy, d))
    H, W = d.shape
    idx = -np.ones((H, W), dtype=np.int64)
    nv = int(vm.sum())
    idx[vm] = np.arange(nv)
    rows, cols, vals = [], [], []
    diag = d[vm].copy()
    for c, a, bb in (
        (cx[:, :-1], idx[:, :-1], idx[:, 1:]),
        (cy[:-1, :], idx[:-1, :], idx[1:, :]),
    ):
        e = (c > 0) & (a >= 0) & (bb >= 0)
        pa, pb, ce = a[e], bb[e], c[e]
        rows += [pa, pb]
        cols += [pb, pa]
        vals += [-ce, -ce]
        np.add.at(diag, pa, ce)
        np.add.at(diag, pb, ce)
    rows.append(np.arange(nv))
    cols.append(np.arange(nv))
    vals.append(diag)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(nv, nv))


def _solve_direct(cx, cy, d, b, vm) -> np.ndarray:
    """scipy spsolve of the same system over the valid pixels (the reference)."""
    A = poisson_matrix(cx, cy, d, vm).tocsc()
    r = np.zeros(d.shape)
    r[vm] = spla.spsolve(A, np.asarray(b)[vm])
    return r


def poisson_align(
    relative_depth: np.ndarray,
    sparse_depth: np.ndarray,
    *,
    weights: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    gradient_confidence: Optional[np.ndarray] = None,
    lam: float = 1.0,
    eps: float = 1e-6,
    anchor_radius: float = 0.0,
    global_fit: bool = True,
    solver: str = "multigrid",
    rtol: float = 1e-4,
    skip_below: float = 1e-6,
    return_info: bool = False,
    **solver_options,
):
    """Metric dense depth from a relative prior and sparse depth (eqs. 1-4, log data term).

    Minimises the objective of the module docstring (to ``rtol``; ``solver="direct"``
    exactly).

    Parameters
    ----------
    relative_depth : (H, W) float
        Relative depth D_r, affine to the truth in depth space. Non-finite pixels are
        left out (returned as 0). For a disparity prior use :func:`disparity_to_depth`
        first.
    sparse_depth : (H, W) float
        Metric depth S (SfM units or metres), 0 or non-finite = no value.
    weights : (H, W) float >= 0, optional
        Per-point weights w_i of the data term (default 1); 0 drops a point.
    valid : (H, W) bool, optional
        Pixels to solve for; outside, no edge, no anchor, output 0.
    gradient_confidence : (H, W) float >= 0, optional
        Per-pixel confidence c_p of the gradient term (edge weight (c_p + c_q) / 2);
        c = 0 cuts a pixel from its neighbours (it then follows the global fit).
    lam : float
        Data-term weight relative to one unit-confidence edge (dimensionless: both
        terms are in squared log depth).
    eps : float
        Per-pixel pull towards the global fit (keeps the problem definite).
    anchor_radius : float
        Footprint radius in pixels of each anchor (0 = point anchors); see the module
        docstring ("Isolated anchors and spikes") for the objective.
    global_fit : bool
        False: the ablation "Poisson without global alignment", G = grad log D_r with
        D_r unshifted (pixels where D_r <= 0 are left out).
    solver : {"multigrid", "direct"}
        See :func:`solve_poisson_system`; ``solver_options`` are passed on to it.
    rtol : float
        Relative residual of the multigrid solve (see :func:`solve_poisson_system`). The
        default 1e-4 keeps the log depth within 4e-5 of the direct solve on every pattern
        and variant of ``bench/bench_align_speed.py``, and within 9e-6 on its real priors
        (1e-5: within 2e-6, one or two more iterations, up to 35% more time).
    skip_below : float
        No multigrid solve where every anchor's log residual to the global fit is at most
        this: the correction is bounded by the largest one (:class:`PoissonSystem`), so the
        result is the global fit within ``skip_below`` in log depth. The embedded prior
        interpolates the sparse points, and its residuals stay below 4e-7 (float32
        rounding). ``solver="direct"`` always solves.
    return_info : bool
        Also return a dict (alpha, beta, n_points, solver info, timings in seconds).

    Returns
    -------
    depth : (H, W) float32 depth in the units of ``sparse_depth``; 0 outside ``valid``.
    info : dict, only with ``return_info``.

    Notes
    -----
    Degenerate inputs: no usable sparse point raises ``ValueError``. One point (with
    point anchors): the scale-only fit passes through it, the correction is 0 and the
    result is (S_1 / D_r,1) * D_r. All points at one depth: the affine fit is
    degenerate (alpha = 0), the scale-only fit is the global fit (see
    :func:`global_align`) and the correction bends it towards the points. Non-finite
    prior values are left out; the output is finite everywhere.
    """
    t0 = time.perf_counter()
    shape = np.shape(relative_depth)
    arrays = workspace = None
    if solver == "multigrid" and len(shape) == 2:
        arrays, workspace = _buffers(shape[0], shape[1], int(solver_options.get("coarsest", 100)))
    system = poisson_system(relative_depth, sparse_depth, weights=weights, valid=valid,
                            gradient_confidence=gradient_confidence, lam=lam, eps=eps,
                            anchor_radius=anchor_radius, global_fit=global_fit, _arrays=arrays)
    t1 = time.perf_counter()
    vm, f = system.valid, system.f
    H, W = f.shape
    r_s = None  # the column-split correction, where one is solved for
    if system.n_points == 1 and anchor_radius <= 0 and global_fit:
        info = dict(solver="none (one point: scale-only fit)", iterations=0, levels=0,
                    seconds=0.0)
    elif solver == "multigrid" and system.max_residual <= skip_below:
        # |r| <= max_residual everywhere: the global fit already passes through the points
        # (a prior interpolated from them, as the embedded one is); the direct solver, the
        # reference, always solves
        info = dict(solver=f"none (anchors within {skip_below:g} of the global fit)", iterations=0,
                    levels=0, seconds=0.0)
    else:
        r_s, info = solve_poisson_system(system, solver=solver, rtol=rtol, _workspace=workspace,
                                         _natural=False, **solver_options)
    out = np.empty((H, W), dtype=np.float32)
    _log_result(f, r_s, vm, out)
    np.exp(out, out=out)
    if return_info:
        info = dict(info, alpha=system.alpha, beta=system.beta,
                    n_points=system.n_points, setup_seconds=t1 - t0,
                    total_seconds=time.perf_counter() - t0)
        return out, info
    return out
