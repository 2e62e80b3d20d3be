"""Image files through OpenImageIO: every read and write of relume goes here.

HDR goes to OpenEXR (half or float, zip by default); 8/16-bit files are camera or
display formats. Writes are atomic (:mod:`pipeline.atomic`): a temporary name in the same folder,
then a rename, so a reader never sees half a file under the final name.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import OpenImageIO as oiio

from pipeline.atomic import atomic_path, prepare_destination
from pipeline.errors import ImageFileError, InputError, display_text, listed
from stages.errors import check_array
from stages.latlong import check_latlong, resample_latlong, rotate_azimuth

HDR_SUFFIXES = (".exr", ".hdr")
#: OpenImageIO's ``textureformat`` of a latitude-longitude environment map (OpenEXR ``envmap``).
LATLONG_TEXTUREFORMAT = "LatLong Environment"


@dataclass(frozen=True)
class ImageInfo:
    """What a file said about itself besides its pixels.

    Attributes
    ----------
    path : Path
    format : str            OpenImageIO format name ("openexr", "tiff", "png", ...).
    pixel_type : str        Stored channel type ("half", "float", "uint8", "uint16", ...;
                            "mixed (R half, G float, ...)" when the channels differ).
    channels : int          Channels in the file (before any reduction to RGB).
    attributes : dict       Every metadata attribute OpenImageIO reports, by name (bytes of
                            names and text that are not UTF-8 escaped, e.g. ``\\x80``).
    channel_names : tuple   Names of the stored channels, in file order.
    """

    path: Path
    format: str
    pixel_type: str
    channels: int
    attributes: dict[str, Any] = field(default_factory=dict)
    channel_names: tuple[str, ...] = ()

    @property
    def is_float(self) -> bool:
        """True for half/float/double pixels (HDR data)."""
        return self.pixel_type in ("half", "float", "double")


def read_image(path: str | os.PathLike, *, rgb: bool = True) -> tuple[np.ndarray, ImageInfo]:
    """Read an image as float32 with its metadata.

    Parameters
    ----------
    path : path of any format OpenImageIO reads (EXR, HDR, TIFF, PNG, JPEG, ...).
    rgb : bool
        If True, return exactly 3 channels: grey is repeated, alpha and extra
        channels are dropped.

    Returns
    -------
    pixels : (H, W, 3) float32 (or (H, W, C) when ``rgb`` is False). Float files are
        returned as stored (linear radiance); integer files are scaled to [0, 1].
    info : ImageInfo

    Raises
    ------
    ImageFileError
        If the file is missing, truncated or not an image, naming the file.
    """
    p = Path(path)
    inp = _open(p)
    try:
        spec = inp.spec()
        info = _info(p, inp, spec)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None or inp.has_error:
            raise ImageFileError(f"{p}: unreadable pixel data ({_one_line(inp.geterror()) or 'truncated?'})")
    finally:
        inp.close()
    arr = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if rgb:
        arr = _to_rgb(arr, p)
    return np.ascontiguousarray(arr), info


def read_channels(path: str | os.PathLike, names: tuple[str, ...]) -> tuple[np.ndarray, ImageInfo]:
    """Read the named channels of an image, in the order asked for.

    OpenEXR stores channels sorted by name, so channel positions are not stable
    across a write and a read: relume's multi-channel intermediates (e.g. R, G, B,
    V, S) are always read back by name.

    Returns
    -------
    pixels : (H, W, len(names)) float32
    info : ImageInfo

    Raises
    ------
    ImageFileError
        If a channel is missing, naming the file and the channels it has.
    """
    pixels, info = read_image(path, rgb=False)
    have = list(info.channel_names)
    missing = [n for n in names if n not in have]
    if missing:
        raise ImageFileError(f"{info.path}: no channel(s) {', '.join(missing)}; "
                             f"the file has {', '.join(have)}")
    return np.ascontiguousarray(pixels[..., [have.index(n) for n in names]]), info


def read_info(path: str | os.PathLike) -> tuple[ImageInfo, tuple[int, int]]:
    """Read only an image's header: its metadata and ``(height, width)``.

    Cheap compared with :func:`read_image` (no pixels are decoded); used to take
    timestamps and exposure times of many captures.

    Raises
    ------
    ImageFileError
        If the file is missing or its header is not readable, naming the file.
    """
    p = Path(path)
    inp = _open(p)
    try:
        spec = inp.spec()
        return _info(p, inp, spec), (spec.height, spec.width)
    finally:
        inp.close()


def read_mask(path: str | os.PathLike, shape: tuple[int, int], what: str) -> np.ndarray:
    """A painted mask image as ``(H, W)`` bool: True where a colour channel is non-zero.

    Parameters
    ----------
    path : the mask image (any format :func:`read_image` reads; alpha is ignored).
    shape : the ``(H, W)`` it must have.
    what : the config key or option that named it, for messages (e.g. ``fit.mask``).

    Raises
    ------
    InputError
        If the mask is of another size (naming ``what``, both sizes).
    """
    pixels, _ = read_image(path)
    if pixels.shape[:2] != tuple(shape):
        raise InputError(f"{path}: {what} is {pixels.shape[1]}x{pixels.shape[0]}, expected "
                         f"{shape[1]}x{shape[0]}")
    return (pixels != 0).any(axis=2)


def _open(p: Path):
    if not p.is_file():
        raise ImageFileError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise ImageFileError(f"{p}: empty file (0 bytes)")
    inp = oiio.ImageInput.open(str(p))
    if inp is None:
        raise ImageFileError(f"{p}: cannot open as an image ({_one_line(oiio.geterror()) or 'unknown format'})")
    return inp


def _info(p: Path, inp, spec) -> ImageInfo:
    """The header's facts; names and text values that are not UTF-8 (OpenImageIO hands them
    over as lone surrogates, which no log or catalog can store) come with those bytes escaped."""
    attributes = {display_text(a.name): display_text(a.value) if isinstance(a.value, str) else a.value
                  for a in spec.extra_attribs}
    return ImageInfo(path=p, format=inp.format_name(), pixel_type=_pixel_type(spec),
                     channels=spec.nchannels, attributes=attributes,
                     channel_names=tuple(display_text(n) for n in spec.channelnames))


def _pixel_type(spec) -> str:
    """The channels' stored type, or "mixed (R half, G float, ...)" when they differ."""
    formats = [str(f) for f in spec.channelformats]
    if len(set(formats)) <= 1:
        return str(spec.format)
    names = (display_text(n) for n in spec.channelnames)
    return "mixed (" + ", ".join(f"{n} {f}" for n, f in zip(names, formats)) + ")"


