"""What ``relume capture`` writes is read back by the inbox reader (pipeline.captures): found as one
bracket, timestamped from the frames' metadata, merged to the scene's radiance."""

import json
from datetime import datetime, timezone

import numpy as np
import yaml

from pipeline import captures
from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.config import load_config
from pipeline.imageio import write_image

EXPOSURES = (0.0005, 0.002, 0.008, 0.032)  # the default bracket: 4 frames, ratio 4
RADIANCE_RTOL = 0.01  # 16-bit quantisation of values >= 1 % of full scale, merged over 4 frames
SUBSECOND_TOL_S = 0.001  # metadata keeps milliseconds


def _site(tmp_path, camera_tz="UTC", file_format="tiff16"):
    doc = {"site": {"name": "roof", "latitude_deg": 42.36, "longitude_deg": -71.09},
           "paths": {"inbox": "inbox", "work": "work"},
           "cameras": {"sky": {"timezone": camera_tz, "capture": {"format": file_format}}, "city": {}},
           "probe": {"fov_deg": 40}, "ingest": {"settle": "0s"}}
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _replay(folder, rng):
    """A linear camera looking at radiance L (full scale per second), one file per exposure."""
    radiance = rng.uniform(1.0, 400.0, size=(12, 16, 3))
    for i, t in enumerate(EXPOSURES):
        values = np.round(np.clip(radiance * t, 0.0, 1.0) * 65535).astype(np.uint16)
        write_image(folder / f"f{i}.tif", values, attributes={"ExposureTime": t})
    return radiance


def _capture(tmp_path, rng, **site):
    truth = _replay(tmp_path / "replay", rng)
    cfg = _site(tmp_path, **site)
    before = datetime.now(timezone.utc)
    assert main(["capture", str(cfg), "--camera", "sky", "--once", "--source", "files",
                 "--files", str(tmp_path / "replay")]) == 0
    return load_config(cfg), truth, before


def test_written_bracket_is_found_timed_and_merged(tmp_path, rng):
    config, truth, before = _capture(tmp_path, rng)
    inbox = config.camera_folder("sky")
    (sidecar,) = captures.find_captures(inbox)  # frames are part of the bracket, not captures
    assert captures.capture_kind(sidecar) == "bracket"
    when, source = captures.capture_time(sidecar, timezone="UTC")
    assert source.startswith("metadata:")
    side_time = captures.read_sidecar(sidecar).time_utc
    assert abs((when - side_time).total_seconds()) <= SUBSECOND_TOL_S
    assert before.replace(microsecond=0) <= when <= datetime.now(timezone.utc)
    loaded = captures.read_capture(sidecar)
    np.testing.assert_allclose(loaded.exposure_times_s, EXPOSURES, rtol=1e-6)  # TIFF keeps float32
    ok = ~loaded.saturated
    assert ok.all()
    np.testing.assert_allclose(loaded.radiance, truth, rtol=RADIANCE_RTOL)


def test_camera_time_zone_round_trips(tmp_path, rng):
    """DateTime is written in the camera's zone and read back in it: the same instant."""
    config, _, _ = _capture(tmp_path, rng, camera_tz="America/New_York")
    (sidecar,) = captures.find_captures(config.camera_folder("sky"))
    when, _ = captures.capture_time(sidecar, timezone="America/New_York")
    assert abs((when - captures.read_sidecar(sidecar).time_utc).total_seconds()) <= SUBSECOND_TOL_S


def test_exr_frames_are_not_single_captures(tmp_path, rng):
    config, truth, _ = _capture(tmp_path, rng, file_format="exr")
    found = captures.find_captures(config.camera_folder("sky"))
    assert [p.name.endswith(".bracket.json") for p in found] == [True]
    doc = json.loads(found[0].read_text())
    assert all(f["file"].endswith(".exr") for f in doc["frames"])
    np.testing.assert_allclose(captures.read_capture(found[0]).radiance, truth, rtol=RADIANCE_RTOL)


def test_relume_ingest_catalogs_and_merges_the_bracket(tmp_path, rng):
    """The issue's check: ``relume ingest`` takes the capture into the catalog with its metadata time
    and merges it to HDR (later stages need a sphere in the image; not this test's business)."""
    config, _, _ = _capture(tmp_path, rng)
    assert main(["ingest", str(tmp_path / "site.yaml"), "--no-progress"]) == 0
    with Catalog.open(config.paths.work / "catalog.sqlite") as catalog:
        (rec,) = catalog.captures("sky")
        assert rec.kind == "bracket" and rec.path.endswith(".bracket.json")
        assert rec.time_source.startswith("metadata:")
        side_time = captures.read_sidecar(rec.path).time_utc.timestamp()
        assert abs(rec.timestamp_utc - side_time) <= SUBSECOND_TOL_S
        assert catalog.stage_record("hdr", rec.key).status == "done"
