"""Relighting a reflectance field under new lat-long maps (paper §7, eq. 4).

The new illumination is turned into a summed-area table (float64, the additions of
:func:`stages.sat.summed_area_table`); each pixel's value is then
``sum_k w_k * (R_k . L)``, four table reads per kernel and channel, accumulated in
float64 and stored as float32.

Relighting streams the whole field once per frame (or per batch of frames), so its
speed is set by the bytes read per kernel. :func:`prepare_render` builds, once per
field, a :class:`RenderPlan`: each kernel's rectangle as one flat table index of its
first corner plus its height and width (8 bytes instead of 16; the field's float32
weights are used as they are), checked against the map once instead of per frame.
Every renderer takes ``plan=``; without one it builds it (about as long as a frame).

:func:`render_batch` reads the field once per batch of frames: the batch's tables
are laid out corner-major as ``(h+1, w+1, 3, F)`` (one corner's values for every
frame of a channel contiguous), and the loop runs kernels outer, frames inner.
Frame f of a batch equals :func:`render` of that frame bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from stages.errors import InputError, check_array, check_at_most, output_array, plan_for
from stages.field import KernelField

_PIXEL_CHUNK = 256  # pixels per parallel work item of a batch (amortises the accumulator)
_SIDE_BITS = 16  # a rectangle's height is stored in the high, its width in the low 16 bits
_SIDE_MASK = (1 << _SIDE_BITS) - 1


@dataclass(frozen=True)
class RenderParams:
    """Settings of the render stage (the ``render`` config section, ``relume render``/``export``).

    Attributes
    ----------
    batch_size : int
        Frames relit per read of the field (>= 1; :func:`render_batch`'s ``batch``).
    """

    batch_size: int = 16

    def __post_init__(self) -> None:
        if isinstance(self.batch_size, bool) or int(self.batch_size) != self.batch_size \
                or self.batch_size < 1:
            raise InputError(f"batch_size: expected an integer >= 1, got {self.batch_size!r}")
        check_at_most("batch_size", self.batch_size, 4096)


@dataclass(frozen=True)
class RenderPlan:
    """A field's kernels laid out for relighting (built by :func:`prepare_render`).

    Attributes
    ----------
    field : KernelField
        The field it was built from (its ``offsets`` and ``weights`` are used as they are).
    corners : (M, 2) uint32
        Per kernel: the flat index ``row0 * (map_width + 1) + col0`` of its first
        corner in a summed-area table, and ``(row1 - row0) << 16 | (col1 - col0)``.
    """

    field: KernelField
    corners: np.ndarray


@numba.njit(cache=True, parallel=True)
def _plan_corners(rects, h, w, corners):
    """Fill ``corners`` (M, 2) uint32 from ``rects`` (M, 4) int32 of an (h, w) map;
    return how many rectangles are unordered or outside the map (left unfilled)."""
    w1 = np.uint32(w + 1)
    bad = 0
    for k in numba.prange(rects.shape[0]):
        r0, r1, c0, c1 = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
        if 0 <= r0 and r0 <= r1 and r1 <= h and 0 <= c0 and c0 <= c1 and c1 <= w:
            corners[k, 0] = np.uint32(r0) * w1 + np.uint32(c0)
            corners[k, 1] = (np.uint32(r1 - r0) << np.uint32(_SIDE_BITS)) | np.uint32(c1 - c0)
        else:
            bad += 1
    return bad


def prepare_render(field: KernelField) -> RenderPlan:
    """Lay a field out for relighting, once, and check its rectangles.

    Parameters
    ----------
    field : KernelField

    Returns
    -------
    RenderPlan for ``plan=`` of :func:`render`, :func:`render_sat` and
    :func:`render_batch` (8 bytes per kernel besides the field).
    """
    if not isinstance(field, KernelField):
        raise InputError(f"field: expected a KernelField, got {type(field).__name__}")
    if field.map_width > _SIDE_MASK:  # then (h+1)(w+1) < 2**31: corner indices fit uint32
        raise InputError(f"field: a {field.map_width}x{field.map_height} map is too large to relight; "
                         f"expected map_height <= {_SIDE_MASK // 2}")
    rects = np.ascontiguousarray(field.rects, dtype=np.int32)
    corners = np.empty((rects.shape[0], 2), dtype=np.uint32)
    bad = _plan_corners(rects, field.map_height, field.map_width, corners)
    if bad:
        raise InputError(
            f"field: {bad} rectangles outside the {field.map_width}x{field.map_height} map or with "
            "row0 > row1 / col0 > col1; expected 0 <= row0 <= row1 <= map_height and "
            "0 <= col0 <= col1 <= map_width")
    return RenderPlan(field, corners)


def _check_lights(field: KernelField, lights, ndim: int) -> np.ndarray:
    if not isinstance(field, KernelField):
        raise InputError(f"field: expected a KernelField, got {type(field).__name__}")
    arr = check_array("light" if ndim == 3 else "lights", lights, ndim=ndim, last=3, finite=True)
    if arr.shape[-3:-1] != (field.map_height, field.map_width):
        raise InputError(
            f"{'light' if ndim == 3 else 'lights'}: the field indexes {field.map_width}x{field.map_height} "
            f"lat-long maps, got {arr.shape[-2]}x{arr.shape[-3]} (shape {arr.shape})")
    return arr


@numba.njit(cache=True)
def _sat_stack(lights, out):
    """Corner-major float64 SATs ``out`` (h+1, w+1, C, F) of ``lights`` (F, h, w, 3),
    C >= 3 (channels past the third are left as they are: zero padding).

    Same additions in the same order as :func:`stages.sat.summed_area_table` (cumsum
    over rows, then over columns), so the tables are bitwise equal. Frames are taken
    eight at a time (one cache line of the output per corner and channel). Serial: it
    is a small part of a render, and a parallel launch costs more on a busy machine.
    """
    n, h, w = lights.shape[0], lights.shape[1], lights.shape[2]
    out[0, :, :, :] = 0.0
    out[:, 0, :, :] = 0.0
    for fb in range((n + 7) // 8):
        f0 = fb * 8
        m = min(n, f0 + 8) - f0
        column = np.zeros((w, m, 3))
        for r in range(h):
            for c in range(w):
                for f in range(m):
                    for ch in range(3):
                        column[c, f, ch] += np.float64(lights[f0 + f, r, c, ch])
                        out[r + 1, c + 1, ch, f0 + f] = out[r + 1, c, ch, f0 + f] + column[c, f, ch]


@numba.njit(cache=True, inline="always")
def _corner_indices(corners, k, stride, row_stride):
    """Flat table indices (i00, i01, i10, i11) of kernel k's corners in a table of
    ``stride`` values per corner and ``row_stride`` per map row; ``corners`` and
    ``k`` flat and unsigned (no negative-index wraparound in the inner loop)."""
    i00 = np.uint64(corners[k * np.uint64(2)]) * stride
    size = corners[k * np.uint64(2) + np.uint64(1)]
    dc = np.uint64(size & np.uint32(_SIDE_MASK)) * stride
    dr = np.uint64(size >> np.uint32(_SIDE_BITS)) * row_stride
    return i00, i00 + dc, i00 + dr, i00 + dr + dc


@numba.njit(cache=True, parallel=True)
def _render_one(offsets, corners, weights, table, w1, out):
    """out (P, 3) float32 from one flattened padded table ((h+1) (w+1) 4,) float64;
    ``corners`` (2 M,) and ``weights`` (3 M,) flat.

    Four slots per corner (RGB + a zero): a corner is 32 aligned bytes, never split
    across cache lines (measured 15-20 % faster than three slots).
    """
    four = np.uint64(4)
    row_stride = np.uint64(w1) * four
    three = np.uint64(3)
    for p in numba.prange(offsets.shape[0] - 1):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(np.uint64(offsets[p]), np.uint64(offsets[p + 1])):
            i00, i01, i10, i11 = _corner_indices(corners, k, four, row_stride)
            kw = k * three
            a0 += np.float64(weights[kw]) * (table[i11] - table[i01] - table[i10] + table[i00])
            a1 += np.float64(weights[kw + np.uint64(1)]) * (table[i11 + 1] - table[i01 + 1]
                                                           - table[i10 + 1] + table[i00 + 1])
            a2 += np.float64(weights[kw + np.uint64(2)]) * (table[i11 + 2] - table[i01 + 2]
                                                           - table[i10 + 2] + table[i00 + 2])
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


@numba.njit(cache=True, parallel=True)
def _render_many(offsets, corners, weights, sat, w1, n_frames, out, f0, chunk):
    """out[f0:f0+F] of (N, P, 3) float32 from a flattened corner-major stack
    ((h+1) (w+1) 3 F,) float64: kernels outer, frames inner (contiguous);
    ``corners`` (2 M,) and ``weights`` (3 M,) flat; ``chunk`` pixels per work item."""
    n_pix = offsets.shape[0] - 1
    stride = np.uint64(3 * n_frames)
    row_stride = np.uint64(w1) * stride
    three = np.uint64(3)
    for ci in numba.prange((n_pix + chunk - 1) // chunk):
        acc = np.empty(3 * n_frames)
        for p in range(ci * chunk, min(n_pix, (ci + 1) * chunk)):
            acc[:] = 0.0
            for k in range(np.uint64(offsets[p]), np.uint64(offsets[p + 1])):
                i00, i01, i10, i11 = _corner_indices(corners, k, stride, row_stride)
                for c in range(3):
                    wc = np.float64(weights[k * three + np.uint64(c)])
                    if wc == 0.0:
                        continue
                    base = np.uint64(c * n_frames)
                    for f in range(n_frames):
                        j = base + np.uint64(f)
                        acc[j] += wc * (sat[i11 + j] - sat[i01 + j] - sat[i10 + j] + sat[i00 + j])
            for f in range(n_frames):
                for c in range(3):
                    out[f0 + f, p, c] = acc[c * n_frames + f]


def _field_arrays(plan: RenderPlan):
    """offsets (P+1,) int64, corners (2 M,) uint32 and weights (3 M,) float32, flat."""
    field = plan.field
    return (np.ascontiguousarray(field.offsets, dtype=np.int64), plan.corners.reshape(-1),
            np.ascontiguousarray(field.weights, dtype=np.float32).reshape(-1))


def _padded_table(field: KernelField) -> np.ndarray:
    """A zeroed (h+1, w+1, 4, 1) float64 table for one frame (fourth slot stays 0)."""
    return np.zeros((field.map_height + 1, field.map_width + 1, 4, 1))


def _render_padded(plan: RenderPlan, table: np.ndarray, out) -> np.ndarray:
    """(H, W, 3) float32 from one frame's padded corner-major table (h+1, w+1, 4, 1)."""
    field = plan.field
    result = output_array("out", out, (field.height, field.width, 3))
    _render_one(*_field_arrays(plan), table.reshape(-1), field.map_width + 1, result.reshape(-1, 3))
    return result


def _sat_stack_into(lights: np.ndarray, buffer: np.ndarray) -> np.ndarray:
    """Corner-major tables of ``lights`` (F, h, w, 3) in the front of a flat float64 buffer."""
    f, h, w = lights.shape[:3]
    stack = buffer[: (h + 1) * (w + 1) * 3 * f].reshape(h + 1, w + 1, 3, f)
    _sat_stack(lights, stack)
    return stack


def _as_float(arr: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64))


