"""stages.metrics against direct numpy formulas and analytic answers."""

import math

import numpy as np
import pytest

from stages.errors import InputError
from stages.latlong import solid_angles
from stages.metrics import (OVERCAST, SUN_DOMINATED, mean_squared_error, pooled_psnr_db,
                            relative_rms, relit_errors, spread, sun_groups, sun_share)
from stages.relight import render_batch
from tests.test_fieldstore import random_field

#: float64 sums in another order.
SUM_RTOL = 1e-12


def test_relative_rms_and_mse_match_direct_sums_over_the_mask(rng):
    a = rng.lognormal(size=(3, 5, 6, 3)).astype(np.float32)
    p = (a * (1 + 0.1 * rng.standard_normal(a.shape))).astype(np.float32)
    mask = rng.random((5, 6)) > 0.4
    got = relative_rms(a, p, mask)
    aa, pp = a[:, mask].astype(np.float64), p[:, mask].astype(np.float64)
    want = np.sqrt(((pp - aa) ** 2).sum(axis=(1, 2)) / (aa ** 2).sum(axis=(1, 2)))
    np.testing.assert_allclose(got, want, rtol=SUM_RTOL)
    np.testing.assert_allclose(mean_squared_error(a, p, mask), ((pp - aa) ** 2).mean(axis=(1, 2)),
                               rtol=SUM_RTOL)
    assert relative_rms(a, p).shape == (3,)


def test_black_frames_and_bad_arguments():
    zero = np.zeros((2, 2, 2, 3), np.float32)
    one = zero.copy()
    one[1] = 1.0
    np.testing.assert_array_equal(relative_rms(zero, one), [0.0, np.inf])
    with pytest.raises(InputError, match="predicted"):
        relative_rms(zero, zero[:1])
    with pytest.raises(InputError, match="mask"):
        relative_rms(zero, zero, np.ones((3, 3), bool))
    with pytest.raises(InputError, match="no pixel"):
        mean_squared_error(zero, zero, np.zeros((2, 2), bool))


def test_pooled_psnr_is_one_number_from_the_pooled_error():
    assert pooled_psnr_db([0.01, 0.03], [1.0, 2.0]) == pytest.approx(10 * math.log10(2.5 / 0.02))
    assert pooled_psnr_db([], []) is None and pooled_psnr_db([0.0], [1.0]) == math.inf


def test_sun_share_of_a_sun_pixel_over_a_uniform_sky():
    """One bright pixel of radiance S on a sky of radiance 1: share = S w / (S w + (total - w) ...)."""
    h = 32
    sky = np.ones((1, h, 2 * h, 3), np.float32)
    sky[0, 8, 20] = 1000.0
    omega = solid_angles(h)
    cone = 1000.0 * omega[8]  # at 5.6 degrees per pixel the 3-degree cone holds the pixel alone
    want = cone / (cone + omega.sum() * 2 * h - omega[8])
    assert sun_share(sky)[0] == pytest.approx(want, rel=1e-6)
    assert sun_share(np.zeros_like(sky))[0] == 0.0


def test_sun_groups_use_the_named_thresholds():
    assert sun_groups([SUN_DOMINATED, OVERCAST, (OVERCAST + SUN_DOMINATED) / 2]) == [
        "sun", "overcast", "mixed"]


def test_spread_is_median_and_quartiles_of_finite_values():
    v = [3.0, 1.0, float("nan"), 2.0, None, 10.0]
    q1, med, q3 = np.percentile([1.0, 2.0, 3.0, 10.0], [25, 50, 75])
    assert spread(v) == {"count": 4, "median": med, "q1": q1, "q3": q3}
    assert spread([])["median"] is None


def test_relit_errors_relight_then_score(rng):
    field = random_field(rng, height=4, width=5, map_height=8)
    lights = rng.random((5, 8, 16, 3)).astype(np.float32)
    truth = (render_batch(field, lights) * 1.1).astype(np.float32)
    rel, mse = relit_errors(field, lights, truth, batch=2)
    np.testing.assert_allclose(rel, relative_rms(truth, render_batch(field, lights)), rtol=1e-6)
    assert mse.shape == (5,) and (mse >= 0).all()
