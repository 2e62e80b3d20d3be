"""The path-traced validation scene: envmap conversion for Mitsuba, and the shipped renders."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ImageFileError
from pipeline.validation_scene import TEST_GROUPS, load_validation_scene
from stages.latlong import direction_to_pixel, directions, solid_angles


def _load_tool():
    """tools/ is a script folder, not a package: load the renderer's module by path."""
    path = Path(__file__).resolve().parents[1] / "tools" / "render_validation.py"
    spec = importlib.util.spec_from_file_location("render_validation", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


_tool = _load_tool()
mitsuba_lookup, mitsuba_uv, to_mitsuba_texels = (
    _tool.mitsuba_lookup, _tool.mitsuba_uv, _tool.to_mitsuba_texels)

#: float32 rounding in the bilinear model and in Mitsuba's emitter.
EMITTER_RTOL = 1e-5
#: Power of the converted map against ours: the edge ramps are symmetric in angle,
#: not in solid angle, which leaves a second-order difference.
POWER_RTOL = 1e-3
#: Stated noise against the noise recomputed from the stored float16 halves.
NOISE_RTOL = 0.02
#: No test image noisier than this (relative RMS of the mean over the mask).
NOISE_CEILING = 0.05
#: The halves' mean difference (a bias) within this many standard errors.
BIAS_SIGMAS = 6.0
#: Shipped lights per group.
GROUP_COUNTS = {"train": 120, "heldout_sky": 12, "hdri": 8, "bar_v": 8, "bar_h": 4}


def _random_map(rng, h=8):
    return rng.uniform(0.1, 1.0, (h, 2 * h, 3)).astype(np.float32)


def test_mitsuba_uv_runs_like_our_pixel_coordinates():
    """Mitsuba's (u, v) of every pixel centre's direction is that centre, over W and H."""
    h = 16
    d = directions(h)
    u, v = mitsuba_uv(d)
    col, row = direction_to_pixel(d, h)
    np.testing.assert_allclose(u * 2 * h, col, atol=1e-9)
    np.testing.assert_allclose(v * h, row, atol=1e-9)
    # named directions: north (+z) at the centre, west (+x) a quarter left of it, zenith on top
    u, v = mitsuba_uv(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(u[:2], [0.5, 0.25], atol=1e-12)
    np.testing.assert_allclose(v, [0.5, 0.5, 0.0], atol=1e-12)


def test_texels_equal_the_map_at_pixel_centres(rng):
    latlong = _random_map(rng)
    texels = to_mitsuba_texels(latlong, 4)
    assert texels.shape == (4 * 8 + 1, 4 * 16, 3)
    got = mitsuba_lookup(texels, directions(8))
    np.testing.assert_allclose(got, latlong, rtol=EMITTER_RTOL)


def test_single_bright_pixel_lands_on_its_direction():
    h, r, c = 8, 2, 11
    latlong = np.zeros((h, 2 * h, 3), dtype=np.float32)
    latlong[r, c] = 1.0
    texels = to_mitsuba_texels(latlong, 4)
    got = mitsuba_lookup(texels, directions(h)).mean(-1)
    assert np.unravel_index(np.argmax(got), got.shape) == (r, c)
    assert got[r, c] == pytest.approx(1.0, rel=EMITTER_RTOL)
    assert np.count_nonzero(got) == 1  # neighbours' centres see none of it


def test_converted_map_keeps_the_power(rng):
    """Midpoint quadrature of the bilinear emitter over the sphere against sum(L omega)."""
    h, n = 8, 256
    latlong = _random_map(rng, h)
    theta = np.pi * (np.arange(n) + 0.5) / n
    phi = 2 * np.pi * (np.arange(2 * n) + 0.5) / (2 * n)
    st = np.sin(theta)[:, None]
    d = np.stack([st * np.sin(phi), np.cos(theta)[:, None] * np.ones_like(phi), -st * np.cos(phi)],
                 axis=-1)
    emitted = mitsuba_lookup(to_mitsuba_texels(latlong, 4), d)
    power = (emitted * st[..., None]).sum(axis=(0, 1)) * (np.pi / n) * (np.pi / n)
    expected = (latlong * solid_angles(h)[:, None, None]).sum(axis=(0, 1))
    np.testing.assert_allclose(power, expected, rtol=POWER_RTOL)


def test_conversion_rejects_odd_upsampling(rng):
    with pytest.raises(ValueError, match="even"):
        to_mitsuba_texels(_random_map(rng), 3)


def _emitter(mi, texels):
    return mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(texels)})


def _emitted(mi, emitter, d):
    si = mi.SurfaceInteraction3f()
    out = np.empty(d.shape)
    for i, v in enumerate(d.reshape(-1, 3)):
        si.wi = mi.Vector3f(*(-v))
        out.reshape(-1, 3)[i] = np.asarray(emitter.eval(si))
    return out


@pytest.fixture(scope="module")
def mi():
    import mitsuba  # the validation renderer, in the test extra: these tests never skip

    mitsuba.set_variant("scalar_rgb")
    return mitsuba


def test_mitsuba_emitter_equals_the_map_at_pixel_centres(mi, rng):
    latlong = _random_map(rng)
    got = _emitted(mi, _emitter(mi, to_mitsuba_texels(latlong, 4)), directions(8))
    np.testing.assert_allclose(got, latlong, rtol=EMITTER_RTOL)


def test_mitsuba_emitter_matches_the_numpy_model_everywhere(mi, rng):
    texels = to_mitsuba_texels(_random_map(rng), 4)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)  # Mitsuba takes unit directions
    np.testing.assert_allclose(_emitted(mi, _emitter(mi, texels), d), mitsuba_lookup(texels, d),
                               rtol=EMITTER_RTOL)


