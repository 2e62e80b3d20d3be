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
KKT conditions it is the NNLS optimum; otherwise the full Lawson-Hanson solve runs,
warm-started from the parent's weights with ``w_a = w_b = w_k`` (same prediction).

Columns are stored channel-major ``(3, N)`` and the SAT as ``(h+1, w+1, 3, N)`` with
the frame weights applied, frames in fit ``order`` (training first), so every
rectangle sum and dot product is a contiguous loop. Rows of the tile are dealt to
the threads round-robin (early-stopping pixels cluster in space).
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


@numba.njit(cache=True)
def _can_split(rects, k, d):
    if d == 0:
        return rects[k, 1] - rects[k, 0] >= 2
    return rects[k, 3] - rects[k, 2] >= 2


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


@numba.njit(cache=True)
def _fast_split(Gc, hc, bb, n, k, X, Xc, c, fast, g, y, act):
    """NNLS of one channel after splitting kernel k (slot k = half a, slot n = b),
    from the parent's factor in O(p^2): the span of the new passive set equals the
    parent's plus column a, so one bordered Cholesky step solves it, and
    ``w_a = z_k + z_a``, ``w_b = z_k``. Returns the rss, or a code < 0 when the result
    is not the NNLS optimum: :data:`_DROP_A` / :data:`_DROP_B` when only that half's
    weight is <= 0 (or, for b, column a lies in the parent's span), so the optimum
    most likely keeps the other half alone; :data:`_FALLBACK` otherwise (another
    weight <= 0, a positive gradient). Channel c of the candidate terms (Gc, hc:
    frame set 0), the parent's weights X and the fast state; the result goes to
    ``Xc[c]``. Whole arrays and an index, not views: a view costs a reference-count
    round trip. ``g``, ``y`` and ``act`` (int) are scratch; ``act`` lists the new
    passive set, so the optimality test sums over it alone."""
    L, u, pidx, d, sc = fast
    if sc[c, 2] == 0.0:
        return _FALLBACK
    p = int(sc[c, 0])
    for i in range(n):
        Xc[c, i] = X[c, i]
    Xc[c, n] = 0.0
    rss = sc[c, 1]
    if X[c, k] > 0.0 and Gc[0, c, k, k] > 0.0 and Gc[0, c, n, n] > 0.0:
        da = 1.0 / np.sqrt(Gc[0, c, k, k])
        ak = Gc[0, c, k, k] + Gc[0, c, k, n]
        if 1.0 - (ak * da * d[c, k]) ** 2 <= PIVOT_TOLERANCE:
            # a is parallel to k (so is b): a takes k's place with the same prediction,
            # the parent's rss and gradients, and b's gradient is a multiple of k's (0).
            Xc[c, k] = X[c, k] / (ak * d[c, k] * d[c, k])
            return sc[c, 1]
        for t in range(p):
            j = pidx[c, t]
            gaj = ak if j == k else Gc[0, c, k, j]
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
        ua = (hc[0, c, k] * da - lu) / laa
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
    elif X[c, k] > 0.0 and Gc[0, c, k, k] <= 0.0:      # a is empty: b takes k's weight
        Xc[c, k] = 0.0
        Xc[c, n] = X[c, k]
    tol = DUAL_TOLERANCE * np.sqrt(max(bb, 0.0))
    m = 0
    for i in range(n + 1):
        if Xc[c, i] > 0.0:
            act[m] = i
            m += 1
    for j in range(n + 1):
        if Xc[c, j] > 0.0 or Gc[0, c, j, j] <= 0.0:
            continue
        gr = hc[0, c, j]
        for t in range(m):
            i = act[t]
            gr -= Gc[0, c, j, i] * Xc[c, i]
        if gr * (1.0 / np.sqrt(Gc[0, c, j, j]) if j == k or j == n else d[c, j]) > tol:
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


@numba.njit(cache=True, inline="always")
def _gram_rows(ca, cb, cols, G, h, Gc, hc, bobs, n, k, s, lo, hi):
    """Candidate Gram terms of frame set s (frames lo:hi): the parent's, with row k
    replaced by half a and row n added for half b."""
    for c in range(3):
        for i in range(n):
            for j in range(n):
                Gc[s, c, i, j] = G[s, c, i, j]
            hc[s, c, i] = h[s, c, i]
        for j in range(n):
            if j == k:
                continue
            g = _dot(ca[c], cols[j, c], lo, hi)
            Gc[s, c, k, j] = g
            Gc[s, c, j, k] = g
            g = G[s, c, k, j] - g
            Gc[s, c, n, j] = g
            Gc[s, c, j, n] = g
        Gc[s, c, k, k] = _dot(ca[c], ca[c], lo, hi)
        Gc[s, c, n, n] = _dot(cb[c], cb[c], lo, hi)
        g = _dot(ca[c], cb[c], lo, hi)
        Gc[s, c, k, n] = g
        Gc[s, c, n, k] = g
        hc[s, c, k] = _dot(ca[c], bobs[c], lo, hi)
        hc[s, c, n] = _dot(cb[c], bobs[c], lo, hi)


