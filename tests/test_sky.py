"""Procedural skies: sun energy and position, seeding, cover extremes, night, drift."""

import dataclasses

import numpy as np
import pytest

from stages import latlong
from stages.errors import InputError
from stages.solar import solar_position, sun_direction
from stages.synthetic.sky import (SkyParams, cloud_cover_series, procedural_sky, sky_sequence,
                                  sun_solid_angle)

SUN_ENERGY_RTOL = 1e-4       # splatted disk energy vs radiance x solid angle (float32 maps)
SUN_RADIANCE_RTOL = 0.10     # a pixel fully inside a resolved disk vs the disk radiance
SUN_POSITION_TOL_PX = 0.5    # energy centroid vs the solar direction's pixel coordinates
NOON = 1717243200.0 + 4 * 3600.0  # 2024-06-01 16:00 UTC, near solar noon in Boston
BOSTON = (42.36, -71.06)


def _energy(maps, rows=None):
    """Radiance x solid angle summed over a map (N, h, 2h, 3) -> (N, 3)."""
    h = maps.shape[-3]
    w = latlong.solid_angles(h)[:, None, None]
    m = maps.astype(np.float64) * w
    if rows is not None:
        m = m[..., :rows, :, :]
    return m.sum(axis=(-3, -2))


def _sun_only(height, times, **kwargs):
    """(sky with sun, sky with a zero-radiance sun, truth) for the same weather."""
    bright = sky_sequence(times, *BOSTON, height, seed=5, **kwargs)
    dark = sky_sequence(times, *BOSTON, height, seed=5,
                        params=dataclasses.replace(SkyParams(), sun_radiance=0.0), **kwargs)
    return bright, dark


@pytest.mark.parametrize("height", [16, 64, 256, 1024])
def test_sun_energy_is_exact_at_any_map_size(height):
    times = np.array([NOON, NOON - 3 * 3600.0])
    bright, dark = _sun_only(height, times, cover=0.0)
    up = (height + 1) // 2
    disk = _energy(bright.maps, up) - _energy(dark.maps, up)
    expected = bright.sun_disk_radiance * sun_solid_angle(SkyParams().sun_diameter_deg)
    np.testing.assert_allclose(disk, expected, rtol=SUN_ENERGY_RTOL)
    # analytic disk solid angle: 2 pi (1 - cos r), r = 0.2665 deg
    assert abs(sun_solid_angle(0.533) - 6.80e-5) < 0.01e-5


def test_resolved_sun_pixel_has_disk_radiance():
    bright, dark = _sun_only(1024, np.array([NOON]), cover=0.0)
    diff = (bright.maps[0] - dark.maps[0]).astype(np.float64)
    peak = diff.max(axis=(0, 1))
    np.testing.assert_allclose(peak, bright.sun_disk_radiance[0], rtol=SUN_RADIANCE_RTOL)


@pytest.mark.parametrize("height", [64, 256])
def test_sun_lands_at_the_solar_direction(height):
    times = NOON + np.array([-4, -2, 0, 2]) * 3600.0
    bright, dark = _sun_only(height, times, cover=0.0)
    e, a = solar_position(times, *BOSTON)
    col, row = latlong.direction_to_pixel(sun_direction(e, a), height)
    up = height // 2  # the ground below also brightens with the sun: compare the sky only
    diff = (bright.maps - dark.maps)[:, :up].astype(np.float64).sum(-1)
    weight = diff * latlong.solid_angles(height)[:up, None]
    rows, cols = np.mgrid[0:up, 0:2 * height] + 0.5
    for i in range(len(times)):
        w = weight[i] / weight[i].sum()
        assert abs((w * cols).sum() - col[i]) < SUN_POSITION_TOL_PX
        assert abs((w * rows).sum() - row[i]) < SUN_POSITION_TOL_PX
    np.testing.assert_allclose(bright.sun_direction, sun_direction(e, a))


