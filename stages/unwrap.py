"""Chrome sphere (mirror ball) photograph -> lat-long map with a validity mask (paper §6).

Geometry
--------
The sphere sits at the world origin with unit radius; the probe camera looks at it
along the unit vector ``forward`` given by ``heading_deg`` (its longitude,
``atan2(x, z)`` in the DESIGN.md lat-long convention) and ``tilt_deg`` (its
elevation, positive = looking up). The camera has no roll: image right is the
horizontal vector ``forward x (+y)`` and image up completes the frame, so with
heading 0 and tilt 0 the camera looks along +z, image right is -x and image up +y.
The sphere's centre of the picture reflects the direction back at the camera
(``-forward``, where the camera body shows); the blind spot behind the sphere is
the cone around ``+forward``.

Pixel coordinates follow OpenCV: the centre of pixel (row i, column j) is at
``(x, y) = (j, i)``. A 256-pixel image with the sphere centred has
``centre_x = centre_y = 127.5``.

Camera models: ``"orthographic"`` (parallel viewing rays, what HDRShop and skylibs
assume) and ``"perspective"`` (a pinhole at a finite distance ``D`` sphere radii;
the sphere is assumed centred on the optical axis, which makes its outline a
circle of radius ``focal * tan(asin(1 / D))`` pixels, so ``D`` follows from the
focal length and the measured radius). Off-axis placement of a few pixels only
adds a keystone of second order, which is ignored.

The inverse map (direction -> sphere pixel) is exact: the reflection point lies in
the plane spanned by the view axis and the direction; its angle ``theta`` from the
axis solves ``2 theta + atan2(sin theta, D - cos theta) = beta`` (``beta`` the angle
between the direction and the way back to the camera), found by Newton's method.

Radiance: the mirror is taken as a perfect reflector with a constant scalar
``reflectance`` (1 by default; no Fresnel or angle-dependent correction), the
output is the probe value divided by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stages.errors import InputError, check_array
from stages.unwrap_detect import DetectParams, calibrate_sphere

CAMERA_MODELS = ("orthographic", "perspective")
# Newton iterations for the reflection angle: the residual falls below 1e-12 rad
# after 5 from the orthographic start; 8 leaves a margin for D close to 1.
_NEWTON_ITERATIONS = 8
# make_unwrap_map works in bands of about this many sub-samples (bounded memory).
_BAND_SUBSAMPLES = 1 << 20
_MAX_REMAP_SIDE = 32767  # OpenCV remap maps are limited to SHRT_MAX per side


@dataclass(frozen=True)
class ProbeGeometry:
    """Where the sphere is in the probe image and how the probe camera sees it.

    Parameters
    ----------
    centre_x, centre_y : float
        Sphere centre in pixels (OpenCV convention, pixel centres at integers).
    radius : float
        Sphere outline radius in pixels.
    camera : {"orthographic", "perspective"}
        Camera model.
    fov_deg : float or None
        Full horizontal field of view of the probe image, degrees (perspective).
    focal_px : float or None
        Focal length in pixels (perspective); overrides ``fov_deg`` when given.
    heading_deg : float
        Longitude of the camera's viewing direction (camera -> sphere), degrees,
        ``atan2(x, z)`` in the world frame.
    tilt_deg : float
        Elevation of the viewing direction, degrees (negative: looking down).
    grazing_cutoff_deg : float
        Largest angle of incidence (between the sphere normal and the ray towards
        the camera) still trusted, degrees in (0, 90]; directions seen closer to
        the rim are invalid. 90 keeps everything up to the rim.
    """

    centre_x: float
    centre_y: float
    radius: float
    camera: str = "perspective"
    fov_deg: float | None = 16.0
    focal_px: float | None = None
    heading_deg: float = 0.0
    tilt_deg: float = 0.0
    grazing_cutoff_deg: float = 80.0

    def __post_init__(self) -> None:
        if self.camera not in CAMERA_MODELS:
            raise InputError(f"ProbeGeometry.camera: expected one of {CAMERA_MODELS}, "
                             f"got {self.camera!r}")
        for name in ("centre_x", "centre_y", "radius", "heading_deg", "tilt_deg",
                     "grazing_cutoff_deg"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"ProbeGeometry.{name}: must be finite, got {getattr(self, name)}")
        if self.radius <= 1:
            raise InputError(f"ProbeGeometry.radius: expected > 1 pixel, got {self.radius}")
        if not 0 < self.grazing_cutoff_deg <= 90:
            raise InputError("ProbeGeometry.grazing_cutoff_deg: expected in (0, 90], "
                             f"got {self.grazing_cutoff_deg}")
        if self.camera == "perspective":
            if self.focal_px is None and self.fov_deg is None:
                raise InputError("ProbeGeometry: a perspective camera needs fov_deg or focal_px")
            if self.focal_px is not None and not self.focal_px > 0:
                raise InputError(f"ProbeGeometry.focal_px: expected > 0, got {self.focal_px}")
            if self.focal_px is None and not 0 < self.fov_deg < 180:
                raise InputError(f"ProbeGeometry.fov_deg: expected in (0, 180), got {self.fov_deg}")

    def focal_length(self, image_width: int) -> float:
        """Focal length in pixels of a perspective probe image ``image_width`` wide."""
        if self.focal_px is not None:
            return float(self.focal_px)
        return 0.5 * image_width / math.tan(math.radians(self.fov_deg) / 2)

    def distance(self, image_width: int) -> float:
        """Camera distance from the sphere centre in sphere radii (inf if orthographic)."""
        if self.camera == "orthographic":
            return math.inf
        f = self.focal_length(image_width)
        return math.hypot(f, self.radius) / self.radius

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World vectors of the probe camera's image right, image up and viewing direction."""
        return camera_basis(self.heading_deg, self.tilt_deg)


