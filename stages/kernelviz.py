"""Pictures and statistics of kernel layouts (paper §7, Figure 8 and Table 1).

Figure 8 shows, for chosen scene points, the kernel layout on the lat-long map after
1, 2, 3, 4, 5, 10, 20 and 24 subdivisions, grey level = weight (white highest).
:func:`layout_image` draws one layout, :func:`subdivision_strip` a row of them, and
:func:`subdivision_history` produces the layouts by refitting one pixel with
K = steps + 1 kernels (the energy split is greedy, so the fit with K kernels is the
path's K-th step). Table 1's statistics are :func:`kernel_statistics`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import matplotlib
import numpy as np

from stages.errors import InputError, check_array
from stages.field import KernelField
from stages.tonemap import apply_operator, exposure_from_statistics

#: The subdivision counts the paper's Figure 8 shows (layouts of steps + 1 kernels).
PAPER_SUBDIVISIONS = (1, 2, 3, 4, 5, 10, 20, 24)
#: Colour of kernel outlines in layout pictures (display RGB).
OUTLINE_RGB = (0.85, 0.15, 0.1)


def _check_layout(rects: np.ndarray, weights: np.ndarray, map_height: int) -> tuple[np.ndarray, np.ndarray]:
    rects = check_array("rects", rects, ndim=2, last=4).astype(np.int64)
    weights = check_array("weights", weights, ndim=2, last=3, finite=True).astype(np.float64)
    if len(rects) != len(weights):
        raise InputError(f"rects/weights: {len(rects)} rectangles but {len(weights)} weights")
    h, w = map_height, 2 * map_height
    if rects.size and (rects[:, 0].min() < 0 or rects[:, 1].max() > h or rects[:, 2].min() < 0
                       or rects[:, 3].max() > w or (rects[:, 1] <= rects[:, 0]).any()
                       or (rects[:, 3] <= rects[:, 2]).any()):
        raise InputError(f"rects: expected non-empty rectangles inside the {w}x{h} map")
    return rects, weights


def faint_background(latlong: np.ndarray) -> np.ndarray:
    """A display copy of an HDR map for drawing under kernels: exposed, Reinhard, in [0, 1].

    Returns
    -------
    (H, W, 3) float64 in [0, 1] (display-linear).
    """
    arr = check_array("background", latlong, ndim=3, last=3, finite=True)
    return apply_operator(arr, "reinhard", exposure=exposure_from_statistics(arr))


def layout_image(rects: np.ndarray, weights: np.ndarray, map_height: int, *,
                 background: np.ndarray | None = None, background_strength: float = 0.3,
                 outline: bool = True, scale: int = 1) -> np.ndarray:
    """Draw one pixel's kernel layout on the lat-long map, grey level = weight.

    Parameters
    ----------
    rects : (K, 4) int ``(row0, row1, col0, col1)``, half-open, inside the map.
    weights : (K, 3) non-negative RGB weights; the grey level is the mean over RGB,
        scaled so that the largest weight is white.
    map_height : int
        Map height H (width 2H).
    background : (H, 2H, 3) HDR map, optional
        Drawn faintly underneath (a training sky), via :func:`faint_background`.
    background_strength : float in [0, 1]
        Share of the background in the mix ``(1 - s) grey + s sky``.
    outline : bool
        Draw each kernel's border in :data:`OUTLINE_RGB`, one display pixel wide.
    scale : int
        Integer enlargement (nearest) before the outlines are drawn, so that small
        kernels of a small map stay visible.

    Returns
    -------
    (scale H, scale 2H, 3) float32 display-linear RGB in [0, 1].
    """
    rects, weights = _check_layout(rects, weights, map_height)
    h, w = map_height, 2 * map_height
    grey = np.zeros((h, w), dtype=np.float64)
    level = weights.mean(axis=1)
    top = level.max() if level.size else 0.0
    if top > 0:
        level = level / top
    for (r0, r1, c0, c1), g in zip(rects, level):
        grey[r0:r1, c0:c1] = g
    img = np.repeat(grey[:, :, None], 3, axis=2)
    if background is not None:
        if not 0 <= background_strength <= 1:
            raise InputError(f"background_strength: expected a value in [0, 1], got {background_strength}")
        bg = faint_background(background)
        if bg.shape != img.shape:
            raise InputError(f"background: expected shape {img.shape}, got {bg.shape}")
        img = (1 - background_strength) * img + background_strength * bg
    if isinstance(scale, bool) or int(scale) != scale or scale < 1:
        raise InputError(f"scale: expected a positive integer, got {scale!r}")
    if scale > 1:
        img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    if outline:
        colour = np.asarray(OUTLINE_RGB)
        for r0, r1, c0, c1 in rects * int(scale):
            img[r0, c0:c1] = colour
            img[r1 - 1, c0:c1] = colour
            img[r0:r1, c0] = colour
            img[r0:r1, c1 - 1] = colour
    return img.astype(np.float32)


def subdivision_strip(layouts: Sequence[tuple[np.ndarray, np.ndarray]], map_height: int, *,
                      background: np.ndarray | None = None, gap_px: int = 4,
                      background_strength: float = 0.3, scale: int = 1) -> np.ndarray:
    """One row of Figure 8: the layouts of successive subdivision steps side by side.

    Parameters
    ----------
    layouts : sequence of ``(rects (K, 4), weights (K, 3))``, e.g. from
        :func:`subdivision_history` or from a ``KernelField`` of one pixel per step.
    map_height : int
    background : (H, 2H, 3) HDR map drawn faintly under every panel, optional.
    gap_px : int
        White gap between panels.
    scale : int
        Enlargement of every panel (:func:`layout_image`).

    Returns
    -------
    (s H, n * s 2H + (n - 1) * gap_px, 3) float32 in [0, 1], s = ``scale``.
    """
    if not layouts:
        raise InputError("layouts: expected at least one (rects, weights) layout")
    panels = [layout_image(r, w, map_height, background=background,
                           background_strength=background_strength, scale=scale)
              for r, w in layouts]
    gap = np.ones((panels[0].shape[0], gap_px, 3), dtype=np.float32)
    parts = [panels[0]]
    for p in panels[1:]:
        parts += [gap, p]
    return np.concatenate(parts, axis=1)


def pixel_layout(field: KernelField, row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``(rects, weights)`` of one pixel of a field."""
    if not (0 <= row < field.height and 0 <= col < field.width):
        raise InputError(f"pixel ({row}, {col}): outside the {field.height}x{field.width} field")
    p = row * field.width + col
    s0, s1 = field.offsets[p], field.offsets[p + 1]
    return field.rects[s0:s1], field.weights[s0:s1]


