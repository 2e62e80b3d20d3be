"""Tone mapping (stages.tonemap): sRGB encoding, operators by name, exposure from statistics."""

import numpy as np
import pytest

from stages import tonemap
from stages.errors import InputError

#: float64 formulas against colour-science / colour-hdri.
FORMULA_ATOL = 1e-9


def srgb_reference(v):
    """IEC 61966-2-1 encoding, written out."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)


def test_srgb_encoding_matches_the_standard():
    v = np.linspace(0, 1, 1001)
    expected = np.round(srgb_reference(v) * 255).astype(np.uint8)
    np.testing.assert_array_equal(tonemap.encode_srgb(v), expected)
    np.testing.assert_array_equal(tonemap.encode_srgb(np.array([-1.0, 2.0])), [0, 255])


def test_reinhard_is_x_over_one_plus_x(rng):
    x = rng.lognormal(size=(4, 5, 3))
    np.testing.assert_allclose(tonemap.apply_operator(x, "reinhard", exposure=0.5),
                               0.5 * x / (1 + 0.5 * x), atol=FORMULA_ATOL)


@pytest.mark.parametrize("name", sorted(tonemap.OPERATORS))
def test_every_operator_is_monotonic_in_range_and_keeps_black(name):
    ramp = np.repeat(np.geomspace(1e-4, 1e3, 200)[:, None], 3, axis=1)
    ramp = np.concatenate([np.zeros((1, 3)), ramp])[None]
    out = tonemap.apply_operator(ramp, name)
    assert out.min() >= 0 and out.max() <= 1
    assert (np.diff(out[0, :, 1]) >= -1e-12).all()
    assert out[0, 0, 1] < 1e-6


def test_exposure_key_maps_log_average_to_key():
    frames = np.zeros((2, 4, 4, 3))
    frames[0] = 2.0
    frames[1] = 8.0
    frames[1, 0, 0] = 0.0  # unlit pixels do not count
    # log-average of luminances {2 x16, 8 x15}
    expected = 0.18 / np.exp((16 * np.log(2.0) + 15 * np.log(8.0)) / 31)
    assert tonemap.exposure_from_statistics(frames) == pytest.approx(expected, rel=1e-12)


def test_exposure_percentile_and_black_sequence():
    frames = np.arange(1, 101, dtype=np.float64)[:, None].repeat(3, axis=1)[None]
    assert tonemap.exposure_from_statistics(frames, method="percentile", percentile=100) == \
        pytest.approx(1 / 100)
    assert tonemap.exposure_from_statistics(np.zeros((3, 4, 4, 3))) == 1.0


def test_a_sequence_gets_one_exposure(rng):
    seq = rng.lognormal(size=(3, 6, 8, 3)) * np.array([1, 10, 100])[:, None, None, None]
    e = tonemap.exposure_from_statistics(seq)
    out = tonemap.tonemap(seq, "filmic")
    assert out.dtype == np.uint8 and out.shape == seq.shape
    np.testing.assert_array_equal(out[1], tonemap.tonemap(seq[1], "filmic", exposure=e))
    assert out[2].mean() > out[0].mean()  # the brighter frame stays brighter


def test_filmic_is_colour_hdri_hable(rng):
    import colour_hdri

    x = rng.lognormal(size=(3, 3, 3))
    np.testing.assert_allclose(tonemap.apply_operator(x, "filmic"),
                               np.clip(colour_hdri.tonemapping_operator_filmic(x), 0, 1),
                               atol=FORMULA_ATOL)


def test_bad_input_is_named():
    with pytest.raises(InputError, match="operator.*'drago'"):
        tonemap.tonemap(np.ones((2, 2, 3)), "drago")
    nan = np.ones((2, 2, 3))
    nan[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="rgb.*NaN"):
        tonemap.apply_operator(nan, "linear")
    with pytest.raises(InputError, match="exposure"):
        tonemap.apply_operator(np.ones((2, 2, 3)), "linear", exposure=0.0)
    with pytest.raises(InputError, match="method"):
        tonemap.exposure_from_statistics(np.ones((2, 2, 3)), method="median")
