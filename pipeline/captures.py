"""Captures in an inbox: find them, read their timestamps, load them as HDR radiance.

A capture (FORMATS.md) is either a single HDR file (``.exr`` / ``.hdr``, linear
float) or an exposure bracket: frames plus a sidecar ``<stem>.bracket.json`` written
last (the commit marker; frames without a sidecar are never looked at)::

    {"format": "relume-bracket/1", "camera": "sky", "device_id": "..." | null,
     "time_utc": "2026-06-01T12:00:00.123+00:00" | null, "device_timestamp_s": 12.5 | null,
     "frames": [{"file": "<stem>_e0.tif", "exposure_time_s": 0.001, "iso": 100}, ...]}

Timestamp order (DESIGN.md): file metadata ``DateTime`` / ``DateTimeOriginal`` /
``Exif:DateTimeOriginal`` ("YYYY:MM:DD HH:MM:SS" camera-local; OpenEXR's ``capDate``
reads as ``DateTime``), in the offset the file states (OpenEXR ``utcOffset``, EXIF
``OffsetTimeOriginal``) or else the camera's configured time zone; then the sidecar's
``time_utc``; then a configured filename pattern (strptime, matched against the
stem, local camera time unless it has ``%z``); otherwise the capture is rejected.
File modification times are never used. Every problem is an :class:`ImageFileError`
naming the file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone as dt_timezone
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np

from pipeline.errors import ConfigError, ImageFileError
from pipeline.imageio import HDR_SUFFIXES, ImageInfo, read_image, read_info
from stages.errors import InputError
from stages.hdr import HdrMerge, merge_brackets

SIDECAR_SUFFIX = ".bracket.json"
SIDECAR_FORMAT = "relume-bracket/1"
METADATA_TIME_KEYS = ("DateTimeOriginal", "Exif:DateTimeOriginal", "DateTime")
_EXIF_TIME = "%Y:%m:%d %H:%M:%S"
_OFFSET_KEYS = ("Exif:OffsetTimeOriginal", "Exif:OffsetTime")
_SUBSEC_KEYS = ("Exif:SubsecTimeOriginal", "Exif:SubsecTime")


@dataclass(frozen=True)
class BracketFrame:
    """One exposure of a bracket: file (absolute), exposure time in seconds, ISO (or None)."""

    file: Path
    exposure_time_s: float
    iso: float | None


@dataclass(frozen=True)
class Sidecar:
    """A parsed ``.bracket.json``."""

    path: Path
    camera: str | None
    device_id: str | None
    time_utc: datetime | None
    device_timestamp_s: float | None
    frames: tuple[BracketFrame, ...]


@dataclass(frozen=True)
class LoadedCapture:
    """A capture as linear HDR radiance.

    Attributes
    ----------
    path : the capture's main file (HDR file or sidecar).
    kind : "hdr" or "bracket".
    radiance : (H, W, 3) float32 linear radiance.
    saturated : (H, W) bool, clipped in every exposure (all False for HDR files).
    n_saturated, n_nonfinite : int counts (pixels).
    exposure_times_s : tuple of float (empty for HDR files).
    """

    path: Path
    kind: str
    radiance: np.ndarray
    saturated: np.ndarray
    n_saturated: int
    n_nonfinite: int
    exposure_times_s: tuple[float, ...]


def is_sidecar(path: str | os.PathLike) -> bool:
    """True for a bracket sidecar (``*.bracket.json``)."""
    return Path(path).name.lower().endswith(SIDECAR_SUFFIX)


def capture_kind(path: str | os.PathLike) -> str:
    """"bracket" for a sidecar, "hdr" for anything else (a single-file capture)."""
    return "bracket" if is_sidecar(path) else "hdr"


def capture_stem(path: str | os.PathLike) -> str:
    """The capture's name without suffixes (``sky_0001.bracket.json`` -> ``sky_0001``)."""
    p = Path(path)
    return p.name[: -len(SIDECAR_SUFFIX)] if is_sidecar(p) else p.stem


def find_captures(folder: str | os.PathLike,
                  patterns: tuple[str, ...] = ("*.exr", "*.hdr", "*" + SIDECAR_SUFFIX)) -> list[Path]:
    """Captures under ``folder`` (any depth), sorted; dot-files and frames of brackets excluded.

    A bracket is listed by its sidecar; an EXR frame named by a sidecar is part of
    that bracket, not a capture of its own.
    """
    root = Path(folder)
    found = sorted({p for pat in patterns for p in root.rglob(pat) if p.is_file()
                    and not any(part.startswith(".") for part in p.relative_to(root).parts)})
    framed = set()
    for p in found:
        if is_sidecar(p):
            framed.update(capture_files(p)[1:])
    return [p for p in found if p not in framed]


def capture_files(path: str | os.PathLike) -> list[Path]:
    """Every file of a capture, main file first (sidecar, then its frames in order).

    An unreadable sidecar gives just ``[sidecar]``; reading it later raises the reason.
    """
    p = Path(path)
    if not is_sidecar(p):
        return [p]
    try:
        return [p] + [f.file for f in read_sidecar(p).frames]
    except ImageFileError:
        return [p]


