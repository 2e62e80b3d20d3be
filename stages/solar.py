"""Solar position for a site and time, and the sun's direction in relume's world frame.

The position follows the NOAA solar calculator (Meeus, *Astronomical Algorithms*,
low-precision solar coordinates): within 0.03 degree of NREL's SPA (pysolar) over
2001-2023 in the tests, and of that order for 1800-2200. Elevations are geometric
unless ``refraction=True``: the atmosphere lifts the apparent sun by about 0.5 degree
at the horizon and < 0.02 degree above 45 (:func:`refraction_deg`, Saemundsson's
formula for standard air). What a camera photographs is the apparent sun; near the
horizon the difference moves a glint on a 256-pixel probe by about 0.1 pixel.

World frame (docs/CONVENTIONS.md): right-handed, +y up. By default +z points to true north
and therefore **+x points west** (x = y cross z). In a lat-long map
(:mod:`stages.latlong`) north is the image centre, and because longitude
``atan2(x, z)`` decreases from left to right, west (+x) sits a quarter of the
width left of centre and east a quarter right of it: the map reads like a
panorama seen from the ground facing north (west on the left, east on the right).
``north_heading_deg`` turns the frame: +z then points to that compass azimuth.
"""

from __future__ import annotations

from datetime import datetime

import numpy as np

from stages.errors import InputError, check_array

_UNIX_EPOCH_JD = 2440587.5
_J2000_JD = 2451545.0


def as_posix_seconds(times) -> np.ndarray:
    """Float64 POSIX seconds from seconds or timezone-aware datetimes.

    Parameters
    ----------
    times : float, (N,) array of float POSIX seconds (UTC), an aware ``datetime`` or a sequence of them.

    Returns
    -------
    (N,) float64 seconds (at least 1-D).
    """
    if isinstance(times, datetime):
        times = [times]
    arr = np.asarray(times, dtype=object if _is_datetime_seq(times) else None)
    if arr.dtype == object:
        flat = []
        for t in arr.ravel():
            if not isinstance(t, datetime) or t.tzinfo is None or t.utcoffset() is None:
                raise InputError(f"times: datetimes must be timezone-aware, got {t!r}")
            flat.append(t.timestamp())
        return np.asarray(flat, dtype=np.float64).reshape(arr.shape)
    arr = check_array("times", arr, finite=True)
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(f"times: expected POSIX seconds or aware datetimes, got dtype {arr.dtype}")
    return np.atleast_1d(arr.astype(np.float64))


def _is_datetime_seq(times) -> bool:
    if isinstance(times, np.ndarray):
        return times.dtype == object
    try:
        return len(times) > 0 and isinstance(next(iter(times)), datetime)
    except TypeError:
        return False


def refraction_deg(elevation_deg) -> np.ndarray:
    """Atmospheric refraction of a body at true (geometric) elevation ``elevation_deg``.

    Saemundsson's formula (Sky & Telescope 1986; Meeus, *Astronomical Algorithms*,
    ch. 16) for air at 1010 hPa and 10 C: ``R = 1.02 / tan(h + 10.3 / (h + 5.11))``
    arcminutes, ``h`` in degrees. It inverts Bennett's formula for the apparent
    elevation to within 0.1 arcminute. Below -1 degree (the sun has set even
    when lifted) the refraction at -1 degree is returned, so the result stays
    finite and continuous.

    Parameters
    ----------
    elevation_deg : array of float, true elevation in degrees.

    Returns
    -------
    array of float64 like the input, degrees to add to the true elevation (>= 0).
    """
    h = np.maximum(np.asarray(elevation_deg, dtype=np.float64), -1.0)
    return 1.02 / np.tan(np.deg2rad(h + 10.3 / (h + 5.11))) / 60.0


