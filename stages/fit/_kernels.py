"""Compiled inner loops of the kernel fit (paper §5.2). Private: no validation here.

Per pixel the fit keeps, for the frames it trains on (set 0) and the held-out
frames (set 1), the Gram matrix ``G = A^T A`` and ``h = A^T b`` of every channel.
Splitting kernel k into halves a and b changes only row/column k and adds row n:
``a . j`` is one dot per existing column and ``b . j = k . j - a . j`` (the halves
sum to the parent; the difference loses nothing where it matters, since the
scaled error is eps * |k| / |b|). The diagonal ``b . b``, ``a . b`` and ``b . obs``
are taken directly: ``k.k - 2 a.k + a.a`` cancels catastrophically when a holds
the sun. NNLS starts warm from the parent's weights with ``w_a = w_b = w_k`` (the
same prediction, so feasible and no worse).

Columns are stored channel-major ``(3, N)`` so that every dot is contiguous;
frames are visited in ``order`` (training frames first) so both sets are ranges.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.nnls import _nnls_gram

_FAST = {"reassoc", "contract"}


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
    s = 0.0
    for i in range(lo, hi):
        s += a[i] * b[i]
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


@numba.njit(cache=True)
def _gram_from_scratch(cols, n, bobs, ranges, G, h, bb):
    for s in range(2):
        lo, hi = ranges[s], ranges[s + 1]
        for c in range(3):
            bb[s, c] = _dot(bobs[c], bobs[c], lo, hi)
            for j in range(n):
                h[s, c, j] = _dot(cols[j, c], bobs[c], lo, hi)
                for i in range(j + 1):
                    g = _dot(cols[i, c], cols[j, c], lo, hi)
                    G[s, c, i, j] = g
                    G[s, c, j, i] = g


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
def _eval_split(sat, thr, ranges, n_sets, rects, n, cols, G, h, bb, X, k, d, bobs,
                ca, cb, Gc, hc, Xc, nn):
    """Fit the layout with kernel k split in direction d; fills the candidate
    buffers (columns ca, cb; Gram Gc, hc; weights Xc) and returns the training rss."""
    ar0, ar1, ac0, ac1, br0, br1, bc0, bc1 = _half(rects, k, d)
    _column(sat, ar0, ar1, ac0, ac1, thr, ca)
    _difference(cols[k], ca, thr, cb)
    for s in range(n_sets):
        lo, hi = ranges[s], ranges[s + 1]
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
    for c in range(3):
        for i in range(n):
            Xc[c, i] = X[c, i]
        Xc[c, n] = X[c, k]
    return _solve_all(Gc, hc, bb, n + 1, Xc, nn)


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
def _direct_rss(cols, n, X, bobs, N):
    """Residual sum of squares over all N frames computed from the columns."""
    rss = 0.0
    for c in range(3):
        for i in range(N):
            r = -bobs[c, i]
            for j in range(n):
                r += X[c, j] * cols[j, c, i]
            rss += r * r
    return rss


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
               bobs, rects, cols, G, h, bb, X, cand, Gp, hp, Xp, nn):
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
    validate = ranges[2] > ranges[1]
    n_sets = 2 if validate else 1
    val_best = _set_rss(G, h, bb, n, X, 1) if validate else 0.0
    tol2 = tol * tol * bb_train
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
                                bobs, ca2[cur], cb2[cur], Gc2[cur], hc2[cur], Xc2[cur], nn)
                if r < best:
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
    return n, np.sqrt(_direct_rss(cols, n, X, bobs, N) / bb_all)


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
                n_init = min(init_offsets[p + 1] - o0, K)
                n, err = _fit_pixel(sat, thr, ranges, K, exhaustive, tol,
                                    init_rects[o0:], n_init, bobs, rects, cols, G, h, bb, X,
                                    cand, Gp, hp, Xp, nn)
                out_n[p] = n
                out_err[p] = err
                for j in range(n):
                    for q in range(4):
                        out_rects[p, j, q] = rects[j, q]
                    for c in range(3):
                        out_w[p, j, c] = X[c, j]
