"""Per-pixel kernel subdivision (paper §5.1-5.2) for a tile or a whole image.

Every pixel starts from one kernel covering the map (or from an earlier fit's
layout: progressive refinement) and repeatedly splits a kernel into two equal
halves (halves differ by one pixel on odd sides), keeping the direction with the
lower NNLS residual, until K kernels, the tolerance, or the held-out frames stop it.
One layout per pixel, weights per channel.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from stages.errors import InputError, check_array
from stages.field import KernelField
from stages.fit import _kernels
from stages.fit.correction import correct_dense
from stages.fit.params import FitParams, TileFit
from stages.fit.weighting import frame_weights as _frame_weights
from stages.fit.weighting import weights_from_energy
from stages.latlong import check_latlong_shape
from stages.sat import corner_major_sat
from stages.tables import MEMORY, TableSpace

#: A rectangle sum whose magnitude is below this many ulps of the frame's largest
#: SAT value is cancellation noise and counts as exactly 0 (an always-black rectangle
#: far from the SAT's origin next to a 1e5 sun).
CANCELLATION_ULPS = 16.0


class Problem(NamedTuple):
    """Arrays of one tile's fit, as the compiled kernels take them."""

    sat: np.ndarray        # (h+1, w+1, N, 3) float64 corner-major SAT
    obs: np.ndarray        # (N, th, tw, 3) float32
    mask: np.ndarray       # (th, tw) bool
    order: np.ndarray      # (N,) int64, training frames first
    ranges: np.ndarray     # (3,) int64: training frames order[0:r1], held out order[r1:r2]
    fw: np.ndarray         # (N,) float64 row factors
    thr: np.ndarray        # (N, 3) float64 cancellation thresholds
    sat_fit: np.ndarray    # (h+1, w+1, 3, N) float64: sat * fw, frames in ``order``
    thr_fit: np.ndarray    # (3, N) float64: thr * fw in the same layout


