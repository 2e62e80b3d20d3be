"""The sphere's circle from the sun's glints (stages.glints) against rendered probe photographs.

The photographs are ray-traced forward (stages.synthetic.probe.photograph_probe: camera
ray -> sphere -> reflection -> an analytic sky with the sun's disc, through a lens of
0.5 px point spread) at a known circle; the fit goes the other way (the exact inverse
map of stages.unwrap_geometry), so agreement is a real check. The sky is visible all
around the sphere, so its perfect-mirror rim is nearly invisible: the rim's own
radius comes out too small, as issue 19 found on path-traced captures.
"""

import dataclasses
import datetime as dt
import math

import numpy as np
import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.imageio import read_image, write_image

from stages.glints import (GlintFit, SunSite, calibrate_with_glints, check_orientation, find_glint,
                           find_glints, fit_glints, predict_glints)
from stages.solar import bearing_to_longitude, sun_vectors
from stages.synthetic.probe import photograph_probe, rooftop_geometry
from stages.unwrap_detect import DetectParams, calibrate_sphere

CIRCLE_TOL_PX = 0.1        # issue 19's target for centre and radius
GLINT_TOL_PX = 0.15        # one glint against its true place (the 4x finer render samples the
                           # half-pixel disc every 0.25 px, through a 0.5 px lens blur)
CLOCK_TOL_S = 20.0         # the probe clock's offset (the sun moves 0.25 deg a minute)
SIZE = 256
SITE = SunSite(47.37, 8.54, north_heading_deg=25.0)
CLOCK_S = 90.0             # probe clock minus UTC
SUN_RADIUS = math.radians(0.2665)
START = dt.datetime(2024, 6, 21, 6, 0, tzinfo=dt.timezone.utc).timestamp()


def _sky(sun):
    """Blue sky brightening towards the zenith, dim ground, and (``sun`` not None) the sun's
    disc at 2e4 times the zenith."""
    def env(d):
        out = ((0.3 + 0.7 * np.clip(d[:, 1], 0, 1))[:, None] * np.array([0.4, 0.6, 1.0])
               * (d[:, 1] > -0.05)[:, None] + 0.05)
        if sun is not None:
            out[d @ sun >= math.cos(SUN_RADIUS)] += 2e4
        return out
    return env


def _photos(times, geometry, *, sun=True, supersample=4):
    suns = sun_vectors(times, SITE.latitude_deg, SITE.longitude_deg, SITE.north_heading_deg)
    return [photograph_probe(_sky(s if sun else None), geometry, SIZE, psf_px=0.5, supersample=supersample,
                             background="sky", noise=0.01, seed=i) for i, s in enumerate(suns)]


@pytest.fixture(scope="module")
def site():
    """12 sunny photographs over 8 hours of a summer day, the rim's calibration from them."""
    geometry = rooftop_geometry(SIZE, heading_deg=200.0, tilt_deg=-5.0, offset_px=(0.3, -0.2))
    times = START + np.arange(12) * 2640.0  # every 44 min, whole seconds (EXR DateTime)
    frames = _photos(times, geometry)
    rim = calibrate_sphere(frames, DetectParams())
    return geometry, times, frames, rim


def _truth(geometry):
    return np.array([geometry.centre_x, geometry.centre_y, geometry.radius])


def test_glint_centroids_on_the_true_places(site):
    geometry, times, frames, _ = site
    x, y, valid = predict_glints(times, geometry, (SIZE, SIZE), SITE)
    assert valid.all()
    for image, tx, ty in zip(frames, x, y):
        gx, gy, contrast = find_glint(image, _truth(geometry), min_contrast=100.0)
        assert math.hypot(gx - tx, gy - ty) < GLINT_TOL_PX
        assert contrast > 100.0


def test_circle_from_glints_within_a_tenth_of_a_pixel(site):
    geometry, times, frames, rim = site
    params = DetectParams()
    names = [f"sky-{i:02d}" for i in range(len(frames))]
    cal = calibrate_with_glints(rim, frames, names, times + CLOCK_S, geometry, SITE, params)
    assert cal.method == "glints", cal.reason
    err = np.abs(np.array(cal.circle) - _truth(geometry))
    assert err.max() < CIRCLE_TOL_PX, (err, cal.reason)
    assert abs(cal.glint_fit.clock_offset_s - CLOCK_S) < CLOCK_TOL_S
    assert cal.confidence >= params.min_confidence and cal.rim_circle == rim.circle
    # the rim alone misses the radius of a perfect mirror seen against the sky
    assert abs(rim.radius - geometry.radius) > err[2]
    assert len(cal.glint_fit.glints) == 12 and all(cal.glint_fit.inliers)
    assert max(cal.glint_fit.residuals_px) < 3 * params.glint_sigma_px


