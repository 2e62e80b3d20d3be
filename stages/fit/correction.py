"""Spatial correction of the kernel fit (paper §5.3).

The even-split subdivision and the energy rule can miss a pixel's best layout;
neighbouring pixels usually have similar reflectance functions. For every pixel
whose relative error exceeds a threshold, the layouts of its 8 neighbours are tried
with this pixel's own weights re-solved (NNLS), and the best is adopted if it lowers
the error; passes repeat over pixels next to a change until nothing changes. Then,
as in the paper, "the new kernels" (those with weight, of the pixels that adopted a
neighbour's layout) are moved by one map pixel in each direction while that lowers
the error. Works within one tile (a tiled runner may
add halos). All frames count here, the held-out ones included.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.ndimage import binary_dilation

from stages.fit import _kernels as _k
from stages.fit.params import FitParams

#: A new layout is adopted only if it lowers the residual sum of squares by more
#: than this fraction (ties keep the pixel's own layout).
IMPROVEMENT = 1e-9


@numba.njit(cache=True)
def _same_layout(a, na, b, nb):
    if na != nb:
        return False
    for j in range(na):
        for q in range(4):
            if a[j, q] != b[j, q]:
                return False
    return True


@numba.njit(parallel=True, cache=True)
def _neighbour_pass(sat, thr, obs, order, fw, th, tw, K, src_rects, src_n, src_w, active,
                    rects, weights, counts, err, threshold, changed, T):
    """One pass of the neighbour-layout step; reads the snapshot src_*, writes
    pixel p's own entries only (race-free, order-independent)."""
    N = order.shape[0]
    ranges = np.array([0, N, N], dtype=np.int64)
    for t in numba.prange(T):
        lay, cols, G, h, bb, X = _k._new_work(K, N)
        Xb = np.zeros_like(X)
        res = np.zeros(N)
        tried = np.zeros(8, np.int64)
        nn = _k._new_nnls(K)
        bobs = np.zeros((3, N))
        for y in range(t, th, T):
            for x in range(tw):
                p = y * tw + x
                changed[p] = False
                if not active[p] or err[p] <= threshold or src_n[p] == 0:
                    continue
                _k._load_obs(obs, y, x, order, fw, bobs)
                bball = 0.0
                for c in range(3):
                    bball += _k._dot(bobs[c], bobs[c], 0, N)
                best = err[p] * err[p] * bball * (1.0 - IMPROVEMENT)
                bq = -1
                n_tried = 0
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yq, xq = y + dy, x + dx
                        if (dy == 0 and dx == 0) or yq < 0 or yq >= th or xq < 0 or xq >= tw:
                            continue
                        q = yq * tw + xq
                        nq = src_n[q]
                        if nq == 0 or _same_layout(src_rects[q], nq, src_rects[p], src_n[p]):
                            continue
                        seen = False
                        for i in range(n_tried):
                            if _same_layout(src_rects[q], nq, src_rects[tried[i]], src_n[tried[i]]):
                                seen = True
                        if seen:
                            continue
                        tried[n_tried] = q
                        n_tried += 1
                        # warm start from the neighbour's own weights: usually close
                        for j in range(nq):
                            for c in range(3):
                                X[c, j] = src_w[q, j, c]
                        rss = _k._solve_layout(sat, thr, ranges, src_rects[q], nq, bobs, cols,
                                               G, h, bb, X, nn, True)
                        if rss < best:
                            best = rss
                            bq = q
                            for j in range(nq):
                                for c in range(3):
                                    Xb[c, j] = X[c, j]
                if bq >= 0:
                    nq = src_n[bq]
                    for j in range(nq):
                        _k._column(sat, src_rects[bq, j, 0], src_rects[bq, j, 1],
                                   src_rects[bq, j, 2], src_rects[bq, j, 3], thr, cols[j])
                    e = np.sqrt(_k._direct_rss(cols, nq, Xb, bobs, N, res) / bball)
                    if e < err[p]:
                        _k._store(p, nq, Xb, src_rects[bq], rects, weights, counts, err, e)
                        changed[p] = True


@numba.njit(cache=True)
def _move(r, m, H, W):
    """Rectangle r translated by one pixel: m = 0 up, 1 down, 2 left, 3 right;
    returns (ok, r0, r1, c0, c1)."""
    r0, r1, c0, c1 = r[0], r[1], r[2], r[3]
    if m == 0:
        r0 -= 1
        r1 -= 1
    elif m == 1:
        r0 += 1
        r1 += 1
    elif m == 2:
        c0 -= 1
        c1 -= 1
    else:
        c0 += 1
        c1 += 1
    return r0 >= 0 and c0 >= 0 and r1 <= H and c1 <= W, r0, r1, c0, c1


@numba.njit(cache=True)
def _residual(cols, n, X, bobs, r):
    """r = A w - b per channel (3, N)."""
    for c in range(3):
        for i in range(r.shape[1]):
            acc = -bobs[c, i]
            for j in range(n):
                acc += X[c, j] * cols[j, c, i]
            r[c, i] = acc


