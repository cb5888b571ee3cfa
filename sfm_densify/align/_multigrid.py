"""Numba kernels of the multigrid-preconditioned CG solver of :mod:`.poisson` (private).

``solve(CX, CY, D, b, escale, coarsest, rtol, maxiter, workspace)`` solves
(L_c + diag(D)) r = b for the 5-point weighted Laplacian L_c given by its padded
float32 edge weights and returns ``(r, iterations, levels)``; a :class:`Workspace`
holds every array of one shape between calls. See :mod:`.poisson` for the method.
"""

from __future__ import annotations

import math

import numba as nb
from numba.typed import List
import numpy as np

# Every grid level is a padded (h + 2, w + 2) array: pixel (i, j) of the level is at
# [i + 1, j + 1]. CX[i, j] is the weight of the edge (i, j) -- (i, j + 1) and CY[i, j]
# of (i, j) -- (i + 1, j) in padded indices; padding and invalid pixels have zero
# weights and a zero diagonal, so they never couple. The multigrid hierarchy is kept
# in float32 (it is only a preconditioner); the outer CG runs in float64 on the exact
# fine operator. Kernels index rows through views so that the inner loops vectorise.

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def _diag(CX, CY, D, DG, INVD):
    h = CX.shape[0] - 2
    w = CX.shape[1] - 2
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            g = D[i, j] + CX[i, j - 1] + CX[i, j] + CY[i - 1, j] + CY[i, j]
            DG[i, j] = g
            INVD[i, j] = 1.0 / g if g > 0.0 else 0.0


@nb.njit(**_JIT)
def _coarsen(CX, CY, D, CXc, CYc, Dc, escale):
    """Coarse operator of 2x2 aggregation: the Galerkin product P^T A P is again a
    5-point stencil (edge weights = sums of the fine edges crossing between aggregates,
    diagonal term = sum of the fine ones); its edges are scaled by ``escale`` (0.5 undoes
    the factor-2 over-stiffness of piecewise-constant aggregation on a 2D Laplacian)."""
    hc = CXc.shape[0] - 2
    wc = CXc.shape[1] - 2
    for I in range(1, hc + 1):
        i0 = 2 * I - 1
        for J in range(1, wc + 1):
            j0 = 2 * J - 1
            dsum = D[i0, j0] + D[i0, j0 + 1] + D[i0 + 1, j0] + D[i0 + 1, j0 + 1]
            Dc[I, J] = dsum  # padding rows/cols of D are zero
            cx = 0.0
            cy = 0.0
            if J < wc:
                cx = CX[i0, j0 + 1] + CX[i0 + 1, j0 + 1]
            if I < hc:
                cy = CY[i0 + 1, j0] + CY[i0 + 1, j0 + 1]
            CXc[I, J] = cx * escale
            CYc[I, J] = cy * escale


@nb.njit(**_JIT)
def _alloc_hierarchy(hp, wp, coarsest):
    """Zeroed float32 arrays of every level for a padded (hp, wp) fine level: typed lists
    (fine first) of CX, CY, D, DG, INVD, X, B. The fine CX, CY, D slots are placeholders
    that :func:`_fill_hierarchy` replaces by the system's own arrays."""
    CXs = List()
    CYs = List()
    Ds = List()
    DGs = List()
    IVs = List()
    Xs = List()
    Bs = List()
    while True:
        CXs.append(np.zeros((hp, wp), dtype=np.float32))
        CYs.append(np.zeros((hp, wp), dtype=np.float32))
        Ds.append(np.zeros((hp, wp), dtype=np.float32))
        DGs.append(np.zeros((hp, wp), dtype=np.float32))
        IVs.append(np.zeros((hp, wp), dtype=np.float32))
        Xs.append(np.zeros((hp, wp), dtype=np.float32))
        Bs.append(np.zeros((hp, wp), dtype=np.float32))
        h, w = hp - 2, wp - 2
        if h * w <= coarsest or (h == 1 and w == 1):
            break
        hp, wp = (h + 1) // 2 + 2, (w + 1) // 2 + 2
    return CXs, CYs, Ds, DGs, IVs, Xs, Bs


@nb.njit(**_JIT)
def _fill_hierarchy(CX0, CY0, D0, escale, CXs, CYs, Ds, DGs, IVs):
    """The float32 multigrid hierarchy of the fine level (padded float32 arrays) into
    the arrays of :func:`_alloc_hierarchy` (every interior entry is rewritten, the
    padding stays zero); returns the coarsest level's Cholesky factor."""
    CXs[0] = CX0
    CYs[0] = CY0
    Ds[0] = D0
    L = len(CXs)
    for l in range(L):
        _diag(CXs[l], CYs[l], Ds[l], DGs[l], IVs[l])
        if l + 1 < L:
            _coarsen(CXs[l], CYs[l], Ds[l], CXs[l + 1], CYs[l + 1], Ds[l + 1], escale)
    return _dense_factor(CXs[L - 1], CYs[L - 1], DGs[L - 1])