def test_no_sun_falls_back_to_the_rim(site):
    geometry, times, _, rim = site
    overcast = _photos(times, geometry, sun=False, supersample=1)
    cal = calibrate_with_glints(rim, overcast, [f"o{i}" for i in range(len(overcast))], times, geometry,
                                SITE, DetectParams())
    assert cal.method == "rim" and cal.circle == rim.circle and cal.confidence == rim.confidence
    assert "0 glint(s)" in cal.reason and f"confidence {rim.confidence:.2f}" in cal.reason


def test_one_sunny_spell_is_not_enough(site):
    geometry, times, frames, rim = site
    params = DetectParams()
    spell = START + 3 * 3600 + np.arange(12) * 60.0  # 12 frames a minute apart: a short arc
    frames = _photos(spell, geometry)
    cal = calibrate_with_glints(rim, frames, [f"s{i}" for i in range(12)], spell, geometry, SITE, params)
    assert cal.method == "rim" and cal.circle == rim.circle
    assert f"needs {params.min_glints} glints over {params.min_glint_spread_deg:g} deg" in cal.reason
    assert len(cal.glint_fit.glints) == 12  # found, but too close together


def test_wrong_heading_is_refused(site):
    geometry, times, frames, rim = site
    wrong = dataclasses.replace(geometry, heading_deg=geometry.heading_deg + 20.0)
    cal = calibrate_with_glints(rim, frames, [f"f{i}" for i in range(12)], times, wrong, SITE,
                                DetectParams())
    assert cal.method == "rim" and cal.circle == rim.circle
    assert "orientation wrong?" in cal.reason


def test_fit_record_round_trips(site):
    geometry, times, frames, rim = site
    glints = find_glints(frames[:3], ["a", "b", "c"], times[:3], rim.circle, min_contrast=100.0)
    fit = fit_glints(glints, rim.circle, geometry, (SIZE, SIZE), SITE, DetectParams())
    assert not fit.used and GlintFit.from_json(fit.to_json()) == dataclasses.replace(
        fit, residuals_px=tuple(fit.residuals_px))


def _bearing(geometry):
    """The probe camera's compass bearing: its heading is a longitude, +z at SITE's bearing."""
    return float(bearing_to_longitude(geometry.heading_deg, SITE.north_heading_deg))


def _write_site(tmp_path, geometry, frames, times, **probe):
    """The frames as EXRs stamped on the probe clock (CLOCK_S ahead), and the site's config."""
    sky = tmp_path / "inbox" / "sky"
    sky.mkdir(parents=True)
    (tmp_path / "inbox" / "city").mkdir()
    for i, (frame, t) in enumerate(zip(frames, times + CLOCK_S)):
        stamp = dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%Y:%m:%d %H:%M:%S")
        write_image(sky / f"sky{i:02d}.exr", frame, attributes={"DateTime": stamp})
    config = {"site": {"name": "t", "latitude_deg": SITE.latitude_deg, "longitude_deg": SITE.longitude_deg,
                       "north_heading_deg": SITE.north_heading_deg},
              "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
              "probe": {"camera": "perspective", "fov_deg": geometry.fov_deg, "view_bearing_deg": _bearing(geometry),
                        "tilt_deg": geometry.tilt_deg, "latlong_height": 32, **probe},
              "ingest": {"settle": "0s"}}
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_relume_calibrate_uses_and_shows_the_glints(site, tmp_path, capsys):
    geometry, times, frames, _ = site
    path = _write_site(tmp_path, geometry, frames, times)
    assert main(["calibrate", str(path), "--yaml", "--no-progress"]) == 0
    out = capsys.readouterr().out
    found = yaml.safe_load(out[out.index("probe:"):])["probe"]["sphere"]
    err = np.abs(np.array([found["centre_x"], found["centre_y"], found["radius"]]) - _truth(geometry))
    assert err.max() < CIRCLE_TOL_PX, out
    assert "from the sun's glints" in out and "rim cross-check" in out and "glints: 12 over" in out
    assert "orientation confirmed" in out
    assert "sky00.exr" in out  # glints are named by the user's files
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        details = cat.latest_calibration().details
    assert details["method"] == "glints" and len(details["glint_fit"]["glints"]) == 12
    overlay, _ = read_image(tmp_path / "work" / "calibration" / "overlay.png")
    magenta = (overlay[..., 0] > 0.8) & (overlay[..., 1] < 0.25) & (overlay[..., 2] > 0.8)  # PNG in [0, 1]
    assert magenta.sum() >= 12 * 5  # a cross per glint
    capsys.readouterr()
    assert main(["status", str(path)]) == 0
    assert "from the sun's glints, confidence" in capsys.readouterr().out


