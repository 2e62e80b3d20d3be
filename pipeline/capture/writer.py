"""Write one bracket into the camera's inbox: frames first, then the sidecar (the commit marker).

Layout: ``<folder>/<YYYY-MM-DD>/<camera>_<YYYYmmdd_HHMMSS>_e<i>.tif`` (or ``.exr``) and
``<camera>_<YYYYmmdd_HHMMSS>.bracket.json`` (format ``relume-bracket/1``, docs/FORMATS.md),
dates in UTC. Frames and sidecar are written under hidden temporary names
(:func:`pipeline.atomic.atomic_paths`: ``.<stem>.tmp<pid><suffix>``), renamed when every
file of the bracket is on disk, the sidecar last, so ingestion never sees half a bracket.

Each frame carries its capture facts: ``DateTime``/``Exif:DateTimeOriginal`` (the host
clock in the camera's configured time zone, as docs/FORMATS.md has ingest read it, with
``Exif:OffsetTime`` and, in EXR, ``utcOffset``), ``ExposureTime``, the ISO
(``Exif:ISOSpeed``; ``isoSpeed`` in EXR), the device id (``Exif:BodySerialNumber``) and,
in ``ImageDescription``, all of them as JSON including the device timestamp.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Sequence
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np

from pipeline.atomic import atomic_paths
from pipeline.capture.sources import Frame
from pipeline.errors import ImageFileError
from pipeline.imageio import write_image
from stages.errors import InputError

__all__ = ["BRACKET_FORMAT", "SIDECAR_SUFFIX", "FRAME_SUFFIX", "bracket_stem", "frame_attributes",
           "write_bracket", "clear_partials"]

log = logging.getLogger(__name__)

BRACKET_FORMAT = "relume-bracket/1"
#: What :func:`pipeline.atomic.temporary_name` makes of a name (possibly twice, OpenImageIO's own).
_TEMP_NAME = re.compile(r"\.tmp\d+")
SIDECAR_SUFFIX = ".bracket.json"
FRAME_SUFFIX = {"tiff16": ".tif", "exr": ".exr"}


def bracket_stem(camera: str, time_utc: datetime) -> str:
    """``<camera>_<YYYYmmdd_HHMMSS>`` of the bracket's first frame, in UTC."""
    return f"{camera}_{time_utc.astimezone(timezone.utc):%Y%m%d_%H%M%S}"


def frame_attributes(meta: dict[str, Any], file_format: str, zone: str = "UTC") -> dict[str, Any]:
    """Image metadata for one frame from its source metadata (see :mod:`pipeline.capture.sources`).

    ``zone`` is the IANA time zone the camera's ``DateTime`` is read in (``cameras.<camera>.timezone``).
    """
    when = meta["time_utc"].astimezone(timezone.utc)
    local = when.astimezone(ZoneInfo(zone))
    offset = local.utcoffset()
    stamp = f"{local:%Y:%m:%d %H:%M:%S}"
    sign, minutes = ("-" if offset < timedelta(0) else "+"), abs(offset) // timedelta(minutes=1)
    offset_text = f"{sign}{minutes // 60:02d}:{minutes % 60:02d}"
    facts = {"exposure_time_s": float(meta["exposure_time_s"]), "iso": int(meta["iso"]),
             "device_id": meta["device_id"], "device_timestamp_s": meta["device_timestamp_s"],
             "time_utc": when.isoformat(timespec="milliseconds")}
    attrs: dict[str, Any] = {
        "DateTime": stamp, "Exif:DateTimeOriginal": stamp, "Exif:OffsetTime": offset_text,
        "Exif:OffsetTimeOriginal": offset_text, "Exif:SubsecTimeOriginal": f"{when.microsecond // 1000:03d}",
        "ExposureTime": float(meta["exposure_time_s"]), "Exif:ISOSpeed": int(meta["iso"]),
        "Software": "relume capture", "ImageDescription": json.dumps(facts, sort_keys=True),
    }
    if meta["device_id"] is not None:
        attrs["Exif:BodySerialNumber"] = str(meta["device_id"])
    if file_format == "exr":
        # OpenEXR: UTC = local time + utcOffset (seconds).
        attrs.update({"utcOffset": -offset.total_seconds(), "isoSpeed": float(meta["iso"])})
    return attrs


def _stored_pixels(pixels: np.ndarray, file_format: str, name: str) -> np.ndarray:
    """uint16 for 16-bit TIFF, float32 for EXR (16-bit values / 65535: exact in float32)."""
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise InputError(f"{name}: expected (H, W, 3) pixels, got shape {pixels.shape}")
    if file_format == "exr":
        return pixels.astype(np.float32) / np.float32(65535.0) if pixels.dtype == np.uint16 \
            else pixels.astype(np.float32)
    if pixels.dtype == np.uint16:
        return pixels
    if pixels.dtype.kind == "f":
        return np.round(np.clip(pixels, 0.0, 1.0) * 65535.0).astype(np.uint16)
    raise InputError(f"{name}: expected uint16 or float pixels, got {pixels.dtype}")


