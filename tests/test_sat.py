"""Summed-area tables against brute force, including the float32 cancellation case."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.sat import corner_major_sat, rect_sums, summed_area_table

# float64 SAT sums agree with direct float64 sums to this relative error.
SAT_RTOL = 1e-12


def _random_rects(rng, h, w, m):
    r = np.sort(rng.integers(0, h + 1, size=(m, 2)), axis=1)
    c = np.sort(rng.integers(0, w + 1, size=(m, 2)), axis=1)
    return np.stack([r[:, 0], r[:, 1], c[:, 0], c[:, 1]], axis=1).astype(np.int32)


def test_rect_sums_match_brute_force(rng):
    maps = rng.random((3, 16, 32, 3)).astype(np.float32)
    sat = summed_area_table(maps)
    rects = _random_rects(rng, 16, 32, 50)
    got = rect_sums(sat, rects)
    want = np.stack([[maps[n, r0:r1, c0:c1].astype(np.float64).sum(axis=(0, 1))
                      for r0, r1, c0, c1 in rects] for n in range(3)])
    np.testing.assert_allclose(got, want, rtol=SAT_RTOL, atol=1e-9)
    single = rect_sums(summed_area_table(maps[1]), rects)
    np.testing.assert_allclose(single, want[1], rtol=SAT_RTOL, atol=1e-9)


def test_float64_survives_a_bright_sun_where_float32_fails(rng):
    h, w = 256, 512
    sky = rng.uniform(0.5, 1.5, size=(h, w, 3)).astype(np.float32)
    sky[2:4, 3:5] = 1e5  # the sun near the origin
    rect = np.array([[250, 251, 500, 501]], dtype=np.int32)  # one sky pixel far away
    sat = summed_area_table(sky)
    assert sat.dtype == np.float64
    np.testing.assert_allclose(rect_sums(sat, rect), sky[250:251, 500:501].reshape(1, 3), rtol=1e-6)
    sat32 = np.zeros((h + 1, w + 1, 3), np.float32)
    sat32[1:, 1:] = sky.cumsum(0, dtype=np.float32).cumsum(1, dtype=np.float32)
    r0, r1, c0, c1 = rect[0]
    lost = sat32[r1, c1] - sat32[r0, c1] - sat32[r1, c0] + sat32[r0, c0]
    assert abs(lost[0] / sky[250, 500, 0] - 1.0) > 0.01  # the failure this module exists to avoid (>1% off)


def test_corner_major_sat_matches_the_stacked_tables(rng):
    maps = rng.random((5, 4, 7, 3)).astype(np.float32) * 10.0 ** rng.uniform(-3, 5, (5, 4, 7, 1))
    cm = corner_major_sat(maps)
    assert cm.shape == (5, 8, 5, 3) and cm.dtype == np.float64 and cm.flags.c_contiguous
    np.testing.assert_allclose(cm, np.moveaxis(summed_area_table(maps), 0, 2), rtol=1e-13,
                               atol=1e-13 * float(cm.max()))
    with pytest.raises(InputError, match="maps"):
        corner_major_sat(np.zeros((4, 8, 3)))


def test_bad_rects_are_rejected(rng):
    sat = summed_area_table(rng.random((4, 8, 3)))
    with pytest.raises(InputError, match="rects"):
        rect_sums(sat, np.array([[0, 5, 0, 1]]))
    with pytest.raises(InputError, match="maps"):
        summed_area_table(np.zeros((4, 8)))