def _validation_order(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    n_val = int(round(fraction * n)) if fraction > 0 else 0
    if fraction > 0:
        n_val = min(max(n_val, 1), n - 1)
    if n_val == 0:
        return np.arange(n, dtype=np.int64), np.array([0, n, n], dtype=np.int64)
    perm = np.random.default_rng(seed).permutation(n)
    order = np.concatenate([np.sort(perm[n_val:]), np.sort(perm[:n_val])]).astype(np.int64)
    return order, np.array([0, n - n_val, n], dtype=np.int64)


class PreparedLights(NamedTuple):
    """What :func:`prepare` derives from the lights alone: the same for every tile of a fit
    (:func:`prepare_lights`), so a tiled fit prepares it once."""

    sat: np.ndarray        # (h+1, w+1, N, 3) float64 corner-major SAT
    order: np.ndarray      # (N,) int64, training frames first
    ranges: np.ndarray     # (3,) int64
    fw: np.ndarray         # (N,) float64 row factors
    thr: np.ndarray        # (N, 3) float64 cancellation thresholds
    sat_fit: np.ndarray    # (h+1, w+1, 3, N) float64: sat * fw, frames in ``order``
    thr_fit: np.ndarray    # (3, N) float64


def prepare_lights(sat_cm, params: FitParams, frame_weights=None,
                   space: TableSpace = MEMORY) -> PreparedLights:
    """Validate the lights of :func:`fit_tile` and lay them out for the kernels.

    Parameters
    ----------
    sat_cm : (h+1, w+1, N, 3) float64 corner-major SATs (:func:`stages.sat.corner_major_sat`).
    params : FitParams
    frame_weights : (N,) float64 >= 0, optional (default from ``params.frame_weighting``).
    space : TableSpace, where the weighted, reordered copy ``sat_fit`` lives (as big as
        the SATs: on disk in a fit from the training stack).
    """
    sat = check_array("sat_cm", sat_cm, ndim=4, last=3)
    hp1, wp1, n, _ = sat.shape
    check_latlong_shape("sat_cm (map of h+1 x w+1 corners)", (hp1 - 1, wp1 - 1, 3))
    if isinstance(sat_cm, np.ndarray) and sat_cm.dtype == np.float64 and sat_cm.flags.c_contiguous:
        sat = sat_cm  # itself, not a view: a table mapped from disk pickles as its path
    else:
        sat = np.ascontiguousarray(sat, dtype=np.float64)
    if frame_weights is None:
        fw = weights_from_energy(sat[-1, -1].mean(axis=-1), params.frame_weighting)
    else:
        fw = check_array("frame_weights", frame_weights, ndim=1, finite=True).astype(np.float64)
        if fw.shape != (n,) or (fw < 0).any():
            raise InputError(f"frame_weights: expected ({n},) values >= 0, got {fw.shape}")
    peak = np.maximum(np.abs(sat[-1]).max(axis=0), np.abs(sat[:, -1]).max(axis=0))
    thr = CANCELLATION_ULPS * np.finfo(np.float64).eps * peak
    order, ranges = _validation_order(n, params.validation_fraction, params.seed)
    fw_fit = fw[order]
    rows = (sat[r][:, order, :].transpose(0, 2, 1) * fw_fit for r in range(hp1))  # row by row
    sat_fit = space.rows("sat_fit", rows, (hp1, wp1, 3, n), np.float64)
    thr_fit = np.ascontiguousarray((thr[order] * fw_fit[:, None]).T)
    return PreparedLights(sat, order, ranges, np.ascontiguousarray(fw), np.ascontiguousarray(thr),
                          sat_fit, thr_fit)


def prepare(sat_cm, observations, mask, params: FitParams, frame_weights=None,
            lights: PreparedLights | None = None) -> Problem:
    """Validate the inputs of :func:`fit_tile` and lay them out for the kernels
    (``lights``: :func:`prepare_lights` of ``sat_cm`` done already)."""
    if lights is None:
        lights = prepare_lights(sat_cm, params, frame_weights)
    elif not isinstance(lights, PreparedLights):
        raise InputError(f"lights: expected PreparedLights, got {type(lights).__name__}")
    n = lights.sat.shape[2]
    obs = check_array("observations", observations, ndim=4, last=3, finite=True)
    if obs.shape[0] != n:
        raise InputError(f"observations: expected {n} frames to match sat_cm, got {obs.shape[0]}")
    obs = np.ascontiguousarray(obs, dtype=np.float32)
    th, tw = obs.shape[1:3]
    if mask is None:
        mask = np.ones((th, tw), dtype=bool)
    mask = check_array("mask", mask, ndim=2)
    if mask.shape != (th, tw) or mask.dtype != np.bool_:
        raise InputError(f"mask: expected ({th}, {tw}) bool, got {mask.shape} {mask.dtype}")
    return Problem(lights.sat, obs, np.ascontiguousarray(mask), lights.order, lights.ranges,
                   lights.fw, lights.thr, lights.sat_fit, lights.thr_fit)


def _init_arrays(init: KernelField | None, th: int, tw: int, h: int, w: int, kernels: int):
    if init is None:
        return np.zeros(th * tw + 1, np.int64), np.zeros((0, 4), np.int64)
    if not isinstance(init, KernelField):
        raise InputError(f"init: expected a KernelField, got {type(init).__name__}")
    if (init.height, init.width, init.map_height, init.map_width) != (th, tw, h, w):
        raise InputError(
            f"init: field of {init.width}x{init.height} pixels over {init.map_width}x"
            f"{init.map_height} maps does not match the tile {tw}x{th} over {w}x{h}")
    r = init.rects.astype(np.int64)
    if len(r) and ((r[:, 0] < 0) | (r[:, 1] > h) | (r[:, 0] >= r[:, 1])
                   | (r[:, 2] < 0) | (r[:, 3] > w) | (r[:, 2] >= r[:, 3])).any():
        raise InputError(f"init: rectangles must be non-empty and inside the {w}x{h} map")
    most = int(np.diff(init.offsets).max(initial=0))
    if most > kernels:
        raise InputError(f"init: a pixel has {most} kernels, more than kernels={kernels}")
    return init.offsets, r


def dense_to_field(prob: Problem, rects, weights, counts) -> KernelField:
    """Compact the per-pixel dense outputs ``(P, K, ...)`` into a CSR KernelField."""
    th, tw = prob.mask.shape
    keep = np.arange(rects.shape[1])[None, :] < counts[:, None]
    offsets = np.zeros(th * tw + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    return KernelField(th, tw, prob.sat.shape[0] - 1, prob.sat.shape[1] - 1, offsets,
                       np.ascontiguousarray(rects[keep], dtype=np.int32),
                       np.ascontiguousarray(weights[keep], dtype=np.float32))


def fit_tile(sat_cm: np.ndarray | None, observations: np.ndarray, mask: np.ndarray | None,
             params: FitParams, *, init: KernelField | None = None,
             frame_weights: np.ndarray | None = None,
             lights: PreparedLights | None = None) -> TileFit:
    """Fit the kernels of one tile of pixels (paper §5.2, then §5.3 if enabled).

    Parameters
    ----------
    sat_cm : (h+1, w+1, N, 3) float64
        Corner-major summed-area tables of the N training lights
        (:func:`stages.sat.corner_major_sat`), lat-long maps of h x 2h.
    observations : (N, th, tw, 3) float32
        Linear radiance of the tile's pixels in each frame (finite).
    mask : (th, tw) bool or None
        True = fit; False = the pixel gets no kernels. None = all True.
    params : FitParams
    init : KernelField of this tile, optional
        Progressive refinement: start every pixel from this layout (its weights are
        re-solved on the given frames) and keep splitting while above tolerance.
    frame_weights : (N,) float64 >= 0, optional
        Row factors; default from ``params.frame_weighting`` and the SAT totals.
    lights : PreparedLights, optional
        :func:`prepare_lights` of the lights, done once for every tile of a fit (then
        ``sat_cm`` and ``frame_weights`` are not used).

    Returns
    -------
    TileFit
        ``field`` (th x tw pixels) and ``error`` (th, tw) float32, the relative
        residual over all frames (weighted) and channels.
    """
    if not isinstance(params, FitParams):
        raise InputError(f"params: expected FitParams, got {type(params).__name__}")
    prob = prepare(sat_cm, observations, mask, params, frame_weights, lights)
    th, tw = prob.mask.shape
    rects, weights, counts, err = subdivide(prob, params, init)
    if params.spatial_correction:
        correct_dense(prob, params, rects, weights, counts, err)
    return TileFit(dense_to_field(prob, rects, weights, counts), err.reshape(th, tw))


def subdivide(prob: Problem, params: FitParams, init: KernelField | None = None):
    """The subdivision of every pixel of a prepared tile (no spatial correction).

    Returns dense ``(rects (P, K, 4) int32, weights (P, K, 3) float32,
    counts (P,) int64, error (P,) float32)``; pixel p's kernels are the first
    ``counts[p]`` entries.
    """
    th, tw = prob.mask.shape
    h, w = prob.sat.shape[0] - 1, prob.sat.shape[1] - 1
    k = int(params.kernels)
    init_offsets, init_rects = _init_arrays(init, th, tw, h, w, k)
    p = th * tw
    rects = np.zeros((p, k, 4), np.int32)
    weights = np.zeros((p, k, 3), np.float32)
    counts = np.zeros(p, np.int64)
    err = np.zeros(p, np.float32)
    _kernels._fit_tile(prob.sat_fit, prob.obs, prob.mask, prob.order, prob.ranges, prob.fw,
                       prob.thr_fit, k, params.split == "exhaustive", float(params.tolerance),
                       init_offsets, init_rects, rects, weights, counts, err,
                       numba.get_num_threads())
    return rects, weights, counts, err


def fit_field(lights: np.ndarray, images: np.ndarray, params: FitParams, *,
              mask: np.ndarray | None = None, init: KernelField | None = None) -> TileFit:
    """Fit a whole image as one tile in this process (paper §5).

    Parameters
    ----------
    lights : (N, h, 2h, 3) float, linear radiance lat-long training maps.
    images : (N, H, W, 3) float, the scene under each light.
    params : FitParams
    mask : (H, W) bool, optional (True = fit).
    init : KernelField (H x W over h x 2h), optional: progressive refinement.

    Returns
    -------
    TileFit of the H x W image.
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    check_latlong_shape("lights", lights.shape)
    images = check_array("images", images, ndim=4, last=3)
    if images.shape[0] != lights.shape[0]:
        raise InputError(
            f"images: expected {lights.shape[0]} frames to match lights, got {images.shape[0]}")
    sat_cm = corner_major_sat(lights)
    fw = _frame_weights(lights, params.frame_weighting)
    return fit_tile(sat_cm, images, mask, params, init=init, frame_weights=fw)
