"""Export of relit sequences and validation frames: MP4, EXR sequences, contact and comparison sheets.

Every file is written atomically (temporary name in the destination folder, then a
rename), so nothing half-written is ever left under a final name. Tone mapping is
:mod:`stages.tonemap`; images go through :mod:`pipeline.imageio`; video through PyAV
(H.264, yuv420p); text and plots through matplotlib's Agg canvas (no pyplot state).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc
import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from pipeline.atomic import atomic_path
from pipeline.errors import ImageFileError
from pipeline.imageio import read_image, write_image
from stages.errors import InputError, check_array
from stages.field import KernelField
from stages.kernelviz import (OUTLINE_RGB, PAPER_SUBDIVISIONS, faint_background, kernel_count_image,
                              layout_image, subdivision_history)
from stages.lights import check_latlong, resample_latlong, rotate_azimuth
from stages.tonemap import check_operator, exposure_from_statistics, tonemap

log = logging.getLogger(__name__)

#: Heat-map colormap of comparison sheets.
ERROR_COLORMAP = "magma"
#: Largest and smallest panel width of comparison sheets, in pixels (small frames are
#: enlarged so the labels fit).
PANEL_MAX_WIDTH = 640
PANEL_MIN_WIDTH = 320
#: Kernel layouts of small maps are enlarged to about this width before outlining.
KERNEL_PANEL_WIDTH = 256


# --------------------------------------------------------------------------- metrics

def frame_metrics(actual: np.ndarray, predicted: np.ndarray, *,
                  mask: np.ndarray | None = None) -> dict[str, float]:
    """Error of a predicted (relit) frame against the actual photograph.

    ``relative_rms = ||predicted - actual|| / ||actual||`` over the (masked) pixels and
    the three channels; ``psnr_db = 10 log10(peak^2 / MSE)`` with ``peak`` the
    actual frame's maximum (an HDR frame has no fixed white).

    Parameters
    ----------
    actual, predicted : (H, W, 3) linear radiance, finite.
    mask : (H, W) bool, optional; True = pixel counts.

    Returns
    -------
    dict with ``relative_rms``, ``psnr_db`` (inf for a perfect prediction), ``rmse``,
    ``peak`` and ``pixels`` (number of pixels compared).
    """
    a = check_array("actual", actual, ndim=3, last=3, finite=True).astype(np.float64)
    p = check_array("predicted", predicted, ndim=3, last=3, finite=True).astype(np.float64)
    if a.shape != p.shape:
        raise InputError(f"predicted: expected shape {a.shape} like actual, got {p.shape}")
    if mask is not None:
        m = check_array("mask", mask, ndim=2)
        if m.shape != a.shape[:2]:
            raise InputError(f"mask: expected shape {a.shape[:2]}, got {m.shape}")
        a, p = a[m.astype(bool)], p[m.astype(bool)]
    if a.size == 0:
        raise InputError("mask: no pixel left to compare")
    diff2 = float(np.sum((p - a) ** 2))
    ref2 = float(np.sum(a ** 2))
    mse = diff2 / a.size
    peak = float(a.max())
    return {
        "relative_rms": math.sqrt(diff2 / ref2) if ref2 > 0 else (0.0 if diff2 == 0 else math.inf),
        "psnr_db": 10 * math.log10(peak ** 2 / mse) if mse > 0 and peak > 0 else math.inf,
        "rmse": math.sqrt(mse),
        "peak": peak,
        "pixels": int(a.size // 3),
    }


# --------------------------------------------------------------------------- helpers

def prepare_destination(path: str | os.PathLike) -> Path:
    """Create the folder of an output file, or raise :class:`ImageFileError` naming it."""
    dest = Path(path)
    blocker = next((p for p in dest.parents if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise ImageFileError(f"{dest}: cannot create the output folder, {blocker} is a file")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ImageFileError(f"{dest}: cannot create the output folder ({exc.strerror or exc})") from exc
    if not os.access(dest.parent, os.W_OK):
        raise ImageFileError(f"{dest}: output folder {dest.parent} is not writable")
    return dest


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


def _fit_width(img: np.ndarray, max_width: int) -> np.ndarray:
    if img.shape[1] <= max_width:
        return img
    h = max(1, round(img.shape[0] * max_width / img.shape[1]))
    return cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)


def write_figure(path: str | os.PathLike, fig: Figure) -> Path:
    """Write a matplotlib figure as PNG (atomically, through :mod:`pipeline.imageio`)."""
    dest = prepare_destination(path)
    return write_image(dest, figure_to_rgb(fig))


# --------------------------------------------------------------------------- lights

def load_light(path: str | os.PathLike, height: int, *, azimuth_deg: float = 0.0) -> np.ndarray:
    """Read a lat-long map from a file at the field's resolution, optionally rotated.

    Parameters
    ----------
    path : EXR/HDR lat-long map (DESIGN.md orientation).
    height : map height the field uses; other sizes are resampled with energy
        preserved (:func:`stages.lights.resample_latlong`).
    azimuth_deg : rotation about +y (:func:`stages.lights.rotate_azimuth`).

    Returns
    -------
    (height, 2 height, 3) float32.

    Raises
    ------
    InputError
        Naming the file, for a map that is not 2:1 or holds NaN/inf.
    """
    pixels, _ = read_image(path)
    light = check_latlong(f"light map {path}", pixels)
    light = resample_latlong(light, height)
    return rotate_azimuth(light, azimuth_deg) if azimuth_deg else light


# --------------------------------------------------------------------------- video

def _even_frame(frame: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is not None and (frame.shape[1], frame.shape[0]) != size:
        interp = cv2.INTER_AREA if size[0] < frame.shape[1] else cv2.INTER_LINEAR
        frame = cv2.resize(frame, size, interpolation=interp)
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if pad_h or pad_w:  # yuv420p needs even sides: repeat the last row/column
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


def check_codec(codec: str, path: str | os.PathLike = "video") -> None:
    """Raise :class:`ImageFileError` if this PyAV/FFmpeg build cannot encode ``codec``."""
    try:
        c = av.codec.Codec(codec, "w")
    except (av.codec.codec.UnknownCodecError, ValueError) as exc:
        h264 = sorted(n for n in av.codecs_available if "264" in n)
        raise ImageFileError(
            f"{path}: video codec {codec!r} is not available in this FFmpeg build "
            f"(H.264 codecs here: {', '.join(h264) or 'none'})") from exc
    if c.type != "video":
        raise ImageFileError(f"{path}: codec {codec!r} is a {c.type} codec, expected video")


#: YUV matrix and range of relume's MP4s (also written into the stream's colour tags).
MP4_MATRIX = Colorspace.ITU709
MP4_RANGE = ColorRange.MPEG  # limited ("tv") range


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], *, fps: float = 24.0,
              crf: int = 18, size: tuple[int, int] | None = None, codec: str = "libx264",
              preset: str = "medium") -> Path:
    """Encode 8-bit RGB frames as an H.264 (yuv420p) MP4 tagged BT.709, limited range, atomically.

    Frames go to YUV with the BT.709 matrix in limited ("tv", 16-235) range, and the
    stream is tagged so (primaries, transfer and matrix bt709, range tv), which is
    how players and browsers read sRGB-encoded video; untagged, each guesses.

    Parameters
    ----------
    path : destination ``.mp4``.
    frames : iterable of (H, W, 3) uint8 sRGB frames (e.g. :func:`stages.tonemap.tonemap`),
        streamed: the sequence need not be in memory.
    fps : frame rate, > 0 (stored as the nearest rational with denominator <= 1001).
    crf : x264 constant rate factor, 0 (lossless) .. 51; 18 is visually lossless.
    size : (width, height) to scale every frame to, optional; must be even. Odd source
        sizes are padded by one repeated row/column (yuv420p needs even sides).
    codec : FFmpeg encoder name.
    preset : x264 speed preset ("ultrafast" .. "veryslow").

    Returns
    -------
    Path of the MP4.

    Raises
    ------
    ImageFileError
        Naming the file, if the folder is not writable, the codec is missing, or
        encoding fails (the temporary file is removed).
    InputError
        For bad frames, fps, crf or size, or an empty sequence.
    """
    dest = Path(path)
    if not (isinstance(fps, (int, float, Fraction)) and math.isfinite(fps) and fps > 0):
        raise InputError(f"fps: expected a frame rate > 0, got {fps!r}")
    if isinstance(crf, bool) or int(crf) != crf or not 0 <= crf <= 51:
        raise InputError(f"crf: expected an integer 0..51, got {crf!r}")
    if size is not None:
        size = (int(size[0]), int(size[1]))
        if size[0] < 2 or size[1] < 2 or size[0] % 2 or size[1] % 2:
            raise InputError(f"size: expected an even (width, height) of at least 2, got {size}")
    check_codec(codec, dest)
    prepare_destination(dest)
    count = 0
    with atomic_path(dest) as tmp:
        try:
            container = av.open(str(tmp), mode="w", format="mp4")
        except (OSError, av.error.FFmpegError) as exc:
            raise ImageFileError(f"{dest}: cannot open for writing ({exc})") from exc
        try:
            count = _encode(container, frames, codec=codec, fps=fps, crf=crf, size=size,
                            preset=preset)
            if count == 0:
                raise InputError(f"{dest}: no frames to encode")
            container.close()
        except av.error.FFmpegError as exc:
            _close_quietly(container)
            raise ImageFileError(f"{dest}: encoding failed ({exc})") from exc
        except BaseException:
            _close_quietly(container)
            raise
    log.info("wrote %s (%d frames, %g fps, crf %d)", dest, count, fps, crf)
    return dest


def _encode(container, frames: Iterable[np.ndarray], *, codec: str, fps: float, crf: int,
            size: tuple[int, int] | None, preset: str) -> int:
    """Encode ``frames`` into an open container's new stream (BT.709 tags); returns the count."""
    stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
    stream.pix_fmt = "yuv420p"
    context = stream.codec_context
    context.color_primaries, context.color_trc = ColorPrimaries.BT709, ColorTrc.BT709
    context.colorspace, context.color_range = MP4_MATRIX, MP4_RANGE
    stream.options = {"crf": str(int(crf)), "preset": preset}
    count = 0
    for frame in frames:
        arr = check_array(f"frame {count}", frame, ndim=3, last=3)
        if arr.dtype != np.uint8:
            raise InputError(f"frame {count}: expected uint8 sRGB pixels, got {arr.dtype}")
        arr = _even_frame(arr, size)
        if count == 0:
            stream.width, stream.height = arr.shape[1], arr.shape[0]
        elif (arr.shape[1], arr.shape[0]) != (stream.width, stream.height):
            raise InputError(f"frame {count}: size {arr.shape[1]}x{arr.shape[0]} differs from "
                             f"the first frame's {stream.width}x{stream.height}")
        rgb = av.VideoFrame.from_ndarray(arr, format="rgb24")
        yuv = rgb.reformat(format="yuv420p", dst_colorspace=MP4_MATRIX, dst_color_range=MP4_RANGE)
        for packet in stream.encode(yuv):
            container.mux(packet)
        count += 1
    if count:
        for packet in stream.encode():
            container.mux(packet)
    return count