@numba.njit(cache=True)
def _eval_split(sat, thr, ranges, n_sets, rects, n, cols, G, h, bb, X, k, d, bobs,
                ca, cb, Gc, hc, Xc, nn, fast):
    """Fit the layout with kernel k split in direction d; fills the candidate
    buffers (columns ca, cb; Gram Gc, hc; weights Xc) and returns the training rss."""
    ar0, ar1, ac0, ac1, br0, br1, bc0, bc1 = _half(rects, k, d)
    _column(sat, ar0, ar1, ac0, ac1, thr, ca)
    _difference(cols[k], ca, thr, cb)
    _gram_rows(ca, cb, cols, G, h, Gc, hc, bobs, n, k, 0, 0, ranges[1])
    if n_sets == 2:
        _gram_rows(ca, cb, cols, G, h, Gc, hc, bobs, n, k, 1, ranges[1], ranges[2])
    rss = 0.0
    for c in range(3):
        r = _fast_split(Gc, hc, bb[0, c], n, k, X, Xc, c, fast, nn[0], nn[4], nn[2])
        if r < 0.0:
            for i in range(n):
                Xc[c, i] = X[c, i]
            Xc[c, n] = X[c, k]
        if r == _DROP_A or r == _DROP_B:
            if r == _DROP_A:
                Xc[c, k] = 0.0
            else:
                Xc[c, n] = 0.0
            ds = nn[0]
            for j in range(n):
                ds[j] = fast[3][c, j]
            for j in (k, n):
                ds[j] = 1.0 / np.sqrt(Gc[0, c, j, j]) if Gc[0, c, j, j] > 0.0 else 0.0
            r = _solve_support(Gc[0, c], hc[0, c], bb[0, c], n + 1, Xc[c], ds, nn[2], nn[3],
                               nn[4])
            if r < 0.0:
                Xc[c, k] = X[c, k]
                Xc[c, n] = X[c, k]
        if r < 0.0:
            r = _nnls_gram(Gc[0, c], hc[0, c], bb[0, c], n + 1, Xc[c], nn[0], nn[1], nn[2],
                           nn[3], nn[4], nn[5])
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
def _eval_replace(sat, thr, N, n, cols, G, h, bb, X, k, r0, r1, c0, c1, bobs, ca, Gc, hc,
                  Xc, nn):
    """Training rss (all N frames in set 0) of the layout with kernel k's rectangle
    replaced; candidate terms go to ca, Gc, hc, Xc (warm start from X)."""
    _column(sat, r0, r1, c0, c1, thr, ca)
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
    ca2, cb2, Gc2, hc2, Xc2 = cand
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
                if _can_split(rects, k, 0) or _can_split(rects, k, 1):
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
                if not _can_split(rects, k, d):
                    continue
                r = _eval_split(sat, thr, ranges, n_sets, rects, n, cols, G, h, bb, X, k, d,
                                bobs, ca2[cur], cb2[cur], Gc2[cur], hc2[cur], Xc2[cur], nn,
                                fast)
                if r < best - tie:
                    best = r
                    bk = k
                    bd = d
                    cur = 1 - cur
        if bk < 0:
            break
        win = 1 - cur
        if validate:
            _copy_state(n, n_sets, G, h, X, Gp, hp, Xp)
            old = (rects[bk, 0], rects[bk, 1], rects[bk, 2], rects[bk, 3])
        ar0, ar1, ac0, ac1, br0, br1, bc0, bc1 = _half(rects, bk, bd)
        rects[bk, 0], rects[bk, 1], rects[bk, 2], rects[bk, 3] = ar0, ar1, ac0, ac1
        rects[n, 0], rects[n, 1], rects[n, 2], rects[n, 3] = br0, br1, bc0, bc1
        cols[bk] = ca2[win]
        cols[n] = cb2[win]
        _copy_state(n + 1, n_sets, Gc2[win], hc2[win], Xc2[win], G, h, X)
        n += 1
        rss = best
        _refactor_all(G, h, bb, n, X, fast, bk)
        if validate:
            v = _set_rss(G, h, bb, n, X, 1)
            if v >= val_best:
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
    return (np.zeros((2, 3, N)), np.zeros((2, 3, N)), np.zeros((2, 2, 3, K + 1, K + 1)),
            np.zeros((2, 2, 3, K + 1)), np.zeros((2, 3, K + 1)))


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
