"""Which city pixels the pipeline fits: a painted mask or automatic, never clipped ones."""

import numpy as np
import pytest

from pipeline.imageio import write_image
from pipeline.runners.fit import _fit_mask
from stages.errors import InputError


def test_clipped_pixels_are_not_fitted(rng):
    images = rng.random((6, 4, 5, 3)).astype(np.float32)
    saturated = np.zeros((6, 4, 5), bool)
    saturated[2, 1, 3] = True                     # clipped in one frame only
    mask, n = _fit_mask(images, saturated, None)
    assert n == 1 and not mask[1, 3] and mask.sum() == 19


def test_painted_mask_is_used_and_checked(tmp_path, rng):
    images = rng.random((3, 4, 5, 3)).astype(np.float32)
    paint = np.zeros((4, 5, 3), np.uint8)
    paint[:2] = 255
    path = write_image(tmp_path / "mask.png", paint)
    mask, _ = _fit_mask(images, np.zeros((3, 4, 5), bool), path)
    assert mask[:2].all() and not mask[2:].any()
    wrong = write_image(tmp_path / "wrong.png", np.zeros((3, 3, 3), np.uint8))
    with pytest.raises(InputError, match="fit.mask is 3x3"):
        _fit_mask(images, np.zeros((3, 4, 5), bool), wrong)
