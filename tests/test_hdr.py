"""HDR merge from exposure brackets (stages.hdr) against known radiance and a slow reference."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.hdr import (OVERDETERMINATION, BracketParams, debevec_samples, linearise, merge_brackets,
                        recover_response)
from stages.synthetic.captures import BracketCamera, expose_bracket, inverse_gamma_response

EXACT_RTOL = 1e-5          # noiseless linear brackets: float32 round-off only
REFERENCE_RTOL = 1e-5      # numba kernel vs the per-pixel lstsq reference
NOISY_MEDIAN_REL = 0.02    # 16-bit noisy bracket of a real map: median relative error (photon-noise bound ~1%)
GAMMA_MEDIAN_REL = 0.02    # 8-bit gamma-2.2 bracket with the known inverse response
CALIBRATED_SPREAD = 0.03   # Debevec-recovered response: median relative error after one global scale

TIMES = (1 / 4000, 1 / 1000, 1 / 250, 1 / 60)


def _radiance(rng, shape=(24, 20)):
    return np.exp(rng.normal(2.5, 1.5, shape + (3,)))


def _reference(images, times, low, high, read_noise, shot_noise, fit):
    """Plain per-pixel weighted least squares with numpy.linalg.lstsq (module docstring rules)."""
    e, h, w, _ = images.shape
    out = np.empty((h, w, 3))
    for i in range(h):
        for j in range(w):
            for c in range(3):
                v = images[:, i, j, c].astype(np.float64)
                usable = (v > low) & (v < high)
                if not usable.any():
                    usable = v < high
                if not usable.any():
                    out[i, j, c] = np.max(v / times)
                    continue
                t, x = times[usable], v[usable]
                first = max(x.sum() / t.sum(), 0.0)
                sw = 1.0 / np.sqrt(read_noise ** 2 + shot_noise * first * t)
                design = t[:, None] if fit == "origin" or usable.sum() < 2 else np.stack([t, np.ones_like(t)], 1)
                coef = np.linalg.lstsq(design * sw[:, None], x * sw, rcond=None)[0]
                out[i, j, c] = coef[0]
    return out


def test_noiseless_linear_bracket_is_exact(rng):
    radiance = _radiance(rng)
    times = np.asarray(TIMES)
    frames = np.clip(radiance[None] * times[:, None, None, None], 0, 1).astype(np.float32)
    merged = merge_brackets(frames, times)
    assert merged.radiance.dtype == np.float32 and merged.radiance.shape == radiance.shape
    assert merged.n_saturated == 0 and merged.n_nonfinite == 0
    np.testing.assert_allclose(merged.radiance, radiance, rtol=EXACT_RTOL)


@pytest.mark.parametrize("fit", ["origin", "line"])
def test_matches_slow_reference(rng, fit):
    radiance = _radiance(rng, (9, 7))
    frames = expose_bracket(radiance, BracketCamera(exposure_times=TIMES, bits=8), seed=3)
    kw = dict(low=0.01, high=0.95, read_noise=0.003, shot_noise=0.002, fit=fit)
    merged = merge_brackets(frames, TIMES, params=BracketParams(**kw))
    expected = _reference(frames, np.asarray(TIMES), **kw)
    np.testing.assert_allclose(merged.radiance, expected, rtol=REFERENCE_RTOL)


def test_noisy_16bit_bracket_of_a_real_map(hdri_dir):
    from pipeline.imageio import read_image

    hdr, _ = read_image(hdri_dir / "courtyard.exr")
    hdr = np.maximum(hdr[::4, ::4], 0.0)  # half-float maps hold a few tiny negatives
    scale = 0.5 / np.percentile(hdr, 99) / TIMES[0]  # the brightest 1% stays unclipped at 1/4000 s
    radiance = hdr * scale
    frames = expose_bracket(radiance, BracketCamera(exposure_times=TIMES, bits=16), seed=5)
    merged = merge_brackets(frames, TIMES)
    ok = ~merged.saturated[..., None] & (radiance > 1e-2)
    rel = np.abs(merged.radiance[ok] / radiance[ok] - 1)
    assert rel.size > 0.9 * radiance.size
    assert np.median(rel) < NOISY_MEDIAN_REL
    # The fit must beat the longest unclipped exposure on its own.
    times = np.asarray(TIMES)[:, None, None, None]
    longest = np.where(frames < 0.95, times, 0).argmax(axis=0)
    single = np.take_along_axis(frames / times, longest[None], 0)[0]
    assert np.median(rel) < np.median(np.abs(single[ok] / radiance[ok] - 1))


def test_fully_clipped_pixels_are_flagged_with_a_lower_bound():
    times = np.asarray(TIMES)
    radiance = np.full((4, 5, 3), 100.0)
    radiance[1, 2] = [1e7, 2e7, 5e6]        # the sun: clipped in every exposure
    radiance[3, 4, 0] = 1e7                 # one channel only
    frames = np.clip(radiance[None] * times[:, None, None, None], 0, 1).astype(np.float32)
    merged = merge_brackets(frames, times)
    assert merged.saturated[1, 2] and merged.saturated[3, 4]
    assert merged.n_saturated == 2 == int(merged.saturated.sum())
    bound = 1.0 / times.min()
    np.testing.assert_allclose(merged.radiance[1, 2], bound, rtol=EXACT_RTOL)
    assert np.all(merged.radiance[1, 2] <= radiance[1, 2])
    np.testing.assert_allclose(merged.radiance[3, 4, 1:], 100.0, rtol=EXACT_RTOL)


def test_nan_samples_are_ignored_and_counted():
    times = np.asarray(TIMES)
    radiance = np.full((3, 3, 3), 50.0)
    frames = (radiance[None] * times[:, None, None, None]).astype(np.float32)
    frames[2, 0, 0, 1] = np.nan
    frames[:, 2, 2, :] = np.inf
    merged = merge_brackets(frames, times)
    assert merged.n_nonfinite_samples == 1 + 4 * 3
    np.testing.assert_allclose(merged.radiance[0, 0], 50.0, rtol=EXACT_RTOL)
    assert np.isnan(merged.radiance[2, 2]).all()
    assert merged.n_nonfinite == 1 and not merged.saturated[2, 2]


def test_dark_pixels_use_all_unclipped_exposures():
    times = np.asarray(TIMES)
    radiance = np.full((2, 2, 3), 0.3)       # below the noise floor even at 1/60 s
    frames = (radiance[None] * times[:, None, None, None]).astype(np.float32)
    merged = merge_brackets(frames, times, params=BracketParams(low=0.01))
    np.testing.assert_allclose(merged.radiance, 0.3, rtol=EXACT_RTOL)
    assert (merged.usable_count == 0).all()


def test_intercept_fit_removes_a_black_offset(rng):
    times = np.asarray(TIMES)
    radiance = np.exp(rng.uniform(np.log(40), np.log(200), (6, 6, 3)))
    frames = (radiance[None] * times[:, None, None, None] + 0.02).astype(np.float32)
    line = merge_brackets(frames, times, params=BracketParams(fit="line", low=0.0))
    origin = merge_brackets(frames, times, params=BracketParams(fit="origin", low=0.0))
    np.testing.assert_allclose(line.radiance, radiance, rtol=1e-3)
    assert np.median(np.abs(origin.radiance / radiance - 1)) > 0.05


def test_known_gamma_response(rng):
    radiance = _radiance(rng)
    cam = BracketCamera(exposure_times=TIMES, bits=8, gamma=2.2)
    frames = expose_bracket(radiance, cam, seed=7)
    with_curve = merge_brackets(frames, TIMES, response=inverse_gamma_response(2.2))
    without = merge_brackets(frames, TIMES)
    ok = ~with_curve.saturated
    assert np.median(np.abs(with_curve.radiance[ok] / radiance[ok] - 1)) < GAMMA_MEDIAN_REL
    assert np.median(np.abs(without.radiance[ok] / radiance[ok] - 1)) > 5 * GAMMA_MEDIAN_REL


@pytest.mark.parametrize("seed", [20041, 1, 2, 3])
@pytest.mark.parametrize("method", ["opencv", "colour"])
def test_recovered_response_merges_up_to_one_scale(seed, method):
    # Several scenes: with too few samples (OpenCV's default of 70) seed 20041 gave
    # 0.0294, 0.0282 and 0.0308 under OpenCV 4.11, 4.12 and 4.13+.
    radiance = np.exp(np.random.default_rng(seed).normal(2, 2, (48, 48, 3)))
    times = (1 / 4000, 1 / 1000, 1 / 250, 1 / 60, 1 / 15)
    frames = expose_bracket(radiance, BracketCamera(exposure_times=times, bits=8, gamma=2.2), seed=2)
    curve = recover_response(frames, times, method=method)
    assert curve.shape == (256, 3) and np.all(np.diff(curve, axis=0) >= 0)
    np.testing.assert_allclose(curve[-1].mean(), 1.0)
    merged = merge_brackets(frames, times, response=curve)
    ok = ~merged.saturated
    ratio = merged.radiance[ok] / radiance[ok]
    assert np.median(np.abs(ratio / np.median(ratio) - 1)) < CALIBRATED_SPREAD


def test_debevec_samples_over_determine_the_system():
    for exposures in (2, 3, 5, 9):
        n = debevec_samples(exposures, 10**6)
        assert n * (exposures - 1) >= OVERDETERMINATION * 256 and n >= 70
    assert debevec_samples(5, 40) == 40


def test_linearise_interpolates_the_curve():
    curve = np.linspace(0, 1, 5) ** 2
    values = np.array([[0.0, 0.5, 1.0]], dtype=np.float32)
    np.testing.assert_allclose(linearise(values, curve), [[0.0, 0.25, 1.0]])
    with pytest.raises(InputError, match="non-decreasing"):
        linearise(values, curve[::-1])


def test_float64_input_gives_the_same_result(rng):
    radiance = _radiance(rng, (5, 5))
    frames = expose_bracket(radiance, BracketCamera(exposure_times=TIMES), seed=1)
    a = merge_brackets(frames, TIMES).radiance
    b = merge_brackets(frames.astype(np.float64), TIMES).radiance
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("images, times, match", [
    (np.zeros((4, 3, 3, 3), np.float32), TIMES[:3], "exposure_times"),
    (np.zeros((4, 3, 3, 3), np.float32), (1, 2, 0, 4), "exposure_times"),
    (np.zeros((4, 3, 3), np.float32), TIMES, "images"),
    (np.zeros((4, 3, 3, 3), np.uint16), TIMES, "dtype"),
])
def test_bad_arguments_name_the_argument(images, times, match):
    with pytest.raises(InputError, match=match):
        merge_brackets(images, times)