def _close_quietly(container) -> None:
    try:
        container.close()
    except Exception:  # the container may be unusable after a failed write
        pass


# --------------------------------------------------------------------------- EXR

def write_exr_sequence(folder: str | os.PathLike, frames: Iterable[np.ndarray], *,
                       stem: str = "frame", start: int = 0, pixel_type: str = "float",
                       attributes: dict[str, Any] | None = None) -> list[Path]:
    """Write frames as ``<folder>/<stem>_0000.exr, ...`` for compositing tools.

    Parameters
    ----------
    frames : iterable of (H, W, 3) linear radiance (streamed).
    start : number of the first frame.
    pixel_type : "float" (exact) or "half".
    attributes : EXR header attributes for every frame.

    Returns
    -------
    list of the written paths, in order (each written atomically).
    """
    out = Path(folder)
    paths = []
    for i, frame in enumerate(frames, start=start):
        arr = check_array(f"frame {i}", frame, ndim=3, last=3)
        dest = prepare_destination(out / f"{stem}_{i:04d}.exr")
        paths.append(write_image(dest, np.asarray(arr, dtype=np.float32),
                                 attributes=attributes, pixel_type=pixel_type))
    return paths


# --------------------------------------------------------------------------- sheets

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


def error_map(actual: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Per-pixel error ``||predicted - actual||_RGB / RMS(actual)``, shape (H, W) float64.

    The mean of its square is ``relative_rms ** 2`` of :func:`frame_metrics` (unmasked).
    """
    a = np.asarray(actual, dtype=np.float64)
    p = np.asarray(predicted, dtype=np.float64)
    ref = math.sqrt(float(np.mean(np.sum(a ** 2, axis=-1))))
    return np.sqrt(np.sum((p - a) ** 2, axis=-1)) / (ref if ref > 0 else 1.0)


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


def write_kernel_figure(path: str | os.PathLike, rows: Sequence[tuple[str, Sequence[np.ndarray]]],
                        **kwargs) -> Path:
    """Write :func:`kernel_figure` as PNG."""
    return write_figure(path, kernel_figure(rows, **kwargs))


def kernel_pictures_figure(lights: np.ndarray, images: np.ndarray,
                           pixels: Sequence[tuple[int, int]], params, *,
                           steps: Sequence[int] = PAPER_SUBDIVISIONS, background_index: int = 0,
                           labels: Sequence[str] | None = None, city: np.ndarray | None = None,
                           fit: Callable | None = None) -> Figure:
    """The paper's Figure 8 for chosen city pixels: layouts after each number of subdivisions.

    Parameters
    ----------
    lights : (n, h, 2h, 3) training maps; ``lights[background_index]`` is drawn faintly
        under every layout.
    images : (n, H, W, 3) training photographs.
    pixels : (row, col) city pixels.
    params : the fit's parameters (``stages.fit.FitParams``); refitted per step by
        :func:`stages.kernelviz.subdivision_history`.
    labels : one row label per pixel (default "row, col").
    city : (H, W, 3) HDR city image; if given, each row starts with it, the pixel marked.
    fit : the fit function (default ``stages.fit.fit_field``).
    """
    imgs = check_array("images", images, ndim=4, last=3)
    lts = check_array("lights", lights, ndim=4, last=3)
    if not 0 <= background_index < len(lts):
        raise InputError(f"background_index: expected 0..{len(lts) - 1}, got {background_index}")
    h = lts.shape[1]
    scale = max(1, KERNEL_PANEL_WIDTH // (2 * h))
    rows = []
    for i, (r, c) in enumerate(pixels):
        if not (0 <= r < imgs.shape[1] and 0 <= c < imgs.shape[2]):
            raise InputError(f"pixels[{i}] = ({r}, {c}): outside the {imgs.shape[1]}x{imgs.shape[2]} image")
        history = subdivision_history(lts, imgs[:, r, c, :], params, steps=steps, fit=fit)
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


def write_kernel_pictures(path: str | os.PathLike, lights: np.ndarray, images: np.ndarray,
                          pixels: Sequence[tuple[int, int]], params, **kwargs) -> Path:
    """Write :func:`kernel_pictures_figure` as PNG."""
    return write_figure(path, kernel_pictures_figure(lights, images, pixels, params, **kwargs))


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


# --------------------------------------------------------------------------- sequences

def contact_indices(n_frames: int, max_panels: int = 16) -> list[int]:
    """Evenly spaced frame numbers (first and last included) for a contact sheet."""
    if n_frames <= max_panels:
        return list(range(n_frames))
    return sorted({round(i * (n_frames - 1) / (max_panels - 1)) for i in range(max_panels)})


def export_sequence(frames: np.ndarray | Callable[[np.ndarray], np.ndarray], out_dir: str | os.PathLike,
                    *, name: str, n_frames: int | None = None, batch_size: int = 16,
                    fps: float = 24.0, crf: int = 18, size: tuple[int, int] | None = None,
                    operator: str = "filmic", exposure: float | None = None,
                    exr: bool = True, mp4: bool = True, contact: bool = True,
                    codec: str = "libx264", exr_pixel_type: str = "float") -> dict[str, Any]:
    """Export a relit sequence: EXR frames, tone-mapped MP4 and a contact sheet.

    Frames are produced batch by batch and streamed to the files, so a long sequence
    never has to be in memory.

    Parameters
    ----------
    frames : (F, H, W, 3) linear radiance, or a callable ``render(indices) -> (B, H, W, 3)``
        giving the frames of an index array (e.g. ``stages.relight.render_batch`` of
        ``stages.lights.sliding_bars(..., frames=indices)``), with ``n_frames``.
    out_dir : folder; writes ``<name>.mp4``, ``<name>_contact.png`` and
        ``<name>_exr/<name>_0000.exr ...``.
    n_frames : number of frames when ``frames`` is a callable.
    batch_size : frames asked of ``render`` at once.
    fps, crf, size, codec : video settings (:func:`write_mp4`).
    operator : tone-mapping operator name (:data:`stages.tonemap.OPERATORS`).
    exposure : radiance scale; default one exposure for the whole sequence from the
        statistics of the contact sheet's frames (up to 16, evenly spaced).

    Returns
    -------
    dict with ``exposure`` (float), ``frames`` (count) and the paths written: ``mp4``,
    ``contact``, ``exr`` (list), for the outputs asked for.
    """
    if callable(frames):
        render = frames
        if n_frames is None or n_frames < 1:
            raise InputError(f"n_frames: expected >= 1 frames for a render callable, got {n_frames!r}")
    else:
        arr = check_array("frames", frames, ndim=4, last=3)
        n_frames = len(arr)

        def render(idx):
            return arr[idx]
    if batch_size < 1:
        raise InputError(f"batch_size: expected >= 1, got {batch_size}")
    check_operator(operator)
    out = Path(out_dir)
    if mp4:
        check_codec(codec, out / f"{name}.mp4")

    def rendered(idx):
        batch = check_array(f"{name} frames {idx[0]}..{idx[-1]}", render(idx), ndim=4, last=3,
                            finite=True)
        if len(batch) != len(idx):
            raise InputError(f"{name}: render returned {len(batch)} frames for {len(idx)} indices")
        return batch

    sample_idx = np.asarray(contact_indices(n_frames))
    sample = rendered(sample_idx) if (exposure is None or contact) else None
    if exposure is None:
        exposure = exposure_from_statistics(sample)
    result: dict[str, Any] = {"exposure": float(exposure), "frames": int(n_frames)}
    exr_paths: list[Path] = []

    def display():
        for s in range(0, n_frames, batch_size):
            idx = np.arange(s, min(n_frames, s + batch_size))
            batch = rendered(idx)
            if exr:
                exr_paths.extend(write_exr_sequence(out / f"{name}_exr", batch, stem=name, start=s,
                                                    pixel_type=exr_pixel_type))
            for f in batch:
                yield tonemap(f, operator, exposure=exposure) if mp4 else None

    if mp4:
        result["mp4"] = write_mp4(out / f"{name}.mp4", display(), fps=fps, crf=crf, size=size,
                                  codec=codec)
    elif exr:
        for _ in display():
            pass
    if exr:
        result["exr"] = exr_paths
    if contact:
        result["contact"] = write_contact_sheet(
            out / f"{name}_contact.png", [tonemap(f, operator, exposure=exposure) for f in sample],
            labels=[f"frame {i}" for i in sample_idx], title=name)
    return result
