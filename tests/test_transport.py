"""The exact-transport scene: B = T L against dense brute force, linearity, kinds;
the shipped CC0 maps' orientation in our lat-long convention."""

import numpy as np
import pytest

from pipeline.imageio import read_image
from stages import latlong
from stages.errors import InputError
from stages.latlong import rotate_azimuth
from stages.lights import paper_bar_sweep
from stages.synthetic.sky import sky_sequence
from stages.synthetic.transport import KIND_NAMES, make_scene

RENDER_RTOL = 1e-5      # float32 BLAS/gather vs float64 dense T . L (non-negative sums)
LINEARITY_RTOL = 1e-5

H, W, MAP_H = 48, 64, 32


@pytest.fixture(scope="module")
def scene():
    return make_scene(H, W, MAP_H, seed=3)


def _lights(rng, n=4):
    maps = rng.uniform(0.0, 1.0, (n, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    maps[0, 5, 17] = 1e5  # a sun-like pixel
    return maps


def _brute(scene, row, col, lights):
    t = scene.transport_of(row, col)
    return np.einsum("rck,nrck->nk", t, lights.astype(np.float64))


def test_render_equals_dense_transport(scene, rng):
    lights = _lights(rng)
    images = scene.render(lights)
    assert images.shape == (4, H, W, 3) and images.dtype == np.float32
    picked = [tuple(np.argwhere(scene.kind == k)[i]) for k in range(len(KIND_NAMES)) for i in (0, -1)]
    picked += [tuple(p) for p in rng.integers(0, [H, W], (20, 2))]
    for r, c in picked:
        ref = _brute(scene, r, c, lights)
        np.testing.assert_allclose(images[:, r, c], ref, rtol=RENDER_RTOL, atol=RENDER_RTOL * ref.max())


def test_single_map_and_chunking_agree(scene, rng):
    lights = _lights(rng, 5)
    full = scene.render(lights, chunk=2)
    np.testing.assert_array_equal(full, scene.render(lights, chunk=32))
    np.testing.assert_allclose(scene.render(lights[3]), full[3], rtol=RENDER_RTOL)


def test_linearity(scene, rng):
    a, b = _lights(rng, 2)
    lhs = scene.render(a + 2.5 * b).astype(np.float64)
    rhs = scene.render(a).astype(np.float64) + 2.5 * scene.render(b)
    np.testing.assert_allclose(lhs, rhs, rtol=LINEARITY_RTOL, atol=LINEARITY_RTOL * lhs.max())


def test_every_kind_present_and_functions_as_documented(scene):
    counts = np.bincount(scene.kind.ravel(), minlength=len(KIND_NAMES))
    assert (counts > 0).all()
    white = np.ones((MAP_H, 2 * MAP_H, 3), dtype=np.float32)
    b = scene.render(white)
    assert (b <= scene.albedo * (1 + 1e-5)).all() and (b >= 0).all()
    r, c = np.argwhere(scene.kind == KIND_NAMES.index("mirror"))[0]
    t = scene.transport_of(r, c)
    assert np.count_nonzero(t[..., 0]) == 1  # a single direction
    r, c = np.argwhere(scene.kind == KIND_NAMES.index("diffuse_shadow"))[0]
    t = scene.transport_of(r, c)[..., 0]
    above = latlong.directions(MAP_H)[..., 1] > 0
    assert ((t == 0) & above).any() and ((t > 0) & above).any()  # the skyline cuts the sky
    r, c = np.argwhere(scene.kind == KIND_NAMES.index("subsurface"))[0]
    assert np.count_nonzero(scene.transport_of(r, c)[..., 0]) > 0.5 * MAP_H * 2 * MAP_H  # broad


def test_neighbouring_pixels_have_similar_functions(scene, rng):
    assert (scene.source[:, 1:] == scene.source[:, :-1]).mean() > 0.5
    assert (scene.source[1:] == scene.source[:-1]).mean() > 0.3
    neighbour = np.median(np.abs(np.diff(scene.albedo, axis=1)))
    flat = scene.albedo.reshape(-1, 3)
    pairs = rng.integers(0, len(flat), (2, 2000))
    random_pair = np.median(np.abs(flat[pairs[0]] - flat[pairs[1]]))
    assert neighbour < 0.2 * random_pair


def test_hard_shadow_under_a_sliding_bar(scene):
    bars = paper_bar_sweep(MAP_H, positions=16)
    images = scene.render(bars)
    diffuse = scene.kind == KIND_NAMES.index("diffuse_shadow")
    values = images[:, diffuse, 0]
    assert (values.max(0) > 0).all() and (values.min(0) == 0).any()  # lit and unlit positions


def test_reproducible_and_bad_input(rng):
    a = make_scene(16, 20, 8, seed=5)
    b = make_scene(16, 20, 8, seed=5)
    np.testing.assert_array_equal(a.source, b.source)
    np.testing.assert_array_equal(a.albedo, b.albedo)
    with pytest.raises(InputError, match="16x8"):
        a.render(np.zeros((16, 32, 3), np.float32))
    bad = np.zeros((8, 16, 3), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        a.render(bad)
    with pytest.raises(InputError, match="map_height"):
        make_scene(16, 20, 3, seed=0)


def test_renders_skies_and_rotated_cc0_maps(scene, hdri_dir):
    """Poly Haven (Blender) equirectangular maps put Blender's +X at the image centre and
    turn from +X towards -Y left to right (clockwise seen from above, +Z up): read as-is
    they are in our convention with world (x, y, z) = Blender (Y, Z, X), no mirroring. The
    sky is the top half, and rotating about +y moves content left by degrees / 360 x W."""
    sky = sky_sequence([1717257600.0], 42.36, -71.06, MAP_H, seed=0).maps
    assert np.isfinite(scene.render(sky)).all()
    pixels, _ = read_image(hdri_dir / "city.exr")
    h = pixels.shape[0]
    assert pixels.shape == (h, 2 * h, 3)
    assert pixels[: h // 4].mean() > pixels[-h // 4:].mean()  # sky above, ground below
    turned = rotate_azimuth(pixels, 90.0)
    np.testing.assert_array_equal(turned, np.roll(pixels, -h // 2, axis=1))
    small = pixels.reshape(MAP_H, h // MAP_H, 2 * MAP_H, h // MAP_H, 3).mean(axis=(1, 3))
    relit = scene.render(np.stack([small, rotate_azimuth(small, 45.0)]))
    assert np.isfinite(relit).all() and not np.allclose(relit[0], relit[1])