def camera_basis(heading_deg: float, tilt_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and forward unit vectors (3,) float64 of a camera without roll.

    ``forward`` has longitude ``heading_deg`` (``atan2(x, z)``) and elevation
    ``tilt_deg``; ``right`` is horizontal (``forward x +y`` direction, defined by
    the heading alone, so looking straight up or down is allowed); ``up = right x forward``.
    """
    h, t = math.radians(heading_deg), math.radians(tilt_deg)
    forward = np.array([math.sin(h) * math.cos(t), math.sin(t), math.cos(h) * math.cos(t)])
    right = np.array([-math.cos(h), 0.0, math.sin(h)])
    up = np.cross(right, forward)
    return right, up, forward


# ----------------------------------------------------------------------------- detection

def detect_sphere(image: np.ndarray, *, radius_range: tuple[float, float] | None = None,
                  name: str = "image") -> tuple[float, float, float]:
    """Find the chrome sphere's outline in one photograph (:mod:`stages.unwrap_detect` on a
    single frame; a site calibrates from many frames with
    :func:`stages.unwrap_detect.calibrate_sphere`).

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance (any scale).
    radius_range : (min, max) radius in pixels, optional (default 15%-50% of the
        shorter side).
    name : str
        Name of the image (file) for error messages.

    Returns
    -------
    (cx, cy, r) : float pixels, OpenCV convention (pixel centres at integers).

    Raises
    ------
    InputError
        "no sphere found in <name>" when no circle is found or the one found is doubtful
        (confidence below the default ``min_confidence``), or bad pixels.
    """
    image = check_array(name, image, ndim=3, last=3, finite=True)
    side = min(image.shape[:2])
    lo, hi = radius_range or (0.15 * side, 0.5 * side)
    params = DetectParams(min_radius_frac=lo / side, max_radius_frac=min(hi / side, 1.0))
    try:
        found = calibrate_sphere([image], params)
    except InputError as exc:
        raise InputError(f"no sphere found in {name}: {str(exc).removeprefix('no sphere found: ')}") from None
    if found.confidence < params.min_confidence:
        raise InputError(f"no sphere found in {name}: the best circle (centre {found.centre_x:.1f}, "
                         f"{found.centre_y:.1f}, radius {found.radius:.1f} px) is doubtful, confidence "
                         f"{found.confidence:.2f} ({found.reason})")
    return found.circle


# ----------------------------------------------------------------------------- inverse map

def reflection_angle(beta: np.ndarray, distance: float) -> np.ndarray:
    """Angle ``theta`` of the sphere normal (from the way back to the camera) that
    reflects the camera's ray into a direction at angle ``beta`` from it.

    Solves ``2 theta + atan2(sin theta, D - cos theta) = beta`` (``D`` in sphere
    radii; ``inf`` gives the orthographic ``theta = beta / 2``) by Newton's method.

    Parameters
    ----------
    beta : array of float64 radians in [0, pi].
    distance : float, camera distance ``D > 1`` in sphere radii.

    Returns
    -------
    theta : array like ``beta``, radians, clipped to the visible cap ``[0, acos(1/D)]``.
    """
    beta = np.asarray(beta, dtype=np.float64)
    if math.isinf(distance):
        return beta / 2
    d = float(distance)
    theta_max = math.acos(1 / d)
    theta = np.minimum(beta / 2, theta_max)
    for _ in range(_NEWTON_ITERATIONS):
        s, c = np.sin(theta), np.cos(theta)
        g = 2 * theta + np.arctan2(s, d - c) - beta
        dg = 2 + (d * c - 1) / (d * d - 2 * d * c + 1)
        theta = np.clip(theta - g / dg, 0.0, theta_max)
    return theta


def cutoff_beta(distance: float, cutoff_deg: float) -> float:
    """Largest valid ``beta`` (radians, from the way back to the camera): where the angle of
    incidence reaches ``cutoff_deg`` for a camera ``distance`` sphere radii away."""
    cutoff = math.radians(cutoff_deg)
    if math.isinf(distance):
        return 2 * cutoff
    lo, hi = 0.0, math.acos(1 / distance)
    for _ in range(60):  # bisection on incidence(theta) = theta + atan2(sin, D - cos)
        mid = 0.5 * (lo + hi)
        if mid + math.atan2(math.sin(mid), distance - math.cos(mid)) < cutoff:
            lo = mid
        else:
            hi = mid
    return lo + cutoff


def direction_to_sphere_pixel(d: np.ndarray, geometry: ProbeGeometry,
                              image_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Probe-image position that shows world direction ``d`` (the exact inverse map).

    Parameters
    ----------
    d : (..., 3) float array, unit world directions.
    geometry : ProbeGeometry
    image_shape : (H, W) of the probe image (W sets the focal length from ``fov_deg``).

    Returns
    -------
    x, y : (...) float64 pixel coordinates (OpenCV convention).
    valid : (...) bool, False in the blind spot and beyond the grazing cutoff.
    """
    d = np.asarray(d, dtype=np.float64)
    right, up, forward = geometry.basis()
    dist = geometry.distance(image_shape[1])
    back = -forward
    cos_b = np.clip(d @ back, -1.0, 1.0)
    beta = np.arccos(cos_b)
    perp = d - cos_b[..., None] * back
    norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    e2 = np.where(norm > 1e-12, perp / np.where(norm > 1e-12, norm, 1.0), up)
    theta = reflection_angle(beta, dist)
    normal = np.cos(theta)[..., None] * back + np.sin(theta)[..., None] * e2
    if math.isinf(dist):
        x = geometry.centre_x + geometry.radius * (normal @ right)
        y = geometry.centre_y - geometry.radius * (normal @ up)
    else:
        ray = normal - dist * back  # camera -> sphere point
        focal = geometry.focal_length(image_shape[1])
        depth = ray @ forward
        x = geometry.centre_x + focal * (ray @ right) / depth
        y = geometry.centre_y - focal * (ray @ up) / depth
    valid = beta <= cutoff_beta(dist, geometry.grazing_cutoff_deg)
    return x, y, valid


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
    latlong : (h, 2h, 3) float32, DESIGN.md orientation.
    valid : (h, 2h) bool, False in the blind spot and beyond the grazing cutoff.
    """
    image = check_array(name, image, ndim=3, last=3, finite=True)
    umap = make_unwrap_map(geometry, image.shape, out_height, supersample=supersample)
    return apply_unwrap_map(image, umap, reflectance=reflectance, name=name)

