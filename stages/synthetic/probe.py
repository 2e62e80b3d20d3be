"""Forward mirror-ball model: a chrome-sphere photograph rendered from an environment.

Camera rays are traced forward through S x S sub-pixel positions of every probe
pixel, intersected with the unit sphere, reflected, and the environment is read
along the reflected rays (bilinear lookups in a lat-long map, or an analytic
radiance function); the S x S samples are box-averaged (pixel area filter). This
is deliberately a different code path from :mod:`stages.unwrap`, which solves the
inverse map, so round trips between the two are a real check.

The probe camera follows :class:`stages.unwrap.ProbeGeometry` (perspective camera
at ``D`` sphere radii, or orthographic). The camera body is modelled as a dark
sphere around the camera's centre of projection, seen from the probe at angular
radius ``camera_blob_deg``: reflected rays that hit it show the body's radiance
instead of the sky (the dark compact blob at the sphere's centre). Pixels off the
sphere show a dim, seeded, textured background. The blind spot behind the sphere
is never rendered, as in a real photograph.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape
from stages.unwrap import ProbeGeometry

Environment = np.ndarray | Callable[[np.ndarray], np.ndarray]
_CHUNK_ROWS = 16


def sample_latlong_bilinear(latlong: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a lat-long map along unit directions (longitude wraps).

    Parameters
    ----------
    latlong : (H, 2H, 3) float array, DESIGN.md orientation.
    d : (N, 3) float64 unit directions.

    Returns
    -------
    (N, 3) float64 radiance.
    """
    h, w = latlong.shape[:2]
    lon = np.arctan2(d[:, 0], d[:, 2])
    elev = np.arcsin(np.clip(d[:, 1], -1, 1))
    x = (np.pi - lon) / (2 * np.pi) * w - 0.5
    y = np.clip((np.pi / 2 - elev) / np.pi * h - 0.5, 0, h - 1)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros_like(x0)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    c0, c1 = np.mod(x0, w), np.mod(x0 + 1, w)
    y1 = np.minimum(y0 + 1, h - 1)
    top = latlong[y0, c0] * (1 - fx) + latlong[y0, c1] * fx
    bottom = latlong[y1, c0] * (1 - fx) + latlong[y1, c1] * fx
    return top * (1 - fy) + bottom * fy


def _trace(px: np.ndarray, py: np.ndarray, geometry: ProbeGeometry, size: int,
           blob_cos: float, blob_radius: float):
    """Reflected ray of each sub-pixel position: (dirs, on_sphere, hits_camera)."""
    right, up, forward = geometry.basis()
    dist = geometry.distance(size)
    if math.isinf(dist):
        a = (px - geometry.centre_x) / geometry.radius
        b = -(py - geometry.centre_y) / geometry.radius
        rho2 = a * a + b * b
        on = rho2 <= 1.0
        normal = (a[:, None] * right + b[:, None] * up
                  - np.sqrt(np.maximum(1 - rho2, 0))[:, None] * forward)
        w = np.broadcast_to(forward, normal.shape)
        refl = w - 2 * np.sum(w * normal, axis=1, keepdims=True) * normal
        hits = refl @ (-forward) > blob_cos
        return refl, on, hits
    focal = geometry.focal_length(size)
    w = (forward[None, :] + ((px - geometry.centre_x) / focal)[:, None] * right
         - ((py - geometry.centre_y) / focal)[:, None] * up)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    origin = -dist * forward
    half_b = w @ origin
    disc = half_b * half_b - (dist * dist - 1)
    on = disc >= 0
    t = -half_b - np.sqrt(np.maximum(disc, 0))
    normal = origin[None, :] + t[:, None] * w
    refl = w - 2 * np.sum(w * normal, axis=1, keepdims=True) * normal
    # Does the reflected ray hit the camera-body sphere (centre `origin`)?
    rel = normal - origin[None, :]
    hb = np.sum(refl * rel, axis=1)
    hits = (hb < 0) & (hb * hb - (np.sum(rel * rel, axis=1) - blob_radius ** 2) >= 0)
    return refl, on, hits


