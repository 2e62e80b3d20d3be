"""Direct transcriptions of the kernel fit (paper §5.2 and §5.3): the slow references.

A Python loop per pixel, the dense matrix A built from the SATs with numpy for
every candidate layout, and ``scipy.optimize.nnls`` for every candidate and
channel. Plainly correct, about 10 ms per pixel: the fast engine in
:mod:`stages.fit` must choose the same layouts and weights (the tests), and
``relume bench fit`` measures its speed against this.

- :func:`reference_fit_tile`: the subdivision (§5.2), without the validation hold-out
  and without spatial correction.
- :func:`reference_correct`: the spatial correction (§5.3) of a subdivision's result,
  with the engine's rules (:mod:`stages.fit.correction`) written out plainly.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
from scipy.ndimage import binary_dilation

from stages.fit.correction import IMPROVEMENT
from stages.fit.params import SPLIT_TIE, FitParams
from stages.fit.subdivision import Problem, prepare


def _column(sat, rect, fw, thr):
    r0, r1, c0, c1 = rect
    v = sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]       # (N, 3)
    v = np.where(np.abs(v) <= thr, 0.0, v)
    return v * fw[:, None]


def solve_layout(sat, rects, fw, thr, b):
    """Weights (n, 3) and rss of one layout by scipy NNLS per channel; b is weighted."""
    a = np.stack([_column(sat, r, fw, thr) for r in rects], axis=1)  # (N, n, 3)
    weights = np.zeros((len(rects), 3))
    rss = 0.0
    for c in range(3):
        weights[:, c], rnorm = scipy.optimize.nnls(a[:, :, c], b[:, c], maxiter=50 * len(rects))
        rss += rnorm ** 2
    return weights, rss


def _halves(rect, d):
    r0, r1, c0, c1 = rect
    if d == 0:
        m = (r0 + r1) // 2
        return (r0, m, c0, c1), (m, r1, c0, c1)
    m = (c0 + c1) // 2
    return (r0, r1, c0, m), (r0, r1, m, c1)


def _splittable(rect, d):
    r0, r1, c0, c1 = rect
    return (r1 - r0 if d == 0 else c1 - c0) >= 2


def reference_fit_pixel(sat, b, fw, thr, kernels, exhaustive, tolerance):
    """One pixel: returns (rects list, weights (n, 3), relative error)."""
    b = b * fw[:, None]
    bb = float((b ** 2).sum())
    if bb == 0.0:
        return [], np.zeros((0, 3)), 0.0
    h, w = sat.shape[0] - 1, sat.shape[1] - 1
    rects = [(0, h, 0, w)]
    weights, rss = solve_layout(sat, rects, fw, thr, b)
    while len(rects) < kernels and rss > tolerance ** 2 * bb:
        if exhaustive:
            ks = range(len(rects))
        else:
            energy = [(r[1] - r[0]) * (r[3] - r[2]) * weights[i].sum()
                      if _splittable(r, 0) or _splittable(r, 1) else -np.inf
                      for i, r in enumerate(rects)]
            if max(energy) == -np.inf:
                break
            ks = [int(np.argmax(energy))]
        best = None
        for k in ks:
            for d in (0, 1):
                if not _splittable(rects[k], d):
                    continue
                a, c = _halves(rects[k], d)
                cand = rects[:k] + [a] + rects[k + 1:] + [c]
                cw, crss = solve_layout(sat, cand, fw, thr, b)
                if best is None or crss < best[2] - SPLIT_TIE * bb:
                    best = (cand, cw, crss)
        if best is None:
            break
        rects, weights, rss = best
    return rects, weights, float(np.sqrt(rss / bb))


def reference_fit_tile(sat_cm, observations, mask, params, frame_weights=None):
    """Every pixel of a tile; returns a list (row-major) of reference_fit_pixel results."""
    return reference_fit_prepared(prepare(sat_cm, observations, mask, params, frame_weights),
                                  params)


def reference_fit_prepared(prob, params):
    """:func:`reference_fit_tile` on a prepared problem (stages.fit.subdivision.prepare)."""
    th, tw = prob.mask.shape
    out = []
    for y in range(th):
        for x in range(tw):
            if not prob.mask[y, x]:
                out.append(([], np.zeros((0, 3)), 0.0))
                continue
            b = prob.obs[:, y, x, :].astype(np.float64)
            out.append(reference_fit_pixel(prob.sat, b, prob.fw, prob.thr, params.kernels,
                                           params.split == "exhaustive", params.tolerance))
    return out


def reference_correct(prob: Problem, params: FitParams, rects: np.ndarray, weights: np.ndarray,
                      counts: np.ndarray, err: np.ndarray):
    """Spatial correction (§5.3) of a tile's dense subdivision result, on copies.

    1. Neighbour layouts: every pixel whose error exceeds ``correction_threshold`` tries
       the layout of each of its 8 neighbours (as they were at the start of the pass;
       a layout equal to its own or to one already tried is skipped) with its own
       weights solved by NNLS, and adopts the lowest residual if it is lower than its
       own by more than :data:`IMPROVEMENT`. Passes repeat, over the pixels next to a
       change, at most ``correction_iterations`` times.
    2. Positions: for the pixels that adopted a layout (if ``refine_positions``), each
       weighted kernel in turn is moved one map pixel up, down, left, right; a move is
       kept when re-fitting only that kernel's weight (the others fixed) already lowers
       the residual, and all weights are then solved again; at most ``refine_passes``
       sweeps. The pixel keeps the result if its error went down.

    All frames count (the held-out ones too), weighted by ``prob.fw``.

    Parameters
    ----------
    prob : the tile's :class:`stages.fit.subdivision.Problem`.
    params : FitParams.
    rects, weights, counts, err : dense (P, K, 4) / (P, K, 3) / (P,) / (P,) arrays of
        :func:`stages.fit.subdivision.subdivide`; not modified.

    Returns
    -------
    (rects, weights, counts, err), corrected copies of the same shapes and dtypes.
    """
    rects, weights, counts, err = rects.copy(), weights.copy(), counts.copy(), err.copy()
    th, tw = prob.mask.shape
    mask = prob.mask.ravel()
    obs = [prob.obs[:, y, x, :].astype(np.float64) * prob.fw[:, None]
           for y in range(th) for x in range(tw)]
    layout = [[tuple(int(v) for v in rects[p, j]) for j in range(counts[p])] for p in range(th * tw)]
    thr = float(params.correction_threshold)
    active = mask & (counts > 0)
    adopted = np.zeros(th * tw, dtype=bool)
    for _ in range(int(params.correction_iterations)):
        if not (active & (err > thr)).any():
            break
        before = [list(lay) for lay in layout]
        changed = np.zeros(th * tw, dtype=bool)
        for p in np.flatnonzero(active & (err > thr)):
            y, x = divmod(int(p), tw)
            b = obs[p]
            bb = float((b ** 2).sum())
            best, choice, tried = float(err[p]) ** 2 * bb * (1.0 - IMPROVEMENT), None, []
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    yq, xq = y + dy, x + dx
                    if (dy, dx) == (0, 0) or not (0 <= yq < th and 0 <= xq < tw):
                        continue
                    cand = before[yq * tw + xq]
                    if not cand or cand == before[p] or cand in tried:
                        continue
                    tried.append(cand)
                    w, rss = _solve_unweighted(prob, cand, b)
                    if rss < best:
                        best, choice = rss, (cand, w)
            if choice is not None and np.sqrt(best / bb) < err[p]:
                _store(p, choice[0], choice[1], np.sqrt(best / bb), layout, rects, weights, counts, err)
                changed[p] = True
        if not changed.any():
            break
        adopted |= changed
        near = binary_dilation(changed.reshape(th, tw), structure=np.ones((3, 3), bool)).ravel()
        active = mask & (counts > 0) & near
    if params.refine_positions:
        h, w = prob.sat.shape[0] - 1, prob.sat.shape[1] - 1
        for p in np.flatnonzero(adopted & (counts > 0)):
            b = obs[p]
            lay, wts, rss, moved = _refine_pixel(prob, list(layout[p]), b, h, w,
                                                 int(params.refine_passes))
            e = np.sqrt(rss / float((b ** 2).sum()))
            if moved and e < err[p]:
                _store(p, lay, wts, e, layout, rects, weights, counts, err)
    return rects, weights, counts, err


def _solve_unweighted(prob: Problem, layout, b):
    """:func:`solve_layout` with the problem's frame factors; ``b`` is already weighted."""
    return solve_layout(prob.sat, layout, prob.fw, prob.thr, b)


