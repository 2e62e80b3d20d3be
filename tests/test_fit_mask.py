"""Which city pixels a fit fits: a painted mask or automatic, never clipped ones
(:func:`pipeline.fitting.fit_mask`, one rule for ``relume fit`` and the fit stage)."""

import numpy as np
import pytest

from pipeline.fitting import fit_mask
from pipeline.imageio import read_mask, write_image
from stages.errors import InputError


def test_clipped_pixels_are_not_fitted(rng):
    images = rng.random((6, 4, 5, 3)).astype(np.float32)
    saturated = np.zeros((6, 4, 5), bool)
    saturated[2, 1, 3] = True                     # clipped in one frame only
    mask = fit_mask(images, saturated, None, auto=True)
    assert not mask[1, 3] and mask.sum() == 19


def test_auto_mask_leaves_out_black_and_constant_pixels(rng):
    images = rng.random((6, 4, 5, 3)).astype(np.float32)
    images[:, 0, 0] = 0.0                         # never lit
    images[:, 3, 4] = 0.5                         # never varies
    none = np.zeros((6, 4, 5), bool)
    assert fit_mask(images, none, None, auto=False).all()
    auto = fit_mask(images, none, None, auto=True)
    assert not auto[0, 0] and not auto[3, 4] and auto.sum() == 18


def test_painted_mask_is_used_and_checked(tmp_path, rng):
    images = rng.random((3, 4, 5, 3)).astype(np.float32)
    paint = np.zeros((4, 5, 3), np.uint8)
    paint[:2] = 255
    path = write_image(tmp_path / "mask.png", paint)
    mask = fit_mask(images, np.zeros((3, 4, 5), bool), read_mask(path, (4, 5), "fit.mask"), auto=False)
    assert mask[:2].all() and not mask[2:].any()
    wrong = write_image(tmp_path / "wrong.png", np.zeros((3, 3, 3), np.uint8))
    with pytest.raises(InputError, match="fit.mask is 3x3"):
        read_mask(wrong, (4, 5), "fit.mask")
