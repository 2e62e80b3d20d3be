"""Raw probe photographs of the validation scene and the capture path held to their truth (issue 19, item 4)."""

import dataclasses
import math

import numpy as np
import pytest

from pipeline.bench import probe_path
from pipeline.demo_site import DARK_ELEVATION_DEG
from pipeline.probe_scene import DUSK_ELEVATIONS_DEG, ProbeRig, _environment, probe_photos, site_frames
from pipeline.validation_scene import TEST_GROUPS, load_validation_scene
from stages.classify import ClassifyThresholds, classify_sky, site_reference_energy, sky_measures
from stages.latlong import solid_angles
from stages.solar import solar_position, sun_vectors
from stages.synthetic.probe import _fibonacci_directions
from stages.unwrap_geometry import direction_to_sphere_pixel

#: Monte-Carlo integral of the redrawn environment over 2**20 nearly uniform directions
#: against the map's own integral (the sun's lobe spans ~3000 of them).
ENERGY_RTOL = 0.01
#: The dusk frames' instants are searched on a 5 s grid: the sun sinks ~0.02 deg in 5 s.
ELEVATION_ATOL_DEG = 0.03
#: Spacing of the 2**20 directions, degrees: the brightest of them is this near the lobe's peak.
SPACING_DEG = math.degrees(math.sqrt(4 * math.pi / (1 << 20)))


@pytest.fixture(scope="module")
def scene():
    return load_validation_scene()


@pytest.fixture(scope="module")
def frames(scene):
    return site_frames(scene)


def test_dusk_frames_sit_at_their_elevations_and_labels(frames):
    dusk = np.flatnonzero(np.array(frames.kinds) == "dusk")
    assert len(dusk) == 6 * len(DUSK_ELEVATIONS_DEG)
    elevation = np.rad2deg(solar_position(frames.times_s[dusk], 42.36, -71.06)[0])
    wanted = np.tile(DUSK_ELEVATIONS_DEG, 6)
    np.testing.assert_array_less(elevation, wanted)
    np.testing.assert_allclose(elevation, wanted, atol=ELEVATION_ATOL_DEG)
    labels = np.array(frames.labels)[dusk]
    assert (labels == np.where(wanted < DARK_ELEVATION_DEG, "too_dark", "ok")).all()
    assert set(np.array(frames.labels)[np.array(frames.kinds) != "dusk"]) <= {"ok", "sun_only"}


def test_redrawn_sun_keeps_the_map_energy(scene, frames):
    i = int(np.argmax([m.max() for m in frames.maps[:120]]))  # a frame with its sun out
    sun = sun_vectors(frames.times_s[i:i + 1], 42.36, -71.06)[0]
    table = frames.maps[i].astype(np.float64)
    d = _fibonacci_directions(1 << 20)
    got = _environment(table, sun)(d).mean(axis=0) * 4 * math.pi
    omega = solid_angles(table.shape[0])[:, None, None]
    np.testing.assert_allclose(got, (table * omega).sum(axis=(0, 1)), rtol=ENERGY_RTOL)
    # the lobe's peak is at the sun, not at its map pixel's centre
    near = d[d @ sun > math.cos(math.radians(1.5))]
    values = _environment(table, sun)(near).mean(axis=1)
    assert np.degrees(np.arccos(near[np.argmax(values)] @ sun)) < SPACING_DEG


def test_glint_is_where_the_sun_is(frames):
    rig = ProbeRig(size=128, noise=0.0)
    i = int(np.argmax([m.max() for m in frames.maps[:120]]))
    sun = sun_vectors(frames.times_s[i:i + 1], 42.36, -71.06)
    photo = probe_photos(frames.maps[i:i + 1], rig, suns=sun)[0]
    lum = photo.mean(axis=-1)
    y, x = np.unravel_index(np.argmax(lum), lum.shape)
    px, py, seen = direction_to_sphere_pixel(sun, rig.geometry(), lum.shape)
    assert seen[0] and math.hypot(x - px[0], y - py[0]) <= 1.0