def read_sidecar(path: str | os.PathLike) -> Sidecar:
    """Parse and check a bracket sidecar.

    Raises
    ------
    ImageFileError
        Missing/unparsable file, wrong format tag, no frames, a frame without a
        positive exposure time, or an unparsable ``time_utc``.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ImageFileError(f"{p}: no such sidecar") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ImageFileError(f"{p}: unreadable bracket sidecar ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != SIDECAR_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ImageFileError(f"{p}: expected a sidecar with format {SIDECAR_FORMAT!r}, got {got!r}")
    frames_in = data.get("frames")
    if not isinstance(frames_in, list) or not frames_in:
        raise ImageFileError(f"{p}: 'frames' must be a non-empty list of exposures")
    frames = []
    for i, f in enumerate(frames_in):
        if not isinstance(f, dict) or not isinstance(f.get("file"), str):
            raise ImageFileError(f"{p}: frames[{i}] needs a 'file' name, got {f!r}")
        t = f.get("exposure_time_s")
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not np.isfinite(t) or t <= 0:
            raise ImageFileError(f"{p}: frames[{i}].exposure_time_s must be > 0 seconds, got {t!r}")
        iso = f.get("iso")
        frames.append(BracketFrame(file=p.parent / f["file"], exposure_time_s=float(t),
                                   iso=float(iso) if isinstance(iso, (int, float)) else None))
    time_utc = data.get("time_utc")
    when = None
    if time_utc is not None:
        try:
            when = datetime.fromisoformat(str(time_utc))
        except ValueError:
            raise ImageFileError(f"{p}: time_utc {time_utc!r} is not an ISO 8601 time") from None
        if when.tzinfo is None:
            raise ImageFileError(f"{p}: time_utc {time_utc!r} has no UTC offset (expected e.g. '+00:00')")
        when = when.astimezone(dt_timezone.utc)
    device_ts = data.get("device_timestamp_s")
    return Sidecar(path=p, camera=data.get("camera"), device_id=data.get("device_id"), time_utc=when,
                   device_timestamp_s=float(device_ts) if isinstance(device_ts, (int, float)) else None,
                   frames=tuple(frames))


def _zone(name: str) -> ZoneInfo:
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        raise ConfigError(f"timezone: unknown IANA time zone {name!r} (e.g. 'UTC', 'Europe/Zurich')") from None


def _parse_offset(text: str) -> dt_timezone | None:
    """EXIF OffsetTime "+02:00" as a fixed zone (None if unparsable)."""
    try:
        return datetime.strptime(text.strip().replace(":", ""), "%z").tzinfo  # type: ignore[return-value]
    except ValueError:
        return None


def metadata_time(info: ImageInfo, zone: ZoneInfo) -> tuple[datetime, str] | None:
    """The capture time in an image's metadata, as aware UTC (None if there is none).

    Raises
    ------
    ImageFileError
        If a time attribute is present but not "YYYY:MM:DD HH:MM:SS".
    """
    attrs = info.attributes
    for key in METADATA_TIME_KEYS:
        value = attrs.get(key)
        if not value:
            continue
        text = str(value).strip()
        try:
            local = datetime.strptime(text[:19], _EXIF_TIME)
        except ValueError:
            raise ImageFileError(f"{info.path}: metadata {key}={text!r} is not a time "
                                 f"'YYYY:MM:DD HH:MM:SS'") from None
        for sub_key in _SUBSEC_KEYS:
            sub = str(attrs.get(sub_key, "")).strip()
            if sub.isdigit():
                local += timedelta(seconds=float("0." + sub))
                break
        if "utcOffset" in attrs:  # OpenEXR: UTC = local time + utcOffset
            utc = local.replace(tzinfo=dt_timezone.utc) + timedelta(seconds=float(attrs["utcOffset"]))
            return utc, f"metadata:{key}+utcOffset"
        for off_key in _OFFSET_KEYS:
            tz = _parse_offset(str(attrs.get(off_key, "")))
            if tz is not None:
                return local.replace(tzinfo=tz).astimezone(dt_timezone.utc), f"metadata:{key}+{off_key}"
        return local.replace(tzinfo=zone).astimezone(dt_timezone.utc), f"metadata:{key}"
    return None


def filename_time(path: str | os.PathLike, pattern: str, zone: ZoneInfo) -> datetime | None:
    """Time encoded in the capture's stem by a strptime ``pattern`` (None if it does not match).

    The pattern must match the whole stem; local camera time unless it contains ``%z``.
    """
    stem = capture_stem(path)
    try:
        parsed = datetime.strptime(stem, pattern)
    except ValueError:
        return None
    if parsed.tzinfo is None:
        parsed = parsed.replace(tzinfo=zone)
    return parsed.astimezone(dt_timezone.utc)


def capture_time(path: str | os.PathLike, *, timezone: str = "UTC",
                 filename_pattern: str | None = None) -> tuple[datetime, str]:
    """The camera-clock time of a capture, as an aware UTC datetime, and where it came from.

    Parameters
    ----------
    path : the capture's main file (HDR file or sidecar).
    timezone : IANA zone of the camera clock, for local times without an offset.
    filename_pattern : strptime pattern for the stem, tried last.

    Returns
    -------
    (datetime in UTC, source) with source "metadata:<key>[+offset key]", "sidecar:time_utc"
    or "filename".

    Raises
    ------
    ImageFileError
        Unreadable file, unparsable metadata time, or no timestamp at all.
    """
    p = Path(path)
    zone = _zone(timezone)
    sidecar = read_sidecar(p) if is_sidecar(p) else None
    first = sidecar.frames[0].file if sidecar else p
    info, _ = read_info(first)
    found = metadata_time(info, zone)
    if found is not None:
        return found
    if sidecar is not None and sidecar.time_utc is not None:
        return sidecar.time_utc, "sidecar:time_utc"
    if filename_pattern:
        when = filename_time(p, filename_pattern, zone)
        if when is not None:
            return when, "filename"
    tried = "metadata " + "/".join(METADATA_TIME_KEYS) + (", sidecar time_utc" if sidecar else "")
    tried += f", filename pattern {filename_pattern!r}" if filename_pattern else ", no filename pattern set"
    raise ImageFileError(f"{p}: no timestamp (tried {tried}); file times are never used")


def load_response(spec: str | os.PathLike | None, *, key: str = "response") -> np.ndarray | None:
    """The configured inverse response: None for "linear"/None, else a .npy or .csv curve.

    ``key`` is the config key path named in errors (e.g. ``cameras.city.response``).
    """
    if spec is None or str(spec) == "linear":
        return None
    p = Path(spec)
    try:
        curve = np.load(p) if p.suffix.lower() == ".npy" else np.loadtxt(p, delimiter=",", ndmin=1)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{key}: cannot read inverse response curve {p} ({exc})") from None
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim not in (1, 2) or (curve.ndim == 2 and curve.shape[1] != 3) or len(curve) < 2:
        raise ConfigError(f"{key}: {p} must hold a (K,) or (K, 3) curve, got shape {curve.shape}")
    return curve


def read_capture(path: str | os.PathLike, *, response: np.ndarray | None = None,
                 merge_options: dict[str, Any] | None = None) -> LoadedCapture:
    """Load a capture as linear radiance: an HDR file as is, a bracket merged.

    Parameters
    ----------
    path : HDR file (``.exr``/``.hdr``) or bracket sidecar.
    response : inverse camera response for brackets (:func:`stages.hdr.merge_brackets`).
    merge_options : other keyword arguments of ``merge_brackets`` (low, high, read_noise, ...).

    Raises
    ------
    ImageFileError
        Corrupt/truncated files, integer (8/16-bit) data where HDR was expected, a
        bracket exposure missing or of another size. NaN/inf pixels are not an
        error: they are counted in ``n_nonfinite`` for the stage to mask.
    """
    p = Path(path)
    if not is_sidecar(p):
        return _read_hdr(p)
    sidecar = read_sidecar(p)
    frames, times = [], []
    for i, frame in enumerate(sidecar.frames):
        if not frame.file.is_file():
            raise ImageFileError(f"{p}: bracket exposure {i} ({frame.file.name}, "
                                 f"{frame.exposure_time_s:g} s) is missing")
        pixels, info = read_image(frame.file)
        if frames and pixels.shape != frames[0].shape:
            raise ImageFileError(f"{frame.file}: size {pixels.shape[1]}x{pixels.shape[0]} differs from "
                                 f"the bracket's first exposure ({frames[0].shape[1]}x{frames[0].shape[0]})")
        frames.append(pixels)
        times.append(frame.exposure_time_s)
    try:
        merged: HdrMerge = merge_brackets(np.stack(frames), np.asarray(times), response=response,
                                          **(merge_options or {}))
    except InputError as exc:
        raise ImageFileError(f"{p}: cannot merge the bracket ({exc})") from None
    return LoadedCapture(path=p, kind="bracket", radiance=merged.radiance, saturated=merged.saturated,
                         n_saturated=merged.n_saturated, n_nonfinite=merged.n_nonfinite,
                         exposure_times_s=tuple(times))


def _read_hdr(p: Path) -> LoadedCapture:
    if p.suffix.lower() not in HDR_SUFFIXES:
        raise ImageFileError(f"{p}: a single-file capture must be HDR ({', '.join(HDR_SUFFIXES)}); "
                             f"for 8/16-bit frames write an exposure bracket with a sidecar")
    pixels, info = read_image(p)
    if not info.is_float:
        raise ImageFileError(f"{p}: holds {info.pixel_type} pixels where linear float HDR was expected")
    finite = np.isfinite(pixels).all(axis=-1)
    return LoadedCapture(path=p, kind="hdr", radiance=pixels, saturated=np.zeros(pixels.shape[:2], bool),
                         n_saturated=0, n_nonfinite=int((~finite).sum()), exposure_times_s=())
