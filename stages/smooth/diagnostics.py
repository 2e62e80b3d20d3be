"""What a fitted smooth field says about single pixels: its training error, and its
transport over the sky as a picture (the smooth model's view of a reflectance function)."""

from __future__ import annotations

import numpy as np

from stages.errors import InputError, check_array
from stages.smooth._half import from_half
from stages.smooth.model import (SmoothBasis, SmoothField, _channel_blocks, _chunks, _pixel_index,
                                 basis_lights, residual_energy)


def pixel_error(basis: SmoothBasis, cells: np.ndarray, images: np.ndarray, coeffs: np.ndarray,
                scale: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel training residual ``||A_c V C_c - b_c|| / ||b||`` over frames and channels
    of stored coefficients (a fit gets it with them: :func:`stages.smooth.model.pixel_fit`).

    Parameters
    ----------
    basis : the shared part of the fit.
    cells : (N, n_cells, 3) float64 cell integrals of the training lights.
    images : (N, h, w, 3) float, a tile of training observations.
    coeffs, scale : (h*w, 3, r) float16 and (h*w,) float32 from
        :func:`stages.smooth.pixel_coefficients`.
    mask : (h, w) bool, optional; unmasked pixels get 0.

    Returns
    -------
    (h, w) float32 relative residual without the render's clipping at 0 (0 for black
    or masked pixels). Frames are unweighted; from the Grams ``L' b`` (float32 products
    by chunks of pixels) and ``L' L`` (:func:`stages.smooth.model.residual_energy`).
    """
    obs = check_array("images", images, ndim=4, last=3, finite=True)
    n, h, w = obs.shape[:3]
    if cells.shape[0] != n or coeffs.shape[0] != h * w:
        raise InputError(f"cells/coeffs: {cells.shape[0]} frames and {coeffs.shape[0]} pixels for a "
                         f"{n}-frame {h}x{w} tile")
    flat = obs.reshape(n, h * w, 3)
    lights = basis_lights(basis, cells)                                # (3, N, r)
    lgrams = np.einsum("cnr,cns->crs", lights, lights)
    lights32 = lights.transpose(0, 2, 1).astype(np.float32)            # (3, r, N)
    err = np.zeros(h * w)
    for sel in _chunks(h * w, _pixel_index((h, w), mask), n):
        c = from_half(coeffs[sel], scale[sel, None, None])            # (k, 3, r) float32
        resid = np.zeros(c.shape[0])
        ref = np.zeros(c.shape[0])
        for ch, block in enumerate(_channel_blocks(flat, sel, "images")):
            bb = np.einsum("nk,nk->k", block, block, dtype=np.float64)
            lb = (lights32[ch] @ block.astype(np.float32, copy=False)).T
            resid += residual_energy(c[:, ch], lb, bb, lgrams[ch])
            ref += bb
        lit = ref > 0
        err[sel] = np.where(lit, np.sqrt(resid / np.where(lit, ref, 1.0)), 0.0)
    return err.reshape(h, w).astype(np.float32)


def _transport(field: SmoothField, pixels: np.ndarray) -> np.ndarray:
    """(P, n_cells, 3) float64 transport density of the given pixel indices."""
    c = field.coeffs[pixels].astype(np.float64) * field.scale[pixels, None, None]
    return np.einsum("kr,pcr->pkc", field.basis.astype(np.float64), c)


def transport_map(field: SmoothField, pixel: int) -> np.ndarray:
    """One pixel's transport density painted on the lat-long map (cells outside the grid 0).

    Parameters
    ----------
    field : SmoothField
    pixel : row-major pixel index ``row * width + col``.

    Returns
    -------
    (map_height, map_width, 3) float32, RGB transport per steradian of each cell; for a
    sharp pixel (:mod:`stages.smooth.sharp`) the cells' scaled by its gain plus its
    window's texel weights.
    """
    if not 0 <= pixel < field.height * field.width:
        raise InputError(f"pixel: expected 0..{field.height * field.width - 1}, got {pixel}")
    t = _transport(field, np.array([pixel]))[0]
    out = np.zeros((field.map_height, field.map_width, 3), dtype=np.float32)
    for k, (r0, r1, c0, c1) in enumerate(field.grid.rects()):
        out[r0:r1, c0:c1] = t[k]
    sharp = field.sharp
    if sharp is not None and pixel in sharp.pixels:
        q = int(np.searchsorted(sharp.pixels, pixel))
        w = sharp.window
        out *= sharp.gain[q]
        rows = sharp.origin[q, 0] + np.arange(w)
        cols = (sharp.origin[q, 1] + np.arange(w)) % field.map_width
        out[np.ix_(rows, cols)] += sharp.weights[q].T.reshape(w, w, 3)
    return out


def transport_concentration(field: SmoothField, chunk: int = 4096) -> np.ndarray:
    """How sharp each pixel's transport is: the largest cell's share of its (positive,
    channel-summed) transport; near 1 for a mirror, near 1/n_cells for a diffuse pixel.

    Returns
    -------
    (height, width) float64 in [0, 1]; 0 for pixels with no transport.
    """
    n = field.height * field.width
    out = np.zeros(n)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        t = np.maximum(_transport(field, idx).sum(axis=2), 0.0)      # (P, n_cells)
        total = t.sum(axis=1)
        out[idx] = np.where(total > 0, t.max(axis=1) / np.where(total > 0, total, 1.0), 0.0)
    return out.reshape(field.height, field.width)
