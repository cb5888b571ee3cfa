"""Numba kernels of the multigrid-preconditioned CG solver of :mod:`.poisson` (private).

``solve(CX, CY, D, b, escale, coarsest, rtol, maxiter, workspace)`` solves
(L_c + diag(D)) r = b for the 5-point weighted Laplacian L_c given by its column-split
float32 edge weights (layout below) and returns ``(r, iterations, levels)`` with r in
the natural padded layout; a :class:`Workspace` holds every array of one shape between
calls. See :mod:`.poisson` for the method.

Layout
------
The caller's maps are padded (h + 2, w + 2) arrays: pixel (i, j) at [i + 1, j + 1],
CX[i, j] the weight of the edge (i, j) -- (i, j + 1), CY[i, j] of (i, j) -- (i + 1, j)
(padded indices); padding and invalid pixels have zero weights and a zero diagonal, so
they never couple. Inside the solver every level is kept *column-split*: an array of
shape (h + 2, 2, (w + 1) // 2 + 2) whose row i holds the even columns of the padded row
in half 0 and the odd ones in half 1, pixel (i, c) (c = 0..w-1) at [i + 1, c & 1,
(c >> 1) + 1]. A red-black colour is then one whole half of each row, and a pixel's
left and right neighbours sit at unit stride in the other half::

    half 0, index k: left = half 1 [k - 1] (weight CX[1, k - 1]), right = half 1 [k] (CX[0, k])
    half 1, index k: left = half 0 [k]     (weight CX[0, k]),     right = half 0 [k + 1] (CX[1, k])

so Gauss-Seidel sweeps and products run over contiguous rows and vectorise (a strided
red-black sweep over the natural layout measured 3x slower). The 2x2 aggregate of coarse
column C is index C + 1 of both halves. Half 0 holds (w + 1) // 2 pixels, half 1 w // 2;
the entries past them are padding and are never written.

The multigrid hierarchy is kept in float32 (it is only a preconditioner); the outer CG
runs in float64 on the exact fine operator. Reductions (dot products) are compiled with
reassociation so that they vectorise: their last bits depend on the vector width numba
compiles for, so results are identical from run to run on one machine, not across CPUs.
The smoothing, transfer and product arithmetic is the same, operation for operation, as
in the natural layout.
"""

from __future__ import annotations

import math

import numba as nb
from numba.typed import List
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model="numpy")
_LEVEL = nb.types.Array(nb.float32, 3, "C")  # a column-split level array
_LEVEL_LIST = nb.types.ListType(_LEVEL)
# reductions: reassociation lets LLVM split the sum into vector lanes
_JIT_SUM = dict(_JIT, fastmath={"reassoc"})


def split_shape(hp: int, wp: int) -> tuple[int, int, int]:
    """The column-split shape of a padded (hp, wp) level."""
    return hp, 2, (wp - 2 + 1) // 2 + 2


@nb.njit(**_JIT)
def _counts(w):
    return (w + 1) // 2, w // 2


@nb.njit(**_JIT)
def _from_split(S, N):
    """The interior of N (natural padded) = S (column-split)."""
    h = N.shape[0] - 2
    w = N.shape[1] - 2
    n0, n1 = _counts(w)
    for i in range(1, h + 1):
        dst = N[i]
        s0 = S[i, 0]
        s1 = S[i, 1]
        for k in range(n0):
            dst[2 * k + 1] = s0[k + 1]
        for k in range(n1):
            dst[2 * k + 2] = s1[k + 1]


def to_natural(S: np.ndarray, hp: int, wp: int) -> np.ndarray:
    """A new (hp, wp) natural padded array (zero padding) holding the column-split S."""
    N = np.zeros((hp, wp), dtype=S.dtype)
    _from_split(S, N)
    return N