ORIENTATION_TOL_DEG = 0.5   # the bearing the glints suggest against the true one


def test_orientation_from_the_glints(site):
    geometry, times, frames, rim = site
    glints = find_glints(frames, [f"f{i}" for i in range(12)], times, rim.circle, min_contrast=100.0)
    right = check_orientation(glints, geometry, (SIZE, SIZE), SITE, clock_offset_s=0.0, max_angle_deg=2.0)
    assert right.confirmed and right.n_glints == 12 and right.median_angle_deg < 0.3, right.text
    true_bearing = _bearing(geometry)
    wrong = dataclasses.replace(geometry, heading_deg=geometry.heading_deg + 20.0)  # 20 deg anticlockwise
    found = check_orientation(glints, wrong, (SIZE, SIZE), SITE, clock_offset_s=0.0, max_angle_deg=2.0)
    assert not found.confirmed and found.median_angle_deg > 10.0
    suggested = float(bearing_to_longitude(wrong.heading_deg, SITE.north_heading_deg)) - found.bearing_offset_deg
    assert abs((suggested - true_bearing + 180) % 360 - 180) < ORIENTATION_TOL_DEG, found.text
    assert f"looked towards {suggested % 360:.1f} deg" in found.text
    none = check_orientation((), geometry, (SIZE, SIZE), SITE, clock_offset_s=0.0, max_angle_deg=2.0)
    assert not none.confirmed and "not checked" in none.text


