"""Capture schedule: cadence grid, clock windows, the daylight window from the solar elevation."""

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from pipeline.capture.schedule import grid_times, in_window, next_capture_time
from pipeline.capture.settings import WindowSettings
from pipeline.errors import ConfigError
from stages.errors import InputError

UTC = timezone.utc
TWO_MIN = timedelta(minutes=2)
# At an equinox on the equator the day is 12 h long, centred on solar noon = 12:00 UTC minus the
# equation of time (+7.4 min on 20 March), so the geometric sunrise is near 06:07 UTC.
EQUINOX_SUNRISE_UTC = datetime(2026, 3, 20, 6, 7, tzinfo=UTC)
SUNRISE_TOL = timedelta(minutes=4)


def test_grid_is_aligned_to_the_cadence():
    t = grid_times(datetime(2026, 6, 1, 12, 0, 30, tzinfo=UTC), TWO_MIN, timedelta(minutes=7))
    expected = [datetime(2026, 6, 1, 12, m, tzinfo=UTC).timestamp() for m in (2, 4, 6)]
    np.testing.assert_array_equal(t, expected)
    on_grid = datetime(2026, 6, 1, 12, 2, tzinfo=UTC)
    assert grid_times(on_grid, TWO_MIN, timedelta(0))[0] == on_grid.timestamp()


def test_naive_time_is_an_error():
    with pytest.raises(InputError, match="timezone-aware"):
        grid_times(datetime(2026, 6, 1), TWO_MIN, TWO_MIN)


def test_no_window_is_the_next_grid_point():
    w = WindowSettings()
    assert next_capture_time(datetime(2026, 6, 1, 12, 1, tzinfo=UTC), TWO_MIN, w, None) == \
        datetime(2026, 6, 1, 12, 2, tzinfo=UTC)


def test_local_clock_window_waits_for_the_morning():
    w = WindowSettings(start="06:30", stop="21:00", timezone="Europe/Zurich")  # CEST = UTC+2 in June
    after = datetime(2026, 6, 1, 19, 30, tzinfo=UTC)  # 21:30 local
    assert next_capture_time(after, TWO_MIN, w, None) == datetime(2026, 6, 2, 4, 30, tzinfo=UTC)


def test_window_spanning_midnight():
    w = WindowSettings(start="22:00", stop="02:00")
    t = [datetime(2026, 6, 1, h, tzinfo=UTC).timestamp() for h in (21, 22, 23, 0, 1, 2, 12)]
    assert in_window(np.array(t), w, None).tolist() == [False, True, True, True, True, False, False]


def test_daylight_window_starts_at_sunrise():
    w = WindowSettings(min_sun_elevation_deg=0.0)
    got = next_capture_time(datetime(2026, 3, 20, 0, 0, tzinfo=UTC), TWO_MIN, w, (0.0, 0.0))
    assert abs(got - EQUINOX_SUNRISE_UTC) <= SUNRISE_TOL
    noon = datetime(2026, 3, 20, 12, 0, tzinfo=UTC)
    assert next_capture_time(noon, TWO_MIN, w, (0.0, 0.0)) == noon


def test_polar_night_has_no_slot():
    w = WindowSettings(min_sun_elevation_deg=0.0)
    assert next_capture_time(datetime(2026, 12, 20, tzinfo=UTC), TWO_MIN, w, (80.0, 15.0)) is None


def test_sun_window_needs_the_site():
    with pytest.raises(ConfigError, match="latitude and longitude"):
        in_window(np.array([0.0]), WindowSettings(min_sun_elevation_deg=-6), None)