def _one_line(message: str) -> str:
    """OpenImageIO errors come as repeated lines; keep the last distinct one."""
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _to_rgb(arr: np.ndarray, path: Path) -> np.ndarray:
    c = arr.shape[2]
    if c == 1 or c == 2:
        return np.repeat(arr[:, :, :1], 3, axis=2)
    if c >= 3:
        return arr[:, :, :3]
    raise ImageFileError(f"{path}: image has no channels")


def write_image(path: str | os.PathLike, pixels: np.ndarray, *,
                attributes: dict[str, Any] | None = None, pixel_type: str | None = None,
                compression: str | None = None, channels: tuple[str, ...] | None = None) -> Path:
    """Write an image atomically (temporary name in the same folder, then rename).

    Parameters
    ----------
    path : destination; the suffix picks the format (".exr", ".png", ".tif", ...).
    pixels : (H, W) or (H, W, C) array. Float data for EXR; uint8/uint16 for display
        formats (floats in [0, 1] are quantised by OpenImageIO).
    attributes : metadata to store (OpenEXR standard names where they exist:
        ``capDate``, ``utcOffset``, ``expTime``, ...; an environment map's
        ``envmap`` comes from OpenImageIO's ``textureformat``, see
        :func:`write_latlong_exr`).
    pixel_type : "half", "float", "uint8", "uint16"; default float for EXR and the
        array's own type otherwise.
    compression : e.g. "zip", "piz" for EXR (default "zip").
    channels : channel names, one per channel (default: OpenImageIO's R, G, B, A, ...).

    Returns
    -------
    Path of the written file.
    """
    dest = Path(path)
    arr = np.ascontiguousarray(pixels)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3:
        raise ImageFileError(f"{dest}: expected (H, W) or (H, W, C) pixels, got shape {pixels.shape}")
    suffix = dest.suffix.lower()
    if pixel_type is None:
        pixel_type = "float" if suffix in HDR_SUFFIXES else {
            np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}.get(arr.dtype, "uint8")
    if suffix == ".exr" and arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, pixel_type)
    if channels is not None:
        if len(channels) != c:
            raise ImageFileError(f"{dest}: {len(channels)} channel names for {c} channels")
        spec.channelnames = tuple(channels)
    if suffix == ".exr":
        spec.attribute("compression", compression or "zip")
    for name, value in (attributes or {}).items():
        spec.attribute(name, value)
    with atomic_path(dest) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageFileError(f"{dest}: no writer for '{suffix}' ({_one_line(oiio.geterror())})")
        if not out.open(str(tmp), spec):
            raise ImageFileError(f"{dest}: cannot open for writing ({_one_line(out.geterror())})")
        ok = out.write_image(arr)
        out.close()
        error = _one_line(out.geterror())
        # OpenEXR environment maps reach the disk only when the writer is destroyed, after
        # close(): drop it before the rename, so the final name never shows an empty file
        del out
        if not ok:
            raise ImageFileError(f"{dest}: write failed ({error})")
    return dest


