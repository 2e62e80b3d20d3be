"""Files others open (issue 12 item 5): lat-long EXRs carry OpenEXR's ``envmap`` attribute,
MP4s their BT.709 colour tags and range, read back by independent means."""

import struct

import av
import numpy as np
from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc

from pipeline.imageio import LATLONG_TEXTUREFORMAT, read_image, write_latlong_exr
from pipeline.video import write_mp4

#: OpenEXR's Envmap enum value of a latitude-longitude map (ImfEnvmap.h: ENVMAP_LATLONG).
ENVMAP_LATLONG = 0
#: 8-bit RGB codes after a lossless (crf 0) yuv420p round trip of a flat colour.
MP4_RGB_TOLERANCE = 3
#: A saturated colour whose BT.601 and BT.709 YUV differ by far more than the tolerance.
COLOUR = (200, 60, 30)


def exr_header(path) -> dict[str, tuple[str, bytes]]:
    """The attributes of an OpenEXR file's (single-part) header: name -> (type, raw value)."""
    data = path.read_bytes()
    assert data[:4] == b"\x76\x2f\x31\x01", "not an OpenEXR file"
    attributes, pos = {}, 8
    while data[pos] != 0:
        name_end = data.index(b"\0", pos)
        type_end = data.index(b"\0", name_end + 1)
        (size,) = struct.unpack_from("<i", data, type_end + 1)
        value_at = type_end + 5
        attributes[data[pos:name_end].decode()] = (data[name_end + 1:type_end].decode(),
                                                   data[value_at:value_at + size])
        pos = value_at + size
    return attributes


def test_latlong_exr_carries_the_openexr_envmap_attribute(tmp_path, rng):
    path = write_latlong_exr(tmp_path / "sky.exr", rng.random((4, 8, 3)).astype(np.float32),
                             attributes={"expTime": 0.25})
    kind, value = exr_header(path)["envmap"]
    assert kind == "envmap" and value == bytes([ENVMAP_LATLONG])
    _, info = read_image(path)
    assert info.attributes["textureformat"] == LATLONG_TEXTUREFORMAT
    assert info.attributes["ExposureTime"] == 0.25  # the caller's attributes are kept


def test_mp4_is_tagged_and_encoded_bt709_limited_range(tmp_path):
    frames = [np.tile(np.array(COLOUR, np.uint8), (16, 32, 1))] * 2
    path = write_mp4(tmp_path / "v.mp4", frames, fps=6, crf=0)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        context = stream.codec_context
        assert (context.color_primaries, context.color_trc) == (ColorPrimaries.BT709, ColorTrc.BT709)
        assert (context.colorspace, context.color_range) == (Colorspace.ITU709, ColorRange.MPEG)
        frame = next(container.decode(stream))

    def decoded(matrix):
        rgb = frame.reformat(format="rgb24", src_colorspace=matrix, src_color_range=ColorRange.MPEG)
        return np.abs(rgb.to_ndarray()[8, 16].astype(int) - COLOUR).max()

    assert decoded(Colorspace.ITU709) <= MP4_RGB_TOLERANCE  # the tag names the matrix used
    assert decoded(Colorspace.ITU601) > MP4_RGB_TOLERANCE
