"""Chrome sphere (mirror ball) photograph -> lat-long map with a validity mask (paper §6).

The resampling: every lat-long pixel averages an S x S grid of sub-samples, each a
bilinear lookup at the probe-image position that shows its direction (the exact inverse
map of :mod:`stages.unwrap_geometry`), in a box-filtered pyramid level where the
sub-samples lie more than a probe pixel apart. A :class:`UnwrapMap` holds this sampling
for one geometry and is reused for every frame; the sphere's position comes from
:mod:`stages.unwrap_detect`.

Radiance: the mirror is taken as a perfect reflector with a constant scalar
``reflectance`` (1 by default; no Fresnel or angle-dependent correction), the
output is the probe value divided by it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.errors import InputError, check_array
from stages.unwrap_geometry import ProbeGeometry, direction_to_sphere_pixel

# make_unwrap_map works in bands of about this many sub-samples (bounded memory).
_BAND_SUBSAMPLES = 1 << 20
_MAX_REMAP_SIDE = 32767  # OpenCV remap maps are limited to SHRT_MAX per side


@dataclass(frozen=True)
class UnwrapMap:
    """Precomputed sampling of one probe geometry (reuse it for every frame).

    Attributes
    ----------
    image_shape : (H, W) of the probe images it applies to.
    out_height : int, lat-long height h (width 2h).
    supersample : int, sub-samples per output pixel along each axis (S).
    maps : tuple, per pyramid level, of OpenCV fixed-point remap maps (1/32 px):
        level 0 covers the whole (S h, 2 S h) sub-sample grid, level k >= 1 only
        the pixels listed in ``pixels[k]``, as an (n_k S, S) grid. Invalid
        sub-samples point outside the image (they read 0).
    pixels : tuple, per level, of flat output-pixel indices (n_k,) int64
        (``pixels[0]`` is None: every pixel; None for an unused level k >= 1,
        whose map and weights are None too).
    weights : tuple, per level, of blend weights divided by the coverage:
        (h, 2h) float32 for level 0, (n_k, 1) float32 for the others.
    coverage : (h, 2h) float32, fraction of each pixel's sub-samples that are valid.
    valid : (h, 2h) bool, every sub-sample valid.
    """

    image_shape: tuple[int, int]
    out_height: int
    supersample: int
    maps: tuple[tuple[np.ndarray, np.ndarray] | None, ...]
    pixels: tuple[np.ndarray | None, ...]
    weights: tuple[np.ndarray | None, ...]
    coverage: np.ndarray
    valid: np.ndarray


def _subsample_directions(out_height: int, s: int, row0: int, row1: int) -> np.ndarray:
    """Unit directions of sub-sample rows [row0, row1) of an S x S regular grid of
    sub-samples in every lat-long pixel."""
    hs, ws = out_height * s, 2 * out_height * s
    elev = np.pi / 2 - np.pi * (np.arange(row0, row1) + 0.5) / hs
    lon = np.pi - 2 * np.pi * (np.arange(ws) + 0.5) / ws
    ce = np.cos(elev)[:, None]
    return np.stack([ce * np.sin(lon)[None, :],
                     np.broadcast_to(np.sin(elev)[:, None], (row1 - row0, ws)),
                     ce * np.cos(lon)[None, :]], axis=-1)


def _box_reduce(a: np.ndarray, s: int, how=np.mean) -> np.ndarray:
    h, w = a.shape[0] // s, a.shape[1] // s
    return how(a.reshape(h, s, w, s, *a.shape[2:]), axis=(1, 3))


def _fixed_point(mx: np.ndarray, my: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float maps -> OpenCV's fixed-point maps (3x faster remap, 1/32 px steps)."""
    return cv2.convertMaps(mx.astype(np.float32), my.astype(np.float32), cv2.CV_16SC2)


