"""The lat-long convention of docs/CONVENTIONS.md: known directions, round trips, solid angle."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.latlong import check_latlong_shape, direction_to_pixel, directions, solid_angles


def test_known_directions():
    h = 64
    d = directions(h)
    # image centre is +z, top row is +y, longitude decreases left to right
    np.testing.assert_allclose(d[h // 2, h] + d[h // 2 - 1, h - 1], [0, 0, 2], atol=0.1)
    assert d[0, 0, 1] > 0.99 and d[-1, 0, 1] < -0.99
    quarter = d[h // 2, h // 2]  # a quarter of the way from the left: longitude +pi/2 -> +x
    assert quarter[0] > 0.99


def test_round_trip(rng):
    h = 32
    col, row = direction_to_pixel(directions(h), h)
    cc, rr = np.meshgrid(np.arange(2 * h) + 0.5, np.arange(h) + 0.5)
    np.testing.assert_allclose(col, cc, atol=1e-9)
    np.testing.assert_allclose(row, rr, atol=1e-9)


def test_solid_angles_sum_to_sphere():
    for h in (1, 7, 256):
        assert solid_angles(h).sum() * 2 * h == pytest.approx(4 * np.pi, rel=1e-12)


def test_aspect_ratio_is_checked():
    assert check_latlong_shape("m", (8, 16, 3)) == (8, 16)
    with pytest.raises(InputError, match="twice as wide"):
        check_latlong_shape("m", (8, 15, 3))
