"""Frame weighting and automatic masks of the fit."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.fit import auto_mask, frame_weights


def test_energy_weights_equalise_frames(rng):
    lights = rng.random((4, 4, 8, 3))
    lights[1] *= 1e4                                # a sunny frame
    lights[3] = 0.0                                 # a black frame carries nothing
    fw = frame_weights(lights, "energy")
    energy = lights.sum(axis=(1, 2)).mean(axis=-1)
    scaled = fw[:3] * energy[:3]
    np.testing.assert_allclose(scaled, scaled[0], rtol=1e-12)
    assert fw[3] == 0.0
    assert np.sqrt(np.mean(fw[:3] ** 2)) == pytest.approx(1.0)
    assert (frame_weights(lights, "none") == 1.0).all()
    with pytest.raises(InputError, match="frame_weighting: unknown method 'sun'"):
        frame_weights(lights, "sun")


def test_sqrt_energy_weights_halve_the_log_spread(rng):
    lights = rng.random((3, 4, 8, 3))
    lights[1] *= 1e4
    fw = frame_weights(lights, "sqrt_energy")
    energy = lights.sum(axis=(1, 2)).mean(axis=-1)
    scaled = fw * np.sqrt(energy)
    np.testing.assert_allclose(scaled, scaled[0], rtol=1e-12)
    assert np.sqrt(np.mean(fw ** 2)) == pytest.approx(1.0)


def test_auto_mask(rng):
    images = rng.random((5, 3, 4, 3)).astype(np.float32)
    images[:, 0, 0] = 0.0                           # black
    images[:, 2, 3] = 7.0                           # never varies
    mask = auto_mask(images)
    assert not mask[0, 0] and not mask[2, 3] and mask.sum() == 10