@nb.njit(**_JIT)
def _dense_factor(CX, CY, DG):
    """Cholesky factor (float64, lower) of the coarsest operator; empty aggregates
    (zero diagonal) get an identity row."""
    h = CX.shape[0] - 2
    w = CX.shape[1] - 2
    n = h * w
    A = np.zeros((n, n))
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            p = (i - 1) * w + (j - 1)
            A[p, p] = DG[i, j] if DG[i, j] > 0.0 else 1.0
            if j < w:
                A[p, p + 1] = -CX[i, j]
                A[p + 1, p] = -CX[i, j]
            if i < h:
                A[p, p + w] = -CY[i, j]
                A[p + w, p] = -CY[i, j]
    Lc = np.zeros((n, n))
    for c in range(n):
        s = A[c, c]
        for q in range(c):
            s -= Lc[c, q] * Lc[c, q]
        Lc[c, c] = math.sqrt(max(s, 1e-300))
        for r_ in range(c + 1, n):
            s = A[r_, c]
            for q in range(c):
                s -= Lc[r_, q] * Lc[c, q]
            Lc[r_, c] = s / Lc[c, c]
    return Lc


@nb.njit(**_JIT)
def _dense_solve(Lc, X, B, DG):
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    n = h * w
    y = np.empty(n)
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            y[(i - 1) * w + (j - 1)] = B[i, j]
    for c in range(n):
        s = y[c]
        for q in range(c):
            s -= Lc[c, q] * y[q]
        y[c] = s / Lc[c, c]
    for c in range(n - 1, -1, -1):
        s = y[c]
        for q in range(c + 1, n):
            s -= Lc[q, c] * y[q]
        y[c] = s / Lc[c, c]
    for i in range(1, h + 1):
        for j in range(1, w + 1):
            X[i, j] = y[(i - 1) * w + (j - 1)] if DG[i, j] > 0.0 else 0.0


@nb.njit(**_JIT)
def _row_first(X, B, IV, i, w, color):
    x0 = X[i]
    b = B[i]
    iv = IV[i]
    for j in range(1, w + 1):
        x0[j] = b[j] * iv[j] if ((i + j) & 1) == color else 0.0


