"""Kernel pictures and Table-1 statistics (stages.kernelviz)."""

import dataclasses

import matplotlib
import numpy as np
import pytest

from stages import kernelviz
from stages.errors import InputError
from stages.field import KernelField

#: Shares are counts / totals: exact up to float rounding.
SHARE_ATOL = 1e-12
#: Display values computed in float64, stored as float32.
DISPLAY_ATOL = 1e-6


def random_field(rng, height=3, width=4, map_height=8, max_k=6):
    counts = rng.integers(0, max_k + 1, size=height * width)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    m = int(offsets[-1])
    r0 = rng.integers(0, map_height - 1, m)
    r1 = r0 + 1 + rng.integers(0, map_height - r0)
    c0 = rng.integers(0, 2 * map_height - 1, m)
    c1 = c0 + 1 + rng.integers(0, 2 * map_height - c0)
    rects = np.stack([r0, np.minimum(r1, map_height), c0, np.minimum(c1, 2 * map_height)], 1)
    weights = rng.random((m, 3)).astype(np.float32)
    weights[rng.random(m) < 0.3] = 0.0
    return KernelField(height, width, map_height, 2 * map_height, offsets,
                       rects.astype(np.int32), weights)


def statistics_reference(field, fractions=(0.99, 0.95)):
    """Plain loop over pixels: sort each pixel's energies, count until the fraction is held."""
    m = field.n_kernels
    needed = {f: 0 for f in fractions}
    for p in range(field.height * field.width):
        s0, s1 = field.offsets[p], field.offsets[p + 1]
        e = []
        for k in range(s0, s1):
            r0, r1, c0, c1 = field.rects[k]
            e.append(float(np.mean(field.weights[k].astype(np.float64))) * (r1 - r0) * (c1 - c0))
        e = sorted(e, reverse=True)
        total = sum(e)
        for f in fractions:
            if total == 0:
                continue
            acc, n = 0.0, 0
            while acc < f * total * (1 - 1e-12):
                acc += e[n]
                n += 1
            needed[f] += n
    nonzero = sum(1 for k in range(m) if (field.weights[k] > 0).any())
    return nonzero / m, {f: needed[f] / m for f in fractions}


def test_kernel_statistics_match_a_plain_loop(rng):
    field = random_field(rng, height=6, width=7)
    stats = kernelviz.kernel_statistics(field)
    nonzero, shares = statistics_reference(field)
    assert stats["kernels"] == field.n_kernels
    assert stats["nonzero"] == pytest.approx(nonzero, abs=SHARE_ATOL)
    assert stats["energy_99"] == pytest.approx(shares[0.99], abs=SHARE_ATOL)
    assert stats["energy_95"] == pytest.approx(shares[0.95], abs=SHARE_ATOL)


def test_kernel_statistics_known_case():
    # one pixel: energies 90, 9, 1, 0 (weight x area) -> 95% needs 2 of 4, 99% needs 2, 100% 3
    rects = np.array([[0, 1, 0, 1]] * 4, dtype=np.int32)
    weights = np.array([[90] * 3, [9] * 3, [1] * 3, [0] * 3], dtype=np.float32)
    field = KernelField(1, 1, 4, 8, np.array([0, 4], dtype=np.int64), rects, weights)
    stats = kernelviz.kernel_statistics(field, energy_fractions=(0.95, 0.99, 1.0))
    assert stats["nonzero"] == 0.75
    assert (stats["energy_95"], stats["energy_99"], stats["energy_100"]) == (0.5, 0.5, 0.75)


def test_statistics_of_an_empty_field():
    field = KernelField(2, 2, 4, 8, np.zeros(5, dtype=np.int64), np.zeros((0, 4), np.int32),
                        np.zeros((0, 3), np.float32))
    stats = kernelviz.kernel_statistics(field)
    assert stats["kernels"] == 0 and stats["nonzero"] == 0.0 and stats["energy_99"] == 0.0


def test_layout_image_grey_is_weight_and_outline_is_drawn():
    rects = np.array([[0, 4, 0, 8], [0, 4, 8, 16], [4, 8, 0, 16]], dtype=np.int32)
    weights = np.array([[2, 2, 2], [1, 1, 1], [0, 0, 0]], dtype=np.float32)
    img = kernelviz.layout_image(rects, weights, 8, outline=False)
    assert img.shape == (8, 16, 3)
    np.testing.assert_allclose(img[1, 1], 1.0)   # largest weight is white
    np.testing.assert_allclose(img[1, 9], 0.5)
    np.testing.assert_allclose(img[6, 3], 0.0)
    outlined = kernelviz.layout_image(rects, weights, 8)
    np.testing.assert_allclose(outlined[0, 3], kernelviz.OUTLINE_RGB, atol=DISPLAY_ATOL)
    np.testing.assert_allclose(outlined[2, 3], 1.0)  # interior untouched


