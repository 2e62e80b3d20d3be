"""The whole smooth fit (issue 10): the shared part once, then every tile of pixels.

:func:`shared_fit` computes what every pixel shares (lambda, the basis, the residual cut
of the sharp refinement) from the lights' :func:`sky_tables`, the image Grams and a fixed
sample of pixels (:func:`sample_index`), none of which needs the training stack in
memory; :func:`fit_pixels` then fits one tile (coefficients, training error, sharp
pixels) with nothing but the shared part and the tile's own observations, so tiles may
run anywhere (:mod:`pipeline.fitting`). :func:`fit_shared` and :func:`fit_smooth` do the
same from stacks in memory.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape
from stages.smooth.diagnostics import pixel_error
from stages.smooth.grid import CellGrid, cell_grid, cell_integrals
from stages.smooth.model import (SmoothBasis, SmoothField, fit_basis, fold_labels, image_gram,
                                 pixel_coefficients, pixel_fit)
from stages.smooth.neighbours import share_evidence
from stages.smooth.params import SmoothParams
from stages.smooth.sharp import (CUT_SAMPLE, SharpPixels, TrainingTexels, concatenate_sharp,
                                 no_sharp_pixels, refine_sharp, sharp_cut, training_texels)
from stages.tables import MEMORY, TableSpace, counted


@dataclass(frozen=True)
class SharedFit:
    """What every tile of a smooth fit needs besides its own observations.

    Attributes
    ----------
    basis : SmoothBasis (with its ``sharp_cut``).
    cells : (N, n_cells, 3) float64 cell integrals of the training lights.
    texels : TrainingTexels of the training lights, or None when the sharp refinement is off.
    params : SmoothParams
    """

    basis: SmoothBasis
    cells: np.ndarray
    texels: TrainingTexels | None
    params: SmoothParams


@dataclass(frozen=True)
class SkyTables:
    """What the smooth fit needs of the training skies (nothing else of them is held).

    Attributes
    ----------
    grid : CellGrid of the maps' size.
    cells : (N, n_cells, 3) float64 cell integrals.
    texels : TrainingTexels, or None when the sharp refinement is off.
    """

    grid: CellGrid
    cells: np.ndarray
    texels: TrainingTexels | None


#: Bytes the pixel sample of :func:`sample_index` may take (it holds every training frame,
#: and the shared fit makes float64 work arrays of it): the whole 20000 pixels up to 419
#: frames, 4793 at 1750 (a few thousand pixels still pin the cut's quantile).
SAMPLE_BYTES = 96 * 2 ** 20


def sky_tables(lights: Iterable[np.ndarray], n: int, map_height: int, params: SmoothParams,
               groups: np.ndarray | None = None, space: TableSpace = MEMORY) -> SkyTables:
    """Cell integrals and texel tables of the training lights, in one pass, a map at a time.

    Parameters
    ----------
    lights : N finite (h, 2h, 3) float lat-long maps (an (N, h, 2h, 3) array, or maps
        streamed from disk).
    n : N.
    map_height : h.
    params : SmoothParams
    groups : (N,) int, optional, time block (day) of each frame: the texel tables' folds.
    space : TableSpace, where the texel tables live (:func:`training_texels`).
    """
    grid = cell_grid(map_height, params)
    cells = np.empty((n, grid.n_cells, 3))

    def checked() -> Iterator[np.ndarray]:
        for i, light in enumerate(counted(lights, n, (map_height, 2 * map_height, 3), "lights")):
            light = check_array(f"lights[{i}]", light, ndim=3, last=3, finite=True)
            cells[i] = cell_integrals(light[None], grid)[0]
            yield light

    texels = None
    if params.sharp_window:
        texels = training_texels(checked(), grid, fold_labels(n, groups, params.cv_blocks), space)
    else:
        for _ in checked():
            pass
    return SkyTables(grid, cells, texels)


def sample_index(mask: np.ndarray | None, shape: tuple[int, int], n_frames: int) -> np.ndarray:
    """Flat indices of the pixels sampled for the sharp cut and lambda's second choice.

    Up to :data:`stages.smooth.sharp.CUT_SAMPLE` fitted pixels, evenly in raster order,
    fewer when their ``n_frames`` values would pass :data:`SAMPLE_BYTES` (float32 RGB).

    Returns
    -------
    (k,) int64, increasing.
    """
    h, w = shape
    fitted = np.flatnonzero(np.ones(h * w, bool) if mask is None else np.asarray(mask, bool).ravel())
    k = max(1, min(CUT_SAMPLE, SAMPLE_BYTES // (12 * max(n_frames, 1))))
    if len(fitted) > k:
        fitted = np.unique(fitted[np.linspace(0, len(fitted) - 1, k).astype(np.int64)])
    return fitted.astype(np.int64)


def fit_shared(lights: np.ndarray, images: np.ndarray, params: SmoothParams, *,
               gram: np.ndarray | None = None, mask: np.ndarray | None = None,
               groups: np.ndarray | None = None, basis: SmoothBasis | None = None,
               progress: Callable[[str], None] | None = None) -> SharedFit:
    """The shared part of a smooth fit from stacks in memory (:func:`shared_fit` of their
    :func:`sky_tables`, image Grams and pixel sample).

    Parameters
    ----------
    lights : (N, h, 2h, 3) finite float, the training maps.
    images : (N, H, W, 3) float, the training images.
    params : SmoothParams
    gram : (3, N, N) float64 image Grams of the fitted pixels (:func:`image_gram`),
        computed here when None.
    mask : (H, W) bool, optional, True = fitted pixel.
    groups : (N,) int, optional, time block (day) of each frame.
    basis : SmoothBasis, optional, a basis already fitted (a resumed fit): only the
        lights' tables are rebuilt.
    progress : callable(str), optional.
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    h, _ = check_latlong_shape("lights", lights.shape)
    tables = sky_tables(lights, len(lights), h, params, groups)
    if basis is not None:
        return SharedFit(basis, tables.cells, tables.texels, params)
    gram = image_gram(images, mask) if gram is None else gram
    n = images.shape[0]
    index = sample_index(mask, images.shape[1:3], n)
    sample = np.ascontiguousarray(images.reshape(n, -1, 3)[:, index][:, None])
    return shared_fit(tables, gram, sample, params, groups=groups, progress=progress)


