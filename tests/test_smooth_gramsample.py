"""The image Gram from a weighted sample of pixels (stages.smooth.gramsample): exact below the
budget; above it, a sample of about budget / N^2 pixels whose weighted Gram is close to the
Gram of every pixel (the float64 reference, summed directly) on a scene whose energy sits in
a few bright pixels, where an even sample of as many pixels is far off; the sure pixels keep
weight 1; the weighted Gram of image_gram equals the weighted sum computed directly."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.smooth import gramsample
from stages.smooth.gramsample import gram_weights
from stages.smooth.model import GRAM_RTOL, image_gram

#: Relative Frobenius error of the sampled Gram (2,000 of 40,000 pixels) against the exact one
#: (1e-4 to 2e-4 measured over four seeds; an even sample of as many pixels: 0.09 to 0.97).
SAMPLED_RTOL = 0.01


def _scene(rng, n=24, h=160, w=250):
    """(n, h, w, 3) float32: diffuse pixels under n lights, and 40 pixels 300x brighter that
    follow their own light (glints: most of the Gram's energy)."""
    lights = rng.random((n, 3)) + 0.2
    own = rng.random((n, 3))
    images = rng.uniform(0.1, 1.0, (1, h, w, 1)) * lights[:, None, None, :]
    bright = rng.choice(h * w, 40, replace=False)
    flat = images.reshape(n, h * w, 3)
    flat[:, bright] = 300.0 * own[:, None, :] * rng.uniform(0.5, 1.0, (1, 40, 1))
    return images.astype(np.float32), bright


def _exact(images, weights):
    flat = images.astype(np.float64).reshape(images.shape[0], -1, 3)
    return np.einsum("npc,p,mpc->cnm", flat, weights.ravel().astype(np.float64), flat)


def test_below_the_budget_every_fitted_pixel_weighs_one(rng):
    mask = rng.random((30, 40)) > 0.3
    energy = rng.random((30, 40))
    got = gram_weights(mask, energy, 100, budget=1e12)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, mask.astype(np.float32))


def test_the_sampled_gram_is_close_to_the_exact_one_where_an_even_sample_is_not(rng, monkeypatch):
    monkeypatch.setattr(gramsample, "MIN_GRAM_PIXELS", 100)
    images, bright = _scene(rng)
    n, h, w, _ = images.shape
    mask = np.ones((h, w), bool)
    energy = np.einsum("nhwc,nhwc->hw", images, images, dtype=np.float64)
    draws = 2000
    weights = gram_weights(mask, energy, n, budget=draws * n ** 2)
    drawn = np.count_nonzero(weights)
    assert abs(drawn - draws) <= 1
    assert (weights.ravel()[bright] == 1.0).all()           # the glints are taken surely
    assert weights.max() <= 2.0 * h * w / draws * (1 + 1e-6)  # the even half bounds every weight
    assert abs(weights.sum() / (h * w) - 1.0) < 0.01       # the weights count the pixels
    want = _exact(images, mask.astype(np.float32))
    got = image_gram(images, weights=weights)
    error = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert error < SAMPLED_RTOL
    even = np.zeros(h * w, np.float32)
    even[np.linspace(0, h * w - 1, draws).astype(int)] = h * w / draws
    even_error = np.linalg.norm(_exact(images, even) - want) / np.linalg.norm(want)
    assert even_error > 5 * SAMPLED_RTOL
    np.testing.assert_array_equal(gram_weights(mask, energy, n, budget=draws * n ** 2), weights)


def test_weighted_image_gram_equals_the_direct_weighted_sum(rng):
    images = rng.random((7, 9, 11, 3)).astype(np.float32)
    weights = (rng.random((9, 11)) * (rng.random((9, 11)) > 0.5) - 0.2).astype(np.float32)
    want = _exact(images, weights)
    np.testing.assert_allclose(image_gram(images, weights=weights), want,
                               rtol=GRAM_RTOL, atol=GRAM_RTOL * np.abs(want).max())
    rows = np.array([5, 1])
    np.testing.assert_allclose(image_gram(images, weights=weights, rows=rows), want[:, rows],
                               rtol=GRAM_RTOL, atol=GRAM_RTOL * np.abs(want).max())


def test_bad_weights_and_energies_are_refused(rng):
    mask = np.ones((4, 5), bool)
    with pytest.raises(InputError, match="energy"):
        gram_weights(mask, -np.ones((4, 5)), 10, 1e3)
    with pytest.raises(InputError, match="energy"):
        gram_weights(mask, np.ones((4, 6)), 10, 1e3)
    with pytest.raises(InputError, match="mask"):
        gram_weights(mask.astype(int), np.ones((4, 5)), 10, 1e3)
    with pytest.raises(InputError, match="weights"):
        image_gram(rng.random((3, 4, 5, 3)), weights=np.ones((4, 4)))
    with pytest.raises(InputError, match="not both"):
        image_gram(rng.random((3, 4, 5, 3)), mask, weights=np.ones((4, 5)))
