"""relume calibrate and the site calibration in the stage graph (issue 11 item 1)."""

import os
import time

import numpy as np
import yaml

from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.imageio import read_image, write_image
from stages.synthetic.probe import _smooth_noise, probe_site_frames, rooftop_geometry

CIRCLE_TOL_PX = 0.5
SIZE = 128
N_SKY = 10
BUMPED = (4, 5)
OLD = time.time() - 3600


def _site(tmp_path, *, sphere=True):
    g = rooftop_geometry(SIZE)
    frames = probe_site_frames(g, SIZE, N_SKY, kind="mixed", seed=7, supersample=2, map_height=32)
    for i in BUMPED:  # the camera was bumped for two frames, then put back
        frames[i] = np.roll(frames[i], 3, axis=1)
    if not sphere:  # textures without a sphere
        rng = np.random.default_rng(1)
        frames = [np.repeat((0.2 + _smooth_noise(SIZE, rng, 7))[..., None], 3, 2).astype(np.float32)
                  for _ in frames]
    sky = tmp_path / "inbox" / "sky"
    sky.mkdir(parents=True)
    (tmp_path / "inbox" / "city").mkdir()
    for i, frame in enumerate(frames):
        path = write_image(sky / f"sky{i}.exr", frame, attributes={"DateTime": f"2026:06:01 1{i}:00:00"})
        os.utime(path, (OLD, OLD))
    config = {"site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
              "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
              "probe": {"camera": "perspective", "fov_deg": 16.0, "heading_deg": 20.0, "tilt_deg": -5.0,
                        "latlong_height": 32},
              "classify": {"check_sun": False}, "ingest": {"settle": "0s"}}
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(config))
    return path, g


def test_calibrate_prints_stores_and_draws_the_sites_circle(tmp_path, capsys):
    config, g = _site(tmp_path)
    assert main(["calibrate", str(config), "--yaml", "--no-progress"]) == 0
    out = capsys.readouterr().out
    block = yaml.safe_load(out[out.index("probe:"):])
    found = block["probe"]["sphere"]
    assert abs(found["centre_x"] - g.centre_x) < CIRCLE_TOL_PX, out
    assert abs(found["centre_y"] - g.centre_y) < CIRCLE_TOL_PX
    assert abs(found["radius"] - g.radius) < CIRCLE_TOL_PX
    assert "confidence" in out and f"found from {N_SKY} of {N_SKY} sky frame(s)" in out
    overlay, _ = read_image(tmp_path / "work" / "calibration" / "overlay.png")
    assert overlay.shape == (SIZE, 3 * SIZE, 3)
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        cal = cat.latest_calibration()
        assert len(cal.frames) == N_SKY and (cal.image_width, cal.image_height) == (SIZE, SIZE)
    # The stage graph uses the stored circle; the bumped frame is broken, with its shift.
    assert main(["run", str(config), "--to", "classify", "--no-progress"]) == 0
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        classes = {os.path.basename(cat.capture(k).path): v for k, v in cat.classifications().items()}
        unwrap = cat.stage_records("unwrap")
        assert {r.values["radius"] for r in unwrap.values()} == {cal.radius}
    bumped = {f"sky{i}.exr" for i in BUMPED}
    for name in bumped:  # a move that persists over neighbouring frames, without resizing
        label, reason, measures = classes[name]
        assert label == "broken" and "px from the site calibration" in reason, reason
        assert "persists in a neighbouring frame" in reason and measures["rim_shift_persists"] == 1.0
        assert abs(measures["rim_shift_px"] - 3.0) < 0.3
    assert all(v[0] != "broken" for k, v in classes.items() if k not in bumped), classes
    capsys.readouterr()
    assert main(["status", str(config)]) == 0  # each label's reason, by rule, with an example
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith(f"  broken {len(BUMPED)}: e.g. "))
    assert "camera bumped" in line and "inbox/sky/sky" in line, out


def test_a_doubtful_circle_stops_the_unwrap(tmp_path, capsys):
    config, _ = _site(tmp_path, sphere=False)
    assert main(["run", str(config), "--to", "unwrap", "--no-progress"]) == 0
    assert main(["status", str(config)]) == 0
    out = capsys.readouterr().out
    assert out.count("probe calibration from") == N_SKY and "inbox/sky/sky" in out, out
    assert "no sphere found" in out or "< probe.detect.min_confidence" in out
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        assert not [r for r in cat.stage_records("unwrap").values() if r.status == "done"]
    assert main(["calibrate", str(config), "--no-progress"]) == 1  # shown, and refused


def test_a_calibration_without_glints_is_redone_as_the_site_grows():
    """Overcast first days: the rim's circle stands; once twice the frames are in (up to
    probe.detect.max_glint_frames), the glints are searched again. A glint calibration stays."""
    from pipeline.catalog import CalibrationRecord
    from pipeline.runners.unwrap import _grown
    from stages.unwrap_detect import DetectParams

    params = DetectParams(max_frames=64, max_glint_frames=400)

    def stored(method, searched):
        return CalibrationRecord(1, 0.0, 8, 8, 4.0, 4.0, 3.0, 0.9, frames=[f"k{i}" for i in range(64)],
                                 input_hash="", params_hash="",
                                 details={"method": method, "glint_frames": searched})

    assert not _grown(stored("rim", 100), 199, params) and _grown(stored("rim", 100), 200, params)
    assert not _grown(stored("glints", 100), 1000, params)  # the glints were enough
    assert not _grown(stored("rim", 400), 5000, params)     # searched as many as allowed
    assert not _grown(stored("rim", 100), 1000, DetectParams(glints=False))
