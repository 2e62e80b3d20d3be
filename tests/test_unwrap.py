"""Chrome sphere -> lat-long (stages.unwrap, stages.unwrap_geometry, detect_sphere): known-answer
geometry, energy, round trips.

The reference probes here are traced by this file's own plain code (scalar or
per-sub-sample loops), not by stages.synthetic.probe, so unwrap is never only
checked against a model written alongside it.
"""

import math

import numpy as np
import pytest

from stages.errors import InputError
from stages.latlong import directions, solid_angles
from stages.unwrap import apply_unwrap_map, make_unwrap_map, unwrap_probe
from stages.unwrap_detect import detect_sphere
from stages.unwrap_geometry import ProbeGeometry, camera_basis, direction_to_sphere_pixel, reflection_angle

ANGLE_TOL_RAD = 1e-9          # exact inverse map vs a scalar forward trace
SUN_DIRECTION_TOL_DEG = 0.5   # issue target
ENERGY_TOL = 0.005            # issue target (total energy over valid directions)
SMOOTH_RMS_TOL = 0.01         # smooth environment: relative RMS against the analytic truth
CONSTANT_TOL = 1e-5           # a constant environment stays constant
DETECT_TOL_PX = 1.0
ALIAS_TOL = 0.06             # 4 x 4 vs 10 x 10 sub-samples on a 1-pixel checkerboard
ORTHO_OFFSET_MIN_DEG = 2.0    # an orthographic unwrap of a perspective capture is this far off

ROOFTOP = ProbeGeometry(127.5, 127.5, 115.0, camera="perspective", fov_deg=16.0,
                        heading_deg=30.0, tilt_deg=-10.0)


# ----------------------------------------------------------------- plain reference tracer

def trace_pixel(x: float, y: float, g: ProbeGeometry, width: int):
    """Reflected direction of the camera ray through image point (x, y), scalar code."""
    right, up, forward = camera_basis(g.heading_deg, g.tilt_deg)
    if g.camera == "orthographic":
        a, b = (x - g.centre_x) / g.radius, -(y - g.centre_y) / g.radius
        if a * a + b * b > 1:
            return None
        n = a * right + b * up - math.sqrt(1 - a * a - b * b) * forward
        w = forward
    else:
        f = 0.5 * width / math.tan(math.radians(g.fov_deg) / 2)
        dist = math.hypot(f, g.radius) / g.radius
        w = forward + (x - g.centre_x) / f * right - (y - g.centre_y) / f * up
        w = w / np.linalg.norm(w)
        c = -dist * forward
        bq = float(w @ c)
        disc = bq * bq - (c @ c - 1)
        if disc < 0:
            return None
        n = c + (-bq - math.sqrt(disc)) * w
    return w - 2 * float(w @ n) * n


def sun_and_sky(sun_dir, sun_radius_deg=0.8, sun_value=400.0):
    """Analytic environment: smooth sky + a small uniform disk sun."""
    cos_r = math.cos(math.radians(sun_radius_deg))

    def env(d):
        sky = 1.0 + 0.6 * d[..., 1] + 0.3 * d[..., 0] * d[..., 2]
        sun = np.where(d @ sun_dir > cos_r, sun_value, 0.0)
        return np.stack([sky + sun, 0.8 * sky + sun, 0.6 * sky + sun], axis=-1)
    sun_energy = sun_value * 2 * math.pi * (1 - cos_r)
    return env, sun_energy


def brute_force_probe(env, g: ProbeGeometry, size: int, s: int = 6, background=None):
    """Probe image by per-sub-sample ray tracing (vectorised over pixels only)."""
    right, up, forward = camera_basis(g.heading_deg, g.tilt_deg)
    f = 0.5 * size / math.tan(math.radians(g.fov_deg) / 2)
    dist = math.hypot(f, g.radius) / g.radius
    c = -dist * forward
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    image = np.zeros((size, size, 3))
    for i in range(s):
        for j in range(s):
            x = xx + (j + 0.5) / s - 0.5
            y = yy + (i + 0.5) / s - 0.5
            w = (forward + ((x - g.centre_x) / f)[..., None] * right
                 - ((y - g.centre_y) / f)[..., None] * up)
            w /= np.linalg.norm(w, axis=-1, keepdims=True)
            bq = w @ c
            disc = bq * bq - (c @ c - 1)
            hit = disc >= 0
            t = -bq - np.sqrt(np.maximum(disc, 0))
            n = c + t[..., None] * w
            r = w - 2 * np.sum(w * n, axis=-1, keepdims=True) * n
            val = env(r / np.linalg.norm(r, axis=-1, keepdims=True))
            bg = 0.0 if background is None else np.asarray(background(x, y))[..., None]
            image += np.where(hit[..., None], val, bg)
    return (image / (s * s)).astype(np.float32)


