"""Direct transcription of the kernel subdivision (paper §5.2): the slow reference.

A Python loop per pixel, the dense matrix A built from the SATs with numpy for
every candidate layout, and ``scipy.optimize.nnls`` for every candidate and
channel. Plainly correct, about 10 ms per pixel: the fast engine in
:mod:`stages.fit` must choose the same layouts and weights, and
``relume bench fit`` measures its speed against this. No validation hold-out,
no spatial correction.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize

from stages.fit.params import SPLIT_TIE
from stages.fit.subdivision import prepare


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