def write_latlong_exr(path: str | os.PathLike, latlong: np.ndarray, *,
                      attributes: dict[str, Any] | None = None, pixel_type: str = "float",
                      channels: tuple[str, ...] | None = None) -> Path:
    """Write a lat-long map as EXR tagged as a latitude-longitude environment map.

    OpenImageIO's ``textureformat`` = :data:`LATLONG_TEXTUREFORMAT` is what its
    OpenEXR writer turns into the standard ``envmap`` header attribute (value
    ``ENVMAP_LATLONG``); reading such a file, OpenImageIO reports that
    ``textureformat`` again, with ``oiio:updirection`` "y".

    Parameters
    ----------
    latlong : (H, 2H, C) float32, linear radiance (RGB first), docs/CONVENTIONS.md orientation.
    """
    h, w = latlong.shape[:2]
    if w != 2 * h:
        raise ImageFileError(f"{path}: lat-long map must be 2:1, got {w}x{h}")
    attrs: dict[str, Any] = {"textureformat": LATLONG_TEXTUREFORMAT}
    attrs.update(attributes or {})
    return write_image(path, latlong, attributes=attrs, pixel_type=pixel_type, channels=channels)


def read_hdr_stack(paths: list[Path], role: str, *, latlong: bool = False,
                   shape: tuple[int, int, int] | None = None) -> np.ndarray:
    """Read HDR RGB files of one size into an ``(N, H, W, 3)`` float32 stack.

    Every file is checked (float pixels, finite, lat-long 2:1 when ``latlong``, the
    ``shape`` given or else the first good file's) and all problems are reported
    together, by file name.

    Parameters
    ----------
    paths : the files, in stack order.
    role : what they are, for the message (e.g. "lights").
    latlong : each must be a lat-long map (width = 2 x height).
    shape : (H, W, 3) each must have, optional.

    Raises
    ------
    ImageFileError
        ``"<role>: <n> bad file(s): <file>: <why>; ..."``.
    """
    stack = None if shape is None else np.empty((len(paths), *shape), dtype=np.float32)
    against = "expected"  # or the first good file's name
    problems = []
    for i, p in enumerate(paths):
        try:
            pixels, info = read_image(p)
        except ImageFileError as exc:
            problems.append(str(exc))
            continue
        problem = hdr_problem(p, pixels, info, latlong=latlong)
        if problem is None and stack is not None and pixels.shape != stack.shape[1:]:
            problem = (f"{p}: {pixels.shape[1]}x{pixels.shape[0]}, but {against} "
                       f"{stack.shape[2]}x{stack.shape[1]}")
        if problem is not None:
            problems.append(problem)
            continue
        if stack is None:
            stack, against = np.empty((len(paths),) + pixels.shape, dtype=np.float32), f"{p.name} is"
        stack[i] = pixels
    if problems:
        raise ImageFileError(f"{role}: {len(problems)} bad file(s): {listed(problems, '; ')}")
    return stack


def hdr_problem(path: Path, pixels: np.ndarray, info: ImageInfo, *, latlong: bool) -> str | None:
    """Why an image read from ``path`` is no usable HDR (lat-long) image, or None."""
    h, w = pixels.shape[:2]
    if not info.is_float:
        return f"{path}: {info.pixel_type} pixels ({info.format}), expected HDR float data"
    if latlong and w != 2 * h:
        return f"{path}: {w}x{h} is not a lat-long map (width must be 2 x height)"
    bad = int((~np.isfinite(pixels)).any(axis=2).sum())
    if bad:
        return f"{path}: {bad} NaN/inf pixels"
    return None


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

def load_light(path: str | os.PathLike, height: int, *, azimuth_deg: float = 0.0) -> np.ndarray:
    """Read a lat-long map from a file at the field's resolution, optionally rotated.

    Parameters
    ----------
    path : EXR/HDR lat-long map (docs/CONVENTIONS.md orientation).
    height : map height the field uses; other sizes are resampled with energy
        preserved (:func:`stages.latlong.resample_latlong`).
    azimuth_deg : rotation about +y (:func:`stages.latlong.rotate_azimuth`).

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
