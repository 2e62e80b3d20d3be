"""Spatial correction (paper §5.3): never worse, and repairs a planted bad layout."""

import numpy as np

from stages.field import KernelField
from stages.fit import FitParams, fit_field

#: A repaired pixel comes within this factor of its neighbours' error.
REPAIR_FACTOR = 1.5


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