@nb.njit(**_JIT)
def _row_relax(X, B, CX, CY, IV, i, w, color):
    j0 = 1 if ((i + 1) & 1) == color else 2
    x0 = X[i]
    xm = X[i - 1]
    xp = X[i + 1]
    b = B[i]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    iv = IV[i]
    for t in range((w - j0) // 2 + 1):
        j = j0 + 2 * t
        x0[j] = (b[j] + cx[j - 1] * x0[j - 1] + cx[j] * x0[j + 1]
                 + cym[j] * xm[j] + cy[j] * xp[j]) * iv[j]


@nb.njit(**_JIT)
def _pre_fused(X, B, CX, CY, IV, DG, Bc):
    """One red-black pre-smoothing from a zero guess and the restriction of the
    residual, in a single pass over the rows (red row t, black row t - 1 and the red
    residual of row t - 2 depend only on rows already done): red pixels from the zero
    guess (only the diagonal term survives), then black Gauss-Seidel, then Bc = the sum
    over each 2x2 aggregate of (B - A X), evaluated at the red pixels only (it is exactly
    zero at the black ones right after they were relaxed)."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    Bc[:, :] = 0.0
    for t in range(1, h + 3):
        if t <= h:
            _row_first(X, B, IV, t, w, 0)
        i = t - 1
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 1)
        i = t - 2
        if 1 <= i <= h:
            j0 = 1 if ((i + 1) & 1) == 0 else 2
            x0 = X[i]
            xm = X[i - 1]
            xp = X[i + 1]
            b = B[i]
            cx = CX[i]
            cy = CY[i]
            cym = CY[i - 1]
            dg = DG[i]
            bc = Bc[(i + 1) >> 1]
            for s in range((w - j0) // 2 + 1):
                j = j0 + 2 * s
                bc[(j + 1) >> 1] += b[j] - (dg[j] * x0[j] - cx[j - 1] * x0[j - 1]
                                            - cx[j] * x0[j + 1] - cym[j] * xm[j] - cy[j] * xp[j])


@nb.njit(**_JIT)
def _post_fused(X, Xc, B, CX, CY, IV, r, do_dot):
    """Prolongation, black then red relaxation and (``do_dot``) the dot product r . X
    in a single pass over the rows: X += P Xc with P the piecewise-constant prolongation
    of 2x2 aggregation, Gauss-Seidel on the black then the red pixels; returns r . X
    (0 without ``do_dot``)."""
    h = X.shape[0] - 2
    w = X.shape[1] - 2
    wc = Xc.shape[1] - 2
    s = 0.0
    for t in range(1, h + 3):
        if t <= h:
            x0 = X[t]
            xc = Xc[(t + 1) >> 1]
            for J in range(1, wc + 1):
                v = xc[J]
                x0[2 * J - 1] += v
                if 2 * J <= w:
                    x0[2 * J] += v
        i = t - 1
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 1)
        i = t - 2
        if 1 <= i <= h:
            _row_relax(X, B, CX, CY, IV, i, w, 0)
            if do_dot:
                x0 = X[i]
                ri = r[i]
                for j in range(1, w + 1):
                    s += ri[j] * x0[j]
    return s


@nb.njit(**_JIT)
def _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, r):
    """Xs[0] = one symmetric V-cycle applied to Bs[0] (= float32 r) from a zero guess:
    on each level red-black pre-smoothing and restriction (_pre_fused) down to the dense
    coarsest solve, then prolongation and black-red post-smoothing (_post_fused) back up.
    The post-smoother is the adjoint of the pre-smoother, so the cycle is a symmetric
    positive definite preconditioner. Returns r . Xs[0]."""
    L = len(Xs)
    for l in range(L - 1):
        _pre_fused(Xs[l], Bs[l], CXs[l], CYs[l], IVs[l], DGs[l], Bs[l + 1])
    _dense_solve(Lc, Xs[L - 1], Bs[L - 1], DGs[L - 1])
    s = 0.0
    for l in range(L - 2, -1, -1):
        s = _post_fused(Xs[l], Xs[l + 1], Bs[l], CXs[l], CYs[l], IVs[l], r, l == 0)
    if L == 1:
        s = _dot_rz(r, Xs[0])
    return s


@nb.njit(**_JIT)
def _row_matvec(Q, P, CX, CY, D, i, w):
    q = Q[i]
    p0 = P[i]
    pm = P[i - 1]
    pp = P[i + 1]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    d = D[i]
    s = 0.0
    for j in range(1, w + 1):
        pj = np.float64(p0[j])
        v = (np.float64(d[j]) * pj
             + np.float64(cx[j - 1]) * (pj - np.float64(p0[j - 1]))
             + np.float64(cx[j]) * (pj - np.float64(p0[j + 1]))
             + np.float64(cym[j]) * (pj - np.float64(pm[j]))
             + np.float64(cy[j]) * (pj - np.float64(pp[j])))
        q[j] = v
        s += pj * v
    return s


@nb.njit(**_JIT)
def _row_matvec32(Q, P, CX, CY, D, i, w):
    # float32 arithmetic (the differences p_j - p_n are exact for nearby values);
    # only the dot product accumulates in float64
    q = Q[i]
    p0 = P[i]
    pm = P[i - 1]
    pp = P[i + 1]
    cx = CX[i]
    cy = CY[i]
    cym = CY[i - 1]
    d = D[i]
    s = 0.0
    for j in range(1, w + 1):
        pj = p0[j]
        v = (d[j] * pj + cx[j - 1] * (pj - p0[j - 1]) + cx[j] * (pj - p0[j + 1])
             + cym[j] * (pj - pm[j]) + cy[j] * (pj - pp[j]))
        q[j] = v
        s += np.float64(pj) * np.float64(v)
    return s


@nb.njit(**_JIT)
def _matvec_dot(Q, P, CX, CY, D):
    """Q = A P in float64 with the float32-stored weights; returns P . Q."""
    h = P.shape[0] - 2
    w = P.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        s += _row_matvec(Q, P, CX, CY, D, i, w)
    return s


@nb.njit(**_JIT)
def _p_update_matvec(P, Z, beta, Q, CX, CY, D):
    """P = Z + beta P, then Q = A P (all float32); returns P . Q. One pass: row t of
    P is updated before row t - 1 of Q is formed."""
    h = P.shape[0] - 2
    w = P.shape[1] - 2
    s = 0.0
    for t in range(1, h + 2):
        if t <= h:
            pi = P[t]
            zi = Z[t]
            for j in range(1, w + 1):
                pi[j] = zi[j] + beta * pi[j]
        if t >= 2:
            s += _row_matvec32(Q, P, CX, CY, D, t - 1, w)
    return s


@nb.njit(**_JIT)
def _cg_update(x, r, p, q, a, B0):
    """x += a p, r -= a q, B0 = float32(r); returns |r|^2."""
    h = x.shape[0] - 2
    w = x.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        xi = x[i]
        ri = r[i]
        pi = p[i]
        qi = q[i]
        bi = B0[i]
        for j in range(1, w + 1):
            xi[j] += a * np.float64(pi[j])
            v = ri[j] - a * qi[j]
            ri[j] = v
            bi[j] = v
            s += v * v
    return s


@nb.njit(**_JIT)
def _dot_rz(r, Z):
    h = r.shape[0] - 2
    w = r.shape[1] - 2
    s = 0.0
    for i in range(1, h + 1):
        ri = r[i]
        zi = Z[i]
        for j in range(1, w + 1):
            s += ri[j] * zi[j]
    return s


@nb.njit(**_JIT)
def _true_residual(r, x, b, q, CX, CY, D, B0):
    """r = b - A x in float64 (B0 = float32 r); returns |r|^2."""
    _matvec_dot(q, x, CX, CY, D)
    hp, wp = x.shape
    s = 0.0
    for i in range(hp):
        for j in range(wp):
            v = b[i, j] - q[i, j]
            r[i, j] = v
            B0[i, j] = v
            s += v * v
    return s


@nb.njit(**_JIT)
def _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, rtol, maxiter, r, q, q32, p):
    """Multigrid-preconditioned CG on the fine level. x, b: padded float64; CX, CY, D:
    the padded float32 fine weights (the system as stored). Residual and iterate are
    float64; search directions and A p are float32, so the recursive residual may
    drift: on convergence the true residual is recomputed in float64 and CG restarts
    from it unless ||b - A x||_2 <= rtol ||b||_2. Returns the number of iterations."""
    hp, wp = x.shape
    bn2 = _dot_rz(b, b)
    if bn2 == 0.0:
        x[:, :] = 0.0
        return 0
    tol2 = rtol * rtol * bn2
    B0 = Bs[0]
    Z = Xs[0]
    it = 0
    first = True
    while it < maxiter:
        if first and not np.any(x):
            # zero initial guess: r = b without a product
            rn2 = 0.0
            for i in range(hp):
                for j in range(wp):
                    r[i, j] = b[i, j]
                    B0[i, j] = b[i, j]
            rn2 = bn2
        else:
            rn2 = _true_residual(r, x, b, q, CX, CY, D, B0)
        first = False
        if rn2 <= tol2:
            break
        rz = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, r)
        beta = 0.0
        while it < maxiter:
            it += 1
            pq = _p_update_matvec(p, Z, beta, q32, CX, CY, D)
            if not pq > 0.0:
                break
            a = rz / pq
            rn2 = _cg_update(x, r, p, q32, a, B0)
            if rn2 <= tol2:
                break
            rz_new = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, r)
            beta = rz_new / rz
            rz = rz_new
        if not pq > 0.0:
            break
    return it


@nb.njit(**_JIT)
def _solve_in(CX, CY, D, b, escale, rtol, maxiter, CXs, CYs, Ds, DGs, IVs, Xs, Bs, x, r, q, q32, p):
    Lc = _fill_hierarchy(CX, CY, D, escale, CXs, CYs, Ds, DGs, IVs)
    x[:, :] = 0.0
    p[:, :] = 0.0
    it = _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, rtol, maxiter, r, q, q32, p)
    return it, len(Xs)


class Workspace:
    """Every array the solver needs for one padded fine shape (about 60 bytes per
    pixel), kept between calls: fresh arrays of that size cost page faults on each
    call, which measured up to a third of the solve."""

    def __init__(self, shape: tuple[int, int], coarsest: int):
        hp, wp = shape
        self.key = (hp, wp, coarsest)
        self.levels = _alloc_hierarchy(hp, wp, coarsest)
        self.x = np.zeros((hp, wp))
        self.r = np.zeros((hp, wp))
        self.q = np.zeros((hp, wp))
        self.q32 = np.zeros((hp, wp), dtype=np.float32)
        self.p = np.zeros((hp, wp), dtype=np.float32)


def solve(CX, CY, D, b, escale, coarsest, rtol, maxiter, workspace=None):
    """Build the hierarchy and run the preconditioned CG in ``workspace`` (a
    :class:`Workspace` of this shape; a new one if None). Returns (r padded float64,
    a view into the workspace; iterations; levels)."""
    ws = workspace if workspace is not None else Workspace(CX.shape, coarsest)
    if ws.key != (CX.shape[0], CX.shape[1], coarsest):
        raise ValueError(f"workspace {ws.key} does not fit {CX.shape} / coarsest {coarsest}")
    it, levels = _solve_in(CX, CY, D, b, escale, rtol, maxiter, *ws.levels, ws.x, ws.r, ws.q, ws.q32, ws.p)
    return ws.x, it, levels
