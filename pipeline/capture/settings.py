"""Validated settings of one OAK camera's capture (the ``capture`` block of a camera in the site config).

Every key is checked (pydantic v2, unknown keys are errors). Durations are written
like ``"2min"``, ``"30s"``, ``"1h"``, ``"1.5s"`` or ``"500ms"`` (a bare number is seconds).
"""

from __future__ import annotations

import re
from datetime import time, timedelta
from pathlib import Path
from typing import Annotated, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

from pipeline.capture.planning import exposure_times

__all__ = [
    "parse_duration", "Duration", "ExposureSettings", "WindowSettings", "ReconnectSettings",
    "CaptureSettings",
]

_DURATION = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*(ms|s|sec|min|m|h)?\s*$")
_UNIT_S = {"ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0, None: 1.0}
MAX_DURATION_S = 366 * 86400.0  # a year: anything longer is a typo


def parse_duration(value: object) -> timedelta:
    """A duration from ``"2min"``, ``"30s"``, ``"1h"``, ``"500ms"``, a number of seconds or a timedelta.

    Raises
    ------
    ValueError
        Naming what arrived and the accepted forms (pydantic turns it into a
        validation error that names the config key).
    """
    if isinstance(value, timedelta):
        seconds = value.total_seconds()
    elif isinstance(value, bool):
        raise ValueError(f"expected a duration such as '2min', got {value!r}")
    elif isinstance(value, (int, float)):
        seconds = float(value)
    else:
        match = _DURATION.match(value) if isinstance(value, str) else None
        if match is None:
            raise ValueError(f"expected a duration such as '2min', '30s', '1h' or '500ms', got {value!r}")
        seconds = float(match.group(1)) * _UNIT_S[match.group(2)]
    if not 0.0 <= seconds <= MAX_DURATION_S:  # also refuses NaN and inf
        raise ValueError(f"expected a duration from 0 to {MAX_DURATION_S:g} s (a year), got {value!r}")
    return timedelta(seconds=seconds)


Duration = Annotated[timedelta, BeforeValidator(parse_duration)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ExposureSettings(_Strict):
    """The exposure bracket: ``base_s`` times ``ratio**i`` for i < ``count`` (paper §6: four
    exponentially increasing exposures), or an explicit list ``times_s`` (not both)."""

    base_s: float = Field(0.0005, gt=0, description="shortest exposure, seconds")
    count: int = Field(4, ge=1, le=16, description="frames per bracket")
    ratio: float = Field(4.0, gt=1, description="factor between consecutive exposures")
    times_s: tuple[float, ...] | None = Field(None, description="explicit exposures, seconds, increasing")

    @model_validator(mode="after")
    def _one_form(self) -> "ExposureSettings":
        if self.times_s is None:
            return self
        both = sorted({"base_s", "count", "ratio"} & self.model_fields_set)
        if both:
            raise ValueError(f"give either times_s or base_s/count/ratio, got times_s and {', '.join(both)}")
        if not self.times_s:
            raise ValueError("times_s: expected at least one exposure time, got an empty list")
        if any(t <= 0 for t in self.times_s):
            raise ValueError(f"times_s: exposure times must be > 0 s, got {list(self.times_s)}")
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:])):
            raise ValueError(f"times_s: exposure times must be strictly increasing, got {list(self.times_s)}")
        return self