def _smooth_noise(size: int, rng: np.random.Generator, cells: int = 8) -> np.ndarray:
    """Seeded smooth noise in [0, 1] (bilinearly upsampled random grid)."""
    grid = rng.random((cells + 1, cells + 1))
    t = np.linspace(0, cells, size)
    i = np.minimum(t.astype(int), cells - 1)
    f = t - i
    rows = grid[i] * (1 - f)[:, None] + grid[i + 1] * f[:, None]
    return rows[:, i] * (1 - f)[None, :] + rows[:, i + 1] * f[None, :]


def render_probe(latlong: Environment, geometry: ProbeGeometry, size: int, *,
                 camera_blob: bool = True, camera_blob_deg: float = 6.0,
                 camera_albedo: float = 0.03, background: float | None = None,
                 supersample: int = 4, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Photograph of a chrome sphere reflecting an environment (paper §6 setup).

    Parameters
    ----------
    latlong : (H, 2H, 3) float array or callable
        The environment: a lat-long radiance map (DESIGN.md orientation, bilinear
        lookups) or a function ``(N, 3) unit directions -> (N, 3) radiance``.
    geometry : ProbeGeometry
        Sphere position/radius in the ``size`` x ``size`` image and the camera.
    size : int, probe image side in pixels.
    camera_blob : bool, render the camera body's reflection.
    camera_blob_deg : float, angular radius of the camera body seen from the sphere.
    camera_albedo : float, body radiance as a fraction of the environment's mean.
    background : float, optional, radiance off the sphere (default 0.3 x the
        environment's mean, with seeded texture).
    supersample : int, rays per pixel along each axis (box-filtered).
    seed : int, seeds the body's and the background's texture.

    Returns
    -------
    image : (size, size, 3) float32 linear radiance.
    truth_mask : (size, size) bool, pixels whose rays mostly hit the camera body.
    """
    if callable(latlong):
        env = latlong
    else:
        arr = check_array("latlong", latlong, ndim=3, last=3, finite=True)
        check_latlong_shape("latlong", arr.shape)
        arr = arr.astype(np.float64)
        env = lambda d: sample_latlong_bilinear(arr, d)  # noqa: E731
    if size < 8 or supersample < 1:
        raise InputError(f"size/supersample: expected >= 8 / >= 1, got {size}/{supersample}")
    rng = np.random.default_rng(seed)
    dist = geometry.distance(size)
    blob = math.radians(camera_blob_deg) if camera_blob else 0.0
    blob_radius = (dist * math.sin(blob)) if math.isfinite(dist) else 0.0
    blob_cos = math.cos(blob) if camera_blob else 2.0
    mean_env = float(np.mean(env(_fibonacci_directions(4096)), axis=0).mean())
    body = camera_albedo * mean_env * (0.8 + 0.4 * _smooth_noise(size, rng, 16))
    back = (0.3 * mean_env if background is None else background) * (0.5 + _smooth_noise(size, rng))
    s = supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5
    image = np.zeros((size, size, 3))
    body_frac = np.zeros((size, size))
    for r0 in range(0, size, _CHUNK_ROWS):
        rows = np.arange(r0, min(r0 + _CHUNK_ROWS, size))
        yy = (rows[:, None, None, None] + offsets[None, :, None, None]
              + np.zeros((1, 1, size, s)))
        xx = (np.arange(size)[None, None, :, None] + offsets[None, None, None, :]
              + np.zeros((len(rows), s, 1, 1)))
        refl, on, hits = _trace(xx.ravel(), yy.ravel(), geometry, size, blob_cos, blob_radius)
        hits &= on
        sky = on & ~hits
        rad = np.zeros((refl.shape[0], 3))
        if sky.any():
            rad[sky] = env(refl[sky])
        shape = (len(rows), s, size, s)
        on_f = on.reshape(shape).mean(axis=(1, 3))
        hit_f = hits.reshape(shape).mean(axis=(1, 3))
        sky_sum = rad.reshape(*shape, 3).mean(axis=(1, 3))
        image[rows] = (sky_sum + hit_f[..., None] * body[rows][..., None]
                       + (1 - on_f)[..., None] * back[rows][..., None])
        body_frac[rows] = hit_f
    return image.astype(np.float32), body_frac > 0.5


def _fibonacci_directions(n: int) -> np.ndarray:
    """n nearly uniform unit directions (for the environment's mean radiance)."""
    k = np.arange(n) + 0.5
    y = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - y * y)
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)