def _free_stem(folder: Path, stem: str, suffix: str, count: int) -> str:
    """``stem`` or ``stem_2``, ``stem_3``... so two brackets in one second never collide."""
    candidate, n = stem, 1
    while (folder / f"{candidate}{SIDECAR_SUFFIX}").exists() or any(
            (folder / f"{candidate}_e{i}{suffix}").exists() for i in range(count)):
        n += 1
        candidate = f"{stem}_{n}"
    return candidate


def write_bracket(folder: str | os.PathLike, camera: str, frames: Sequence[Frame], *,
                  file_format: str = "tiff16", zone: str = "UTC") -> Path:
    """Write a bracket's frames and then its sidecar; return the sidecar's path.

    Parameters
    ----------
    folder : the camera's inbox folder (a ``YYYY-MM-DD`` subfolder is made per UTC day).
    camera : "sky" or "city".
    frames : ``(pixels, metadata)`` pairs from a :class:`~pipeline.capture.sources.BracketSource`,
        shortest exposure first; pixels (H, W, 3) uint16, or float (clipped to [0, 1] for
        16-bit TIFF).
    file_format : "tiff16" (16-bit TIFF) or "exr" (float EXR).
    zone : IANA time zone of the frames' ``DateTime`` (the camera's configured zone);
        folder and file names are always UTC.

    Raises
    ------
    InputError, ImageFileError
        Nothing is left under a final name when a frame cannot be written.
    """
    if not frames:
        raise InputError(f"write_bracket: no frames for camera {camera!r}")
    if file_format not in FRAME_SUFFIX:
        raise InputError(f"file_format: expected one of {sorted(FRAME_SUFFIX)}, got {file_format!r}")
    suffix = FRAME_SUFFIX[file_format]
    first = frames[0][1]
    when = first["time_utc"].astimezone(timezone.utc)
    day = Path(folder) / f"{when:%Y-%m-%d}"
    day.mkdir(parents=True, exist_ok=True)
    stem = _free_stem(day, bracket_stem(camera, when), suffix, len(frames))
    names = [f"{stem}_e{i}{suffix}" for i in range(len(frames))]
    sidecar = day / f"{stem}{SIDECAR_SUFFIX}"
    with atomic_paths([*(day / name for name in names), sidecar]) as temps:
        for (pixels, meta), name, tmp in zip(frames, names, temps):
            write_image(tmp, _stored_pixels(pixels, file_format, name),
                        attributes=frame_attributes(meta, file_format, zone),
                        pixel_type="float" if file_format == "exr" else "uint16")
        _write_sidecar(temps[-1], sidecar, camera, frames, names)
    log.debug("wrote bracket %s (%d frames)", sidecar, len(frames))
    return sidecar


def _write_sidecar(tmp: Path, path: Path, camera: str, frames: Sequence[Frame], names: list[str]) -> None:
    """Write the sidecar of ``path`` to its temporary ``tmp`` (renamed last, by the caller)."""
    first = frames[0][1]
    doc = {
        "format": BRACKET_FORMAT, "camera": camera, "device_id": first["device_id"],
        "time_utc": first["time_utc"].astimezone(timezone.utc).isoformat(timespec="milliseconds"),
        "device_timestamp_s": first["device_timestamp_s"],
        "frames": [{"file": name, "exposure_time_s": float(meta["exposure_time_s"]), "iso": int(meta["iso"])}
                   for name, (_, meta) in zip(names, frames)],
    }
    try:
        tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ImageFileError(f"{path}: cannot write bracket sidecar ({exc})") from exc


def clear_partials(folder: str | os.PathLike, camera: str) -> int:
    """Delete temporaries a killed capture of ``camera`` left under ``folder``; return how many.

    Only the hidden temporaries of this camera's brackets (``.<camera>_*.tmp<pid>*``, and
    OpenImageIO temporaries of them) are touched; frames and sidecars under final names never are.
    """
    root = Path(folder)
    if not root.is_dir():
        return 0
    stale = [p for p in root.rglob(f".*{camera}_*.tmp*")
             if p.is_file() and p.name.lstrip(".").startswith(f"{camera}_") and _TEMP_NAME.search(p.name)]
    for path in stale:
        path.unlink(missing_ok=True)
        log.warning("removed %s, left by an interrupted capture", path)
    return len(stale)
