"""Relighting a smooth field (issue 10, item 6).

Each new light is projected once onto the shared basis, ``v_c = V' l_c`` with ``l_c``
the light's cell integrals (radiance x sr, :func:`stages.smooth.grid.cell_integrals`);
every pixel's value is then ``max(0, C_{p,c} . v_c)``. Relighting reads the field's
stored float16 coefficients as they are (issue 22, item 2): the kernels decode the
float16 bits themselves (:func:`stages.smooth._half.half_to_float`), so no float32 copy of
the field (twice its bytes) is built or read. A few frames take one pass over the
coefficients that also refines the sharp pixels; a batch takes one float32 product per
decoded chunk of pixels and channel, into a preallocated output. A float16 infinity or
NaN among the coefficients (a corrupt store) is refused with InputError, never decoded.

Lights of another lat-long size than the training maps are resampled to the grid's
size with :func:`stages.latlong.resample_latlong` (area resampling in solid-angle
measure, which keeps the power of every row and column band, hence of every cell),
so a 1024x512 map relights a field fitted on 512x256 maps.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from stages.errors import InputError, check_array, output_array
from stages.latlong import check_latlong_shape, resample_latlong
from stages.smooth._half import EXPONENT_BITS, half_to_float, refuse_non_finite
from stages.smooth.grid import CellGrid, cell_integrals
from stages.smooth.model import SmoothBasis, SmoothField
from stages.smooth.sharp import FASTMATH, apply_sharp, check_sharp, refine_pixel, texel_powers
from stages.threads import blas_single

_RENDER_CHUNK = 2048   # pixels per parallel work item of the one-pass kernel
_GEMM_CHUNK = 1024     # pixels decoded per float32 product (3 x 1024 x r float32: 600 kB at r = 50)
#: Batches of at most this many frames take the one-pass kernel, larger ones float32
#: products on decoded chunks (issue 22: at 1024x768, r = 50, the kernel reads the
#: 300 B/pixel once per batch, the products pay for the decoding once per chunk).
_FUSED_FRAMES = 4


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _render_half(bits, scale, v, out, counts, bad, chunk, sharp_pixels, sharp_first, origin,
                 weights, gain, window, texels):
    """One pass over the stored coefficients for a few frames.

    out[f, p, c] = max(0, scale[p] (float16 bits[p, c r:(c + 1) r] decoded) . v[f, c]),
    the three channels in one loop over the components; then refined pixels
    (``sharp_pixels``, ascending; ``sharp_first[k]`` the first of pixel chunk k) replaced by
    :func:`stages.smooth.sharp.refine_pixel` in the same pass. bits (P, 3 r) uint16,
    scale (P,) float32, v (F, 3, r) finite float32, out (F, P, 3) float32; counts[k, f] +=
    values of frame f clipped at 0 in chunk k; bad[k] (bool) set when a value of chunk k
    came out infinite or NaN (a float16 infinity or NaN among its coefficients, or a
    non-finite scale: the caller refuses the field).
    """
    n_pix, rank = bits.shape[0], v.shape[2]
    n_frames = v.shape[0]
    for k in numba.prange(counts.shape[0]):
        non_finite = 0
        q = sharp_first[k]
        for p in range(k * chunk, min(n_pix, (k + 1) * chunk)):
            s = scale[p]
            for f in range(n_frames):
                a0 = np.float32(0.0)
                a1 = np.float32(0.0)
                a2 = np.float32(0.0)
                for j in range(rank):
                    a0 += half_to_float(bits[p, j]) * v[f, 0, j]
                    a1 += half_to_float(bits[p, rank + j]) * v[f, 1, j]
                    a2 += half_to_float(bits[p, 2 * rank + j]) * v[f, 2, j]
                a0 *= s
                a1 *= s
                a2 *= s
                # an infinite or NaN coefficient (or scale) makes the sum infinite or NaN (v is
                # finite; FASTMATH keeps IEEE semantics), and then x * 0 is NaN, not 0
                # (math.isfinite was folded away inside this parallel loop: tests catch it)
                if not (a0 + a1 + a2) * np.float32(0.0) == np.float32(0.0):
                    non_finite += 1
                if a0 < 0:
                    counts[k, f] += 1
                    a0 = np.float32(0.0)
                if a1 < 0:
                    counts[k, f] += 1
                    a1 = np.float32(0.0)
                if a2 < 0:
                    counts[k, f] += 1
                    a2 = np.float32(0.0)
                out[f, p, 0] = a0
                out[f, p, 1] = a1
                out[f, p, 2] = a2
            if q < sharp_pixels.shape[0] and sharp_pixels[q] == p:
                for f in range(n_frames):
                    refine_pixel(q, p, f, origin, weights, gain, window, texels, out)
                q += 1
        if non_finite:
            bad[k] = True


@numba.njit(cache=True, nogil=True)
def _decode_chunk(bits, scale, p0, p1, out):
    """out[c, i, :] = scale[p0 + i] x decoded bits[p0 + i, c r:(c + 1) r] (float32) for the
    pixels p0..p1; out (3, >= p1 - p0, r) float32. Returns the largest ``bits & 0x7FFF``
    met (an infinity or NaN when >= EXPONENT_BITS). Serial, without the GIL: one call per
    worker thread."""
    rank = out.shape[2]
    low = np.uint16(0x7FFF)
    top = np.uint16(0)
    for p in range(p0, p1):
        s = scale[p]
        for c in range(3):
            for j in range(rank):
                b = bits[p, c * rank + j]
                top = max(top, b & low)
                out[c, p - p0, j] = half_to_float(b) * s
    return top


@numba.njit(cache=True, nogil=True)
def _clip_into(values, out, f0, p0, counts):
    """out[f0 + f, p0 + i, c] = max(0, values[c, f, i]) (the three channels of a pixel
    written together); counts[f] += the values clipped. Serial, without the GIL."""
    for f in range(values.shape[1]):
        n = 0
        for i in range(values.shape[2]):
            for c in range(3):
                x = values[c, f, i]
                if x < 0:
                    n += 1
                    x = np.float32(0.0)
                out[f0 + f, p0 + i, c] = x
        counts[f] += n


def project_lights(model: SmoothField | SmoothBasis, lights: np.ndarray) -> np.ndarray:
    """Coordinates of lights in a model's basis: ``v_c = V' l_c``.

    Parameters
    ----------
    model : SmoothField or SmoothBasis (its ``grid`` and ``basis`` are used).
    lights : (h, 2h, 3) or (F, h, 2h, 3) finite float, linear radiance lat-long maps of
        any size (resampled to the grid's, preserving energy).

    Returns
    -------
    (F, 3, r) float32 (F = 1 for a single map).
    """
    if not isinstance(model, (SmoothField, SmoothBasis)):
        raise InputError(f"model: expected a SmoothField or SmoothBasis, got {type(model).__name__}")
    return _project(model, _on_grid(model.grid, lights))


def _on_grid(grid: CellGrid, lights: np.ndarray) -> np.ndarray:
    """(F, h, 2h, 3) the lights at the grid's map size (resampled when needed)."""
    arr = check_array("lights", lights, finite=True)
    if arr.ndim not in (3, 4) or arr.shape[-1] != 3:
        raise InputError(f"lights: expected (h, 2h, 3) or (F, h, 2h, 3), got shape {arr.shape}")
    stack = arr[None] if arr.ndim == 3 else arr
    h, _ = check_latlong_shape("lights", stack.shape)
    return stack if h == grid.map_height else resample_latlong(stack, grid.map_height)


def _project(model: SmoothField | SmoothBasis, stack: np.ndarray) -> np.ndarray:
    return project_cells(model, cell_integrals(stack, model.grid))


def project_cells(model: SmoothField | SmoothBasis, cells: np.ndarray) -> np.ndarray:
    """(F, 3, r) float32 coordinates ``V' l_c`` of lights given by their (F, n_cells, 3)
    float64 cell integrals (:func:`stages.smooth.grid.cell_integrals`)."""
    return np.einsum("fmc,mk->fck", cells, model.basis.astype(np.float64)).astype(np.float32)


def _check_field(field) -> None:
    """InputError unless ``field`` is a SmoothField whose arrays the kernels can read
    without bounds checks."""
    if not isinstance(field, SmoothField):
        raise InputError(f"field: expected a SmoothField, got {type(field).__name__}")
    n_pix = field.height * field.width
    for name, arr, shape, dtype in (("coeffs", field.coeffs, (n_pix, 3, field.rank), np.float16),
                                    ("scale", field.scale, (n_pix,), np.float32)):
        if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
            raise InputError(f"field.{name}: expected {shape} {np.dtype(dtype)}, got "
                             f"{getattr(arr, 'shape', type(arr).__name__)} {getattr(arr, 'dtype', '')}")


def render_smooth_batch(field: SmoothField, lights: np.ndarray, *, batch: int = 16,
                        negatives: np.ndarray | None = None, out: np.ndarray | None = None
                        ) -> np.ndarray:
    """Relight a smooth field under a sequence of lights.

    Parameters
    ----------
    field : SmoothField
    lights : (F, h, 2h, 3) finite float lat-long maps (any size, see :func:`project_lights`).
    batch : int, frames per pass over the stored coefficients.
    negatives : (F,) int64 array, optional, receives per frame how many values
        (pixels x channels) came out negative and were clipped to 0.
    out : (F, H, W, 3) float32 C-contiguous array to write into, optional (reusing one
        saves the page faults of a fresh stack on every call).

    Returns
    -------
    (F, H, W, 3) float32, ``max(0, C_p . v)``, refined where the field has sharp pixels
    (:func:`stages.smooth.sharp.apply_sharp`); masked pixels 0 (``out`` if given).

    Raises
    ------
    InputError
        On bad arguments, and when a stored coefficient is a float16 infinity or NaN
        (a corrupt field: refused, never decoded to a number).
    """
    _check_field(field)
    arr = check_array("lights", lights, ndim=4, last=3)
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise InputError(f"batch: expected a positive integer, got {batch!r}")
    n_frames = arr.shape[0]
    if negatives is not None and (not isinstance(negatives, np.ndarray) or negatives.shape != (n_frames,)
                                  or negatives.dtype != np.int64):
        raise InputError(f"negatives: expected a ({n_frames},) int64 array, got "
                         f"{getattr(negatives, 'dtype', type(negatives).__name__)} "
                         f"{getattr(negatives, 'shape', '')}")
    result = output_array("out", out, (n_frames, field.height, field.width, 3))
    stack = _on_grid(field.grid, arr)
    render_projected(field, np.ascontiguousarray(_project(field, stack)),
                     lambda f0, f1: texel_powers(stack[f0:f1], field.grid),
                     batch=batch, counts=negatives, out=result.reshape(n_frames, -1, 3))
    return result


def render_projected(field: SmoothField, v: np.ndarray, texels: Callable[[int, int], np.ndarray],
                     *, batch: int = 16, counts: np.ndarray | None = None,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Relight a smooth field under lights already projected on its basis, straight from
    its stored float16 coefficients (decoded in the kernels: no widened copy of the field).

    Batches of at most :data:`_FUSED_FRAMES` frames take one pass over the coefficients
    (decoding, products, clipping and the sharp pixels per pixel); larger ones decode
    chunks of :data:`_GEMM_CHUNK` pixels to float32 and take one float32 product per
    chunk and channel, chunks spread over ``numba.get_num_threads()`` threads with BLAS
    on one thread in each (:mod:`stages.threads`), the sharp pixels after them.

    Parameters
    ----------
    field : SmoothField
    v : (F, 3, r) float32, the lights' coordinates (:func:`project_lights`).
    texels : ``texels(f0, f1)`` gives the (f1 - f0, band, 2h, 3) float32 texel powers of
        lights f0..f1 (:func:`stages.smooth.sharp.texel_powers`), any strides; called
        only when the field has sharp pixels, a batch at a time.
    batch : frames per pass.
    counts : (F,) int64, optional, receives the values clipped at 0 per frame.
    out : (F, H * W, 3) float32 C-contiguous, optional, written in place.

    Returns
    -------
    (F, H * W, 3) float32 (``out`` if given).

    Raises
    ------
    InputError
        When a stored coefficient is a float16 infinity or NaN (named by flat index).
    """
    _check_field(field)
    n_frames = v.shape[0]
    n_pix = field.height * field.width
    if v.shape != (n_frames, 3, field.rank) or v.dtype != np.float32:
        raise InputError(f"v: expected (F, 3, {field.rank}) float32, got {v.shape} {v.dtype}")
    out = output_array("out", out, (n_frames, n_pix, 3))
    bits = np.ascontiguousarray(field.coeffs).reshape(n_pix, 3 * field.rank).view(np.uint16)
    scale = np.ascontiguousarray(field.scale)
    sharp = field.sharp if field.sharp is not None and field.sharp.count else None
    band = int(field.grid.row_edges[-1])
    if sharp is not None:
        check_sharp(sharp, n_pix, band, field.map_width)
    clipped = np.zeros(n_frames, dtype=np.int64)
    n_chunks = -(-n_pix // _RENDER_CHUNK)
    bad = np.zeros(n_chunks, np.bool_)
    if sharp is None:
        pixels, first = np.zeros(0, np.int64), np.zeros(n_chunks, np.int64)
        origin, weights, gain = np.zeros((0, 2), np.int32), np.zeros((0, 3, 1), np.float32), \
            np.zeros((0, 3), np.float32)
        window = 1
    else:
        pixels, origin, weights, gain, window = (sharp.pixels, sharp.origin, sharp.weights,
                                                 sharp.gain, sharp.window)
        first = np.searchsorted(pixels, np.arange(n_chunks, dtype=np.int64) * _RENDER_CHUNK)
    for f0 in range(0, n_frames, batch):
        f1 = min(f0 + batch, n_frames)
        tex = np.zeros((f1 - f0, 1, 1, 3), np.float32) if sharp is None \
            else _texels(texels, (f1 - f0, band, field.map_width, 3), f0, f1)
        if f1 - f0 <= _FUSED_FRAMES:  # one pass, no temporaries: reading the coefficients is the cost
            chunk_counts = np.zeros((n_chunks, f1 - f0), np.int64)
            _render_half(bits, scale, v[f0:f1], out[f0:f1], chunk_counts, bad, _RENDER_CHUNK,
                         pixels, first, origin, weights, gain, window, tex)
            clipped[f0:f1] = chunk_counts.sum(axis=0)
        else:
            bad[0] |= _render_products(bits, scale, v, out, f0, f1, clipped) >= EXPONENT_BITS
            if sharp is not None:
                apply_sharp(sharp, tex, out[f0:f1])
        if bad.any():
            _refuse(bits, scale)
    if counts is not None:
        counts[:] = clipped
    return out


def _refuse(bits: np.ndarray, scale: np.ndarray) -> None:
    """Raise InputError naming the first float16 infinity or NaN of the stored coefficients
    (``bits`` (P, 3 r) uint16), or else the first non-finite scale, or else the basis."""
    flat = bits.reshape(-1)
    bad = int(np.count_nonzero((flat & 0x7FFF) >= EXPONENT_BITS))
    if bad:
        refuse_non_finite("field.coeffs", flat, bad)
    where = np.flatnonzero(~np.isfinite(scale))
    if len(where):
        raise InputError(f"field.scale: {len(where)} infinities or NaNs (first: pixel {where[0]}); "
                         "expected finite scales")
    raise InputError("field: relit values came out infinite or NaN from finite coefficients and "
                     "scales; expected a finite basis (field.basis)")


def _texels(texels: Callable[[int, int], np.ndarray], shape: tuple[int, ...], f0: int, f1: int
            ) -> np.ndarray:
    """The texel powers of frames f0..f1, checked to be of ``shape`` (f1 - f0, band, 2h, 3), float32."""
    tex = check_array("texels", texels(f0, f1))
    if tex.shape != shape:
        raise InputError(f"texels: expected shape {shape}, got {tex.shape}")
    return tex if tex.dtype == np.float32 else tex.astype(np.float32)


def _render_products(bits: np.ndarray, scale: np.ndarray, v: np.ndarray, out: np.ndarray,
                     f0: int, f1: int, clipped: np.ndarray) -> int:
    """Frames f0..f1 into ``out`` by float32 products on decoded chunks of pixels, chunks
    spread over numba's thread count with BLAS on one thread; adds the clipped values to
    ``clipped[f0:f1]``; returns the largest ``bits & 0x7FFF`` met (:func:`_decode_chunk`)."""
    n_pix, rank = bits.shape[0], v.shape[2]
    starts = range(0, n_pix, _GEMM_CHUNK)
    local = threading.local()

    def chunk(p0: int) -> tuple[np.ndarray, int]:
        if not hasattr(local, "decoded"):
            local.decoded = np.empty((3, _GEMM_CHUNK, rank), np.float32)
            local.values = np.empty(3 * (f1 - f0) * _GEMM_CHUNK, np.float32)
        p1 = min(p0 + _GEMM_CHUNK, n_pix)
        top = _decode_chunk(bits, scale, p0, p1, local.decoded)
        values = local.values[:3 * (f1 - f0) * (p1 - p0)].reshape(3, f1 - f0, p1 - p0)
        for c in range(3):
            np.matmul(v[f0:f1, c], local.decoded[c, :p1 - p0].T, out=values[c])
        neg = np.zeros(f1 - f0, np.int64)
        _clip_into(values, out, f0, p0, neg)
        return neg, top

    with blas_single(), ThreadPoolExecutor(max(numba.get_num_threads(), 1)) as pool:
        results = list(pool.map(chunk, starts))
    clipped[f0:f1] += np.sum([neg for neg, _ in results], axis=0)
    return max(int(n) for _, n in results)


def render_smooth(field: SmoothField, light: np.ndarray, *, out: np.ndarray | None = None
                  ) -> np.ndarray:
    """Relight a smooth field under one lat-long light.

    Parameters
    ----------
    field : SmoothField
    light : (h, 2h, 3) finite float, linear radiance (any size, see :func:`project_lights`).
    out : (H, W, 3) float32 C-contiguous array to write into, optional.

    Returns
    -------
    (H, W, 3) float32 (``out`` if given).
    """
    _check_field(field)
    arr = check_array("light", light, ndim=3, last=3)
    if out is None:
        return render_smooth_batch(field, arr[None])[0]
    render_smooth_batch(field, arr[None], out=output_array("out", out, (field.height, field.width, 3))[None])
    return out
