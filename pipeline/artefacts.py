"""What passes between the stages, and the one reader and the one writer of each.

Runners exchange these types, never channel stacks: every stage file is written and read
here, channels by name (OpenEXR sorts channels by name, so positions are not stable).

==========================  ==============================  ==================================
artefact                    file                            channels
==========================  ==============================  ==================================
:class:`HdrFrame`           ``hdr/<camera>/<key>.exr``      R, G, B radiance; ``saturated``
:class:`SkyMap` (lat-long)  ``unwrap/<key>.exr``,           R, G, B radiance; ``valid``;
                            ``fill/<key>.exr``              ``saturated``
:class:`RenderedSequence`   ``render/<name>/frames.json``   R, G, B radiance in each frame
                            and the EXR frames it lists
==========================  ==============================  ==================================

Masks have one polarity everywhere, in memory and on disk: True (stored 1.0) means the
named property holds. ``saturated``: clipped in every exposure of the bracket, the value
is only a lower bound (docs/CONVENTIONS.md: never a measurement for a fit). ``valid``: the map holds
the probe's measurement there (an unwrapped map: the directions the sphere shows; a filled
map: those less the camera's reflection, every other pixel is filled from its neighbours).

Each image file says what it is (``relume:artefact``) and in which layout
(``relume:format`` = :data:`FORMAT`); a reader refuses any other, so a file of an older
layout is never misread. The runners that write them put :data:`FORMAT` into their stage
parameters, so raising it redoes every stale file on the next run. The capture's camera
time travels in OpenEXR's ``capDate``/``utcOffset`` (OpenImageIO's ``DateTime``), to the
second.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.errors import ImageFileError
from pipeline.imageio import ImageInfo, read_channels, write_image, write_latlong_exr
from stages.errors import InputError

#: Layout of the stage image files; 1 was the unnamed channel stacks (R, G, B, V/F, S).
FORMAT = 2
RGB = ("R", "G", "B")
VALID = "valid"
SATURATED = "saturated"
_KIND, _FORMAT, _CAMERA = "relume:artefact", "relume:format", "relume:camera"
_TIME_FORMAT = "%Y:%m:%d %H:%M:%S"


@dataclass(frozen=True, eq=False)
class HdrFrame:
    """A capture merged to linear HDR radiance (the ``hdr`` stage's output).

    Attributes
    ----------
    radiance : (H, W, 3) float32, linear scene-referred radiance.
    saturated : (H, W) bool, True where every exposure was clipped.
    time : timezone-aware UTC datetime of the camera's clock (to the second), or None.
    camera : "sky" or "city".
    """

    radiance: np.ndarray
    saturated: np.ndarray
    time: dt.datetime | None
    camera: str

    def __post_init__(self) -> None:
        _check_pixels("HdrFrame", self.radiance, saturated=self.saturated)
        _check_time("HdrFrame", self.time)


@dataclass(frozen=True, eq=False)
class SkyMap:
    """A lat-long sky map (the ``unwrap`` and ``fill`` stages' output), docs/CONVENTIONS.md orientation.

    Attributes
    ----------
    radiance : (h, 2h, 3) float32, linear radiance (outside ``valid``: no measurement in an
        unwrapped map, values filled from the neighbours in a filled one).
    valid : (h, 2h) bool, True where the map holds the probe's measurement.
    saturated : (h, 2h) bool, True where the radiance comes from clipped probe pixels.
    time : timezone-aware UTC datetime of the capture (to the second), or None.
    """

    radiance: np.ndarray
    valid: np.ndarray
    saturated: np.ndarray
    time: dt.datetime | None

    def __post_init__(self) -> None:
        _check_pixels("SkyMap", self.radiance, valid=self.valid, saturated=self.saturated)
        _check_time("SkyMap", self.time)


@dataclass(frozen=True)
class RenderedSequence:
    """A rendered sequence: its manifest ``frames.json`` (written last) and EXR frames.

    Attributes
    ----------
    name, kind : the ``render.sequences`` entry's name and kind ("bars", "rotation", "heldout").
    field : path of the field store the frames were rendered from.
    frames : file names of the frames, in order, in the manifest's folder.
    digests : :func:`pipeline.fieldstore.array_digest` of each frame's pixels.
    pairs : (sky key, city key) of each frame of a ``heldout`` sequence, else None.
    """

    name: str
    kind: str
    field: str
    frames: tuple[str, ...]
    digests: tuple[str, ...]
    pairs: tuple[tuple[str, str], ...] | None = None


def utc_time(posix: float | None) -> dt.datetime | None:
    """A catalog timestamp (POSIX seconds) as the time an artefact carries: UTC, to the second
    (what its file keeps); None stays None."""
    return None if posix is None else dt.datetime.fromtimestamp(int(posix // 1), dt.UTC)


def write_hdr_frame(path: str | os.PathLike, frame: HdrFrame) -> Path:
    """Write an :class:`HdrFrame` as float EXR (channels R, G, B, saturated), atomically."""
    pixels = np.concatenate([frame.radiance, _channel(frame.saturated)], axis=2)
    return write_image(path, pixels, channels=(*RGB, SATURATED),
                       attributes={**_header("HdrFrame", frame.time), _CAMERA: frame.camera})


def read_hdr_frame(path: str | os.PathLike) -> HdrFrame:
    """Read an :class:`HdrFrame` written by :func:`write_hdr_frame`.

    Raises
    ------
    ImageFileError
        The file is not an HDR frame of this :data:`FORMAT` (or unreadable), naming it.
    """
    pixels, info = _read(path, "HdrFrame", (*RGB, SATURATED))
    return HdrFrame(radiance=np.ascontiguousarray(pixels[..., :3]), saturated=pixels[..., 3] > 0.5,
                    time=_time(info), camera=info.attributes[_CAMERA])


def write_sky_map(path: str | os.PathLike, sky: SkyMap) -> Path:
    """Write a :class:`SkyMap` as a float lat-long EXR (R, G, B, valid, saturated), atomically."""
    pixels = np.concatenate([sky.radiance, _channel(sky.valid), _channel(sky.saturated)], axis=2)
    return write_latlong_exr(path, pixels, channels=(*RGB, VALID, SATURATED),
                             attributes=_header("SkyMap", sky.time))


def read_sky_map(path: str | os.PathLike) -> SkyMap:
    """Read a :class:`SkyMap` written by :func:`write_sky_map`.

    Raises
    ------
    ImageFileError
        The file is not a sky map of this :data:`FORMAT` (or unreadable), naming it.
    """
    pixels, info = _read(path, "SkyMap", (*RGB, VALID, SATURATED))
    return SkyMap(radiance=np.ascontiguousarray(pixels[..., :3]), valid=pixels[..., 3] > 0.5,
                  saturated=pixels[..., 4] > 0.5, time=_time(info))


def write_rendered_sequence(path: str | os.PathLike, rendered: RenderedSequence) -> Path:
    """Write the manifest of a rendered sequence (after its frames), atomically."""
    doc: dict[str, Any] = {"sequence": rendered.name, "kind": rendered.kind, "field": rendered.field,
                           "frames": list(rendered.frames), "digests": list(rendered.digests)}
    if rendered.pairs is not None:
        doc["pairs"] = [list(p) for p in rendered.pairs]
    return atomic_write_bytes(Path(path), json.dumps(doc, indent=1).encode())


def read_rendered_sequence(path: str | os.PathLike) -> RenderedSequence:
    """Read a rendered sequence's manifest (its frames: :func:`read_rendered_frames`)."""
    doc = json.loads(Path(path).read_text())
    pairs = doc.get("pairs")
    return RenderedSequence(name=doc["sequence"], kind=doc["kind"], field=doc["field"],
                            frames=tuple(doc["frames"]), digests=tuple(doc["digests"]),
                            pairs=None if pairs is None else tuple((s, c) for s, c in pairs))


def read_rendered_frames(path: str | os.PathLike, rendered: RenderedSequence,
                         indices: Sequence[int]) -> np.ndarray:
    """(B, H, W, 3) float32 linear radiance of the frames ``indices`` of the rendered sequence
    whose manifest is ``path`` (read a batch at a time: a long 4K sequence does not fit in
    memory)."""
    folder = Path(path).parent
    return np.stack([read_channels(folder / rendered.frames[i], RGB)[0] for i in indices])


def _channel(mask: np.ndarray) -> np.ndarray:
    return mask[..., None].astype(np.float32)


def _header(kind: str, time: dt.datetime | None) -> dict[str, Any]:
    # "DateTime" empty: OpenImageIO would otherwise stamp the time of writing, and a redone
    # item would get other bytes (and output hash) for the same pixels.
    when = {"DateTime": ""} if time is None else {"DateTime": time.strftime(_TIME_FORMAT),
                                                  "utcOffset": 0.0}
    return {_KIND: kind, _FORMAT: FORMAT, **when}


def _read(path: str | os.PathLike, kind: str, channels: tuple[str, ...]) -> tuple[np.ndarray, ImageInfo]:
    pixels, info = read_channels(path, channels)
    got_kind, got_format = info.attributes.get(_KIND), info.attributes.get(_FORMAT)
    if got_kind != kind or got_format != FORMAT:
        says = ("has no relume:artefact or relume:format attribute (an older relume's layout?)"
                if got_kind is None and got_format is None else f"is a {got_kind} of format {got_format}")
        raise ImageFileError(f"{info.path}: expected a relume {kind} of format {FORMAT}, the file "
                             f"{says}; `relume run CONFIG` redoes the stage that writes it")
    return pixels, info


def _time(info: ImageInfo) -> dt.datetime | None:
    stamp = info.attributes.get("DateTime")
    if not stamp:
        return None
    local = dt.datetime.strptime(stamp, _TIME_FORMAT).replace(tzinfo=dt.UTC)
    return local + dt.timedelta(seconds=float(info.attributes.get("utcOffset", 0.0)))


def _check_pixels(what: str, radiance: np.ndarray, **masks: np.ndarray) -> None:
    if not (isinstance(radiance, np.ndarray) and radiance.ndim == 3 and radiance.shape[2] == 3
            and radiance.dtype == np.float32):
        raise InputError(f"{what}.radiance: expected (H, W, 3) float32, got {_describe(radiance)}")
    for name, mask in masks.items():
        if not (isinstance(mask, np.ndarray) and mask.dtype == bool and mask.shape == radiance.shape[:2]):
            raise InputError(f"{what}.{name}: expected a bool mask of shape {radiance.shape[:2]}, "
                             f"got {_describe(mask)}")


def _describe(a: Any) -> str:
    return f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__


def _check_time(what: str, time: dt.datetime | None) -> None:
    if time is not None and time.utcoffset() != dt.timedelta(0):
        raise InputError(f"{what}.time: expected a UTC datetime (or None), got {time!r}")

