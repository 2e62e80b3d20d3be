"""stages.colour: the one Rec. 709 luminance."""

import numpy as np
import pytest

from stages.colour import REC709_LUMA, luminance


def test_luminance_of_white_is_one_and_keeps_the_asked_dtype():
    assert REC709_LUMA.sum() == pytest.approx(1.0, abs=1e-12)
    rgb = np.array([[1.0, 1.0, 1.0], [0.0, 2.0, 0.0]], dtype=np.float32)
    y64, y32 = luminance(rgb), luminance(rgb, np.float32)
    assert y64.dtype == np.float64 and y32.dtype == np.float32
    np.testing.assert_allclose(y64, [1.0, 2 * 0.7152], rtol=1e-12)
    np.testing.assert_allclose(y32, y64, rtol=1e-6)
    with pytest.raises(ValueError):
        REC709_LUMA[0] = 0.5  # read-only: no caller can change everyone's weights
