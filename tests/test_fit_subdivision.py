"""Kernel subdivision (paper §5.2): exact recovery, stopping rules, masks, refinement."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.field import KernelField
from stages.fit import FitParams, fit_field, fit_tile
from stages.fit.reference import random_problem, reference_fit_tile
from stages.sat import corner_major_sat, summed_area_table

#: Exact transports are recovered to this relative accuracy (float32 weights).
EXACT_RTOL = 1e-5
#: Residual of an exactly representable transport (normal-equation rounding).
EXACT_ERROR = 1e-6
#: Against the slow reference: weights (stored float32) and relative errors (absolute).
REFERENCE_WEIGHT_RTOL = 1e-5
REFERENCE_ERROR_ATOL = 1e-6

PLAIN = dict(spatial_correction=False)


def _observe(lights, transport):
    return np.einsum("nhwc,yxhwc->nyxc", lights, transport).astype(np.float32)


def test_single_kernel_recovered(rng):
    lights = rng.random((20, 4, 8, 3)) * 5
    transport = np.ones((1, 2, 4, 8, 3)) * np.array([0.2, 0.5, 0.1])
    transport[0, 1] *= 3.0
    fit = fit_field(lights, _observe(lights, transport),
                    FitParams(kernels=1, **PLAIN))
    f = fit.field
    assert f.n_kernels == 2 and (f.rects == [0, 4, 0, 8]).all()
    np.testing.assert_allclose(f.weights, transport[0, :, 0, 0], rtol=EXACT_RTOL)
    assert (fit.error <= EXACT_ERROR).all()


@pytest.mark.parametrize("axis", ["rows", "cols"])
def test_two_kernels_recovered_on_odd_map(rng, axis):
    h, w = 5, 10                              # halves differ by one row: 2 and 3 rows
    lights = rng.random((30, h, w, 3)) * 5
    transport = np.zeros((1, 1, h, w, 3))
    if axis == "rows":
        transport[0, 0, :2] = [0.3, 0.2, 0.1]
        transport[0, 0, 2:] = [0.05, 0.4, 0.6]
        expect = [(0, 2, 0, 10), (2, 5, 0, 10)]
    else:
        transport[0, 0, :, :5] = [0.3, 0.2, 0.1]
        transport[0, 0, :, 5:] = [0.05, 0.4, 0.6]
        expect = [(0, 5, 0, 5), (0, 5, 5, 10)]
    fit = fit_field(lights, _observe(lights, transport),
                    FitParams(kernels=25, tolerance=1e-5, **PLAIN))
    f = fit.field
    assert [tuple(r) for r in f.rects] == expect          # stopped at 2: tolerance met
    np.testing.assert_allclose(f.weights, [[0.3, 0.2, 0.1], [0.05, 0.4, 0.6]],
                               rtol=EXACT_RTOL)
    assert fit.error[0, 0] <= EXACT_ERROR


def test_layout_is_a_partition_of_the_map(rng):
    lights, _, obs = random_problem(rng, map_height=7, tile=(2, 2))
    f = fit_field(lights, obs, FitParams(kernels=12, **PLAIN)).field
    for p in range(4):
        cover = np.zeros((7, 14), int)
        for r0, r1, c0, c1 in f.rects[f.offsets[p]:f.offsets[p + 1]]:
            cover[r0:r1, c0:c1] += 1
        assert (cover == 1).all()
    assert (f.kernels_per_pixel() == 12).all() and (f.weights >= 0).all()


def test_error_is_the_weighted_relative_residual(rng):
    lights, _, obs = random_problem(rng, tile=(2, 3))
    fit = fit_field(lights, obs, FitParams(kernels=6, frame_weighting="none", **PLAIN))
    f = fit.field
    sat = summed_area_table(lights)
    for p in range(6):
        rects = f.rects[f.offsets[p]:f.offsets[p + 1]].astype(int)
        sums = (sat[:, rects[:, 1], rects[:, 3]] - sat[:, rects[:, 0], rects[:, 3]]
                - sat[:, rects[:, 1], rects[:, 2]] + sat[:, rects[:, 0], rects[:, 2]])
        pred = (sums * f.weights[f.offsets[p]:f.offsets[p + 1]]).sum(axis=1)
        b = obs[:, p // 3, p % 3].astype(float)
        assert fit.error.flat[p] == pytest.approx(np.linalg.norm(pred - b) / np.linalg.norm(b),
                                                  rel=1e-5)


def test_exhaustive_no_worse_than_energy(rng):
    lights, _, obs = random_problem(rng, tile=(3, 4))
    err = {}
    for split in ("energy", "exhaustive"):
        err[split, 2] = fit_field(lights, obs, FitParams(kernels=2, split=split, **PLAIN)).error
        err[split, 8] = fit_field(lights, obs, FitParams(kernels=8, split=split, **PLAIN)).error
    assert (err["exhaustive", 2] <= err["energy", 2] + 1e-7).all()   # one split: per pixel
    assert err["exhaustive", 8].mean() <= err["energy", 8].mean()


def test_tolerance_stops_early(rng):
    lights, _, obs = random_problem(rng, tile=(3, 4), lobes=1)
    full = fit_field(lights, obs, FitParams(kernels=16, **PLAIN))
    tol = float(np.median(full.error)) * 3
    early = fit_field(lights, obs, FitParams(kernels=16, tolerance=tol, **PLAIN))
    counts = early.field.kernels_per_pixel()
    assert early.field.n_kernels < full.field.n_kernels
    assert ((early.error <= tol) | (counts == 16)).all()


def test_masked_and_black_pixels_get_no_kernels(rng):
    lights, _, obs = random_problem(rng, tile=(2, 3))
    obs[:, 1, 1] = 0.0
    mask = np.ones((2, 3), bool)
    mask[0, 2] = False
    fit = fit_field(lights, obs, FitParams(kernels=5, **PLAIN), mask=mask)
    counts = fit.field.kernels_per_pixel()
    assert counts[0, 2] == 0 and counts[1, 1] == 0 and counts.sum() == 4 * 5
    assert fit.error[0, 2] == 0 and fit.error[1, 1] == 0
    assert fit.field.nbytes() == 5 * 4 * (16 + 12) + 7 * 8


def test_progressive_refinement_continues(rng):
    lights, _, obs = random_problem(rng, frames=60, tile=(2, 3))
    first = fit_field(lights[:25], obs[:25], FitParams(kernels=5, **PLAIN))
    same = fit_field(lights, obs, FitParams(kernels=5, **PLAIN), init=first.field)
    more = fit_field(lights, obs, FitParams(kernels=12, **PLAIN), init=first.field)
    f0, f1 = first.field, more.field
    assert (same.field.rects == f0.rects).all()        # at K: layout kept, weights re-solved
    assert (more.error <= same.error + 1e-7).all()
    assert (f1.kernels_per_pixel() == 12).all()
    for p in range(6):                                  # every new kernel refines an old one
        old = f0.rects[f0.offsets[p]:f0.offsets[p + 1]]
        for r0, r1, c0, c1 in f1.rects[f1.offsets[p]:f1.offsets[p + 1]]:
            assert ((old[:, 0] <= r0) & (r1 <= old[:, 1]) & (old[:, 2] <= c0)
                    & (c1 <= old[:, 3])).any()


def test_validation_holdout_stops_on_noise(rng):
    lights, _, obs = random_problem(rng, frames=40, tile=(3, 4))
    noisy = (obs * (1 + 0.2 * rng.standard_normal(obs.shape))).astype(np.float32)
    plain = fit_field(lights, noisy, FitParams(kernels=20, **PLAIN))
    held = fit_field(lights, noisy, FitParams(kernels=20, validation_fraction=0.3, **PLAIN))
    assert held.field.n_kernels < plain.field.n_kernels
    assert np.isfinite(held.error).all() and (held.field.weights >= 0).all()


def test_fit_field_matches_the_slow_reference(rng):
    """fit_field (SATs and frame weights of its own) against the direct transcription
    given the plain formulas: SATs by cumulative sums, weights 1 / energy at RMS 1."""
    lights, _, obs = random_problem(rng, tile=(2, 3))
    params = FitParams(kernels=5, frame_weighting="energy", **PLAIN)
    fit = fit_field(lights, obs, params)
    energy = lights.sum(axis=(1, 2)).mean(axis=-1)
    fw = (1 / energy) / np.sqrt(np.mean((1 / energy) ** 2))
    sat = np.zeros((lights.shape[1] + 1, lights.shape[2] + 1, lights.shape[0], 3))
    sat[1:, 1:] = lights.cumsum(axis=1).cumsum(axis=2).transpose(1, 2, 0, 3)
    ref = reference_fit_tile(sat, obs, None, params, frame_weights=fw)
    f = fit.field
    for p, (rects, weights, err) in enumerate(ref):
        o0, o1 = f.offsets[p], f.offsets[p + 1]
        assert [tuple(r) for r in f.rects[o0:o1]] == [tuple(r) for r in rects], f"pixel {p}"
        np.testing.assert_allclose(f.weights[o0:o1], weights, rtol=REFERENCE_WEIGHT_RTOL,
                                   atol=REFERENCE_WEIGHT_RTOL * np.abs(weights).max())
        assert abs(fit.error.flat[p] - err) <= REFERENCE_ERROR_ATOL


def test_rejects_bad_arguments(rng):
    lights, _, obs = random_problem(rng, tile=(2, 2))
    with pytest.raises(InputError, match="split: unknown method 'best'"):
        FitParams(split="best")
    with pytest.raises(InputError, match="frame_weighting"):
        FitParams(frame_weighting="sun")
    with pytest.raises(InputError, match="images: expected 40 frames"):
        fit_field(lights, obs[:5], FitParams())
    with pytest.raises(InputError, match="mask: expected"):
        fit_field(lights, obs, FitParams(), mask=np.ones((3, 3), bool))
    wrong = KernelField(1, 1, 6, 12, np.array([0, 1]), np.array([[0, 6, 0, 12]], np.int32),
                        np.ones((1, 3), np.float32))
    with pytest.raises(InputError, match="init: field of 1x1"):
        fit_field(lights, obs, FitParams(), init=wrong)
    first = fit_field(lights, obs, FitParams(kernels=3, spatial_correction=False)).field
    with pytest.raises(InputError, match="init: a pixel has 3 kernels, more than kernels=2"):
        fit_field(lights, obs, FitParams(kernels=2), init=first)
    outside = KernelField(2, 2, 6, 12, first.offsets, first.rects + 1, first.weights)
    with pytest.raises(InputError, match="init: rectangles must be non-empty and inside"):
        fit_field(lights, obs, FitParams(kernels=3), init=outside)


def test_validation_stops_at_splits_that_change_nothing(rng):
    """Lights that are one pattern scaled per frame make every rectangle's column
    parallel to every other: no split can lower the held-out error, so with the
    validation rule every pixel keeps its single kernel whatever the rounding."""
    frames, h = 60, 6
    pattern = rng.random((1, h, 2 * h, 3))
    lights = rng.random((frames, 1, 1, 3)) * 10.0 * pattern
    obs = np.einsum("nhwc,yxhwc->nyxc", lights,
                    rng.random((4, 4, h, 2 * h, 3))).astype(np.float32)
    params = FitParams(kernels=8, validation_fraction=0.3, spatial_correction=False)
    fit = fit_tile(corner_major_sat(lights), obs, None, params)
    assert (fit.field.kernels_per_pixel() == 1).all()
    assert fit.error.max() < 1e-6