def test_overlay_labels_the_compass(site, tmp_path):
    from pipeline.commands.calibrate import overlay_picture
    from pipeline.config import load_config

    geometry, _, frames, rim = site
    config = {"site": {"name": "t", "latitude_deg": SITE.latitude_deg, "longitude_deg": SITE.longitude_deg,
                       "north_heading_deg": SITE.north_heading_deg},
              "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
              "probe": {"fov_deg": geometry.fov_deg, "view_bearing_deg": _bearing(geometry),
                        "tilt_deg": geometry.tilt_deg, "latlong_height": 32}}
    (tmp_path / "site.yaml").write_text(yaml.safe_dump(config))
    picture = overlay_picture(load_config(tmp_path / "site.yaml"), frames[0], rim)
    white = picture.min(axis=2) >= 200  # the letters (anti-aliased), the sky is bluer
    left, right = white[:, :SIZE], white[:, SIZE:]
    width = right.shape[1]

    def letter_pixels(col):
        return int(right[SIZE // 2 - 14: SIZE // 2, max(int(col) - 6, 0): int(col) + 7].sum())

    for bearing in (0.0, 90.0, 180.0, 270.0):  # the letters stand at their columns, above the horizon
        col = (180.0 - float(bearing_to_longitude(bearing, SITE.north_heading_deg))) / 360.0 * width
        assert letter_pixels(col) >= letter_pixels(col + 32) + 6, bearing  # more than beside them
    assert left.sum() >= 8  # some letters on the sphere (those it shows)


RIM_CHECK_TOL_PX = 0.3   # median over the frames of a bump's measured shift and resize


def test_frame_check_measures_a_bump_on_a_glint_calibrated_site(site):
    """A site calibrated from the glints checks each frame's rim against its rim circle (the
    glints' radius is larger than the rim's, which would read as a resize of every frame); a
    bump of 2 px reads as a shift of 2 px without resizing, against the same frames unmoved."""
    from stages.classify import ClassifyThresholds, shift_confirmation
    from stages.unwrap_detect import check_frame

    geometry, times, frames, rim = site
    cal = calibrate_with_glints(rim, frames, [f"f{i}" for i in range(12)], times, geometry, SITE,
                                DetectParams())
    assert cal.method == "glints" and abs(cal.radius - rim.radius) > 2 * RIM_CHECK_TOL_PX
    still = [check_frame(f, cal) for f in frames]
    bumped = [check_frame(np.roll(f, 2, axis=1), cal) for f in frames]
    assert abs(np.median([b.shift_x - s.shift_x for b, s in zip(bumped, still)]) - 2.0) < RIM_CHECK_TOL_PX
    assert abs(np.median([b.shift_y - s.shift_y for b, s in zip(bumped, still)])) < RIM_CHECK_TOL_PX
    # the classifier reads the resize as measured: against the glints' radius every frame would
    # "shrink" by the rim's deficit and no bump would be confirmed
    confirmed = [shift_confirmation({"rim_shift_px": b.shift_px, "rim_resize_px": b.radius_change_px,
                                     "rim_shift_persists": 1.0}, ClassifyThresholds())[0] for b in bumped]
    assert sum(confirmed) >= 10, [round(b.radius_change_px, 2) for b in bumped]


def test_outlying_glints_do_not_move_the_circle(site):
    """Bright points that are not the sun's glint (a window reflecting it, a sun half behind a
    cloud edge) are flagged as outliers by the robust loss; the circle stays within tolerance."""
    geometry, times, frames, rim = site
    glints = find_glints(frames, [f"f{i}" for i in range(12)], times, rim.circle, min_contrast=100.0)
    wrong = [dataclasses.replace(g, frame=f"{g.frame}-wrong", x=g.x + dx, y=g.y + dy)
             for g, (dx, dy) in zip(glints[1::4], [(6.0, -3.0), (-4.0, 5.0), (3.0, 8.0)])]
    fit = fit_glints(glints + wrong, rim.circle, geometry, (SIZE, SIZE), SITE, DetectParams())
    assert fit.used, fit.reason
    assert np.abs(np.array(fit.circle) - _truth(geometry)).max() < CIRCLE_TOL_PX
    assert fit.inliers == (True,) * len(glints) + (False,) * len(wrong)


def test_imprecise_glints_leave_the_rim(site):
    """Glints scattered by 0.4 px (a blurred or noisy sun) cannot fix the circle to 0.1 px: the
    rim's circle stays, and the reason gives the glints' precision."""
    geometry, times, frames, rim = site
    glints = find_glints(frames, [f"f{i}" for i in range(12)], times, rim.circle, min_contrast=100.0)
    jitter = np.random.default_rng(2).normal(0.0, 0.4, (len(glints), 2))
    noisy = [dataclasses.replace(g, x=g.x + dx, y=g.y + dy) for g, (dx, dy) in zip(glints, jitter)]
    params = DetectParams()
    fit = fit_glints(noisy, rim.circle, geometry, (SIZE, SIZE), SITE, params)
    assert not fit.used
    assert f"> max_glint_sigma_px {params.max_glint_sigma_px:g}" in fit.reason
    assert max(fit.sigma[k] for k in ("centre_x", "centre_y", "radius")) > params.max_glint_sigma_px


def test_a_pinned_circle_is_checked_against_the_glints(site, tmp_path, capsys):
    """With probe.sphere pinned, relume calibrate keeps the circle and shows the glints' residuals
    against it and the orientation they confirm. No clock offset is fitted for a pinned circle:
    the probe clock's 90 s (0.375 deg of sun) leave the glints up to about 0.7 px off."""
    geometry, times, frames, _ = site
    pinned = {"centre_x": geometry.centre_x, "centre_y": geometry.centre_y, "radius": geometry.radius}
    path = _write_site(tmp_path, geometry, frames, times, sphere=pinned)
    assert main(["calibrate", str(path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "pinned in the config" in out and "glints: 12 over" in out and "orientation confirmed" in out, out
    worst = float(out.split("residual px (worst first):")[1].split("residual ")[1].split()[0])
    assert worst < 1.0


def test_a_large_spheres_glint_is_found():
    """On a 700 px sphere the sun's disc and the lens spread the glint over several pixels (here
    a Gaussian of 2 px): the window grows with the radius, and the centroid is the blob's centre."""
    size, centre, radius = 1500, (749.5, 751.0), 700.0
    yy, xx = np.mgrid[0:size, 0:size]
    blob = (912.3, 604.8)
    image = np.full((size, size, 3), 1.0, np.float32)
    image += (5e3 * np.exp(-((xx - blob[0]) ** 2 + (yy - blob[1]) ** 2) / (2 * 2.0 ** 2)))[..., None]
    x, y, _ = find_glint(image, (*centre, radius), min_contrast=100.0)
    assert math.hypot(x - blob[0], y - blob[1]) < 0.01
