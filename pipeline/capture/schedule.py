"""When to capture: a cadence grid, clock-time windows and a daylight window from the sun's elevation.

Capture times lie on a grid of the cadence counted from the POSIX epoch (00:00 UTC),
so two cameras with the same ``every`` take their brackets at the same instants
(which helps pairing, paper §6). A time is inside the window when it is between
``start`` and ``stop`` in the window's time zone (if given) and the sun is above
``min_sun_elevation_deg`` at the site (if given; :func:`stages.solar.solar_position`).
"""

from __future__ import annotations

from datetime import datetime, time, timedelta, timezone
from zoneinfo import ZoneInfo

import numpy as np

from pipeline.capture.settings import WindowSettings
from pipeline.errors import ConfigError
from stages.errors import InputError
from stages.solar import solar_position

__all__ = ["Site", "grid_times", "in_window", "next_capture_time", "SEARCH_HORIZON"]

Site = tuple[float, float]
"""(latitude_deg, longitude_deg) of the capture site, north and east positive."""

_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)

SEARCH_HORIZON = timedelta(days=2)
"""How far ahead :func:`next_capture_time` looks for a slot inside the window."""


def grid_times(after: datetime, every: timedelta, horizon: timedelta) -> np.ndarray:
    """POSIX seconds (N,) float64 of the cadence grid points in ``[after, after + horizon]``.

    The first point is ``after`` itself when it lies on the grid (to the microsecond).
    """
    _require_aware("after", after)
    us = timedelta(microseconds=1)
    step = every // us
    if step <= 0:
        raise InputError(f"every: expected a positive cadence, got {every}")
    start = (after - _EPOCH) // us
    first = -(-start // step) * step  # ceiling on the grid, in exact integer microseconds
    count = max((start + horizon // us - first) // step + 1, 0)
    return (first + step * np.arange(count, dtype=np.int64)) / 1e6


def in_window(times: np.ndarray, window: WindowSettings, site: Site | None) -> np.ndarray:
    """Which of ``times`` (POSIX seconds, (N,)) lie inside the capture window; (N,) bool.

    Raises
    ------
    ConfigError
        If the window asks for a sun elevation but no site latitude/longitude was given.
    """
    t = np.atleast_1d(np.asarray(times, dtype=np.float64))
    ok = np.ones(t.shape, dtype=bool)
    if window.start is not None and window.stop is not None:
        zone = ZoneInfo(window.timezone)
        ok &= np.array([_between(datetime.fromtimestamp(s, zone).time(), window.start, window.stop)
                        for s in t], dtype=bool)
    if window.min_sun_elevation_deg is not None:
        if site is None:
            raise ConfigError("capture.window.min_sun_elevation_deg: needs the site's latitude and "
                              "longitude, none were given")
        elevation, _ = solar_position(t, site[0], site[1])
        ok &= np.rad2deg(elevation) > window.min_sun_elevation_deg
    return ok


def _between(clock: time, start: time, stop: time) -> bool:
    if start <= stop:
        return start <= clock < stop
    return clock >= start or clock < stop  # the window spans midnight


def next_capture_time(after: datetime, every: timedelta, window: WindowSettings,
                      site: Site | None, *, horizon: timedelta = SEARCH_HORIZON) -> datetime | None:
    """The first cadence grid point at or after ``after`` inside the window (aware UTC), or None
    when there is none within ``horizon`` (e.g. polar night with a daylight window)."""
    candidates = grid_times(after, every, horizon)
    inside = np.flatnonzero(in_window(candidates, window, site))
    if inside.size == 0:
        return None
    return datetime.fromtimestamp(float(candidates[inside[0]]), timezone.utc)


def _require_aware(name: str, when: datetime) -> None:
    if when.tzinfo is None or when.utcoffset() is None:
        raise InputError(f"{name}: expected a timezone-aware datetime, got {when!r}")
