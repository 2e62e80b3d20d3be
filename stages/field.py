"""The reflectance field in memory: per pixel a variable number of kernels (paper §3).

Compressed sparse rows over the city image's pixels in row-major order:
pixel ``p = row * width + col`` owns kernels ``offsets[p]:offsets[p + 1]``.
Each kernel is an axis-aligned rectangle on the lat-long map (integer, half-open
bounds ``(row0, row1, col0, col1)``) with a non-negative RGB weight. Relit value
of a pixel under map L: ``sum_k weights[k] * sum(L[row0:row1, col0:col1])``.
Masked pixels own zero kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.errors import InputError


@dataclass(frozen=True)
class KernelField:
    """Kernels of every pixel of an ``(height, width)`` image over a lat-long map.

    Attributes
    ----------
    height, width : int
        City image size in pixels.
    map_height, map_width : int
        Lat-long map size the rectangles index (map_width = 2 map_height).
    offsets : (height * width + 1,) int64
        CSR row pointer; ``offsets[0] == 0``, non-decreasing.
    rects : (M, 4) int32
        ``(row0, row1, col0, col1)`` per kernel, half-open, inside the map.
    weights : (M, 3) float32
        Non-negative RGB weight per kernel (radiance out per unit radiance in,
        summed over the rectangle's pixels).
    """

    height: int
    width: int
    map_height: int
    map_width: int
    offsets: np.ndarray
    rects: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        n = self.height * self.width
        if self.offsets.shape != (n + 1,) or self.offsets.dtype != np.int64:
            raise InputError(
                f"offsets: expected ({n + 1},) int64, got {self.offsets.shape} {self.offsets.dtype}"
            )
        m = int(self.offsets[-1])
        if self.offsets[0] != 0 or (np.diff(self.offsets) < 0).any():
            raise InputError("offsets: must start at 0 and be non-decreasing")
        if self.rects.shape != (m, 4) or self.rects.dtype != np.int32:
            raise InputError(f"rects: expected ({m}, 4) int32, got {self.rects.shape} {self.rects.dtype}")
        if self.weights.shape != (m, 3) or self.weights.dtype != np.float32:
            raise InputError(
                f"weights: expected ({m}, 3) float32, got {self.weights.shape} {self.weights.dtype}"
            )
        if self.map_width != 2 * self.map_height:
            raise InputError(f"map size {self.map_width}x{self.map_height}: width must be 2 x height")

    @property
    def n_kernels(self) -> int:
        """Total number of stored kernels."""
        return int(self.offsets[-1])

    def kernels_per_pixel(self) -> np.ndarray:
        """(height, width) int64 count of kernels of each pixel."""
        return np.diff(self.offsets).reshape(self.height, self.width)

    def nbytes(self) -> int:
        """Bytes of the arrays (the storage the field needs)."""
        return int(self.offsets.nbytes + self.rects.nbytes + self.weights.nbytes)


def empty_field(height: int, width: int, map_height: int, map_width: int) -> KernelField:
    """A field of ``(height, width)`` pixels that own no kernels (all masked).

    Returns
    -------
    KernelField with ``offsets`` all zero and empty ``rects`` / ``weights``.
    """
    return KernelField(height=height, width=width, map_height=map_height, map_width=map_width,
                       offsets=np.zeros(height * width + 1, dtype=np.int64),
                       rects=np.zeros((0, 4), dtype=np.int32),
                       weights=np.zeros((0, 3), dtype=np.float32))


def _check_window(field: KernelField, r0: int, r1: int, c0: int, c1: int) -> None:
    if not (0 <= r0 < r1 <= field.height and 0 <= c0 < c1 <= field.width):
        raise InputError(
            f"window rows {r0}:{r1}, cols {c0}:{c1}: expected a non-empty window inside the "
            f"{field.height}x{field.width} (rows x cols) field"
        )


def crop_field(field: KernelField, r0: int, r1: int, c0: int, c1: int) -> KernelField:
    """The kernels of the pixels in rows ``r0:r1`` and columns ``c0:c1`` (half-open).

    Parameters
    ----------
    field : KernelField
    r0, r1, c0, c1 : int
        Window of city pixels, ``0 <= r0 < r1 <= height``, ``0 <= c0 < c1 <= width``.

    Returns
    -------
    KernelField of ``(r1 - r0, c1 - c0)`` pixels over the same lat-long map; the
    arrays are copies.
    """
    _check_window(field, r0, r1, c0, c1)
    pix = (np.arange(r0, r1)[:, None] * field.width + np.arange(c0, c1)[None, :]).ravel()
    starts = field.offsets[pix]
    counts = field.offsets[pix + 1] - starts
    offsets = np.zeros(pix.size + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    # source index of output kernel j: starts[pixel of j] + (j - offsets[pixel of j])
    src = np.repeat(starts - offsets[:-1], counts) + np.arange(offsets[-1], dtype=np.int64)
    return KernelField(height=r1 - r0, width=c1 - c0, map_height=field.map_height,
                       map_width=field.map_width, offsets=offsets,
                       rects=field.rects[src], weights=field.weights[src])


def assemble_tiles(height: int, width: int, map_height: int, map_width: int, tiles, *,
                   counts: np.ndarray | None = None) -> KernelField:
    """Join tile fields that cover an image exactly once into one field.

    Parameters
    ----------
    height, width : int
        Size of the whole image in pixels.
    map_height, map_width : int
        Lat-long map size every tile must share.
    tiles : iterable of ``((row0, col0), KernelField)``
        Each tile's top-left pixel in the image and its field; together the tiles
        must cover every pixel once (no gaps, no overlap).
    counts : (height, width) int, optional
        Kernels per pixel of the whole image, when known beforehand: ``tiles`` is
        then consumed once, one tile at a time (e.g. a generator reading files), so
        only one tile is in memory besides the result. Each tile must agree.

    Returns
    -------
    KernelField of ``(height, width)`` pixels.
    """
    if counts is None:
        tiles = list(tiles)
        counts = np.zeros((height, width), dtype=np.int64)
        for (r0, c0), tf in tiles:
            _check_tile(tf, r0, c0, height, width, map_height, map_width)
            counts[r0:r0 + tf.height, c0:c0 + tf.width] = tf.kernels_per_pixel()
    elif np.shape(counts) != (height, width):
        raise InputError(f"counts: expected shape {(height, width)}, got {np.shape(counts)}")
    offsets = np.zeros(height * width + 1, dtype=np.int64)
    np.cumsum(np.asarray(counts, dtype=np.int64).ravel(), out=offsets[1:])
    rects = np.empty((offsets[-1], 4), dtype=np.int32)
    weights = np.empty((offsets[-1], 3), dtype=np.float32)
    covered = np.zeros((height, width), dtype=np.int32)
    for (r0, c0), tf in tiles:
        _check_tile(tf, r0, c0, height, width, map_height, map_width)
        window = (slice(r0, r0 + tf.height), slice(c0, c0 + tf.width))
        if not np.array_equal(tf.kernels_per_pixel(), counts[window]):
            raise InputError(f"tile at ({r0}, {c0}): kernels per pixel differ from counts")
        covered[window] += 1
        # one tile row's kernels are contiguous both in the tile and in the image
        for i in range(tf.height):
            s0, s1 = tf.offsets[i * tf.width], tf.offsets[(i + 1) * tf.width]
            d0 = offsets[(r0 + i) * width + c0]
            rects[d0:d0 + s1 - s0] = tf.rects[s0:s1]
            weights[d0:d0 + s1 - s0] = tf.weights[s0:s1]
    if (covered != 1).any():
        gaps, overlaps = int((covered == 0).sum()), int((covered > 1).sum())
        raise InputError(f"tiles: {gaps} pixels not covered and {overlaps} covered more than once; "
                         "expected every pixel exactly once")
    return KernelField(height=height, width=width, map_height=map_height, map_width=map_width,
                       offsets=offsets, rects=rects, weights=weights)


def _check_tile(tf: KernelField, r0: int, c0: int, height: int, width: int, map_height: int,
                map_width: int) -> None:
    if (tf.map_height, tf.map_width) != (map_height, map_width):
        raise InputError(f"tile at ({r0}, {c0}): map {tf.map_width}x{tf.map_height}, expected "
                         f"{map_width}x{map_height}")
    if not (0 <= r0 and r0 + tf.height <= height and 0 <= c0 and c0 + tf.width <= width):
        raise InputError(f"tile at ({r0}, {c0}) of {tf.height}x{tf.width} pixels lies outside the "
                         f"{height}x{width} image")
