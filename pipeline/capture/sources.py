"""Where bracket frames come from: the :class:`BracketSource` interface and a file-backed source.

A source returns, for a :class:`~pipeline.capture.planning.BracketPlan`, one
``(pixels, metadata)`` pair per planned exposure, in the plan's order:

- ``pixels``: (H, W, 3) ``uint16`` camera values (full scale 65535) or ``float32``
  (values as stored in an EXR), linear camera RGB.
- ``metadata``: ``exposure_time_s`` (float, as the device reports it), ``iso`` (int),
  ``device_id`` (str or None), ``device_timestamp_s`` (float seconds of the device's
  monotonic clock, or None), ``time_utc`` (aware UTC datetime, host clock at capture).

:class:`FileSource` replays image files behind the same interface (tests, dry runs);
:mod:`pipeline.capture.oak` is the real camera.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pipeline.capture.planning import BracketPlan
from pipeline.errors import DeviceError
from pipeline.imageio import read_image

__all__ = ["Frame", "BracketSource", "FileSource", "utc_now", "FRAME_KEYS"]

log = logging.getLogger(__name__)

Frame = tuple[np.ndarray, dict[str, Any]]
FRAME_KEYS = ("exposure_time_s", "iso", "device_id", "device_timestamp_s", "time_utc")
_IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".exr", ".hdr")


def utc_now() -> datetime:
    """The host clock as an aware UTC datetime."""
    return datetime.now(timezone.utc)


@runtime_checkable
class BracketSource(Protocol):
    """A camera (or a stand-in) that takes exposure brackets."""

    device_id: str | None

    def frames(self, plan: BracketPlan) -> list[Frame]:
        """Capture one frame per planned exposure, in order; raise DeviceError if the device fails."""
        ...

    def close(self) -> None:
        """Release the device (safe to call twice)."""
        ...


class FileSource:
    """Replays image files as brackets, in name order, wrapping around at the end.

    Each bracket takes the next ``len(plan.exposure_times_s)`` files of ``folder``
    (any depth; names starting with "." are skipped). A file's own ``ExposureTime``
    metadata is reported when present, otherwise the planned exposure. Integer files
    are returned as ``uint16`` (8-bit values scaled by 257, exactly), float files as
    ``float32``.

    Parameters
    ----------
    folder : folder of image files (.tif, .png, .jpg, .exr, .hdr).
    device_id : the id reported in the metadata (default ``"files:<folder name>"``).
    clock : returns the host UTC time (injected by tests).
    """

    def __init__(self, folder: str | os.PathLike, *, device_id: str | None = None,
                 clock: Callable[[], datetime] = utc_now) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DeviceError(f"file source {self.folder}: no such folder")
        self.files = sorted(p for p in self.folder.rglob("*")
                            if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file()
                            and not any(part.startswith(".") for part in p.relative_to(self.folder).parts))
        if not self.files:
            raise DeviceError(f"file source {self.folder}: no image files "
                              f"({', '.join(_IMAGE_SUFFIXES)}) to replay")
        self.device_id = device_id if device_id is not None else f"files:{self.folder.name}"
        self._clock = clock
        self._next = 0

    def frames(self, plan: BracketPlan) -> list[Frame]:
        out = []
        for planned in plan.exposure_times_s:
            path = self.files[self._next % len(self.files)]
            self._next += 1
            pixels, info = read_image(path)
            if not info.is_float:
                pixels = np.round(pixels * 65535.0).astype(np.uint16)
            exposure = info.attributes.get("ExposureTime", info.attributes.get("expTime", planned))
            out.append((pixels, {"exposure_time_s": float(exposure), "iso": plan.iso,
                                 "device_id": self.device_id, "device_timestamp_s": None,
                                 "time_utc": self._clock()}))
        log.debug("file source %s: replayed %d frames", self.folder, len(out))
        return out

    def close(self) -> None:
        """Nothing to release."""
