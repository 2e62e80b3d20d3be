"""Raw probe photographs of the validation scene's skies, with their truth (issue 19, item 4).

The path-traced scene (:mod:`pipeline.validation_scene`) gives the city under known
full-sphere maps; here a chrome sphere is photographed under the same maps by a ray
tracer that knows nothing of relume's unwrap or fill
(:func:`stages.synthetic.probe.render_probe`: camera rays traced forward, reflected off
the sphere, the map read along them), so the whole capture path (circle detection,
unwrap, fill, classification, the fit on the unwrapped maps) can be held to the truth:
the true circle, the true maps, the true labels, the images the city really gave.

The rig (:class:`ProbeRig`) is a rooftop probe: a perspective camera 8 sphere radii
away filling about 90% of its frame, looking north and a little down, so that the
blind spot behind the sphere lies round the northern horizon, where the site's sun
never goes. The photographs show the sky all round the sphere, a skyline of dark
blocks behind it (only within ``skyline_deg`` of the viewing direction: the cone the
probe cannot see, so the truth maps stay the maps the city was rendered with), the
camera's own reflection (a dark body at the sphere's centre), a mirror of the rig's
reflectance and seeded sensor noise. The probe's clock runs ``clock_offset_s`` ahead of
UTC.

The site's sequence (:func:`site_frames`) is the training skies, the held-out skies
and dusk skies of the training days (the procedural sky after sunset, at the sun
elevations :data:`DUSK_ELEVATIONS_DEG`), each with its truth label:
a dusk frame is ``too_dark`` when the sun is below civil twilight
(:data:`pipeline.demo_site.DARK_ELEVATION_DEG`), else ``ok``; a daylight sky gets the label
the classification rules give its true full-sphere map (no probe, no blind spot, no fill:
:func:`stages.classify.classify_sky` with default thresholds against the true maps' lit
median), so that the capture path is held to what the sky itself shows. (The sun's disc of
the procedural sky carries 0.45-0.52 of the upper hemisphere's light in most sunny frames,
right at the rule's majority, so a truth from the disc's energy alone would turn on the
third decimal of the measure.)
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from pipeline.demo_site import DARK_ELEVATION_DEG
from pipeline.validation_scene import ValidationScene
from stages.errors import InputError
from stages.classify import ClassifyThresholds, classify_sky, site_reference_energy, sky_measures
from stages.glints import SunSite
from stages.latlong import direction_to_pixel, solid_angles
from stages.solar import solar_position, sun_vectors
from stages.synthetic.probe import render_probe, rooftop_geometry, sample_latlong_bilinear, with_skyline
from stages.synthetic.sky import sky_sequence
from stages.unwrap_geometry import ProbeGeometry

#: Sun elevations (degrees) of the dusk frames, one evening frame each per training day:
#: three before civil twilight ends (the last just before, at about 0.7% of the lit median
#: energy of the procedural sky), three after (the first just after, at about 0.5%).
DUSK_ELEVATIONS_DEG = (-3.0, -5.0, -5.8, -6.05, -6.6, -8.0)


@dataclass(frozen=True)
class ProbeRig:
    """The probe camera, the sphere and how the photographs are rendered.

    Attributes
    ----------
    size : int, probe image side, pixels.
    reflectance : float in (0, 1], the mirror's reflectance (1: perfect mirror, 0.6: chrome).
    distance, fov_deg : camera distance (sphere radii) and field of view (degrees).
    heading_deg, tilt_deg : the camera's viewing direction (``ProbeGeometry``).
    offset_px : (dx, dy) of the sphere's centre from the frame's centre, pixels.
    supersample : int, rays per pixel along each axis.
    noise : float, relative sensor noise (seeded).
    skyline_deg : float, the skyline's blocks stand within this angle of the viewing direction.
    clock_offset_s : float, probe clock minus UTC, seconds.
    """

    size: int = 256
    reflectance: float = 1.0
    distance: float = 8.0
    fov_deg: float = 16.0
    heading_deg: float = 0.0
    tilt_deg: float = -5.0
    offset_px: tuple[float, float] = (0.3, -0.2)
    supersample: int = 2
    noise: float = 0.01
    skyline_deg: float = 20.0
    clock_offset_s: float = 60.0

    def geometry(self) -> ProbeGeometry:
        """The true probe geometry (circle and camera)."""
        return rooftop_geometry(self.size, distance=self.distance, fov_deg=self.fov_deg,
                                offset_px=self.offset_px, heading_deg=self.heading_deg,
                                tilt_deg=self.tilt_deg)


@dataclass(frozen=True)
class SiteFrames:
    """The site's sky frames: truth maps, times, truth labels.

    Attributes
    ----------
    maps : (N, h, 2h, 3) float32, the true full-sphere maps.
    names : tuple of N str.
    kinds : tuple of N str: ``train``, ``heldout_sky`` or ``dusk``.
    times_s : (N,) float64 POSIX seconds UTC.
    labels : tuple of N str, the truth (module docstring).
    sun_elevation_deg : (N,) float64.
    """

    maps: np.ndarray
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    times_s: np.ndarray
    labels: tuple[str, ...]
    sun_elevation_deg: np.ndarray


def scene_site(scene: ValidationScene) -> SunSite:
    """The validation scene's site (its manifest's ``site``; world +z north)."""
    site = scene.manifest.get("site")
    if not site or "latitude_deg" not in site or "longitude_deg" not in site:
        raise InputError("validation manifest: lacks site.latitude_deg / site.longitude_deg")
    return SunSite(float(site["latitude_deg"]), float(site["longitude_deg"]))


def site_frames(scene: ValidationScene, *, dusk_elevations_deg=DUSK_ELEVATIONS_DEG,
                dusk_cover: float = 0.3) -> SiteFrames:
    """The scene's training and held-out skies and dusk skies of its training days, with truth.

    Parameters
    ----------
    scene : ValidationScene.
    dusk_elevations_deg : sun elevations of the evening dusk frames of each training day.
    dusk_cover : cloud cover of the dusk skies.

    Returns
    -------
    SiteFrames, the training frames first (in the scene's order), then the held-out
    skies, then the dusk frames.
    """
    site = scene_site(scene)
    entries = {e["name"]: e for e in scene.manifest["lights"]}
    held = [i for i, g in enumerate(scene.test_groups) if g == "heldout_sky"]
    rows = [(scene.train_lights[i], entries[n]) for i, n in enumerate(scene.train_names)]
    rows += [(scene.test_lights[i], entries[scene.test_names[i]]) for i in held]
    maps = [m for m, _ in rows]
    names = [e["name"] for _, e in rows]
    kinds = [e["group"] for _, e in rows]
    times = [datetime.fromisoformat(e["time_utc"]).timestamp() for _, e in rows]
    labels = _rule_labels(np.stack(maps), np.asarray(times), site)
    height = scene.train_lights.shape[1]
    for k, day in enumerate(sorted({e["day"] for _, e in rows if e["group"] == "train"})):
        t = _evening_times(day, site, dusk_elevations_deg)
        dusk = sky_sequence(t, site.latitude_deg, site.longitude_deg, height, seed=1000 + k, cover=dusk_cover)
        for i, when in enumerate(t):
            maps.append(dusk.maps[i])
            names.append(f"dusk_{datetime.fromtimestamp(when, tz=timezone.utc):%Y%m%dT%H%M%S}")
            kinds.append("dusk")
            times.append(float(when))
            labels.append("too_dark" if np.rad2deg(dusk.sun_elevation[i]) < DARK_ELEVATION_DEG else "ok")
    times_arr = np.asarray(times)
    elevation = np.rad2deg(solar_position(times_arr, site.latitude_deg, site.longitude_deg)[0])
    return SiteFrames(np.stack(maps).astype(np.float32), tuple(names), tuple(kinds), times_arr,
                      tuple(labels), elevation)


def _rule_labels(maps: np.ndarray, times_s: np.ndarray, site: SunSite) -> list[str]:
    """The label each true full-sphere map earns under the classification rules (default
    thresholds, the sun where the solar model puts it, the maps' own lit median)."""
    thresholds = ClassifyThresholds()
    suns = sun_vectors(times_s, site.latitude_deg, site.longitude_deg, site.north_heading_deg)
    measures = [sky_measures(m, sun_direction=s, params=thresholds) for m, s in zip(maps, suns)]
    reference = site_reference_energy([m["total_energy"] for m in measures], thresholds.lit_fraction)
    return [classify_sky(m, thresholds, reference_energy=reference)[0] for m in measures]


def _evening_times(day: str, site: SunSite, elevations_deg) -> np.ndarray:
    """POSIX seconds of the first instants after the day's noon with the sun below each elevation."""
    start = datetime.fromisoformat(f"{day}T00:00:00+00:00").timestamp()
    t = start + np.arange(0.0, 1.5 * 86400, 5.0)
    el = np.rad2deg(solar_position(t, site.latitude_deg, site.longitude_deg)[0])
    noon = int(np.argmax(el[: len(t) * 2 // 3]))
    out = []
    for target in elevations_deg:
        below = np.flatnonzero(el[noon:] < target)
        if below.size == 0:
            raise InputError(f"dusk_elevations_deg: the sun never sinks below {target} deg on {day}")
        out.append(t[noon + below[0]])
    return np.asarray(out)


def probe_photos(maps: np.ndarray, rig: ProbeRig, *, seed: int = 0, suns: np.ndarray | None = None
                 ) -> np.ndarray:
    """Photograph the sphere under each map (module docstring).

    Parameters
    ----------
    maps : (N, h, 2h, 3) float, full-sphere lat-long maps.
    rig : ProbeRig.
    seed : int, seeds each frame's noise and textures (``seed + i``) and the skyline.
    suns : (N, 3) float, optional, the apparent sun's unit direction of each map (NaN rows:
        none). A map's sun is a disc splatted into the one or two pixels holding it
        (:mod:`stages.synthetic.sky`), which would put every glint at a pixel centre of
        the map; the photograph draws that excess energy instead as a lobe of
        :data:`SUN_LOBE_DEG` standard deviation at the sun's direction (a sun seen through
        a slightly soft lens), so the glints are where a real sun's would be.

    Returns
    -------
    (N, size, size, 3) float32 linear radiance.
    """
    geometry = rig.geometry()
    forward = geometry.basis()[2]
    out = np.empty((len(maps), rig.size, rig.size, 3), np.float32)
    for i, latlong in enumerate(maps):
        table = np.asarray(latlong, np.float64)
        sun = None if suns is None or not np.isfinite(suns[i]).all() else np.asarray(suns[i], np.float64)
        env = _environment(table, sun)
        env = with_skyline(env, seed, axis=forward, within_deg=rig.skyline_deg)
        out[i], _ = render_probe(env, geometry, rig.size, supersample=rig.supersample, background="sky",
                                 reflectance=rig.reflectance, noise=rig.noise, seed=seed + i)
    return out


#: Standard deviation of the photographed sun's lobe, degrees (:func:`probe_photos`).
SUN_LOBE_DEG = 0.5
_SUN_EXCESS = 10.0  # pixels brighter than this many times their ring's median hold the splatted sun


def _environment(table: np.ndarray, sun: np.ndarray | None):
    """Radiance along directions: the map (bilinear) with its splatted sun redrawn at ``sun``."""
    if sun is None or sun[1] <= 0:
        return lambda d: sample_latlong_bilinear(table, d)
    h = table.shape[0]
    col, row = direction_to_pixel(sun, h)
    r0, c0 = min(int(row), h - 1), int(col) % (2 * h)
    rows = np.clip(np.arange(r0 - 2, r0 + 3), 0, h - 1)
    cols = np.arange(c0 - 2, c0 + 3) % (2 * h)
    patch = table[np.ix_(rows, cols)]
    ring = np.ones((5, 5), bool)
    ring[1:4, 1:4] = False
    background = np.median(patch[ring], axis=0)
    lum, lum_bg = patch.mean(axis=-1), max(float(background.mean()), 1e-12)
    core = np.zeros((5, 5), bool)
    core[1:4, 1:4] = lum[1:4, 1:4] > _SUN_EXCESS * lum_bg
    if not core.any():
        return lambda d: sample_latlong_bilinear(table, d)
    omega = solid_angles(h)[rows][:, None] * np.ones((1, 5))
    energy = ((patch - background) * core[..., None] * omega[..., None]).sum(axis=(0, 1))
    flat = table.copy()
    for (a, b) in zip(*np.nonzero(core)):
        flat[rows[a], cols[b]] = background
    sigma = np.radians(SUN_LOBE_DEG)
    peak = energy / (2 * np.pi * sigma ** 2)

    def lookup(d: np.ndarray) -> np.ndarray:
        cos = np.clip(d @ sun, -1.0, 1.0)
        near = cos > np.cos(6 * sigma)
        out = sample_latlong_bilinear(flat, d)
        theta2 = 2.0 * (1.0 - cos[near])  # |d - sun|^2, the small-angle theta^2
        out[near] += np.exp(-theta2 / (2 * sigma ** 2))[:, None] * peak
        return out

    return lookup
