"""The lat-long (equirectangular) convention every stage shares.

Orientation is OpenEXR's ``LatLongMap`` (see DESIGN.md): width = 2 x height, the
top row is +y (zenith), the bottom row -y, the image centre is +z, and longitude
``atan2(x, z)`` decreases from left to right. Pixel (col, row) has its centre at
``((col + 0.5) / W, (row + 0.5) / H)`` of the image. World frame: +y up.
"""

from __future__ import annotations

import numpy as np

from stages.errors import InputError


def check_latlong_shape(name: str, shape: tuple[int, ...]) -> tuple[int, int]:
    """Return ``(H, W)`` of a lat-long map shape, raising if W != 2 H.

    Parameters
    ----------
    name : str
        Argument name for the message.
    shape : tuple of int
        ``(H, W)`` or ``(H, W, C)`` or ``(N, H, W, C)``; the lat-long axes are
        taken as the last two spatial axes (``shape[-3:-1]`` when the last axis is 3).
    """
    if len(shape) >= 3 and shape[-1] == 3:
        h, w = shape[-3], shape[-2]
    elif len(shape) >= 2:
        h, w = shape[-2], shape[-1]
    else:
        raise InputError(f"{name}: expected a lat-long map, got shape {shape}")
    if w != 2 * h or h < 1:
        raise InputError(
            f"{name}: lat-long maps must be twice as wide as high, got {w}x{h} (shape {shape})"
        )
    return h, w


def pixel_angles(height: int) -> tuple[np.ndarray, np.ndarray]:
    """Elevation of each row and longitude of each column, at pixel centres.

    Returns
    -------
    elevation : (H,) float64, radians, +pi/2 at the zenith (top row).
    longitude : (W,) float64, radians, +pi at the left edge, decreasing to -pi.
    """
    width = 2 * height
    elevation = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    longitude = np.pi - 2 * np.pi * (np.arange(width) + 0.5) / width
    return elevation, longitude


def directions(height: int) -> np.ndarray:
    """Unit direction of every pixel centre of an ``(height, 2 height)`` map.

    Returns
    -------
    (H, W, 3) float64 unit vectors (x, y, z) in the world frame (+y up).
    """
    elevation, longitude = pixel_angles(height)
    ce = np.cos(elevation)[:, None]
    x = ce * np.sin(longitude)[None, :]
    y = np.broadcast_to(np.sin(elevation)[:, None], x.shape)
    z = ce * np.cos(longitude)[None, :]
    return np.stack([x, y, z], axis=-1)


def direction_to_pixel(d: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous image coordinates of directions (inverse of :func:`directions`).

    Parameters
    ----------
    d : (..., 3) array of directions (need not be unit length).
    height : int, map height H (width 2H).

    Returns
    -------
    col, row : (...) float64, in pixels, such that pixel centres sit at ``k + 0.5``;
        col in [0, 2H), row in [0, H].
    """
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    n = np.where(n == 0, 1.0, n)
    x, y, z = d[..., 0] / n, d[..., 1] / n, d[..., 2] / n
    longitude = np.arctan2(x, z)
    elevation = np.arcsin(np.clip(y, -1.0, 1.0))
    width = 2 * height
    col = np.mod((np.pi - longitude) / (2 * np.pi) * width, width)
    row = (np.pi / 2 - elevation) / np.pi * height
    return col, row


def solid_angles(height: int) -> np.ndarray:
    """Solid angle of each row's pixels, in steradians.

    Returns
    -------
    (H,) float64; every pixel of row r covers ``solid_angles(H)[r]`` sr, and the
    whole map sums to 4 pi.
    """
    edges = np.pi / 2 - np.pi * np.arange(height + 1) / height
    return (2 * np.pi / (2 * height)) * (np.sin(edges[:-1]) - np.sin(edges[1:]))
