"""Bracket writing (names, metadata, sidecar, atomic completion) and the file-backed source."""

import json
from datetime import datetime, timezone

import numpy as np
import pytest

from pipeline.capture.planning import BracketPlan
from pipeline.capture.sources import FRAME_KEYS, BracketSource, FileSource
from pipeline.capture.writer import BRACKET_FORMAT, write_bracket
from pipeline.errors import DeviceError, ImageFileError
from pipeline.imageio import read_image, write_image
from stages.errors import InputError

WHEN = datetime(2026, 6, 1, 12, 0, 0, 123456, tzinfo=timezone.utc)
PLAN = BracketPlan(exposure_times_s=(0.0005, 0.002, 0.008, 0.032), iso=200, white_balance_k=5500)


def _frames(rng, n=4, shape=(6, 8), dtype=np.uint16):
    out = []
    for i in range(n):
        if dtype == np.uint16:
            pixels = rng.integers(0, 65536, size=(*shape, 3), dtype=np.uint16)
        else:
            pixels = rng.random((*shape, 3), dtype=np.float32)
        out.append((pixels, {"exposure_time_s": PLAN.exposure_times_s[i], "iso": 200,
                             "device_id": "18443010C1", "device_timestamp_s": 12.5 + i * 0.2,
                             "time_utc": WHEN}))
    return out


def test_tiff16_bracket_is_lossless_with_metadata(tmp_path, rng):
    frames = _frames(rng)
    sidecar = write_bracket(tmp_path, "sky", frames)
    assert sidecar == tmp_path / "2026-06-01" / "sky_20260601_120000.bracket.json"
    doc = json.loads(sidecar.read_text())
    assert doc == {"format": BRACKET_FORMAT, "camera": "sky", "device_id": "18443010C1",
                   "time_utc": "2026-06-01T12:00:00.123+00:00", "device_timestamp_s": 12.5,
                   "frames": [{"file": f"sky_20260601_120000_e{i}.tif", "exposure_time_s": t, "iso": 200}
                              for i, t in enumerate(PLAN.exposure_times_s)]}
    for entry, (pixels, meta) in zip(doc["frames"], frames):
        back, info = read_image(sidecar.parent / entry["file"])
        assert info.pixel_type == "uint16"
        np.testing.assert_array_equal(np.round(back * 65535).astype(np.uint16), pixels)
        a = info.attributes
        assert a["DateTime"] == "2026:06:01 12:00:00"
        assert a["ExposureTime"] == pytest.approx(meta["exposure_time_s"], rel=1e-6)
        assert a["Exif:ISOSpeed"] == 200 and a["Exif:BodySerialNumber"] == "18443010C1"
        facts = json.loads(a["ImageDescription"])
        assert facts["device_timestamp_s"] == meta["device_timestamp_s"]
        assert facts["time_utc"] == "2026-06-01T12:00:00.123+00:00"
    assert sorted(p.name for p in sidecar.parent.iterdir()) == sorted(
        [sidecar.name] + [e["file"] for e in doc["frames"]])  # no temporaries left


def test_exr_bracket_keeps_16_bit_values_and_capture_date(tmp_path, rng):
    frames = _frames(rng, n=2)
    sidecar = write_bracket(tmp_path, "city", frames, file_format="exr")
    doc = json.loads(sidecar.read_text())
    back, info = read_image(sidecar.parent / doc["frames"][1]["file"])
    assert info.is_float and doc["frames"][1]["file"].endswith("_e1.exr")
    np.testing.assert_array_equal(np.round(back * 65535).astype(np.uint16), frames[1][0])
    assert info.attributes["DateTime"] == "2026:06:01 12:00:00"
    assert info.attributes["utcOffset"] == 0.0
    assert info.attributes["ExposureTime"] == pytest.approx(0.002, rel=1e-6)


def test_same_second_gets_a_new_stem(tmp_path, rng):
    first = write_bracket(tmp_path, "sky", _frames(rng, n=1))
    second = write_bracket(tmp_path, "sky", _frames(rng, n=1))
    assert first.name == "sky_20260601_120000.bracket.json"
    assert second.name == "sky_20260601_120000_2.bracket.json"
    assert json.loads(second.read_text())["frames"][0]["file"] == "sky_20260601_120000_2_e0.tif"


def test_failed_frame_leaves_no_half_bracket(tmp_path, rng):
    frames = _frames(rng, n=3)
    frames[2] = (np.zeros((6, 8), np.uint16), frames[2][1])  # not (H, W, 3): fails after two frames
    with pytest.raises(InputError, match="e2"):
        write_bracket(tmp_path, "sky", frames)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