def test_mitsuba_sees_a_bright_pixel_where_we_put_it(mi):
    h, r, c = 8, 5, 3
    latlong = np.zeros((h, 2 * h, 3), dtype=np.float32)
    latlong[r, c] = 1.0
    got = _emitted(mi, _emitter(mi, to_mitsuba_texels(latlong, 4)), directions(h)).mean(-1)
    assert np.unravel_index(np.argmax(got), got.shape) == (r, c)
    assert np.count_nonzero(got) == 1


@pytest.fixture(scope="module")
def scene():
    return load_validation_scene()


def test_shipped_scene_shapes_and_values(scene):
    n, m = len(scene.train_names), len(scene.test_names)
    h, w = scene.mask.shape
    mh = scene.train_lights.shape[1]
    assert scene.train_lights.shape == (n, mh, 2 * mh, 3)
    assert scene.train_images.shape == (n, h, w, 3)
    assert scene.test_lights.shape == (m, mh, 2 * mh, 3)
    assert scene.test_images.shape == (m, h, w, 3)
    assert scene.test_halves.shape == (m, 2, h, w, 3)
    assert scene.groups.shape == (n,) and set(scene.groups) == set(range(len(_tool.TRAIN_DAYS)))
    assert len(scene.test_groups) == m and set(scene.test_groups) == set(TEST_GROUPS)
    assert scene.noise.shape == scene.test_sun_share.shape == (m,)
    assert scene.mask.dtype == bool and 0.5 < scene.mask.mean() < 1.0
    for arr in (scene.train_lights, scene.train_images, scene.test_lights, scene.test_halves):
        assert arr.dtype == np.float32
        assert np.isfinite(arr).all() and arr.min() >= 0
    assert (scene.train_images[:, scene.mask].mean(axis=(1, 2)) > 0).all()


def test_shipped_halves_agree_within_their_noise(scene):
    m = scene.mask
    a = scene.test_halves[:, 0][:, m].astype(np.float64)
    b = scene.test_halves[:, 1][:, m].astype(np.float64)
    mean = 0.5 * (a + b)
    noise = np.sqrt(((a - b) ** 2).sum(axis=(1, 2))) / (2 * np.sqrt((mean ** 2).sum(axis=(1, 2))))
    np.testing.assert_allclose(noise, scene.noise, rtol=NOISE_RTOL)
    assert scene.noise.max() < NOISE_CEILING
    # independent halves of one image: their difference has no bias beyond its own scatter
    diff = (a - b).reshape(len(a), -1)
    standard_error = diff.std(axis=1) / np.sqrt(diff.shape[1])
    assert (np.abs(diff.mean(axis=1)) < BIAS_SIGMAS * standard_error).all()
    # and they are not the same samples twice
    assert (noise > 0).all()


def test_missing_folder_names_the_manifest(tmp_path):
    with pytest.raises(ImageFileError, match="manifest.json"):
        load_validation_scene(tmp_path)


def test_shipped_counts_and_one_group_per_training_day(scene):
    got = {g: 0 for g in GROUP_COUNTS}
    for entry in scene.manifest["lights"]:
        got[entry["group"]] += 1
    assert got == GROUP_COUNTS
    train = [e for e in scene.manifest["lights"] if e["group"] == "train"]
    days = sorted({e["day"] for e in train})
    assert days == sorted(f"{y:04d}-{m:02d}-{d:02d}" for y, m, d in (t.date for t in _tool.TRAIN_DAYS))
    for entry, group in zip(train, scene.groups):
        assert days[group] == entry["day"]
    np.testing.assert_array_equal(np.bincount(scene.groups), [20] * len(days))
    # the held-out day lies inside the training days
    y, m, d = _tool.HELDOUT_DAY
    assert days[0] < f"{y:04d}-{m:02d}-{d:02d}" < days[-1]


def test_shipped_seeds_follow_the_render_order(scene):
    """Image i of the render order got seed 2 i: days added later kept the earlier images' seeds."""
    settings = _tool.RenderSettings()
    order = _tool.render_order([e for e in scene.manifest["lights"] if e["group"] == "train"],
                               [e for e in scene.manifest["lights"] if e["group"] != "train"],
                               settings)
    assert [e["seed"] for e in order] == [settings.seed + 2 * i for i in range(len(order))]


def test_training_days_interleave():
    """No two days share a phase, so every day samples the sun's path at its own instants."""
    phases = sorted(day.phase for day in _tool.TRAIN_DAYS)
    assert len(set(phases)) == len(phases) and 0 <= phases[0] and phases[-1] < 1
    assert len({day.seed for day in _tool.TRAIN_DAYS}) == len(phases)


def test_an_image_is_kept_only_for_its_own_light_samples_and_seed(tmp_path, rng):
    from pipeline.imageio import write_image, write_latlong_exr

    latlong = _tool._as_half(_random_map(rng))
    light = _tool.Light("train_x", "train", latlong, None, None, 0.0)
    write_latlong_exr(tmp_path / "lights" / "train_x.exr", latlong, pixel_type="half")
    write_image(tmp_path / "images" / "train_x.exr", np.ones((2, 3, 3), np.float32), pixel_type="half")
    entry = {"name": "train_x", "spp": 128, "seed": 6}
    assert _tool._kept(tmp_path, light, entry, 64, 6)
    assert not _tool._kept(tmp_path, light, entry, 64, 8)
    assert not _tool._kept(tmp_path, light, entry, 256, 6)
    assert not _tool._kept(tmp_path, light, None, 64, 6)
    other = _tool.Light("train_x", "train", _tool._as_half(2 * latlong), None, None, 0.0)
    assert not _tool._kept(tmp_path, other, entry, 64, 6)