def test_layout_over_a_faint_sky(rng):
    rects = np.array([[0, 8, 0, 16]], dtype=np.int32)
    weights = np.ones((1, 3), dtype=np.float32)
    sky = rng.lognormal(size=(8, 16, 3))
    img = kernelviz.layout_image(rects, weights, 8, background=sky, background_strength=0.25,
                                 outline=False)
    expected = 0.75 + 0.25 * kernelviz.faint_background(sky)
    np.testing.assert_allclose(img, expected, atol=DISPLAY_ATOL)


def test_bad_layout_is_named():
    with pytest.raises(InputError, match="rects"):
        kernelviz.layout_image(np.array([[0, 9, 0, 4]]), np.ones((1, 3)), 8)
    with pytest.raises(InputError, match="2 rectangles but 1 weights"):
        kernelviz.layout_image(np.array([[0, 1, 0, 1]] * 2), np.ones((1, 3)), 8)


def test_subdivision_strip_places_panels_side_by_side():
    layouts = [(np.array([[0, 4, 0, 8]], np.int32), np.ones((1, 3), np.float32))] * 3
    strip = kernelviz.subdivision_strip(layouts, 4, gap_px=2)
    assert strip.shape == (4, 3 * 8 + 2 * 2, 3)
    np.testing.assert_allclose(strip[:, 8:10], 1.0)


def test_subdivision_history_refits_with_steps_plus_one_kernels(rng):
    @dataclasses.dataclass(frozen=True)
    class Params:
        kernels: int = 25

    seen = []

    class Result:
        def __init__(self, field):
            self.field = field

    def fake_fit(lights, images, params):
        seen.append((params.kernels, images.shape))
        k = params.kernels
        rects = np.array([[0, 4, i, i + 1] for i in range(k)], dtype=np.int32)
        return Result(KernelField(1, 1, 4, 8, np.array([0, k], np.int64), rects,
                                  np.ones((k, 3), np.float32)))

    lights = rng.random((5, 4, 8, 3))
    history = kernelviz.subdivision_history(lights, rng.random((5, 3)), Params(), steps=(1, 2, 5),
                                            fit=fake_fit)
    assert [k for k, _ in seen] == [2, 3, 6]
    assert seen[0][1] == (5, 1, 1, 3)
    assert [len(r) for r, _ in history] == [2, 3, 6]


def test_kernel_count_image_maps_counts_through_the_colormap(rng):
    field = random_field(rng)
    img = kernelviz.kernel_count_image(field, colormap="viridis", max_kernels=6)
    counts = field.kernels_per_pixel()
    expected = matplotlib.colormaps["viridis"](counts / 6)[..., :3]
    np.testing.assert_allclose(img, expected, atol=DISPLAY_ATOL)
    city = rng.lognormal(size=(3, 4, 3))
    assert kernelviz.kernel_count_image(field, city).shape == (3, 4, 3)
    with pytest.raises(InputError, match="colormap"):
        kernelviz.kernel_count_image(field, colormap="no-such-map")


def test_subdivision_history_of_the_real_fit_is_one_nested_split_path(rng):
    """With the greedy energy split, each step's layout refines the previous one."""
    from stages.fit import FitParams

    h = 16
    lights = rng.lognormal(size=(60, h, 2 * h, 3)).astype(np.float32)
    transport = np.zeros((h, 2 * h))
    transport[3:6, 20:26] = 1.0  # a glossy lobe
    transport[10:, :8] = 0.2     # and a broad diffuse part
    obs = np.einsum("nrcx,rc->nx", lights.astype(np.float64), transport)
    params = FitParams(spatial_correction=False)
    history = kernelviz.subdivision_history(lights, obs, params, steps=(1, 2, 3, 5, 10))
    assert [len(r) for r, _ in history] == [2, 3, 4, 6, 11]

    def inside(a, b):
        return a[0] >= b[0] and a[1] <= b[1] and a[2] >= b[2] and a[3] <= b[3]

    for (coarse, _), (fine, _) in zip(history, history[1:]):
        assert all(any(inside(a, b) for b in coarse) for a in fine)
    for rects, weights in history:
        area = (rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])
        assert area.sum() == h * 2 * h and (weights >= 0).all()  # a partition of the map


def test_layout_scale_enlarges_before_outlining():
    rects = np.array([[0, 2, 0, 2], [0, 2, 2, 4], [2, 4, 0, 8], [0, 2, 4, 8]], dtype=np.int32)
    weights = np.ones((4, 3), dtype=np.float32)
    img = kernelviz.layout_image(rects, weights, 4, scale=4)
    assert img.shape == (16, 32, 3)
    np.testing.assert_allclose(img[0, 1], kernelviz.OUTLINE_RGB, atol=DISPLAY_ATOL)
    np.testing.assert_allclose(img[2, 2], 1.0)  # inside the 8x8 display block of kernel 0
