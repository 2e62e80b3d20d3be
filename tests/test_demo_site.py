"""The synthetic demo site (pipeline.demo_site): files as real cameras write them, with truth."""

import json

import numpy as np
import pytest

from pipeline import captures
from pipeline.demo_site import TRUTH_FILE, read_demo_truth, write_demo_site
from pipeline.errors import ConfigError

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