def test_capture_path_holds_to_the_truth(scene, frames):
    """A reduced run of the bench section: every training day, one light per test group."""
    keep = np.r_[np.arange(0, 120, 4), np.flatnonzero(np.array(frames.kinds) != "train")]
    small = dataclasses.replace(frames, maps=frames.maps[keep], names=tuple(np.array(frames.names)[keep]),
                                kinds=tuple(np.array(frames.kinds)[keep]), times_s=frames.times_s[keep],
                                labels=tuple(np.array(frames.labels)[keep]),
                                sun_elevation_deg=frames.sun_elevation_deg[keep])
    names = np.array(scene.test_groups)
    test = np.concatenate([np.flatnonzero(names == g)[:1] for g in TEST_GROUPS])
    train = np.arange(0, 120, 4)
    sub = dataclasses.replace(
        scene, train_lights=scene.train_lights[train], train_images=scene.train_images[train],
        groups=scene.groups[train], train_names=tuple(scene.train_names[i] for i in train),
        test_lights=scene.test_lights[test], test_images=scene.test_images[test],
        test_groups=tuple(names[test]), test_names=tuple(scene.test_names[i] for i in test))
    row = probe_path.run_rig(sub, small, ProbeRig(size=160), fills=("inpaint", "truth"))
    assert row["method"] == "glints"
    assert max(map(abs, row["circle"]["glints"])) < 0.1
    assert row["unwrap"]["detected"] < 1.05 * row["unwrap"]["true circle"]
    assert row["accuracy"] > 0.85
    assert list(row["relit"]) == ["true maps", "inpaint", "truth"]
    for errors in row["relit"].values():
        assert list(errors) == list(TEST_GROUPS) and all(0 < e < 1 for e in errors.values())
    assert "reflectance 1" in probe_path.format_rows([row])


def _dusk_labels(frames, thresholds):
    """Labels of one day's dusk frames photographed and captured (the lit median from every
    tenth training frame, captured the same way)."""
    dusk = np.flatnonzero(np.array(frames.kinds) == "dusk")[:len(DUSK_ELEVATIONS_DEG)]
    index = np.r_[np.arange(0, 120, 10), dusk]
    rig = ProbeRig(size=96)
    suns = sun_vectors(frames.times_s[index], 42.36, -71.06)
    g = rig.geometry()
    captured = probe_path.capture(probe_photos(frames.maps[index], rig, suns=suns),
                                  (g.centre_x, g.centre_y, g.radius), rig, 32)
    filled = captured.filled("inpaint", suns)
    measures = [sky_measures(m, valid=v, sun_direction=s, params=thresholds)
                for m, v, s in zip(filled, captured.measured, suns)]
    reference = site_reference_energy([m["total_energy"] for m in measures], thresholds.lit_fraction)
    got = [classify_sky(m, thresholds, reference_energy=reference)[0] for m in measures[-len(dusk):]]
    return got, [frames.labels[i] for i in dusk]


def test_dusk_frames_past_civil_twilight_are_too_dark(frames):
    got, truth = _dusk_labels(frames, ClassifyThresholds())
    assert truth == ["ok", "ok", "ok", "too_dark", "too_dark", "too_dark"]
    assert got == truth
    # the energy cut alone (0.3% of the lit median) keeps the frame just past twilight (~0.5%)
    energy_only, _ = _dusk_labels(frames, ClassifyThresholds(twilight_energy_fraction=0.0))
    assert energy_only[3] == "ok"


#: Relit difference (image relative RMS) between a held-out sky's full-sphere map and the
#: map its probe photograph gives (true circle, today's fill), median over the group. Sun hidden
#: (its share of the light under 0.1): the blind cone and the resampling alone; skies with
#: the sun out: its disc spread over map pixels (and cells) by the photograph and the unwrap
#: where the map holds it in one pixel. Measured at 128 px: sun hidden 0.013-0.029 (median
#: 0.014), sun out 0.024-0.24 (median 0.033; the worst two with the sun near a cell edge).
OVERCAST_AGREEMENT = 0.02
SUNNY_AGREEMENT = 0.05


def test_relighting_a_probe_photo_agrees_with_the_full_sphere_map(scene):
    from datetime import datetime

    from stages.metrics import relative_rms
    from stages.relight import relighter
    from stages.smooth import SmoothParams, fit_smooth

    train = np.arange(0, 120, 4)
    field, _ = fit_smooth(scene.train_lights[train], scene.train_images[train],
                          SmoothParams(lam=0.1, sharp_window=0), mask=scene.mask)
    entries = {e["name"]: e for e in scene.manifest["lights"]}
    skies = [i for i, g in enumerate(scene.test_groups) if g == "heldout_sky"]
    times = np.array([datetime.fromisoformat(entries[scene.test_names[i]]["time_utc"]).timestamp()
                      for i in skies])
    suns = sun_vectors(times, 42.36, -71.06)
    rig = ProbeRig(size=128)
    g = rig.geometry()
    captured = probe_path.capture(probe_photos(scene.test_lights[skies], rig, suns=suns),
                                  (g.centre_x, g.centre_y, g.radius), rig, scene.test_lights.shape[1])
    relight = relighter(field)
    full = relight(scene.test_lights[skies]).astype(np.float64)
    probe = relight(captured.filled("inpaint", suns)).astype(np.float64)
    difference = relative_rms(full, probe, scene.mask)
    sunny = np.array([entries[scene.test_names[i]]["sun_share"] > 0.1 for i in skies])
    assert sunny.any() and (~sunny).any()
    assert np.median(difference[~sunny]) < OVERCAST_AGREEMENT
    assert np.median(difference[sunny]) < SUNNY_AGREEMENT
