"""Relighting (paper §7): against a plain per-pixel Python sum, linearity, batch == single,
the exact-transport scene's own kernels, bad input."""

import numpy as np
import pytest

from stages.errors import InputError
from stages.field import KernelField
from stages.relight import prepare_render, render, render_batch, render_sat
from stages.sat import summed_area_table

RENDER_RTOL = 1e-6      # float64 accumulation stored as float32 (~6e-8) plus margin
LINEARITY_RTOL = 1e-6


def random_field(rng, height, width, map_height, max_kernels=6) -> KernelField:
    """Random rectangles (1 px up to the whole map) and weights; some pixels with none."""
    h, w = map_height, 2 * map_height
    counts = rng.integers(0, max_kernels + 1, height * width)
    counts[0] = 0
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    m = int(offsets[-1])
    r = np.sort(rng.integers(0, h + 1, (m, 2)), axis=1)
    c = np.sort(rng.integers(0, w + 1, (m, 2)), axis=1)
    rects = np.stack([r[:, 0], r[:, 1], c[:, 0], c[:, 1]], axis=1).astype(np.int32)
    rects[:3] = [[0, h, 0, w], [h - 1, h, w - 1, w], [3, 4, 5, 6]]  # whole map, corner pixel, one pixel
    weights = rng.uniform(0, 1, (m, 3)).astype(np.float32)
    weights[rng.uniform(size=m) < 0.1] = 0.0
    return KernelField(height, width, h, w, offsets, rects, weights)


def reference_render(field: KernelField, light: np.ndarray) -> np.ndarray:
    """Plainly correct: per pixel, sum of weight x the light summed over the rectangle."""
    out = np.zeros((field.height * field.width, 3))
    light = light.astype(np.float64)
    for p in range(field.height * field.width):
        for k in range(field.offsets[p], field.offsets[p + 1]):
            r0, r1, c0, c1 = field.rects[k]
            out[p] += field.weights[k].astype(np.float64) * light[r0:r1, c0:c1].sum(axis=(0, 1))
    return out.reshape(field.height, field.width, 3)


@pytest.fixture
def field(rng):
    return random_field(rng, 9, 11, 16)


def _light(rng, h=16, sun=True):
    light = rng.uniform(0, 1, (h, 2 * h, 3)).astype(np.float32)
    if sun:
        light[2, 7] = 1e5  # the cancellation case: a bright pixel near the SAT's origin
    return light


def test_render_equals_reference(field, rng):
    light = _light(rng)
    ref = reference_render(field, light)
    out = render(field, light)
    assert out.shape == (9, 11, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, rtol=RENDER_RTOL, atol=1e-6)
    assert (out.reshape(-1, 3)[0] == 0).all()  # a pixel without kernels is black


def test_small_rectangles_far_from_a_bright_origin_keep_precision(rng):
    h = 64
    light = np.full((h, 2 * h, 3), 1e-3, dtype=np.float32)
    light[0, 0] = 1e5
    offsets = np.array([0, 1], dtype=np.int64)
    rects = np.array([[h - 1, h, 2 * h - 1, 2 * h]], dtype=np.int32)  # the far corner pixel
    f = KernelField(1, 1, h, 2 * h, offsets, rects, np.ones((1, 3), np.float32))
    np.testing.assert_allclose(render(f, light)[0, 0], 1e-3, rtol=RENDER_RTOL)


def test_linearity(field, rng):
    a, b = _light(rng), _light(rng, sun=False)
    lhs = render(field, a + 3.0 * b).astype(np.float64)
    rhs = render(field, a).astype(np.float64) + 3.0 * render(field, b)
    np.testing.assert_allclose(lhs, rhs, rtol=LINEARITY_RTOL, atol=1e-6)


@pytest.mark.parametrize("batch", [1, 3, 16])
def test_batch_equals_single(field, rng, batch):
    lights = np.stack([_light(rng, sun=i % 2 == 0) for i in range(7)])
    out = render_batch(field, lights, batch=batch)
    assert out.shape == (7, 9, 11, 3) and out.dtype == np.float32
    for f in range(7):
        np.testing.assert_array_equal(out[f], render(field, lights[f]))


def test_render_sat_matches_render_bit_for_bit(field, rng):
    light = _light(rng)
    np.testing.assert_array_equal(render_sat(field, summed_area_table(light)), render(field, light))
    np.testing.assert_array_equal(render_sat(field, summed_area_table(light.astype(np.float64))),
                                  render(field, light.astype(np.float64)))


