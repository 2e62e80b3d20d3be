"""
Geometry
--------
The sphere sits at the world origin with unit radius; the probe camera looks at it
along the unit vector ``forward`` given by ``heading_deg`` (its longitude,
``atan2(x, z)`` in the docs/CONVENTIONS.md lat-long convention) and ``tilt_deg`` (its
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

The resampling of a probe image onto a lat-long map built on this geometry is
:mod:`stages.unwrap`; finding the sphere in photographs is :mod:`stages.unwrap_detect`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.errors import InputError, check_at_most

CAMERA_MODELS = ("orthographic", "perspective")
# Newton iterations for the reflection angle: the residual falls below 1e-12 rad
# after 5 from the orthographic start; 8 leaves a margin for D close to 1.
_NEWTON_ITERATIONS = 8


#: Largest probe image coordinate, radius and focal length, pixels (no camera is larger).
MAX_PROBE_PX = 32768.0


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
        for name in ("centre_x", "centre_y", "radius", "focal_px"):
            check_at_most(f"ProbeGeometry.{name}", getattr(self, name), MAX_PROBE_PX)
        for name in ("heading_deg", "tilt_deg"):
            check_at_most(f"ProbeGeometry.{name}", getattr(self, name), 360.0)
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


def trace_probe_pixels(x: np.ndarray, y: np.ndarray, geometry: ProbeGeometry,
                       image_shape: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """The forward map: camera ray through a probe-image position -> sphere -> mirror reflection.

    Parameters
    ----------
    x, y : (...) float pixel coordinates (OpenCV convention).
    geometry : ProbeGeometry
    image_shape : (H, W) of the probe image.

    Returns
    -------
    reflected : (..., 3) float64 unit world directions the positions show (where they lie
        on the sphere); on_sphere : (...) bool; normal : (..., 3) float64, the sphere's
        unit normal at the hit point (the point itself, the sphere being the unit sphere
        at the origin); camera_ray : (..., 3) float64 unit direction of the camera ray.
    """
    right, up, forward = geometry.basis()
    dist = geometry.distance(image_shape[1])
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if math.isinf(dist):
        a = (x - geometry.centre_x) / geometry.radius
        b = -(y - geometry.centre_y) / geometry.radius
        rho2 = a * a + b * b
        normal = (a[..., None] * right + b[..., None] * up
                  - np.sqrt(np.maximum(1 - rho2, 0))[..., None] * forward)
        ray = np.broadcast_to(forward, normal.shape)
        on = rho2 <= 1.0
    else:
        focal = geometry.focal_length(image_shape[1])
        ray = (forward + ((x - geometry.centre_x) / focal)[..., None] * right
               - ((y - geometry.centre_y) / focal)[..., None] * up)
        ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
        origin = -dist * forward
        half_b = ray @ origin
        disc = half_b * half_b - (dist * dist - 1)
        on = disc >= 0
        t = -half_b - np.sqrt(np.maximum(disc, 0))
        normal = origin + t[..., None] * ray
    reflected = ray - 2 * np.sum(ray * normal, axis=-1, keepdims=True) * normal
    return reflected, on, normal, ray
