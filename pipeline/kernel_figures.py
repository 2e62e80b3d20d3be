"""Pictures of a fitted model: kernel layouts (the paper's Figure 8), kernels per pixel,
the smooth model's transport maps and its components' energy; PNG through :mod:`pipeline.figures`."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from pipeline.figures import PANEL_MAX_WIDTH, PANEL_MIN_WIDTH, to_display, write_figure
from stages.errors import InputError, check_array
from stages.field import KernelField
from stages.kernelviz import (OUTLINE_RGB, PAPER_SUBDIVISIONS, faint_background, kernel_count_image,
                              layout_image, subdivision_history)

#: Kernel layouts of small maps are enlarged to about this width before outlining.
KERNEL_PANEL_WIDTH = 256


def kernel_figure(rows: Sequence[tuple[str, Sequence[np.ndarray]]], *,
                  column_titles: Sequence[str] | None = None, panel_width: int = 192) -> Figure:
    """The paper's Figure 8: one row of layout panels per scene point.

    Parameters
    ----------
    rows : sequence of ``(label, panels)``, panels being (H, 2H, 3) float display images
        from :func:`stages.kernelviz.layout_image`.
    column_titles : e.g. the subdivision counts.
    """
    if not rows:
        raise InputError("rows: expected at least one row of kernel panels")
    ncols = max(len(p) for _, p in rows)
    if column_titles is not None and len(column_titles) != ncols:
        raise InputError(f"column_titles: {len(column_titles)} titles for {ncols} columns")
    pw = panel_width / 100
    ph = pw / 2 + 0.3
    fig = Figure(figsize=(ncols * pw + 1.4, len(rows) * ph + 0.1), dpi=100)
    for r, (label, panels) in enumerate(rows):
        for c, panel in enumerate(panels):
            ax = fig.add_axes((1.4 / (ncols * pw + 1.4) + c * pw / (ncols * pw + 1.4),
                               1 - (r + 1) * ph / (len(rows) * ph + 0.1),
                               0.97 * pw / (ncols * pw + 1.4), (ph - 0.3) / (len(rows) * ph + 0.1)))
            ax.imshow(to_display(panel), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if column_titles is not None:
                ax.set_title(str(column_titles[c]), fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8, rotation=0, ha="right", va="center")
    return fig

def kernel_pictures_figure(lights: np.ndarray, values: np.ndarray,
                           pixels: Sequence[tuple[int, int]], params, *,
                           steps: Sequence[int] = PAPER_SUBDIVISIONS, background_index: int = 0,
                           labels: Sequence[str] | None = None, city: np.ndarray | None = None,
                           fit: Callable | None = None) -> Figure:
    """The paper's Figure 8 for chosen city pixels: layouts after each number of subdivisions.

    Parameters
    ----------
    lights : (n, h, 2h, 3) training maps; ``lights[background_index]`` is drawn faintly
        under every layout.
    values : (n, k, 3) the k pixels' values in the n training photographs.
    pixels : the k (row, col) city pixels.
    params : the fit's parameters (``stages.fit.FitParams``); refitted per step by
        :func:`stages.kernelviz.subdivision_history`.
    labels : one row label per pixel (default "row, col").
    city : (H, W, 3) HDR city image; if given, each row starts with it, the pixel marked.
    fit : the fit function (default ``stages.fit.fit_field``).
    """
    vals = check_array("values", values, ndim=3, last=3)
    lts = check_array("lights", lights, ndim=4, last=3)
    if vals.shape[:2] != (len(lts), len(pixels)):
        raise InputError(f"values: expected ({len(lts)}, {len(pixels)}, 3) for {len(lts)} maps and "
                         f"{len(pixels)} pixels, got {vals.shape}")
    if not 0 <= background_index < len(lts):
        raise InputError(f"background_index: expected 0..{len(lts) - 1}, got {background_index}")
    h = lts.shape[1]
    scale = max(1, KERNEL_PANEL_WIDTH // (2 * h))
    rows = []
    for i, (r, c) in enumerate(pixels):
        if city is not None and not (0 <= r < city.shape[0] and 0 <= c < city.shape[1]):
            raise InputError(f"pixels[{i}] = ({r}, {c}): outside the {city.shape[0]}x{city.shape[1]} "
                             "city image")
        history = subdivision_history(lts, vals[:, i, :], params, steps=steps, fit=fit)
        panels = [layout_image(rects, weights, h, background=lts[background_index], scale=scale)
                  for rects, weights in history]
        if city is not None:
            panels.insert(0, _marked_city(city, r, c))
        rows.append((labels[i] if labels else f"pixel {r}, {c}", panels))
    titles = [str(s) for s in steps]
    return kernel_figure(rows, column_titles=(["pixel"] + titles) if city is not None else titles)

def _marked_city(city: np.ndarray, row: int, col: int) -> np.ndarray:
    img = faint_background(check_array("city", city, ndim=3, last=3, finite=True)).copy()
    radius = max(2, round(0.03 * max(img.shape[:2])))
    yy, xx = np.ogrid[:img.shape[0], :img.shape[1]]
    ring = np.abs(np.hypot(yy - row, xx - col) - radius) < max(1.0, radius / 4)
    img[ring] = OUTLINE_RGB
    return img

def write_kernel_pictures(path: str | os.PathLike, lights: np.ndarray, values: np.ndarray,
                          pixels: Sequence[tuple[int, int]], params, **kwargs) -> Path:
    """Write :func:`kernel_pictures_figure` as PNG."""
    return write_figure(path, kernel_pictures_figure(lights, values, pixels, params, **kwargs))

def kernel_count_figure(field: KernelField, city: np.ndarray | None = None, *,
                        title: str = "kernels per pixel", colormap: str = "viridis") -> Figure:
    """Where the model spent its kernels: kernels per pixel over the city, with a colour bar."""
    top = max(int(field.kernels_per_pixel().max(initial=0)), 1)
    img = kernel_count_image(field, city, colormap=colormap, max_kernels=top)
    w = min(max(field.width, PANEL_MIN_WIDTH), PANEL_MAX_WIDTH) / 100
    fig = Figure(figsize=(w + 1.0, w * field.height / field.width + 0.6), dpi=100,
                 layout="constrained")
    ax = fig.subplots()
    ax.imshow(img, interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(f"{title} (mean {field.n_kernels / max(field.height * field.width, 1):.1f})",
                 fontsize=10)
    fig.colorbar(ScalarMappable(Normalize(0, top), colormap), ax=ax, fraction=0.046, pad=0.02)
    return fig

def write_kernel_count_map(path: str | os.PathLike, field: KernelField,
                           city: np.ndarray | None = None, **kwargs) -> Path:
    """Write :func:`kernel_count_figure` as PNG."""
    return write_figure(path, kernel_count_figure(field, city, **kwargs))

def transport_pictures_figure(city: np.ndarray, pixels: Sequence[tuple[int, int]],
                              maps: Sequence[np.ndarray], labels: Sequence[str]) -> Figure:
    """Each chosen city pixel beside its transport over the sky (the smooth model's picture of
    a reflectance function, in place of the kernel layouts).

    Parameters
    ----------
    city : (H, W, 3) HDR city image; each row starts with it, the pixel marked.
    pixels : (row, col) per row.
    maps : (h, 2h, 3) per row, the pixel's transport density on the lat-long map.
    labels : one row label per pixel.
    """
    rows = []
    for (r, c), tmap, label in zip(pixels, maps, labels):
        t = np.maximum(np.asarray(tmap, dtype=np.float64), 0.0)
        top = float(t.max())
        shown = (t / top) ** (1 / 2.2) if top > 0 else t
        scale = max(1, KERNEL_PANEL_WIDTH // t.shape[1])
        big = np.repeat(np.repeat(np.clip(shown, 0, 1), scale, axis=0), scale, axis=1)
        rows.append((f"{label}\npixel {r}, {c}", [_marked_city(city, r, c), big]))
    return kernel_figure(rows, column_titles=["pixel", "transport (zenith at top)"])

def write_transport_pictures(path: str | os.PathLike, city: np.ndarray,
                             pixels: Sequence[tuple[int, int]], maps: Sequence[np.ndarray],
                             labels: Sequence[str]) -> Path:
    """Write :func:`transport_pictures_figure` as PNG."""
    return write_figure(path, transport_pictures_figure(city, pixels, maps, labels))

def component_energy_figure(energy: np.ndarray) -> Figure:
    """Cumulative share of the weighted light energy the first r basis components hold."""
    e = np.asarray(energy, dtype=np.float64)
    fig = Figure(figsize=(5.5, 3.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    ax.plot(np.arange(1, e.size + 1), np.cumsum(e), marker=".")
    ax.set_xlabel("components r")
    ax.set_ylabel("share of energy held")
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    return fig

def write_component_energy(path: str | os.PathLike, energy: np.ndarray) -> Path:
    """Write :func:`component_energy_figure` as PNG."""
    return write_figure(path, component_energy_figure(energy))