def subdivision_history(lights: np.ndarray, observations: np.ndarray, params, *,
                        steps: Sequence[int] = PAPER_SUBDIVISIONS,
                        fit: Callable | None = None,
                        kernels_field: str = "kernels") -> list[tuple[np.ndarray, np.ndarray]]:
    """Kernel layouts of one pixel after each number of subdivisions in ``steps``.

    Refits the pixel with ``K = s + 1`` kernels for every ``s`` (spatial correction
    does not apply to a single pixel). With the greedy energy split and no early stop
    the fit with K kernels follows the same split path, so the layouts are the path's
    steps. A per-pixel stopping rule may end a fit with fewer kernels: that layout is
    then the one the pixel really uses.

    Parameters
    ----------
    lights : (n, H, 2H, 3) training maps.
    observations : (n, 3) the pixel's value in each training photograph.
    params : the fit's parameter dataclass (``stages.fit.FitParams``); a copy with
        ``kernels_field = s + 1`` is used per step.
    steps : increasing subdivision counts.
    fit : callable ``fit(lights, images (n, 1, 1, 3), params) -> TileFit``;
        default ``stages.fit.fit_field``.
    kernels_field : name of the kernel-count field of ``params``.

    Returns
    -------
    list of ``(rects (K, 4) int32, weights (K, 3) float32)``, one per step.
    """
    obs = check_array("observations", observations, ndim=2, last=3, finite=True)
    if fit is None:
        from stages.fit import fit_field as fit
    images = np.asarray(obs, dtype=np.float32)[:, None, None, :]
    out = []
    for s in steps:
        if int(s) < 0:
            raise InputError(f"steps: expected subdivision counts >= 0, got {s}")
        p = dataclasses.replace(params, **{kernels_field: int(s) + 1})
        result = fit(lights, images, p)
        out.append(pixel_layout(result.field, 0, 0))
    return out


