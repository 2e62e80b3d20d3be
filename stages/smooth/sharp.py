"""Sharp pixels: a texel-resolution refinement where a pixel's response is sharper than a cell
(issue 10, item 7).

A mirror-like pixel sees the sky through a solid angle far smaller than a 5.6-degree cell:
its value is the radiance of one texel, and no smooth transport over cells reproduces a
cloud's edge passing through it. For those pixels alone the smooth prediction is refined:

1. **Candidates**: fitted pixels whose training residual under the smooth model
   (:func:`stages.smooth.diagnostics.pixel_error`) exceeds ``sharp_factor`` times the
   median fitted pixel's, at most the ``sharp_max_fraction`` worst (:func:`sharp_cut`,
   from a fixed sample of pixels, so every tile uses the same cut).
2. **Window**: the texel whose power ``L omega`` correlates best over the training frames
   with the pixel's value (luminance: sum of channels), found coarse to fine (the best
   cell, then the texels of the 3 x 3 cells round it); a ``w x w`` window of texels
   centred on it (rows clamped to the covered band, columns wrapping in longitude).
3. **Fit**: per channel, non-negative least squares (:mod:`stages.nnls`) of the pixel's
   weighted observations on the window's texel powers and the smooth model's own
   (clipped) prediction: ``b ~ g s + sum_t w_t (L omega)_t`` with ``g, w >= 0``, so the
   refinement can always fall back to the smooth model (``g = 1, w = 0``).
4. **Kept only if held-out error drops**: a candidate whose refinement lowers its
   training error by at least :data:`MIN_TRAINING_GAIN` has each time block (day)
   predicted by the fit on the others, in a window chosen (step 2) on the others too, so
   that a day's own frames never pick the window that predicts it; it keeps its refinement only when the sum over
   blocks and channels of those errors is below the smooth model's error on the same frames. The smooth
   model saw those frames, so the test favours it: a refinement is kept only where it
   clearly generalises.

Rendering (:func:`apply_sharp`) replaces a refined pixel's value ``s`` (the smooth
render, already clipped at 0) by ``g s + sum_t w_t (L omega)_t``: non-negative by
construction, a few texel reads per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import solid_angles
from stages.nnls import _nnls_gram
from stages.smooth._half import from_half
from stages.smooth.grid import CellGrid, check_grid_maps
from stages.smooth.model import SmoothBasis
from stages.smooth.params import SmoothParams
from stages.tables import MEMORY, TableSpace

#: Pixels sampled (evenly over the fitted ones) for the cut and for the choice of lambda.
CUT_SAMPLE = 20000
#: A candidate is cross-validated only when its refinement lowers the weighted training
#: residual energy by at least this share: a smaller gain would not beat the smooth
#: model's own training error held out, and skipping its fold solves saves most of the cost.
MIN_TRAINING_GAIN = 0.1
#: Candidates refined at once (bounds the (k, 3, N) float64 temporaries: 35 MB at 180 frames).
_CANDIDATE_CHUNK = 8192
#: LLVM fast-math flags of the smooth model's kernels: reassociation and contraction for
#: speed, but not 'nnan'/'ninf', under which comparisons with NaN or infinity are undefined.
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
#: A texel whose luminance's squared spread over a fold's training frames is below this
#: share of its spread over every frame counts as constant there (it correlates 0).
_FLAT_TEXEL = 1e-9


@dataclass(frozen=True)
class SharpPixels:
    """The refined pixels of a smooth field (or of one tile of it).

    Attributes
    ----------
    pixels : (k,) int64, flat row-major indices of the refined pixels, ascending.
    origin : (k, 2) int32, each window's first texel (row, column) on the training map.
    weights : (k, 3, window * window) float32, per channel the window texels' weights
        (applied to texel power: radiance x sr), row-major in the window; >= 0.
    gain : (k, 3) float32, per channel the weight of the smooth prediction; >= 0.
    window : int, the window's side in texels.
    """

    pixels: np.ndarray
    origin: np.ndarray
    weights: np.ndarray
    gain: np.ndarray
    window: int

    @property
    def count(self) -> int:
        """k, the number of refined pixels."""
        return int(self.pixels.shape[0])

    def nbytes(self) -> int:
        """Bytes of the arrays."""
        return int(self.pixels.nbytes + self.origin.nbytes + self.weights.nbytes + self.gain.nbytes)


def no_sharp_pixels(window: int) -> SharpPixels:
    """An empty refinement (no pixel refined)."""
    return SharpPixels(np.zeros(0, np.int64), np.zeros((0, 2), np.int32),
                       np.zeros((0, 3, window * window), np.float32), np.zeros((0, 3), np.float32),
                       int(window))


def concatenate_sharp(parts: list[SharpPixels], window: int) -> SharpPixels:
    """One refinement from disjoint parts (e.g. tiles with image indices), sorted by pixel."""
    parts = [p for p in parts if p.count]
    if not parts:
        return no_sharp_pixels(window)
    pixels = np.concatenate([p.pixels for p in parts])
    order = np.argsort(pixels, kind="stable")
    return SharpPixels(pixels[order], np.concatenate([p.origin for p in parts])[order],
                       np.concatenate([p.weights for p in parts])[order],
                       np.concatenate([p.gain for p in parts])[order], int(window))


def texel_powers(lights: np.ndarray, grid: CellGrid) -> np.ndarray:
    """Power of every texel of the grid's covered band: radiance x texel solid angle.

    Parameters
    ----------
    lights : (N, h, 2h, 3) finite float lat-long maps of the grid's size.
    grid : CellGrid

    Returns
    -------
    (N, band, 2h, 3) float32, radiance x sr (band = the covered rows).
    """
    arr = check_grid_maps(lights, grid)
    band = int(grid.row_edges[-1])
    omega = solid_angles(grid.map_height)[:band, None, None].astype(np.float32)
    return np.ascontiguousarray(arr[:, :band].astype(np.float32) * omega)


def _smooth_prediction(basis: SmoothBasis, cells: np.ndarray, coeffs: np.ndarray,
                       scale: np.ndarray) -> np.ndarray:
    """(N, k, 3) float64 ``max(0, A_c V C_c)`` of k pixels (their float16 coefficients, as rendered)."""
    c = from_half(coeffs, scale[:, None, None]).astype(np.float64)     # (k, 3, r)
    v = basis.basis.astype(np.float64)
    out = np.empty((cells.shape[0], len(scale), 3))
    for ch in range(3):
        out[:, :, ch] = (cells[:, :, ch] @ v) @ c[:, ch, :].T
    return np.maximum(out, 0.0)


def sharp_cut(error: np.ndarray, params: SmoothParams) -> float:
    """The residual above which a pixel is a candidate for refinement (step 1).

    Parameters
    ----------
    error : (k,) training residuals (:func:`stages.smooth.diagnostics.pixel_error`) of the
        lit fitted pixels the cut is taken from (e.g. a sample of them,
        :func:`stages.smooth.fit.fit_shared`).
    params : SmoothParams (``sharp_factor``, ``sharp_max_fraction``; ``sharp_window`` 0
        disables refinement).

    Returns
    -------
    float: ``sharp_factor`` x their median, or more, so that at most
    ``sharp_max_fraction`` of them lie above it (the refinement's cost is bounded);
    ``inf`` when refinement is off or ``error`` is empty.
    """
    if params.sharp_window == 0 or not len(error):
        return float("inf")
    return float(max(params.sharp_factor * np.median(error),
                     np.quantile(error, 1.0 - params.sharp_max_fraction)))


@dataclass(frozen=True)
class TrainingTexels:
    """The training lights at texel resolution, laid out for the refinement's loops:
    frames last and grouped by cross-validation block (so each block is a contiguous run).

    Attributes
    ----------
    order : (N,) int64, the frames in block order (indices into the training frames).
    starts : (n_blocks + 1,) int64, block b is ``order[starts[b]:starts[b + 1]]``.
    power : (band, 2h, 3, N) float32, texel powers (radiance x sr), frames in ``order``.
    lum : (band, 2h, N) float32, each texel's luminance (sum of channels) over the frames,
        centred and scaled to unit norm (0 for a constant texel), frames in ``order``.
    """

    order: np.ndarray
    starts: np.ndarray
    power: np.ndarray
    lum: np.ndarray


def training_texels(lights, grid: CellGrid, folds: np.ndarray,
                    space: TableSpace = MEMORY) -> TrainingTexels:
    """:class:`TrainingTexels` of the training lights, built one map at a time.

    Parameters
    ----------
    lights : (N, h, 2h, 3) finite float lat-long maps of the grid's size, or an iterable
        of N such (h, 2h, 3) maps (a stack streamed from disk: only the table is held).
    grid : CellGrid
    folds : (N,) int64 cross-validation block of each frame, 0 .. n_blocks - 1
        (:func:`stages.smooth.model.fold_labels`).
    space : TableSpace, where the two tables live (default in memory; a fit from the
        training stack keeps them on disk).
    """
    folds = np.asarray(folds, np.int64)
    n = len(folds)
    order = np.argsort(folds, kind="stable")
    starts = np.searchsorted(folds[order], np.arange(int(folds.max()) + 2)).astype(np.int64)
    slot = np.empty(n, np.int64)
    slot[order] = np.arange(n)
    band = int(grid.row_edges[-1])
    powers = (texel_powers(np.asarray(light)[None], grid)[0] for light in lights)
    power = space.frames("texel_power", powers, n, (band, grid.map_width, 3), 3, np.float32, slot)
    lum = space.rows("texel_luminance", _unit_luminance(power), (band, grid.map_width, n),
                     np.float32)
    return TrainingTexels(order, starts, power, lum)


def _unit_luminance(power: np.ndarray):
    """Each band row (2h, N) float64 of the texels' luminance over the frames, centred and
    scaled to unit norm (0 for a constant texel), from (band, 2h, 3, N) ``power``."""
    for r in range(power.shape[0]):
        row = power[r].sum(axis=1, dtype=np.float64)
        row -= row.mean(axis=1, keepdims=True)
        norm = np.sqrt((row ** 2).sum(axis=1, keepdims=True))
        yield row / np.where(norm > 0, norm, 1.0)


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _best_texels(lum, centred, row_lo, row_hi, col_lo, col_n, skip_lo, skip_hi, out):
    """out[p] = (row, col) of the texel in rows [row_lo, row_hi) x columns col_lo + [0, col_n)
    (wrapping) whose luminance ``lum`` (band, W, N) best correlates with ``centred[p]`` over
    the frames outside [skip_lo, skip_hi) (``centred`` is centred there and 0 on the skipped
    frames); of equal ones the first in row-major order (no sentinel: the first candidate
    starts). A texel constant over those frames correlates 0."""
    width, n = lum.shape[1], lum.shape[2]
    n_train = n - (skip_hi - skip_lo)
    for p in numba.prange(out.shape[0]):
        best = 0.0
        found = False
        for r in range(row_lo[p], row_hi[p]):
            for j in range(col_n[p]):
                c = (col_lo[p] + j) % width
                cross, total, square = 0.0, 0.0, 0.0
                for i in range(n):
                    x = np.float64(lum[r, c, i])
                    cross += x * centred[p, i]
                    total += x
                    square += x * x
                spread = square
                for i in range(skip_lo, skip_hi):
                    x = np.float64(lum[r, c, i])
                    total -= x
                    spread -= x * x
                spread -= total * total / n_train
                score = cross / np.sqrt(spread) if spread > _FLAT_TEXEL * square else 0.0
                if not found or score > best:
                    found = True
                    best = score
                    out[p, 0] = r
                    out[p, 1] = c


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _best_texels_by_block(lum, pix, starts, row_lo, row_hi, col_lo, col_n, same_cell, out, out_fold):
    """:func:`_best_texels` for every frame set at once, from per-block sums: out[p] over all
    frames, and out_fold[p, b] over the frames outside block b where ``same_cell[p, b]``
    (the fold's search area is the all-frames one; others are left as they are).

    ``pix`` (k, N) is each pixel's luminance (not centred); the correlation over a frame
    set S is ``(A - P T / n) / sqrt(Q - T^2 / n)`` (up to the pixel's own positive norm,
    which does not change the argmax) from sums over S of ``lum * pix`` (A), ``pix`` (P),
    ``lum`` (T) and ``lum^2`` (Q), each the total less the held block's."""
    width, n = lum.shape[1], lum.shape[2]
    n_blocks = starts.shape[0] - 1
    for p in numba.prange(out.shape[0]):
        pb = np.zeros(n_blocks)
        ab = np.empty(n_blocks)
        tb = np.empty(n_blocks)
        qb = np.empty(n_blocks)
        best = np.zeros(n_blocks + 1)
        found = np.zeros(n_blocks + 1, np.bool_)
        for b in range(n_blocks):
            for i in range(starts[b], starts[b + 1]):
                pb[b] += pix[p, i]
        p_tot = pb.sum()
        for r in range(row_lo[p], row_hi[p]):
            for j in range(col_n[p]):
                c = (col_lo[p] + j) % width
                for b in range(n_blocks):
                    a, t, q = 0.0, 0.0, 0.0
                    for i in range(starts[b], starts[b + 1]):
                        x = np.float64(lum[r, c, i])
                        a += x * pix[p, i]
                        t += x
                        q += x * x
                    ab[b], tb[b], qb[b] = a, t, q
                a_tot, t_tot, q_tot = ab.sum(), tb.sum(), qb.sum()
                for b in range(-1, n_blocks):
                    if b >= 0 and not same_cell[p, b]:
                        continue
                    m = n if b < 0 else n - (starts[b + 1] - starts[b])
                    a_s = a_tot if b < 0 else a_tot - ab[b]
                    t_s = t_tot if b < 0 else t_tot - tb[b]
                    q_s = q_tot if b < 0 else q_tot - qb[b]
                    p_s = p_tot if b < 0 else p_tot - pb[b]
                    spread = q_s - t_s * t_s / m
                    score = ((a_s - p_s * t_s / m) / np.sqrt(spread)
                             if spread > _FLAT_TEXEL * q_tot else 0.0)
                    k = b + 1
                    if not found[k] or score > best[k]:
                        found[k] = True
                        best[k] = score
                        if b < 0:
                            out[p, 0], out[p, 1] = r, c
                        else:
                            out_fold[p, b, 0], out_fold[p, b, 1] = r, c


@numba.njit(cache=True, fastmath=FASTMATH)
def _window_rows(power, f, row0, col0, window, c, X):
    """X[k, i] = f[i] x the power in channel c of window texel k (row-major from (row0, col0),
    columns wrapping) in frame i, for the window's window * window texels."""
    width = power.shape[1]
    k = 0
    for a in range(window):
        for b in range(window):
            row, col = row0 + a, (col0 + b) % width
            for i in range(X.shape[1]):
                X[k, i] = f[i] * power[row, col, c, i]
            k += 1


@numba.njit(cache=True, fastmath=FASTMATH)
def _training_gram(X, y, skip_lo, skip_hi, G, h):
    """G = X X' and h = X y over the frames (columns) outside [skip_lo, skip_hi); returns
    y . y over them."""
    m, n = X.shape
    for j in range(m):
        for k in range(j + 1):
            acc = 0.0
            for i in range(n):
                if i < skip_lo or i >= skip_hi:
                    acc += X[j, i] * X[k, i]
            G[j, k] = acc
            G[k, j] = acc
        acc = 0.0
        for i in range(n):
            if i < skip_lo or i >= skip_hi:
                acc += X[j, i] * y[i]
        h[j] = acc
    bb = 0.0
    for i in range(n):
        if i < skip_lo or i >= skip_hi:
            bb += y[i] * y[i]
    return bb


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _fit_windows(power, smooth, obs, f, starts, origin, fold_origin, window, min_gain, members,
                 group_starts, weights, cv_sharp, cv_smooth, residual):
    """Per pixel p and channel c: NNLS of ``f b`` on ``f [window texels, smooth]`` with the
    window at ``origin[p]`` (weights[p, c]); residual[p] = the unweighted training
    ``||prediction - b||^2`` of that fit. When it lowers the weighted training error (all
    channels) by at least the share ``min_gain``, the held-out errors summed over blocks and
    channels of the fits on the other blocks, each in its own window ``fold_origin[p, block]``
    chosen without the block (cv_sharp[p]), and of the smooth prediction (cv_smooth[p]: its
    weighted training error, every frame being held out once); else both stay 0 (not worth
    a cross-validation; not kept, as 0 < 0 is false). The folds stop once cv_sharp[p]
    reaches cv_smooth[p] (it is not kept then either: cv_sharp[p] is a partial sum). Frames
    are last in every array and grouped by block (``starts``).

    Pixels come in groups sharing a window (``members[group_starts[q]:group_starts[q + 1]]``,
    one origin each): the window texels' rows and their per-block Grams are computed once
    per group (issue 22: 115,855 sharp pixels used 17,072 windows); a pixel adds only its
    smooth prediction's row. A fold in the pixel's own window subtracts the held block's
    Gram terms from the totals (a fold in another window builds its Gram from its frames)."""
    n = obs.shape[2]
    width = power.shape[1]
    m = window * window + 1
    t = m - 1                                              # window texels; row t: the smooth
    n_blocks = starts.shape[0] - 1
    for q in numba.prange(group_starts.shape[0] - 1):
        first = members[group_starts[q]]
        X = np.empty((3, m, n))
        Xf = np.empty((m, n))
        y = np.empty((3, n))
        Gb = np.empty((3, n_blocks, m, m))
        hb = np.empty((3, n_blocks, m))
        bbb = np.empty((3, n_blocks))
        Gc = np.empty((3, m, m))
        hc = np.empty((3, m))
        bbc = np.empty(3)
        G = np.empty((m, m))
        h = np.empty(m)
        x = np.empty(m)
        d = np.empty(m)
        passive = np.empty(m, np.bool_)
        idx = np.empty(m, np.int64)
        L = np.empty((m, m))
        scratch = np.empty(m)
        blocked = np.empty(m, np.bool_)
        for c in range(3):                                 # the group's texel rows and Grams
            _window_rows(power, f, origin[first, 0], origin[first, 1], window, c, X[c])
            for g in range(n_blocks):
                i0, i1 = starts[g], starts[g + 1]
                for j in range(t):
                    for k in range(j + 1):
                        acc = 0.0
                        for i in range(i0, i1):
                            acc += X[c, j, i] * X[c, k, i]
                        Gb[c, g, j, k] = acc
                        Gb[c, g, k, j] = acc
        for member in range(group_starts[q], group_starts[q + 1]):
            p = members[member]
            rss_sharp = 0.0
            rss_smooth = 0.0
            for c in range(3):                             # the fit on every frame
                for i in range(n):
                    X[c, t, i] = f[i] * smooth[p, c, i]
                    y[c, i] = f[i] * obs[p, c, i]
                    rss_smooth += (X[c, t, i] - y[c, i]) ** 2
                Gc[c] = 0.0
                hc[c] = 0.0
                bbc[c] = 0.0
                for g in range(n_blocks):                  # this pixel's terms of each block
                    i0, i1 = starts[g], starts[g + 1]
                    for j in range(m):
                        a_s, a_y = 0.0, 0.0
                        for i in range(i0, i1):
                            a_s += X[c, j, i] * X[c, t, i]
                            a_y += X[c, j, i] * y[c, i]
                        Gb[c, g, t, j] = a_s
                        Gb[c, g, j, t] = a_s
                        hb[c, g, j] = a_y
                    acc = 0.0
                    for i in range(i0, i1):
                        acc += y[c, i] * y[c, i]
                    bbb[c, g] = acc
                    Gc[c] += Gb[c, g]
                    hc[c] += hb[c, g]
                    bbc[c] += bbb[c, g]
                G[:, :] = Gc[c]
                x[:] = 0.0
                x[t] = 1.0                                 # warm start: the smooth prediction
                rss_sharp += _nnls_gram(G, hc[c], bbc[c], m, x, d, passive, idx, L, scratch, blocked)
                for j in range(m):
                    weights[p, c, j] = x[j]
                for i in range(n):
                    acc = x[t] * smooth[p, c, i] - obs[p, c, i]
                    k = 0
                    for a in range(window):
                        for b in range(window):
                            acc += x[k] * power[origin[p, 0] + a, (origin[p, 1] + b) % width, c, i]
                            k += 1
                    residual[p] += acc * acc
            if rss_sharp > (1.0 - min_gain) * rss_smooth:
                continue
            cv_smooth[p] = rss_smooth
            done = False
            for c in range(3):                             # the fits without each block
                for held in range(n_blocks):
                    i0, i1 = starts[held], starts[held + 1]
                    if fold_origin[p, held, 0] == origin[p, 0] and fold_origin[p, held, 1] == origin[p, 1]:
                        for j in range(m):                 # the same window: totals less the block
                            h[j] = hc[c, j] - hb[c, held, j]
                            for k in range(m):
                                G[j, k] = Gc[c, j, k] - Gb[c, held, j, k]
                        bb = bbc[c] - bbb[c, held]
                        x[:] = weights[p, c]               # warm start: the fit on every frame
                        _nnls_gram(G, h, bb, m, x, d, passive, idx, L, scratch, blocked)
                        rows = X[c]
                    else:
                        _window_rows(power, f, fold_origin[p, held, 0], fold_origin[p, held, 1],
                                     window, c, Xf)
                        Xf[t] = X[c, t]
                        bb = _training_gram(Xf, y[c], i0, i1, G, h)
                        x[:] = 0.0
                        x[t] = 1.0
                        _nnls_gram(G, h, bb, m, x, d, passive, idx, L, scratch, blocked)
                        rows = Xf
                    for i in range(i0, i1):
                        acc = 0.0
                        for j in range(m):
                            acc += rows[j, i] * x[j]
                        cv_sharp[p] += (acc - y[c, i]) ** 2
                    if cv_sharp[p] >= cv_smooth[p]:        # cannot be kept: no more folds
                        done = True
                        break
                if done:
                    break


def _window_groups(origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(members, group_starts): the pixels ordered by window origin (k,) int64 and where each
    window's run starts (n_windows + 1,) int64, for :func:`_fit_windows`."""
    members = np.lexsort((origin[:, 1], origin[:, 0])).astype(np.int64)
    sorted_origin = origin[members]
    new = np.ones(len(members), bool)
    new[1:] = (sorted_origin[1:] != sorted_origin[:-1]).any(axis=1)
    return members, np.append(np.flatnonzero(new), len(members)).astype(np.int64)


def _training_frames(starts: np.ndarray, held: int) -> np.ndarray:
    """(N,) bool, the frames outside block ``held`` (every frame for held = -1)."""
    train = np.ones(int(starts[-1]), bool)
    if held >= 0:
        train[starts[held]:starts[held + 1]] = False
    return train


def _centred_unit(values: np.ndarray, train: np.ndarray) -> np.ndarray:
    """Columns (axis 0 = frames) centred and scaled to unit norm over the ``train`` frames,
    0 on the others (a column constant there stays 0)."""
    out = np.where(train[:, None], values - values[train].mean(axis=0), 0.0)
    norm = np.sqrt((out ** 2).sum(axis=0))
    out /= np.where(norm > 0, norm, 1.0)
    return out


def _best_cells(grid: CellGrid, cells: np.ndarray, pix: np.ndarray, starts: np.ndarray
                ) -> np.ndarray:
    """(k, n_blocks + 1) int64 each pixel's best-correlated cell over every frame (column 0)
    and over the frames outside each block (column b + 1), from per-block products: one
    pass over the frames in all (``pix`` (k, N) luminance, frames in block order)."""
    lum = cells.sum(axis=2)                                                  # (N, n_cells)
    n = lum.shape[0]
    blocks = [slice(int(starts[b]), int(starts[b + 1])) for b in range(len(starts) - 1)]
    a_tot, p_tot = pix @ lum, pix.sum(axis=1)                                # (k, n_cells), (k,)
    t_tot, q_tot = lum.sum(axis=0), (lum ** 2).sum(axis=0)
    out = np.empty((pix.shape[0], len(blocks) + 1), np.int64)
    for k, held in enumerate([None, *blocks]):  # each block's product once: one pass in all
        if held is None:
            a, p, t, q, m = a_tot, p_tot, t_tot, q_tot, n
        else:
            a = a_tot - pix[:, held] @ lum[held]
            p = p_tot - pix[:, held].sum(axis=1)
            t, q = t_tot - lum[held].sum(axis=0), q_tot - (lum[held] ** 2).sum(axis=0)
            m = n - (held.stop - held.start)
        spread = q - t * t / m
        flat = ~(spread > _FLAT_TEXEL * np.maximum(q_tot, np.finfo(float).tiny))
        score = (a - np.outer(p, t) / m) / np.sqrt(np.where(flat, 1.0, spread))
        score[:, flat] = 0.0
        out[:, k] = score.argmax(axis=1)
    return out


def _search_area(grid: CellGrid, best_cell: np.ndarray, width: int):
    """Rows [lo, hi) and columns lo + [0, n) (wrapping) of the 3 x 3 cells round each best cell."""
    rows, cols = best_cell // grid.cols, best_cell % grid.cols
    re, ce = np.asarray(grid.row_edges), np.asarray(grid.col_edges)
    row_lo = re[np.maximum(rows - 1, 0)]
    row_hi = re[np.minimum(rows + 2, grid.rows)]
    col_lo = ce[(cols - 1) % grid.cols]
    col_n = np.where(grid.cols >= 3, (ce[(cols + 2) % grid.cols] - col_lo) % width, width)
    col_n = np.where(col_n == 0, width, col_n)
    return tuple(np.ascontiguousarray(a, np.int64) for a in (row_lo, row_hi, col_lo, col_n))


def _origins(best: np.ndarray, window: int, band: int, width: int) -> np.ndarray:
    """First texel (row, column) of the windows centred on ``best`` texels (..., 2)."""
    origin = np.empty_like(best)
    origin[..., 0] = np.clip(best[..., 0] - window // 2, 0, band - window)
    origin[..., 1] = (best[..., 1] - window // 2) % width
    return origin.astype(np.int32)


def _windows(grid: CellGrid, cells: np.ndarray, tables: TrainingTexels, obs: np.ndarray,
             window: int) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's window (step 2), chosen on every frame and, for its leave-one-block-out
    check, on the frames outside each block alone; ``cells`` (N, n_cells, 3) and ``obs``
    (k, 3, N) with frames in ``tables.order``.

    Returns
    -------
    origin : (k, 2) int32 first texel (row, column) of the window chosen on every frame.
    fold_origin : (k, n_blocks, 2) int32 the same chosen without block b.

    Every frame set's sums come from one pass over the frames split by block
    (:func:`_best_cells`, :func:`_best_texels_by_block`); a fold whose best cell differs
    from the all-frames one has its texels searched again round its own cell.
    """
    band, width = tables.lum.shape[:2]
    starts = tables.starts
    n_blocks = len(starts) - 1
    pix = np.ascontiguousarray(obs.sum(axis=1))                              # (k, N)
    cell_of = _best_cells(grid, cells, pix, starts)                          # (k, B + 1)
    same = np.ascontiguousarray(cell_of[:, 1:] == cell_of[:, :1])
    best = np.zeros((len(pix), 2), np.int64)
    fold_best = np.zeros((len(pix), n_blocks, 2), np.int64)
    _best_texels_by_block(tables.lum, pix, starts, *_search_area(grid, cell_of[:, 0], width), same,
                          best, fold_best)
    for b in range(n_blocks):  # folds whose best cell moved: their own search area
        moved = np.flatnonzero(~same[:, b])
        if not len(moved):
            continue
        train = _training_frames(starts, b)
        centred = _centred_unit(pix[moved].T, train)
        found = np.zeros((len(moved), 2), np.int64)
        _best_texels(tables.lum, np.ascontiguousarray(centred.T),
                     *_search_area(grid, cell_of[moved, b + 1], width),
                     int(starts[b]), int(starts[b + 1]), found)
        fold_best[moved, b] = found
    return _origins(best, window, band, width), np.ascontiguousarray(_origins(fold_best, window, band, width))


def refine_sharp(basis: SmoothBasis, cells: np.ndarray, tables: TrainingTexels,
                 images: np.ndarray, coeffs: np.ndarray, scale: np.ndarray, error: np.ndarray,
                 params: SmoothParams) -> tuple[SharpPixels, np.ndarray]:
    """Refine the pixels of a tile whose response is sharper than a cell (steps 2-4).

    Parameters
    ----------
    basis : SmoothBasis, with ``sharp_cut`` set (:func:`sharp_cut`).
    cells : (N, n_cells, 3) float64 cell integrals of the training lights.
    tables : TrainingTexels of the training lights (:func:`training_texels`).
    images : (N, h, w, 3) float, the tile's training observations.
    coeffs, scale : (h*w, 3, r) float16 and (h*w,) float32, the tile's smooth coefficients.
    error : (h, w) float, the tile's training residual (masked pixels 0).
    params : SmoothParams (``sharp_window``).

    Returns
    -------
    sharp : SharpPixels of the kept pixels, indices local to the tile (row-major).
    error : (k,) float64 their training residual after refinement (as ``error``).
    """
    window = min(int(params.sharp_window), int(tables.power.shape[0]))
    obs_all = check_array("images", images, ndim=4, last=3, finite=True)
    n, h, w, _ = obs_all.shape
    if tables.order.shape != (n,) or cells.shape[0] != n:
        raise InputError(f"tables/cells: expected {n} frames, got {tables.order.shape[0]} and "
                         f"{cells.shape[0]}")
    if window < 1:
        return no_sharp_pixels(max(window, 0)), np.zeros(0)
    cand = np.flatnonzero(np.asarray(error).ravel() > basis.sharp_cut)
    if not len(cand):
        return no_sharp_pixels(window), np.zeros(0)
    parts = [_refine_chunk(basis, cells, tables, obs_all.reshape(n, h * w, 3), coeffs, scale,
                           cand[k0:k0 + _CANDIDATE_CHUNK], window)
             for k0 in range(0, len(cand), _CANDIDATE_CHUNK)]
    return (concatenate_sharp([p[0] for p in parts], window),
            np.concatenate([p[1] for p in parts]))


def _refine_chunk(basis, cells, tables, obs_all, coeffs, scale, cand, window):
    """:func:`refine_sharp` of the candidate pixels ``cand`` (flat indices of ``obs_all``,
    (N, P, 3)): their SharpPixels (kept ones) and refined training residual."""
    order = tables.order
    obs = np.ascontiguousarray(obs_all[:, cand][order].transpose(1, 2, 0), dtype=np.float64)  # (k, 3, N)
    smooth = np.ascontiguousarray(
        _smooth_prediction(basis, cells, coeffs[cand], scale[cand])[order].transpose(1, 2, 0))
    origin, fold_origin = _windows(basis.grid, cells[order], tables, obs, window)
    m = window * window + 1
    weights = np.zeros((len(cand), 3, m))
    cv_sharp = np.zeros(len(cand))
    cv_smooth = np.zeros(len(cand))
    residual = np.zeros(len(cand))
    f = np.ascontiguousarray(np.asarray(basis.frame_weights, np.float64)[order])
    _fit_windows(tables.power, smooth, obs, f, tables.starts, origin, fold_origin, window,
                 MIN_TRAINING_GAIN, *_window_groups(origin), weights, cv_sharp, cv_smooth, residual)
    keep = cv_sharp < cv_smooth
    sharp = SharpPixels(cand[keep].astype(np.int64), origin[keep],
                        weights[keep, :, :-1].astype(np.float32),
                        weights[keep, :, -1].astype(np.float32), window)
    reference = (obs[keep] ** 2).sum(axis=(1, 2))
    return sharp, np.sqrt(residual[keep] / np.maximum(reference, np.finfo(float).tiny))


@numba.njit(cache=True, fastmath=FASTMATH, inline="always")
def refine_pixel(q, p, fr, origin, weights, gain, window, texels, out):
    """out[fr, p] = gain[q] * out[fr, p] + sum of window weights x texels[fr] for refined
    pixel q (image pixel p): one pixel of :func:`apply_sharp`, also inlined in the smooth
    render's one-pass kernel (:mod:`stages.smooth.render`). Unchecked indices."""
    width = texels.shape[2]
    acc0 = gain[q, 0] * out[fr, p, 0]
    acc1 = gain[q, 1] * out[fr, p, 1]
    acc2 = gain[q, 2] * out[fr, p, 2]
    k = 0
    for a in range(window):
        row = origin[q, 0] + a
        col = origin[q, 1]
        for _ in range(window):
            acc0 += weights[q, 0, k] * texels[fr, row, col, 0]
            acc1 += weights[q, 1, k] * texels[fr, row, col, 1]
            acc2 += weights[q, 2, k] * texels[fr, row, col, 2]
            k += 1
            col += 1
            if col == width:  # wrap in longitude (no integer division in the loop)
                col = 0
    out[fr, p, 0] = acc0
    out[fr, p, 1] = acc1
    out[fr, p, 2] = acc2


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _apply(pixels, origin, weights, gain, window, texels, out, threads):
    if out.shape[0] >= threads:
        # whole frames per thread: one parallel launch, each frame's texels in cache
        # (issue 22: half the time of a launch per frame for 32 frames on a busy machine)
        for fr in numba.prange(out.shape[0]):
            for q in range(pixels.shape[0]):
                refine_pixel(q, pixels[q], fr, origin, weights, gain, window, texels, out)
    else:
        for fr in range(out.shape[0]):  # frame by frame: the frame's texels stay in cache
            for q in numba.prange(pixels.shape[0]):
                refine_pixel(q, pixels[q], fr, origin, weights, gain, window, texels, out)


def check_sharp(sharp: SharpPixels, n_pixels: int, band: int, width: int) -> None:
    """Check that a refinement fits a render of ``n_pixels`` pixels and texel maps of
    ``band`` rows x ``width`` columns (the render's kernel reads without bounds checks).

    Raises
    ------
    InputError
        Naming the first array of the wrong type or shape, or the first index outside
        the render or a window outside the map.
    """
    if not isinstance(sharp, SharpPixels):
        raise InputError(f"sharp: expected SharpPixels, got {type(sharp).__name__}")
    k, w = sharp.count, sharp.window
    expected = {"pixels": ((k,), np.int64), "origin": ((k, 2), np.int32),
                "weights": ((k, 3, w * w), np.float32), "gain": ((k, 3), np.float32)}
    for name, (shape, dtype) in expected.items():
        arr = getattr(sharp, name)
        if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
            raise InputError(f"sharp.{name}: expected {shape} {np.dtype(dtype)}, got "
                             f"{getattr(arr, 'shape', type(arr).__name__)} {getattr(arr, 'dtype', '')}")
    if isinstance(w, bool) or not isinstance(w, int) or not 1 <= w <= min(band, width):
        raise InputError(f"sharp.window: expected an integer in [1, {min(band, width)}] "
                         f"(texel maps {band} x {width}), got {w!r}")
    if not k:
        return
    _check_range("sharp.pixels", sharp.pixels, n_pixels, f"the render's {n_pixels} pixels")
    _check_range("sharp.origin rows", sharp.origin[:, 0], band - w + 1,
                 f"windows of {w} rows inside the {band} texel rows")
    _check_range("sharp.origin columns", sharp.origin[:, 1], width, f"the {width} texel columns")


def _check_range(name: str, values: np.ndarray, stop: int, what: str) -> None:
    """Raise InputError unless every value lies in [0, stop)."""
    bad = np.flatnonzero((values < 0) | (values >= stop))
    if len(bad):
        raise InputError(f"{name}: {len(bad)} outside [0, {stop}) ({what}); first: entry "
                         f"{bad[0]} = {values[bad[0]]}")


def apply_sharp(sharp: SharpPixels, texels: np.ndarray, out: np.ndarray) -> None:
    """Refine a smooth render in place (step 4's render).

    Parameters
    ----------
    sharp : SharpPixels with image indices (checked by :func:`check_sharp`).
    texels : (F, band, 2h, 3) float32 texel powers of the F lights (:func:`texel_powers`),
        any strides (e.g. a transposed view of :attr:`TrainingTexels.power`: not copied).
    out : (F, P, 3) float32, the smooth render of the F lights (clipped at 0), P pixels;
        each refined pixel becomes ``gain * out + sum weights * texels`` (>= 0).

    Raises
    ------
    InputError
        On arrays of the wrong shape or type, or pixels or windows outside ``out`` or
        ``texels``.
    """
    if not isinstance(out, np.ndarray) or out.ndim != 3 or out.shape[2] != 3 or out.dtype != np.float32:
        raise InputError(f"out: expected an (F, P, 3) float32 array, got "
                         f"{getattr(out, 'shape', type(out).__name__)} {getattr(out, 'dtype', '')}")
    texels = check_array("texels", texels, ndim=4, last=3)
    if texels.dtype != np.float32:
        texels = texels.astype(np.float32)
    if texels.shape[0] != out.shape[0]:
        raise InputError(f"texels: expected {out.shape[0]} frames to match out, got shape {texels.shape}")
    check_sharp(sharp, out.shape[1], texels.shape[1], texels.shape[2])
    if not sharp.count:
        return
    _apply(sharp.pixels, sharp.origin, sharp.weights, sharp.gain, sharp.window, texels, out,
           numba.get_num_threads())
