"""A prior across pixels: pixels whose training responses agree share their evidence (issue 21, item 1).

Per tile, after every pixel's coefficients ``C_pc`` (channel c, r components, in the
basis' light metric: Euclidean distance is the relit difference under training-like
light) are computed, each channel's response is split into its size ``n_pc = ||C_pc||``
(the pixel's albedo, kept as it is: texture is never blurred) and its shape
``y_pc = C_pc / n_pc``; the shapes are then the minimiser of

    sum_p ||z_p - y_p||^2 + strength sum_{p, q in its 5x5 window} w_pq ||z_p - z_q||^2 / 2,

``w_pq = exp(-||y_p - y_q||^2 / (KAPPA 2 nu^2))`` (all channels' shapes together), with
``nu^2`` the noise of a shape measured in the window itself: half the median over its
pixels of the squared distance to their most similar neighbour (two pixels of one
surface differ by their noise alone; where most pixels have an identical neighbour, as in
noiseless data, only identical pixels are joined). Pixels of another response (an edge,
a shadow boundary, another material) get weights near zero, so edges are kept; pixels of
one surface average their training noise away. The minimiser solves the sparse
symmetric positive definite system ``(I + strength L_w) Z = Y`` (L_w the weighted graph
Laplacian of the fitted pixels), one column per channel and component, by a banded
Cholesky factorisation (in raster order the band is ``2 w + 2`` wide); the new
coefficients are ``n_pc z_pc``. Masked pixels take no part. The solve runs in blocks of
:data:`BLOCK_ROWS` x :data:`BLOCK_COLS`, each in a window grown by :data:`NEIGHBOUR_HALO`
and cropped back; a field's tiles see their neighbours the same way, through the model's
halo (:meth:`stages.smooth.transport.SmoothTransport.halo`).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from stages.errors import InputError, check_array
from stages.smooth._half import from_half, to_half

#: Half the window's side: 5x5 neighbourhoods.
RADIUS = 2
#: Pixels fitted round each tile when the prior is on (the tile's edge sees two windows out).
NEIGHBOUR_HALO = 2 * RADIUS
#: Blocks a large image is solved in (each with its halo): tall and narrow, since the
#: banded solve costs about (window width)^2 per pixel of a window.
BLOCK_ROWS, BLOCK_COLS = 128, 16
#: Pixels of one surface (squared shape distance about ``2 nu^2``) weigh ``exp(-1 / KAPPA)``.
KAPPA = 2.0
#: Offsets (dy, dx) of one half of the window: each pair of pixels is met once.
_OFFSETS = tuple((dy, dx) for dy in range(0, RADIUS + 1) for dx in range(-RADIUS, RADIUS + 1)
                 if (dy, dx) > (0, 0))


def _shifted(a: np.ndarray, dy: int, dx: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices (of p, of q = p + (dy, dx)) over the pixels whose neighbour lies in the array."""
    h, w = a.shape[:2]
    rows_p, rows_q = slice(0, h - dy), slice(dy, h)
    cols_p = slice(max(0, -dx), w - max(0, dx))
    cols_q = slice(max(0, dx), w + min(0, dx))
    return (rows_p, cols_p), (rows_q, cols_q)


