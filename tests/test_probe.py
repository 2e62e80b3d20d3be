"""Forward mirror-ball model (stages.synthetic.probe): analytic pixels, body blob, energy."""

import math

import numpy as np
import pytest

from stages.errors import InputError
from stages.latlong import directions, solid_angles
from stages.synthetic.probe import render_probe, sample_latlong_bilinear
from stages.unwrap import unwrap_probe
from stages.unwrap_geometry import ProbeGeometry

CONSTANT_TOL = 1e-6
ENERGY_TOL = 0.005
BLOB_AREA_TOL = 0.1    # relative, body-blob pixel count vs the analytic disk
ROUND_TRIP_TOL = 0.01  # smooth map -> probe -> unwrap, relative RMS

ORTHO = ProbeGeometry(63.5, 63.5, 60.0, camera="orthographic", heading_deg=0.0)
ROOFTOP = ProbeGeometry(127.5, 127.5, 115.0, fov_deg=16.0, heading_deg=-120.0, tilt_deg=-15.0)


def smooth_env(d):
    """A smooth positive field of direction, (N, 3) -> (N, 3)."""
    base = 1.2 + 0.5 * d[:, 1] + 0.3 * d[:, 0] - 0.2 * d[:, 2] * d[:, 1]
    return np.stack([base, 0.9 * base, 0.7 * base + 0.1 * d[:, 0] ** 2], axis=1)


def test_bilinear_lookup_hits_pixel_centres_and_wraps():
    rng = np.random.default_rng(0)
    ll = rng.random((8, 16, 3))
    d = directions(8).reshape(-1, 3)
    np.testing.assert_allclose(sample_latlong_bilinear(ll, d), ll.reshape(-1, 3), atol=1e-12)
    # the seam: halfway between the last and the first column (longitude -pi == +pi)
    d_seam = np.array([[0.0, 0.0, -1.0]])  # on the equator, between rows 3 and 4
    expected = 0.25 * (ll[3, 0] + ll[3, 15] + ll[4, 0] + ll[4, 15])
    np.testing.assert_allclose(sample_latlong_bilinear(ll, d_seam)[0], expected, atol=1e-12)


def test_centre_pixel_shows_the_way_back_to_the_camera():
    img, _ = render_probe(smooth_env, ROOFTOP, 256, camera_blob=False, supersample=1)
    back = -ROOFTOP.basis()[2]
    # pixel centres straddle the sphere centre (127.5): average the four around it
    centre = img[127:129, 127:129].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre, smooth_env(back[None])[0], rtol=1e-3)


def test_orthographic_known_pixel():
    # camera along +z: 45 degrees up from the centre the sphere shows the zenith
    env = lambda d: np.repeat(np.exp(-((1 - d[:, 1]) / 1e-3))[:, None], 3, axis=1)  # noqa: E731
    img, _ = render_probe(env, ORTHO, 128, camera_blob=False, supersample=8)
    lum = img[..., 0]
    y, x = np.unravel_index(np.argmax(lum), lum.shape)
    assert (x, y) == (pytest.approx(63.5, abs=0.6), pytest.approx(63.5 - 60 * math.sqrt(0.5), abs=0.6))


def test_constant_environment_and_background():
    img, _ = render_probe(lambda d: np.full((len(d), 3), 3.0), ORTHO, 128, camera_blob=False,
                          background=0.5)
    yy, xx = np.mgrid[0:128, 0:128]
    rho = np.hypot(xx - 63.5, yy - 63.5)
    np.testing.assert_allclose(img[rho < 59], 3.0, rtol=CONSTANT_TOL)
    off = img[rho > 61][:, 0]
    assert off.min() >= 0.25 and off.max() <= 0.75  # textured background around 0.5


def test_orthographic_energy_matches_environment_integral():
    # uniform area-to-solid-angle map of an orthographic mirror ball: 4 sr per r^2
    img, _ = render_probe(smooth_env, ORTHO, 128, camera_blob=False, background=0.0,
                          supersample=6)
    d = directions(256)
    truth = (smooth_env(d.reshape(-1, 3)).reshape(256, 512, 3)
             * solid_angles(256)[:, None, None]).sum(axis=(0, 1))
    np.testing.assert_allclose(img.sum(axis=(0, 1)) * 4 / 60.0 ** 2, truth, rtol=ENERGY_TOL)


@pytest.mark.parametrize("geometry", [ORTHO, ProbeGeometry(63.5, 63.5, 60.0, fov_deg=16.0)])
def test_body_blob_is_a_dark_disk_of_the_predicted_size(geometry):
    blob = 8.0
    img, truth = render_probe(lambda d: np.ones((len(d), 3)), geometry, 128,
                              camera_blob_deg=blob, camera_albedo=0.02)
    yy, xx = np.mgrid[0:128, 0:128]
    assert truth.any()
    assert np.hypot(xx[truth] - 63.5, yy[truth] - 63.5).max() < 0.3 * 60
    assert np.median(img[truth]) < 0.05  # dark against the unit environment
    assert truth.sum() == pytest.approx(math.pi * blob_radius_px(geometry, blob) ** 2,
                                        rel=BLOB_AREA_TOL)


def blob_radius_px(g, blob_deg):
    """Image radius of the body's reflection: plane geometry, bisection on the normal angle."""
    r_img = g.radius
    if g.camera == "orthographic":  # reflected rays within blob of the way back
        return r_img * math.sin(math.radians(blob_deg) / 2)
    d = g.distance(128)
    body = d * math.sin(math.radians(blob_deg))
    lo, hi = 0.0, math.acos(1 / d)
    for _ in range(60):
        th = 0.5 * (lo + hi)
        beta = 2 * th + math.atan2(math.sin(th), d - math.cos(th))
        miss = abs((d - math.cos(th)) * math.sin(beta) + math.sin(th) * math.cos(beta))
        lo, hi = (th, hi) if miss <= body else (lo, th)
    focal = r_img * math.sqrt(d * d - 1)
    return focal * math.sin(lo) / (d - math.cos(lo))


def test_seeded_and_deterministic():
    a, _ = render_probe(smooth_env, ROOFTOP, 64, seed=3)
    b, _ = render_probe(smooth_env, ROOFTOP, 64, seed=3)
    c, _ = render_probe(smooth_env, ROOFTOP, 64, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_round_trip_smooth_latlong():
    h = 64
    truth = smooth_env(directions(h).reshape(-1, 3)).reshape(h, 2 * h, 3)
    fine = smooth_env(directions(256).reshape(-1, 3)).reshape(256, 512, 3)
    img, _ = render_probe(fine, ROOFTOP, 256, camera_blob=False)
    ll, valid = unwrap_probe(img, ROOFTOP, h)
    om = solid_angles(h)[:, None, None] * np.ones((1, 2 * h, 3))
    rms = math.sqrt(((om * (ll - truth) ** 2)[valid]).sum() / ((om * truth ** 2)[valid]).sum())
    assert rms < ROUND_TRIP_TOL


def test_bad_input():
    with pytest.raises(InputError, match="twice as wide"):
        render_probe(np.ones((10, 10, 3)), ORTHO, 64)
    bad = np.ones((8, 16, 3))
    bad[2, 3] = np.inf
    with pytest.raises(InputError, match="NaN/inf"):
        render_probe(bad, ORTHO, 64)
    with pytest.raises(InputError, match="size"):
        render_probe(np.ones((8, 16, 3)), ORTHO, 4)