def test_render_sat_and_the_transport_scene_kernels(rng):
    from stages.synthetic.transport import KIND_NAMES, make_scene

    scene = make_scene(12, 16, 16, seed=1)
    # a mirror pixel's transport is one map pixel: a one-kernel field reproduces it exactly
    r, c = np.argwhere(scene.kind == KIND_NAMES.index("mirror"))[0]
    t = scene.transport_of(r, c)
    row, col = np.argwhere(t[..., 0] > 0)[0]
    f = KernelField(1, 1, 16, 32, np.array([0, 1], np.int64),
                    np.array([[row, row + 1, col, col + 1]], np.int32),
                    t[row, col][None].astype(np.float32))
    light = _light(rng)
    np.testing.assert_allclose(render_sat(f, summed_area_table(light))[0, 0],
                               scene.render(light)[r, c], rtol=RENDER_RTOL)


def test_bad_input(field, rng):
    with pytest.raises(InputError, match="32x16"):
        render(field, np.zeros((8, 16, 3), np.float32))
    with pytest.raises(InputError, match="32x16"):
        render_batch(field, np.zeros((2, 8, 16, 3), np.float32))
    light = _light(rng)
    light[1, 1, 1] = np.inf
    with pytest.raises(InputError, match="NaN/inf"):
        render(field, light)
    with pytest.raises(InputError, match="4-D"):
        render_batch(field, _light(rng))
    with pytest.raises(InputError, match="batch"):
        render_batch(field, _light(rng)[None], batch=0)
    with pytest.raises(InputError, match="KernelField"):
        render(object(), _light(rng))
    with pytest.raises(InputError, match="sat"):
        render_sat(field, np.zeros((16, 32, 3)))


@pytest.mark.parametrize("bad_rect", [[0, 17, 0, 4], [5, 4, 0, 4], [0, 4, -1, 4], [0, 4, 0, 33]])
def test_rectangles_outside_the_map_raise(bad_rect):
    h = 16
    rects = np.array([[0, h, 0, 2 * h], bad_rect, [0, 1, 0, 1]], dtype=np.int32)
    f = KernelField(1, 3, h, 2 * h, np.array([0, 1, 2, 3], np.int64), rects, np.ones((3, 3), np.float32))
    light = np.ones((h, 2 * h, 3), np.float32)
    with pytest.raises(InputError, match="outside the 32x16 map"):
        render(f, light)
    with pytest.raises(InputError, match="outside the 32x16 map"):
        render_batch(f, light[None])
    with pytest.raises(InputError, match="1 rectangles outside the 32x16 map"):
        prepare_render(f)


def test_a_prepared_plan_gives_the_same_images_and_belongs_to_its_field(field, rng):
    lights = np.stack([_light(rng) for _ in range(3)])
    plan = prepare_render(field)
    ref = reference_render(field, lights[0])
    np.testing.assert_allclose(render(field, lights[0], plan=plan), ref, rtol=RENDER_RTOL, atol=1e-6)
    np.testing.assert_array_equal(render(field, lights[0], plan=plan), render(field, lights[0]))
    np.testing.assert_array_equal(render_sat(field, summed_area_table(lights[1]), plan=plan),
                                  render(field, lights[1]))
    np.testing.assert_array_equal(render_batch(field, lights, batch=2, plan=plan),
                                  render_batch(field, lights))
    other = random_field(rng, 9, 11, 16)
    with pytest.raises(InputError, match="plan: .* of another field"):
        render(other, lights[0], plan=plan)
    with pytest.raises(InputError, match="plan: .*got ndarray"):
        render_batch(field, lights, plan=plan.corners)


def test_out_buffers_are_filled_and_checked(field, rng):
    lights = np.stack([_light(rng) for _ in range(3)])
    out = np.full((3, 9, 11, 3), np.nan, np.float32)
    assert render_batch(field, lights, batch=2, out=out) is out
    np.testing.assert_array_equal(out, render_batch(field, lights))
    one = np.full((9, 11, 3), np.nan, np.float32)
    assert render(field, lights[1], out=one) is one
    np.testing.assert_array_equal(one, out[1])
    with pytest.raises(InputError, match="out"):
        render(field, lights[0], out=np.zeros((9, 11, 3), np.float64))
    with pytest.raises(InputError, match="out"):
        render_batch(field, lights, out=np.zeros((2, 9, 11, 3), np.float32))
