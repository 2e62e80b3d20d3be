"""Image I/O through OpenImageIO: round trips, named channels, metadata, bad files."""

import numpy as np
import pytest

from pipeline.errors import ImageFileError
from pipeline.imageio import read_channels, read_image, read_info, write_image, write_latlong_exr


def test_float_exr_round_trip_is_exact_with_metadata(tmp_path, rng):
    hdr = (rng.random((8, 16, 3)) * 1e5).astype(np.float32)
    path = write_latlong_exr(tmp_path / "sky.exr", hdr, attributes={"DateTime": "2026:06:01 12:00:00"})
    back, info = read_image(path)
    np.testing.assert_array_equal(back, hdr)
    assert info.is_float and info.attributes["DateTime"] == "2026:06:01 12:00:00"
    head, size = read_info(path)
    assert size == (8, 16) and head.attributes["DateTime"] == "2026:06:01 12:00:00"


def test_named_channels_come_back_in_the_order_asked(tmp_path, rng):
    # OpenEXR sorts channels by name: V and S would swap places if read by position.
    data = rng.random((4, 8, 5)).astype(np.float32)
    path = write_latlong_exr(tmp_path / "m.exr", data, channels=("R", "G", "B", "V", "S"))
    got, info = read_channels(path, ("R", "G", "B", "V", "S"))
    np.testing.assert_array_equal(got, data)
    with pytest.raises(ImageFileError, match="no channel"):
        read_channels(path, ("R", "G", "B", "F"))


def test_bad_files_name_the_file(tmp_path, rng):
    empty = tmp_path / "empty.exr"
    empty.write_bytes(b"")
    with pytest.raises(ImageFileError, match="empty.exr"):
        read_image(empty)
    good = write_image(tmp_path / "good.exr", rng.random((32, 32, 3)).astype(np.float32))
    cut = tmp_path / "cut.exr"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ImageFileError, match="cut.exr"):
        read_image(cut)
    with pytest.raises(ImageFileError, match="no such file"):
        read_image(tmp_path / "missing.exr")
    assert not list(tmp_path.glob(".*tmp*")), "atomic writes leave no temporaries"


def test_hdr_stack_checks_every_file_against_the_expected_shape(tmp_path):
    from pipeline.imageio import read_hdr_stack

    good = np.ones((4, 8, 3), np.float32)
    write_image(tmp_path / "a.exr", good)
    write_image(tmp_path / "b.exr", np.ones((2, 4, 3), np.float32))
    write_image(tmp_path / "c.exr", np.full((4, 8, 3), np.nan, np.float32))
    stack = read_hdr_stack([tmp_path / "a.exr"] * 2, "lights", latlong=True, shape=good.shape)
    assert stack.shape == (2, 4, 8, 3) and stack.dtype == np.float32
    with pytest.raises(ImageFileError, match=r"lights: 2 bad file\(s\): .*b.exr: 4x2, but expected 8x4; "
                                             r".*c.exr: 32 NaN/inf pixels"):
        read_hdr_stack([tmp_path / f"{n}.exr" for n in "abc"], "lights", shape=good.shape)
