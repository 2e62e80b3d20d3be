"""Figures as PNG: matplotlib's Agg canvas (no pyplot state), contact and comparison sheets.

Every file is written atomically through :mod:`pipeline.imageio`. Tone mapping is
:mod:`stages.tonemap`; the error figures are :mod:`stages.metrics`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.atomic import prepare_destination
from pipeline.imageio import write_image
from stages.errors import InputError, check_array
from stages.metrics import error_map, frame_metrics
from stages.tonemap import check_operator, exposure_from_statistics, tonemap

#: Heat-map colormap of comparison sheets.
ERROR_COLORMAP = "magma"
#: Colormap of confidence maps (0: the data say nothing, 1: well constrained).
CONFIDENCE_COLORMAP = "viridis"
#: Largest and smallest panel width of comparison sheets, in pixels (small frames are
#: enlarged so the labels fit).
PANEL_MAX_WIDTH = 640
PANEL_MIN_WIDTH = 320


def figure_to_rgb(fig: Figure) -> np.ndarray:
    """Render a matplotlib figure (Agg) to ``(H, W, 3) uint8``."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()

def png_bytes(rgb: np.ndarray) -> bytes:
    """PNG encoding of an ``(H, W, 3) uint8`` image, in memory (for embedding in HTML)."""
    arr = check_array("rgb", rgb, ndim=3, last=3)
    if arr.dtype != np.uint8:
        raise InputError(f"rgb: expected uint8 pixels, got {arr.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr[..., ::-1]))
    if not ok:
        raise InputError("rgb: PNG encoding failed")
    return buf.tobytes()

def to_display(image: np.ndarray) -> np.ndarray:
    """float display-linear [0, 1] -> uint8 (no encoding: already display values)."""
    return np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)

def write_figure(path: str | os.PathLike, fig: Figure) -> Path:
    """Write a matplotlib figure as PNG (atomically, through :mod:`pipeline.imageio`)."""
    dest = prepare_destination(path)
    return write_image(dest, figure_to_rgb(fig))

def contact_sheet_figure(images: Sequence[np.ndarray], *, labels: Sequence[str] | None = None,
                         columns: int | None = None, title: str | None = None,
                         panel_width: int = 256) -> Figure:
    """A grid of 8-bit images with optional labels, as a matplotlib figure."""
    if not images:
        raise InputError("images: expected at least one image for the contact sheet")
    if labels is not None and len(labels) != len(images):
        raise InputError(f"labels: {len(labels)} labels for {len(images)} images")
    n = len(images)
    cols = columns or min(n, max(1, math.ceil(math.sqrt(n * 1.5))))
    rows = math.ceil(n / cols)
    h0, w0 = images[0].shape[:2]
    pw = panel_width / 100
    ph = pw * h0 / w0 + (0.25 if labels else 0.05)
    fig = Figure(figsize=(cols * pw, rows * ph + (0.4 if title else 0)), dpi=100)
    for k in range(rows * cols):
        ax = fig.add_subplot(rows, cols, k + 1)
        ax.set_axis_off()
        if k < n:
            ax.imshow(images[k], interpolation="antialiased")
            if labels:
                ax.set_title(labels[k], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.99 - (0.4 / (rows * ph + 0.4) if title else 0),
                        wspace=0.03, hspace=0.12 if labels else 0.03)
    return fig

def write_contact_sheet(path: str | os.PathLike, images: Sequence[np.ndarray], *,
                        labels: Sequence[str] | None = None, columns: int | None = None,
                        title: str | None = None, panel_width: int = 256) -> Path:
    """Write a PNG contact sheet of 8-bit images (e.g. every k-th frame of a sequence)."""
    for i, img in enumerate(images):
        arr = check_array(f"image {i}", img, ndim=3, last=3)
        if arr.dtype != np.uint8:
            raise InputError(f"image {i}: expected uint8 display pixels, got {arr.dtype}")
    fig = contact_sheet_figure(images, labels=labels, columns=columns, title=title,
                               panel_width=panel_width)
    return write_figure(path, fig)