def render_sat(field: KernelField, sat: np.ndarray, *, out: np.ndarray | None = None,
               plan: RenderPlan | None = None) -> np.ndarray:
    """Relight from a precomputed summed-area table of the new map.

    Parameters
    ----------
    field : KernelField
    sat : (h+1, 2h+1, 3) float64, :func:`stages.sat.summed_area_table` of a map of the
        field's lat-long size.
    out : (H, W, 3) float32 C-contiguous array to write into, optional (reusing one
        saves the page faults of a fresh image on every frame).
    plan : RenderPlan, optional
        :func:`prepare_render` of ``field``, reused across calls (built if omitted).

    Returns
    -------
    (H, W, 3) float32 linear radiance (``out`` if given).
    """
    if not isinstance(field, KernelField):
        raise InputError(f"field: expected a KernelField, got {type(field).__name__}")
    arr = check_array("sat", sat, ndim=3, last=3, finite=True)
    if arr.shape[:2] != (field.map_height + 1, field.map_width + 1):
        raise InputError(f"sat: expected ({field.map_height + 1}, {field.map_width + 1}, 3) for the "
                         f"field's {field.map_width}x{field.map_height} maps, got {arr.shape}")
    plan = plan_for(field, plan, RenderPlan, prepare_render)
    table = _padded_table(field)
    table[:, :, :3, 0] = arr
    return _render_padded(plan, table, out)


