"""Captures on disk (pipeline.captures): real TIFF/PNG/EXR/HDR files and sidecars."""

import json
from datetime import datetime, timezone

import numpy as np
import pytest

from pipeline import captures
from pipeline.errors import ImageFileError
from pipeline.imageio import write_image
from stages.synthetic.captures import BracketCamera, expose_bracket, to_integer

TIMES = (1 / 2000, 1 / 500, 1 / 125)
MERGE_MEDIAN_REL = 0.01  # 16-bit bracket through TIFF files: median relative radiance error


def _write_bracket(folder, stem, radiance, *, bits=16, datetime_attr="2026:06:01 14:00:00",
                   time_utc=None, seed=0, drop=None):
    frames = expose_bracket(radiance, BracketCamera(exposure_times=TIMES, bits=bits), seed=seed)
    suffix = ".tif" if bits == 16 else ".png"
    entries = []
    for k, (frame, t) in enumerate(zip(frames, TIMES)):
        name = f"{stem}_e{k}{suffix}"
        attrs = {"ExposureTime": float(t)}
        if datetime_attr:
            attrs["DateTime"] = datetime_attr
        if k != drop:
            write_image(folder / name, to_integer(frame, bits), attributes=attrs)
        entries.append({"file": name, "exposure_time_s": t, "iso": 100})
    sidecar = folder / f"{stem}.bracket.json"
    sidecar.write_text(json.dumps({"format": "relume-bracket/1", "camera": "sky", "device_id": None,
                                   "time_utc": time_utc, "device_timestamp_s": None,
                                   "frames": entries}))
    return sidecar


@pytest.fixture
def radiance(rng):
    return np.exp(rng.uniform(np.log(20), np.log(1500), (12, 16, 3))).astype(np.float32)


def test_bracket_round_trip_and_local_time(tmp_path, radiance):
    sidecar = _write_bracket(tmp_path, "sky_0001", radiance)
    assert captures.capture_kind(sidecar) == "bracket"
    files = captures.capture_files(sidecar)
    assert files[0] == sidecar and [f.name for f in files[1:]] == [f"sky_0001_e{k}.tif" for k in range(3)]
    loaded = captures.read_capture(sidecar)
    assert loaded.kind == "bracket" and loaded.exposure_times_s == TIMES
    rel = np.abs(loaded.radiance / radiance - 1)
    assert np.median(rel) < MERGE_MEDIAN_REL
    when, source = captures.capture_time(sidecar, timezone="Europe/Zurich")
    assert source == "metadata:DateTime"
    assert when == datetime(2026, 6, 1, 12, 0, tzinfo=timezone.utc)  # CEST = UTC+2
    assert when.tzinfo is not None and when.utcoffset().total_seconds() == 0


def test_sidecar_time_then_filename_pattern(tmp_path, radiance):
    # PNG frames carry no DateTime: the sidecar's time_utc is next.
    sidecar = _write_bracket(tmp_path, "sky_20260601_120000", radiance, bits=8, datetime_attr=None,
                             time_utc="2026-06-01T10:00:00.250+00:00")
    when, source = captures.capture_time(sidecar, timezone="Europe/Zurich",
                                         filename_pattern="sky_%Y%m%d_%H%M%S")
    assert source == "sidecar:time_utc"
    assert when == datetime(2026, 6, 1, 10, 0, 0, 250000, tzinfo=timezone.utc)
    other = tmp_path / "b"
    other.mkdir()
    sidecar = _write_bracket(other, "sky_20260601_120000", radiance, bits=8, datetime_attr=None)
    when, source = captures.capture_time(sidecar, timezone="Europe/Zurich",
                                         filename_pattern="sky_%Y%m%d_%H%M%S")
    assert source == "filename" and when == datetime(2026, 6, 1, 10, 0, tzinfo=timezone.utc)
    with pytest.raises(ImageFileError, match="no timestamp.*never used"):
        captures.capture_time(sidecar, timezone="UTC")


