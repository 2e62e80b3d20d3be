"""Solar position against pysolar (NREL SPA) and analytic facts; the sun's world direction."""

import datetime as dt
import warnings

import numpy as np
import pytest

from stages import latlong
from stages.errors import InputError
from stages.solar import solar_position, sun_direction

ANGLE_TOL_DEG = 0.05          # our NOAA/Meeus position vs pysolar's SPA
EQUINOX_TOL_DEG = 0.05        # declination at the equinox instant vs 0
NOON_SYMMETRY_TOL_DEG = 0.02  # elevation mirror symmetry about solar noon


def _utc(*args) -> float:
    return dt.datetime(*args, tzinfo=dt.timezone.utc).timestamp()


def _angle_deg(a, b):
    return np.rad2deg(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def test_matches_pysolar_spa(rng):
    from pysolar.solar import get_altitude, get_azimuth

    times = rng.uniform(_utc(2001, 1, 1), _utc(2023, 12, 31), 120)
    lats, lons = rng.uniform(-70, 70, 120), rng.uniform(-180, 180, 120)
    ours, ref = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pysolar's leap-second notices
        for t, lat, lon in zip(times, lats, lons):
            e, a = solar_position(t, lat, lon)
            when = dt.datetime.fromtimestamp(t, dt.timezone.utc)
            pe = get_altitude(lat, lon, when, pressure=0)  # pressure 0: no refraction
            pa = get_azimuth(lat, lon, when)
            ours.append(sun_direction(e, a)[0])
            ref.append(sun_direction(np.deg2rad([pe]), np.deg2rad([pa]))[0])
    assert _angle_deg(np.array(ours), np.array(ref)).max() < ANGLE_TOL_DEG


def test_equinox_noon_elevation_is_colatitude():
    # March equinox 2024: 2024-03-20 03:06 UTC; the sun is overhead at longitude where
    # it is solar noon then, and at solar noon anywhere on that meridian elevation = 90 - |lat|.
    t = _utc(2024, 3, 20, 3, 6)
    times = t + np.linspace(-12, 12, 20001) * 3600.0 / 24  # +-30 min around t, fine grid
    for lat in (-60.0, -20.0, 0.0, 35.0, 52.5):
        # meridian with solar noon at t: 180 deg minus 15 deg per UTC hour, corrected by search
        lons = np.linspace(130.0, 150.0, 2001)
        best = max(lons, key=lambda lon: solar_position(t, lat, lon)[0][0])
        e, _ = solar_position(times, lat, best)
        assert abs(np.rad2deg(e.max()) - (90.0 - abs(lat))) < EQUINOX_TOL_DEG


def test_sunrise_sunset_symmetric_about_noon():
    lat, lon = 42.36, -71.06  # Boston
    times = _utc(2023, 6, 21, 0, 0) + np.arange(0, 86400, 10.0)
    e, a = solar_position(times, lat, lon)
    noon = np.argmax(e)
    k = np.arange(1, 2000)
    mirrored = np.rad2deg(e[noon - k] - e[noon + k])
    assert np.abs(mirrored).max() < NOON_SYMMETRY_TOL_DEG
    assert abs(np.rad2deg(a[noon]) - 180.0) < 0.5       # the noon sun is due south
    rise = np.flatnonzero((e[:-1] < 0) & (e[1:] >= 0))
    # geometric sunrise azimuth: cos A = sin(decl) / cos(lat), decl = 23.44 deg at the solstice
    expected = np.rad2deg(np.arccos(np.sin(np.deg2rad(23.44)) / np.cos(np.deg2rad(lat))))
    assert abs(np.rad2deg(a[rise[0]]) - expected) < 0.1


def test_known_summer_solstice_noon_boston():
    # solstice: declination = obliquity 23.44 deg, noon elevation = 90 - 42.36 + 23.44
    times = _utc(2023, 6, 21, 16, 0) + np.arange(0, 7200, 5.0)
    e, _ = solar_position(times, 42.36, -71.06)
    assert abs(np.rad2deg(e.max()) - (90 - 42.36 + 23.44)) < 0.05


def test_datetime_input_and_errors():
    when = dt.datetime(2023, 6, 21, 12, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    e1, a1 = solar_position(when, 45.0, 7.0)
    e2, a2 = solar_position(when.timestamp(), 45.0, 7.0)
    np.testing.assert_array_equal(e1, e2)
    with pytest.raises(InputError, match="timezone-aware"):
        solar_position(dt.datetime(2023, 6, 21, 12), 45.0, 7.0)
    with pytest.raises(InputError, match="latitude_deg"):
        solar_position(0.0, 95.0, 7.0)


def test_sun_direction_frame_and_map_placement():
    d = sun_direction(np.zeros(4), np.deg2rad([0.0, 90.0, 180.0, 270.0]))
    np.testing.assert_allclose(d, [[0, 0, 1], [-1, 0, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)
    # north at the map centre, east a quarter width to the right
    col, _ = latlong.direction_to_pixel(d, 64)
    np.testing.assert_allclose(col[:2], [64.0, 96.0])
    # heading: +z points to azimuth 90 (east) -> the east sun is straight ahead
    np.testing.assert_allclose(sun_direction([0.3], [np.pi / 2], 90.0)[0],
                               [0, np.sin(0.3), np.cos(0.3)], atol=1e-12)


# ----------------------------------------------------------------------------- refraction

REFRACTION_BENNETT_TOL_ARCMIN = 0.1   # Saemundsson vs Bennett, the agreement Meeus (ch. 16) states
HORIZON_REFRACTION_ARCMIN = 34.5      # standard refraction at apparent altitude 0 (Meeus ch. 16)
HORIZON_TOL_ARCMIN = 0.6


def _bennett_arcmin(apparent_deg):
    """Bennett (1982): refraction from the apparent altitude, arcminutes."""
    return 1.0 / np.tan(np.deg2rad(apparent_deg + 7.31 / (apparent_deg + 4.4)))


def test_refraction_inverts_bennett():
    from stages.solar import refraction_deg

    apparent = np.linspace(0.0, 89.0, 179)
    true = apparent - _bennett_arcmin(apparent) / 60.0
    ours = refraction_deg(true) * 60.0
    assert np.abs(ours - _bennett_arcmin(apparent)).max() < REFRACTION_BENNETT_TOL_ARCMIN
    # at the horizon: the published standard value; overhead: none
    horizon = refraction_deg(-HORIZON_REFRACTION_ARCMIN / 60.0) * 60.0
    assert abs(horizon - HORIZON_REFRACTION_ARCMIN) < HORIZON_TOL_ARCMIN
    assert refraction_deg(90.0) * 60.0 < 0.01


def test_apparent_position_lifts_only_elevation():
    from stages.solar import refraction_deg

    times = _utc(2024, 6, 21, 4, 0) + np.arange(0, 16 * 3600, 600.0)
    e0, a0 = solar_position(times, 47.37, 8.54)
    e1, a1 = solar_position(times, 47.37, 8.54, refraction=True)
    np.testing.assert_array_equal(a0, a1)
    np.testing.assert_allclose(np.rad2deg(e1 - e0), refraction_deg(np.rad2deg(e0)), rtol=0, atol=1e-12)
    below = np.rad2deg(e0) < -1.0  # night: the lift stays finite and small
    assert np.all(np.isfinite(e1)) and np.all(np.rad2deg(e1 - e0)[below] < 0.8)
