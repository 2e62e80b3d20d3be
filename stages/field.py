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