def shared_fit(tables: SkyTables, gram: np.ndarray, sample: np.ndarray, params: SmoothParams, *,
               groups: np.ndarray | None = None,
               progress: Callable[[str], None] | None = None) -> SharedFit:
    """The shared part of a smooth fit (lambda, basis, the sharp refinement's cut).

    With the sharp refinement on and lambda cross-validated, lambda is chosen twice:
    first on every fitted pixel, then (once the residual cut is known) on the pixels the
    smooth model is meant for: the sampled pixels less the sharp candidates, whose
    held-out error would otherwise decide lambda (mirror pixels dominate it); the basis
    itself always comes from the Grams of every fitted pixel, and is fitted again only
    when the second choice moves lambda.

    Parameters
    ----------
    tables : SkyTables of the N training lights (:func:`sky_tables`).
    gram : (3, N, N) float64 image Grams of the fitted pixels (:func:`image_gram`, summed
        over tiles).
    sample : (N, 1, k, 3) float, the fitted pixels of :func:`sample_index`.
    params : SmoothParams
    groups : (N,) int, optional, time block (day) of each frame.
    progress : callable(str), optional.
    """
    basis = fit_basis(tables.cells, gram, params, grid=tables.grid, groups=groups, progress=progress)
    if params.sharp_window:
        basis = _with_sharp_cut(basis, tables, gram, sample, params, groups, progress)
    return SharedFit(basis, tables.cells, tables.texels, params)


def _with_sharp_cut(basis, tables, gram, sample, params, groups, progress) -> SmoothBasis:
    error, lit = _sample_error(basis, tables.cells, sample)
    cut = sharp_cut(error[lit], params)
    if params.lam is None and np.isfinite(cut):
        smooth_pixels = error <= cut
        if smooth_pixels.any():
            _say(progress, f"smooth fit: lambda again without the {int((~smooth_pixels).sum())} of "
                           f"{smooth_pixels.size} sampled pixels that are sharp candidates")
            again = fit_basis(tables.cells, gram, params, grid=tables.grid, groups=groups,
                              progress=progress, cv_gram=image_gram(sample, smooth_pixels[None]),
                              previous=basis)
            if again.lam != basis.lam:
                error, lit = _sample_error(again, tables.cells, sample)
                cut = sharp_cut(error[lit], params)
            basis = again
    return replace(basis, sharp_cut=cut)


