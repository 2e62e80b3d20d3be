"""The fast fit chooses the same layouts and weights as the direct transcription."""

import numpy as np
import pytest

from stages.fit.reference import random_problem, reference_fit_tile, solve_layout
from stages.fit import FitParams, fit_tile
from stages.fit.subdivision import prepare
from stages.sat import corner_major_sat

#: Weights are stored as float32; the engine works on the normal equations.
WEIGHT_RTOL = 1e-5
#: Relative errors agree to this (absolute, on errors of order 0.1).
ERROR_ATOL = 1e-6


@pytest.mark.parametrize("split", ["energy", "exhaustive"])
@pytest.mark.parametrize("weighting", ["energy", "none"])
def test_fast_equals_reference(rng, split, weighting):
    lights, _, obs = random_problem(rng, map_height=5, tile=(3, 3))   # 5 x 10: odd halves
    sat = corner_major_sat(lights)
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


@pytest.mark.parametrize("kernels", [2, 3, 5, 8])
def test_weights_are_nnls_optimal_where_halves_are_parallel(rng, kernels):
    """Lights whose lower half is one fixed pattern scaled per frame (a uniformly lit
    ground): every rectangle there has a column parallel to every other, so splits
    hit the engine's shortcuts (a half parallel to its parent, one half dropped).
    Layouts may then part from the reference at exact ties, but whatever layout a
    pixel ends with, its weights must be the NNLS optimum for it (scipy)."""
    lights, _, obs = random_problem(rng, map_height=6, tile=(4, 4))
    h = lights.shape[1]
    scale = rng.random((lights.shape[0], 1, 1, 3)) * 5.0
    lights[:, h // 2:] = scale * rng.random((1, h - h // 2, lights.shape[2], 3))
    transport = rng.random((4, 4, h, 2 * h, 3))
    obs = np.einsum("nhwc,yxhwc->nyxc", lights, transport).astype(np.float32)
    sat = corner_major_sat(lights)
    params = FitParams(kernels=kernels, split="energy", spatial_correction=False)
    fast = fit_tile(sat, obs, None, params)
    prob = prepare(sat, obs, None, params)
    f = fast.field
    for p in range(16):
        b = prob.obs[:, p // 4, p % 4, :].astype(np.float64) * prob.fw[:, None]
        rects = [tuple(r) for r in f.rects[f.offsets[p]:f.offsets[p + 1]]]
        _, rss = solve_layout(prob.sat, rects, prob.fw, prob.thr, b)
        ref_err = np.sqrt(rss / (b ** 2).sum())
        assert abs(fast.error.flat[p] - ref_err) <= ERROR_ATOL, f"pixel {p}"