def test_exr_capture_with_utc_offset(tmp_path, radiance):
    path = write_image(tmp_path / "city_1.exr", radiance,
                       attributes={"DateTime": "2026:01:05 09:30:00", "utcOffset": -3600.0})
    loaded = captures.read_capture(path)
    np.testing.assert_array_equal(loaded.radiance, radiance)
    assert loaded.kind == "hdr" and loaded.n_saturated == 0
    when, source = captures.capture_time(path, timezone="America/New_York")  # the file's offset wins
    assert when == datetime(2026, 1, 5, 8, 30, tzinfo=timezone.utc) and "utcOffset" in source


def test_radiance_hdr_with_filename_time_in_a_zone(tmp_path, radiance):
    path = write_image(tmp_path / "city_20260105_093000.hdr", radiance)
    when, source = captures.capture_time(path, timezone="America/New_York",
                                         filename_pattern="city_%Y%m%d_%H%M%S")
    assert source == "filename" and when == datetime(2026, 1, 5, 14, 30, tzinfo=timezone.utc)


def test_find_captures_lists_brackets_by_sidecar_only(tmp_path, radiance):
    sky = tmp_path / "sky" / "2026" / "06"
    sky.mkdir(parents=True)
    _write_bracket(sky, "a", radiance)
    write_image(sky / "lonely_e0.tif", to_integer(np.zeros((4, 4, 3)), 16))  # no sidecar yet
    write_image(tmp_path / "sky" / "b.exr", radiance)
    write_image(tmp_path / "sky" / ".c.exr", radiance)  # a temporary / hidden file
    found = captures.find_captures(tmp_path / "sky")
    assert sorted(p.name for p in found) == ["a.bracket.json", "b.exr"]


def test_missing_exposure_names_the_file(tmp_path, radiance):
    sidecar = _write_bracket(tmp_path, "sky_2", radiance, drop=1)
    with pytest.raises(ImageFileError, match=r"sky_2\.bracket\.json.*exposure 1 \(sky_2_e1\.tif.*missing"):
        captures.read_capture(sidecar)


def test_truncated_frame_names_the_file(tmp_path, radiance):
    sidecar = _write_bracket(tmp_path, "sky_3", radiance)
    frame = tmp_path / "sky_3_e2.tif"
    data = frame.read_bytes()
    frame.write_bytes(data[: len(data) // 3])
    with pytest.raises(ImageFileError, match="sky_3_e2.tif"):
        captures.read_capture(sidecar)


def test_corrupt_sidecar(tmp_path):
    bad = tmp_path / "x.bracket.json"
    bad.write_text("{not json")
    assert captures.capture_files(bad) == [bad]
    with pytest.raises(ImageFileError, match="x.bracket.json.*unreadable"):
        captures.read_capture(bad)
    bad.write_text(json.dumps({"format": "relume-bracket/1", "frames": [{"file": "a.tif"}]}))
    with pytest.raises(ImageFileError, match=r"frames\[0\]\.exposure_time_s"):
        captures.read_sidecar(bad)
    bad.write_text(json.dumps({"format": "other/2", "frames": []}))
    with pytest.raises(ImageFileError, match="format"):
        captures.read_sidecar(bad)


def test_eight_bit_where_hdr_expected(tmp_path):
    png = write_image(tmp_path / "city.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ImageFileError, match="city.png.*must be HDR"):
        captures.read_capture(png)


def test_unparsable_metadata_time(tmp_path, radiance):
    path = write_image(tmp_path / "c.exr", radiance, attributes={"DateTime": "yesterday"})
    with pytest.raises(ImageFileError, match="c.exr.*DateTime='yesterday'"):
        captures.capture_time(path)


def test_nonfinite_pixels_are_counted(tmp_path, radiance):
    radiance = radiance.copy()
    radiance[0, 0, 0] = np.nan
    radiance[1, 1] = np.inf
    path = write_image(tmp_path / "n.exr", radiance, attributes={"DateTime": "2026:01:01 00:00:00"})
    assert captures.read_capture(path).n_nonfinite == 2


def test_response_file(tmp_path):
    curve = np.linspace(0, 1, 16) ** 2
    np.save(tmp_path / "r.npy", curve)
    np.testing.assert_array_equal(captures.load_response(tmp_path / "r.npy"), curve)
    assert captures.load_response("linear") is None