def make_unwrap_map(geometry: ProbeGeometry, image_shape: tuple[int, ...], out_height: int, *,
                    supersample: int = 4) -> UnwrapMap:
    """Precompute the anti-aliased sampling from a probe image to a lat-long map.

    Each output pixel averages an S x S grid of sub-samples, each a bilinear lookup
    at the exact inverse-mapped position. Where the sub-samples of a pixel lie more
    than one probe pixel apart (output coarser than the probe: near the blind spot
    the rim's long circumference is squeezed into small circles of directions),
    they read a box-filtered pyramid level instead, blended between the two nearest
    levels by the footprint estimated from the map's Jacobian, so every output
    pixel integrates the probe pixels it covers.

    Parameters
    ----------
    geometry : ProbeGeometry
    image_shape : (H, W) or (H, W, 3) of the probe images.
    out_height : int, lat-long height h (output is (h, 2h)).
    supersample : int >= 1, sub-samples per output pixel along each axis.

    Returns
    -------
    UnwrapMap
    """
    if len(image_shape) < 2 or min(image_shape[:2]) < 4:
        raise InputError(f"image_shape: expected (H, W[, 3]) of a probe image, got {image_shape}")
    if out_height < 2 or supersample < 1:
        raise InputError(f"out_height/supersample: expected >= 2 / >= 1, got {out_height}/{supersample}")
    h_img, w_img = int(image_shape[0]), int(image_shape[1])
    g = geometry
    if (g.centre_x - g.radius < -0.5 - 1e-6 or g.centre_x + g.radius > w_img - 0.5 + 1e-6
            or g.centre_y - g.radius < -0.5 - 1e-6 or g.centre_y + g.radius > h_img - 0.5 + 1e-6):
        raise InputError(f"geometry: the sphere (centre {g.centre_x:.1f},{g.centre_y:.1f}, radius "
                         f"{g.radius:.1f} px) does not fit in the {w_img}x{h_img} probe image")
    s = int(supersample)
    h, w = out_height, 2 * out_height
    if w * s > _MAX_REMAP_SIDE:
        raise InputError(f"out_height x supersample: {w} x {s} sub-samples per row exceed "
                         f"OpenCV's remap limit of {_MAX_REMAP_SIDE}; lower one of them")
    band = max(1, _BAND_SUBSAMPLES // (w * s * s))
    level0, coverage, parts = [], [], []
    for r0 in range(0, h, band):
        r1 = min(r0 + band, h)
        x, y, valid, step = _band_samples(geometry, (h_img, w_img), out_height, s, r0, r1)
        level = np.log2(np.maximum(step, 1.0))
        lo = np.floor(level).astype(int)
        frac = level - lo
        cov = _box_reduce(valid.astype(np.float32), s)
        inv_cov = np.where(cov > 0, 1 / np.maximum(cov, 1e-12), 0.0)
        coverage.append(cov)
        for k in range(int(lo.max()) + 2 if level.max() > 0 else 1):
            weight = (np.where(lo == k, 1 - frac, 0) + np.where(lo == k - 1, frac, 0)) * inv_cov
            scale = 2.0 ** -k
            mx = np.where(valid, (x + 0.5) * scale - 0.5, -10.0)
            my = np.where(valid, (y + 0.5) * scale - 0.5, -10.0)
            if k == 0:
                level0.append((mx.astype(np.float32), my.astype(np.float32), weight))
                continue
            idx = np.flatnonzero(weight > 0)
            if idx.size == 0:
                continue
            rows, cols = np.divmod(idx, w)
            sub_r = (rows[:, None] * s + np.arange(s)[None, :])[:, :, None]  # (n, S, 1)
            sub_c = (cols[:, None] * s + np.arange(s)[None, :])[:, None, :]  # (n, 1, S)
            parts.append((k, idx + r0 * w, mx[sub_r, sub_c].reshape(-1, s),
                          my[sub_r, sub_c].reshape(-1, s), weight.ravel()[idx, None]))
    maps = [_fixed_point(np.concatenate([p[0] for p in level0]),
                         np.concatenate([p[1] for p in level0]))]
    pixels, weights = [None], [np.concatenate([p[2] for p in level0]).astype(np.float32)]
    for k in range(1, max((p[0] for p in parts), default=0) + 1):
        mine = [p for p in parts if p[0] == k]
        if not mine:  # a level between used ones: keep the indexing by level
            maps.append(None)
            pixels.append(None)
            weights.append(None)
            continue
        maps.append(_fixed_point(np.concatenate([p[2] for p in mine]),
                                 np.concatenate([p[3] for p in mine])))
        pixels.append(np.concatenate([p[1] for p in mine]))
        weights.append(np.concatenate([p[4] for p in mine]).astype(np.float32))
    coverage = np.concatenate(coverage)
    return UnwrapMap((h_img, w_img), out_height, s, tuple(maps), tuple(pixels), tuple(weights),
                     coverage, coverage >= 1.0 - 1e-6)


def _band_samples(geometry: ProbeGeometry, image_shape: tuple[int, int], out_height: int, s: int,
                  r0: int, r1: int):
    """Sub-sample positions of output rows [r0, r1) and each output pixel's footprint:
    the largest spacing of neighbouring sub-samples, in probe pixels."""
    hs = out_height * s
    lo, hi = max(r0 * s - 1, 0), min(r1 * s + 1, hs)  # one halo row for the gradient
    x, y, valid = direction_to_sphere_pixel(_subsample_directions(out_height, s, lo, hi),
                                            geometry, image_shape)
    step = np.maximum(np.hypot(np.gradient(x, axis=1), np.gradient(y, axis=1)),
                      np.hypot(np.gradient(x, axis=0), np.gradient(y, axis=0)))
    crop = slice(r0 * s - lo, r0 * s - lo + (r1 - r0) * s)
    x, y, valid, step = x[crop], y[crop], valid[crop], step[crop]
    return x, y, valid, _box_reduce(np.where(valid, step, 0.0), s, np.max)


def _halve(image: np.ndarray) -> np.ndarray:
    """Exact 2 x 2 box means (odd sizes padded by edge replication)."""
    h, w = (image.shape[0] + 1) // 2 * 2, (image.shape[1] + 1) // 2 * 2
    if (h, w) != image.shape[:2]:
        image = np.pad(image, ((0, h - image.shape[0]), (0, w - image.shape[1]), (0, 0)), mode="edge")
    return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


def apply_unwrap_map(image: np.ndarray, umap: UnwrapMap, *, reflectance: float = 1.0,
                     name: str = "image") -> tuple[np.ndarray, np.ndarray]:
    """Resample one probe image with a precomputed :class:`UnwrapMap`.

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance; H, W as the map was made for.
    umap : UnwrapMap
    reflectance : float, mirror reflectance the values are divided by (no Fresnel).
    name : str, for error messages.

    Returns
    -------
    latlong : (h, 2h, 3) float32; invalid pixels hold the mean of their valid
        sub-samples, or 0 where none is valid.
    valid : (h, 2h) bool
    """
    image = check_array(name, image, ndim=3, last=3, finite=True)
    if image.shape[:2] != umap.image_shape:
        raise InputError(f"{name}: probe image is {image.shape[1]}x{image.shape[0]}, but the "
                         f"unwrap map was made for {umap.image_shape[1]}x{umap.image_shape[0]}")
    if not reflectance > 0:
        raise InputError(f"reflectance: expected > 0, got {reflectance}")
    level = np.ascontiguousarray(image, dtype=np.float32)
    h, s = umap.out_height, umap.supersample
    fine = cv2.remap(level, umap.maps[0][0], umap.maps[0][1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    reduced = cv2.resize(fine, (2 * h, h), interpolation=cv2.INTER_AREA) if s > 1 else fine
    out = reduced * umap.weights[0][..., None]
    flat = out.reshape(-1, 3)
    for k in range(1, len(umap.maps)):
        level = _halve(level)
        if umap.pixels[k] is None:
            continue
        vals = cv2.remap(level, umap.maps[k][0], umap.maps[k][1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        flat[umap.pixels[k]] += umap.weights[k] * vals.reshape(-1, s * s, 3).mean(axis=1)
    if reflectance != 1.0:
        out /= np.float32(reflectance)
    return out, umap.valid.copy()


def unwrap_probe(image: np.ndarray, geometry: ProbeGeometry, out_height: int, *,
                 supersample: int = 4, reflectance: float = 1.0,
                 name: str = "image") -> tuple[np.ndarray, np.ndarray]:
    """Chrome-sphere image -> lat-long map and validity mask (paper §6).

    One-shot form of :func:`make_unwrap_map` + :func:`apply_unwrap_map`; a runner
    unwrapping many frames of one geometry should make the map once.

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance.
    geometry : ProbeGeometry
    out_height : int, lat-long height h.
    supersample : int, sub-samples per output pixel per axis.
    reflectance : float, mirror reflectance (scalar, no Fresnel).

    Returns
    -------
    latlong : (h, 2h, 3) float32, docs/CONVENTIONS.md orientation.
    valid : (h, 2h) bool, False in the blind spot and beyond the grazing cutoff.
    """
    image = check_array(name, image, ndim=3, last=3, finite=True)
    umap = make_unwrap_map(geometry, image.shape, out_height, supersample=supersample)
    return apply_unwrap_map(image, umap, reflectance=reflectance, name=name)

