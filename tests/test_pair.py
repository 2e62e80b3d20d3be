"""Clock offset estimation and one-to-one pairing (stages.pair)."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.pair import estimate_clock_offset, pair_by_time
from stages.synthetic.captures import two_clocks

OFFSET_TOL_S = 2.0       # issue 3 done-means: within 2 s from ~100 frames, 3% drops, +-4 s jitter
INTERVAL_S = 120.0


def _site_signals(seed, n=100, sky_error_s=7.0, city_error_s=-36.5):
    """Sky irradiance and city brightness of frames shot together, stamped by two clocks."""
    rng = np.random.default_rng(seed)
    true = 1.78e9 + INTERVAL_S * np.arange(n)
    cloud = np.zeros(n)
    for k in range(1, n):  # clouds over the sun: an AR(1) process in log irradiance
        cloud[k] = 0.6 * cloud[k - 1] + rng.normal(0, 0.4)
    irradiance = np.sin(np.linspace(0.3, 2.8, n)) * np.exp(cloud)
    clocks = two_clocks(true, sky_error_s=sky_error_s, city_error_s=city_error_s, jitter_s=4.0,
                        drop_fraction=0.03, seed=seed)
    sky = irradiance[clocks.sky_index]
    city = 0.4 * irradiance[clocks.city_index] + 0.03 + rng.normal(0, 0.005, clocks.city_index.size)
    return clocks, sky, city


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_known_offset(seed):
    clocks, sky, city = _site_signals(seed)
    assert clocks.sky_index.size == 97 and clocks.city_index.size == 97
    est = estimate_clock_offset(clocks.sky_times, sky, clocks.city_times, city, search_s=(-300, 300))
    assert est.method == "pairs"
    assert abs(est.offset_s - clocks.offset_s) < OFFSET_TOL_S
    assert 0 < est.uncertainty_s < OFFSET_TOL_S
    assert abs(est.peak_offset_s - clocks.offset_s) < 0.5 * INTERVAL_S
    assert est.peak_correlation > est.second_correlation


def test_offset_outside_one_frame_interval_is_found():
    clocks, sky, city = _site_signals(4, sky_error_s=-250.0, city_error_s=160.0)
    est = estimate_clock_offset(clocks.sky_times, sky, clocks.city_times, city, search_s=(-900, 900))
    assert abs(est.offset_s - 410.0) < OFFSET_TOL_S


def test_peak_only_refinement_is_near_the_truth():
    clocks, sky, city = _site_signals(5)
    est = estimate_clock_offset(clocks.sky_times, sky, clocks.city_times, city, refine="peak",
                                search_s=(-300, 300), n_bootstrap=10)
    assert est.method == "peak" and est.offset_s == est.peak_offset_s
    assert abs(est.offset_s - clocks.offset_s) < 0.1 * INTERVAL_S


def test_correlation_curve_is_reported():
    clocks, sky, city = _site_signals(6)
    est = estimate_clock_offset(clocks.sky_times, sky, clocks.city_times, city, search_s=(-100, 100),
                                step_s=2.0, n_bootstrap=0)
    assert est.offsets_s.shape == est.correlation.shape == (101,)
    assert est.offsets_s[np.nanargmax(est.correlation)] == pytest.approx(clocks.offset_s, abs=10)


def test_pairing_with_a_configured_offset_is_one_to_one():
    clocks, _, _ = _site_signals(7)
    pairing = pair_by_time(clocks.sky_times, clocks.city_times, clocks.offset_s, tolerance_s=30.0)
    truth_sky = clocks.sky_index[pairing.pairs[:, 0]]
    truth_city = clocks.city_index[pairing.pairs[:, 1]]
    np.testing.assert_array_equal(truth_sky, truth_city)
    common = np.intersect1d(clocks.sky_index, clocks.city_index)
    assert len(pairing.pairs) == common.size
    assert len(np.unique(pairing.pairs[:, 0])) == len(np.unique(pairing.pairs[:, 1])) == len(pairing.pairs)
    assert len(pairing.pairs) + pairing.unpaired_sky.size == clocks.sky_times.size
    assert len(pairing.pairs) + pairing.unpaired_city.size == clocks.city_times.size
    assert np.all(np.abs(pairing.residual_s) <= 30.0)


def test_a_wrong_configured_offset_pairs_nothing():
    clocks, _, _ = _site_signals(8)
    pairing = pair_by_time(clocks.sky_times, clocks.city_times, clocks.offset_s + 60.0, tolerance_s=20.0)
    assert len(pairing.pairs) == 0
    assert pairing.unpaired_sky.size == clocks.sky_times.size


def test_closest_candidate_wins():
    sky = np.array([0.0, 10.0])
    city = np.array([6.0, 9.0, 100.0]) + 5.0
    pairing = pair_by_time(sky, city, offset_s=5.0, tolerance_s=7.0)
    np.testing.assert_array_equal(pairing.pairs, [[0, 0], [1, 1]])
    np.testing.assert_array_equal(pairing.unpaired_city, [2])


def test_bad_arguments():
    with pytest.raises(InputError, match="equal length"):
        estimate_clock_offset([0, 1], [1.0], [0, 1], [1.0, 2.0])
    with pytest.raises(InputError, match="at least"):
        estimate_clock_offset(np.arange(5.0), np.ones(5), np.arange(5.0), np.ones(5))
    with pytest.raises(InputError, match="tolerance"):
        pair_by_time([0.0], [0.0], 0.0, -1.0)
    with pytest.raises(InputError, match="finite"):
        pair_by_time([np.nan], [0.0], 0.0, 1.0)
