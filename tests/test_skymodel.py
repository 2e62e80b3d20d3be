"""The Perez sky fitted to a partly measured map (stages.skymodel) against the CIE standard clear sky."""

import math

import numpy as np
import pytest

from stages.errors import InputError
from stages.fill import fill_latlong
from stages.latlong import directions
from stages.skymodel import fit_perez

H = 64
#: The CIE clear sky (type 12) needs a = -1, just outside the fit's bound (-0.99): the fitted
#: sky departs from it by up to this share near the zenith and the horizon.
RTOL = 0.02
SUN = np.array([math.cos(math.radians(30)) * math.sin(2.0), math.sin(math.radians(30)),
                math.cos(math.radians(30)) * math.cos(2.0)])


def cie_clear_sky(d: np.ndarray) -> np.ndarray:
    """CIE S 011 standard general sky, type 12 (clear, low turbidity), relative luminance
    (its own formula, with the exp(d pi / 2) term), times a bluish colour; ground 0.05."""
    a, b, c, dd, e = -1.0, -0.32, 10.0, -3.0, 0.45
    cos_z = np.maximum(d[..., 1], 1e-6)
    chi = np.arccos(np.clip(d @ SUN, -1, 1))
    gradation = 1 + a * np.exp(b / cos_z)
    indicatrix = 1 + c * (np.exp(dd * chi) - math.exp(dd * math.pi / 2)) + e * np.cos(chi) ** 2
    sky = (gradation * indicatrix)[..., None] * np.array([0.6, 0.8, 1.0])
    return np.where((d[..., 1] > 0)[..., None], sky, 0.05)


def blind_cone(deg: float = 27.0) -> np.ndarray:
    axis = np.array([0.0, -math.sin(math.radians(5)), math.cos(math.radians(5))])
    return directions(H) @ axis > math.cos(math.radians(deg))


def test_fit_recovers_the_clear_sky_in_the_blind_cone():
    truth = cie_clear_sky(directions(H)).astype(np.float32)
    hole = blind_cone()
    sky = fit_perez(np.where(hole[..., None], 0, truth), ~hole, SUN)
    up = hole & (directions(H)[..., 1] > 0.02)
    got = sky.radiance(directions(H)[up])
    np.testing.assert_allclose(got, truth[up], rtol=RTOL)


def test_skymodel_fill_keeps_the_horizon_sharp():
    truth = cie_clear_sky(directions(H)).astype(np.float32)
    hole = blind_cone()
    res = fill_latlong(np.where(hole[..., None], 0, truth), ~hole, method="skymodel", sun_direction=SUN)
    d = directions(H)
    below = hole & (d[..., 1] < 0)
    np.testing.assert_allclose(res.latlong[below], 0.05, rtol=1e-6)   # the ground's own value
    up = hole & (d[..., 1] > 0.02)
    np.testing.assert_allclose(res.latlong[up], truth[up], rtol=RTOL)
    # inpainting blends the sky into the ground across the horizon (measured: up to 15x the
    # ground's value below it, 38% off above it)
    inpainted = fill_latlong(np.where(hole[..., None], 0, truth), ~hole)
    assert np.abs(inpainted.latlong[below] / 0.05 - 1).max() > 1.0


def test_skymodel_needs_the_sun_and_some_sky():
    truth = cie_clear_sky(directions(H)).astype(np.float32)
    with pytest.raises(InputError, match="sun_direction"):
        fill_latlong(truth, ~blind_cone(), method="skymodel")
    nothing = directions(H)[..., 1] <= 0
    with pytest.raises(InputError, match="measured sky pixels"):
        fit_perez(truth, nothing, SUN)
