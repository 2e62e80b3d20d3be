"""Stage artefacts (pipeline.artefacts): real EXR files round-trip through OpenImageIO by
channel name, masks keep one polarity, and a file of another layout is refused, not misread."""

import datetime as dt

import numpy as np
import pytest

from pipeline.artefacts import (FORMAT, HdrFrame, RenderedSequence, SkyMap, read_hdr_frame,
                                read_rendered_frames, read_rendered_sequence, read_sky_map,
                                utc_time, write_hdr_frame, write_rendered_sequence, write_sky_map)
from pipeline.errors import ImageFileError
from pipeline.imageio import (LATLONG_TEXTUREFORMAT, read_image, write_exr_sequence, write_image,
                              write_latlong_exr)
from stages.errors import InputError

WHEN = dt.datetime(2024, 6, 1, 12, 30, 5, tzinfo=dt.UTC)


def _radiance(rng, h, w):
    return (rng.random((h, w, 3)) * 1e4).astype(np.float32)  # HDR values: float, not half


def test_an_hdr_frame_round_trips_by_channel_name(tmp_path, rng):
    saturated = np.zeros((6, 8), bool)
    saturated[1, 2] = saturated[4, 7] = True
    frame = HdrFrame(radiance=_radiance(rng, 6, 8), saturated=saturated, time=WHEN, camera="city")
    path = write_hdr_frame(tmp_path / "f.exr", frame)
    pixels, info = read_image(path, rgb=False)
    assert set(info.channel_names) == {"R", "G", "B", "saturated"} and info.pixel_type == "float"
    assert info.attributes["relume:artefact"] == "HdrFrame" and info.attributes["relume:format"] == FORMAT
    assert info.attributes["DateTime"] == "2024:06:01 12:30:05"  # OpenEXR capDate
    back = read_hdr_frame(path)
    np.testing.assert_array_equal(back.radiance, frame.radiance)
    np.testing.assert_array_equal(back.saturated, saturated)  # True = clipped, on disk as 1.0
    assert back.saturated.dtype == bool and back.time == WHEN and back.camera == "city"
    assert pixels[..., info.channel_names.index("saturated")].sum() == 2


def test_a_sky_map_round_trips_with_its_masks_in_one_polarity(tmp_path, rng):
    valid = rng.random((8, 16)) > 0.3
    saturated = np.zeros((8, 16), bool)
    saturated[2, 5] = True
    sky = SkyMap(radiance=_radiance(rng, 8, 16), valid=valid, saturated=saturated, time=None)
    path = write_sky_map(tmp_path / "s.exr", sky)
    pixels, info = read_image(path, rgb=False)
    assert set(info.channel_names) == {"R", "G", "B", "valid", "saturated"}
    assert info.attributes["textureformat"] == LATLONG_TEXTUREFORMAT  # OpenEXR envmap latlong
    assert "DateTime" not in info.attributes  # no time: not the time of writing either
    np.testing.assert_array_equal(pixels[..., info.channel_names.index("valid")], valid)
    back = read_sky_map(path)
    np.testing.assert_array_equal(back.radiance, sky.radiance)
    np.testing.assert_array_equal(back.valid, valid)
    np.testing.assert_array_equal(back.saturated, saturated)
    assert back.time is None


def test_the_bytes_of_a_rewritten_artefact_do_not_change(tmp_path, rng):
    """The catalog's output hashes decide redo downstream: same pixels, same file."""
    sky = SkyMap(radiance=_radiance(rng, 4, 8), valid=np.ones((4, 8), bool),
                 saturated=np.zeros((4, 8), bool), time=utc_time(1.7e9 + 0.75))
    a, b = write_sky_map(tmp_path / "a.exr", sky), write_sky_map(tmp_path / "b.exr", sky)
    assert a.read_bytes() == b.read_bytes()
    assert read_sky_map(a).time == dt.datetime.fromtimestamp(1.7e9, dt.UTC)


def test_a_file_of_another_layout_is_refused_not_misread(tmp_path, rng):
    """Format 1 (an older relume's ``R, G, B, F, S`` fill map) has the same channel count."""
    old = write_latlong_exr(tmp_path / "old.exr", np.zeros((4, 8, 5), np.float32),
                            channels=("R", "G", "B", "F", "S"))
    with pytest.raises(ImageFileError, match=r"old\.exr: no channel\(s\) valid, saturated"):
        read_sky_map(old)
    renamed = write_latlong_exr(tmp_path / "renamed.exr", np.zeros((4, 8, 5), np.float32),
                                channels=("R", "G", "B", "valid", "saturated"))
    with pytest.raises(ImageFileError, match=r"renamed\.exr: expected a relume SkyMap of format "
                                             rf"{FORMAT}, the file has no relume:artefact or "
                                             r"relume:format attribute"):
        read_sky_map(renamed)
    frame = write_hdr_frame(tmp_path / "frame.exr", HdrFrame(
        radiance=_radiance(rng, 4, 8), saturated=np.zeros((4, 8), bool), time=None, camera="sky"))
    write_image(tmp_path / "frame5.exr", np.zeros((4, 8, 5), np.float32),
                channels=("R", "G", "B", "valid", "saturated"),
                attributes={"relume:artefact": "HdrFrame", "relume:format": FORMAT})
    with pytest.raises(ImageFileError, match=f"expected a relume SkyMap .* is a HdrFrame of format "
                                             f"{FORMAT}"):
        read_sky_map(tmp_path / "frame5.exr")
    with pytest.raises(ImageFileError, match="no channel"):
        read_sky_map(frame)


def test_artefacts_check_their_arrays():
    with pytest.raises(InputError, match=r"HdrFrame\.radiance: expected \(H, W, 3\) float32, got float64"):
        HdrFrame(radiance=np.zeros((2, 3, 3)), saturated=np.zeros((2, 3), bool), time=None, camera="sky")
    with pytest.raises(InputError, match=r"SkyMap\.valid: expected a bool mask of shape \(2, 4\), "
                                          "got float32"):
        SkyMap(radiance=np.zeros((2, 4, 3), np.float32), valid=np.ones((2, 4), np.float32),
               saturated=np.zeros((2, 4), bool), time=None)
    with pytest.raises(InputError, match="time: expected a UTC datetime"):
        SkyMap(radiance=np.zeros((2, 4, 3), np.float32), valid=np.ones((2, 4), bool),
               saturated=np.zeros((2, 4), bool), time=dt.datetime(2024, 6, 1))


def test_a_rendered_sequence_round_trips_with_its_frames(tmp_path, rng):
    frames = [_radiance(rng, 3, 5) for _ in range(3)]
    paths = write_exr_sequence(tmp_path, frames, stem="heldout")
    seq = RenderedSequence(name="heldout", kind="heldout", field="/w/field.relume",
                           frames=tuple(p.name for p in paths), digests=("a", "b", "c"),
                           pairs=(("sky-1", "city-1"), ("sky-2", "city-2"), ("sky-3", "city-3")))
    manifest = write_rendered_sequence(tmp_path / "frames.json", seq)
    back = read_rendered_sequence(manifest)
    assert back == seq
    np.testing.assert_array_equal(read_rendered_frames(manifest, back, range(3)), np.stack(frames))
    np.testing.assert_array_equal(read_rendered_frames(manifest, back, [2, 0]),
                                  np.stack([frames[2], frames[0]]))
    bars = RenderedSequence(name="bars", kind="bars", field="f", frames=seq.frames, digests=seq.digests)
    assert read_rendered_sequence(write_rendered_sequence(tmp_path / "bars.json", bars)).pairs is None
