"""A low-order physically based sky fitted to the directions a probe measured (issue 19, item 3).

The Perez all-weather luminance distribution (Perez, Seals and Michalsky 1993; the
shape behind the Preetham and Hosek-Wilkie skies) gives the sky's radiance relative
to the zenith from two angles, the zenith angle ``theta`` of the direction and its
angle ``gamma`` to the sun::

    f(theta, gamma) = (1 + a exp(b / cos theta)) (1 + c exp(d gamma) + e cos^2 gamma)

``a, b`` shape the gradient towards the horizon, ``c, d, e`` the circumsolar glow and
the backscatter. Here the five shape parameters and one scale per colour channel are
fitted, per frame, to the measured sky above the horizon (natural log of radiance,
robust soft-L1 loss, the sun's own disc left out), with the sun where the solar model
puts it. The fitted sky is smooth by construction: under broken clouds it is the
sky's mean gradient, not its clouds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from stages.errors import InputError, check_array
from stages.latlong import directions

#: Bounds of (a, b, c, d, e): they keep both factors positive (a > -1 with b < 0, c >= 0, e > -1).
_LOWER = np.array([-0.99, -10.0, 0.0, -10.0, -0.99])
_UPPER = np.array([10.0, -0.01, 50.0, 0.0, 5.0])
_START = np.array([-1.0 + 1e-3, -0.32, 10.0, -3.0, 0.45])  # CIE clear sky
_MIN_COS = 0.01                  # cos(theta) floor: the horizon row stays finite
_SUN_EXCLUSION_DEG = 3.0         # the sun's disc and the brightest glow are not sky
_LOG_SCALE = 0.1                 # soft-L1 switches to linear beyond 10% (in log radiance)
_MIN_PIXELS = 16


@dataclass(frozen=True)
class PerezSky:
    """A fitted Perez sky.

    Attributes
    ----------
    shape : (5,) float64, (a, b, c, d, e).
    log_scale : (3,) float64, natural log of each channel's radiance scale.
    sun : (3,) float64 unit vector towards the sun.
    rms_log : float, RMS residual of the fitted pixels, natural-log radiance.
    """

    shape: np.ndarray
    log_scale: np.ndarray
    sun: np.ndarray
    rms_log: float

    def radiance(self, d: np.ndarray) -> np.ndarray:
        """(N, 3) float64 radiance along (N, 3) unit directions (the sky's formula; meaningful above
        the horizon)."""
        return np.exp(self.log_scale[None, :] + _log_shape(self.shape, d, self.sun)[:, None])


def _log_shape(p: np.ndarray, d: np.ndarray, sun: np.ndarray) -> np.ndarray:
    a, b, c, dd, e = p
    cos_t = np.maximum(d[:, 1], _MIN_COS)
    cos_g = np.clip(d @ sun, -1.0, 1.0)
    gamma = np.arccos(cos_g)
    return np.log1p(a * np.exp(b / cos_t)) + np.log1p(c * np.exp(dd * gamma) + e * cos_g ** 2)


def fit_perez(latlong: np.ndarray, measured: np.ndarray, sun_direction) -> PerezSky:
    """Fit a Perez sky to the measured directions above the horizon of one map.

    Parameters
    ----------
    latlong : (h, 2h, 3) float, linear radiance (docs/CONVENTIONS.md orientation).
    measured : (h, 2h) bool, True where the probe measured the direction.
    sun_direction : (3,) float, towards the sun (the solar model's; below the horizon
        at night, when the glow terms fit what is left of it).

    Returns
    -------
    PerezSky

    Raises
    ------
    InputError
        Fewer than 16 measured sky pixels with positive radiance, or bad shapes.
    """
    latlong = check_array("latlong", latlong, ndim=3, last=3, finite=True)
    measured = check_array("measured", measured, ndim=2)
    if measured.shape != latlong.shape[:2] or measured.dtype != bool:
        raise InputError(f"measured: expected a bool mask of shape {latlong.shape[:2]}, got "
                         f"{measured.dtype} {measured.shape}")
    sun = check_array("sun_direction", sun_direction, ndim=1, last=3, finite=True).astype(np.float64)
    sun = sun / np.linalg.norm(sun)
    dirs = directions(latlong.shape[0])
    use = (measured & (dirs[..., 1] > 0) & (latlong.min(axis=-1) > 0)
           & (dirs @ sun < math.cos(math.radians(_SUN_EXCLUSION_DEG))))
    if use.sum() < _MIN_PIXELS:
        raise InputError(f"latlong: only {int(use.sum())} measured sky pixels above the horizon; "
                         f"a sky model needs {_MIN_PIXELS}")
    d = dirs[use]
    logs = np.log(latlong[use].astype(np.float64))                       # (n, 3)

    def residual(p: np.ndarray) -> np.ndarray:
        shape = _log_shape(p[:5], d, sun)
        return (logs - p[5:][None, :] - shape[:, None]).ravel()

    start_shape = np.clip(_START, _LOWER, _UPPER)
    start = np.concatenate([start_shape, (logs - _log_shape(start_shape, d, sun)[:, None]).mean(axis=0)])
    bounds = (np.concatenate([_LOWER, np.full(3, -np.inf)]), np.concatenate([_UPPER, np.full(3, np.inf)]))
    fit = least_squares(residual, start, bounds=bounds, loss="soft_l1", f_scale=_LOG_SCALE)
    return PerezSky(fit.x[:5].copy(), fit.x[5:].copy(), sun, float(np.sqrt(np.mean(fit.fun ** 2))))
