"""The lat-long (equirectangular) convention every stage shares, and operations on such maps.

Convention: pixel angles, directions, solid angles, direction -> pixel. Operations:
:func:`check_latlong`, :func:`rotate_azimuth` (about +y) and :func:`resample_latlong`
(energy-preserving area resampling).

Orientation is OpenEXR's ``LatLongMap`` (see docs/CONVENTIONS.md): width = 2 x height, the
top row is +y (zenith), the bottom row -y, the image centre is +z, and longitude
``atan2(x, z)`` decreases from left to right. Pixel (col, row) has its centre at
``((col + 0.5) / W, (row + 0.5) / H)`` of the image. World frame: +y up.
"""

from __future__ import annotations

import numpy as np

from stages.errors import InputError, check_array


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


def check_latlong(name: str, latlong: np.ndarray) -> np.ndarray:
    """Validate one lat-long map: ``(H, 2H, 3)``, finite; return it as float32.

    Raises
    ------
    InputError
        Naming ``name``, for a wrong shape/aspect ratio or NaN/inf values.
    """
    arr = check_array(name, latlong, ndim=3, last=3)
    check_latlong_shape(name, arr.shape)
    check_array(name, arr, finite=True)
    return np.asarray(arr, dtype=np.float32)

def check_height(height: int) -> int:
    """A map height given as an argument, as int; raises InputError unless a positive integer."""
    if isinstance(height, bool) or not isinstance(height, (int, np.integer)) or height < 1:
        raise InputError(f"height: expected a positive integer map height, got {height!r}")
    return int(height)

def rotate_azimuth(latlong: np.ndarray, degrees: float) -> np.ndarray:
    """Rotate a map about the world's +y axis (right-handed) by ``degrees``.

    Content at longitude phi moves to phi + degrees, i.e. to the left in the image
    (longitude decreases left to right). Fractional shifts interpolate linearly with
    wrap-around, which keeps every row's sum exactly; 360 degrees is the identity.

    Parameters
    ----------
    latlong : (H, 2H, 3) or (N, H, 2H, 3) array.
    degrees : float

    Returns
    -------
    Same shape, float32.
    """
    arr = check_array("latlong", latlong, finite=True)
    if arr.ndim not in (3, 4) or arr.shape[-1] != 3:
        raise InputError(f"latlong: expected (H, 2H, 3) or (N, H, 2H, 3), got shape {arr.shape}")
    _, w = check_latlong_shape("latlong", arr.shape)
    shift = (float(degrees) / 360.0 * w) % w  # new[c] = old[c + shift]
    whole = int(np.floor(shift))
    frac = shift - whole
    a = np.roll(arr, -whole, axis=-2)
    if frac:
        a = (1.0 - frac) * a + frac * np.roll(a, -1, axis=-2)
    return np.asarray(a, dtype=np.float32)

def _overlap_matrix(src_edges: np.ndarray, dst_edges: np.ndarray) -> np.ndarray:
    """(n_dst, n_src) share of each destination cell covered by each source cell.

    Edges are increasing coordinates in a measure (longitude, or sin(elevation));
    rows sum to 1 (each destination value is the measure-weighted mean of sources).
    """
    lo = np.maximum(dst_edges[:-1, None], src_edges[None, :-1])
    hi = np.minimum(dst_edges[1:, None], src_edges[None, 1:])
    overlap = np.clip(hi - lo, 0.0, None)
    return overlap / np.diff(dst_edges)[:, None]

def resample_latlong(latlong: np.ndarray, height: int) -> np.ndarray:
    """Resample a lat-long map (or stack) to height ``height``, preserving energy.

    Area resampling in solid-angle measure: every output pixel holds the solid-angle
    weighted mean radiance of the input over the output pixel's footprint, so the
    power ``sum(L * solid_angle)`` of the map (of every row band, every column band)
    is unchanged, for up- and down-sampling by any factor.

    Parameters
    ----------
    latlong : (H, 2H, 3) or (N, H, 2H, 3) finite array.
    height : int
        Output height h (width 2h).

    Returns
    -------
    (h, 2h, 3) or (N, h, 2h, 3) float32.
    """
    arr = check_array("latlong", latlong, finite=True)
    if arr.ndim not in (3, 4) or arr.shape[-1] != 3:
        raise InputError(f"latlong: expected (H, 2H, 3) or (N, H, 2H, 3), got shape {arr.shape}")
    hin, win = check_latlong_shape("latlong", arr.shape)
    h = check_height(height)
    if h == hin:
        return np.asarray(arr, dtype=np.float32).copy()

    def sin_edges(n):  # top to bottom: increasing in -sin(elevation)
        return -np.sin(np.pi / 2 - np.pi * np.arange(n + 1) / n)

    rows = _overlap_matrix(sin_edges(hin), sin_edges(h))
    cols = _overlap_matrix(np.arange(win + 1) / win, np.arange(2 * h + 1) / (2 * h))
    out = np.einsum("ir,...rcx,jc->...ijx", rows, arr.astype(np.float64), cols, optimize=True)
    return out.astype(np.float32)
