"""Illuminations (stages.lights): bars tile the domain, energy is kept, rotations are exact."""

import numpy as np
import pytest

from stages import latlong, lights
from stages.errors import InputError
from stages.latlong import directions, solid_angles

#: float32 maps summed in float64: relative agreement expected.
ENERGY_RTOL = 1e-6
#: Exact arithmetic on small integers / dyadic fractions.
EXACT_ATOL = 1e-6


def power(latlong):
    """Radiant power per channel: sum of radiance x pixel solid angle (float64)."""
    h = latlong.shape[-3]
    return (np.asarray(latlong, np.float64) * solid_angles(h)[:, None, None]).sum(axis=(-3, -2))


@pytest.mark.parametrize("orientation, positions, width", [("vertical", 8, 8), ("horizontal", 4, 8),
                                                           ("vertical", 5, 64 / 5)])
def test_non_overlapping_sweep_tiles_the_domain(orientation, positions, width):
    bars = lights.sliding_bars(32, orientation=orientation, positions=positions, width_px=width)
    assert bars.shape == (positions, 32, 64, 3) and bars.dtype == np.float32
    np.testing.assert_allclose(bars.sum(axis=0), 1.0, atol=EXACT_ATOL)


def test_vertical_bar_is_a_band_of_columns_moving_left_to_right():
    bars = lights.sliding_bars(16, positions=4, width_px=8, value=2.5)
    for i, bar in enumerate(bars):
        cols = np.nonzero(bar[0, :, 0])[0]
        np.testing.assert_array_equal(cols, np.arange(8 * i, 8 * i + 8))
        assert (bar[:, cols] == 2.5).all()  # every elevation lit


def test_soft_edge_keeps_each_bar_energy_and_interior_tiling():
    h, positions, width = 32, 8, 8
    hard = lights.sliding_bars(h, positions=positions, width_px=width)
    soft = lights.sliding_bars(h, positions=positions, width_px=width, soft_edge_px=3)
    # bars away from the domain edges keep their pixel-sum exactly
    np.testing.assert_allclose(soft[1:-1].sum(axis=(1, 2)), hard[1:-1].sum(axis=(1, 2)),
                               rtol=ENERGY_RTOL)
    interior = soft.sum(axis=0)[:, 2:-2]
    np.testing.assert_allclose(interior, 1.0, atol=EXACT_ATOL)
    assert 0 < soft[3, 0, 8 * 3 - 1, 0] < 1  # a ramp outside the hard edge


def test_paper_preset_is_100_of_1024_pixels_wide():
    h = 64  # 128-wide map: the bar is 12.5 px
    bars = lights.paper_bar_sweep(h, positions=3)
    np.testing.assert_allclose(bars[:, 0, :, 0].sum(axis=1), 100 / 1024 * 2 * h, rtol=ENERGY_RTOL)
    assert bars[0, 0, 0, 0] == 1.0 and bars[-1, 0, -1, 0] == 1.0  # from edge to edge


def test_width_in_degrees_and_frame_selection():
    by_deg = lights.sliding_bars(18, width_deg=40, positions=6)
    by_px = lights.sliding_bars(18, width_px=40 * 36 / 360, positions=6)
    np.testing.assert_array_equal(by_deg, by_px)
    np.testing.assert_array_equal(lights.sliding_bars(18, width_deg=40, positions=6, frames=[4, 1]),
                                  by_deg[[4, 1]])
    horiz = lights.sliding_bars(18, orientation="horizontal", width_deg=30, positions=2)
    np.testing.assert_allclose(horiz[0, :, 0, 0].sum(), 30 * 18 / 180, rtol=ENERGY_RTOL)


@pytest.mark.parametrize("kwargs", [dict(width_px=4, width_deg=10), dict(width_px=0),
                                    dict(width_px=100), dict(positions=0),
                                    dict(orientation="diagonal"), dict(frames=[64])])
def test_bad_bar_arguments(kwargs):
    with pytest.raises(InputError):
        lights.sliding_bars(16, **kwargs)


@pytest.mark.parametrize("size_deg", [0.2, 5.0, 40.0])
def test_point_light_carries_value_times_disc_solid_angle(size_deg):
    h = 64
    d = np.array([0.3, 0.5, -0.8])
    light = lights.point_light(h, d, size_deg, 1000.0)
    disc = 2 * np.pi * (1 - np.cos(np.radians(size_deg) / 2))
    np.testing.assert_allclose(power(light), 1000.0 * disc, rtol=ENERGY_RTOL)
    # its power-weighted centre points the requested way
    w = light[..., 0] * solid_angles(h)[:, None]
    centre = (directions(h) * w[..., None]).sum(axis=(0, 1))
    cos = centre @ d / np.linalg.norm(centre) / np.linalg.norm(d)
    assert cos > np.cos(np.radians(360 / (2 * h)))  # within one pixel


