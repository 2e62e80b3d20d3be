"""The OAK source: device discovery with the real depthai library (no device here), RAW10 unpacking
and demosaicing on the host."""

import numpy as np
import pytest

from pipeline.capture.oak import OakSource, demosaic, find_device, list_devices, unpack_raw10
from pipeline.capture.settings import CaptureSettings
from pipeline.errors import DeviceError
from stages.errors import InputError

NO_DEVICE = "no OAK device found; connected devices: none"


@pytest.fixture(scope="module")
def no_device():
    """These tests describe a machine without a camera; on one with a camera they do not apply."""
    if list_devices():
        pytest.skip("an OAK device is attached")


def test_discovery_finds_no_device(no_device):
    with pytest.raises(DeviceError, match=NO_DEVICE):
        find_device(None)


def test_wanted_id_not_found_names_it(no_device):
    wanted = r"no OAK device with id '1844301011' found.*connected devices: none"
    with pytest.raises(DeviceError, match=wanted):
        find_device("1844301011")


def test_opening_the_source_fails_cleanly(no_device):
    with pytest.raises(DeviceError, match=NO_DEVICE):
        OakSource(CaptureSettings())


def _pack_raw10_slow(values, stride):
    """MIPI RAW10, pixel by pixel: 4 high bytes then one byte of 2-bit remainders (pixel 0 lowest)."""
    h, w = values.shape
    out = np.zeros((h, stride), np.uint8)
    for r in range(h):
        for g in range((w + 3) // 4):
            low = 0
            for k in range(4):
                c = 4 * g + k
                v = int(values[r, c]) if c < w else 0
                out[r, 5 * g + k] = v >> 2
                low |= (v & 3) << (2 * k)
            out[r, 5 * g + 4] = low
    return out.ravel()


@pytest.mark.parametrize("w, h, pad", [(8, 3, 0), (10, 2, 3), (4, 1, 11)])
def test_unpack_raw10_inverts_the_packing(rng, w, h, pad):
    values = rng.integers(0, 1024, size=(h, w), dtype=np.uint16)
    stride = (w + 3) // 4 * 5 + pad
    got = unpack_raw10(_pack_raw10_slow(values, stride), w, h, stride)
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, values)


def test_unpack_raw10_rejects_short_buffers():
    with pytest.raises(InputError, match="cannot hold"):
        unpack_raw10(np.zeros(9, np.uint8), 8, 1, 10)


@pytest.mark.parametrize("pattern, offsets", [("RGGB", (0, 0)), ("BGGR", (1, 1)), ("GRBG", (0, 1)),
                                              ("GBRG", (1, 0))])
def test_demosaic_puts_red_where_the_pattern_says(pattern, offsets):
    """A scene lit only in red, mosaicked with ``pattern``, comes back red (independent of OpenCV's names)."""
    mosaic = np.zeros((8, 8), np.uint16)
    mosaic[offsets[0]::2, offsets[1]::2] = 1023  # the red sites
    rgb = demosaic(mosaic, pattern)
    centre = rgb[2:6, 2:6].reshape(-1, 3)
    assert centre[:, 0].min() == 65535 and centre[:, 1:].max() == 0


def test_demosaic_black_level_and_scale():
    mosaic = np.full((4, 4), 64, np.uint16)
    mosaic[1, 1] = 1023
    rgb = demosaic(mosaic, "RGGB", black_level=64)
    assert rgb.dtype == np.uint16 and rgb.min() == 0 and rgb.max() == 65535
