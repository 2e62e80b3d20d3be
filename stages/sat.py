"""Summed-area tables of lat-long maps, accumulated in float64 (paper §3, §7).

A float32 SAT of a map holding a 1e5 sun loses small rectangles far from the
origin to cancellation, so every table here is float64.

Rectangles are integer pixel bounds ``(row0, row1, col0, col1)``, half-open:
rows ``row0 <= r < row1``, columns ``col0 <= c < col1``.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.errors import InputError, check_array


def summed_area_table(maps: np.ndarray) -> np.ndarray:
    """Summed-area table of one map or a stack, with a zero first row and column.

    Parameters
    ----------
    maps : (H, W, C) or (N, H, W, C) array, linear radiance (any float dtype).

    Returns
    -------
    (H+1, W+1, C) or (N, H+1, W+1, C) float64 with
    ``sat[..., r, c, :] = maps[..., :r, :c, :].sum()``.
    """
    arr = check_array("maps", maps)
    if arr.ndim not in (3, 4):
        raise InputError(f"maps: expected (H, W, C) or (N, H, W, C), got shape {arr.shape}")
    lead = arr.shape[:-3]
    h, w, c = arr.shape[-3:]
    sat = np.zeros(lead + (h + 1, w + 1, c), dtype=np.float64)
    np.cumsum(arr, axis=-3, dtype=np.float64, out=sat[..., 1:, 1:, :])
    np.cumsum(sat[..., 1:, 1:, :], axis=-2, out=sat[..., 1:, 1:, :])
    return sat


def corner_major_sat(maps: np.ndarray) -> np.ndarray:
    """Summed-area tables of a stack of maps, laid out so that one corner's ``(N, C)``
    values are contiguous (the layout of the fit, paper §5.2).

    Parameters
    ----------
    maps : (N, H, W, C) array, linear radiance (any float dtype).

    Returns
    -------
    (H+1, W+1, N, C) float64, C-contiguous, with
    ``out[r, c, i, :] = maps[i, :r, :c, :].sum()``. A rectangle's column of the fit
    matrix (its sum under every map) is then four contiguous reads. Built in one
    pass over the maps on all threads: no (N, H+1, W+1, C) intermediate.
    """
    arr = check_array("maps", maps, ndim=4)
    out = np.empty((arr.shape[1] + 1, arr.shape[2] + 1) + (arr.shape[0], arr.shape[3]))
    _corner_major_sat(arr, out)
    return out


@numba.njit(parallel=True, cache=True)
def _corner_major_sat(maps, out):
    n, h, w, nc = maps.shape
    out[0] = 0.0
    for r in numba.prange(h):          # row prefix sums, row by row
        row = out[r + 1]
        row[0] = 0.0
        for i in range(n):
            for c in range(nc):
                acc = 0.0
                for x in range(w):
                    acc += maps[i, r, x, c]
                    row[x + 1, i, c] = acc
    flat = out.reshape(h + 1, -1)
    m = flat.shape[1]
    chunk = 4096
    for b in numba.prange((m + chunk - 1) // chunk):   # then down the columns
        lo = b * chunk
        hi = min(lo + chunk, m)
        for r in range(1, h):
            for j in range(lo, hi):
                flat[r + 1, j] += flat[r, j]


def rect_sums(sat: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Sums of a map (or stack) over rectangles, in O(1) per rectangle.

    Parameters
    ----------
    sat : (H+1, W+1, C) or (N, H+1, W+1, C) float64 summed-area table.
    rects : (M, 4) integer array of ``(row0, row1, col0, col1)``, half-open.

    Returns
    -------
    (M, C) or (N, M, C) float64.
    """
    sat = check_array("sat", sat)
    rects = check_array("rects", rects, ndim=2, last=4)
    if sat.ndim not in (3, 4):
        raise InputError(f"sat: expected (H+1, W+1, C) or (N, H+1, W+1, C), got {sat.shape}")
    hp1, wp1 = sat.shape[-3], sat.shape[-2]
    r0, r1, c0, c1 = (rects[:, i].astype(np.intp) for i in range(4))
    if rects.size and (r0.min() < 0 or c0.min() < 0 or r1.max() > hp1 - 1 or c1.max() > wp1 - 1
                       or (r1 < r0).any() or (c1 < c0).any()):
        raise InputError(
            f"rects: bounds must satisfy 0 <= row0 <= row1 <= {hp1 - 1} and "
            f"0 <= col0 <= col1 <= {wp1 - 1}"
        )
    return (sat[..., r1, c1, :] - sat[..., r0, c1, :]
            - sat[..., r1, c0, :] + sat[..., r0, c0, :])