def pixel_truth(env, h: int, s: int = 8):
    """Lat-long truth: env averaged over s x s samples per pixel."""
    w = 2 * h
    elev = np.pi / 2 - np.pi * (np.arange(h * s) + 0.5) / (h * s)
    lon = np.pi - 2 * np.pi * (np.arange(w * s) + 0.5) / (w * s)
    d = np.stack(np.broadcast_arrays(np.cos(elev)[:, None] * np.sin(lon), np.sin(elev)[:, None],
                                     np.cos(elev)[:, None] * np.cos(lon)), axis=-1)
    return env(d).reshape(h, s, w, s, 3).mean(axis=(1, 3))


# ----------------------------------------------------------------- geometry

def test_camera_basis_known_values_and_orthonormal():
    right, up, forward = camera_basis(0, 0)
    np.testing.assert_allclose(forward, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(right, [-1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(up, [0, 1, 0], atol=1e-15)
    right, up, forward = camera_basis(90, 0)
    np.testing.assert_allclose(forward, [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(right, [0, 0, 1], atol=1e-15)
    right, up, forward = camera_basis(37, -62)
    m = np.stack([right, up, forward])
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert forward[1] < 0 and up[1] > 0


def test_rooftop_distance_is_about_eight_radii():
    assert ROOFTOP.distance(256) == pytest.approx(7.98, abs=0.01)
    assert math.isinf(ProbeGeometry(10, 10, 5, camera="orthographic").distance(20))


@pytest.mark.parametrize("dist", [1.3, 8.0, 50.0])
def test_reflection_angle_matches_bisection(dist):
    beta = np.linspace(0, np.pi - math.asin(1 / dist), 41)
    theta = reflection_angle(beta, dist)
    for b, t in zip(beta, theta):
        lo, hi = 0.0, math.acos(1 / dist)
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if 2 * mid + math.atan2(math.sin(mid), dist - math.cos(mid)) < b:
                lo = mid
            else:
                hi = mid
        assert t == pytest.approx(lo, abs=1e-10)


@pytest.mark.parametrize("camera", ["orthographic", "perspective"])
def test_direction_lands_on_pixel_that_reflects_it(camera):
    g = ProbeGeometry(127.5, 120.0, 110.0, camera=camera, fov_deg=16.0, heading_deg=-50.0,
                      tilt_deg=15.0, grazing_cutoff_deg=89.0)
    rng = np.random.default_rng(7)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x, y, valid = direction_to_sphere_pixel(d, g, (256, 256))
    assert valid.sum() > 150
    for k in np.flatnonzero(valid):
        r = trace_pixel(x[k], y[k], g, 256)
        assert r is not None
        assert np.linalg.norm(r - d[k]) < ANGLE_TOL_RAD  # chord ~ angle, without acos' rounding


def test_orthographic_known_pixels():
    g = ProbeGeometry(100.0, 100.0, 80.0, camera="orthographic")  # camera looks along +z
    x, y, valid = direction_to_sphere_pixel(np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]]), g,
                                            (201, 201))
    # zenith: normal halfway between +y and -z, 45 degrees up from the centre
    assert (x[0], y[0]) == pytest.approx((100.0, 100.0 - 80 * math.sqrt(0.5)))
    assert (x[1], y[1]) == pytest.approx((100.0, 100.0))  # back at the camera: the centre
    # -x is image right (camera looks along +z), 45 degrees out
    assert (x[2], y[2]) == pytest.approx((100.0 + 80 * math.sqrt(0.5), 100.0))
    assert valid.all()
    _, _, blind = direction_to_sphere_pixel(np.array([[0.0, 0, 1]]), g, (201, 201))
    assert not blind[0]


def test_blind_spot_and_cutoff_are_invalid():
    g = ROOFTOP
    h = 64
    umap = make_unwrap_map(g, (256, 256), h)
    dirs = directions(h)
    forward = g.basis()[2]
    angle = np.degrees(np.arccos(np.clip(dirs @ forward, -1, 1)))
    alpha = math.degrees(math.asin(1 / g.distance(256)))
    assert not umap.valid[angle < alpha].any()          # the true blind spot
    assert umap.valid[angle > 40].all()                  # far from it everything is seen
    g90 = ProbeGeometry(127.5, 127.5, 115.0, fov_deg=16.0, heading_deg=30.0, tilt_deg=-10.0,
                        grazing_cutoff_deg=90.0)
    assert make_unwrap_map(g90, (256, 256), h).valid.sum() > umap.valid.sum()


# ----------------------------------------------------------------- radiometry

def test_constant_environment_stays_constant():
    probe = np.full((256, 256, 3), 2.5, np.float32)
    ll, valid = unwrap_probe(probe, ROOFTOP, 64)
    np.testing.assert_allclose(ll[valid], 2.5, rtol=CONSTANT_TOL)


def test_orthographic_energy_is_conserved():
    # An orthographic mirror ball maps disk area to solid angle uniformly: 4 sr per r^2.
    g = ProbeGeometry(63.5, 63.5, 60.0, camera="orthographic", grazing_cutoff_deg=90.0)
    yy, xx = np.mgrid[0:128, 0:128].astype(np.float64)
    field = 1 + 0.5 * np.sin(xx / 9.0) * np.cos(yy / 13.0)
    probe = np.repeat(field[..., None], 3, axis=2).astype(np.float32)
    s = 16
    sub = (np.arange(s) + 0.5) / s - 0.5
    inside = np.zeros((128, 128))
    for a in sub:
        for b in sub:
            inside += np.hypot(xx + a - 63.5, yy + b - 63.5) <= 60.0
    inside /= s * s
    probe_energy = float((field * inside).sum() * 4 / 60.0 ** 2)
    ll, valid = unwrap_probe(probe, g, 128)
    latlong_energy = float((ll[..., 0] * solid_angles(128)[:, None]).sum())
    assert valid.all()
    assert latlong_energy == pytest.approx(probe_energy, rel=ENERGY_TOL)


@pytest.fixture(scope="module")
def traced_rooftop():
    sun_dir = np.array([0.5, 0.6, 0.3])
    sun_dir /= np.linalg.norm(sun_dir)
    env, sun_energy = sun_and_sky(sun_dir)
    probe = brute_force_probe(env, ROOFTOP, 256, background=lambda x, y: 0.05)
    return env, sun_dir, sun_energy, probe


def sun_centroid(ll, valid, cone_deg=5.0):
    dirs = directions(ll.shape[0])
    lum = np.where(valid, ll.mean(axis=-1), 0)
    peak = dirs[np.unravel_index(np.argmax(lum), lum.shape)]
    near = np.degrees(np.arccos(np.clip(dirs @ peak, -1, 1))) < cone_deg
    ring = (np.degrees(np.arccos(np.clip(dirs @ peak, -1, 1))) < 2 * cone_deg) & ~near
    wgt = np.maximum(lum - np.median(lum[ring]), 0) * near * solid_angles(ll.shape[0])[:, None]
    c = (wgt[..., None] * dirs).sum(axis=(0, 1))
    return c / np.linalg.norm(c)


def test_brute_force_probe_sun_direction_energy_and_sky(traced_rooftop):
    env, sun_dir, sun_energy, probe = traced_rooftop
    ll, valid = unwrap_probe(probe, ROOFTOP, 128)
    est = sun_centroid(ll, valid)
    assert math.degrees(math.acos(min(1, est @ sun_dir))) < SUN_DIRECTION_TOL_DEG
    truth = pixel_truth(env, 128)
    om = solid_angles(128)[:, None, None] * np.ones((1, 256, 3))
    energy = (om * ll)[valid].sum() / (om * truth)[valid].sum()
    assert energy == pytest.approx(1.0, abs=ENERGY_TOL)
    far = np.degrees(np.arccos(np.clip(directions(128) @ sun_dir, -1, 1))) > 5
    m = valid & far
    rms = math.sqrt(((om * (ll - truth) ** 2)[m]).sum() / ((om * truth ** 2)[m]).sum())
    assert rms < SMOOTH_RMS_TOL


def test_orthographic_model_misplaces_a_perspective_sun(traced_rooftop):
    # The perspective model matters: unwrapping the same capture as orthographic moves the sun.
    _, sun_dir, _, probe = traced_rooftop
    ortho = ProbeGeometry(127.5, 127.5, 115.0, camera="orthographic", heading_deg=30.0,
                          tilt_deg=-10.0)
    ll, valid = unwrap_probe(probe, ortho, 128)
    est = sun_centroid(ll, valid)
    assert math.degrees(math.acos(min(1, est @ sun_dir))) > ORTHO_OFFSET_MIN_DEG


def test_single_bright_pixel_goes_to_its_direction_and_keeps_its_energy():
    g = ROOFTOP
    d = np.array([-0.3, 0.2, -0.9])
    d /= np.linalg.norm(d)
    x, y, valid = direction_to_sphere_pixel(d[None], g, (256, 256))
    assert valid[0]
    probe = np.zeros((256, 256, 3), np.float32)
    ix, iy = int(round(x[0])), int(round(y[0]))
    probe[iy, ix] = 1000.0
    ll, v = unwrap_probe(probe, g, 128)
    est = sun_centroid(ll, v)
    centre_dir = trace_pixel(ix, iy, g, 256)
    # lands where the pixel's own ray reflects (within the pixel's ~1 degree footprint)
    assert math.degrees(math.acos(min(1, est @ centre_dir))) < 0.3
    # and carries the pixel's solid angle worth of energy (Jacobian by finite differences)
    e = 1e-3
    dx = trace_pixel(ix + e, iy, g, 256) - trace_pixel(ix - e, iy, g, 256)
    dy = trace_pixel(ix, iy + e, g, 256) - trace_pixel(ix, iy - e, g, 256)
    pixel_sr = np.linalg.norm(np.cross(dx, dy)) / (4 * e * e)
    energy = float((ll[..., 0] * solid_angles(128)[:, None]).sum())
    assert energy == pytest.approx(1000.0 * pixel_sr, rel=0.02)


def test_fine_checkerboard_does_not_alias():
    # A 1-pixel checkerboard is the worst case: the 4 x 4 sub-samples must integrate it
    # like a dense 10 x 10 box filter does, where one sample per pixel aliases.
    yy, xx = np.mgrid[0:256, 0:256]
    board = ((xx + yy) % 2).astype(np.float32)
    probe = np.repeat(board[..., None], 3, axis=2)
    dense, valid = unwrap_probe(probe, ROOFTOP, 128, supersample=10)
    ll, _ = unwrap_probe(probe, ROOFTOP, 128)
    naive, _ = unwrap_probe(probe, ROOFTOP, 128, supersample=1)
    assert np.abs(ll - dense)[valid].max() < ALIAS_TOL
    assert np.abs(naive - dense)[valid].max() > 3 * ALIAS_TOL  # the test can tell aliasing


def test_coarse_output_uses_pyramid_and_keeps_mean():
    rng = np.random.default_rng(3)
    probe = rng.random((512, 512, 3)).astype(np.float32)
    g = ProbeGeometry(255.5, 255.5, 250.0, fov_deg=16.0)
    umap = make_unwrap_map(g, probe.shape, 16)
    assert len(umap.maps) > 1
    ll, valid = apply_unwrap_map(probe, umap)
    # many probe pixels per output pixel: averages of uniform noise concentrate at 0.5
    assert np.abs(ll[valid] - 0.5).max() < 0.1


def test_reflectance_scales_radiance():
    probe = np.full((64, 64, 3), 0.8, np.float32)
    g = ProbeGeometry(31.5, 31.5, 30.0, fov_deg=16.0)
    umap = make_unwrap_map(g, probe.shape, 16)
    a, v = apply_unwrap_map(probe, umap)
    b, _ = apply_unwrap_map(probe, umap, reflectance=0.8)
    np.testing.assert_allclose(b[v], a[v] / 0.8, rtol=1e-6)


def test_float64_and_float32_agree():
    rng = np.random.default_rng(4)
    probe = rng.random((64, 64, 3))
    g = ProbeGeometry(31.5, 31.5, 30.0, fov_deg=16.0)
    a, _ = unwrap_probe(probe, g, 16)
    b, _ = unwrap_probe(probe.astype(np.float32), g, 16)
    assert a.dtype == np.float32
    np.testing.assert_allclose(a, b, rtol=1e-6)


# ----------------------------------------------------------------- detection

def test_detect_sphere_finds_traced_rim(traced_rooftop):
    probe = traced_rooftop[3]
    yy, xx = np.mgrid[0:256, 0:256]
    textured = probe + (0.02 * (1 + np.sin(xx / 7.0) * np.cos(yy / 5.0)))[..., None].astype(np.float32) \
        * (np.hypot(xx - 127.5, yy - 127.5) > 116)[..., None]
    cx, cy, r = detect_sphere(textured)
    assert (cx, cy, r) == pytest.approx((127.5, 127.5, 115.0), abs=DETECT_TOL_PX)


def test_detect_sphere_off_centre():
    env, _ = sun_and_sky(np.array([0.0, 1.0, 0.0]))
    g = ProbeGeometry(110.3, 140.8, 90.4, fov_deg=16.0, heading_deg=10.0)
    probe = brute_force_probe(env, g, 256, s=3, background=lambda x, y: 0.2 + 0.05 * np.sin(x / 11))
    cx, cy, r = detect_sphere(probe)
    assert (cx, cy, r) == pytest.approx((110.3, 140.8, 90.4), abs=DETECT_TOL_PX)


def test_detect_sphere_without_sphere_raises(rng):
    noise = rng.random((128, 128, 3)).astype(np.float32)
    with pytest.raises(InputError, match="no sphere found in sky-001.exr"):
        detect_sphere(noise, name="sky-001.exr")


# ----------------------------------------------------------------- bad input

def test_bad_inputs_name_the_problem():
    g = ProbeGeometry(31.5, 31.5, 30.0, fov_deg=16.0)
    umap = make_unwrap_map(g, (64, 64), 16)
    with pytest.raises(InputError, match="made for 64x64"):
        apply_unwrap_map(np.zeros((80, 64, 3), np.float32), umap, name="sky.exr")
    bad = np.zeros((64, 64, 3), np.float32)
    bad[3, 4, 1] = np.nan
    with pytest.raises(InputError, match="NaN/inf"):
        unwrap_probe(bad, g, 16)
    with pytest.raises(InputError, match="NaN/inf"):
        detect_sphere(bad)
    with pytest.raises(InputError, match="does not fit"):
        make_unwrap_map(ProbeGeometry(31.5, 31.5, 40.0), (64, 64), 16)
    with pytest.raises(InputError, match="remap limit"):
        make_unwrap_map(g, (64, 64), 4096, supersample=16)
    with pytest.raises(InputError, match="camera"):
        ProbeGeometry(1, 1, 5, camera="fisheye")
    with pytest.raises(InputError, match="grazing_cutoff_deg"):
        ProbeGeometry(1, 1, 5, grazing_cutoff_deg=95)
    with pytest.raises(InputError, match="fov_deg or focal_px"):
        ProbeGeometry(1, 1, 5, fov_deg=None)
    with pytest.raises(InputError, match="expected a 3-D array"):
        unwrap_probe(np.zeros((64, 64), np.float32), g, 16)


def test_bench_turns_skylibs_into_our_orientation():
    # The benchmark's baseline must be compared in our orientation: on an orthographic
    # probe skylibs' own model is exact, so a bright direction must land where ours does.
    from pipeline.bench.unwrap import _skylibs

    g = ProbeGeometry(127.5, 127.5, 115.0, camera="orthographic")
    d0 = np.array([0.5, 0.3, -0.8]) / np.linalg.norm([0.5, 0.3, -0.8])
    x, y, _ = direction_to_sphere_pixel(d0[None], g, (256, 256))
    probe = np.zeros((256, 256, 3), np.float32)
    probe[int(round(y[0])), int(round(x[0]))] = 1.0
    theirs = _skylibs(probe, g, 64)
    ours, _ = unwrap_probe(probe, g, 64)
    peak = lambda a: np.unravel_index(np.argmax(a[..., 0]), a.shape[:2])  # noqa: E731
    assert np.abs(np.subtract(peak(theirs), peak(ours))).max() <= 1