def solar_position(times, latitude_deg: float, longitude_deg: float, *,
                   refraction: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Solar elevation and azimuth seen from a site, geometric or apparent.

    Parameters
    ----------
    times : (N,) float POSIX seconds (UTC), or a timezone-aware ``datetime`` / sequence of them.
    latitude_deg : float
        Site latitude in degrees, north positive, in [-90, 90].
    longitude_deg : float
        Site longitude in degrees, east positive.
    refraction : bool
        Add the atmospheric refraction (:func:`refraction_deg`): the apparent elevation,
        where a camera sees the sun.

    Returns
    -------
    elevation : (N,) float64, radians above the horizon (negative at night).
    azimuth : (N,) float64, radians from true north, clockwise (east = +pi/2), in [0, 2 pi).
    """
    t = as_posix_seconds(times)
    if not np.isfinite(latitude_deg) or abs(latitude_deg) > 90:
        raise InputError(f"latitude_deg: expected a value in [-90, 90], got {latitude_deg}")
    if not np.isfinite(longitude_deg):
        raise InputError(f"longitude_deg: expected a finite value, got {longitude_deg}")
    jd = t / 86400.0 + _UNIX_EPOCH_JD
    c = (jd - _J2000_JD) / 36525.0  # Julian centuries since J2000
    rad = np.deg2rad

    l0 = np.mod(280.46646 + c * (36000.76983 + c * 0.0003032), 360.0)  # mean longitude, deg
    m = rad(357.52911 + c * (35999.05029 - 0.0001537 * c))  # mean anomaly
    ecc = 0.016708634 - c * (0.000042037 + 0.0000001267 * c)
    centre = (np.sin(m) * (1.914602 - c * (0.004817 + 0.000014 * c))
              + np.sin(2 * m) * (0.019993 - 0.000101 * c) + np.sin(3 * m) * 0.000289)
    omega = rad(125.04 - 1934.136 * c)
    apparent_long = rad(l0 + centre - 0.00569 - 0.00478 * np.sin(omega))
    obliquity = rad(23.0 + (26.0 + (21.448 - c * (46.815 + c * (0.00059 - c * 0.001813))) / 60.0) / 60.0
                    + 0.00256 * np.cos(omega))
    declination = np.arcsin(np.sin(obliquity) * np.sin(apparent_long))

    y = np.tan(obliquity / 2) ** 2
    l0r = rad(l0)
    eq_time_min = 4.0 * np.rad2deg(
        y * np.sin(2 * l0r) - 2 * ecc * np.sin(m) + 4 * ecc * y * np.sin(m) * np.cos(2 * l0r)
        - 0.5 * y * y * np.sin(4 * l0r) - 1.25 * ecc * ecc * np.sin(2 * m))
    minutes_utc = np.mod(t, 86400.0) / 60.0
    true_solar_min = minutes_utc + eq_time_min + 4.0 * longitude_deg
    hour_angle = rad(true_solar_min / 4.0 - 180.0)

    lat = rad(latitude_deg)
    sin_elev = (np.sin(lat) * np.sin(declination)
                + np.cos(lat) * np.cos(declination) * np.cos(hour_angle))
    elevation = np.arcsin(np.clip(sin_elev, -1.0, 1.0))
    if refraction:
        elevation = elevation + np.deg2rad(refraction_deg(np.rad2deg(elevation)))
    azimuth = np.arctan2(np.sin(hour_angle),
                         np.cos(hour_angle) * np.sin(lat) - np.tan(declination) * np.cos(lat)) + np.pi
    return elevation, np.mod(azimuth, 2 * np.pi)


def sun_direction(elevation, azimuth, north_heading_deg: float = 0.0) -> np.ndarray:
    """Unit world vectors towards the sun (or any elevation/azimuth pair).

    Parameters
    ----------
    elevation : (N,) radians above the horizon.
    azimuth : (N,) radians from true north, clockwise (east = +pi/2).
    north_heading_deg : float
        Compass azimuth (degrees, clockwise from north) that world +z points to;
        0 = +z is north (+x west, see the module docstring).

    Returns
    -------
    (N, 3) float64 unit vectors (x, y, z), +y up.
    """
    e = np.atleast_1d(np.asarray(elevation, dtype=np.float64))
    a = np.atleast_1d(np.asarray(azimuth, dtype=np.float64))
    if e.shape != a.shape:
        raise InputError(f"elevation {e.shape} and azimuth {a.shape}: expected equal shapes")
    rel = a - np.deg2rad(north_heading_deg)  # azimuth relative to +z, clockwise seen from above
    ce = np.cos(e)
    # clockwise from +z (seen from +y, right-handed) turns towards -x
    return np.stack([-ce * np.sin(rel), np.sin(e), ce * np.cos(rel)], axis=-1)


def sun_vectors(times, latitude_deg: float, longitude_deg: float, north_heading_deg: float = 0.0
                ) -> np.ndarray:
    """Unit world vectors towards the apparent sun (refraction included) at ``times``.

    Parameters
    ----------
    times : (N,) float POSIX seconds (UTC) or aware datetimes, as :func:`solar_position`.
    latitude_deg, longitude_deg : float, the site, degrees (north, east positive).
    north_heading_deg : float, compass bearing of world +z (:func:`sun_direction`).

    Returns
    -------
    (N, 3) float64 unit vectors, +y up.
    """
    elevation, azimuth = solar_position(times, latitude_deg, longitude_deg, refraction=True)
    return sun_direction(elevation, azimuth, north_heading_deg)


def bearing_to_longitude(bearing_deg, north_heading_deg: float = 0.0):
    """World longitude (``atan2(x, z)``, degrees) of the horizontal direction at compass bearing
    ``bearing_deg`` (clockwise from true north), with world +z at ``north_heading_deg``.

    Longitude grows anticlockwise seen from above while bearings grow clockwise, so
    ``longitude = north_heading_deg - bearing_deg``, wrapped to [-180, 180). The same
    formula turns a longitude back into a bearing (it is its own inverse).
    """
    return np.mod(np.asarray(north_heading_deg - np.asarray(bearing_deg, np.float64)) + 180.0, 360.0) - 180.0


#: The compass points and their bearings, degrees clockwise from true north.
COMPASS = {"N": 0.0, "E": 90.0, "S": 180.0, "W": 270.0}


def compass_vectors(north_heading_deg: float = 0.0) -> dict[str, np.ndarray]:
    """World unit vectors (3,) float64 of the horizon's compass points (:data:`COMPASS`)."""
    return {k: sun_direction(0.0, np.deg2rad(b), north_heading_deg)[0] for k, b in COMPASS.items()}