def test_failed_sidecar_undoes_the_frames(tmp_path, rng, monkeypatch):
    import pipeline.capture.writer as writer

    def fail(path, *args):
        raise ImageFileError(f"{path}: cannot write bracket sidecar (disk full)")

    monkeypatch.setattr(writer, "_write_sidecar", fail)
    with pytest.raises(ImageFileError, match="sidecar"):
        write_bracket(tmp_path, "sky", _frames(rng, n=2))
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


def test_file_source_replays_in_order_with_file_exposures(tmp_path, rng):
    folder = tmp_path / "replay"
    values = []
    for i in range(3):
        pixels = rng.integers(0, 65536, size=(4, 5, 3), dtype=np.uint16)
        values.append(pixels)
        write_image(folder / f"f{i}.tif", pixels, attributes={"ExposureTime": 0.001 * (i + 1)})
    write_image(folder / ".hidden.tif", values[0])
    src = FileSource(folder, clock=lambda: WHEN)
    assert isinstance(src, BracketSource)
    got = src.frames(BracketPlan((0.1, 0.2), iso=100, white_balance_k=5000))
    got += src.frames(BracketPlan((0.1, 0.2), iso=100, white_balance_k=5000))  # wraps around
    assert [tuple(m) for _, m in got] == [FRAME_KEYS] * 4
    for k, (pixels, meta) in enumerate(got):
        np.testing.assert_array_equal(pixels, values[k % 3])
        assert meta["exposure_time_s"] == pytest.approx(0.001 * (k % 3 + 1), rel=1e-6)
        assert meta["time_utc"] == WHEN and meta["iso"] == 100 and meta["device_id"] == "files:replay"


def test_file_source_uses_planned_exposure_without_metadata(tmp_path):
    write_image(tmp_path / "a.png", np.full((2, 2, 3), 255, np.uint8))
    (pixels, meta), = FileSource(tmp_path).frames(BracketPlan((0.25,), iso=100, white_balance_k=5000))
    assert pixels.dtype == np.uint16 and int(pixels.max()) == 65535
    assert meta["exposure_time_s"] == 0.25


def test_file_source_without_images_is_a_device_error(tmp_path):
    with pytest.raises(DeviceError, match="no image files"):
        FileSource(tmp_path)
    with pytest.raises(DeviceError, match="no such folder"):
        FileSource(tmp_path / "missing")


@pytest.mark.parametrize("file_format", ["tiff16", "exr"])
def test_datetime_is_written_in_the_cameras_zone(tmp_path, rng, file_format):
    """Ingest reads DateTime in the camera's configured zone (docs/FORMATS.md): 12:00 UTC is 14:00 CEST."""
    sidecar = write_bracket(tmp_path, "sky", _frames(rng, n=1), file_format=file_format, zone="Europe/Zurich")
    assert sidecar.name == "sky_20260601_120000.bracket.json"  # names stay UTC
    doc = json.loads(sidecar.read_text())
    assert doc["time_utc"] == "2026-06-01T12:00:00.123+00:00"
    _, info = read_image(sidecar.parent / doc["frames"][0]["file"])
    assert info.attributes["DateTime"] == "2026:06:01 14:00:00"
    if file_format == "exr":
        assert info.attributes["utcOffset"] == -7200.0  # OpenEXR: UTC = local + utcOffset
    else:
        assert info.attributes["Exif:OffsetTime"] == "+02:00"


def test_clear_partials_removes_only_this_cameras_temporaries(tmp_path, rng):
    from pipeline.capture.writer import clear_partials

    kept = write_bracket(tmp_path, "sky", _frames(rng, n=1))
    day = kept.parent
    stale = [day / ".sky_20260601_120200_e0.tmp41.tif", day / "..sky_20260601_120200_e1.tmp41.tmp9.tif",
             day / ".sky_20260601_120200.bracket.tmp41.json"]
    others = [day / ".city_20260601_120200_e0.tmp41.tif", day / ".sky_notes.txt", day / ".sky_a.tmpl"]
    for p in stale + others:
        p.write_bytes(b"x")
    assert clear_partials(tmp_path, "sky") == 3
    assert not any(p.exists() for p in stale) and all(p.exists() for p in others)
    assert kept.exists() and (day / "sky_20260601_120000_e0.tif").exists()
    assert clear_partials(tmp_path / "missing", "sky") == 0
