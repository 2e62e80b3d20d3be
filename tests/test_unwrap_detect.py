"""Site probe calibration (stages.unwrap_detect) on synthetic probe sites (issue 11 item 1).

Every site is rendered by the forward model (stages.synthetic.probe, a different code
path from the detector) with the sky visible all around the sphere, a chrome
reflectance of 0.8 and 1% sensor noise.
"""

import math

import numpy as np
import pytest

from stages.errors import InputError
from stages.synthetic.probe import _smooth_noise, probe_site_frames, rooftop_geometry
from stages.unwrap_detect import DetectParams, calibrate_sphere, check_frame
from stages.unwrap_geometry import ProbeGeometry

CIRCLE_TOL_PX = 0.5      # issue 11: centre and radius within half a pixel
FRAME_SHIFT_TOL_PX = 0.5  # an unmoved frame's rim measures within this of the calibration
BUMP_TOL_PX = 0.3        # a bumped frame's shift is measured to this
N_FRAMES = 5
SMALL = 160  # px: the hard cases at a smaller size, to keep the tests fast


def _errors(cal, g):
    return (cal.centre_x - g.centre_x, cal.centre_y - g.centre_y, cal.radius - g.radius)


@pytest.fixture(scope="module")
def rooftop():
    g = rooftop_geometry(256)
    return g, probe_site_frames(g, 256, N_FRAMES, kind="mixed", seed=1, supersample=2)


def test_a_sphere_filling_90_percent_of_the_frame_with_sky_around_it(rooftop):
    g, frames = rooftop
    assert 0.85 <= 2 * g.radius / 256 <= 0.95
    cal = calibrate_sphere(frames)
    assert np.abs(_errors(cal, g)).max() < CIRCLE_TOL_PX, (cal.circle, cal.reason)
    assert cal.confidence >= DetectParams().min_confidence, cal.reason
    assert cal.image_shape == (256, 256) and cal.n_frames == N_FRAMES
    for frame in frames:  # every frame agrees with the site's circle
        check = check_frame(frame, cal)
        assert check.shift_px < FRAME_SHIFT_TOL_PX, check.reason


@pytest.mark.parametrize("kind", ["glint", "overcast", "buildings"])
def test_hard_rooftop_skies(kind):
    g = rooftop_geometry(SMALL)
    reflectance = 0.9 if kind == "overcast" else 0.8  # overcast: the rim's contrast is 0.1 in log
    frames = probe_site_frames(g, SMALL, N_FRAMES, kind=kind, seed=3, supersample=2,
                               reflectance=reflectance, noise=0.02 if kind == "overcast" else 0.01)
    cal = calibrate_sphere(frames)
    assert np.abs(_errors(cal, g)).max() < CIRCLE_TOL_PX, (kind, cal.circle, cal.reason)
    assert cal.confidence >= DetectParams().min_confidence, cal.reason


def test_a_small_off_centre_sphere_with_buildings_behind():
    g = ProbeGeometry(60.3, 92.6, 33.4, fov_deg=16.0, heading_deg=20.0, tilt_deg=-3.0)
    frames = probe_site_frames(g, SMALL, N_FRAMES, kind="buildings", seed=3, supersample=2)
    cal = calibrate_sphere(frames)
    assert np.abs(_errors(cal, g)).max() < CIRCLE_TOL_PX, (cal.circle, cal.reason)
    assert cal.confidence >= DetectParams().min_confidence, cal.reason


def test_a_bumped_frame_shows_its_shift(rooftop):
    g, frames = rooftop
    cal = calibrate_sphere(frames)
    for dx, dy in ((3, 0), (0, -2), (10, 5)):
        moved = np.roll(frames[0], (dy, dx), axis=(0, 1))
        check = check_frame(moved, cal)
        assert check.shift_px == pytest.approx(math.hypot(dx, dy), abs=BUMP_TOL_PX), check.reason
        assert check.shift_x == pytest.approx(dx, abs=BUMP_TOL_PX)


def test_a_wrong_circle_comes_out_as_low_confidence(rooftop, rng):
    g, frames = rooftop
    # Half the frames from a camera bumped 4 px: no circle fits them all.
    mixed = [np.roll(f, 4, axis=1) if i % 2 else f for i, f in enumerate(frames * 2)]
    cal = calibrate_sphere(mixed)
    assert cal.confidence < DetectParams().min_confidence or \
        np.abs(_errors(cal, g)).max() < CIRCLE_TOL_PX, (cal.circle, cal.reason)
    # No sphere at all: an error, or a circle nobody should trust.
    for cells in (6, 7, 9):
        texture = [np.repeat((0.2 + _smooth_noise(256, rng, cells))[..., None], 3, 2).astype(np.float32)
                   for _ in range(4)]
        try:
            cal = calibrate_sphere(texture)
        except InputError as exc:
            assert "no sphere found" in str(exc)
            continue
        assert cal.confidence < DetectParams().min_confidence, (cal.circle, cal.reason)


def test_a_single_frame_is_never_fully_trusted(rooftop):
    g, frames = rooftop
    cal = calibrate_sphere(frames[:1])
    assert cal.scores["spread"] < 1 and "fewer than 3 frames" in cal.reason
    assert np.abs(_errors(cal, g)).max() < CIRCLE_TOL_PX


def test_bad_inputs_name_the_problem(rooftop):
    _, frames = rooftop
    with pytest.raises(InputError, match="at least one probe image"):
        calibrate_sphere([])
    with pytest.raises(InputError, match="differs from"):
        calibrate_sphere([frames[0], frames[1][:100]])
    with pytest.raises(InputError, match="min_radius_frac"):
        DetectParams(min_radius_frac=0.6, max_radius_frac=0.5)
    with pytest.raises(InputError, match="search_px"):
        DetectParams(search_px=float("inf"))
    cal = calibrate_sphere(frames)
    with pytest.raises(InputError, match="calibration is for 256x256"):
        check_frame(frames[0][:128, :128], cal, name="sky.exr")
