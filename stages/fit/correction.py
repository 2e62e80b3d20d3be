"""Spatial correction of the kernel fit (paper §5.3).

The even-split subdivision and the energy rule can miss a pixel's best layout;
neighbouring pixels usually have similar reflectance functions. For every pixel
whose relative error exceeds a threshold, the layouts of its 8 neighbours are tried
with this pixel's own weights re-solved (NNLS), and the best is adopted if it lowers
the error; passes repeat over pixels next to a change until nothing changes. Then
the kernels of pixels still above the threshold are moved by one map pixel in each
direction while that lowers the error. Works within one tile (a tiled runner may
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


@numba.njit(cache=True)
def _store(p, n, X, rects_src, rects, weights, counts, err, e):
    counts[p] = n
    err[p] = e
    for j in range(n):
        for q in range(4):
            rects[p, j, q] = rects_src[j, q]
        for c in range(3):
            weights[p, j, c] = X[c, j]


@numba.njit(parallel=True, cache=True)
def _neighbour_pass(sat, thr, obs, order, fw, th, tw, K, src_rects, src_n, active,
                    rects, weights, counts, err, threshold, changed, T):
    """One pass of the neighbour-layout step; reads the snapshot src_*, writes
    pixel p's own entries only (race-free, order-independent)."""
    N = order.shape[0]
    ranges = np.array([0, N, N], dtype=np.int64)
    for t in numba.prange(T):
        lay, cols, G, h, bb, X = _k._new_work(K, N)
        Xb = np.zeros_like(X)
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
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yq, xq = y + dy, x + dx
                        if (dy == 0 and dx == 0) or yq < 0 or yq >= th or xq < 0 or xq >= tw:
                            continue
                        q = yq * tw + xq
                        nq = src_n[q]
                        if nq == 0 or _same_layout(src_rects[q], nq, src_rects[p], src_n[p]):
                            continue
                        rss = _k._solve_layout(sat, thr, ranges, src_rects[q], nq, bobs, cols,
                                               G, h, bb, X, nn)
                        if rss < best:
                            best = rss
                            bq = q
                if bq >= 0:
                    nq = src_n[bq]
                    _k._solve_layout(sat, thr, ranges, src_rects[bq], nq, bobs, cols, G, h, bb,
                                     X, nn)
                    e = np.sqrt(_k._direct_rss(cols, nq, X, bobs, N) / bball)
                    if e < err[p]:
                        _store(p, nq, X, src_rects[bq], rects, weights, counts, err, e)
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


@numba.njit(parallel=True, cache=True)
def _refine_positions(sat, thr, obs, order, fw, th, tw, K, targets, rects, weights, counts,
                      err, passes, T):
    """Greedy one-pixel moves of each kernel of the target pixels while the
    residual decreases (at most ``passes`` sweeps over the kernels)."""
    N = order.shape[0]
    H = sat.shape[0] - 1
    W = sat.shape[1] - 1
    ranges = np.array([0, N, N], dtype=np.int64)
    for t in numba.prange(T):
        lay, cols, G, h, bb, X = _k._new_work(K, N)
        ca = np.zeros((3, N))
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
                rss = _k._solve_layout(sat, thr, ranges, lay, n, bobs, cols, G, h, bb, X, nn)
                moved = False
                for _ in range(passes):
                    improved = False
                    for k in range(n):
                        for m in range(4):
                            ok, r0, r1, c0, c1 = _move(lay[k], m, H, W)
                            if not ok:
                                continue
                            r = _k._eval_replace(sat, thr, N, n, cols, G, h, bb, X, k, r0, r1,
                                                 c0, c1, bobs, ca, Gc, hc, Xc, nn)
                            if r < rss * (1.0 - IMPROVEMENT):
                                rss = r
                                lay[k, 0], lay[k, 1], lay[k, 2], lay[k, 3] = r0, r1, c0, c1
                                cols[k] = ca
                                _k._copy_state(n, 1, Gc, hc, Xc, G, h, X)
                                improved = True
                    moved = moved or improved
                    if not improved:
                        break
                if moved:
                    bball = bb[0, 0] + bb[0, 1] + bb[0, 2]
                    e = np.sqrt(_k._direct_rss(cols, n, X, bobs, N) / bball)
                    if e < err[p]:
                        _store(p, n, X, lay, rects, weights, counts, err, e)


def correct_dense(prob, params: FitParams, rects: np.ndarray, weights: np.ndarray,
                  counts: np.ndarray, err: np.ndarray) -> None:
    """Spatial correction (§5.3) of a tile's dense fit result, in place.

    Parameters
    ----------
    prob : stages.fit.subdivision.Problem of the tile.
    params : FitParams (``correction_threshold``, ``correction_iterations``,
        ``refine_positions``).
    rects : (P, K, 4) int32, weights : (P, K, 3) float32, counts : (P,) int64,
    err : (P,) float32 -- the per-pixel layouts, weights, kernel counts and relative
        errors from the subdivision, updated where the correction lowers the error.
    """
    th, tw = prob.mask.shape
    k = rects.shape[1]
    threads = numba.get_num_threads()
    thr = float(params.correction_threshold)
    active = prob.mask.ravel() & (counts > 0)
    targets = active & (err > thr)
    changed = np.zeros(th * tw, dtype=bool)
    for _ in range(int(params.correction_iterations)):
        if not (active & (err > thr)).any():
            break
        _neighbour_pass(prob.sat_fit, prob.thr_fit, prob.obs, prob.order, prob.fw, th, tw, k,
                        rects.copy(), counts.copy(), active, rects, weights, counts, err, thr,
                        changed, threads)
        if not changed.any():
            break
        near = binary_dilation(changed.reshape(th, tw), structure=np.ones((3, 3), bool))
        active = prob.mask.ravel() & (counts > 0) & near.ravel()
    if params.refine_positions:
        targets = targets & (err > thr)
        if targets.any():
            _refine_positions(prob.sat_fit, prob.thr_fit, prob.obs, prob.order, prob.fw, th, tw,
                              k, targets, rects, weights, counts, err,
                              max(int(params.correction_iterations), 1), threads)
