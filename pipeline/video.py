"""Tone-mapped video: H.264 MP4 through PyAV (FFmpeg), tagged BT.709, written atomically."""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc
import cv2
import numpy as np

from pipeline.atomic import atomic_path, prepare_destination
from pipeline.errors import ImageFileError
from stages.errors import InputError, check_array

log = logging.getLogger(__name__)

#: YUV matrix and range of relume's MP4s (also written into the stream's colour tags).
MP4_MATRIX = Colorspace.ITU709
MP4_RANGE = ColorRange.MPEG  # limited ("tv") range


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

def _even_frame(frame: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is not None and (frame.shape[1], frame.shape[0]) != size:
        interp = cv2.INTER_AREA if size[0] < frame.shape[1] else cv2.INTER_LINEAR
        frame = cv2.resize(frame, size, interpolation=interp)
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if pad_h or pad_w:  # yuv420p needs even sides: repeat the last row/column
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)

def _close_quietly(container) -> None:
    try:
        container.close()
    except Exception:  # the container may be unusable after a failed write
        pass
