"""Forward mirror-ball model: a chrome-sphere photograph rendered from an environment.

Camera rays are traced forward through S x S sub-pixel positions of every probe
pixel, intersected with the unit sphere, reflected, and the environment is read
along the reflected rays (bilinear lookups in a lat-long map, or an analytic
radiance function); the S x S samples are box-averaged (pixel area filter). This
is deliberately a different code path from :mod:`stages.unwrap`, which solves the
inverse map, so round trips between the two are a real check.

The probe camera follows :class:`stages.unwrap_geometry.ProbeGeometry` (perspective camera
at ``D`` sphere radii, or orthographic). The camera body is modelled as a dark
sphere around the camera's centre of projection, seen from the probe at angular
radius ``camera_blob_deg``: reflected rays that hit it show the body's radiance
instead of the sky (the dark compact blob at the sphere's centre). Pixels off the
sphere show a dim, seeded, textured background, or (``background="sky"``) the
environment seen directly along the camera ray, as on a rooftop where the sky is
visible all around the sphere. The blind spot behind the sphere is never rendered,
as in a real photograph. A chrome ``reflectance`` below 1 darkens the sphere, and
seeded relative ``noise`` imitates a sensor.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape
from stages.unwrap_geometry import ProbeGeometry, trace_probe_pixels

Environment = np.ndarray | Callable[[np.ndarray], np.ndarray]
_CHUNK_ROWS = 16


def sample_latlong_bilinear(latlong: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a lat-long map along unit directions (longitude wraps).

    Parameters
    ----------
    latlong : (H, 2H, 3) float array, docs/CONVENTIONS.md orientation.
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
    """Reflected ray of each sub-pixel position: (dirs, on_sphere, hits_camera, camera_ray)."""
    forward = geometry.basis()[2]
    refl, on, normal, w = trace_probe_pixels(px, py, geometry, (size, size))
    dist = geometry.distance(size)
    if math.isinf(dist):
        return refl, on, refl @ (-forward) > blob_cos, w
    # Does the reflected ray hit the camera-body sphere (centre at the camera)?
    rel = normal + dist * forward[None, :]
    hb = np.sum(refl * rel, axis=1)
    hits = (hb < 0) & (hb * hb - (np.sum(rel * rel, axis=1) - blob_radius ** 2) >= 0)
    return refl, on, hits, w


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
                 camera_albedo: float = 0.03, background: float | str | None = None,
                 supersample: int = 4, reflectance: float = 1.0, noise: float = 0.0,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Photograph of a chrome sphere reflecting an environment (paper §6 setup).

    Parameters
    ----------
    latlong : (H, 2H, 3) float array or callable
        The environment: a lat-long radiance map (docs/CONVENTIONS.md orientation, bilinear
        lookups) or a function ``(N, 3) unit directions -> (N, 3) radiance``.
    geometry : ProbeGeometry
        Sphere position/radius in the ``size`` x ``size`` image and the camera.
    size : int, probe image side in pixels.
    camera_blob : bool, render the camera body's reflection.
    camera_blob_deg : float, angular radius of the camera body seen from the sphere.
    camera_albedo : float, body radiance as a fraction of the environment's mean.
    background : float or "sky", optional, radiance off the sphere (default 0.3 x the
        environment's mean, with seeded texture); "sky": the environment itself,
        seen directly along each camera ray.
    supersample : int, rays per pixel along each axis (box-filtered).
    reflectance : float in (0, 1], the mirror's reflectance (scales the sphere).
    noise : float >= 0, relative standard deviation of seeded Gaussian sensor noise.
    seed : int, seeds the body's and the background's texture and the noise.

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
    if not 0 < reflectance <= 1 or not noise >= 0:
        raise InputError(f"reflectance/noise: expected (0, 1] / >= 0, got {reflectance}/{noise}")
    if isinstance(background, str) and background != "sky":
        raise InputError(f"background: expected a radiance or 'sky', got {background!r}")
    direct = background == "sky"
    rng = np.random.default_rng(seed)
    dist = geometry.distance(size)
    blob = math.radians(camera_blob_deg) if camera_blob else 0.0
    blob_radius = (dist * math.sin(blob)) if math.isfinite(dist) else 0.0
    blob_cos = math.cos(blob) if camera_blob else 2.0
    mean_env = float(np.mean(env(_fibonacci_directions(4096)), axis=0).mean())
    body = camera_albedo * mean_env * (0.8 + 0.4 * _smooth_noise(size, rng, 16))
    texture = _smooth_noise(size, rng)
    if not direct:
        back = (0.3 * mean_env if background is None else background) * (0.5 + texture)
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
        refl, on, hits, ray = _trace(xx.ravel(), yy.ravel(), geometry, size, blob_cos, blob_radius)
        hits &= on
        sky = on & ~hits
        rad = np.zeros((refl.shape[0], 3))
        if sky.any():
            rad[sky] = reflectance * env(refl[sky])
        if direct and (~on).any():
            rad[~on] = env(ray[~on])
        shape = (len(rows), s, size, s)
        on_f = on.reshape(shape).mean(axis=(1, 3))
        hit_f = hits.reshape(shape).mean(axis=(1, 3))
        sky_sum = rad.reshape(*shape, 3).mean(axis=(1, 3))
        image[rows] = sky_sum + hit_f[..., None] * body[rows][..., None]
        if not direct:
            image[rows] += (1 - on_f)[..., None] * back[rows][..., None]
        body_frac[rows] = hit_f
    if noise > 0:
        image *= 1 + noise * rng.standard_normal(image.shape)
        image = np.maximum(image, 0)
    return image.astype(np.float32), body_frac > 0.5


def photograph_probe(latlong: Environment, geometry: ProbeGeometry, size: int, *, psf_px: float,
                     supersample: int = 4, noise: float = 0.0, seed: int = 0, **options
                     ) -> np.ndarray:
    """:func:`render_probe` through a lens: a Gaussian point spread before the pixels' box.

    The probe is rendered ``supersample`` times finer (one ray per fine pixel), blurred
    by a Gaussian of ``psf_px`` (probe pixels) and box-averaged down, so a light smaller
    than a pixel (the sun's glint, about half a pixel on a 256-pixel probe) spreads
    over its neighbours as it does through a real lens, deterministically. A sharp
    render (:func:`render_probe`) leaves such a light inside one pixel, where its
    position within the pixel is lost.

    Parameters
    ----------
    latlong, geometry, size : as :func:`render_probe`.
    psf_px : float >= 0, standard deviation of the point spread, pixels.
    supersample : int >= 1, fine pixels per probe pixel along each axis.
    noise : float >= 0, relative standard deviation of seeded Gaussian sensor noise.
    seed : int, seeds the noise (and :func:`render_probe`'s textures).
    **options : further keywords of :func:`render_probe` (``camera_blob``, ``background``,
        ``reflectance``, ...).

    Returns
    -------
    (size, size, 3) float32 linear radiance.
    """
    import cv2

    s = int(supersample)
    if s < 1 or not 0 <= psf_px <= size or not noise >= 0:
        raise InputError(f"supersample/psf_px/noise: expected >= 1 / [0, size] / >= 0, got "
                         f"{supersample}/{psf_px}/{noise}")
    fine = dataclasses.replace(geometry, centre_x=(geometry.centre_x + 0.5) * s - 0.5,
                               centre_y=(geometry.centre_y + 0.5) * s - 0.5, radius=geometry.radius * s,
                               focal_px=None if geometry.focal_px is None else geometry.focal_px * s)
    image, _ = render_probe(latlong, fine, size * s, supersample=1, seed=seed, **options)
    if psf_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), psf_px * s)
    image = image.reshape(size, s, size, s, 3).mean(axis=(1, 3), dtype=np.float64)
    if noise > 0:
        image *= 1 + noise * np.random.default_rng([seed, 1]).standard_normal(image.shape)
    return np.maximum(image, 0).astype(np.float32)


def _fibonacci_directions(n: int) -> np.ndarray:
    """n nearly uniform unit directions (for the environment's mean radiance)."""
    k = np.arange(n) + 0.5
    y = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - y * y)
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)


# ----------------------------------------------------------------------------- probe sites

PROBE_SITE_KINDS = ("mixed", "overcast", "glint", "buildings")


def rooftop_geometry(size: int = 256, *, distance: float = 8.0, fov_deg: float = 16.0,
                     offset_px: tuple[float, float] = (0.3, -0.2), heading_deg: float = 20.0,
                     tilt_deg: float = -5.0) -> ProbeGeometry:
    """A rooftop probe: a perspective camera ``distance`` sphere radii away with a ``fov_deg``
    field of view, the sphere centred (up to ``offset_px``) and filling the frame as the
    distance gives (about 90% of a 256 px frame at 8 radii and 16 degrees)."""
    focal = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    radius = focal * math.tan(math.asin(1 / distance))
    c = (size - 1) / 2
    return ProbeGeometry(c + offset_px[0], c + offset_px[1], radius, fov_deg=fov_deg,
                         heading_deg=heading_deg, tilt_deg=tilt_deg)


def with_skyline(env: Callable[[np.ndarray], np.ndarray], seed: int, *, axis: np.ndarray | None = None,
                 within_deg: float = 180.0) -> Callable[[np.ndarray], np.ndarray]:
    """The environment with a seeded skyline of dark blocks up to 25 degrees high.

    Parameters
    ----------
    env : callable, (N, 3) unit directions -> (N, 3) radiance.
    seed : int, the blocks' edges, heights and albedos.
    axis : (3,) unit vector, optional; with ``within_deg``, the blocks stand only within
        that angle of it (e.g. behind the sphere, round the probe camera's viewing direction).
    within_deg : float, degrees (180: all round).

    Returns
    -------
    callable, as ``env``: a wall's radiance is its albedo times the environment's mean
    channel there (at least 0.05).
    """
    rng = np.random.default_rng(seed)
    edges = np.sort(rng.uniform(-np.pi, np.pi, 24))
    heights = np.radians(rng.uniform(3, 25, 24))
    albedo = rng.uniform(0.05, 0.3, 24)
    cone = math.cos(math.radians(within_deg))
    centre = None if axis is None else np.asarray(axis, np.float64) / np.linalg.norm(axis)

    def lookup(d: np.ndarray) -> np.ndarray:
        lon = np.arctan2(d[:, 0], d[:, 2])
        elev = np.arcsin(np.clip(d[:, 1], -1, 1))
        block = np.searchsorted(edges, lon) % len(edges)
        wall = (elev < heights[block]) & (elev > -0.05)
        if centre is not None:
            wall &= d @ centre >= cone
        out = env(d)
        out[wall] = albedo[block[wall], None] * out[wall].mean(axis=1, keepdims=True).clip(0.05)
        return out

    return lookup


def probe_site_frames(geometry: ProbeGeometry, size: int, n: int, *, kind: str = "mixed",
                      seed: int = 0, supersample: int = 2, reflectance: float = 0.8,
                      noise: float = 0.01, map_height: int = 48) -> list[np.ndarray]:
    """``n`` probe photographs of one site under changing procedural skies, the sky visible
    all around the sphere (``background="sky"``).

    ``kind``: "mixed" (random sun and cloud cover), "overcast" (full cover, low
    contrast), "glint" (the sun just outside the frame, behind the sphere: a glint
    on the rim) or "buildings" (a skyline behind and around the sphere).
    """
    from stages.synthetic.sky import procedural_sky

    if kind not in PROBE_SITE_KINDS:
        raise InputError(f"kind: expected one of {PROBE_SITE_KINDS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    _, up, forward = geometry.basis()
    right = np.cross(forward, up)
    frames = []
    for i in range(n):
        if kind == "glint":  # 9-11 degrees from the viewing direction, all round it
            a, off = rng.uniform(0, 2 * np.pi), math.radians(rng.uniform(9, 11))
            sun = math.cos(off) * forward + math.sin(off) * (math.cos(a) * up + math.sin(a) * right)
            if sun[1] < 0.05:
                sun = sun * np.array([1, -1, 1])
        else:
            el, az = math.radians(rng.uniform(5, 60)), rng.uniform(0, 2 * np.pi)
            sun = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        cover = 1.0 if kind == "overcast" else float(rng.uniform(0, 1))
        sky = procedural_sky(map_height, sun, cover=cover, seed=seed + i, time_s=600.0 * i).astype(np.float64)
        env: Callable = lambda d, sky=sky: sample_latlong_bilinear(sky, d)  # noqa: E731
        if kind == "buildings":
            env = with_skyline(env, seed)
        image, _ = render_probe(env, geometry, size, supersample=supersample, background="sky",
                                reflectance=reflectance, noise=noise, seed=seed + i)
        frames.append(image)
    return frames