def to_split(N: np.ndarray) -> np.ndarray:
    """A new column-split array (zero padding) holding the natural padded (hp, wp) N."""
    hp, wp = N.shape
    S = np.zeros(split_shape(hp, wp), dtype=N.dtype)
    S[1:-1, 0, 1:(wp - 1) // 2 + 1] = N[1:-1, 1:-1:2]
    S[1:-1, 1, 1:(wp - 2) // 2 + 1] = N[1:-1, 2:-1:2]
    return S


@nb.njit(**_JIT)
def _diag(CX, CY, D, DG, INVD, w):
    h = CX.shape[0] - 2
    n0, n1 = _counts(w)
    for i in range(1, h + 1):
        for a in range(2):
            n = n0 if a == 0 else n1
            cxa = CX[i, a]
            cxo = CX[i, 1 - a]
            cy = CY[i, a]
            cym = CY[i - 1, a]
            d = D[i, a]
            dg = DG[i, a]
            iv = INVD[i, a]
            o = 0 if a == 1 else -1  # the left neighbour's index offset in the other half
            for k in range(1, n + 1):
                g = d[k] + cxo[k + o] + cxa[k] + cym[k] + cy[k]
                dg[k] = g
                iv[k] = 1.0 / g if g > 0.0 else 0.0


@nb.njit(**_JIT)
def _coarsen(CX, CY, D, CXc, CYc, Dc, escale, hc, wc):
    """Coarse operator of 2x2 aggregation: the Galerkin product P^T A P is again a
    5-point stencil (edge weights = sums of the fine edges crossing between aggregates,
    diagonal term = sum of the fine ones); its edges are scaled by ``escale`` (0.5 undoes
    the factor-2 over-stiffness of piecewise-constant aggregation on a 2D Laplacian)."""
    for I in range(1, hc + 1):
        i0 = 2 * I - 1
        for C in range(wc):
            K = C + 1  # the aggregate's fine index in both halves
            a = C & 1
            k = (C >> 1) + 1
            Dc[I, a, k] = D[i0, 0, K] + D[i0, 1, K] + D[i0 + 1, 0, K] + D[i0 + 1, 1, K]
            cx = 0.0
            cy = 0.0
            if C + 1 < wc:
                cx = CX[i0, 1, K] + CX[i0 + 1, 1, K]
            if I < hc:
                cy = CY[i0 + 1, 0, K] + CY[i0 + 1, 1, K]
            CXc[I, a, k] = cx * escale
            CYc[I, a, k] = cy * escale


def _level_dims(h, w, coarsest):
    """Natural (h, w) of every level, fine first (int64 arrays)."""
    hs = [h]
    ws = [w]
    while not (h * w <= coarsest or (h == 1 and w == 1)):
        h, w = (h + 1) // 2, (w + 1) // 2
        hs.append(h)
        ws.append(w)
    return np.array(hs, dtype=np.int64), np.array(ws, dtype=np.int64)


@nb.njit(**_JIT)
def _alloc_levels(hs, wd):
    """Typed lists (fine first) of CX, CY, D, DG, INVD, X, B: zeroed float32 column-split
    arrays of every level. The fine CX, CY, D are (1, 2, 1) placeholders (each solve
    puts the system's own arrays there). Built in compiled code: typed lists made from
    the interpreter compile numba's list code afresh in every process (0.3 s)."""
    lists = List.empty_list(_LEVEL_LIST)
    for _ in range(7):
        lists.append(List.empty_list(_LEVEL))
    for l in range(len(hs)):
        sh = (hs[l] + 2, 2, (wd[l] + 1) // 2 + 2)
        for t in range(7):
            lists[t].append(np.zeros((1, 2, 1) if l == 0 and t < 3 else sh, np.float32))
    return lists[0], lists[1], lists[2], lists[3], lists[4], lists[5], lists[6]


def _alloc_hierarchy(h, w, coarsest):
    """:func:`_alloc_levels` for a fine level of (h, w) pixels, and the natural widths."""
    hs, wd = _level_dims(h, w, coarsest)
    return (*_alloc_levels(hs, wd), wd)


@nb.njit(**_JIT)
def _fill_hierarchy(escale, CXs, CYs, Ds, DGs, IVs, wd):
    """The float32 multigrid hierarchy below the fine level (whose CX, CY, D are
    filled): every interior entry is rewritten, the padding stays zero. Returns the
    coarsest level's Cholesky factor."""
    L = len(CXs)
    for l in range(L):
        _diag(CXs[l], CYs[l], Ds[l], DGs[l], IVs[l], wd[l])
        if l + 1 < L:
            _coarsen(CXs[l], CYs[l], Ds[l], CXs[l + 1], CYs[l + 1], Ds[l + 1], escale,
                     CXs[l + 1].shape[0] - 2, wd[l + 1])
    return _dense_factor(CXs[L - 1], CYs[L - 1], DGs[L - 1], wd[L - 1])


@nb.njit(**_JIT)
def _dense_factor(CX, CY, DG, w):
    """Cholesky factor (float64, lower) of the coarsest operator; empty aggregates
    (zero diagonal) get an identity row."""
    h = CX.shape[0] - 2
    n = h * w
    A = np.zeros((n, n))
    for i in range(1, h + 1):
        for c in range(w):
            a = c & 1
            k = (c >> 1) + 1
            p = (i - 1) * w + c
            A[p, p] = DG[i, a, k] if DG[i, a, k] > 0.0 else 1.0
            if c + 1 < w:
                A[p, p + 1] = -CX[i, a, k]
                A[p + 1, p] = -CX[i, a, k]
            if i < h:
                A[p, p + w] = -CY[i, a, k]
                A[p + w, p] = -CY[i, a, k]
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
def _dense_solve(Lc, X, B, DG, w):
    h = X.shape[0] - 2
    n = h * w
    y = np.empty(n)
    for i in range(1, h + 1):
        for c in range(w):
            y[(i - 1) * w + c] = B[i, c & 1, (c >> 1) + 1]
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
        for c in range(w):
            a = c & 1
            k = (c >> 1) + 1
            X[i, a, k] = y[(i - 1) * w + c] if DG[i, a, k] > 0.0 else 0.0


# Colours: red is (i + c) odd in padded row i and interior column c (the natural
# layout's (i + j) even with j = c + 1), i.e. half (i + 1) & 1 of row i; black is half i & 1.


@nb.njit(**_JIT)
def _stencil_rows(X, CX, CY, i, a):
    """The row views a 5-point stencil on half ``a`` of row ``i`` reads: that half, the
    other half (the left and right neighbours), the halves above and below, the edge
    weights CX of both halves, and CY above and at the row."""
    return (X[i, a], X[i, 1 - a], X[i - 1, a], X[i + 1, a], CX[i, a], CX[i, 1 - a],
            CY[i - 1, a], CY[i, a])


@nb.njit(**_JIT)
def _relax_half(X, B, CX, CY, IV, i, a, n):
    """Gauss-Seidel update of half ``a`` of row ``i`` (n pixels, all of one colour)."""
    x0, o, xm, xp, cxa, cxo, cym, cy = _stencil_rows(X, CX, CY, i, a)
    b = B[i, a]
    iv = IV[i, a]
    if a == 0:
        for k in range(1, n + 1):
            x0[k] = (b[k] + cxo[k - 1] * o[k - 1] + cxa[k] * o[k]
                     + cym[k] * xm[k] + cy[k] * xp[k]) * iv[k]
    else:
        for k in range(1, n + 1):
            x0[k] = (b[k] + cxo[k] * o[k] + cxa[k] * o[k + 1]
                     + cym[k] * xm[k] + cy[k] * xp[k]) * iv[k]


@nb.njit(**_JIT)
def _residual_half(R, X, B, CX, CY, DG, i, a, n):
    """R[1..n] = (B - A X) on half ``a`` of row ``i``."""
    x0, o, xm, xp, cxa, cxo, cym, cy = _stencil_rows(X, CX, CY, i, a)
    b = B[i, a]
    dg = DG[i, a]
    if a == 0:
        for k in range(1, n + 1):
            R[k] = b[k] - (dg[k] * x0[k] - cxo[k - 1] * o[k - 1] - cxa[k] * o[k]
                           - cym[k] * xm[k] - cy[k] * xp[k])
    else:
        for k in range(1, n + 1):
            R[k] = b[k] - (dg[k] * x0[k] - cxo[k] * o[k] - cxa[k] * o[k + 1]
                           - cym[k] * xm[k] - cy[k] * xp[k])


@nb.njit(**_JIT)
def _pre_fused(X, B, CX, CY, IV, DG, Bc, w):
    """One red-black pre-smoothing from a zero guess and the restriction of the
    residual, in a single pass over the rows (red row t, black row t - 1 and the red
    residual of row t - 2 depend only on rows already done): red pixels from the zero
    guess (only the diagonal term survives), then black Gauss-Seidel, then Bc = the sum
    over each 2x2 aggregate of (B - A X), evaluated at the red pixels only (it is exactly
    zero at the black ones right after they were relaxed)."""
    h = X.shape[0] - 2
    n0, n1 = _counts(w)
    R = np.empty(X.shape[2])
    Bc[:, :, :] = 0.0
    for t in range(1, h + 3):
        if t <= h:
            a = (t + 1) & 1
            x0 = X[t, a]
            b = B[t, a]
            iv = IV[t, a]
            for k in range(1, (n0 if a == 0 else n1) + 1):
                x0[k] = b[k] * iv[k]
        i = t - 1
        if 1 <= i <= h:
            a = i & 1
            _relax_half(X, B, CX, CY, IV, i, a, n0 if a == 0 else n1)
        i = t - 2
        if 1 <= i <= h:
            a = (i + 1) & 1
            n = n0 if a == 0 else n1
            _residual_half(R, X, B, CX, CY, DG, i, a, n)
            # fine index k is coarse column k - 1: half (k - 1) & 1, index ((k - 1) >> 1) + 1
            bc0 = Bc[(i + 1) >> 1, 0]
            bc1 = Bc[(i + 1) >> 1, 1]
            R[n + 1] = 0.0  # (n odd: the pair's second half is padding)
            for u in range((n + 1) // 2):
                bc0[u + 1] += R[2 * u + 1]
                bc1[u + 1] += R[2 * u + 2]


@nb.njit(**_JIT_SUM)
def _dot_half_rows(r, X, i, n0, n1):
    s = 0.0
    r0 = r[i, 0]
    x0 = X[i, 0]
    for k in range(1, n0 + 1):
        s += np.float64(r0[k]) * np.float64(x0[k])
    r1 = r[i, 1]
    x1 = X[i, 1]
    for k in range(1, n1 + 1):
        s += np.float64(r1[k]) * np.float64(x1[k])
    return s


@nb.njit(**_JIT)
def _post_fused(X, Xc, B, CX, CY, IV, r, do_dot, w):
    """Prolongation, black then red relaxation and (``do_dot``) the dot product r . X
    in a single pass over the rows: X += P Xc with P the piecewise-constant prolongation
    of 2x2 aggregation, Gauss-Seidel on the black then the red pixels; returns r . X
    (0 without ``do_dot``)."""
    h = X.shape[0] - 2
    n0, n1 = _counts(w)
    V = np.empty(X.shape[2])
    s = 0.0
    for t in range(1, h + 3):
        if t <= h:
            xc0 = Xc[(t + 1) >> 1, 0]
            xc1 = Xc[(t + 1) >> 1, 1]
            # V[k] = the coarse value of fine index k (coarse column k - 1); one
            # interleaving loop, so that it vectorises
            for u in range((n0 + 1) // 2):
                V[2 * u + 1] = xc0[u + 1]
                V[2 * u + 2] = xc1[u + 1]
            x0 = X[t, 0]
            for k in range(1, n0 + 1):
                x0[k] += V[k]
            x1 = X[t, 1]
            for k in range(1, n1 + 1):
                x1[k] += V[k]
        i = t - 1
        if 1 <= i <= h:
            a = i & 1
            _relax_half(X, B, CX, CY, IV, i, a, n0 if a == 0 else n1)
        i = t - 2
        if 1 <= i <= h:
            a = (i + 1) & 1
            _relax_half(X, B, CX, CY, IV, i, a, n0 if a == 0 else n1)
            if do_dot:
                s += _dot_half_rows(r, X, i, n0, n1)
    return s


@nb.njit(**_JIT_SUM)
def _dot_rz(r, Z, w):
    h = r.shape[0] - 2
    n0, n1 = _counts(w)
    s = 0.0
    for i in range(1, h + 1):
        s += _dot_half_rows(r, Z, i, n0, n1)
    return s


@nb.njit(**_JIT)
def _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, r, wd):
    """Xs[0] = one symmetric V-cycle applied to Bs[0] (= float32 r) from a zero guess:
    on each level red-black pre-smoothing and restriction (_pre_fused) down to the dense
    coarsest solve, then prolongation and black-red post-smoothing (_post_fused) back up.
    The post-smoother is the adjoint of the pre-smoother, so the cycle is a symmetric
    positive definite preconditioner. Returns r . Xs[0]."""
    L = len(Xs)
    for l in range(L - 1):
        _pre_fused(Xs[l], Bs[l], CXs[l], CYs[l], IVs[l], DGs[l], Bs[l + 1], wd[l])
    _dense_solve(Lc, Xs[L - 1], Bs[L - 1], DGs[L - 1], wd[L - 1])
    s = 0.0
    for l in range(L - 2, -1, -1):
        s = _post_fused(Xs[l], Xs[l + 1], Bs[l], CXs[l], CYs[l], IVs[l], r, l == 0, wd[l])
    if L == 1:
        s = _dot_rz(r, Xs[0], wd[0])
    return s


@nb.njit(**_JIT_SUM)
def _matvec32_half(Q, P, CX, CY, D, i, a, n):
    # float32 arithmetic (the differences p_j - p_n are exact for nearby values);
    # only the dot product accumulates in float64
    q = Q[i, a]
    p0, o, pm, pp, cxa, cxo, cym, cy = _stencil_rows(P, CX, CY, i, a)
    d = D[i, a]
    lo = -1 if a == 0 else 0
    s = 0.0
    for k in range(1, n + 1):
        pj = p0[k]
        v = (d[k] * pj + cxo[k + lo] * (pj - o[k + lo]) + cxa[k] * (pj - o[k + lo + 1])
             + cym[k] * (pj - pm[k]) + cy[k] * (pj - pp[k]))
        q[k] = v
        s += np.float64(pj) * np.float64(v)
    return s


@nb.njit(**_JIT)
def _xp_update_matvec(x, alpha, P, Z, beta, Q, CX, CY, D, w):
    """x += alpha P (the previous step's update, deferred to this pass), P = Z + beta P,
    then Q = A P (P, Z, Q float32, x float64); returns P . Q. One pass: row t of P is
    updated before row t - 1 of Q is formed."""
    h = P.shape[0] - 2
    n0, n1 = _counts(w)
    s = 0.0
    for t in range(1, h + 2):
        if t <= h:
            for a in range(2):
                pi = P[t, a]
                zi = Z[t, a]
                xi = x[t, a]
                for k in range(1, (n0 if a == 0 else n1) + 1):
                    xi[k] += alpha * np.float64(pi[k])
                    pi[k] = zi[k] + beta * pi[k]
        if t >= 2:
            s += _matvec32_half(Q, P, CX, CY, D, t - 1, 0, n0)
            s += _matvec32_half(Q, P, CX, CY, D, t - 1, 1, n1)
    return s


@nb.njit(**_JIT_SUM)
def _r_update(R, Q, alpha, w):
    """R -= alpha Q (float32, the residual); returns |R|^2 in float64."""
    h = R.shape[0] - 2
    n0, n1 = _counts(w)
    s = 0.0
    for i in range(1, h + 1):
        for a in range(2):
            ri = R[i, a]
            qi = Q[i, a]
            for k in range(1, (n0 if a == 0 else n1) + 1):
                v = ri[k] - alpha * qi[k]
                ri[k] = v
                s += np.float64(v) * np.float64(v)
    return s


@nb.njit(**_JIT)
def _x_update(x, alpha, P, w):
    h = x.shape[0] - 2
    n0, n1 = _counts(w)
    for i in range(1, h + 1):
        for a in range(2):
            xi = x[i, a]
            pi = P[i, a]
            for k in range(1, (n0 if a == 0 else n1) + 1):
                xi[k] += alpha * np.float64(pi[k])


@nb.njit(**_JIT_SUM)
def _true_residual(R, x, b, CX, CY, D, w):
    """R = float32(b - A x), the product in float64; returns |b - A x|^2."""
    h = x.shape[0] - 2
    n0, n1 = _counts(w)
    s = 0.0
    for i in range(1, h + 1):
        for a in range(2):
            n = n0 if a == 0 else n1
            p0, o, pm, pp, cxa, cxo, cym, cy = _stencil_rows(x, CX, CY, i, a)
            d = D[i, a]
            bi = b[i, a]
            ri = R[i, a]
            lo = -1 if a == 0 else 0
            for k in range(1, n + 1):
                pj = p0[k]
                v = bi[k] - (np.float64(d[k]) * pj
                             + np.float64(cxo[k + lo]) * (pj - o[k + lo])
                             + np.float64(cxa[k]) * (pj - o[k + lo + 1])
                             + np.float64(cym[k]) * (pj - pm[k])
                             + np.float64(cy[k]) * (pj - pp[k]))
                ri[k] = v
                s += v * v
    return s


@nb.njit(**_JIT)
def _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, rtol, maxiter, q, p, wd):
    """Multigrid-preconditioned CG on the fine level. x, b: column-split float64; CX,
    CY, D: the column-split float32 fine weights (the system as stored). The iterate is
    float64; the residual (held in Bs[0], the V-cycle's right-hand side), the search
    directions and A p are float32, so the recursive residual may drift: on convergence
    the true residual is recomputed in float64 and CG restarts from it unless
    ||b - A x||_2 <= rtol ||b||_2 (mixed-precision iterative refinement). Returns the
    number of iterations."""
    w = wd[0]
    bn2 = _dot_rz(b, b, w)
    if bn2 == 0.0:
        x[:, :, :] = 0.0
        return 0
    tol2 = rtol * rtol * bn2
    R = Bs[0]
    Z = Xs[0]
    R[:, :, :] = b  # zero initial guess: r = b without a product
    it = 0
    pq = 1.0
    while it < maxiter:
        rz = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, R, wd)
        beta = 0.0
        alpha = 0.0  # the step not yet added to x (the next product pass adds it)
        while it < maxiter:
            it += 1
            pq = _xp_update_matvec(x, alpha, p, Z, beta, q, CX, CY, D, w)
            alpha = 0.0
            if not pq > 0.0:
                break
            alpha = rz / pq
            rn2 = _r_update(R, q, alpha, w)
            if rn2 <= tol2:
                break
            rz_new = _precondition(CXs, CYs, DGs, IVs, Xs, Bs, Lc, R, wd)
            beta = rz_new / rz
            rz = rz_new
        if alpha != 0.0:
            _x_update(x, alpha, p, w)
        if not pq > 0.0:
            break
        if _true_residual(R, x, b, CX, CY, D, w) <= tol2:
            break
    return it


@nb.njit(**_JIT)
def _solve_in(CX, CY, D, b, escale, rtol, maxiter, CXs, CYs, Ds, DGs, IVs, Xs, Bs, wd,
              x, q, p, xn):
    CXs[0] = CX
    CYs[0] = CY
    Ds[0] = D
    Lc = _fill_hierarchy(escale, CXs, CYs, Ds, DGs, IVs, wd)
    x[:, :, :] = 0.0
    p[:, :, :] = 0.0
    it = _pcg(x, b, CX, CY, D, CXs, CYs, DGs, IVs, Xs, Bs, Lc, rtol, maxiter, q, p, wd)
    if xn.size:
        _from_split(x, xn)
    return it, len(Xs)


class Workspace:
    """Every array the solver needs for one padded fine shape besides the system's own
    (about 50 bytes per pixel), kept between calls: fresh arrays of that size cost page
    faults on each call, which measured up to a third of the solve. (Carving them from one
    block, for transparent huge pages, measured no faster: 12.5-13.1 against 12.6-13.3 ms.)"""

    def __init__(self, shape: tuple[int, int], coarsest: int):
        hp, wp = shape
        self.key = (hp, wp, coarsest)
        self.levels = _alloc_hierarchy(hp - 2, wp - 2, coarsest)
        self.split = split_shape(hp, wp)
        self.x = np.zeros(self.split)
        self.xn = np.zeros((hp, wp))
        self.q = np.zeros(self.split, dtype=np.float32)
        self.p = np.zeros(self.split, dtype=np.float32)


def solve(CX, CY, D, b, escale, coarsest, rtol, maxiter, workspace, natural=True):
    """Build the hierarchy and run the preconditioned CG in ``workspace`` (a
    :class:`Workspace` of the padded natural shape (hp, wp)). CX, CY, D: column-split
    float32 (:func:`split_shape` of (hp, wp)); b: column-split float64. Returns (r, a
    view into the workspace: the padded natural float64 correction, or with ``natural``
    False the column-split one; iterations; levels)."""
    ws = workspace
    if ws.split != CX.shape or ws.key[2] != coarsest:
        raise ValueError(f"workspace {ws.key} does not fit {CX.shape} / coarsest {coarsest}")
    xn = ws.xn if natural else ws.xn[:0]
    it, levels = _solve_in(CX, CY, D, b, escale, rtol, maxiter, *ws.levels, ws.x, ws.q, ws.p, xn)
    return (ws.xn if natural else ws.x), it, levels
