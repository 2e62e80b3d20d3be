"""Non-negative least squares for small dense problems (paper §5.2, eq. 6-7).

``argmin_x ||A x - b||  s.t. x >= 0`` solved as the quadratic programme of eq. 7,
``0.5 x^T G x - x^T h`` with ``G = A^T A`` and ``h = A^T b``, by the Lawson-Hanson
active-set method. Working on the normal equations lets the fit engine keep ``G``
and ``h`` up to date as kernels split, instead of rebuilding ``A``.

Numerical care (the cases of docs/CONVENTIONS.md):

- Jacobi scaling: every passive sub-system is solved on ``D G D`` with
  ``D = diag(G)^-1/2``, so columns whose norms differ by 1e5 (a kernel holding the
  sun) meet a unit-diagonal matrix.
- All-zero columns (``G_kk == 0``) are excluded and get weight 0.
- Nearly dependent columns (fewer frames than kernels, duplicated kernels) show as a
  Cholesky pivot below :data:`PIVOT_TOLERANCE` on the unit-diagonal matrix; such a
  column is left out of the passive set instead of producing huge weights.
- The result is always finite and non-negative.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.errors import InputError, check_array

#: Smallest accepted squared Cholesky pivot of the Jacobi-scaled passive Gram matrix
#: (1 = orthogonal to the other passive columns). Below it a column counts as
#: dependent on the passive ones: its sine to their span is under 1e-6.
PIVOT_TOLERANCE = 1e-12

#: Lawson-Hanson optimality test: a non-passive column enters only if its scaled
#: gradient exceeds this fraction of ``||b||``.
DUAL_TOLERANCE = 1e-11


@numba.njit(cache=True)
def _factor(G, h, d, idx, p, L, u, start=0):
    """Cholesky factor ``L`` of the scaled passive matrix ``Gs[P,P]`` (``Gs = D G D``)
    and ``u = L^-1 hs[P]``.

    ``idx[:p]`` lists the passive variables; a variable whose squared pivot falls
    below PIVOT_TOLERANCE is dropped from the list. Returns the new ``p``. Rows
    before ``start`` are taken as already computed (their variables, and so their
    rows of L and entries of u, are unchanged).
    """
    q = start
    for t in range(start, p):
        j = idx[t]
        dj = d[j]
        for s in range(q):
            i = idx[s]
            acc = G[j, i] * dj * d[i]
            for r in range(s):
                acc -= L[q, r] * L[s, r]
            L[q, s] = acc / L[s, s]
        piv = G[j, j] * dj * dj
        for r in range(q):
            piv -= L[q, r] * L[q, r]
        if piv <= PIVOT_TOLERANCE:
            continue
        L[q, q] = np.sqrt(piv)
        idx[q] = j
        q += 1
    for s in range(start, q):
        acc = h[idx[s]] * d[idx[s]]
        for r in range(s):
            acc -= L[s, r] * u[r]
        u[s] = acc / L[s, s]
    return q


@numba.njit(cache=True)
def _cholesky_solve(G, h, d, idx, p, L, y):
    """Solve ``Gs[P,P] y = hs[P]`` (see :func:`_factor`); returns the new ``p``,
    ``y[:p]`` in the order of ``idx``."""
    q = _factor(G, h, d, idx, p, L, y)
    for s in range(q - 1, -1, -1):
        acc = y[s]
        for r in range(s + 1, q):
            acc -= L[r, s] * y[r]
        y[s] = acc / L[s, s]
    return q


@numba.njit(cache=True)
def _passive_solve(G, h, n, x, d, passive, idx, L, y):
    """Lawson-Hanson inner loop: from a feasible ``x`` supported on ``passive``,
    move to the least-squares solution of a passive set on which it is positive."""
    for _ in range(n + 1):
        p = 0
        for i in range(n):
            if passive[i]:
                idx[p] = i
                p += 1
        q = _cholesky_solve(G, h, d, idx, p, L, y)
        for i in range(n):
            passive[i] = False
        feasible = True
        for s in range(q):
            passive[idx[s]] = True
            if y[s] <= 0.0:
                feasible = False
        for i in range(n):
            if not passive[i]:
                x[i] = 0.0
        if feasible:
            for s in range(q):
                x[idx[s]] = y[s] * d[idx[s]]
            return
        alpha = 1.0
        smin = -1
        for s in range(q):
            if y[s] <= 0.0:
                xi = x[idx[s]]
                zi = y[s] * d[idx[s]]
                a = xi / (xi - zi) if xi > zi else 0.0
                if a < alpha or smin < 0:
                    alpha = a
                    smin = s
        for s in range(q):
            i = idx[s]
            x[i] += alpha * (y[s] * d[i] - x[i])
            if s == smin or x[i] <= 0.0:
                x[i] = 0.0
                passive[i] = False


@numba.njit(cache=True)
def _solve_support(G, h, bb, n, x, d, idx, L, y):
    """NNLS optimum of ``(G, h)`` on the first ``n`` variables if its support is the
    support of ``x`` on entry: the least-squares solution on that support, accepted
    only if it is positive and no other column has a positive gradient (the KKT
    conditions). Returns the rss with ``x`` the solution, or -1 (``x`` unchanged)
    when the guess is wrong or a support column is dependent. ``d`` holds the Jacobi
    scales ``1 / sqrt(G_jj)`` (0 where ``G_jj = 0``); ``idx``, ``L`` and ``y`` are
    scratch of length >= n. One Cholesky factorisation: a cheap first try before
    :func:`_nnls_gram`."""
    p = 0
    for j in range(n):
        if x[j] > 0.0 and d[j] > 0.0:
            idx[p] = j
            p += 1
    q = _factor(G, h, d, idx, p, L, y)
    if q < p:
        return -1.0
    uu = 0.0
    for s in range(q):
        uu += y[s] * y[s]
    for s in range(q - 1, -1, -1):
        acc = y[s]
        for r in range(s + 1, q):
            acc -= L[r, s] * y[r]
        y[s] = acc / L[s, s]
        if y[s] <= 0.0:
            return -1.0
    tol = DUAL_TOLERANCE * np.sqrt(max(bb, 0.0))
    for j in range(n):
        if d[j] == 0.0 or x[j] > 0.0:
            continue
        g = h[j]
        for s in range(q):
            g -= G[j, idx[s]] * y[s] * d[idx[s]]
        if g * d[j] > tol:
            return -1.0
    for j in range(n):
        x[j] = 0.0
    for s in range(q):
        x[idx[s]] = y[s] * d[idx[s]]
    return max(bb - uu, 0.0)


@numba.njit(cache=True)
def _nnls_gram(G, h, bb, n, x, d, passive, idx, L, y, blocked):
    """Lawson-Hanson NNLS on the first ``n`` variables of ``(G, h)``; returns the
    residual sum of squares ``||A x - b||^2`` (from the Gram terms, >= 0).

    ``x[:n]`` is the warm start on entry (non-negative; its support is the initial
    passive set) and the solution on exit. The other arrays are scratch of length
    >= n (``L`` at least n x n).
    """
    any_passive = False
    for i in range(n):
        gii = G[i, i]
        d[i] = 1.0 / np.sqrt(gii) if gii > 0.0 else 0.0
        if d[i] == 0.0 or not (x[i] > 0.0):
            x[i] = 0.0
        passive[i] = x[i] > 0.0
        any_passive = any_passive or passive[i]
        blocked[i] = d[i] == 0.0
    if any_passive:
        _passive_solve(G, h, n, x, d, passive, idx, L, y)
    tol = DUAL_TOLERANCE * np.sqrt(max(bb, 0.0))
    for _ in range(3 * n + 3):
        best = tol
        jmax = -1
        for j in range(n):
            if passive[j] or blocked[j]:
                continue
            g = h[j]
            for i in range(n):
                if passive[i]:
                    g -= G[j, i] * x[i]
            g *= d[j]
            if g > best:
                best = g
                jmax = j
        if jmax < 0:
            break
        passive[jmax] = True
        _passive_solve(G, h, n, x, d, passive, idx, L, y)
        if passive[jmax]:
            for i in range(n):
                blocked[i] = d[i] == 0.0
        else:
            blocked[jmax] = True  # entered and left at once: no progress, do not retry
    rss = bb
    for i in range(n):
        if x[i] != 0.0:
            acc = 0.0
            for j in range(n):
                acc += G[i, j] * x[j]
            rss += x[i] * (acc - 2.0 * h[i])
    return max(rss, 0.0)


def nnls(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Non-negative least squares ``argmin_x ||A x - b||_2, x >= 0`` (paper eq. 6-7).

    Parameters
    ----------
    A : (m, n) array_like, finite. Any m >= 1 (m < n allowed), any column norms.
    b : (m,) array_like, finite (negative values allowed).

    Returns
    -------
    x : (n,) float64, finite and >= 0.
    rnorm : float, ``||A x - b||_2`` computed directly from ``A``.

    Notes
    -----
    Agrees with ``scipy.optimize.nnls`` in the residual to about 1e-9 relative on
    well-posed problems; where the minimiser is not unique (rank-deficient ``A``)
    any minimiser may be returned.
    """
    A = np.ascontiguousarray(check_array("A", A, ndim=2, finite=True), dtype=np.float64)
    b = np.ascontiguousarray(check_array("b", b, ndim=1, finite=True), dtype=np.float64)
    m, n = A.shape
    if b.shape[0] != m:
        raise InputError(f"b: expected {m} values to match A's rows {A.shape}, got {b.shape}")
    x = np.zeros(n)
    if n == 0:
        return x, float(np.linalg.norm(b))
    G = A.T @ A
    h = A.T @ b
    _nnls_gram(G, h, float(b @ b), n, x, np.empty(n), np.empty(n, np.bool_),
               np.empty(n, np.int64), np.empty((n, n)), np.empty(n), np.empty(n, np.bool_))
    return x, float(np.linalg.norm(A @ x - b))