@numba.njit(cache=True)
def _screen_move(ck, wk, ca, r):
    """Residual sum of squares when kernel k (column ck, weights wk) is replaced by
    column ca with only its own weight re-fitted (>= 0), the others fixed: an upper
    bound of the re-solved NNLS residual, in O(N)."""
    total = 0.0
    for c in range(3):
        ee = 0.0
        ae = 0.0
        aa = 0.0
        for i in range(r.shape[1]):
            e = wk[c] * ck[c, i] - r[c, i]          # b - prediction without kernel k
            ee += e * e
            ae += ca[c, i] * e
            aa += ca[c, i] * ca[c, i]
        total += ee - ae * ae / aa if (ae > 0.0 and aa > 0.0) else ee
    return total


@numba.njit(parallel=True, cache=True)
def _refine_positions(sat, thr, obs, order, fw, th, tw, K, targets, rects, weights, counts,
                      err, passes, T):
    """One-pixel moves of each weighted kernel of the target pixels while the
    residual decreases (at most ``passes`` sweeps). A move is screened in O(N) by
    re-fitting only the moved kernel's weight; a move that passes is kept and all
    weights re-solved (NNLS), which can only lower the residual further."""
    N = order.shape[0]
    H = sat.shape[0] - 1
    W = sat.shape[1] - 1
    ranges = np.array([0, N, N], dtype=np.int64)
    for t in numba.prange(T):
        lay, cols, G, h, bb, X = _k._new_work(K, N)
        ca = np.zeros((3, N))
        res = np.zeros((3, N))
        wk = np.zeros(3)
        Gc = np.zeros_like(G)
        hc = np.zeros_like(h)
        Xc = np.zeros_like(X)
        nn = _k._new_nnls(K)
        bobs = np.zeros((3, N))
        for y in range(t, th, T):
            for x in range(tw):
                p = y * tw + x
                n = counts[p]
                if not targets[p] or n == 0:
                    continue
                _k._load_obs(obs, y, x, order, fw, bobs)
                for j in range(n):
                    for q in range(4):
                        lay[j, q] = rects[p, j, q]
                    for c in range(3):
                        X[c, j] = weights[p, j, c]
                rss = _k._solve_layout(sat, thr, ranges, lay, n, bobs, cols, G, h, bb, X, nn, True)
                _residual(cols, n, X, bobs, res)
                moved = False
                for _ in range(passes):
                    improved = False
                    for k in range(n):
                        if X[0, k] <= 0.0 and X[1, k] <= 0.0 and X[2, k] <= 0.0:
                            continue        # an unused kernel: moving it rarely helps
                        for m in range(4):
                            ok, r0, r1, c0, c1 = _move(lay[k], m, H, W)
                            if not ok:
                                continue
                            _k._column(sat, r0, r1, c0, c1, thr, ca)
                            for c in range(3):
                                wk[c] = X[c, k]
                            if _screen_move(cols[k], wk, ca, res) >= rss * (1.0 - IMPROVEMENT):
                                continue
                            r = _k._eval_replace(N, n, cols, G, h, bb, X, k, bobs, ca, Gc, hc,
                                                 Xc, nn)
                            rss = r
                            lay[k, 0], lay[k, 1], lay[k, 2], lay[k, 3] = r0, r1, c0, c1
                            cols[k] = ca
                            _k._copy_state(n, 1, Gc, hc, Xc, G, h, X)
                            _residual(cols, n, X, bobs, res)
                            improved = True
                    moved = moved or improved
                    if not improved:
                        break
                if moved:
                    bball = bb[0, 0] + bb[0, 1] + bb[0, 2]
                    e = np.sqrt(_k._direct_rss(cols, n, X, bobs, N, ca[0]) / bball)
                    if e < err[p]:
                        _k._store(p, n, X, lay, rects, weights, counts, err, e)


def correct_dense(prob, params: FitParams, rects: np.ndarray, weights: np.ndarray,
                  counts: np.ndarray, err: np.ndarray) -> None:
    """Spatial correction (§5.3) of a tile's dense fit result, in place.

    Parameters
    ----------
    prob : stages.fit.subdivision.Problem of the tile.
    params : FitParams (``correction_threshold``, ``correction_iterations``,
        ``refine_positions``, ``refine_passes``).
    rects : (P, K, 4) int32, weights : (P, K, 3) float32, counts : (P,) int64,
    err : (P,) float32 -- the per-pixel layouts, weights, kernel counts and relative
        errors from the subdivision, updated where the correction lowers the error.
    """
    th, tw = prob.mask.shape
    k = rects.shape[1]
    threads = numba.get_num_threads()
    thr = float(params.correction_threshold)
    active = prob.mask.ravel() & (counts > 0)
    adopted = np.zeros(th * tw, dtype=bool)
    changed = np.zeros(th * tw, dtype=bool)
    for _ in range(int(params.correction_iterations)):
        if not (active & (err > thr)).any():
            break
        _neighbour_pass(prob.sat_fit, prob.thr_fit, prob.obs, prob.order, prob.fw, th, tw, k,
                        rects.copy(), counts.copy(), weights.copy(), active, rects, weights,
                        counts, err, thr, changed, threads)
        if not changed.any():
            break
        adopted |= changed
        near = binary_dilation(changed.reshape(th, tw), structure=np.ones((3, 3), bool))
        active = prob.mask.ravel() & (counts > 0) & near.ravel()
    if params.refine_positions and adopted.any():
        _refine_positions(prob.sat_fit, prob.thr_fit, prob.obs, prob.order, prob.fw, th, tw, k,
                          adopted, rects, weights, counts, err, int(params.refine_passes), threads)
