"""Procedural outdoor skies in relume's lat-long convention (seeded, pure).

A sky map is the sum of:

- a clear-sky gradient: bluish zenith, brighter whitish horizon (warmer when the sun
  is low), a Rayleigh-like ``1 + cos^2`` term and a circumsolar aureole; it dims with
  the sun's elevation through twilight to a dark night floor;
- fractal clouds: two periodic fBm textures (spectral synthesis) on a cloud plane
  above the site, drifting with the wind at different speeds (so they translate
  coherently and slowly evolve), thresholded to the frame's cloud cover and faded to
  haze towards the horizon; clouds are lit by the sun with forward scattering;
- the sun: a disk 0.533 degree across at the solar position (:mod:`stages.solar`),
  radiance ``sun_radiance`` (1e5, about 1e5 x the sky's) reddened by air mass and dimmed
  by the cloud in front of it. It is splatted from many sub-disk samples into the
  pixels they fall in, each carrying ``radiance * solid angle / n``, so the map holds
  the disk's exact energy at any size (a sub-pixel sun is antialiased by coverage);
- the ground below the horizon: Lambertian albedo under the sky's own irradiance.

Values are relative linear radiance (clear horizon at high sun about 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.special import ndtri

from stages import latlong
from stages.errors import InputError, check_array
from stages.solar import as_posix_seconds, solar_position, sun_direction as world_sun_direction

_TEXTURE_SIZE = 512
_HORIZON_Y = 0.03  # below this sine of elevation the cloud plane is not sampled


@dataclass(frozen=True)
class SkyParams:
    """Appearance of the procedural sky (all radiances relative, linear).

    Attributes
    ----------
    sun_radiance : float
        Radiance of the sun disk outside the atmosphere (about 1e4-1e5 x the sky).
    sun_diameter_deg : float
        Angular diameter of the sun disk, degrees.
    sky_radiance : float
        Scale of the clear-sky gradient (horizon radiance at high sun).
    zenith_rgb, horizon_rgb : tuple of float
        Clear-sky colours at the zenith and the horizon.
    extinction_rgb : tuple of float
        Vertical optical depth per channel (air mass reddening of the sun).
    ground_albedo_rgb : tuple of float
        Lambertian albedo of the ground below the horizon.
    cloud_brightness : float
        Radiance of sunlit cloud relative to the clear horizon.
    cloud_optical_depth : float
        Optical depth of fully dense cloud in front of the sun (exp(-9) ~ 1e-4).
    cloud_scale : float
        Size of the cloud texture's period in cloud-plane heights.
    wind_speed : float
        Cloud drift, cloud-plane heights per hour.
    night_level : float
        Sky radiance at night relative to the day sky.
    """

    sun_radiance: float = 1.0e5
    sun_diameter_deg: float = 0.533
    sky_radiance: float = 1.0
    zenith_rgb: tuple[float, float, float] = (0.18, 0.32, 0.75)
    horizon_rgb: tuple[float, float, float] = (0.80, 0.88, 1.0)
    extinction_rgb: tuple[float, float, float] = (0.09, 0.15, 0.28)
    ground_albedo_rgb: tuple[float, float, float] = (0.18, 0.16, 0.14)
    cloud_brightness: float = 1.3
    cloud_optical_depth: float = 9.0
    cloud_scale: float = 12.0
    wind_speed: float = 3.0
    night_level: float = 1.0e-4


@dataclass(frozen=True)
class SkySequence:
    """A seeded sequence of sky maps with its ground truth.

    Attributes
    ----------
    maps : (N, h, 2h, 3) float32 linear radiance, lat-long (:mod:`stages.latlong`).
    times : (N,) float64 POSIX seconds UTC.
    sun_direction : (N, 3) float64 unit world vectors towards the sun.
    sun_elevation, sun_azimuth : (N,) float64 radians (azimuth from north, clockwise).
    cover : (N,) float64 cloud cover in [0, 1].
    sun_transmittance : (N,) float64 fraction of the sun passing the cloud in front of it.
    sun_disk_radiance : (N, 3) float64 radiance of the rendered sun disk (after air mass
        and cloud); its energy in the map is this times the disk's solid angle.
    sun_visible : (N,) bool, sun above the horizon and at least half of it through cloud.
    """

    maps: np.ndarray
    times: np.ndarray
    sun_direction: np.ndarray
    sun_elevation: np.ndarray
    sun_azimuth: np.ndarray
    cover: np.ndarray
    sun_transmittance: np.ndarray
    sun_disk_radiance: np.ndarray
    sun_visible: np.ndarray


def sun_solid_angle(diameter_deg: float) -> float:
    """Solid angle (sr) of a disk of the given angular diameter: 2 pi (1 - cos r)."""
    return float(2 * np.pi * (1 - np.cos(np.deg2rad(diameter_deg) / 2)))


def _fbm_texture(size: int, rng: np.random.Generator, beta: float = 3.2) -> np.ndarray:
    """Periodic fBm noise (size, size) float64, zero mean, unit std (power ~ k^-beta)."""
    white = rng.standard_normal((size, size))
    k = np.fft.fftfreq(size) * size
    kk = np.hypot(k[:, None], k[None, :])
    amp = np.where(kk >= 1.0, np.maximum(kk, 1.0) ** (-beta / 2), 0.0)
    tex = np.fft.ifft2(np.fft.fft2(white) * amp).real
    return (tex - tex.mean()) / tex.std()


@numba.njit(cache=True, inline="always")
def _bilinear_periodic(tex, u, v):
    """Sample a periodic square texture at continuous texel coordinates (u column, v row)."""
    size = tex.shape[0]
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = u - u0
    fv = v - v0
    i0 = int(u0) % size
    j0 = int(v0) % size
    i1 = (i0 + 1) % size
    j1 = (j0 + 1) % size
    top = tex[j0, i0] * (1 - fu) + tex[j0, i1] * fu
    bottom = tex[j1, i0] * (1 - fu) + tex[j1, i1] * fu
    return top * (1 - fv) + bottom * fv


@numba.njit(cache=True)
def _density(px, pz, tex1, tex2, wind, threshold, soft, texels):
    """Cloud density in [0, 1] at cloud-plane point (px, pz); wind (4,) = both layer offsets."""
    n1 = _bilinear_periodic(tex1, (px - wind[0]) * texels, (pz - wind[1]) * texels)
    n2 = _bilinear_periodic(tex2, (2.3 * px - wind[2]) * texels, (2.3 * pz - wind[3]) * texels)
    d = (0.75 * n1 + 0.45 * n2 - threshold) / soft
    return min(max(d, 0.0), 1.0)


@numba.njit(cache=True, parallel=True)
def _render_up(dirs, plane, haze, horizon_weight, tex1, tex2, texels, zenith, horizon,
               frame_scalars, frame_rgb, winds, out):
    """Sky above the horizon for every frame.

    frame_scalars (N, 7): sun x, y, z, scale, cover, threshold, soft (soft <= 0: no clouds).
    frame_rgb (N, 3, 3): rows = horizon tint, aureole colour, cloud colour.
    """
    n_frames = out.shape[0]
    n_up, width = dirs.shape[0], dirs.shape[1]
    for f in numba.prange(n_frames):
        sx, sy, sz = frame_scalars[f, 0], frame_scalars[f, 1], frame_scalars[f, 2]
        scale, cover = frame_scalars[f, 3], frame_scalars[f, 4]
        threshold, soft = frame_scalars[f, 5], frame_scalars[f, 6]
        for r in range(n_up):
            for c in range(width):
                cos_g = dirs[r, c, 0] * sx + dirs[r, c, 1] * sy + dirs[r, c, 2] * sz
                hw = horizon_weight[r, c]
                rayleigh = 0.75 + 0.45 * cos_g * cos_g
                aureole = 2.5 * np.exp((cos_g - 1.0) / 0.015) + 0.5 * np.exp((cos_g - 1.0) / 0.15)
                if soft > 0.0:
                    density = _density(plane[r, c, 0], plane[r, c, 1], tex1, tex2, winds[f],
                                       threshold, soft, texels)
                elif cover >= 1.0:
                    density = 1.0
                else:
                    density = 0.0
                density = density * (1.0 - haze[r, c]) + cover * haze[r, c]
                alpha = 1.0 - np.exp(-3.0 * density)
                forward = (0.8 + 1.2 * np.exp((cos_g - 1.0) / 0.12)) * (1.0 - 0.35 * density)
                for k in range(3):
                    clear = (zenith[k] * (1.0 - hw) + horizon[k] * frame_rgb[f, 0, k] * hw) * rayleigh
                    clear += aureole * frame_rgb[f, 1, k]
                    cloud = forward * frame_rgb[f, 2, k]
                    out[f, r, c, k] = scale * (clear * (1.0 - alpha) + cloud * alpha)


def _smoothstep(e0: float, e1: float, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _air_mass(elevation: float) -> float:
    """Kasten & Young (1989) relative optical air mass at a solar elevation (rad)."""
    e_deg = max(np.rad2deg(elevation), -2.0)
    return 1.0 / (np.sin(np.deg2rad(max(e_deg, 0.0))) + 0.50572 * (e_deg + 6.07995) ** -1.6364)


def _sunflower(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points spread evenly over the unit disk (Vogel's spiral): (x, y) each (n,)."""
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    phi = i * np.pi * (3 - np.sqrt(5))
    return r * np.cos(phi), r * np.sin(phi)


