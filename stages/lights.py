"""Illuminations for relighting: sliding bars, small lights, azimuth sweeps and blends (paper §7).

Every map is a lat-long map in the convention of :mod:`stages.latlong` (width = 2 x
height, top row = zenith, longitude decreasing left to right), ``float32`` linear
radiance, shape ``(H, 2H, 3)``; sequences are ``(F, H, 2H, 3)``.

The paper's synthetic test (Figures 6 and 9) is a vertical white bar, 100 pixels wide
on a 1024-wide map, sliding left to right across the domain: :func:`paper_bar_sweep`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import (check_height, check_latlong, direction_to_pixel, pixel_angles, rotate_azimuth,
                            solid_angles)

#: The paper's bar: 100 pixels of a 1024-pixel-wide map (Figures 6 and 9).
PAPER_BAR_FRACTION = 100 / 1024
#: Supersampling per axis used to anti-alias the edge of a small disc light.
_DISC_SUPERSAMPLING = 4


def _box_profile(n: int, start: float, width: float, soft: float) -> np.ndarray:
    """Pixel-integrated profile of a bar ``[start, start + width)`` along an axis of n pixels.

    The bar is a box convolved with a unit-area box of width ``soft`` (a linear ramp
    on each edge), integrated exactly over each pixel: value = covered fraction.
    """
    edges = np.arange(n + 1, dtype=np.float64)
    if soft <= 0:
        cum = np.clip(edges - start, 0.0, width)
    else:
        def q(t):
            return 0.5 * np.maximum(t, 0.0) ** 2

        x = edges - start
        cum = (q(x + soft / 2) - q(x - soft / 2) - q(x - width + soft / 2)
               + q(x - width - soft / 2)) / soft
    return np.diff(cum)


def bar_starts(extent: int, width_px: float, positions: int) -> np.ndarray:
    """Leading edges of ``positions`` bars sliding from one end of an axis to the other.

    The first bar starts at 0 and the last ends at ``extent``; with
    ``width_px = extent / positions`` consecutive bars tile the axis exactly.

    Returns
    -------
    (positions,) float64, in pixels.
    """
    if positions == 1:
        return np.array([(extent - width_px) / 2.0])
    return np.arange(positions, dtype=np.float64) * (extent - width_px) / (positions - 1)


def sliding_bars(height: int, *, orientation: str = "vertical", width_px: float | None = None,
                 width_deg: float | None = None, positions: int = 64, value: float = 1.0,
                 soft_edge_px: float = 0.0,
                 frames: Sequence[int] | slice | None = None) -> np.ndarray:
    """A bar of light sliding across the lat-long domain (the paper's Figures 6 and 9).

    Parameters
    ----------
    height : int
        Map height H (width 2H).
    orientation : {"vertical", "horizontal"}
        "vertical": a band of longitudes over all elevations, sliding left to right;
        "horizontal": a band of elevations over all longitudes, sliding top to bottom.
    width_px, width_deg : float, optional
        Bar width in map pixels or in degrees (longitude for vertical bars, elevation
        for horizontal ones); at most one. Default: the paper's 100/1024 of a full turn
        (35.2 degrees). Fractional widths are anti-aliased.
    positions : int
        Number of bar positions; the first bar touches the left (top) edge, the last
        the right (bottom) edge.
    value : float
        Radiance inside the bar (outside: 0).
    soft_edge_px : float
        Width of a linear ramp on each edge, in pixels (0 = hard edge). The ramp keeps
        the bar's energy (box convolved with a unit-area box).
    frames : sequence of int or slice, optional
        Generate only these positions (e.g. one render batch at a time).

    Returns
    -------
    (F, H, 2H, 3) float32, F = ``positions`` (or the selected frames).
    """
    h = check_height(height)
    w = 2 * h
    if orientation not in ("vertical", "horizontal"):
        raise InputError(f"orientation: expected 'vertical' or 'horizontal', got {orientation!r}")
    extent = w if orientation == "vertical" else h
    if width_px is not None and width_deg is not None:
        raise InputError("sliding_bars: give width_px or width_deg, not both")
    if width_deg is not None:
        width_px = float(width_deg) * (w / 360.0 if orientation == "vertical" else h / 180.0)
    elif width_px is None:
        width_px = PAPER_BAR_FRACTION * w if orientation == "vertical" else PAPER_BAR_FRACTION * 2 * h
    width_px = float(width_px)
    if not 0 < width_px <= extent:
        raise InputError(f"bar width: expected 0 < width <= {extent} px, got {width_px:g} px")
    if isinstance(positions, bool) or int(positions) != positions or positions < 1:
        raise InputError(f"positions: expected a positive integer, got {positions!r}")
    if not np.isfinite(value) or not np.isfinite(soft_edge_px) or soft_edge_px < 0:
        raise InputError(f"value/soft_edge_px: expected finite values, soft_edge_px >= 0, "
                         f"got {value!r}, {soft_edge_px!r}")
    starts = bar_starts(extent, width_px, int(positions))
    if frames is not None:
        try:
            starts = starts[frames]
        except IndexError as exc:
            raise InputError(f"frames: {frames!r} outside 0..{positions - 1}") from exc
        starts = np.atleast_1d(starts)
    out = np.zeros((len(starts), h, w, 3), dtype=np.float32)
    for i, start in enumerate(starts):
        profile = (value * _box_profile(extent, start, width_px, soft_edge_px)).astype(np.float32)
        if orientation == "vertical":
            out[i] = profile[None, :, None]
        else:
            out[i] = profile[:, None, None]
    return out


def paper_bar_sweep(height: int, *, positions: int = 64,
                    frames: Sequence[int] | slice | None = None) -> np.ndarray:
    """The paper's test: a vertical white bar 100 px wide on a 1024-wide map, sliding across.

    The width scales with the map (100/1024 of the width, i.e. 35.2 degrees).

    Returns
    -------
    (positions, H, 2H, 3) float32, value 1 inside the bar.
    """
    return sliding_bars(height, orientation="vertical", width_px=PAPER_BAR_FRACTION * 2 * height,
                        positions=positions, value=1.0, frames=frames)


def point_light(height: int, direction: Sequence[float], size_deg: float,
                value: float) -> np.ndarray:
    """A small disc light of angular diameter ``size_deg`` centred on ``direction``.

    The disc's edge is anti-aliased by supersampling, then the map is scaled so that
    its power ``sum(L * solid angle)`` equals ``value * disc solid angle`` exactly, so
    a light smaller than a pixel still carries its energy.

    Parameters
    ----------
    height : int
        Map height H.
    direction : (3,) world direction (x, y, z), +y up; need not be unit length.
    size_deg : float
        Angular diameter in degrees, in (0, 180].
    value : float
        Radiance of the disc.

    Returns
    -------
    (H, 2H, 3) float32.
    """
    h = check_height(height)
    d = check_array("direction", direction, ndim=1, last=3, finite=True).astype(np.float64)
    norm = np.linalg.norm(d)
    if norm == 0:
        raise InputError("direction: expected a non-zero vector, got (0, 0, 0)")
    d = d / norm
    if not 0 < size_deg <= 180:
        raise InputError(f"size_deg: expected 0 < size_deg <= 180, got {size_deg!r}")
    if not np.isfinite(value):
        raise InputError(f"value: expected a finite radiance, got {value!r}")
    radius = np.radians(size_deg) / 2
    s = _DISC_SUPERSAMPLING
    elev, lon = pixel_angles(h * s)
    # Only rows within the disc's elevation band (plus a pixel) can be covered.
    el_c = np.arcsin(np.clip(d[1], -1, 1))
    margin = radius + np.pi / h
    row_sel = np.nonzero(np.abs(elev - el_c) <= margin)[0]
    coverage = np.zeros((h, 2 * h), dtype=np.float64)
    if row_sel.size:
        r0, r1 = row_sel[0] - row_sel[0] % s, row_sel[-1] - row_sel[-1] % s + s
        el = elev[r0:r1]
        ce = np.cos(el)[:, None]
        dots = (ce * np.sin(lon)[None, :] * d[0] + np.sin(el)[:, None] * d[1]
                + ce * np.cos(lon)[None, :] * d[2])
        inside = dots >= np.cos(radius)
        block = inside.reshape((r1 - r0) // s, s, 2 * h, s).mean(axis=(1, 3))
        coverage[r0 // s:r1 // s] = block
    omega = solid_angles(h)[:, None]
    disc_omega = 2 * np.pi * (1 - np.cos(radius))
    if coverage.sum() == 0:
        col, row = _nearest_pixel(d, h)
        coverage[row, col] = 1.0
    coverage *= disc_omega / (coverage * omega).sum()
    return np.repeat((value * coverage)[:, :, None], 3, axis=2).astype(np.float32)


def _nearest_pixel(d: np.ndarray, h: int) -> tuple[int, int]:
    col, row = direction_to_pixel(d, h)
    return int(min(col, 2 * h - 1)), int(min(row, h - 1))


def azimuth_sweep(latlong: np.ndarray, steps: int) -> np.ndarray:
    """The map rotated through a full turn: ``steps`` rotations by ``k * 360 / steps`` degrees.

    The paper's "rotated versions of a panorama" as a relighting sequence.

    Returns
    -------
    (steps, H, 2H, 3) float32; frame 0 is the map itself.
    """
    arr = check_latlong("latlong", latlong)
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise InputError(f"steps: expected a positive integer, got {steps!r}")
    return np.stack([rotate_azimuth(arr, 360.0 * k / steps) for k in range(int(steps))])


def blend(a: np.ndarray, b: np.ndarray, t: float | Sequence[float] | np.ndarray) -> np.ndarray:
    """Linear blend ``(1 - t) a + t b`` of two maps of the same size.

    Parameters
    ----------
    a, b : (H, 2H, 3) arrays.
    t : float, or (F,) array of blend factors (a sequence from a to b).

    Returns
    -------
    (H, 2H, 3) float32 for scalar t, (F, H, 2H, 3) float32 for an array.
    """
    a = check_latlong("a", a)
    b = check_latlong("b", b)
    if a.shape != b.shape:
        raise InputError(f"blend: a and b must have the same shape, got {a.shape} and {b.shape}")
    tt = check_array("t", t, finite=True).astype(np.float32)
    if tt.ndim > 1:
        raise InputError(f"t: expected a scalar or a 1-D array, got shape {tt.shape}")
    if tt.ndim == 0:
        return (1 - tt) * a + tt * b
    return (1 - tt)[:, None, None, None] * a + tt[:, None, None, None] * b

