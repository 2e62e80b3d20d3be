"""Spatial correction (paper §5.3): never worse, and repairs a planted bad layout."""

import numpy as np

from stages.field import KernelField
from stages.fit import FitParams, fit_field
from stages.fit.correction import correct_dense
from stages.fit.reference import reference_correct, solve_layout
from stages.fit.subdivision import prepare, subdivide
from stages.sat import corner_major_sat

#: A repaired pixel comes within this factor of its neighbours' error.
REPAIR_FACTOR = 1.5
#: Engine against the slow reference: relative difference of per-pixel errors, and of
#: weights (relative to the largest weight); both store float32.
REFERENCE_ERROR_RTOL = 1e-5
REFERENCE_WEIGHT_RTOL = 1e-4


def _smooth_scene(rng, th=5, tw=5, h=8, frames=30):
    """Neighbouring pixels see the same lobe shifted a little: similar layouts."""
    w = 2 * h
    lights = rng.random((frames, h, w, 3)) ** 3 * 10
    yy, xx = np.mgrid[0:h, 0:w]
    transport = np.zeros((th, tw, h, w, 3))
    for y in range(th):
        for x in range(tw):
            lobe = np.exp(-((yy - 2.5 - 0.2 * y) ** 2 + (xx - 5 - 0.3 * x) ** 2) / 3.0)
            transport[y, x] = (lobe + 0.02)[..., None] * [1.0, 0.8, 0.6]
    obs = np.einsum("nhwc,yxhwc->nyxc", lights, transport).astype(np.float32)
    return lights, obs


def test_correction_never_increases_error(rng):
    lights, obs = _smooth_scene(rng)
    base = dict(kernels=6, correction_threshold=0.0)
    plain = fit_field(lights, obs, FitParams(spatial_correction=False, **base))
    corr = fit_field(lights, obs, FitParams(spatial_correction=True, **base))
    assert (corr.error <= plain.error + 1e-7).all()
    assert corr.error.mean() < plain.error.mean()
    assert (corr.field.weights >= 0).all()


def test_correction_repairs_planted_bad_pixel(rng):
    lights, obs = _smooth_scene(rng)
    k = 6
    good = fit_field(lights, obs, FitParams(kernels=k, spatial_correction=False)).field
    # plant a useless layout (six single map pixels far from the lobe) on the centre pixel
    rects = good.rects.copy()
    p = 2 * 5 + 2
    o = good.offsets[p]
    rects[o:o + k] = [[7, 8, c, c + 1] for c in range(10, 16)]
    planted = KernelField(5, 5, 8, 16, good.offsets, rects, good.weights)
    off = FitParams(kernels=k, spatial_correction=False)
    on = FitParams(kernels=k, spatial_correction=True, correction_threshold=0.0,
                   refine_positions=False)
    bad = fit_field(lights, obs, off, init=planted).error
    fixed = fit_field(lights, obs, on, init=planted).error
    neighbours = np.delete(bad[1:4, 1:4].ravel(), 4)
    assert bad[2, 2] > 3 * neighbours.max()
    assert fixed[2, 2] <= REPAIR_FACTOR * neighbours.max()


def test_position_refinement_lowers_error(rng):
    lights, obs = _smooth_scene(rng)
    base = dict(kernels=5, correction_threshold=0.0, refine_passes=3)
    plain = fit_field(lights, obs, FitParams(refine_positions=False, **base))
    moved = fit_field(lights, obs, FitParams(refine_positions=True, **base))
    assert (moved.error <= plain.error + 1e-7).all()
    assert moved.error.mean() < plain.error.mean()


def test_correction_matches_the_slow_reference(rng):
    """Neighbour layouts and position moves, engine (numba) against the plain
    scipy transcription (stages.fit.reference.reference_correct), on a tile where the
    subdivision left two planted bad layouts and many improvable pixels."""
    lights, obs = _smooth_scene(rng, th=6, tw=6)
    params = FitParams(kernels=6, correction_threshold=0.0, refine_passes=2)
    prob = prepare(corner_major_sat(lights), obs, None, params)
    rects, weights, counts, err = subdivide(prob, params)
    for p in (14, 21):
        y, x = divmod(p, 6)
        rects[p] = [[7, 8, c, c + 1] for c in range(10, 16)]
        counts[p] = 6
        b = obs[:, y, x, :].astype(np.float64) * prob.fw[:, None]
        weights[p], rss = solve_layout(prob.sat, [tuple(r) for r in rects[p]], prob.fw, prob.thr, b)
        err[p] = np.sqrt(rss / (b ** 2).sum())
    ref_rects, ref_weights, ref_counts, ref_err = reference_correct(prob, params, rects, weights,
                                                                    counts, err)
    assert (ref_err < err).sum() > 10  # the reference did work: adopted and moved layouts
    correct_dense(prob, params, rects, weights, counts, err)
    np.testing.assert_array_equal(counts, ref_counts)
    for p in range(len(counts)):
        np.testing.assert_array_equal(rects[p, :counts[p]], ref_rects[p, :counts[p]], err_msg=f"pixel {p}")
    np.testing.assert_allclose(err, ref_err, rtol=REFERENCE_ERROR_RTOL)
    np.testing.assert_allclose(weights, ref_weights, rtol=0,
                               atol=REFERENCE_WEIGHT_RTOL * np.abs(ref_weights).max())