def neighbour_weights(shapes: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """Weights ``w_pq`` of every pixel with its neighbours at :data:`_OFFSETS`.

    Parameters
    ----------
    shapes : (h, w, k) float, each pixel's normalised response (all channels together).
    fitted : (h, w) bool, pixels that take part.

    Returns
    -------
    (len(_OFFSETS), h, w) float64, ``weights[o, y, x]`` between (y, x) and (y, x) + offset o;
    0 where either pixel is not fitted or the neighbour lies outside.
    """
    h, w, _ = shapes.shape
    d2 = np.full((len(_OFFSETS), h, w), np.inf)
    for o, (dy, dx) in enumerate(_OFFSETS):
        sp, sq = _shifted(shapes, dy, dx)
        both = fitted[sp] & fitted[sq]
        dist = ((shapes[sp] - shapes[sq]) ** 2).sum(axis=-1)
        d2[o][sp] = np.where(both, dist, np.inf)
    # each pixel's most similar neighbour over the whole window (both halves of it)
    nearest = d2.min(axis=0)
    for o, (dy, dx) in enumerate(_OFFSETS):
        sp, sq = _shifted(shapes, dy, dx)
        nearest[sq] = np.minimum(nearest[sq], d2[o][sp])
    finite = nearest[np.isfinite(nearest)]
    if finite.size == 0:
        return np.zeros_like(d2)
    two_nu2 = float(np.median(finite))
    if not two_nu2 > 0:                         # noiseless: alike means identical
        return np.where(d2 == 0, 1.0, 0.0)
    return np.exp(-d2 / (KAPPA * two_nu2))


def solve_shapes(shapes: np.ndarray, weights: np.ndarray, strength: float) -> np.ndarray:
    """The minimiser Z of ``||Z - Y||^2 + strength sum w_pq ||z_p - z_q||^2`` (each pair once in
    ``weights``): ``(I + strength L_w) Z = Y``, whose matrix in raster order is banded (a 5x5
    window reaches ``2 w + 2`` pixels on), by a banded Cholesky factorisation
    (:func:`scipy.linalg.solveh_banded`, in float32: the matrix is diagonally dominant,
    its condition number at most ``1 + 4 strength 24``), every column at once.

    Parameters
    ----------
    shapes : (h, w, m) float64, Y.
    weights : (len(_OFFSETS), h, w) float64 from :func:`neighbour_weights`.
    strength : float >= 0.

    Returns
    -------
    (h, w, m) float64.
    """
    h, w, m = shapes.shape
    n = h * w
    band = np.zeros((RADIUS * w + RADIUS + 1, n), np.float32)
    degree = np.zeros((h, w))
    for o, (dy, dx) in enumerate(_OFFSETS):
        sp, sq = _shifted(degree, dy, dx)
        wo = weights[o][sp]
        degree[sp] += wo
        degree[sq] += wo
        band[dy * w + dx] = -strength * weights[o].ravel()     # a[p + dy w + dx, p], p = y w + x
    band[0] = 1.0 + strength * degree.ravel()
    z = scipy.linalg.solveh_banded(band, shapes.reshape(n, m).astype(np.float32), lower=True,
                                   check_finite=False)
    return z.reshape(h, w, m).astype(np.float64)


def share_evidence(coeffs: np.ndarray, scale: np.ndarray, shape: tuple[int, int],
                   strength: float) -> tuple[np.ndarray, np.ndarray]:
    """A tile's coefficients after the prior across pixels.

    Parameters
    ----------
    coeffs : (h*w, 3, r) float16, scale : (h*w,) float32, as
        :func:`stages.smooth.model.pixel_coefficients` returns them (scale 0: not fitted).
    shape : (h, w), the tile (row-major pixels).
    strength : float >= 0, the prior's weight (0: coefficients returned as they are).

    Returns
    -------
    (coeffs, scale) of the same shapes and dtypes.
    """
    c16 = check_array("coeffs", coeffs, ndim=3)
    h, w = shape
    if c16.dtype != np.float16 or c16.shape[:2] != (h * w, 3):
        raise InputError(f"coeffs: expected ({h * w}, 3, r) float16, got {c16.dtype} {c16.shape}")
    s = check_array("scale", scale, ndim=1, finite=True)
    if s.shape != (h * w,):
        raise InputError(f"scale: expected ({h * w},), got {s.shape}")
    if isinstance(strength, bool) or not isinstance(strength, (int, float, np.floating)) \
            or not np.isfinite(strength) or strength < 0:
        raise InputError(f"strength: expected a finite number >= 0, got {strength!r}")
    fitted = (s > 0).reshape(h, w)
    if strength == 0 or fitted.sum() < 2:
        return coeffs, scale
    r = c16.shape[2]
    out16, top = c16.copy(), s.astype(np.float32, copy=True)
    for r0 in range(0, h, BLOCK_ROWS):
        for c0 in range(0, w, BLOCK_COLS):
            r1, c1 = min(r0 + BLOCK_ROWS, h), min(c0 + BLOCK_COLS, w)
            s0, s1 = max(r0 - NEIGHBOUR_HALO, 0), min(r1 + NEIGHBOUR_HALO, h)
            t0, t1 = max(c0 - NEIGHBOUR_HALO, 0), min(c1 + NEIGHBOUR_HALO, w)
            window = (np.arange(s0, s1)[:, None] * w + np.arange(t0, t1)[None, :]).ravel()
            got = _block(c16[window], s[window], (s1 - s0, t1 - t0), fitted[s0:s1, t0:t1], float(strength))
            inner = got.reshape(s1 - s0, t1 - t0, 3, r)[r0 - s0:r1 - s0, c0 - t0:c1 - t0]
            pix = (np.arange(r0, r1)[:, None] * w + np.arange(c0, c1)[None, :]).ravel()
            block_top = np.abs(inner).max(axis=(2, 3)).ravel().astype(np.float32)
            scaled = inner.reshape(-1, 3, r) / np.where(block_top > 0, block_top, 1.0)[:, None, None]
            out16[pix] = to_half(scaled.astype(np.float32))
            top[pix] = block_top
    return out16, top


def _block(c16: np.ndarray, s: np.ndarray, shape: tuple[int, int], fitted: np.ndarray,
           strength: float) -> np.ndarray:
    """(P, 3, r) float64 coefficients of one window after the prior (masked pixels 0)."""
    h, w = shape
    r = c16.shape[2]
    c = from_half(c16).astype(np.float64) * s[:, None, None]                  # (P, 3, r)
    size = np.sqrt((c ** 2).sum(axis=2))                                       # (P, 3)
    y = (c / np.where(size > 0, size, 1.0)[..., None]).reshape(h, w, 3 * r)
    z = solve_shapes(np.ascontiguousarray(y), neighbour_weights(y, fitted), strength)
    out = z.reshape(h * w, 3, r) * size[..., None]
    out[~fitted.ravel()] = 0.0
    return out