def _store(p, lay, wts, e, layout, rects, weights, counts, err) -> None:
    layout[p] = list(lay)
    counts[p] = len(lay)
    rects[p, :len(lay)] = lay
    weights[p, :len(lay)] = wts
    err[p] = e


def _refine_pixel(prob: Problem, lay: list, b: np.ndarray, h: int, w: int, passes: int):
    """Step 2 of :func:`reference_correct` for one pixel: (layout, weights, rss, moved)."""
    wts, rss = _solve_unweighted(prob, lay, b)
    moved_any = False
    for _ in range(passes):
        improved = False
        for k in range(len(lay)):
            if (wts[k] <= 0).all():
                continue  # an unused kernel
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                r0, r1, c0, c1 = lay[k]
                moved = (r0 + dr, r1 + dr, c0 + dc, c1 + dc)
                if moved[0] < 0 or moved[2] < 0 or moved[1] > h or moved[3] > w:
                    continue
                others = sum((wts[j] * _column(prob.sat, lay[j], prob.fw, prob.thr)
                              for j in range(len(lay)) if j != k), np.zeros_like(b))
                if _one_weight_rss(_column(prob.sat, moved, prob.fw, prob.thr), b - others) \
                        >= rss * (1.0 - IMPROVEMENT):
                    continue
                lay = lay[:k] + [moved] + lay[k + 1:]
                wts, rss = _solve_unweighted(prob, lay, b)
                improved = moved_any = True
        if not improved:
            break
    return lay, wts, rss, moved_any