def kernel_count_image(field: KernelField, city: np.ndarray | None = None, *,
                       colormap: str = "viridis", city_strength: float = 0.35,
                       max_kernels: int | None = None) -> np.ndarray:
    """Where the model spent its kernels: kernels per pixel, colour-mapped over the city.

    Parameters
    ----------
    field : KernelField
    city : (height, width, 3) HDR city image drawn underneath, optional.
    colormap : matplotlib colormap name (0 kernels = its low end).
    city_strength : share of the city image in the mix, in [0, 1].
    max_kernels : count mapped to the top of the colormap; default the field's maximum.

    Returns
    -------
    (height, width, 3) float32 display-linear RGB in [0, 1].
    """
    counts = field.kernels_per_pixel().astype(np.float64)
    top = float(max_kernels if max_kernels is not None else max(counts.max(), 1.0))
    try:
        cmap = matplotlib.colormaps[colormap]
    except KeyError as exc:
        raise InputError(f"colormap: unknown matplotlib colormap {colormap!r}") from exc
    img = cmap(np.clip(counts / top, 0, 1))[..., :3]
    if city is not None:
        bg = faint_background(city)
        if bg.shape != img.shape:
            raise InputError(f"city: expected shape {img.shape}, got {bg.shape}")
        img = (1 - city_strength) * img + city_strength * bg
    return img.astype(np.float32)


def kernel_energy(field: KernelField) -> np.ndarray:
    """Energy of every kernel, weight x area (paper Table 1): mean RGB weight x pixel count.

    Returns
    -------
    (M,) float64.
    """
    r = field.rects.astype(np.int64)
    area = (r[:, 1] - r[:, 0]) * (r[:, 3] - r[:, 2])
    return field.weights.astype(np.float64).mean(axis=1) * area


def kernel_statistics(field: KernelField, *,
                      energy_fractions: Sequence[float] = (0.99, 0.95)) -> dict[str, float]:
    """The kernel statistics of the paper's Table 1, as shares of all stored kernels.

    ``nonzero``: kernels with a non-zero weight (any channel). ``energy_99`` /
    ``energy_95`` (one key per fraction, ``energy_<percent>``): per pixel, the fewest of
    its kernels (largest energy first) that hold that fraction of the pixel's energy
    (weight x area), summed over pixels. Pixels without energy need none.

    Returns
    -------
    dict with ``kernels`` (total), ``pixels``, ``pixels_with_kernels``,
    ``mean_kernels_per_pixel`` (over pixels that have kernels), ``nonzero`` and
    ``energy_<p>`` in [0, 1] (0 for a field without kernels).
    """
    m = field.n_kernels
    counts = np.diff(field.offsets)
    stats: dict[str, float] = {
        "kernels": m,
        "pixels": field.height * field.width,
        "pixels_with_kernels": int(np.count_nonzero(counts)),
        "mean_kernels_per_pixel": float(m / max(np.count_nonzero(counts), 1)),
        "nonzero": float(np.count_nonzero((field.weights > 0).any(axis=1)) / m) if m else 0.0,
    }
    energy = kernel_energy(field)
    pixel = np.repeat(np.arange(counts.size), counts)
    order = np.lexsort((-energy, pixel))  # by pixel, then largest energy first
    total = np.bincount(pixel, weights=energy, minlength=counts.size)[pixel]
    # Energies as shares of their pixel's total, so one global cumsum stays exact
    # per pixel (each pixel's shares add up to 1, not to the field's energy).
    share = np.divide(energy[order], total, out=np.zeros(m), where=total > 0)
    cum = np.cumsum(share)
    seg_start = np.repeat(np.concatenate([[0.0], cum])[field.offsets[:-1]], counts)
    before = cum - share - seg_start  # share held by the pixel's larger kernels
    lit = total > 0
    for f in energy_fractions:
        if not 0 < f <= 1:
            raise InputError(f"energy_fractions: expected values in (0, 1], got {f}")
        needed = np.count_nonzero(lit & (before < f - 1e-12))
        stats[f"energy_{round(f * 100):d}"] = float(needed / m) if m else 0.0
    return stats