def test_point_light_bad_input():
    with pytest.raises(InputError, match="direction"):
        lights.point_light(16, [0, 0, 0], 5, 1.0)
    with pytest.raises(InputError, match="size_deg"):
        lights.point_light(16, [0, 1, 0], 0, 1.0)


def test_rotation_by_360_is_identity_and_quarter_turn_is_a_roll(rng):
    m = rng.random((16, 32, 3)).astype(np.float32)
    np.testing.assert_array_equal(latlong.rotate_azimuth(m, 360.0), m)
    np.testing.assert_array_equal(latlong.rotate_azimuth(m, 0.0), m)
    np.testing.assert_array_equal(latlong.rotate_azimuth(m, 90.0), np.roll(m, -8, axis=1))
    half_pixel = latlong.rotate_azimuth(m, 360 / 64)
    np.testing.assert_allclose(half_pixel, 0.5 * (m + np.roll(m, -1, axis=1)), atol=EXACT_ATOL)
    np.testing.assert_allclose(power(latlong.rotate_azimuth(m, 37.3)), power(m), rtol=ENERGY_RTOL)


def test_rotation_direction_is_right_handed_about_up():
    """+90 degrees about +y takes +z to +x (longitude atan2(x, z) grows by 90)."""
    h = 32
    at_z = lights.point_light(h, [0, 0, 1], 8, 1.0)
    at_x = lights.point_light(h, [1, 0, 0], 8, 1.0)
    np.testing.assert_allclose(latlong.rotate_azimuth(at_z, 90.0), at_x, atol=1e-4)


def test_azimuth_sweep_frames_are_rotations(rng):
    m = rng.random((8, 16, 3)).astype(np.float32)
    sweep = lights.azimuth_sweep(m, 4)
    assert sweep.shape == (4, 8, 16, 3)
    for k in range(4):
        np.testing.assert_array_equal(sweep[k], np.roll(m, -4 * k, axis=1))


def test_blend(rng):
    a = rng.random((8, 16, 3)).astype(np.float32)
    b = rng.random((8, 16, 3)).astype(np.float32)
    seq = lights.blend(a, b, np.linspace(0, 1, 5))
    assert seq.shape == (5, 8, 16, 3)
    np.testing.assert_allclose(seq[0], a, atol=EXACT_ATOL)
    np.testing.assert_allclose(seq[-1], b, atol=EXACT_ATOL)
    np.testing.assert_allclose(lights.blend(a, b, 0.25), 0.75 * a + 0.25 * b, atol=EXACT_ATOL)
    with pytest.raises(InputError, match="same shape"):
        lights.blend(a, b[:4, :8], 0.5)


@pytest.mark.parametrize("src, dst", [(32, 16), (16, 32), (30, 7), (7, 30)])
def test_resampling_preserves_energy(rng, src, dst):
    m = rng.lognormal(size=(src, 2 * src, 3)).astype(np.float32)
    out = latlong.resample_latlong(m, dst)
    assert out.shape == (dst, 2 * dst, 3)
    np.testing.assert_allclose(power(out), power(m), rtol=ENERGY_RTOL)


def test_resampling_by_two_is_the_solid_angle_weighted_block_mean(rng):
    """Slow reference: each output pixel = sum(L * omega) / sum(omega) over its 2x2 block."""
    h = 8
    m = rng.random((2 * h, 4 * h, 3))
    om = solid_angles(2 * h)
    ref = np.zeros((h, 2 * h, 3))
    for r in range(h):
        for c in range(2 * h):
            block = m[2 * r:2 * r + 2, 2 * c:2 * c + 2]
            w = np.repeat(om[2 * r:2 * r + 2, None], 2, axis=1)[..., None]
            ref[r, c] = (block * w).sum(axis=(0, 1)) / w.sum()
    np.testing.assert_allclose(latlong.resample_latlong(m, h), ref, rtol=ENERGY_RTOL)


def test_resampling_a_stack_and_a_constant_map():
    const = np.full((2, 12, 24, 3), 3.0, dtype=np.float32)
    np.testing.assert_allclose(latlong.resample_latlong(const, 5), 3.0, rtol=ENERGY_RTOL)


def test_wrong_aspect_and_nan_are_named():
    with pytest.raises(InputError, match="latlong.*twice as wide"):
        latlong.resample_latlong(np.zeros((10, 10, 3)), 4)
    bad = np.zeros((8, 16, 3))
    bad[2, 3, 1] = np.nan
    with pytest.raises(InputError, match="latlong.*NaN"):
        latlong.rotate_azimuth(bad, 10)
    with pytest.raises(InputError, match="^a: .*NaN"):
        lights.blend(bad, np.zeros((8, 16, 3)), 0.5)
