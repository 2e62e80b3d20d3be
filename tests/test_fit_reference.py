"""The fast fit chooses the same layouts and weights as the direct transcription."""

import numpy as np
import pytest

from reference_fit import random_problem, reference_fit_tile
from stages.fit import FitParams, fit_tile
from stages.sat import corner_major, summed_area_table

#: Weights are stored as float32; the engine works on the normal equations.
WEIGHT_RTOL = 1e-5
#: Relative errors agree to this (absolute, on errors of order 0.1).
ERROR_ATOL = 1e-6


@pytest.mark.parametrize("split", ["energy", "exhaustive"])
@pytest.mark.parametrize("weighting", ["energy", "none"])
def test_fast_equals_reference(rng, split, weighting):
    lights, _, obs = random_problem(rng, map_height=5, tile=(3, 3))   # 5 x 10: odd halves
    sat = corner_major(summed_area_table(lights))
    mask = np.ones((3, 3), bool)
    mask[1, 2] = False
    params = FitParams(kernels=8, split=split, frame_weighting=weighting,
                       spatial_correction=False)
    fast = fit_tile(sat, obs, mask, params)
    ref = reference_fit_tile(sat, obs, mask, params)
    f = fast.field
    for p, (rects, weights, err) in enumerate(ref):
        o0, o1 = f.offsets[p], f.offsets[p + 1]
        assert [tuple(r) for r in f.rects[o0:o1]] == [tuple(r) for r in rects], f"pixel {p}"
        np.testing.assert_allclose(f.weights[o0:o1], weights, rtol=WEIGHT_RTOL,
                                   atol=WEIGHT_RTOL * np.abs(weights).max(initial=0.0))
        assert abs(fast.error.flat[p] - err) <= ERROR_ATOL
    assert f.kernels_per_pixel()[1, 2] == 0
