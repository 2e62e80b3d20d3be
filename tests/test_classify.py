"""Sky measures and frame classification (stages.classify) on frames of known class."""

import dataclasses

import numpy as np
import pytest

from stages import latlong
from stages.classify import (LABELS, ClassifyThresholds, classify_sky, shift_confirmation, shift_persistence,
                             site_reference_energy, sky_measures)
from stages.colour import luminance
from stages.errors import InputError
from stages.synthetic.sky import sky_sequence, sun_solid_angle

ENERGY_RTOL = 1e-6
SITE = (47.37, 8.54)
NOON = 1.78e9 + 11.5 * 3600  # ~ local noon at the site (UTC+0 sun at 8.5 E), sun ~ 60 deg up
H = 48


@pytest.fixture(scope="module")
def skies():
    """Clear, partly cloudy, overcast and night skies from the procedural generator."""
    times = np.array([NOON, NOON, NOON, NOON - 12 * 3600.0])
    seq = sky_sequence(times, *SITE, H, seed=11, cover=np.array([0.0, 0.3, 1.0, 0.3]))
    return seq


def _reference(seq):
    return site_reference_energy([sky_measures(m)["total_energy"] for m in seq.maps])


def _label(seq, i):
    m = sky_measures(seq.maps[i], sun_direction=seq.sun_direction[i])
    return classify_sky(m, ClassifyThresholds(), reference_energy=_reference(seq)), m


def test_known_classes(skies):
    (clear, why), m_clear = _label(skies, 0)
    assert clear == "sun_only", why
    assert "sun_fraction" in why and "cloud_fraction" in why
    (label, why), m_cloud = _label(skies, 1)
    assert label == "ok", why
    (label, why), m_over = _label(skies, 2)
    assert label == "ok", why
    (label, why), _ = _label(skies, 3)
    assert label == "too_dark" and "min_energy_fraction" in why and "lit median" in why
    assert m_cloud["cloud_fraction"] > 5 * m_clear["cloud_fraction"]
    assert m_over["sun_fraction"] < 0.1 < m_clear["sun_fraction"]
    assert m_clear["sun_angle_deg"] < 0.5 * 180.0 / H  # half a pixel


def test_energy_against_an_independent_integral():
    """A uniform map integrates to 4 pi L; a single pixel to its own solid angle."""
    sky = np.full((H, 2 * H, 3), 2.0, np.float32)
    m = sky_measures(sky)
    np.testing.assert_allclose(m["total_energy"], 8 * np.pi, rtol=ENERGY_RTOL)
    np.testing.assert_allclose(m["irradiance_up"], 2 * np.pi, rtol=1e-3)  # pi L over the upper hemisphere
    spot = np.zeros_like(sky)
    spot[10, 30] = 5.0
    m = sky_measures(spot)
    np.testing.assert_allclose(m["total_energy"], 5.0 * latlong.solid_angles(H)[10], rtol=ENERGY_RTOL)
    assert m["sun_fraction"] == pytest.approx(1.0)


def test_sun_fraction_matches_the_generator_truth(skies):
    m = sky_measures(skies.maps[0])
    sun_energy = float(luminance(skies.sun_disk_radiance[0])) * sun_solid_angle(0.533)
    assert m["sun_fraction"] >= sun_energy / m["upper_energy"] * 0.999


def test_misplaced_sun_is_broken(skies):
    wrong = -np.asarray(skies.sun_direction[0])
    m = sky_measures(skies.maps[0], sun_direction=wrong)
    label, why = classify_sky(m, ClassifyThresholds())
    assert label == "broken" and "predicted sun" in why
    assert classify_sky(m, ClassifyThresholds(check_sun=False))[0] == "sun_only"


def test_sun_hidden_in_the_blind_spot_is_broken(skies):
    sun = np.asarray(skies.sun_direction[1])
    blind = latlong.directions(H) @ sun > np.cos(np.deg2rad(15.0))  # a blind spot around the sun
    m = sky_measures(skies.maps[1], valid=~blind, sun_direction=sun)
    assert m["sun_hidden"] == 1.0
    label, why = classify_sky(m, ClassifyThresholds())
    assert label == "broken" and "blind spot" in why
    assert classify_sky(m, ClassifyThresholds(reject_hidden_sun=False))[0] != "broken"
    visible = sky_measures(skies.maps[1], valid=np.roll(~blind, H, axis=1), sun_direction=sun)
    assert visible["sun_hidden"] == 0.0