class _SkyRenderer:
    """Precomputed geometry and cloud textures for one map height and seed."""

    def __init__(self, height: int, seed: int, params: SkyParams):
        self.h = height
        self.w = 2 * height
        self.p = params
        rng = np.random.default_rng(seed)
        self.textures = (_fbm_texture(_TEXTURE_SIZE, rng), _fbm_texture(_TEXTURE_SIZE, rng, beta=3.0))
        angle = rng.uniform(0, 2 * np.pi)
        turn = angle + rng.uniform(0.2, 0.6)
        self.wind = params.wind_speed * np.array(
            [np.cos(angle), np.sin(angle), 1.7 * 2.3 * np.cos(turn), 1.7 * 2.3 * np.sin(turn)])
        self.texels = _TEXTURE_SIZE / params.cloud_scale

        self.n_up = (height + 1) // 2  # rows whose centre is above the horizon
        dirs = latlong.directions(height)[: self.n_up]
        self.dirs_up = np.ascontiguousarray(dirs)
        y = dirs[..., 1]
        self.horizon_weight = np.ascontiguousarray((1 - y) ** 3)
        ys = np.maximum(y, _HORIZON_Y)
        self.plane = np.ascontiguousarray(np.stack([dirs[..., 0] / ys, dirs[..., 2] / ys], axis=-1))
        self.haze = np.ascontiguousarray(np.exp(-y / 0.12))  # density fades to its mean at the horizon
        self.omega = latlong.solid_angles(height)
        self.irradiance_weight = y * self.omega[: self.n_up, None]  # cos(theta) dOmega

        self.sun_omega = sun_solid_angle(params.sun_diameter_deg)
        radius = np.deg2rad(params.sun_diameter_deg) / 2
        pixels_covered = np.pi * radius ** 2 / (np.pi / height) ** 2
        n = int(min(max(256, np.ceil(128 * pixels_covered)), 50000))
        sx, sy = _sunflower(n)
        self.disk = (np.tan(radius) * sx, np.tan(radius) * sy)

    def _cloud_threshold(self, cover: float) -> tuple[float, float]:
        """(threshold, softness) of the noise for a cover; softness 0 = no texture (cover 0 or 1)."""
        if cover <= 0.0 or cover >= 1.0:
            return 0.0, 0.0
        sigma = np.hypot(0.75, 0.45)
        soft = 0.6 * sigma
        return float(sigma * ndtri(1.0 - cover) - soft / 2), float(soft)

    def render(self, suns: np.ndarray, covers: np.ndarray, hours: np.ndarray, out: np.ndarray):
        """Render frames into ``out`` (N, h, 2h, 3) float32: sky above the horizon (one
        parallel kernel for all frames), then per frame the sun and the ground lit by both.

        Returns (sun transmittance through cloud (N,), sun disk radiance (N, 3)).
        """
        p = self.p
        n = len(suns)
        scalars = np.zeros((n, 7))
        rgb = np.zeros((n, 3, 3))
        winds = np.ascontiguousarray((self.wind[None, :] * hours[:, None]) % p.cloud_scale)
        sun_rgbs = np.zeros((n, 3))
        for i in range(n):
            sun, cover = suns[i], float(covers[i])
            elevation = float(np.arcsin(np.clip(sun[1], -1, 1)))
            day = float(_smoothstep(-0.12, 0.10, elevation))
            scale = p.sky_radiance * (p.night_level + (1 - p.night_level) * day
                                      * (0.35 + 0.65 * np.sqrt(max(np.sin(elevation), 0.0))))
            sun_rgbs[i] = np.exp(-np.asarray(p.extinction_rgb) * _air_mass(elevation))
            colour = sun_rgbs[i] / sun_rgbs[i].max()
            scalars[i, :5] = (*sun, scale, cover)
            scalars[i, 5:] = self._cloud_threshold(cover)
            rgb[i, 0] = 1.0 + np.array([0.45, -0.05, -0.45]) * np.exp(-max(elevation, 0.0) / 0.12) * day
            rgb[i, 1] = colour
            rgb[i, 2] = p.cloud_brightness * (1.0 - 0.5 * cover * cover) * (0.6 + 0.4 * colour)
        _render_up(self.dirs_up, self.plane, self.haze, self.horizon_weight, *self.textures,
                   self.texels, np.asarray(p.zenith_rgb, dtype=np.float64),
                   np.asarray(p.horizon_rgb, dtype=np.float64), scalars, rgb, winds, out)

        transmittance = np.empty(n)
        disk_radiance = np.empty((n, 3))
        albedo = np.asarray(p.ground_albedo_rgb)
        for i in range(n):
            sun = suns[i]
            threshold, soft = scalars[i, 5:]
            if sun[1] > _HORIZON_Y and soft > 0:
                density = _density(sun[0] / sun[1], sun[2] / sun[1], *self.textures, winds[i],
                                   threshold, soft, self.texels)
            else:
                density = float(covers[i])
            transmittance[i] = np.exp(-p.cloud_optical_depth * density)
            disk_radiance[i] = p.sun_radiance * sun_rgbs[i] * transmittance[i]
            sun_energy = self._splat_sun(sun, disk_radiance[i], out[i])
            irradiance = (np.einsum("rc,rck->k", self.irradiance_weight, out[i, : self.n_up])
                          + sun_energy * max(sun[1], 0.0))
            out[i, self.n_up:] = albedo * irradiance / np.pi
        return transmittance, disk_radiance

    def _splat_sun(self, sun: np.ndarray, radiance: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Add the disk's samples above the horizon to ``out`` (h, 2h, 3); they all fall
        in rows above the horizon (< n_up). Returns the energy added (3,), radiance x sr.
        """
        helper = np.array([0.0, 1.0, 0.0]) if abs(sun[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        t1 = np.cross(sun, helper)
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(sun, t1)
        dx, dy = self.disk
        samples = sun[None, :] + dx[:, None] * t1[None, :] + dy[:, None] * t2[None, :]
        samples /= np.linalg.norm(samples, axis=1, keepdims=True)
        samples = samples[samples[:, 1] > 0.0]
        if len(samples) == 0:
            return np.zeros(3)
        col, row = latlong.direction_to_pixel(samples, self.h)
        c = np.minimum(col.astype(np.intp), self.w - 1)
        r = np.minimum(row.astype(np.intp), self.h - 1)
        pixels, counts = np.unique(r * self.w + c, return_counts=True)
        pr, pc = pixels // self.w, pixels % self.w
        energy_each = self.sun_omega / len(dx)
        value = (counts * energy_each / self.omega[pr])[:, None] * radiance
        out[pr, pc] += value.astype(out.dtype)
        return radiance * energy_each * len(samples)


def _value_noise_1d(t_hours: np.ndarray, spacing_h: float, seed: int) -> np.ndarray:
    """Smooth seeded noise in [0, 1] over absolute time: knots every ``spacing_h`` hours."""
    k = np.floor(t_hours / spacing_h).astype(np.int64)
    frac = t_hours / spacing_h - k
    knots = np.unique(np.concatenate([k, k + 1]))
    values = {int(j): np.random.default_rng([seed, int(j) & 0x7FFFFFFF]).uniform() for j in knots}
    v0 = np.array([values[int(j)] for j in k])
    v1 = np.array([values[int(j) + 1] for j in k])
    s = frac * frac * (3 - 2 * frac)
    return v0 * (1 - s) + v1 * s


def cloud_cover_series(times, *, seed: int) -> np.ndarray:
    """Seeded cloud cover in [0, 1] over time: slow day-to-day weather plus hourly changes.

    A pure function of absolute time and seed (the same instant always has the same
    cover), with spells of clear sky (0) and overcast (1).

    Parameters
    ----------
    times : (N,) float POSIX seconds.
    seed : int

    Returns
    -------
    (N,) float64 cover.
    """
    t = np.atleast_1d(check_array("times", times, finite=True).astype(np.float64)) / 3600.0
    u = 0.65 * _value_noise_1d(t, 24.0, seed) + 0.35 * _value_noise_1d(t, 3.0, seed + 7919)
    return np.clip(2.8 * (u - 0.5) + 0.5, 0.0, 1.0)


def _check_height(height: int) -> int:
    if int(height) != height or height < 2:
        raise InputError(f"height: expected an integer map height >= 2, got {height!r}")
    return int(height)


def procedural_sky(height: int, sun_direction, *, cover: float = 0.3, seed: int = 0,
                   time_s: float = 0.0, params: SkyParams | None = None) -> np.ndarray:
    """One procedural sky map for a given sun direction.

    Parameters
    ----------
    height : int, map height h (width 2h).
    sun_direction : (3,) world vector towards the sun (+y up).
    cover : float in [0, 1], cloud cover.
    seed : int, selects the cloud textures and wind.
    time_s : float, seconds; moves the clouds with the wind.
    params : SkyParams, appearance (defaults if None).

    Returns
    -------
    (h, 2h, 3) float32 linear radiance.
    """
    height = _check_height(height)
    sun = check_array("sun_direction", sun_direction, ndim=1, last=3, finite=True).astype(np.float64)
    if np.linalg.norm(sun) == 0:
        raise InputError("sun_direction: expected a non-zero vector")
    if not 0.0 <= cover <= 1.0:
        raise InputError(f"cover: expected a value in [0, 1], got {cover}")
    renderer = _SkyRenderer(height, seed, params or SkyParams())
    out = np.empty((1, height, 2 * height, 3), dtype=np.float32)
    renderer.render((sun / np.linalg.norm(sun))[None, :], np.array([float(cover)]),
                    np.array([time_s / 3600.0]), out)
    return out[0]


def sky_sequence(times, latitude_deg: float, longitude_deg: float, height: int, *, seed: int,
                 cover=None, north_heading_deg: float = 0.0,
                 params: SkyParams | None = None) -> SkySequence:
    """Skies over a site at the given instants: sun at its true position, drifting clouds.

    Parameters
    ----------
    times : (N,) float POSIX seconds UTC (or aware datetimes).
    latitude_deg, longitude_deg : float, the site (degrees, north and east positive).
    height : int, map height h (width 2h).
    seed : int, selects the cloud textures, wind and (if ``cover`` is None) the weather.
    cover : None, float or (N,) array in [0, 1]; None = :func:`cloud_cover_series`.
    north_heading_deg : float, compass azimuth world +z points to (0 = north).
    params : SkyParams, appearance (defaults if None).

    Returns
    -------
    SkySequence with ``maps`` (N, h, 2h, 3) float32 and the per-frame truth.
    """
    height = _check_height(height)
    t = as_posix_seconds(times).ravel()
    elevation, azimuth = solar_position(t, latitude_deg, longitude_deg)
    suns = world_sun_direction(elevation, azimuth, north_heading_deg)
    if cover is None:
        covers = cloud_cover_series(t, seed=seed)
    else:
        covers = np.broadcast_to(check_array("cover", cover, finite=True).astype(np.float64), t.shape).copy()
        if covers.size and (covers.min() < 0 or covers.max() > 1):
            raise InputError(f"cover: expected values in [0, 1], got [{covers.min()}, {covers.max()}]")
    renderer = _SkyRenderer(height, seed, params or SkyParams())
    maps = np.empty((len(t), height, 2 * height, 3), dtype=np.float32)
    trans, disk = renderer.render(suns, covers, t / 3600.0, maps)
    radius = np.deg2rad(renderer.p.sun_diameter_deg) / 2
    visible = (elevation > -radius) & (trans > 0.5)
    return SkySequence(maps=maps, times=t, sun_direction=suns, sun_elevation=elevation,
                       sun_azimuth=azimuth, cover=covers, sun_transmittance=trans,
                       sun_disk_radiance=disk, sun_visible=visible)