def _sample_error(basis: SmoothBasis, cells: np.ndarray, sample: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(k,) training residual of each sampled pixel, and (k,) bool whether it is lit."""
    _, scale, error = pixel_fit(basis, cells, sample)
    return error[0], scale > 0


def _say(progress, message: str) -> None:
    if progress is not None:
        progress(message)


def fit_pixels(shared: SharedFit, images: np.ndarray, mask: np.ndarray | None = None,
               crop: tuple[int, int, int, int] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, SharpPixels]:
    """One tile of a smooth fit.

    Parameters
    ----------
    shared : SharedFit
    images : (N, h, w, 3) float, the tile (and its halo) under the N training lights.
    mask : (h, w) bool, optional, True = fitted pixel.
    crop : (row0, row1, col0, col1), optional, the tile inside ``images``: the prior
        across pixels (``params.neighbours``) sees the whole window, the rest (and the
        result) the tile alone; default the whole window.

    Returns
    -------
    coeffs : (h*w, 3, r) float16, scale : (h*w,) float32 (:func:`pixel_coefficients`, then
        :func:`stages.smooth.neighbours.share_evidence`), of the cropped tile's h x w pixels,
    error : (h, w) float32 training residual (:func:`stages.smooth.model.pixel_fit` in one
        pass with the coefficients, or :func:`pixel_error` of the shared ones; of the refined
        prediction at sharp pixels),
    sharp : SharpPixels with tile-local indices.
    """
    if not isinstance(shared, SharedFit):
        raise InputError(f"shared: expected a SharedFit, got {type(shared).__name__}")
    if shared.params.neighbours:
        # the prior moves the coefficients after they are fitted: their residual comes after
        coeffs, scale = pixel_coefficients(shared.basis, images, mask)
        coeffs, scale = share_evidence(coeffs, scale, images.shape[1:3], shared.params.neighbours)
        if crop is not None:
            images, mask, coeffs, scale = _cropped(crop, images, mask, coeffs, scale)
        error = pixel_error(shared.basis, shared.cells, images, coeffs, scale, mask)
    else:
        if crop is not None:
            images, mask = _window_crop(crop, images, mask)
        coeffs, scale, error = pixel_fit(shared.basis, shared.cells, images, mask)
    if not shared.params.sharp_window:
        return coeffs, scale, error, no_sharp_pixels(0)
    sharp, refined = refine_sharp(shared.basis, shared.cells, shared.texels, images, coeffs, scale,
                                  error, shared.params)
    error.reshape(-1)[sharp.pixels] = refined
    return coeffs, scale, error, sharp


def _cropped(crop, images, mask, coeffs, scale):
    """The tile ``crop`` = (row0, row1, col0, col1) of a window's images, mask and pixels."""
    r0, r1, c0, c1 = crop
    h, w = images.shape[1:3]
    keep = (np.arange(h)[:, None] >= r0) & (np.arange(h)[:, None] < r1) \
        & (np.arange(w)[None, :] >= c0) & (np.arange(w)[None, :] < c1)
    flat = keep.ravel()
    return (*_window_crop(crop, images, mask), coeffs[flat], scale[flat])


def _window_crop(crop, images, mask):
    """The tile ``crop`` = (row0, row1, col0, col1) of a window's images and mask."""
    r0, r1, c0, c1 = crop
    return images[:, r0:r1, c0:c1], None if mask is None else mask[r0:r1, c0:c1]


def fit_smooth(lights: np.ndarray, images: np.ndarray, params: SmoothParams, *,
               mask: np.ndarray | None = None, groups: np.ndarray | None = None,
               progress: Callable[[str], None] | None = None) -> tuple[SmoothField, SmoothBasis]:
    """The whole smooth fit in one process.

    Parameters
    ----------
    lights : (N, h, 2h, 3) finite float, linear radiance lat-long training maps.
    images : (N, H, W, 3) float, the scene under each light.
    params : SmoothParams
    mask : (H, W) bool, optional, True = fit this pixel.
    groups : (N,) int, optional, time block (day) of each frame for cross-validation.
    progress : callable(str), optional.

    Returns
    -------
    (SmoothField of the H x W image, its SmoothBasis).
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    images = check_array("images", images, ndim=4, last=3)
    if images.shape[0] != lights.shape[0]:
        raise InputError(f"images: expected {lights.shape[0]} frames to match lights, "
                         f"got {images.shape[0]}")
    shared = fit_shared(lights, images, params, mask=mask, groups=groups, progress=progress)
    coeffs, scale, _, sharp = fit_pixels(shared, images, mask)
    if params.sharp_window:
        _say(progress, f"smooth fit: {sharp.count} pixels refined at texel resolution")
    return assemble_field(shared.basis, images.shape[1], images.shape[2], coeffs, scale,
                          [sharp], params.sharp_window), shared.basis


def assemble_field(basis: SmoothBasis, height: int, width: int, coeffs: np.ndarray,
                   scale: np.ndarray, sharp: list[SharpPixels], window: int) -> SmoothField:
    """A SmoothField from its basis, every pixel's coefficients and the sharp pixels of
    its tiles (image indices) refined in windows of ``window`` texels (0: refinement off)."""
    grid: CellGrid = basis.grid
    return SmoothField(height=height, width=width, map_height=grid.map_height,
                       map_width=grid.map_width, grid=grid, basis=basis.basis, coeffs=coeffs,
                       scale=scale, lam=basis.lam,
                       sharp=concatenate_sharp(sharp, window) if window else None)