def render(field: KernelField, light: np.ndarray, *, out: np.ndarray | None = None,
           plan: RenderPlan | None = None) -> np.ndarray:
    """Relight the field under one lat-long map (paper §7, eq. 4).

    Parameters
    ----------
    field : KernelField
    light : (h, 2h, 3) float linear radiance, finite, of the field's map size.
    out : (H, W, 3) float32 C-contiguous array to write into, optional.
    plan : RenderPlan, optional
        :func:`prepare_render` of ``field``, reused across calls (built if omitted).

    Returns
    -------
    (H, W, 3) float32 linear radiance (``out`` if given).
    """
    arr = _as_float(_check_lights(field, light, 3))
    plan = plan_for(field, plan, RenderPlan, prepare_render)
    table = _padded_table(field)
    _sat_stack(arr[None], table)
    return _render_padded(plan, table, out)


def render_batch(field: KernelField, lights: np.ndarray, *, batch: int = 16,
                 out: np.ndarray | None = None, plan: RenderPlan | None = None) -> np.ndarray:
    """Relight the field under a sequence of maps, reading the field once per batch.

    Parameters
    ----------
    field : KernelField
    lights : (F, h, 2h, 3) float linear radiance, finite, of the field's map size.
    batch : int
        Frames per pass over the field (their float64 tables take
        ``24 (h+1)(2h+1)`` bytes each: 3.2 MB per frame at 512 x 256).
    out : (F, H, W, 3) float32 C-contiguous array to write into, optional (a fresh
        one costs its page faults: about as much as the relighting on some machines).
    plan : RenderPlan, optional
        :func:`prepare_render` of ``field``, reused across calls (built if omitted).

    Returns
    -------
    (F, H, W, 3) float32 linear radiance (``out`` if given); frame f equals
    ``render(field, lights[f])`` bit for bit.
    """
    arr = _check_lights(field, lights, 4)
    if isinstance(batch, bool) or int(batch) != batch or batch < 1:
        raise InputError(f"batch: expected a positive integer, got {batch!r}")
    arr = _as_float(arr)
    plan = plan_for(field, plan, RenderPlan, prepare_render)
    n, batch = arr.shape[0], int(batch)
    result = output_array("out", out, (n, field.height, field.width, 3))
    flat = result.reshape(n, field.height * field.width, 3)
    arrays = _field_arrays(plan)
    buffer = np.empty((field.map_height + 1) * (field.map_width + 1) * 3 * min(n, batch))
    for f0 in range(0, n, batch):
        stack = _sat_stack_into(arr[f0:f0 + batch], buffer)
        _render_many(*arrays, stack.reshape(-1), field.map_width + 1, stack.shape[3], flat, f0,
                     _PIXEL_CHUNK)
    return result


def relighter(field, *, batch: int = 16):
    """A function that relights ``field`` under a stack of maps, for either model.

    Parameters
    ----------
    field : KernelField (the paper's kernels: SAT rendering, its :class:`RenderPlan`
        built once here) or :class:`stages.smooth.SmoothField` (its stored float16
        coefficients read as they are, :func:`stages.smooth.render_smooth_batch`).
    batch : frames per pass over the field.

    Returns
    -------
    callable ``(F, h, 2h, 3) float linear radiance -> (F, H, W, 3) float32``.
    """
    if isinstance(field, KernelField):
        plan = prepare_render(field)
        return lambda lights: render_batch(field, lights, batch=batch, plan=plan)
    from stages.smooth import SmoothField, render_smooth_batch

    if not isinstance(field, SmoothField):
        raise InputError(f"field: expected a KernelField or SmoothField, got {type(field).__name__}")
    return lambda lights: render_smooth_batch(field, lights, batch=batch)