def test_reproducible_by_seed():
    times = NOON + np.arange(3) * 600.0
    a = sky_sequence(times, *BOSTON, 32, seed=11)
    b = sky_sequence(times, *BOSTON, 32, seed=11)
    c = sky_sequence(times, *BOSTON, 32, seed=12)
    np.testing.assert_array_equal(a.maps, b.maps)
    np.testing.assert_array_equal(a.cover, b.cover)
    assert not np.array_equal(a.maps, c.maps)


def test_clear_sky_is_sun_dominated_and_overcast_hides_the_sun():
    times = np.array([NOON])
    clear = sky_sequence(times, *BOSTON, 128, seed=2, cover=0.0)
    overcast = sky_sequence(times, *BOSTON, 128, seed=2, cover=1.0)
    omega_sun = sun_solid_angle(SkyParams().sun_diameter_deg)
    sun_clear = clear.sun_disk_radiance[0] * omega_sun
    sun_over = overcast.sun_disk_radiance[0] * omega_sun
    assert (sun_clear / _energy(clear.maps, 64)[0]).mean() > 0.5
    assert (sun_over / _energy(overcast.maps, 64)[0]).max() < 1e-3
    # direct share of the horizontal irradiance (cos-weighted), a clear day's ~0.8
    y = latlong.directions(128)[:64, :, 1] * latlong.solid_angles(128)[:64, None]
    horizontal = np.einsum("rc,rck->k", y, clear.maps[0, :64].astype(np.float64))
    assert (sun_clear * np.sin(clear.sun_elevation[0]) / horizontal).mean() > 0.7
    assert clear.sun_visible[0] and not overcast.sun_visible[0]
    assert overcast.sun_transmittance[0] < 1e-3


def test_night_is_dark_and_sunless():
    times = np.array([NOON, NOON + 10 * 3600.0])  # 02:00 local: sun well below the horizon
    seq = sky_sequence(times, *BOSTON, 64, seed=1, cover=0.2)
    assert seq.sun_elevation[1] < np.deg2rad(-10)
    day, night = _energy(seq.maps).sum(-1)
    assert night < 1e-3 * day
    assert not seq.sun_visible[1] and seq.sun_visible[0]
    assert np.all(seq.maps >= 0) and np.isfinite(seq.maps).all()


def test_clouds_drift_coherently():
    times = NOON + np.array([0.0, 60.0, 4 * 3600.0])
    seq = sky_sequence(times, *BOSTON, 64, seed=4, cover=0.5,
                       params=dataclasses.replace(SkyParams(), sun_radiance=0.0))
    up = seq.maps[:, 4:28].sum(-1).reshape(3, -1)
    near = np.corrcoef(up[0], up[1])[0, 1]
    far = np.corrcoef(up[0], up[2])[0, 1]
    assert near > 0.95 and far < near - 0.2


def test_cover_series_spans_clear_to_overcast_and_is_pure_in_time():
    times = NOON + np.arange(0, 20 * 86400, 1800.0)
    cover = cloud_cover_series(times, seed=9)
    assert cover.min() == 0.0 and cover.max() == 1.0
    assert 0.1 < np.mean((cover > 0) & (cover < 1))
    np.testing.assert_array_equal(cloud_cover_series(times[100:110], seed=9), cover[100:110])
    assert np.abs(np.diff(cover)).max() < 0.5  # changes smoothly over half an hour


def test_procedural_sky_single_map_and_errors():
    d = latlong.directions(32)[5, 40]  # a pixel centre
    m = procedural_sky(32, d, cover=0.0, seed=0)
    assert m.shape == (32, 64, 3) and m.dtype == np.float32
    col, row = latlong.direction_to_pixel(d, 32)
    assert np.unravel_index(np.argmax(m.sum(-1)), m.shape[:2]) == (int(row), int(col))
    with pytest.raises(InputError, match="cover"):
        procedural_sky(32, [0, 1, 0], cover=1.5)
    with pytest.raises(InputError, match="height"):
        sky_sequence([NOON], *BOSTON, 1, seed=0)
    with pytest.raises(InputError, match="cover"):
        sky_sequence([NOON], *BOSTON, 8, seed=0, cover=[-0.1])