def comparison_figure(actual: np.ndarray, predicted: np.ndarray, *, operator: str = "filmic",
                      exposure: float | None = None, mask: np.ndarray | None = None,
                      error_max: float | None = None,
                      title: str | None = None) -> tuple[Figure, dict[str, float]]:
    """actual | predicted | error heat-map, with the error figures printed on it.

    Both frames are tone-mapped with one exposure (default: the actual frame's
    statistics), so brightness differences show. The heat-map is :func:`error_map`
    with a colour bar, clipped at ``error_max`` (default its 99th percentile).

    Returns
    -------
    (figure, :func:`frame_metrics` dict)
    """
    metrics = frame_metrics(actual, predicted, mask=mask)
    check_operator(operator)
    if exposure is None:
        exposure = exposure_from_statistics(actual)
    panels = [_fit_width(tonemap(x, operator, exposure=exposure), PANEL_MAX_WIDTH)
              for x in (actual, predicted)]
    err = error_map(actual, predicted)
    if mask is not None:
        err = np.where(mask, err, 0.0)
    vmax = error_max if error_max is not None else max(float(np.percentile(err, 99)), 1e-6)
    h, w = panels[0].shape[:2]
    pw = min(max(w, PANEL_MIN_WIDTH), PANEL_MAX_WIDTH) / 100
    fig = Figure(figsize=(3 * pw + 0.8, pw * h / w + 0.8), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3)
    for ax, img, name in zip(axes, panels, ("actual", "predicted")):
        ax.imshow(img, interpolation="nearest" if w < PANEL_MIN_WIDTH else "antialiased")
        ax.set_title(name, fontsize=10)
    im = axes[2].imshow(_fit_width(err.astype(np.float32), PANEL_MAX_WIDTH), cmap=ERROR_COLORMAP,
                        vmin=0.0, vmax=vmax, interpolation="nearest")
    axes[2].set_title("|predicted - actual| / RMS(actual)", fontsize=9)
    for ax in axes:
        ax.set_axis_off()
    fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.02)
    text = f"relative RMS {metrics['relative_rms']:.4f}   PSNR {metrics['psnr_db']:.1f} dB"
    fig.suptitle(f"{title}: {text}" if title else text, fontsize=11)
    return fig, metrics

def write_comparison_sheet(path: str | os.PathLike, actual: np.ndarray, predicted: np.ndarray,
                           **kwargs) -> tuple[Path, dict[str, float]]:
    """Write :func:`comparison_figure` as PNG; returns (path, metrics)."""
    fig, metrics = comparison_figure(actual, predicted, **kwargs)
    return write_figure(path, fig), metrics

def confidence_figure(confidence: np.ndarray, *, mask: np.ndarray | None = None,
                      title: str | None = None) -> Figure:
    """A relit frame's confidence map on a fixed 0..1 colour scale, with a colour bar.

    Parameters
    ----------
    confidence : (H, W) float in [0, 1] (:func:`stages.smooth.coverage.light_confidence`).
    mask : (H, W) bool, optional, the fitted pixels (the others are drawn black).
    title : optional title.
    """
    conf = check_array("confidence", confidence, ndim=2).astype(np.float32)
    if mask is not None:
        conf = np.where(np.asarray(mask, bool), conf, np.nan).astype(np.float32)
    img = _fit_width(conf, PANEL_MAX_WIDTH)
    h, w = img.shape
    pw = min(max(w, PANEL_MIN_WIDTH), PANEL_MAX_WIDTH) / 100
    fig = Figure(figsize=(pw + 0.9, pw * h / w + 0.5), dpi=100, layout="constrained")
    ax = fig.subplots()
    cmap = matplotlib.colormaps[CONFIDENCE_COLORMAP].with_extremes(bad="black")
    im = ax.imshow(img, cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set_axis_off()
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="share of the relit value the data constrain")
    if title:
        ax.set_title(title, fontsize=10)
    return fig

def write_confidence_sheet(path: str | os.PathLike, confidence: np.ndarray, **kwargs) -> Path:
    """Write :func:`confidence_figure` as PNG."""
    return write_figure(path, confidence_figure(confidence, **kwargs))

def _fit_width(img: np.ndarray, max_width: int) -> np.ndarray:
    if img.shape[1] <= max_width:
        return img
    h = max(1, round(img.shape[0] * max_width / img.shape[1]))
    return cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
