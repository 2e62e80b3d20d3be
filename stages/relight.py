"""Relighting a reflectance field under new lat-long maps (paper §7, eq. 4).

The new illumination is turned into a summed-area table (float64, :mod:`stages.sat`);
each pixel's value is then ``sum_k w_k * (R_k . L)``, four table reads per kernel
and channel, accumulated in float64 and stored as float32.

:func:`render_batch` reads the field once per batch of frames: the batch's tables
are laid out corner-major as ``(h+1, w+1, 3, F)`` (one corner's values for every
frame of a channel contiguous), and the loop runs kernels outer, frames inner.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.errors import InputError, check_array
from stages.field import KernelField
from stages.sat import summed_area_table

_PIXEL_CHUNK = 256  # pixels per parallel work item (amortises the accumulator)


def _check_lights(field: KernelField, lights, ndim: int) -> np.ndarray:
    if not isinstance(field, KernelField):
        raise InputError(f"field: expected a KernelField, got {type(field).__name__}")
    arr = check_array("light" if ndim == 3 else "lights", lights, ndim=ndim, last=3, finite=True)
    if arr.shape[-3:-1] != (field.map_height, field.map_width):
        raise InputError(
            f"{'light' if ndim == 3 else 'lights'}: the field indexes {field.map_width}x{field.map_height} "
            f"lat-long maps, got {arr.shape[-2]}x{arr.shape[-3]} (shape {arr.shape})")
    return arr


@numba.njit(cache=True, parallel=True)
def _render_one(offsets, rects, weights, sat, out):
    """out (P, 3) float32 from sat (h+1, w+1, 3) float64."""
    n_pix = offsets.shape[0] - 1
    for p in numba.prange(n_pix):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(offsets[p], offsets[p + 1]):
            r0, r1, c0, c1 = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
            s11 = sat[r1, c1]
            s01 = sat[r0, c1]
            s10 = sat[r1, c0]
            s00 = sat[r0, c0]
            a0 += np.float64(weights[k, 0]) * (s11[0] - s01[0] - s10[0] + s00[0])
            a1 += np.float64(weights[k, 1]) * (s11[1] - s01[1] - s10[1] + s00[1])
            a2 += np.float64(weights[k, 2]) * (s11[2] - s01[2] - s10[2] + s00[2])
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


@numba.njit(cache=True, parallel=True)
def _render_many(offsets, rects, weights, sat, out, f0, chunk):
    """out[f0:f0+F] (N, P, 3) float32 from a corner-major stack sat (h+1, w+1, 3, F) float64."""
    n_pix = offsets.shape[0] - 1
    n_frames = sat.shape[3]
    n_chunks = (n_pix + chunk - 1) // chunk
    for ci in numba.prange(n_chunks):
        acc = np.empty((3, n_frames))
        for p in range(ci * chunk, min(n_pix, (ci + 1) * chunk)):
            acc[:] = 0.0
            for k in range(offsets[p], offsets[p + 1]):
                r0, r1, c0, c1 = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
                for c in range(3):
                    w = np.float64(weights[k, c])
                    if w == 0.0:
                        continue
                    s11 = sat[r1, c1, c]
                    s01 = sat[r0, c1, c]
                    s10 = sat[r1, c0, c]
                    s00 = sat[r0, c0, c]
                    for f in range(n_frames):
                        acc[c, f] += w * (s11[f] - s01[f] - s10[f] + s00[f])
            for f in range(n_frames):
                for c in range(3):
                    out[f0 + f, p, c] = acc[c, f]


def _field_arrays(field: KernelField):
    return (np.ascontiguousarray(field.offsets, dtype=np.int64),
            np.ascontiguousarray(field.rects, dtype=np.int32),
            np.ascontiguousarray(field.weights, dtype=np.float32))


def render_sat(field: KernelField, sat: np.ndarray) -> np.ndarray:
    """Relight from a precomputed summed-area table of the new map.

    Parameters
    ----------
    field : KernelField
    sat : (h+1, 2h+1, 3) float64, :func:`stages.sat.summed_area_table` of a map of the
        field's lat-long size.

    Returns
    -------
    (H, W, 3) float32 linear radiance.
    """
    if not isinstance(field, KernelField):
        raise InputError(f"field: expected a KernelField, got {type(field).__name__}")
    arr = check_array("sat", sat, ndim=3, last=3, finite=True)
    if arr.shape[:2] != (field.map_height + 1, field.map_width + 1):
        raise InputError(f"sat: expected ({field.map_height + 1}, {field.map_width + 1}, 3) for the "
                         f"field's {field.map_width}x{field.map_height} maps, got {arr.shape}")
    out = np.empty((field.height * field.width, 3), dtype=np.float32)
    _render_one(*_field_arrays(field), np.ascontiguousarray(arr, dtype=np.float64), out)
    return out.reshape(field.height, field.width, 3)


def render(field: KernelField, light: np.ndarray) -> np.ndarray:
    """Relight the field under one lat-long map (paper §7, eq. 4).

    Parameters
    ----------
    field : KernelField
    light : (h, 2h, 3) float linear radiance, finite, of the field's map size.

    Returns
    -------
    (H, W, 3) float32 linear radiance.
    """
    arr = _check_lights(field, light, 3)
    return render_sat(field, summed_area_table(arr))


def render_batch(field: KernelField, lights: np.ndarray, *, batch: int = 16) -> np.ndarray:
    """Relight the field under a sequence of maps, reading the field once per batch.

    Parameters
    ----------
    field : KernelField
    lights : (F, h, 2h, 3) float linear radiance, finite, of the field's map size.
    batch : int
        Frames per pass over the field (their float64 tables take
        ``24 (h+1)(2h+1)`` bytes each).

    Returns
    -------
    (F, H, W, 3) float32 linear radiance; frame f equals ``render(field, lights[f])``.
    """
    arr = _check_lights(field, lights, 4)
    if isinstance(batch, bool) or int(batch) != batch or batch < 1:
        raise InputError(f"batch: expected a positive integer, got {batch!r}")
    n = arr.shape[0]
    out = np.empty((n, field.height * field.width, 3), dtype=np.float32)
    arrays = _field_arrays(field)
    for f0 in range(0, n, int(batch)):
        sat = summed_area_table(arr[f0:f0 + int(batch)])
        stack = np.ascontiguousarray(sat.transpose(1, 2, 3, 0))  # (h+1, w+1, 3, F)
        _render_many(*arrays, stack, out, f0, _PIXEL_CHUNK)
    return out.reshape(n, field.height, field.width, 3)
