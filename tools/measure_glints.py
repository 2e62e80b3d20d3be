"""Circle errors of the rim and of the sun's glints on rendered probe sites (issue 19 item 1).

Each site is rendered forward (stages.synthetic.photograph_probe: an analytic sky with the
sun's disc, the sky all around the sphere, a 0.5 px lens blur unless stated) at a known
circle; the rim's calibration (stages.unwrap_detect.calibrate_sphere) and the glints'
(stages.glints.calibrate_with_glints) are compared with it, and a sunless frame is
unwrapped with each circle against the true lat-long map (relative RMS over the
directions all three see).

Usage: python tools/measure_glints.py  (about two minutes on one core)
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import numpy as np

from stages import latlong
from stages.glints import SunSite, calibrate_with_glints
from stages.solar import sun_vectors
from stages.synthetic.probe import photograph_probe, rooftop_geometry
from stages.unwrap import apply_unwrap_map, make_unwrap_map
from stages.unwrap_detect import DetectParams, calibrate_sphere

SIZE = 256
SITE = SunSite(47.37, 8.54, north_heading_deg=25.0)
START = dt.datetime(2024, 6, 21, 4, 0, tzinfo=dt.timezone.utc).timestamp()
CLOCK_S = 90.0
MAP_HEIGHT = 64


def sky(sun):
    def env(d):
        out = ((0.3 + 0.7 * np.clip(d[:, 1], 0, 1))[:, None] * np.array([0.4, 0.6, 1.0])
               * (d[:, 1] > -0.05)[:, None] + 0.05)
        if sun is not None:
            out[d @ sun >= math.cos(math.radians(0.2665))] += 2e4
        return out
    return env


def photos(times, geometry, psf_px, reflectance):
    suns = sun_vectors(times, SITE.latitude_deg, SITE.longitude_deg, SITE.north_heading_deg)
    return [photograph_probe(sky(s), geometry, SIZE, psf_px=psf_px, supersample=4, background="sky",
                             reflectance=reflectance, noise=0.01, seed=i) for i, s in enumerate(suns)]


def unwrap_errors(geometry, circles, reflectance):
    """Relative RMS of a sunless frame unwrapped with each circle, against the true map."""
    image = photograph_probe(sky(None), geometry, SIZE, psf_px=0.5, supersample=4, background="sky",
                             reflectance=reflectance, seed=99)
    truth = sky(None)(latlong.directions(MAP_HEIGHT).reshape(-1, 3)).reshape(MAP_HEIGHT, 2 * MAP_HEIGHT, 3)
    maps = []
    for c in circles:
        umap = make_unwrap_map(dataclasses.replace(geometry, centre_x=c[0], centre_y=c[1], radius=c[2]),
                               image.shape, MAP_HEIGHT)
        maps.append(apply_unwrap_map(image, umap, reflectance=reflectance))
    seen = np.logical_and.reduce([v for _, v in maps])
    return [float(np.sqrt(np.mean((m[seen] - truth[seen]) ** 2)) / np.sqrt(np.mean(truth[seen] ** 2)))
            for m, _ in maps]


def run_site(name, times, geometry, *, psf_px=0.5, reflectance=1.0):
    frames = photos(times, geometry, psf_px, reflectance)
    params = DetectParams()
    rim = calibrate_sphere(frames, params)
    cal = calibrate_with_glints(rim, frames, [f"f{i}" for i in range(len(frames))], times + CLOCK_S,
                                geometry, SITE, params)
    truth = np.array([geometry.centre_x, geometry.centre_y, geometry.radius])
    e_rim, e_cal = np.array(rim.circle) - truth, np.array(cal.circle) - truth
    floor, u_rim, u_cal = unwrap_errors(geometry, [truth, rim.circle, cal.circle], reflectance)
    fit = cal.glint_fit
    print(f"{name}: {len(times)} frames, {len(fit.glints)} glints over {fit.spread_deg:.0f} deg -> {cal.method}")
    print(f"  rim    dx {e_rim[0]:+.3f} dy {e_rim[1]:+.3f} dr {e_rim[2]:+.3f} px (confidence {rim.confidence:.2f}); "
          f"unwrap {u_rim:.4f} ({100 * (u_rim / floor - 1):+.1f}% over the true circle's {floor:.4f})")
    print(f"  result dx {e_cal[0]:+.3f} dy {e_cal[1]:+.3f} dr {e_cal[2]:+.3f} px (confidence {cal.confidence:.2f}); "
          f"unwrap {u_cal:.4f} ({100 * (u_cal / floor - 1):+.1f}%); clock error "
          f"{fit.clock_offset_s - CLOCK_S if cal.method == 'glints' else float('nan'):+.1f} s")
    return e_cal


def main() -> None:
    rng = np.random.default_rng(5)
    geometry = rooftop_geometry(SIZE, heading_deg=200.0, tilt_deg=-5.0, offset_px=(0.3, -0.2))
    day = START + np.arange(12) * 2640.0
    run_site("12 frames over 8 h", day, geometry)
    errors = []
    for k in range(5):
        times = np.sort(START + rng.uniform(0, 14 * 3600, 10)).round()
        errors.append(np.abs(run_site(f"10 random frames over the day #{k}", times, geometry)))
    print(f"10 random frames, 5 sites: median |error| per axis {np.median(errors, axis=0).round(3)} px, "
          f"worst {np.max(errors, axis=0).round(3)} px")
    run_site("12 frames two minutes apart", START + 4 * 3600 + np.arange(12) * 120.0, geometry)
    run_site("12 frames over 8 h, sharp render (no lens blur)", day, geometry, psf_px=0.0)
    run_site("12 frames over 8 h, chrome of reflectance 0.6", day, geometry, reflectance=0.6)
    ortho = dataclasses.replace(geometry, camera="orthographic")
    run_site("12 frames over 8 h, orthographic camera", day, ortho)


if __name__ == "__main__":
    main()
