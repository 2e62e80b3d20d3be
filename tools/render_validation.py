"""Render relume's path-traced validation scene with Mitsuba 3 (issue 10).

A small city block lit only by an environment map, rendered by a physically based
path tracer that knows nothing of relume's transport representation: a ground plane,
four box buildings of different heights and colours casting shadows, one glossy
facade (rough aluminium) and one mirror-like sloped glass face (a perfect conductor
tilted towards the north, so that the October sun of the site never reaches it: no
sun caustics through a mirror, checked for every light before rendering).

Lights (lat-long maps in relume's convention, :mod:`stages.latlong`):

- ``train``: procedural skies (:func:`stages.synthetic.sky.sky_sequence`) of six
  October days at Boston, each day with its own clouds;
- ``heldout_sky``: skies of a seventh day inside the training days, sun-dominated,
  mixed and overcast;
- ``hdri``: the shipped real HDR maps, resampled and turned so that their sun is in
  the southern sky;
- ``bar_v`` / ``bar_h``: white sliding bars (:func:`stages.lights.sliding_bars`).

Every image is rendered as two independent halves (different sampler seeds); their
difference is the image's own noise level. Outputs (float16 OpenEXR, zip) and a JSON
manifest go to ``--out``; :mod:`pipeline.validation_scene` loads them. An image already
in ``--out`` is kept when the manifest there was rendered with the same settings and
its entry has the same samples and seed and its stored light equals the light now
generated (``--rerender`` renders everything again).

Mitsuba is a validation-only dependency (``pip install relume[validation]``); the
envmap conversion below is plain numpy so that it can be tested without it.

Usage::

    python tools/render_validation.py --out stages/data/validation [--quick] [--rerender]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.imageio import read_channels, read_image, write_image, write_latlong_exr
from pipeline.shipped import SHIPPED_MAPS, shipped_map
from stages.latlong import directions, resample_latlong, rotate_azimuth, solid_angles
from stages.lights import sliding_bars
from stages.solar import solar_position
from stages.synthetic.sky import SkyParams, sky_sequence, sun_solid_angle

LOG = logging.getLogger("render_validation")

SITE = (42.36, -71.06)  # Boston; +z = north, +x = west (stages.solar)


@dataclass(frozen=True)
class TrainDay:
    """One training day of procedural skies.

    Attributes
    ----------
    date : (year, month, day).
    cover : (first, last) cloud cover of the day's frames (linear in between).
    phase : float in [0, 1), offset of the day's instants in steps of the daylight
        span divided by the frames per day: the days' phases interleave, so that
        together they sample the sun's path at distinct places.
    seed : int, the day's cloud seed (added to the settings' seed).
    """

    date: tuple[int, int, int]
    cover: tuple[float, float]
    phase: float
    seed: int


#: In render order: the first FIRST_BATCH_DAYS days were rendered before the test
#: lights, the others were added after them (see :func:`render_order`).
TRAIN_DAYS = (
    TrainDay((2024, 10, 20), (0.0, 0.3), 0 / 6, 101),
    TrainDay((2024, 10, 21), (0.6, 0.2), 2 / 6, 202),
    TrainDay((2024, 10, 23), (0.15, 1.0), 4 / 6, 303),
    TrainDay((2024, 10, 18), (0.1, 0.0), 1 / 6, 404),
    TrainDay((2024, 10, 19), (1.0, 0.4), 3 / 6, 505),
    TrainDay((2024, 10, 24), (0.4, 0.8), 5 / 6, 606),
)
FIRST_BATCH_DAYS = 3
HELDOUT_DAY = (2024, 10, 22)
#: Held-out skies of the fourth day: (hour fraction of the daylight span, cover).
HELDOUT_SKIES = ((0.10, 0.0), (0.35, 0.05), (0.60, 0.0), (0.85, 0.1),
                 (0.20, 0.45), (0.45, 0.55), (0.70, 0.4), (0.95, 0.5),
                 (0.15, 1.0), (0.40, 1.0), (0.65, 1.0), (0.90, 1.0))
MIN_SUN_ELEVATION_DEG = 3.0
#: Compass azimuths (degrees, clockwise from north) given to each real map's sun.
HDRI_SUN_AZIMUTHS = (150.0, 215.0)
#: Cone (degrees) around a real map's brightest pixel counted as its sun.
HDRI_SUN_CONE_DEG = 5.0
BAR_V_POSITIONS = 8
BAR_H_POSITIONS, BAR_H_FRAMES = 8, (0, 1, 2, 3)  # the upper half of the sliding range
#: The mirror's normal: north, tilted up by this angle (degrees above the horizon).
MIRROR_TILT_DEG = 30.0
#: The sun must stay this far (degrees) behind the mirror's plane.
MIRROR_SUN_MARGIN_DEG = 6.0


@dataclass(frozen=True)
class RenderSettings:
    """What the renderer is asked for.

    Attributes
    ----------
    width, height : int, image size in pixels.
    spp_train, spp_test : int, samples per pixel of each of the two halves of a training
        and of a test image (Mitsuba's low-discrepancy sampler: powers of 4).
    max_depth : int, Mitsuba path depth (-1 = unlimited); 5 = up to 4 bounces.
    map_height : int, lat-long height h of every light (width 2h).
    upsample : int, even nearest-neighbour factor of the map handed to Mitsuba.
    frames_per_day : int, training skies per day.
    threads : int, Mitsuba worker threads.
    seed : int, base sampler seed (each image half gets its own).
    mask_spp : int, samples per pixel of the sky-visibility pass.
    """

    width: int = 96
    height: int = 72
    spp_train: int = 64
    spp_test: int = 256
    max_depth: int = 5
    map_height: int = 64
    upsample: int = 4
    frames_per_day: int = 20
    threads: int = 2
    seed: int = 0
    mask_spp: int = 64

    def __post_init__(self):
        for name in ("spp_train", "spp_test", "mask_spp"):
            n = getattr(self, name)
            if n < 1 or 4 ** round(np.log(n) / np.log(4)) != n:
                raise ValueError(f"{name}: the low-discrepancy sampler takes a power of 4, got {n}")


QUICK = RenderSettings(width=32, height=24, spp_train=16, spp_test=16, frames_per_day=3,
                       mask_spp=16)


# ---------------------------------------------------------------- envmap conversion

def mitsuba_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's envmap coordinates of world directions (no ``to_world``).

    ``u = atan2(x, -z) / 2 pi`` wrapped to [0, 1), ``v = acos(y) / pi``.

    Parameters
    ----------
    d : (..., 3) float directions (need not be unit).

    Returns
    -------
    u, v : (...) float64 in [0, 1).
    """
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = np.mod(np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
    return u, v


def to_mitsuba_texels(latlong: np.ndarray, upsample: int = 4) -> np.ndarray:
    """Our piecewise-constant lat-long map as the texels of a Mitsuba ``envmap``.

    Mitsuba interpolates its texels bilinearly, columns at ``u = (c + 0.5) / Wm``
    (wrapping) and rows at ``v = r / (Hm - 1)`` (first and last rows on the poles);
    its ``u`` runs the same way as our column coordinate and its ``v`` as our row
    coordinate. The map is upsampled by nearest neighbour: ``Wm = s W`` columns,
    texel column c taking our column ``c // s``; ``Hm = s H + 1`` rows, texel row r
    (at ``v = r / (s H)``) taking our row ``r / s`` when it is inside a row, and the
    mean of the two rows it separates when it falls on their edge. With s even,
    every pixel centre of ours falls on or between texels of its own value, so the
    emitter equals the map there, and each edge is a ramp symmetric about it.

    Parameters
    ----------
    latlong : (H, 2H, 3) float linear radiance.
    upsample : int, even s >= 2.

    Returns
    -------
    (s H + 1, 2 s H, 3) float32 texels.
    """
    if upsample < 2 or upsample % 2:
        raise ValueError(f"upsample: expected an even factor >= 2, got {upsample}")
    arr = np.asarray(latlong, dtype=np.float32)
    h = arr.shape[0]
    cols = np.repeat(arr, upsample, axis=1)
    r = np.arange(upsample * h + 1)
    inside = np.minimum(r // upsample, h - 1)
    above = np.maximum(r // upsample - 1, 0)
    on_edge = (r % upsample == 0)[:, None, None]
    return np.where(on_edge, 0.5 * (cols[inside] + cols[above]), cols[inside]).astype(np.float32)


def mitsuba_lookup(texels: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Radiance Mitsuba's ``envmap`` returns for directions ``d`` (a numpy model).

    Parameters
    ----------
    texels : (Hm, Wm, 3) as from :func:`to_mitsuba_texels`.
    d : (..., 3) world directions.

    Returns
    -------
    (..., 3) float64 bilinear interpolation of the texels at :func:`mitsuba_uv`.
    """
    hm, wm = texels.shape[:2]
    u, v = mitsuba_uv(d)
    x = u * wm - 0.5
    y = v * (hm - 1)
    x0 = np.floor(x)
    y0 = np.minimum(np.floor(y), hm - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    c0 = x0.astype(np.intp) % wm
    c1 = (c0 + 1) % wm
    r0 = y0.astype(np.intp)
    t = texels.astype(np.float64)
    top = t[r0, c0] * (1 - fx) + t[r0, c1] * fx
    bottom = t[r0 + 1, c0] * (1 - fx) + t[r0 + 1, c1] * fx
    return top * (1 - fy) + bottom * fy


# ---------------------------------------------------------------- lights

@dataclass(frozen=True)
class Light:
    """One light of the validation set: its map and what the manifest says of it."""

    name: str
    group: str
    latlong: np.ndarray
    day: str | None
    time_utc: str | None
    sun_share: float
    sun: np.ndarray | None = None
    cover: float | None = None


def _utc(day: tuple[int, int, int]) -> float:
    return datetime(*day, tzinfo=timezone.utc).timestamp()


def _daylight_span(day: tuple[int, int, int]) -> tuple[float, float]:
    """First and last instant of a day (POSIX s) with the sun above the minimum elevation."""
    t = _utc(day) + np.arange(0, 86400, 60.0)
    up = t[solar_position(t, *SITE)[0] > np.deg2rad(MIN_SUN_ELEVATION_DEG)]
    return float(up[0]), float(up[-1])


def _sky_lights(day, fractions, covers, group, prefix, map_height, seed) -> list[Light]:
    t0, t1 = _daylight_span(day)
    times = t0 + np.asarray(fractions) * (t1 - t0)
    sky = sky_sequence(times, *SITE, map_height, seed=seed, cover=np.asarray(covers))
    omega = solid_angles(map_height)
    maps = _as_half(sky.maps)
    total = (maps.astype(np.float64) * omega[None, :, None, None]).sum(axis=(1, 2)).mean(-1)
    sun = sky.sun_disk_radiance.mean(-1) * sun_solid_angle(SkyParams().sun_diameter_deg)
    share = np.where(sky.sun_elevation > 0, sun, 0.0) / total
    out = []
    for i, t in enumerate(times):
        stamp = datetime.fromtimestamp(t, tz=timezone.utc)
        out.append(Light(f"{prefix}_{stamp:%Y%m%dT%H%M}", group, maps[i], stamp.date().isoformat(),
                         stamp.isoformat(timespec="seconds"), float(share[i]), sky.sun_direction[i],
                         float(sky.cover[i])))
    return out


def training_lights(settings: RenderSettings) -> list[Light]:
    """Procedural skies of the training days (``settings.frames_per_day`` each), in TRAIN_DAYS order.

    Frame j of a day with phase p falls at (j + p) / n of its daylight span: the six
    phases are sixths of a step, so that together the days sample the sun's path
    6 n times, not n times six-fold.
    """
    out = []
    n = settings.frames_per_day
    for day in TRAIN_DAYS:
        fractions = (np.arange(n) + day.phase) / n
        covers = np.linspace(*day.cover, n)
        out += _sky_lights(day.date, fractions, covers, "train", "train", settings.map_height,
                           settings.seed + day.seed)
    return out


def _hdri_lights(map_height: int) -> list[Light]:
    out = []
    dirs = directions(map_height)
    omega = solid_angles(map_height)[:, None]
    for path in map(shipped_map, SHIPPED_MAPS):
        latlong, _ = read_image(path)
        small = resample_latlong(latlong, map_height)
        peak = np.unravel_index(np.argmax(small.mean(-1) * (dirs[..., 1] > 0)), small.shape[:2])
        x, _, z = dirs[peak]
        longitude = np.rad2deg(np.arctan2(x, z))
        for azimuth in HDRI_SUN_AZIMUTHS:
            turned = _as_half(rotate_azimuth(small, -azimuth - longitude))
            energy = turned.astype(np.float64).mean(-1) * omega
            cone = np.cos(np.deg2rad(HDRI_SUN_CONE_DEG))
            peak_t = np.unravel_index(np.argmax(turned.mean(-1) * (dirs[..., 1] > 0)), turned.shape[:2])
            share = energy[(dirs @ dirs[peak_t]) >= cone].sum() / energy.sum()
            out.append(Light(f"hdri_{path.stem}_az{azimuth:.0f}", "hdri", turned, None, None,
                             float(share), dirs[peak_t]))
    return out


def _bar_lights(map_height: int) -> list[Light]:
    vertical = sliding_bars(map_height, orientation="vertical", positions=BAR_V_POSITIONS)
    horizontal = sliding_bars(map_height, orientation="horizontal", positions=BAR_H_POSITIONS,
                              frames=list(BAR_H_FRAMES))
    return ([Light(f"bar_v{i}", "bar_v", _as_half(m), None, None, 0.0) for i, m in enumerate(vertical)]
            + [Light(f"bar_h{BAR_H_FRAMES[i]}", "bar_h", _as_half(m), None, None, 0.0)
               for i, m in enumerate(horizontal)])


def test_lights(settings: RenderSettings) -> list[Light]:
    """Held-out skies of the fourth day, the real maps (two turns each) and the bars."""
    fractions, covers = zip(*HELDOUT_SKIES)
    return (_sky_lights(HELDOUT_DAY, fractions, covers, "heldout_sky", "heldout",
                        settings.map_height, settings.seed + 1009)
            + _hdri_lights(settings.map_height) + _bar_lights(settings.map_height))


def _as_half(maps: np.ndarray) -> np.ndarray:
    """float32 maps rounded to float16 values: what is stored is what was rendered."""
    return np.asarray(maps, dtype=np.float16).astype(np.float32)


def mirror_normal() -> np.ndarray:
    """Unit normal of the mirror face: north (+z), tilted up by MIRROR_TILT_DEG."""
    a = np.deg2rad(MIRROR_TILT_DEG)
    return np.array([0.0, np.sin(a), np.cos(a)])


def check_mirror_unlit(light: Light) -> None:
    """Raise if the light's sun could reach the mirror face (a sun caustic no path tracer samples).

    The sun is the true one of a procedural sky and the brightest pixel above the
    horizon of a real map; bars have none.
    """
    if light.sun is None:
        return
    sun = light.sun
    limit = -np.sin(np.deg2rad(MIRROR_SUN_MARGIN_DEG))
    if float(sun @ mirror_normal()) > limit:
        raise ValueError(f"{light.name}: its sun {sun.round(3)} reaches the mirror face "
                         f"(normal {mirror_normal().round(3)}); turn the light or move the mirror")


# ---------------------------------------------------------------- scene

_DIFFUSE = {
    "ground": (0.22, 0.21, 0.20),
    "plaza": (0.55, 0.52, 0.46),
    "brick": (0.50, 0.22, 0.15),
    "beige": (0.62, 0.56, 0.42),
    "teal": (0.15, 0.42, 0.40),
    "yellow": (0.70, 0.58, 0.18),
}
#: Boxes: (material, centre x, centre z, size x, size z, height) in metres.
_BUILDINGS = (
    ("brick", 7.0, -7.0, 8.0, 8.0, 22.0),
    ("beige", -9.0, -6.0, 8.0, 10.0, 12.0),
    ("teal", 9.0, 9.0, 7.0, 6.0, 8.0),
    ("yellow", -10.0, 11.0, 6.0, 5.0, 5.0),
)
_CAMERA = {"origin": (-30.0, 21.0, 30.0), "target": (0.0, 3.0, 0.0), "fov": 52.0}


def _bsdf(name: str) -> dict:
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(_DIFFUSE[name])}}


def _rectangle(mi, centre, right, up, bsdf) -> dict:
    """A rectangle centred at ``centre`` spanning +-right and +-up; normal = right x up."""
    c, r, u = (np.asarray(a, dtype=np.float64) for a in (centre, right, up))
    n = np.cross(r, u)
    n /= np.linalg.norm(n)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = r, u, n, c
    return {"type": "rectangle", "to_world": mi.ScalarTransform4f(matrix.tolist()), "bsdf": bsdf}


def scene_dict(mi, texels: np.ndarray, settings: RenderSettings, seed: int, *,
               spp: int, max_depth: int | None = None,
               black: bool = False) -> dict:
    """The Mitsuba scene under one envmap (texels from :func:`to_mitsuba_texels`).

    ``black`` turns every surface black (the sky-visibility pass).
    """
    t = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth or settings.max_depth},
        "sensor": {
            "type": "perspective", "fov": _CAMERA["fov"],
            "to_world": t().look_at(origin=list(_CAMERA["origin"]), target=list(_CAMERA["target"]),
                                     up=[0, 1, 0]),
            "sampler": {"type": "ldsampler", "sample_count": spp, "seed": seed},
            "film": {"type": "hdrfilm", "width": settings.width, "height": settings.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        },
        "sky": {"type": "envmap", "bitmap": mi.Bitmap(texels)},
    }
    black_bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}

    def material(name):
        return black_bsdf if black else _bsdf(name)

    scene["ground"] = _rectangle(mi, (0, 0, 0), (200, 0, 0), (0, 0, -200), material("ground"))
    scene["plaza"] = _rectangle(mi, (-2, 0.01, 2), (5, 0, 0), (0, 0, -5), material("plaza"))
    for k, (mat, cx, cz, sx, sz, height) in enumerate(_BUILDINGS):
        scene[f"building{k}"] = {
            "type": "cube", "bsdf": material(mat),
            "to_world": t().translate([cx, height / 2, cz]).scale([sx / 2, height / 2, sz / 2]),
        }
    # glossy facade: the east face (-x) of the beige block, inset from its edges
    _, cx, cz, sx, sz, height = _BUILDINGS[1]
    glossy = black_bsdf if black else {"type": "roughconductor", "material": "Al",
                                       "distribution": "ggx", "alpha": 0.15}
    scene["glossy"] = _rectangle(mi, (cx - sx / 2 - 0.02, height / 2 + 0.5, cz), (0, 0, sz / 2 - 0.6),
                                 (0, height / 2 - 1.5, 0), glossy)
    # mirror: a sloped glass face leaning on the brick tower's north side, facing north-up
    _, cx, cz, sx, sz, _ = _BUILDINGS[0]
    n = mirror_normal()
    along = np.array([0.0, n[2], -n[1]])  # up the slope, towards the tower
    half_len = 5.0
    foot = np.array([cx, 0.0, cz + sz / 2 + 2 * half_len * n[1]])
    mirror = black_bsdf if black else {"type": "conductor", "material": "none"}
    scene["mirror"] = _rectangle(mi, foot + half_len * along, (sx / 2 - 0.3, 0, 0),
                                 half_len * along, mirror)
    return scene


# ---------------------------------------------------------------- rendering

def render_image(mi, latlong: np.ndarray, settings: RenderSettings, seed: int, spp: int) -> np.ndarray:
    """Render the scene under one map with one sampler seed: (H, W, 3) float32."""
    texels = to_mitsuba_texels(latlong, settings.upsample)
    scene = mi.load_dict(scene_dict(mi, texels, settings, seed, spp=spp))
    return np.asarray(mi.render(scene, seed=seed), dtype=np.float32)[..., :3]


def sky_visibility(mi, settings: RenderSettings) -> np.ndarray:
    """(H, W) float32 share of each pixel's samples that see the sky directly."""
    h = settings.map_height
    white = np.ones((h * settings.upsample + 1, 2 * h * settings.upsample, 3), dtype=np.float32)
    scene = mi.load_dict(scene_dict(mi, white, settings, settings.seed, spp=settings.mask_spp,
                                    max_depth=1, black=True))
    return np.asarray(mi.render(scene), dtype=np.float32)[..., :3].mean(-1)


def _write_light(out: Path, light: Light) -> None:
    write_latlong_exr(out / "lights" / f"{light.name}.exr", light.latlong, pixel_type="half")


def _noise(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Relative RMS noise of the mean of two halves: ||a - b|| / (2 ||(a + b) / 2||) over mask."""
    m = 0.5 * (a + b)
    return float(np.sqrt(((a - b)[mask] ** 2).sum()) / (2 * np.sqrt((m[mask] ** 2).sum())))


def render_order(train: list[Light], test: list[Light], settings: RenderSettings) -> list[Light]:
    """Every light in the order that gives its images their sampler seeds.

    The first FIRST_BATCH_DAYS training days, then the test lights, then the training
    days added later: image i's halves get seeds ``settings.seed + 2 i`` and ``+ 1``,
    so adding days left the seeds of the images rendered before them unchanged.
    """
    first = FIRST_BATCH_DAYS * settings.frames_per_day
    return train[:first] + test + train[first:]


def _same_settings(manifest: dict, settings: RenderSettings) -> bool:
    """Whether a manifest was rendered with these settings (the thread count aside)."""
    ours = {k: v for k, v in asdict(settings).items() if k != "threads"}
    return {k: v for k, v in manifest.get("settings", {}).items() if k != "threads"} == ours


def _previous_entries(out: Path, settings: RenderSettings) -> dict[str, dict]:
    """Manifest entries already in ``out`` by light name; none if its settings differ."""
    path = out / "manifest.json"
    if not path.is_file():
        return {}
    manifest = json.loads(path.read_text())
    if not _same_settings(manifest, settings):
        LOG.info("%s: other render settings, rendering everything", path)
        return {}
    return {e["name"]: e for e in manifest["lights"]}


def _kept(out: Path, light: Light, entry: dict | None, spp: int, seed: int) -> bool:
    """Whether the image already rendered for ``entry`` is this light's, with these samples."""
    if entry is None or entry.get("seed") != seed or entry.get("spp") != 2 * spp:
        return False
    image, stored = out / "images" / f"{light.name}.exr", out / "lights" / f"{light.name}.exr"
    if not (image.is_file() and stored.is_file()):
        return False
    return bool(np.array_equal(read_image(stored)[0], light.latlong))


def _sky_mask(mi, out: Path, settings: RenderSettings, reuse: bool) -> np.ndarray:
    """(H, W) bool pixels no sample of which sees the sky; ``mask.exr`` rendered unless reused."""
    path = out / "mask.exr"
    if reuse and path.is_file():
        return read_channels(path, ("mask",))[0][..., 0] > 0.5
    visible = sky_visibility(mi, settings)
    mask = visible == 0
    write_image(path, np.stack([mask.astype(np.float32), visible], -1), pixel_type="half",
                channels=("mask", "sky"))
    return mask


def render_all(out: Path, settings: RenderSettings, rerender: bool = False) -> dict:
    """Render every light's two halves into ``out``; return the manifest (also written).

    Images already there for the same light, settings, samples and seed are kept
    (their manifest entries with them) unless ``rerender``.
    """
    import drjit as dr  # validation-only dependencies
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    mi.set_log_level(mi.LogLevel.Warn)
    dr.set_thread_count(settings.threads)
    lights = render_order(training_lights(settings), test_lights(settings), settings)
    for light in lights:
        check_mirror_unlit(light)
    previous = {} if rerender else _previous_entries(out, settings)
    (out / "lights").mkdir(parents=True, exist_ok=True)
    (out / "images").mkdir(parents=True, exist_ok=True)

    mask = _sky_mask(mi, out, settings, reuse=bool(previous))
    entries, kept = [], 0
    start = time.perf_counter()
    for i, light in enumerate(lights):
        t0 = time.perf_counter()
        spp = settings.spp_train if light.group == "train" else settings.spp_test
        seed = settings.seed + 2 * i
        entry = previous.get(light.name)
        if _kept(out, light, entry, spp, seed):
            entries.append(entry)
            kept += 1
            continue
        a, b = (render_image(mi, light.latlong, settings, seed + k, spp) for k in (0, 1))
        # train images keep only the mean; test images keep both halves
        _write_light(out, light)
        path = out / "images" / f"{light.name}.exr"
        if light.group == "train":
            write_image(path, 0.5 * (a + b), pixel_type="half")
        else:
            write_image(path, np.concatenate([a, b], -1), pixel_type="half",
                        channels=("h0.R", "h0.G", "h0.B", "h1.R", "h1.G", "h1.B"))
        noise = _noise(a, b, mask)
        entries.append({"name": light.name, "group": light.group, "day": light.day,
                        "time_utc": light.time_utc, "cover": light.cover,
                        "sun_share": round(light.sun_share, 5), "noise": round(noise, 6),
                        "spp": 2 * spp, "seed": seed, "seconds": round(time.perf_counter() - t0, 1)})
        LOG.info("%3d/%d %-28s noise %.4f  %.1f s", i + 1, len(lights), light.name,
                 noise, time.perf_counter() - t0)
    LOG.info("this run: %d images rendered, %d kept, %.0f s", len(lights) - kept, kept,
             time.perf_counter() - start)
    manifest = {
        "format": 1,
        "renderer": f"mitsuba {mi.__version__} scalar_rgb, path tracer",
        "settings": asdict(settings),
        "site": {"latitude_deg": SITE[0], "longitude_deg": SITE[1], "world": "+y up, +z north, +x west"},
        "noise_definition": "||h0 - h1|| / (2 ||(h0 + h1) / 2||) over the mask: the relative "
                            "RMS noise of the stored mean image",
        "render_seconds_definition": "sum of the images' seconds (each image's own render, "
                                     "whichever run rendered it)",
        "render_seconds": round(sum(e["seconds"] for e in entries), 1),
        "mask_pixels": int(mask.sum()),
        "lights": entries,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--quick", action="store_true", help="tiny images, few frames (a smoke run)")
    parser.add_argument("--threads", type=int, help="Mitsuba threads (overrides)")
    parser.add_argument("--rerender", action="store_true",
                        help="render every image again, keeping none already in --out")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else RenderSettings()
    if args.threads:
        settings = replace(settings, threads=args.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    manifest = render_all(args.out, settings, rerender=args.rerender)
    LOG.info("%d images, %.0f s of rendering in all", len(manifest["lights"]), manifest["render_seconds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