def test_nan_and_saturation_and_invalid_are_broken(skies):
    sky = skies.maps[1].copy()
    sky[5, 7, 1] = np.nan
    m = sky_measures(sky)
    assert m["nonfinite_count"] == 1 and np.isfinite(m["total_energy"])
    assert classify_sky(m, ClassifyThresholds())[0] == "broken"
    sat = np.zeros((H, 2 * H), bool)
    sat[:10] = True
    m = sky_measures(skies.maps[1], saturated=sat)
    label, why = classify_sky(m, ClassifyThresholds())
    assert label == "broken" and "saturated_fraction" in why
    valid = np.zeros((H, 2 * H), bool)
    valid[: H // 4] = True
    m = sky_measures(skies.maps[1], valid=valid)
    assert m["valid_fraction"] < 0.5
    assert classify_sky(m, ClassifyThresholds())[0] == "broken"


def test_thresholds_drive_the_decision(skies):
    m = sky_measures(skies.maps[0], sun_direction=skies.sun_direction[0])
    lenient = dataclasses.replace(ClassifyThresholds(), max_sun_fraction=0.99)
    assert classify_sky(m, lenient)[0] == "ok"
    dark = dataclasses.replace(ClassifyThresholds(), min_energy_fraction=1.0)
    assert classify_sky(m, dark, reference_energy=2 * m["total_energy"])[0] == "too_dark"
    assert classify_sky(m, dark)[0] != "too_dark"  # no site reference: too_dark is not judged
    bumped = {**m, "rim_shift_px": 2.5}
    label, why = classify_sky(bumped, ClassifyThresholds())
    assert label == "broken" and "2.50 px" in why and "max_rim_shift_px" in why
    assert set(LABELS) == {"ok", "sun_only", "too_dark", "broken"}


def test_labels_do_not_depend_on_the_cameras_units(skies):
    # too_dark is relative to the site: the same site in units 1000x larger labels the same.
    for scale in (1e-3, 1e3):
        maps = [scale * m for m in skies.maps]
        ref = site_reference_energy([sky_measures(m)["total_energy"] for m in maps])
        for i, m in enumerate(maps):
            label = classify_sky(sky_measures(m, sun_direction=skies.sun_direction[i]), ClassifyThresholds(),
                                 reference_energy=ref)[0]
            assert label == _label(skies, i)[0][0]


def test_the_reference_energy_is_the_median_of_the_lit_frames():
    # Nights and a few absurd frames do not move it; the same site in other units scales it.
    lit = np.array([10.0, 12.0, 14.0, 16.0, 18.0])
    energies = np.concatenate([lit, [1e-4, 2e-4, 0.0, np.nan, 3e-3]])
    assert site_reference_energy(energies) == pytest.approx(float(np.median(lit)))
    assert site_reference_energy(1e3 * energies) == pytest.approx(1e3 * float(np.median(lit)))
    assert np.isnan(site_reference_energy([0.0, np.nan]))


def test_bad_inputs():
    with pytest.raises(InputError, match="twice as wide"):
        sky_measures(np.zeros((10, 10, 3)))
    with pytest.raises(InputError, match="valid"):
        sky_measures(np.zeros((4, 8, 3)), valid=np.ones((4, 4), bool))
    with pytest.raises(InputError, match="max_sun_fraction"):
        ClassifyThresholds(max_sun_fraction=2.0)
    with pytest.raises(InputError, match="missing"):
        classify_sky({"total_energy": 1.0}, ClassifyThresholds())


def test_measure_settings_come_from_the_thresholds(skies):
    default = sky_measures(skies.maps[1])["cloud_fraction"]
    loose = sky_measures(skies.maps[1], params=ClassifyThresholds(structure_contrast=1e-4))["cloud_fraction"]
    strict = sky_measures(skies.maps[1], params=ClassifyThresholds(structure_contrast=50.0))["cloud_fraction"]
    assert loose > default > strict == 0.0
    wide = sky_measures(skies.maps[0], params=ClassifyThresholds(cone_deg=30.0))["sun_fraction"]
    assert wide > sky_measures(skies.maps[0])["sun_fraction"]


def _sun_and_sky(share, ground=5.0):
    """A clear, uniform upper sky (radiance 1, energy 2 pi), a bright ground, and a one-pixel sun
    carrying ``share`` of the upper hemisphere's light."""
    sky = np.zeros((H, 2 * H, 3), np.float32)
    sky[: H // 2] = 1.0
    sky[H // 2:] = ground
    row, col = H // 4, H
    omega = latlong.solid_angles(H)[row]
    others = 2 * np.pi - omega  # the upper hemisphere without the sun's pixel
    sky[row, col] = share / (1 - share) * others / omega
    return sky


@pytest.mark.parametrize("share,label", [(0.32, "ok"), (0.47, "ok"), (0.55, "sun_only"), (0.9, "sun_only")])
def test_sun_only_needs_the_majority_of_the_skys_light(share, label):
    m = sky_measures(_sun_and_sky(share))
    # the sun plus the sky in the cone around it (a cap of 1.5 pixels: 2 pi (1 - cos) sr of radiance
    # 1, counted by pixel centre: 1.5 x slack); the bright ground does not count
    cap = 1.5 * (1 - np.cos(np.deg2rad(1.5 * 180.0 / H))) * (1 - share)
    assert share <= m["sun_fraction"] <= share + cap
    assert m["upper_energy"] == pytest.approx(2 * np.pi / (1 - share), rel=1e-3)
    got, why = classify_sky(m, ClassifyThresholds())
    assert got == label, why


BUMP = {"rim_shift_px": 2.5, "rim_resize_px": 0.1, "rim_shift_persists": 1.0, "glint_offset_px": 2.4}


@pytest.mark.parametrize("change,moved,words", [
    ({}, True, "camera bumped"),
    ({"glint_offset_px": float("nan")}, True, "camera bumped"),          # the sun is not out
    ({"rim_resize_px": -1.4}, False, "radius changed -1.40 px"),          # edges read off clouds
    ({"rim_shift_persists": 0.0}, False, "no neighbouring frame"),       # one frame alone
    ({"glint_offset_px": 0.3}, False, "glint is 0.30 px from its predicted place"),
    ({"rim_shift_px": 1.2}, False, ""),                                  # below max_rim_shift_px
])
def test_a_shift_is_broken_only_when_confirmed(skies, change, moved, words):
    measures = {**BUMP, **change}
    confirmed, why = shift_confirmation(measures, ClassifyThresholds())
    assert confirmed == moved and words in why
    m = {**sky_measures(skies.maps[1], sun_direction=skies.sun_direction[1]), **measures}
    label, reason = classify_sky(m, ClassifyThresholds())
    assert (label == "broken") == moved, reason
    if why and not moved:
        assert "not confirmed" in reason  # the unconfirmed shift is still reported


def test_shift_persistence_over_neighbouring_frames():
    times = np.arange(10) * 600.0
    dx = np.array([0.1, -0.2, 2.0, 0.1, 0.0, 2.6, 2.5, 2.7, 0.2, np.nan])
    dy = np.array([0.0, 0.1, -1.5, 0.0, 0.1, 0.4, 0.5, 0.3, 0.0, np.nan])
    order = np.random.default_rng(3).permutation(10)  # any order of the frames
    got = shift_persistence(times[order], dx[order], dy[order], 0.75)[np.argsort(order)]
    assert got[2] == 0.0            # a one-frame "shift" (cloud edges): its neighbours did not move
    assert (got[5:8] == 1.0).all()  # a bump that stays: each neighbour moved the same way
    assert np.isnan(got[9])         # not measured
    assert got[8] == 0.0 and got[4] == 1.0  # (unshifted frames agree with unshifted neighbours)


def test_past_civil_twilight_is_too_dark_below_the_twilight_ceiling():
    """The twilight rule against the solar model: refraction lifts a sun 6 degrees down to
    the apparent -5.35 degrees that the predictions give."""
    from stages.classify import CIVIL_TWILIGHT_DEG
    from stages.solar import refraction_deg, sun_direction

    assert CIVIL_TWILIGHT_DEG == pytest.approx(-6.0 + 0.6466, abs=1e-3)
    t = ClassifyThresholds()
    sky = np.full((16, 32, 3), 1.0, np.float32)

    def label(share, true_elevation_deg):
        apparent = true_elevation_deg + float(refraction_deg(true_elevation_deg))
        sun = sun_direction(np.deg2rad([apparent]), np.deg2rad([180.0]))[0]
        m = sky_measures(sky, sun_direction=sun)
        return classify_sky(m, t, reference_energy=m["total_energy"] / share)[0]

    assert label(0.005, -6.1) == "too_dark"      # past twilight, dark: the energy cut alone misses it
    assert label(0.005, -5.9) == "ok"            # not yet past twilight
    assert label(0.05, -8.0) == "ok"             # past twilight but lit (clock or site wrong?)
    assert label(0.002, -3.0) == "too_dark"      # the energy cut alone
