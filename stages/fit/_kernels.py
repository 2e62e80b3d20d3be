"""Compiled inner loops of the kernel fit (paper §5.2). Private: no validation here.

Per pixel the fit keeps, for the frames it trains on (set 0) and the held-out
frames (set 1), the Gram matrix ``G = A^T A`` and ``h = A^T b`` of every channel.
Splitting kernel k into halves a and b changes only row/column k and adds row n:
``a . j`` is one dot per existing column and ``b . j = k . j - a . j`` (the halves
sum to the parent; the scaled error of the difference is only eps |k| / |b|). Column
b itself is ``k - a`` entrywise, and ``b . b``, ``a . b``, ``b . obs`` are taken
directly: ``k.k - 2 a.k + a.a`` would cancel catastrophically when a holds the sun.

NNLS of a candidate (:func:`_fast_split`): the parent's passive set P is optimal;
the new passive set ``P - {k} + {a, b}`` spans the same space as ``P + {a}``, so one
bordered Cholesky step on the parent's factor gives the least-squares solution in
O(p^2) (``w_a = z_k + z_a``, ``w_b = z_k``). If that is positive and satisfies the
KKT conditions it is the NNLS optimum. Two common failures have shortcuts: a half
parallel to k (a uniformly lit region) takes k's place, and when only one half's
weight is <= 0 the support without it is solved and checked. Otherwise the full
Lawson-Hanson solve runs, warm-started from the parent's weights with
``w_a = w_b = w_k`` (same prediction). The held-out frames' Gram rows are computed
for the winning candidate only.

Columns are stored channel-major ``(3, N)`` and the SAT as ``(h+1, w+1, 3, N)`` with
the frame weights applied, frames in fit ``order`` (training first), so every
rectangle sum and dot product is a contiguous loop. Rows of the tile are dealt to
the threads round-robin (early-stopping pixels cluster in space).

Speed notes: a call (or a view) with array arguments costs reference-count round
trips, as much as a short dot product, so the per-candidate code indexes whole
arrays by channel and the two hottest helpers are inlined; a candidate stores only
the two Gram rows of its halves (:func:`_split_rows`), never a copy of the matrix.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.fit.params import SPLIT_TIE
from stages.nnls import (DUAL_TOLERANCE, PIVOT_TOLERANCE, _factor, _nnls_gram,
                         _solve_support)

_FAST = {"reassoc", "contract"}
#: :func:`_fast_split` results that are not an rss: run the full solve, or first try
#: the support without half a (b) of the split.
_FALLBACK = -1.0
_DROP_A = -2.0
_DROP_B = -3.0


@numba.njit(cache=True, fastmath=_FAST)
def _column(sat, r0, r1, c0, c1, thr, out):
    """Rectangle sums of every frame into ``out`` (3, N); ``sat`` is the internal
    (h+1, w+1, 3, N) layout (weighted frames in fit order). Sums within ``thr`` of
    zero (the SAT's cancellation noise) are exact zeros."""
    n = out.shape[1]
    for c in range(3):
        a = sat[r1, c1, c]
        b = sat[r0, c1, c]
        e = sat[r1, c0, c]
        f = sat[r0, c0, c]
        t = thr[c]
        o = out[c]
        for i in range(n):
            v = (a[i] - b[i]) - (e[i] - f[i])
            o[i] = v if abs(v) > t[i] else 0.0


@numba.njit(cache=True, fastmath=_FAST)
def _difference(ck, ca, thr, out):
    """``out = ck - ca`` (the other half of a split), cleaned like :func:`_column`."""
    for c in range(3):
        for i in range(out.shape[1]):
            v = ck[c, i] - ca[c, i]
            out[c, i] = v if abs(v) > thr[c, i] else 0.0


@numba.njit(cache=True, fastmath=_FAST)
def _dot(a, b, lo, hi):
    """``a[lo:hi] . b[lo:hi]``. Unsigned indices: with a signed ``lo`` numba's
    negative-index test keeps the loop from vectorising (7x slower)."""
    s = 0.0
    ulo = numba.uint64(lo)
    for i in range(hi - lo):
        t = ulo + numba.uint64(i)
        s += a[t] * b[t]
    return s


@numba.njit(cache=True)
def _half(rects, k, d):
    """Bounds of the two halves of kernel k split along rows (d=0) or columns (d=1)."""
    r0, r1, c0, c1 = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
    if d == 0:
        m = (r0 + r1) // 2
        return r0, m, c0, c1, m, r1, c0, c1
    m = (c0 + c1) // 2
    return r0, r1, c0, m, r0, r1, m, c1


@numba.njit(cache=True, inline="always")
def _set_gram(cols, n, bobs, G, h, bb, s, lo, hi):
    for c in range(3):
        bb[s, c] = _dot(bobs[c], bobs[c], lo, hi)
        for j in range(n):
            h[s, c, j] = _dot(cols[j, c], bobs[c], lo, hi)
            for i in range(j + 1):
                g = _dot(cols[i, c], cols[j, c], lo, hi)
                G[s, c, i, j] = g
                G[s, c, j, i] = g


@numba.njit(cache=True)
def _gram_from_scratch(cols, n, bobs, ranges, G, h, bb):
    """Gram terms of layout cols[:n] for both frame sets (set 1 empty: zeros)."""
    _set_gram(cols, n, bobs, G, h, bb, 0, 0, ranges[1])
    _set_gram(cols, n, bobs, G, h, bb, 1, ranges[1], ranges[2])


@numba.njit(cache=True)
def _solve_all(G, h, bb, n, X, nn):
    """NNLS of the three channels of training set 0 (warm start X); total rss."""
    rss = 0.0
    for c in range(3):
        rss += _nnls_gram(G[0, c], h[0, c], bb[0, c], n, X[c], nn[0], nn[1], nn[2], nn[3],
                          nn[4], nn[5])
    return rss


@numba.njit(cache=True)
def _set_rss(G, h, bb, n, X, s):
    """Residual sum of squares of weights X on frame set s, from the Gram terms."""
    rss = 0.0
    for c in range(3):
        r = bb[s, c]
        for i in range(n):
            xi = X[c, i]
            if xi != 0.0:
                acc = 0.0
                for j in range(n):
                    acc += G[s, c, i, j] * X[c, j]
                r += xi * (acc - 2.0 * h[s, c, i])
        rss += max(r, 0.0)
    return rss


@numba.njit(cache=True)
def _refactor(G, h, bb, n, x, fs, k):
    """Store the passive-set Cholesky state of one channel in ``fs`` (L, u, pidx, d,
    scalars) for :func:`_fast_split`; scalars = (p, bb - u.u, ok). ``k >= 0``: the
    state is the parent's and kernel k has just split (column k changed, column
    n - 1 is new), so the rows of the factor before k's stay as they are."""
    L, u, pidx, d, sc = fs
    if k < 0:
        for j in range(n):
            d[j] = 1.0 / np.sqrt(G[j, j]) if G[j, j] > 0.0 else 0.0
        q_old = 0
    else:
        for j in (k, n - 1):
            d[j] = 1.0 / np.sqrt(G[j, j]) if G[j, j] > 0.0 else 0.0
        q_old = int(sc[0])
    p = 0
    start = -1
    for j in range(n):
        if x[j] > 0.0:
            if start < 0 and not (p < q_old and pidx[p] == j and j != k):
                start = p
            pidx[p] = j
            p += 1
    q = _factor(G, h, d, pidx, p, L, u, p if start < 0 else start)
    uu = 0.0
    for t in range(q):
        uu += u[t] * u[t]
    sc[0] = q
    sc[1] = max(bb - uu, 0.0)
    sc[2] = 1.0 if q == p else 0.0


@numba.njit(cache=True, inline="always")
def _fast_split(G, h, R, Hc, bb, n, k, X, Xc, c, fast, g, y, act):
    """NNLS of one channel after splitting kernel k (slot k = half a, slot n = b),
    from the parent's factor in O(p^2): the span of the new passive set equals the
    parent's plus column a, so one bordered Cholesky step solves it, and
    ``w_a = z_k + z_a``, ``w_b = z_k``. Returns the rss, or a code < 0 when the result
    is not the NNLS optimum: :data:`_DROP_A` / :data:`_DROP_B` when only that half's
    weight is <= 0 (or, for b, column a lies in the parent's span), so the optimum
    most likely keeps the other half alone; :data:`_FALLBACK` otherwise (another
    weight <= 0, a positive gradient). Channel c of the candidate (parent terms G, h
    with the split's rows R, Hc, see :func:`_split_rows`), the parent's weights X and
    the fast state; the result goes to ``Xc[c]``. ``g``, ``y`` and ``act`` (int) are
    scratch; ``act`` lists the other passive kernels, so the optimality test sums
    over them alone."""
    L, u, pidx, d, sc = fast
    if sc[c, 2] == 0.0:
        return _FALLBACK
    p = int(sc[c, 0])
    for i in range(n):
        Xc[c, i] = X[c, i]
    Xc[c, n] = 0.0
    rss = sc[c, 1]
    if X[c, k] > 0.0 and R[0, c, 0, k] > 0.0 and R[0, c, 1, n] > 0.0:
        da = 1.0 / np.sqrt(R[0, c, 0, k])
        ak = R[0, c, 0, k] + R[0, c, 0, n]
        if 1.0 - (ak * da * d[c, k]) ** 2 <= PIVOT_TOLERANCE:
            # a is parallel to k (so is b): a takes k's place with the same prediction,
            # the parent's rss and gradients, and b's gradient is a multiple of k's (0).
            Xc[c, k] = X[c, k] / (ak * d[c, k] * d[c, k])
            return sc[c, 1]
        for t in range(p):
            j = pidx[c, t]
            gaj = ak if j == k else R[0, c, 0, j]
            acc = gaj * da * d[c, j]
            for r in range(t):
                acc -= L[c, t, r] * g[r]
            g[t] = acc / L[c, t, t]
        piv = 1.0
        lu = 0.0
        for t in range(p):
            piv -= g[t] * g[t]
            lu += g[t] * u[c, t]
        if piv <= PIVOT_TOLERANCE:
            return _DROP_B
        laa = np.sqrt(piv)
        ua = (Hc[0, c, 0] * da - lu) / laa
        ya = ua / laa
        for t in range(p - 1, -1, -1):
            acc = u[c, t] - g[t] * ya
            for r in range(t + 1, p):
                acc -= L[c, r, t] * y[r]
            y[t] = acc / L[c, t, t]
        za = ya * da
        for t in range(p):
            j = pidx[c, t]
            z = y[t] * d[c, j]
            if j == k:
                Xc[c, k] = z + za
                Xc[c, n] = z
            elif z <= 0.0:
                return _FALLBACK
            else:
                Xc[c, j] = z
        if Xc[c, k] <= 0.0:
            return _DROP_A if Xc[c, n] > 0.0 else _FALLBACK
        if Xc[c, n] <= 0.0:
            return _DROP_B
        rss = max(rss - ua * ua, 0.0)
    elif X[c, k] > 0.0 and R[0, c, 0, k] <= 0.0:      # a is empty: b takes k's weight
        Xc[c, k] = 0.0
        Xc[c, n] = X[c, k]
    tol = DUAL_TOLERANCE * np.sqrt(max(bb, 0.0))
    wa = Xc[c, k]
    wb = Xc[c, n]
    m = 0                      # the other passive kernels
    for i in range(n):
        if Xc[c, i] > 0.0 and i != k:
            act[m] = i
            m += 1
    for h_row in range(2):     # the halves' gradients, from their rows R
        j = k if h_row == 0 else n
        gjj = R[0, c, h_row, j]
        if Xc[c, j] > 0.0 or gjj <= 0.0:
            continue
        gr = Hc[0, c, h_row] - R[0, c, h_row, k] * wa - R[0, c, h_row, n] * wb
        for t in range(m):
            gr -= R[0, c, h_row, act[t]] * Xc[c, act[t]]
        if gr / np.sqrt(gjj) > tol:
            return _FALLBACK
    for j in range(n):         # the others': the parent's row, halves from R
        if j == k or Xc[c, j] > 0.0 or G[0, c, j, j] <= 0.0:
            continue
        gr = h[0, c, j] - R[0, c, 0, j] * wa - R[0, c, 1, j] * wb
        for t in range(m):
            gr -= G[0, c, j, act[t]] * Xc[c, act[t]]
        if gr * d[c, j] > tol:
            return _FALLBACK
    return rss


@numba.njit(cache=True)
def _new_fast(K):
    """Per-channel fast-path state: (L, u, pidx, d, scalars) for 3 channels."""
    return (np.zeros((3, K + 1, K + 1)), np.zeros((3, K + 1)), np.zeros((3, K + 1), np.int64),
            np.zeros((3, K + 1)), np.zeros((3, 3)))


@numba.njit(cache=True)
def _refactor_all(G, h, bb, n, X, fast, k):
    for c in range(3):
        _refactor(G[0, c], h[0, c], bb[0, c], n, X[c],
                  (fast[0][c], fast[1][c], fast[2][c], fast[3][c], fast[4][c]), k)


@numba.njit(cache=True)
def _split_rows(ca, cb, cols, G, R, Hc, bobs, n, k, s, lo, hi):
    """Gram rows of a candidate split of kernel k on frame set s (frames lo:hi):
    ``R[s, c, 0]`` is half a's row (``a . j``; ``a . a`` at k, ``a . b`` at n),
    ``R[s, c, 1]`` half b's (``b . j = k . j - a . j``; ``a . b`` at k, ``b . b`` at n)
    and ``Hc[s, c] = (a . obs, b . obs)``. Every other entry is the parent's (G, h):
    a candidate's Gram matrix is never copied whole."""
    for c in range(3):
        for j in range(n):
            if j == k:
                continue
            g = _dot(ca[c], cols[j, c], lo, hi)
            R[s, c, 0, j] = g
            R[s, c, 1, j] = G[s, c, k, j] - g
        ab = _dot(ca[c], cb[c], lo, hi)
        R[s, c, 0, k] = _dot(ca[c], ca[c], lo, hi)
        R[s, c, 0, n] = ab
        R[s, c, 1, k] = ab
        R[s, c, 1, n] = _dot(cb[c], cb[c], lo, hi)
        Hc[s, c, 0] = _dot(ca[c], bobs[c], lo, hi)
        Hc[s, c, 1] = _dot(cb[c], bobs[c], lo, hi)


@numba.njit(cache=True)
def _cand_gram(G, h, R, Hc, n, k, c, Gf, hf):
    """A candidate's whole (n+1)-kernel training Gram terms of channel c in Gf, hf,
    for the general solvers."""
    for j in range(n):
        for i in range(n):
            Gf[j, i] = G[0, c, j, i]
        hf[j] = h[0, c, j]
    for j in range(n + 1):
        Gf[k, j] = R[0, c, 0, j]
        Gf[j, k] = R[0, c, 0, j]
    for j in range(n + 1):
        Gf[n, j] = R[0, c, 1, j]
        Gf[j, n] = R[0, c, 1, j]
    hf[k] = Hc[0, c, 0]
    hf[n] = Hc[0, c, 1]


@numba.njit(cache=True)
def _apply_split(G, h, R, Hc, n, k, n_sets):
    """Turn the parent's Gram terms into the accepted candidate's (n + 1 kernels)."""
    for s in range(n_sets):
        for c in range(3):
            for j in range(n + 1):
                G[s, c, k, j] = R[s, c, 0, j]
                G[s, c, j, k] = R[s, c, 0, j]
            for j in range(n + 1):
                G[s, c, n, j] = R[s, c, 1, j]
                G[s, c, j, n] = R[s, c, 1, j]
            h[s, c, k] = Hc[s, c, 0]
            h[s, c, n] = Hc[s, c, 1]


@numba.njit(cache=True, inline="always")
def _eval_split(sat, thr, ranges, rects, n, cols, G, h, bb, X, k, d, bobs, ca, cb, R, Hc, Xc,
                Gf, hf, nn, fast):
    """Fit the layout with kernel k split in direction d; fills the candidate
    buffers (columns ca, cb; training Gram rows R, Hc; weights Xc) and returns the
    training rss."""
    ar0, ar1, ac0, ac1, br0, br1, bc0, bc1 = _half(rects, k, d)
    _column(sat, ar0, ar1, ac0, ac1, thr, ca)
    _difference(cols[k], ca, thr, cb)
    _split_rows(ca, cb, cols, G, R, Hc, bobs, n, k, 0, 0, ranges[1])
    rss = 0.0
    for c in range(3):
        r = _fast_split(G, h, R, Hc, bb[0, c], n, k, X, Xc, c, fast, nn[0], nn[4], nn[2])
        if r < 0.0:
            _cand_gram(G, h, R, Hc, n, k, c, Gf, hf)
            for i in range(n):
                Xc[c, i] = X[c, i]
            Xc[c, n] = X[c, k]
        if r == _DROP_A or r == _DROP_B:
            drop = k if r == _DROP_A else n
            Xc[c, drop] = 0.0
            ds = nn[0]
            for j in range(n):
                ds[j] = fast[3][c, j]
            for j in (k, n):
                ds[j] = 1.0 / np.sqrt(Gf[j, j]) if Gf[j, j] > 0.0 else 0.0
            r = _solve_support(Gf, hf, bb[0, c], n + 1, Xc[c], ds, nn[2], nn[3], nn[4])
            if r < 0.0:                 # Xc is left as it was: restore the warm start
                Xc[c, drop] = X[c, k]
        if r < 0.0:
            r = _nnls_gram(Gf, hf, bb[0, c], n + 1, Xc[c], nn[0], nn[1], nn[2], nn[3], nn[4],
                           nn[5])
        rss += r
    return rss


@numba.njit(cache=True)
def _copy_state(n, n_sets, Gs, hs, Xs, Gd, hd, Xd):
    for s in range(n_sets):
        for c in range(3):
            for i in range(n):
                for j in range(n):
                    Gd[s, c, i, j] = Gs[s, c, i, j]
                hd[s, c, i] = hs[s, c, i]
    for c in range(3):
        for i in range(n):
            Xd[c, i] = Xs[c, i]


@numba.njit(cache=True)
def _direct_rss(cols, n, X, bobs, N, r):
    """Residual sum of squares over all N frames computed from the columns; ``r`` is
    (N,) scratch. Column by column (contiguous, vectorised), each frame's residual
    is still summed in kernel order."""
    rss = 0.0
    for c in range(3):
        for i in range(N):
            r[i] = -bobs[c, i]
        for j in range(n):
            xj = X[c, j]
            col = cols[j, c]
            for i in range(N):
                r[i] += xj * col[i]
        for i in range(N):
            rss += r[i] * r[i]
    return rss


@numba.njit(cache=True)
def _solve_layout(sat, thr, ranges, src, n, bobs, cols, G, h, bb, X, nn, warm):
    """Columns, Gram terms and NNLS weights of layout ``src[:n]`` for one pixel
    (from the weights in X if ``warm``, else from zero); returns the training rss."""
    for j in range(n):
        _column(sat, src[j, 0], src[j, 1], src[j, 2], src[j, 3], thr, cols[j])
    _gram_from_scratch(cols, n, bobs, ranges, G, h, bb)
    if not warm:
        X[:, :n] = 0.0
    return _solve_all(G, h, bb, n, X, nn)


@numba.njit(cache=True)
def _eval_replace(N, n, cols, G, h, bb, X, k, bobs, ca, Gc, hc, Xc, nn):
    """Training rss (all N frames in set 0) of the layout with kernel k's column
    replaced by ``ca`` (the caller's, already read from the SAT); candidate terms go
    to Gc, hc, Xc (warm start from X)."""
    for c in range(3):
        for i in range(n):
            for j in range(n):
                Gc[0, c, i, j] = G[0, c, i, j]
            hc[0, c, i] = h[0, c, i]
        for j in range(n):
            g = _dot(ca[c], ca[c], 0, N) if j == k else _dot(ca[c], cols[j, c], 0, N)
            Gc[0, c, k, j] = g
            Gc[0, c, j, k] = g
        hc[0, c, k] = _dot(ca[c], bobs[c], 0, N)
        for i in range(n):
            Xc[c, i] = X[c, i]
    return _solve_all(Gc, hc, bb, n, Xc, nn)


@numba.njit(cache=True)
def _new_work(K, N):
    rects = np.zeros((K + 1, 4), np.int64)
    cols = np.zeros((K + 1, 3, N))
    G = np.zeros((2, 3, K + 1, K + 1))
    h = np.zeros((2, 3, K + 1))
    bb = np.zeros((2, 3))
    X = np.zeros((3, K + 1))
    return rects, cols, G, h, bb, X


@numba.njit(cache=True)
def _new_nnls(K):
    return (np.empty(K + 1), np.empty(K + 1, np.bool_), np.empty(K + 1, np.int64),
            np.empty((K + 1, K + 1)), np.empty(K + 1), np.empty(K + 1, np.bool_))


@numba.njit(cache=True)
def _fit_pixel(sat, thr, ranges, K, exhaustive, tol, init_rects, n_init,
               bobs, rects, cols, G, h, bb, X, cand, Gp, hp, Xp, nn, fast):
    """Kd-tree subdivision of one pixel (§5.2). Returns (n kernels, relative error);
    the layout is rects[:n], the weights X[:, :n]."""
    N = thr.shape[1]
    H = sat.shape[0] - 1
    W = sat.shape[1] - 1
    ca2, cb2, R2, Hc2, Xc2, Gf, hf = cand
    if n_init > 0:
        n = n_init
        for j in range(n):
            for q in range(4):
                rects[j, q] = init_rects[j, q]
    else:
        n = 1
        rects[0, 0], rects[0, 1], rects[0, 2], rects[0, 3] = 0, H, 0, W
    for j in range(n):
        _column(sat, rects[j, 0], rects[j, 1], rects[j, 2], rects[j, 3], thr, cols[j])
    _gram_from_scratch(cols, n, bobs, ranges, G, h, bb)
    bb_all = 0.0
    bb_train = 0.0
    for c in range(3):
        bb_all += bb[0, c] + bb[1, c]
        bb_train += bb[0, c]
    if bb_all == 0.0:
        return 0, 0.0
    X[:, :n] = 0.0
    rss = _solve_all(G, h, bb, n, X, nn)
    _refactor_all(G, h, bb, n, X, fast, -1)
    validate = ranges[2] > ranges[1]
    n_sets = 2 if validate else 1
    val_best = _set_rss(G, h, bb, n, X, 1) if validate else 0.0
    tol2 = tol * tol * bb_train
    tie = SPLIT_TIE * bb_train
    tie_val = SPLIT_TIE * (bb_all - bb_train)    # held-out: a split must beat rounding
    old = (rects[0, 0], rects[0, 1], rects[0, 2], rects[0, 3])
    while n < K and rss > tol2:
        best = np.inf
        bk = -1
        bd = -1
        cur = 0
        if exhaustive:
            k_lo, k_hi = 0, n
        else:
            k_lo = -1
            e_best = -1.0
            for k in range(n):
                if rects[k, 1] - rects[k, 0] >= 2 or rects[k, 3] - rects[k, 2] >= 2:
                    area = (rects[k, 1] - rects[k, 0]) * (rects[k, 3] - rects[k, 2])
                    e = area * (X[0, k] + X[1, k] + X[2, k])
                    if e > e_best:
                        e_best = e
                        k_lo = k
            k_hi = k_lo + 1
            if k_lo < 0:
                break
        for k in range(k_lo, k_hi):
            for d in range(2):
                if rects[k, 2 * d + 1] - rects[k, 2 * d] < 2:     # side d too short to halve
                    continue
                r = _eval_split(sat, thr, ranges, rects, n, cols, G, h, bb, X, k, d, bobs,
                                ca2[cur], cb2[cur], R2[cur], Hc2[cur], Xc2[cur], Gf, hf, nn,
                                fast)
                if r < best - tie:
                    best = r
                    bk = k
                    bd = d
                    cur = 1 - cur
        if bk < 0:
            break
        win = 1 - cur
        if validate:      # keep the parent for an undo; the held-out rows of the winner
            _copy_state(n, n_sets, G, h, X, Gp, hp, Xp)
            old = (rects[bk, 0], rects[bk, 1], rects[bk, 2], rects[bk, 3])
            _split_rows(ca2[win], cb2[win], cols, G, R2[win], Hc2[win], bobs, n, bk, 1,
                        ranges[1], ranges[2])
        _apply_split(G, h, R2[win], Hc2[win], n, bk, n_sets)
        Xw = Xc2[win]
        for c in range(3):
            for i in range(n + 1):
                X[c, i] = Xw[c, i]
        ar0, ar1, ac0, ac1, br0, br1, bc0, bc1 = _half(rects, bk, bd)
        rects[bk, 0], rects[bk, 1], rects[bk, 2], rects[bk, 3] = ar0, ar1, ac0, ac1
        rects[n, 0], rects[n, 1], rects[n, 2], rects[n, 3] = br0, br1, bc0, bc1
        cols[bk] = ca2[win]
        cols[n] = cb2[win]
        n += 1
        rss = best
        _refactor_all(G, h, bb, n, X, fast, bk)
        if validate:
            v = _set_rss(G, h, bb, n, X, 1)
            if v >= val_best - tie_val:
                n -= 1
                rects[bk, 0], rects[bk, 1], rects[bk, 2], rects[bk, 3] = old
                _column(sat, old[0], old[1], old[2], old[3], thr, cols[bk])
                _copy_state(n, n_sets, Gp, hp, Xp, G, h, X)
                break
            val_best = v
    if validate:
        for c in range(3):
            for i in range(n):
                for j in range(n):
                    G[0, c, i, j] += G[1, c, i, j]
                h[0, c, i] += h[1, c, i]
            bb[0, c] += bb[1, c]
        _solve_all(G, h, bb, n, X, nn)
    return n, np.sqrt(_direct_rss(cols, n, X, bobs, N, ca2[0, 0]) / bb_all)


@numba.njit(cache=True)
def _new_cand(K, N):
    """Two candidate buffers (the best so far and the next): columns of the halves,
    Gram rows (:func:`_split_rows`) and weights; then whole-Gram scratch."""
    return (np.zeros((2, 3, N)), np.zeros((2, 3, N)), np.zeros((2, 2, 3, 2, K + 1)),
            np.zeros((2, 2, 3, 2)), np.zeros((2, 3, K + 1)), np.zeros((K + 1, K + 1)),
            np.zeros(K + 1))


@numba.njit(cache=True)
def _load_obs(obs, y, x, order, fw, bobs):
    for i in range(order.shape[0]):
        f = order[i]
        for c in range(3):
            bobs[c, i] = obs[f, y, x, c] * fw[f]


@numba.njit(cache=True)
def _store(p, n, X, rects_src, rects, weights, counts, err, e):
    """Copy one pixel's n kernels (rects_src, weights X (3, K)) and error into row p."""
    counts[p] = n
    err[p] = e
    for j in range(n):
        for q in range(4):
            rects[p, j, q] = rects_src[j, q]
        for c in range(3):
            weights[p, j, c] = X[c, j]


@numba.njit(parallel=True, cache=True)
def _fit_tile(sat, obs, mask, order, ranges, fw, thr, K, exhaustive, tol,
              init_offsets, init_rects, out_rects, out_w, out_n, out_err, T):
    """Fit every unmasked pixel of the tile; rows are dealt round-robin to T workers
    (the threads' share stays even where early-stopping pixels cluster)."""
    th, tw = mask.shape
    N = order.shape[0]
    for t in numba.prange(T):
        rects, cols, G, h, bb, X = _new_work(K, N)
        Gp = np.zeros_like(G)
        hp = np.zeros_like(h)
        Xp = np.zeros_like(X)
        cand = _new_cand(K, N)
        nn = _new_nnls(K)
        fast = _new_fast(K)
        bobs = np.zeros((3, N))
        for y in range(t, th, T):
            for x in range(tw):
                p = y * tw + x
                if not mask[y, x]:
                    out_n[p] = 0
                    out_err[p] = 0.0
                    continue
                _load_obs(obs, y, x, order, fw, bobs)
                o0 = init_offsets[p]
                n_init = init_offsets[p + 1] - o0
                n, err = _fit_pixel(sat, thr, ranges, K, exhaustive, tol,
                                    init_rects[o0:], n_init, bobs, rects, cols, G, h, bb, X,
                                    cand, Gp, hp, Xp, nn, fast)
                _store(p, n, X, rects, out_rects, out_w, out_n, out_err, err)
