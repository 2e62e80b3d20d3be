"""The synthetic demo site (pipeline.demo_site): files as real cameras write them, with truth."""

import json

import numpy as np
import pytest

from pipeline import captures
from pipeline.demo_site import TRUTH_FILE, read_demo_truth, write_demo_site
from pipeline.errors import ConfigError
from stages.errors import InputError

STAMP_TOL_S = 2e-3  # stamps are stored to the millisecond
TINY = dict(days=0.25, interval_s=1800.0, start_utc="2026-06-20T00:00:00+00:00", sky_size=48,
            sky_map_height=16, city_height=12, city_width=16, drop_fraction=0.15,
            clear_spans_h=((4.0, 6.0),), sky_timezone="Europe/Zurich", city_timezone="UTC")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    return root, write_demo_site(root, seed=5, **TINY)


def test_truth_file_round_trips(site):
    root, truth = site
    assert read_demo_truth(root) == truth
    data = json.loads((root / TRUTH_FILE).read_text())
    assert data["offset_s"] == pytest.approx(truth.city_clock_error_s - truth.sky_clock_error_s)
    assert len(truth.frames) == 12
    assert sum(truth.class_counts.values()) == 12
    assert {"too_dark", "sun_only", "ok"} <= {f.label for f in truth.frames}


def test_each_camera_drops_frames_and_files_exist(site):
    root, truth = site
    sky = [f for f in truth.frames if f.sky_file]
    city = [f for f in truth.frames if f.city_file]
    assert len(sky) == len(city) == 12 - round(0.15 * 12)
    found = captures.find_captures(root / "sky")
    assert sorted(str(p.relative_to(root)) for p in found) == sorted(f.sky_file for f in sky)
    assert all(p.name.endswith(".bracket.json") for p in found)
    assert sorted(p.relative_to(root).as_posix() for p in captures.find_captures(root / "city")) == \
        sorted(f.city_file for f in city)


def test_sidecar_is_written_after_its_frames(site):
    root, truth = site
    sidecar = root / next(f.sky_file for f in truth.frames if f.sky_file)
    files = captures.capture_files(sidecar)
    assert len(files) == 5
    assert all(sidecar.stat().st_mtime_ns >= f.stat().st_mtime_ns for f in files[1:])


def test_stamps_read_back_in_each_cameras_zone(site):
    root, truth = site
    for f in truth.frames:
        if f.sky_file:
            when, source = captures.capture_time(root / f.sky_file, timezone="Europe/Zurich")
            assert source == "metadata:DateTime"
            assert abs(when.timestamp() - f.sky_stamp_s) < STAMP_TOL_S
            assert abs(f.sky_stamp_s - f.true_time_s - truth.sky_clock_error_s) <= truth.jitter_s
        if f.city_file:
            when, _ = captures.capture_time(root / f.city_file, timezone="UTC")
            assert abs(when.timestamp() - f.city_stamp_s) < STAMP_TOL_S
            assert abs(f.city_stamp_s - f.true_time_s - truth.city_clock_error_s) <= truth.jitter_s


def test_captures_load_as_radiance(site):
    root, truth = site
    day = max((f for f in truth.frames if f.sky_file and f.city_file), key=lambda f: f.sun_elevation_deg)
    sky = captures.read_capture(root / day.sky_file)
    assert sky.kind == "bracket" and sky.radiance.shape == (48, 48, 3)
    assert np.isfinite(sky.radiance).all() and sky.radiance.max() > 1.0
    city = captures.read_capture(root / day.city_file)
    assert city.kind == "hdr" and city.radiance.shape == (12, 16, 3) and city.radiance.mean() > 0
    night = next(f for f in truth.frames if f.label == "too_dark" and f.sky_file)
    assert captures.read_capture(root / night.sky_file).radiance.mean() < 0.01 * sky.radiance.mean()


def test_same_seed_same_site(tmp_path, site):
    root, truth = site
    again = write_demo_site(tmp_path, seed=5, **TINY)
    assert again == truth
    name = next(f.sky_file for f in truth.frames if f.sky_file)
    assert (tmp_path / name).read_bytes() == (root / name).read_bytes()


