"""Occlusion fill (stages.fill): camera detection, smooth-field reconstruction, no hole/halo,
wrap-around in longitude and across the poles."""

import math

import cv2
import numpy as np
import pytest

from pipeline.imageio import read_image
from stages.errors import InputError
from stages.fill import INPAINT_METHODS, detect_camera_reflection, fill_latlong
from stages.latlong import directions, solid_angles
from stages.synthetic.probe import render_probe
from stages.unwrap import unwrap_probe
from stages.unwrap_geometry import ProbeGeometry

# A smooth field varying 4x over the sphere, holes as on a rooftop probe: the camera
# blob (7 degrees radius) and the blind spot with the grazing band (27 degrees radius).
SMALL_HOLE_TOL = 0.06  # max relative error inside the camera blob
BIG_HOLE_MEAN_TOL = 0.1  # mean relative error inside the blind spot
BIG_HOLE_MAX_TOL = 0.3   # max relative error there (OpenCV methods; push-pull gets 0.16)
RING_TOL = 0.35        # filled mean vs the mean of its ring of neighbours (textured map)
SHIFT_TOL = 1e-4       # fill commutes with a longitude roll (relative)

ROOFTOP = ProbeGeometry(127.5, 127.5, 115.0, fov_deg=16.0, heading_deg=30.0, tilt_deg=-10.0)
H = 64


def smooth_field(h):
    d = directions(h)
    base = np.exp(0.6 * d[..., 1] + 0.3 * d[..., 0] - 0.2 * d[..., 2])
    return np.stack([base, 0.8 * base, 0.6 * base], axis=-1).astype(np.float32)


