"""``relume bench unwrap``: chrome sphere -> lat-long, ours vs skylibs vs the exact-inverse floor.

Captures like a real rooftop probe: a perspective camera at about 8 sphere radii
with a 16-degree field of view, 256 x 256 pixels, sphere radius 115 px. Each scene
is a procedural cloudy sky (:mod:`stages.synthetic.sky`, family "sky") or one of the
shipped HDR maps (family "hdri"), its own sun capped, plus an analytic sun of known
direction and energy (a narrow Gaussian lobe holding 60% of the energy),
photographed by the forward mirror-ball model of :mod:`stages.synthetic.probe`
without the camera body. The truth is the
same continuous environment averaged over every lat-long pixel (8 x 8 samples).

Rows: ``ours`` (precomputed map, 4 x 4 anti-aliased sub-samples), ``exact-inverse``
(the probe's resolution floor: the exact inverse map sampled densely, 12 x 12 or
8 x 8 with ``--quick``), ``naive`` (the exact
map, one bilinear sample per pixel, no anti-aliasing) and ``skylibs``
(``envmap`` sphere -> latlong, which assumes an orthographic camera). Error:
solid-angle-weighted relative RMS over our valid directions with cones of 8 degrees
around the true and the method's own sun excluded; sun-direction error (degrees);
relative total-energy error over the same valid directions, sun included; time per
probe (the map build is reported separately, the runner reuses it).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings

import cv2
import numpy as np

from pipeline.bench import description
from pipeline.imageio import read_image
from pipeline.shipped import shipped_map
from stages.colour import luminance
from stages.errors import RelumeError
from stages.latlong import directions, solid_angles
from stages.synthetic.probe import render_probe, sample_latlong_bilinear
from stages.synthetic.sky import procedural_sky
from stages.unwrap import apply_unwrap_map, make_unwrap_map
from stages.unwrap_geometry import ProbeGeometry, direction_to_sphere_pixel

PROBE_SIZE = 256
OUT_HEIGHT = 128
SUN_SIGMA_DEG = 0.35
SUN_CENTROID_DEG = 4.0  # the sun direction is the energy centroid within this cone
# Excluded from the RMS around the true and the method's sun: the probe's footprint near
# the sun (about 2 degrees radially there) spreads its 1e6-times-sky radiance that far.
SUN_EXCLUDE_DEG = 8.0
SUN_ENERGY_SHARE = 0.6  # the sun's share of the sky's total irradiance
HDRI_SCENES = ("city", "courtyard", "forest", "sunset")
SUN_DIRECTIONS_DEG = ((40.0, 35.0), (-70.0, 20.0))  # (longitude, elevation)


def _unit(lon_deg: float, elev_deg: float) -> np.ndarray:
    lo, el = math.radians(lon_deg), math.radians(elev_deg)
    return np.array([math.cos(el) * math.sin(lo), math.sin(el), math.cos(el) * math.cos(lo)])


def _environment(sky: np.ndarray, sun_dir: np.ndarray, sun_energy: float):
    """Continuous environment: bilinear sky + Gaussian sun lobe (integral ``sun_energy``)."""
    sigma = math.radians(SUN_SIGMA_DEG)
    peak = sun_energy / (2 * math.pi * sigma ** 2)

    def radiance(d: np.ndarray) -> np.ndarray:
        gamma = np.arccos(np.clip(d @ sun_dir, -1, 1))
        sun = peak * np.exp(-0.5 * (gamma / sigma) ** 2)
        return sample_latlong_bilinear(sky, d) + sun[:, None]
    return radiance


def _subpixel_directions(height: int, row: int, s: int) -> np.ndarray:
    """(s, 2 height s, 3) unit directions of an s x s grid of sub-pixels in each pixel of
    one map row, in the lat-long convention of :mod:`stages.latlong`."""
    w = 2 * height
    lon = np.pi - 2 * np.pi * (np.arange(w * s) + 0.5) / (w * s)
    elev = np.pi / 2 - np.pi * (row + (np.arange(s) + 0.5) / s) / height
    return np.stack(np.broadcast_arrays(np.cos(elev)[:, None] * np.sin(lon)[None, :],
                                        np.sin(elev)[:, None],
                                        np.cos(elev)[:, None] * np.cos(lon)[None, :]), axis=-1)


def _pixel_average(env, height: int, s: int) -> np.ndarray:
    """Truth lat-long: the environment averaged over s x s samples per pixel."""
    out = np.zeros((height, 2 * height, 3))
    w = 2 * height
    for row in range(height):
        d = _subpixel_directions(height, row, s)
        vals = env(d.reshape(-1, 3)).reshape(s, w, s, 3)
        out[row] = vals.mean(axis=(0, 2))
    return out


def _exact_inverse(image: np.ndarray, geometry: ProbeGeometry, height: int, s: int) -> np.ndarray:
    """Densely supersampled exact inverse (bilinear lookups of scipy), the resolution floor."""
    from scipy.ndimage import map_coordinates

    w = 2 * height
    out = np.zeros((height, w, 3))
    for row in range(height):
        d = _subpixel_directions(height, row, s)
        x, y, valid = direction_to_sphere_pixel(d, geometry, image.shape[:2])
        for c in range(3):
            vals = map_coordinates(image[..., c].astype(np.float64), [y.ravel(), x.ravel()],
                                   order=1, mode="constant").reshape(s, w * s)
            vals = np.where(valid, vals, 0.0)
            out[row, :, c] = vals.reshape(s, w, s).mean(axis=(0, 2))
    return out


def _skylibs(image: np.ndarray, geometry: ProbeGeometry, height: int) -> np.ndarray:
    """skylibs' orthographic sphere -> latlong, turned into our orientation.

    skylibs' lat-long column c shows the direction our column ``W/2 - 1 - c`` shows
    (checked with single bright directions), for a camera with heading 0 and tilt 0.
    """
    try:
        from envmap import EnvironmentMap
    except ImportError as exc:
        raise RelumeError("bench unwrap needs skylibs as its baseline: pip install skylibs") from exc

    x0 = int(round(geometry.centre_x - geometry.radius + 0.5))
    y0 = int(round(geometry.centre_y - geometry.radius + 0.5))
    side = int(round(2 * geometry.radius))
    crop = image[y0:y0 + side, x0:x0 + side].astype(np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = EnvironmentMap(crop, "sphere")
        env.convertTo("latlong", height)
    data = np.asarray(env.data)[..., :3]
    w = 2 * height
    return data[:, (w // 2 - 1 - np.arange(w)) % w]


def _sun_direction(latlong: np.ndarray) -> np.ndarray:
    """Energy centroid of the brightest spot (background of its ring removed)."""
    h = latlong.shape[0]
    lum = latlong.mean(axis=-1)
    dirs = directions(h)
    peak = dirs[np.unravel_index(np.argmax(lum), lum.shape)]
    ang = np.degrees(np.arccos(np.clip(dirs @ peak, -1, 1)))
    ring = (ang >= SUN_CENTROID_DEG) & (ang < 2 * SUN_CENTROID_DEG)
    weight = np.maximum(lum - np.median(lum[ring]), 0) * (ang < SUN_CENTROID_DEG)
    weight = weight * solid_angles(h)[:, None]
    c = (weight[..., None] * dirs).sum(axis=(0, 1))
    return c / np.linalg.norm(c)


def _metrics(latlong, truth, valid, sun_dir) -> dict:
    h = truth.shape[0]
    dirs = directions(h)
    est_sun = _sun_direction(np.where(valid[..., None], latlong, 0))
    near = lambda d: np.degrees(np.arccos(np.clip(dirs @ d, -1, 1))) < SUN_EXCLUDE_DEG  # noqa: E731
    mask = valid & ~near(sun_dir) & ~near(est_sun)
    om = solid_angles(h)[:, None, None]
    rms = math.sqrt(float(((om * (latlong - truth) ** 2)[mask]).sum() / ((om * truth ** 2)[mask]).sum()))
    energy = float((om * latlong)[valid].sum() / (om * truth)[valid].sum() - 1)
    sun_err = math.degrees(math.acos(min(1.0, float(est_sun @ sun_dir))))
    return {"rel_rms": rms, "sun_err_deg": sun_err, "energy_err": energy}


def _median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def _capped(sky: np.ndarray) -> np.ndarray:
    """The map with its own sun capped (colour kept): the analytic sun replaces it."""
    lum = luminance(sky, np.float32)
    cap = 20 * float(np.percentile(lum, 99))
    return (sky * np.minimum(1, cap / np.maximum(lum, 1e-12))[..., None]).astype(np.float64)


def _scenes(quick: bool):
    """(label, family, sky(sun_dir) -> (512, 1024, 3) map) of every scene."""
    covers = (0.4,) if quick else (0.2, 0.5, 0.8)
    skies = [(f"sky{c:.1f}", "sky",
              lambda sun, c=c: procedural_sky(512, sun, cover=c, seed=int(10 * c)))
             for c in covers]
    names = HDRI_SCENES[:1] if quick else HDRI_SCENES
    hdris = [(name, "hdri", lambda sun, name=name: read_image(shipped_map(name))[0])
             for name in names]
    return skies + hdris


def _median_row(rows: list[dict], method: str, family: str | None) -> dict:
    mine = [r for r in rows if r["method"] == method and family in (None, r["family"])]
    med = {"scene": f"MEDIAN {family or 'all'}", "family": family, "method": method}
    for key in ("rel_rms", "sun_err_deg", "energy_err", "time_ms"):
        med[key] = statistics.median(abs(r[key]) if key == "energy_err" else r[key] for r in mine)
    return med


def run(quick: bool) -> list[dict]:
    """Run the benchmark; one row per (scene, method) plus median rows per family and method."""
    geometry = ProbeGeometry(127.5, 127.5, 115.0, camera="perspective", fov_deg=16.0)
    suns = SUN_DIRECTIONS_DEG[:1] if quick else SUN_DIRECTIONS_DEG
    floor_s = 8 if quick else 12
    t0 = time.perf_counter()
    umap = make_unwrap_map(geometry, (PROBE_SIZE, PROBE_SIZE), OUT_HEIGHT)
    build_ms = 1000 * (time.perf_counter() - t0)
    naive_x, naive_y, _ = direction_to_sphere_pixel(directions(OUT_HEIGHT), geometry,
                                                    (PROBE_SIZE, PROBE_SIZE))
    naive_x, naive_y = naive_x.astype(np.float32), naive_y.astype(np.float32)
    rows = []
    for label, family, make_sky in _scenes(quick):
        for lon, elev in suns:
            sun_dir = _unit(lon, elev)
            sky = _capped(make_sky(sun_dir))
            sky_energy = float((solid_angles(sky.shape[0])[:, None, None] * sky).sum() / 3)
            sun_energy = sky_energy * SUN_ENERGY_SHARE / (1 - SUN_ENERGY_SHARE)
            env = _environment(sky, sun_dir, sun_energy)
            image, _ = render_probe(env, geometry, PROBE_SIZE, camera_blob=False, seed=1)
            truth = _pixel_average(env, OUT_HEIGHT, 8)
            ours, valid = apply_unwrap_map(image, umap)
            methods = {
                "ours": (ours, _median_ms(lambda: apply_unwrap_map(image, umap), 10 if quick else 30)),
                "exact-inverse": (_exact_inverse(image, geometry, OUT_HEIGHT, floor_s), math.nan),
                "naive": (cv2.remap(image, naive_x, naive_y, cv2.INTER_LINEAR),
                          _median_ms(lambda: cv2.remap(image, naive_x, naive_y, cv2.INTER_LINEAR), 10)),
                "skylibs": (_skylibs(image, geometry, OUT_HEIGHT),
                            _median_ms(lambda: _skylibs(image, geometry, OUT_HEIGHT), 3)),
            }
            for method, (latlong, ms) in methods.items():
                row = {"scene": f"{label}@{lon:+.0f},{elev:.0f}", "family": family, "method": method}
                row.update(_metrics(latlong, truth, valid, sun_dir))
                row["time_ms"] = ms
                rows.append(row)
    for family in ("sky", "hdri", None):
        rows.extend(_median_row(rows, m, family) for m in ("ours", "exact-inverse", "naive", "skylibs"))
    rows.append({"scene": "map build", "family": None, "method": "ours", "rel_rms": math.nan,
                 "sun_err_deg": math.nan, "energy_err": math.nan, "time_ms": build_ms})
    return rows


def _format(rows: list[dict]) -> str:
    lines = [f"{'scene':<22}{'method':<15}{'rel_rms':>9}{'sun_err_deg':>13}{'energy_err':>12}"
             f"{'time_ms':>10}"]
    for r in rows:
        lines.append(f"{r['scene']:<22}{r['method']:<15}{r['rel_rms']:>9.4f}{r['sun_err_deg']:>13.3f}"
                     f"{r['energy_err']:>+12.4f}{r['time_ms']:>10.2f}")
    for family in ("sky", "hdri", "all"):
        med = {r["method"]: r for r in rows if r["scene"] == f"MEDIAN {family}"}
        if {"ours", "exact-inverse", "skylibs"} <= med.keys():
            lines.append(f"{family:>4}: ours / exact-inverse error "
                         f"{med['ours']['rel_rms'] / med['exact-inverse']['rel_rms']:.3f} (target <= 1.2); "
                         f"skylibs / ours error {med['skylibs']['rel_rms'] / med['ours']['rel_rms']:.2f} "
                         f"(target >= 3)")
    return "\n".join(lines)


def _handler(args: argparse.Namespace) -> int:
    print(_format(run(args.quick)))
    return 0


def register(subparsers) -> None:
    """Add ``relume bench unwrap [--quick]``."""
    parser = subparsers.add_parser(
        "unwrap", help="chrome sphere -> lat-long: ours vs skylibs vs the exact-inverse floor",
        description=description(__doc__))
    parser.add_argument("--quick", action="store_true", help="one procedural sky and one HDR map, one sun position")
    parser.set_defaults(func=_handler)