def test_city_brackets(tmp_path):
    truth = write_demo_site(tmp_path, seed=1, **(TINY | dict(days=0.1, city_format="bracket")))
    f = next(f for f in truth.frames if f.city_file)
    assert f.city_file.endswith(".bracket.json")
    assert captures.read_capture(tmp_path / f.city_file).radiance.shape == (12, 16, 3)


def test_bad_options(tmp_path):
    with pytest.raises(ConfigError, match="city_format"):
        write_demo_site(tmp_path, city_format="png")
    with pytest.raises(ConfigError, match="cover_range"):
        write_demo_site(tmp_path, cover_range=(0.5, 0.2))
    with pytest.raises(InputError, match="kind_weights"):
        write_demo_site(tmp_path, days=0.05, scene_kind_weights=(1.0, 0.0, 0.0))


def test_weather_and_scene_options(tmp_path):
    """cover_range maps the weather onto its range (clear spans stay clear); the scene's kind
    weights keep a zero-weight kind to the one block every kind gets (the demo's hard part)."""
    options = TINY | dict(days=0.5, interval_s=3600.0, clear_spans_h=((8.0, 10.0),))
    wide = write_demo_site(tmp_path / "wide", seed=3, **options)
    narrow = write_demo_site(tmp_path / "narrow", seed=3, cover_range=(0.2, 0.6), **options)
    for a, b in zip(wide.frames, narrow.frames):
        hour = (a.true_time_s - wide.frames[0].true_time_s) / 3600.0
        expected = 0.0 if 8.0 <= hour < 10.0 else 0.2 + 0.4 * a.cover
        assert b.cover == pytest.approx(expected, abs=1e-12)
    assert sum(wide.kind_share.values()) == pytest.approx(1.0, abs=1e-3)
    few_hard = write_demo_site(tmp_path / "few", seed=3, scene_blocks=24,
                               scene_kind_weights=(1.0, 1.0, 0.0, 0.0, 1.0), **options)
    from stages.synthetic.transport import make_scene
    scene = make_scene(12, 16, 16, seed=4, n_blocks=24, kind_weights=(1.0, 1.0, 0.0, 0.0, 1.0))
    kinds = np.bincount(scene.kind.ravel(), minlength=5) / scene.kind.size
    assert few_hard.kind_share == {k: pytest.approx(v, abs=1e-4) for k, v in
                                   zip(("diffuse_shadow", "glossy", "mirror", "refraction",
                                        "subsurface"), kinds)}
    hard = few_hard.kind_share["mirror"] + few_hard.kind_share["refraction"]
    assert 0 < hard < wide.kind_share["mirror"] + wide.kind_share["refraction"]


def test_the_truth_rebuilds_the_city_that_made_the_inbox(tmp_path):
    """demo_scene (the report's exact transport of the demo city) renders each city file of the
    inbox again from its true sky; only the files' half-float storage differs."""
    from pipeline.demo_site import demo_scene
    from pipeline.imageio import read_image
    from stages.synthetic.sky import sky_sequence

    options = TINY | dict(days=0.5, interval_s=7200.0, city_noise=0.0, scene_blocks=9,
                          scene_kind_weights=(1.0, 1.0, 0.0, 0.0, 1.0))
    truth = write_demo_site(tmp_path, seed=8, **options)
    scene = demo_scene(read_demo_truth(tmp_path))
    lit = [f for f in truth.frames if f.city_file and f.sun_elevation_deg > 0]
    skies = sky_sequence(np.array([f.true_time_s for f in lit]), truth.latitude_deg,
                         truth.longitude_deg, options["sky_map_height"], seed=truth.seed,
                         cover=np.array([f.cover for f in lit]))
    for f, sky in zip(lit, skies.maps):
        written = read_image(tmp_path / f.city_file)[0]
        assert np.allclose(scene.render(sky), written, rtol=2e-3, atol=1e-6), f.city_file