def cone(h, axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.degrees(np.arccos(np.clip(directions(h) @ axis, -1, 1))) < deg


def holes_for(geometry, h):
    forward = geometry.basis()[2]
    return cone(h, forward, 27.0), cone(h, -forward, 7.0)   # blind spot, camera body


@pytest.mark.parametrize("method", INPAINT_METHODS)
def test_smooth_field_is_reconstructed(method):
    truth = smooth_field(H)
    blind, camera = holes_for(ROOFTOP, H)
    damaged = np.where((blind | camera)[..., None], 0.0, truth).astype(np.float32)
    res = fill_latlong(damaged, ~blind, camera_mask=camera, method=method)
    holes = blind | camera
    np.testing.assert_array_equal(res.filled, holes)
    np.testing.assert_array_equal(res.latlong[~holes], truth[~holes])
    rel = (np.abs(res.latlong - truth) / truth).max(axis=-1)
    assert rel[camera].max() < SMALL_HOLE_TOL
    assert rel[blind].mean() < BIG_HOLE_MEAN_TOL
    assert rel[blind].max() < (0.16 if method == "pushpull" else BIG_HOLE_MAX_TOL)
    expected = (solid_angles(H)[:, None] * holes).sum() / (4 * math.pi)
    assert res.fraction == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("method", INPAINT_METHODS)
@pytest.mark.parametrize("domain", ["log", "linear"])
def test_no_dark_hole_no_halo_on_a_real_map(hdri_dir, method, domain):
    env, _ = read_image(hdri_dir / "forest.exr")
    ll = cv2.resize(env, (2 * H, H), interpolation=cv2.INTER_AREA)
    hole = cone(H, [0.6, 0.1, -0.8], 15.0)
    ring = cone(H, [0.6, 0.1, -0.8], 22.0) & ~hole
    damaged = np.where(hole[..., None], 0.0, ll).astype(np.float32)
    res = fill_latlong(damaged, ~hole, method=method, domain=domain)
    om = solid_angles(H)[:, None]
    filled_mean = (res.latlong.mean(-1) * om)[hole].sum() / om.repeat(2 * H, 1)[hole].sum()
    ring_mean = (ll.mean(-1) * om)[ring].sum() / om.repeat(2 * H, 1)[ring].sum()
    assert filled_mean == pytest.approx(ring_mean, rel=RING_TOL)
    assert res.latlong[hole].min() > 0   # no dark pixels left


def test_fill_wraps_around_longitude_seam():
    truth = smooth_field(H)
    axis = [0.0, 0.2, -1.0]  # longitude pi: the hole straddles the left/right edges
    hole = cone(H, axis, 20.0)
    assert hole[:, 0].any() and hole[:, -1].any()
    damaged = np.where(hole[..., None], 0.0, truth).astype(np.float32)
    res = fill_latlong(damaged, ~hole)
    rel = np.abs(res.latlong[hole] - truth[hole]) / truth[hole]
    assert rel.mean() < BIG_HOLE_MEAN_TOL and rel.max() < BIG_HOLE_MAX_TOL
    shift = H // 2
    rolled = fill_latlong(np.roll(damaged, shift, axis=1), np.roll(~hole, shift, axis=1))
    np.testing.assert_allclose(np.roll(rolled.latlong, -shift, axis=1), res.latlong, rtol=SHIFT_TOL)


@pytest.mark.parametrize("method", INPAINT_METHODS)
def test_fill_across_the_pole(method):
    # a camera looking straight up at the sphere puts the blind spot on the zenith
    g = ProbeGeometry(127.5, 127.5, 115.0, fov_deg=16.0, tilt_deg=90.0)
    truth = smooth_field(H)
    blind, _ = holes_for(g, H)
    assert blind[0].all()
    damaged = np.where(blind[..., None], 0.0, truth).astype(np.float32)
    res = fill_latlong(damaged, ~blind, method=method)
    rel = np.abs(res.latlong[blind] - truth[blind]) / truth[blind]
    assert rel.mean() < BIG_HOLE_MEAN_TOL and rel.max() < BIG_HOLE_MAX_TOL



def test_detect_camera_reflection_on_a_rendered_probe(hdri_dir):
    env, _ = read_image(hdri_dir / "courtyard.exr")
    blob = 6.0
    img, _ = render_probe(env, ROOFTOP, 256, camera_blob_deg=blob, seed=2)
    ll, valid = unwrap_probe(img, ROOFTOP, 128)
    toward = -ROOFTOP.basis()[2]
    mask = detect_camera_reflection(ll, valid, toward)
    angle = np.degrees(np.arccos(np.clip(directions(128) @ toward, -1, 1)))
    assert mask[angle < blob - 1.5].all()          # covers the body
    assert angle[mask].max() < blob + 4.0          # and stays compact around it
    res = fill_latlong(ll, valid, camera_mask=mask)
    ring = (angle > blob + 4) & (angle < 2 * blob + 4)
    lum = res.latlong.mean(-1)
    assert lum[mask].mean() == pytest.approx(lum[ring].mean(), rel=RING_TOL)


def test_detect_camera_reflection_finds_nothing_without_a_body():
    truth = smooth_field(H)
    mask = detect_camera_reflection(truth, np.ones((H, 2 * H), bool), [0, 0, -1])
    assert not mask.any()


def test_nothing_to_fill_returns_a_copy():
    truth = smooth_field(16)
    res = fill_latlong(truth, np.ones((16, 32), bool))
    assert res.fraction == 0.0 and not res.filled.any()
    np.testing.assert_array_equal(res.latlong, truth)


def test_bad_inputs():
    ll = smooth_field(16)
    ok = np.ones((16, 32), bool)
    with pytest.raises(InputError, match="method"):
        fill_latlong(ll, ok, method="magic")
    with pytest.raises(InputError, match="valid"):
        fill_latlong(ll, ok[:8])
    with pytest.raises(InputError, match="camera_mask"):
        fill_latlong(ll, ok, camera_mask=np.ones((16, 32), np.uint8))
    with pytest.raises(InputError, match="twice as wide"):
        fill_latlong(ll[:, :16], ok[:, :16])
    bad = ll.copy()
    bad[1, 1, 0] = np.nan
    with pytest.raises(InputError, match="NaN/inf"):
        fill_latlong(bad, ok)
    with pytest.raises(InputError, match="no valid pixel"):
        fill_latlong(ll, np.zeros((16, 32), bool))
    with pytest.raises(InputError, match="toward_camera"):
        detect_camera_reflection(ll, ok, [0, 0, 0])