class WindowSettings(_Strict):
    """When to capture: between local clock times and/or while the sun is above an elevation.

    Both conditions apply when both are given. ``start`` after ``stop`` spans midnight.
    """

    start: time | None = Field(None, description="local clock time, e.g. '06:30'")
    stop: time | None = Field(None, description="local clock time, e.g. '21:00'")
    timezone: str = Field("UTC", description="IANA zone of start/stop, e.g. 'Europe/Zurich'")
    min_sun_elevation_deg: float | None = Field(
        None, ge=-90, le=90, description="capture only while the sun is above this (e.g. -6: civil twilight)")

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        try:
            ZoneInfo(value)
        except (ZoneInfoNotFoundError, ValueError) as exc:
            raise ValueError(f"unknown IANA time zone {value!r} (e.g. 'UTC', 'Europe/Zurich')") from exc
        return value

    @model_validator(mode="after")
    def _both_or_neither(self) -> "WindowSettings":
        if (self.start is None) != (self.stop is None):
            raise ValueError(f"give both start and stop or neither, got start={self.start}, stop={self.stop}")
        return self


class ReconnectSettings(_Strict):
    """Backoff between attempts to reopen a device that dropped: initial, doubled up to ``max``."""

    initial: Duration = Field(timedelta(seconds=2))
    max: Duration = Field(timedelta(seconds=60))
    factor: float = Field(2.0, ge=1.0)

    @model_validator(mode="after")
    def _ordered(self) -> "ReconnectSettings":
        if self.initial <= timedelta(0) or self.max < self.initial:
            raise ValueError(f"need 0 < initial <= max, got initial={self.initial}, max={self.max}")
        return self


class CaptureSettings(_Strict):
    """How one OAK camera captures HDR brackets into its inbox folder.

    ``pixels``: "raw" reads the sensor's RAW10 Bayer data and demosaics it on the host
    (linear, no white balance, no tone curve: the paper's linear-camera assumption);
    "isp" takes the device's 8-bit RGB, which has the ISP's tone curve applied (the
    merge then needs a response curve).
    """

    device_id: str | None = Field(None, description="OAK device id (MX id); None: the first device found")
    socket: Literal["CAM_A", "CAM_B", "CAM_C", "CAM_D"] = "CAM_A"
    pixels: Literal["raw", "isp"] = "raw"
    bayer: Literal["RGGB", "BGGR", "GRBG", "GBRG"] = Field(
        "BGGR", description="colour filter order of the raw frames' top-left 2x2 block")
    black_level: int = Field(0, ge=0, le=1022, description="raw 10-bit black level subtracted before scaling")
    resolution: tuple[int, int] | None = Field(None, description="(width, height); None: full sensor")
    fps: float = Field(5.0, gt=0, le=60, description="sensor frame rate; the longest exposure is 1/fps")
    exposures: ExposureSettings = ExposureSettings()
    iso: int = Field(100, ge=100, le=1600)
    white_balance_k: int = Field(5500, ge=1000, le=12000, description="fixed colour temperature (AWB is off)")
    lens_position: int | None = Field(None, ge=0, le=255, description=(
        "manual focus of auto-focus models (0..255, device units); None: the device's default"))
    every: Duration = Field(timedelta(minutes=2), description="cadence of brackets (paper §6: two minutes)")
    window: WindowSettings = WindowSettings()
    output: Path | None = Field(None, description="the camera's inbox folder; None: <site inbox>/<camera>")
    format: Literal["tiff16", "exr"] = "tiff16"
    frame_timeout: Duration = Field(timedelta(seconds=5), description="longest wait for one frame")
    reconnect: ReconnectSettings = ReconnectSettings()

    @field_validator("every")
    @classmethod
    def _positive(cls, value: timedelta) -> timedelta:
        if value <= timedelta(0):
            raise ValueError(f"expected a positive cadence, got {value}")
        return value

    @model_validator(mode="after")
    def _exposures_fit_frame_rate(self) -> "CaptureSettings":
        times = exposure_times(self.exposures)
        longest = times[-1]
        if longest > 1.0 / self.fps:
            raise ValueError(f"exposures: longest exposure {longest:g} s exceeds the frame time "
                             f"1/fps = {1.0 / self.fps:g} s; lower fps or the exposures")
        if times[0] < 1e-6:
            raise ValueError(f"exposures: the shortest exposure the device takes is 1 us, got {times[0]:g} s")
        return self
