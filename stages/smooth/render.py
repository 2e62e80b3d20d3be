"""Relighting a smooth field (issue 10, item 6).

Each new light is projected once onto the shared basis, ``v_c = V' l_c`` with ``l_c``
the light's cell integrals (radiance x sr, float64 summed-area tables); every pixel's
value is then ``max(0, C_{p,c} . v_c)``, and a sequence of lights is one matrix
product per channel. The field's float16 coefficients are widened to float32 once per
field (:func:`prepare_smooth_render`, pass ``plan=``), not once per frame.

Lights of another lat-long size than the training maps are resampled to the grid's
size with :func:`stages.latlong.resample_latlong` (area resampling in solid-angle
measure, which keeps the power of every row and column band, hence of every cell),
so a 1024x512 map relights a field fitted on 512x256 maps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from stages.errors import InputError, check_array, plan_for
from stages.latlong import check_latlong_shape, resample_latlong
from stages.smooth._half import from_half
from stages.smooth.grid import CellGrid, cell_integrals
from stages.smooth.model import SmoothBasis, SmoothField
from stages.smooth.sharp import FASTMATH, apply_sharp, texel_powers

_PIXEL_CHUNK = 16384   # pixels whose float16 coefficients are widened at once
_RENDER_CHUNK = 4096   # pixels per parallel work item of the fused render
_PRODUCT_CHUNK = 16384  # pixels per BLAS product (keeps the (frames, pixels) block in cache)
#: Batches of at most this many frames take the fused one-pass kernel, larger ones BLAS
#: products (measured at 1024x768, r=50: 39 against 24 frames/s for one frame, 35 against
#: 62 for 32 frames).
_FUSED_FRAMES = 4


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH)
def _render(coeffs, v, out, counts, chunk):
    """out[f, p, c] = max(0, coeffs[c, p] . v[f, c]); counts[k, f] += the clipped values of
    frame f in pixel chunk k. One pass over the coefficients per batch of frames."""
    n_pix, rank = coeffs.shape[1], coeffs.shape[2]
    n_frames = v.shape[0]
    for k in numba.prange(counts.shape[0]):
        for p in range(k * chunk, min(n_pix, (k + 1) * chunk)):
            for c in range(3):
                for f in range(n_frames):
                    acc = np.float32(0.0)
                    for j in range(rank):
                        acc += coeffs[c, p, j] * v[f, c, j]
                    if acc < 0:
                        counts[k, f] += 1
                        acc = np.float32(0.0)
                    out[f, p, c] = acc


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


@dataclass(frozen=True)
class SmoothRenderPlan:
    """A smooth field's coefficients widened for relighting (built by :func:`prepare_smooth_render`).

    Attributes
    ----------
    field : SmoothField, the field it was built from.
    coeffs : (3, height * width, r) float32, per channel the pixels' coefficients
        ``coeffs * scale`` (12 r bytes per pixel: 600 B at r = 50).
    """

    field: SmoothField
    coeffs: np.ndarray


def prepare_smooth_render(field: SmoothField) -> SmoothRenderPlan:
    """Widen a field's float16 coefficients once, for :func:`render_smooth` and
    :func:`render_smooth_batch` (``plan=``): the conversion costs about as much as a
    batch of products, so it is paid once per field, not once per frame."""
    if not isinstance(field, SmoothField):
        raise InputError(f"field: expected a SmoothField, got {type(field).__name__}")
    n_pix = field.height * field.width
    out = np.empty((3, n_pix, field.rank), dtype=np.float32)
    for p0 in range(0, n_pix, _PIXEL_CHUNK):
        p1 = min(p0 + _PIXEL_CHUNK, n_pix)
        block = from_half(field.coeffs[p0:p1], field.scale[p0:p1, None, None])
        out[:, p0:p1] = block.transpose(1, 0, 2)
    return SmoothRenderPlan(field, out)


def render_smooth_batch(field: SmoothField, lights: np.ndarray, *, batch: int = 16,
                        negatives: np.ndarray | None = None,
                        plan: SmoothRenderPlan | None = None) -> np.ndarray:
    """Relight a smooth field under a sequence of lights.

    Parameters
    ----------
    field : SmoothField
    lights : (F, h, 2h, 3) finite float lat-long maps (any size, see :func:`project_lights`).
    batch : int, frames per matrix product (bounds the (batch, pixels) temporaries).
    negatives : (F,) int64 array, optional, receives per frame how many values
        (pixels x channels) came out negative and were clipped to 0.
    plan : SmoothRenderPlan of this field, optional (built here if None: for many calls,
        build it once with :func:`prepare_smooth_render`).

    Returns
    -------
    (F, H, W, 3) float32, ``max(0, C_p . v)``, refined where the field has sharp pixels
    (:func:`stages.smooth.sharp.apply_sharp`); masked pixels 0.
    """
    if not isinstance(field, SmoothField):
        raise InputError(f"field: expected a SmoothField, got {type(field).__name__}")
    arr = check_array("lights", lights, ndim=4, last=3)
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise InputError(f"batch: expected a positive integer, got {batch!r}")
    n_frames = arr.shape[0]
    if negatives is not None and (not isinstance(negatives, np.ndarray) or negatives.shape != (n_frames,)
                                  or negatives.dtype != np.int64):
        raise InputError(f"negatives: expected a ({n_frames},) int64 array, got "
                         f"{getattr(negatives, 'dtype', type(negatives).__name__)} "
                         f"{getattr(negatives, 'shape', '')}")
    stack = _on_grid(field.grid, arr)
    out = render_projected(field, np.ascontiguousarray(_project(field, stack)),
                           lambda f0, f1: texel_powers(stack[f0:f1], field.grid),
                           batch=batch, plan=plan, counts=negatives)
    return out.reshape(n_frames, field.height, field.width, 3)


def render_projected(field: SmoothField, v: np.ndarray, texels: Callable[[int, int], np.ndarray],
                     *, batch: int = 16, plan: SmoothRenderPlan | None = None,
                     counts: np.ndarray | None = None) -> np.ndarray:
    """Relight a smooth field under lights already projected on its basis.

    Parameters
    ----------
    field : SmoothField
    v : (F, 3, r) float32, the lights' coordinates (:func:`project_lights`).
    texels : ``texels(f0, f1)`` gives the (f1 - f0, band, 2h, 3) float32 texel powers of
        lights f0..f1 (:func:`stages.smooth.sharp.texel_powers`); called only when the
        field has sharp pixels, a batch at a time.
    batch : frames per pass.
    plan : SmoothRenderPlan of this field, optional.
    counts : (F,) int64, optional, receives the values clipped at 0 per frame.

    Returns
    -------
    (F, H * W, 3) float32.
    """
    coeffs = plan_for(field, plan, SmoothRenderPlan, prepare_smooth_render).coeffs
    n_frames = v.shape[0]
    n_pix = field.height * field.width
    out = np.empty((n_frames, n_pix, 3), dtype=np.float32)
    clipped = np.zeros(n_frames, dtype=np.int64)
    chunk_counts = np.zeros((-(-n_pix // _RENDER_CHUNK), _FUSED_FRAMES), np.int64)
    for f0 in range(0, n_frames, batch):
        f1 = min(f0 + batch, n_frames)
        if f1 - f0 <= _FUSED_FRAMES:  # one pass, no temporaries: reading the coefficients is the cost
            chunk_counts[:] = 0
            _render(coeffs, v[f0:f1], out[f0:f1], chunk_counts[:, :f1 - f0], _RENDER_CHUNK)
            clipped[f0:f1] = chunk_counts[:, :f1 - f0].sum(axis=0)
            continue
        for p0 in range(0, n_pix, _PRODUCT_CHUNK):  # many frames: BLAS products win
            p1 = min(p0 + _PRODUCT_CHUNK, n_pix)
            for c in range(3):
                values = v[f0:f1, c] @ coeffs[c, p0:p1].T                # (frames, pixels)
                clipped[f0:f1] += np.count_nonzero(values < 0, axis=1)
                np.maximum(values, 0.0, out=values)
                out[f0:f1, p0:p1, c] = values
    if field.sharp is not None and field.sharp.count:
        for f0 in range(0, n_frames, batch):
            f1 = min(f0 + batch, n_frames)
            apply_sharp(field.sharp, texels(f0, f1), out[f0:f1])
    if counts is not None:
        counts[:] = clipped
    return out


def render_smooth(field: SmoothField, light: np.ndarray, *,
                  plan: SmoothRenderPlan | None = None) -> np.ndarray:
    """Relight a smooth field under one lat-long light.

    Parameters
    ----------
    field : SmoothField
    light : (h, 2h, 3) finite float, linear radiance (any size, see :func:`project_lights`).
    plan : SmoothRenderPlan of this field, optional (see :func:`render_smooth_batch`).

    Returns
    -------
    (H, W, 3) float32.
    """
    arr = check_array("light", light, ndim=3, last=3)
    return render_smooth_batch(field, arr[None], plan=plan)[0]