def _one_weight_rss(col: np.ndarray, rest: np.ndarray) -> float:
    """Least residual of ``rest`` (N, 3) by ``col`` (N, 3) times one weight >= 0 per channel."""
    total = 0.0
    for c in range(3):
        a, e = col[:, c], rest[:, c]
        ae, aa = float(a @ e), float(a @ a)
        total += float(e @ e) - (ae * ae / aa if ae > 0 and aa > 0 else 0.0)
    return total


def random_problem(rng, *, frames=40, map_height=6, tile=(3, 4), lobes=3):
    """A random exact rectangle-transport problem for tests.

    Returns ``(lights (N, h, 2h, 3) float64, transport (th, tw, h, 2h, 3),
    observations (N, th, tw, 3) float32)`` with ``B = T L`` exactly (per channel).
    The transport is a sum of random boxes plus a floor, so it is not an even-split
    layout and residuals stay well above rounding (the split choices are distinct).
    """
    h, w = map_height, 2 * map_height
    th, tw = tile
    lights = rng.random((frames, h, w, 3)) ** 3 * 10.0
    transport = np.full((th, tw, h, w, 3), 0.01) * rng.random((th, tw, 1, 1, 3))
    for y in range(th):
        for x in range(tw):
            for _ in range(lobes):
                r0, c0 = rng.integers(0, h), rng.integers(0, w)
                r1, c1 = rng.integers(r0 + 1, h + 1), rng.integers(c0 + 1, w + 1)
                transport[y, x, r0:r1, c0:c1] += rng.random(3)
    obs = np.einsum("nhwc,yxhwc->nyxc", lights, transport).astype(np.float32)
    return lights, transport, obs
