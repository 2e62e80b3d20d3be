"""The sun's glints on the sphere as a calibration of its circle (issue 19 item 1).

On a high-reflectance sphere the rim is nearly invisible against the sky behind it:
the steepest edge sits inside the true outline and the rim's radius comes out too
small. The sun's reflection is different: in a sunny frame it is a compact, very
bright spot whose world direction is known from the site and the time
(:func:`stages.solar.sun_vectors`, refraction included). Where our mirror geometry
(:func:`stages.unwrap_geometry.direction_to_sphere_pixel`) puts that direction
depends on the circle, so many glints at different sun positions pin the circle.

1. **Glints** (:func:`find_glint`): the brightest pixel inside the rim's circle, when
   it is at least ``glint_contrast`` times the sphere's median luminance and
   compact (the border of a window around it, 7 x 7 pixels plus 1% of the radius,
   below a tenth of its peak); its position is the background-free luminance centroid
   of that window, sub-pixel.
2. **Fit** (:func:`fit_glints`): centre, radius and the probe clock's offset from UTC
   by robust least squares (``scipy.optimize.least_squares``, soft-L1 loss, the
   transition at ``2 * glint_sigma_px``), the residuals being glint minus predicted
   position in pixels, plus the rim's centre as a prior of standard deviation
   ``rim_prior_px`` (the rim fixes the centre well, its radius badly, so it enters
   the centre only). The probe's heading and tilt stay as configured: from glints
   alone they are nearly degenerate with the centre.
3. **When it is trusted**: at least ``min_glints`` glints whose sun directions span
   ``min_glint_spread_deg`` (the largest angle between two of them: a few hours of
   sun, not one sunny spell, whose glints lie on a short arc that leaves radius and
   clock offset tied to the centre), at least ``min_glints`` of them within
   ``glint_outlier_px`` of the fit, the fitted centre within
   ``max_rim_disagreement_px`` of the rim's (a cross-check of the time zone, the
   site and the orientation), and the fit's standard errors of centre and radius
   (from its Jacobian and the glints' scatter) within ``max_glint_sigma_px``: blurred
   or noisy glints that cannot beat the rim do not replace it. Otherwise the rim's
   circle stands and the reason says which condition failed.

Pixel coordinates follow :mod:`stages.unwrap_geometry` (OpenCV: pixel centres at integers);
times are POSIX seconds of the probe camera's clock. The agreements (bearings, the apparent
sun, the clock offset, when the glints are trusted) are in docs/CONVENTIONS.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from stages.colour import luminance
from stages.errors import InputError, check_array
from stages.solar import bearing_to_longitude, sun_vectors
from stages.unwrap_geometry import ProbeGeometry, direction_to_sphere_pixel, trace_probe_pixels

_WINDOW = 3            # half-width of the centroid window, pixels (7 x 7), plus ...
_WINDOW_PER_RADIUS = 0.005  # ... this share of the radius: the sun's disc spans ~0.005 r at the
                            # sphere's centre (more towards the rim), 5 px on a 1000 px sphere
_COMPACT = 0.1         # the window's border must stay below this share of the peak
_INSIDE = 0.98         # glints are looked for within this share of the rim radius
_MAX_CLOCK_MIN = 180.0  # the probe clock's offset is searched within +-3 hours
#: Parameters of the fit, in the order of the vectors it works on.
FIT_PARAMETERS = ("centre_x", "centre_y", "radius", "clock_offset_s")


@dataclass(frozen=True)
class SunSite:
    """Where the site is and how the world frame is turned (the config's ``site``).

    Attributes
    ----------
    latitude_deg, longitude_deg : float, degrees (north, east positive).
    north_heading_deg : float, compass bearing of world +z, degrees.
    """

    latitude_deg: float
    longitude_deg: float
    north_heading_deg: float = 0.0


@dataclass(frozen=True)
class Glint:
    """The sun's reflection found in one probe frame.

    Attributes
    ----------
    frame : str, the frame's name (capture key or file).
    time_s : float, POSIX seconds of the probe camera's clock.
    x, y : float, sub-pixel position (OpenCV convention).
    contrast : float, peak luminance over the sphere's median luminance.
    """

    frame: str
    time_s: float
    x: float
    y: float
    contrast: float


@dataclass(frozen=True)
class GlintFit:
    """The circle the glints give, and whether it is trusted (module docstring, step 3).

    Attributes
    ----------
    centre_x, centre_y, radius : float, pixels: the fitted circle (also when it is not
        ``used``, for the record), the rim's when no fit was made.
    clock_offset_s : float, probe clock minus UTC, seconds (0 when not fitted).
    sigma : dict of str -> float, standard errors of :data:`FIT_PARAMETERS` (pixels,
        seconds; empty when not fitted).
    glints : tuple of Glint, every glint found.
    residuals_px : tuple of float, distance of each glint from its predicted place
        (NaN where the sun's direction is not seen by the probe).
    inliers : tuple of bool, residual within ``glint_outlier_px``.
    spread_deg : float, largest angle between the sun directions of two glints.
    used : bool, the circle comes from the glints.
    reason : str, why (or why not).
    """

    centre_x: float
    centre_y: float
    radius: float
    clock_offset_s: float
    sigma: dict
    glints: tuple
    residuals_px: tuple
    inliers: tuple
    spread_deg: float
    used: bool
    reason: str

    @property
    def circle(self) -> tuple[float, float, float]:
        return self.centre_x, self.centre_y, self.radius

    def to_json(self) -> dict:
        """Plain JSON data (the catalog keeps it with the calibration); :meth:`from_json` reads it."""
        out = dataclasses.asdict(self)
        out["glints"] = [dataclasses.asdict(g) for g in self.glints]
        out["residuals_px"] = [None if math.isnan(v) else v for v in self.residuals_px]
        out["inliers"] = list(self.inliers)
        return out

    @classmethod
    def from_json(cls, data: dict) -> GlintFit:
        return cls(**{**data, "glints": tuple(Glint(**g) for g in data["glints"]),
                      "residuals_px": tuple(math.nan if v is None else v for v in data["residuals_px"]),
                      "inliers": tuple(data["inliers"])})


# ----------------------------------------------------------------------------- glints

def find_glint(image: np.ndarray, circle: tuple[float, float, float], *, min_contrast: float,
               name: str = "image") -> tuple[float, float, float] | None:
    """The sun's glint in one probe frame, or None when there is no compact bright spot.

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance (NaN/inf read as 0).
    circle : (cx, cy, r) pixels, the sphere's circle (the rim's is close enough).
    min_contrast : float, least peak luminance over the sphere's median luminance.
    name : str, the frame's name for error messages.

    Returns
    -------
    (x, y, contrast) : sub-pixel position (OpenCV convention) and peak contrast, or None.
    """
    image = check_array(name, image, ndim=3, last=3)
    h, w = image.shape[:2]
    cx, cy, r = circle
    half = _WINDOW + math.ceil(_WINDOW_PER_RADIUS * r)
    # the circle's bounding box and a window's margin only (float32: a large image stays cheap)
    x0, x1 = max(int(math.floor(cx - r)) - half, 0), min(int(math.ceil(cx + r)) + half + 1, w)
    y0, y1 = max(int(math.floor(cy - r)) - half, 0), min(int(math.ceil(cy + r)) + half + 1, h)
    if x0 >= x1 or y0 >= y1:
        raise InputError(f"{name}: the circle ({cx:.1f}, {cy:.1f}) r {r:.1f} px lies outside the "
                         f"{w}x{h} image")
    crop = np.nan_to_num(image[y0:y1, x0:x1].astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    lum = np.maximum(luminance(crop, np.float32), 0.0)
    yy, xx = np.ogrid[y0:y1, x0:x1]
    inside = (xx - np.float32(cx)) ** 2 + (yy - np.float32(cy)) ** 2 <= np.float32((_INSIDE * r) ** 2)
    if not inside.any():
        raise InputError(f"{name}: the circle ({cx:.1f}, {cy:.1f}) r {r:.1f} px lies outside the "
                         f"{w}x{h} image")
    median = float(np.median(lum[inside]))
    k = int(np.argmax(np.where(inside, lum, -1.0)))
    py, px = divmod(k, x1 - x0)
    peak = float(lum[py, px])
    if not (peak > 0 and peak >= min_contrast * median):
        return None
    wy0, wy1 = max(py - half, 0), min(py + half + 1, lum.shape[0])
    wx0, wx1 = max(px - half, 0), min(px + half + 1, lum.shape[1])
    window = lum[wy0:wy1, wx0:wx1].astype(np.float64)
    border = np.concatenate([window[0], window[-1], window[:, 0], window[:, -1]])
    background = float(np.median(border))
    if border.max() - background > _COMPACT * (peak - background) or window.shape != (2 * half + 1,) * 2:
        return None  # a bright patch (sun behind thin cloud) or at the image edge: no point
    weights = np.maximum(window - background, 0.0)
    total = weights.sum()
    gy, gx = np.mgrid[y0 + wy0:y0 + wy1, x0 + wx0:x0 + wx1]
    contrast = peak / median if median > 0 else math.inf
    return float((weights * gx).sum() / total), float((weights * gy).sum() / total), contrast


def find_glints(frames: Sequence[np.ndarray], names: Sequence[str], times_s: Sequence[float],
                circle: tuple[float, float, float], *, min_contrast: float) -> list[Glint]:
    """:func:`find_glint` over frames: the glints of the sunny ones.

    Parameters
    ----------
    frames : sequence of (H, W, 3) float arrays, linear radiance.
    names : sequence of str, one per frame.
    times_s : sequence of float, POSIX seconds of the probe clock, one per frame.
    circle : (cx, cy, r) pixels.
    min_contrast : float, see :func:`find_glint`.

    Returns
    -------
    list of Glint, in frame order.
    """
    if not len(frames) == len(names) == len(times_s):
        raise InputError(f"frames/names/times_s: expected one each per frame, got {len(frames)}, "
                         f"{len(names)}, {len(times_s)}")
    out = []
    for image, name, t in zip(frames, names, times_s):
        found = find_glint(image, circle, min_contrast=min_contrast, name=name)
        if found is not None:
            out.append(Glint(frame=name, time_s=float(t), x=found[0], y=found[1], contrast=found[2]))
    return out


# ----------------------------------------------------------------------------- prediction

def predict_glints(times_s: np.ndarray, geometry: ProbeGeometry, image_shape: tuple[int, int],
                   site: SunSite) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the apparent sun's glint lies in the probe image at ``times_s`` (UTC seconds).

    Returns
    -------
    x, y : (N,) float64 pixels; valid : (N,) bool, the sun is up and seen by the probe
    (not in the blind spot nor beyond the grazing cutoff).
    """
    d = sun_vectors(np.asarray(times_s, dtype=np.float64), site.latitude_deg, site.longitude_deg,
                    site.north_heading_deg)
    x, y, valid = direction_to_sphere_pixel(d, geometry, image_shape)
    return x, y, valid & (d[:, 1] > 0)


def sun_spread_deg(times_s: np.ndarray, site: SunSite) -> float:
    """Largest angle between the sun's directions at ``times_s``, degrees (0 for fewer than 2)."""
    if len(times_s) < 2:
        return 0.0
    d = sun_vectors(np.asarray(times_s, dtype=np.float64), site.latitude_deg, site.longitude_deg)
    return float(np.rad2deg(np.arccos(np.clip((d @ d.T).min(), -1.0, 1.0))))


def glint_offset_px(image: np.ndarray, time_s: float, geometry: ProbeGeometry, site: SunSite, *,
                    clock_offset_s: float, min_contrast: float, name: str = "image") -> float:
    """Distance of one frame's glint from where the site calibration predicts it, pixels.

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance.
    time_s : float, POSIX seconds of the probe clock.
    geometry : ProbeGeometry with the site's circle.
    site : SunSite.
    clock_offset_s : float, probe clock minus UTC (:attr:`GlintFit.clock_offset_s`; 0 if unknown).
    min_contrast : float, see :func:`find_glint`.

    Returns
    -------
    float, NaN when there is no glint (the sun is not out) or the probe cannot see the sun.
    """
    circle = (geometry.centre_x, geometry.centre_y, geometry.radius)
    found = find_glint(image, circle, min_contrast=min_contrast, name=name)
    if found is None:
        return math.nan
    x, y, valid = predict_glints(np.array([time_s - clock_offset_s]), geometry, image.shape[:2], site)
    return float(math.hypot(found[0] - x[0], found[1] - y[0])) if valid[0] else math.nan


def glints_at(glints: Sequence[Glint], geometry: ProbeGeometry, image_shape: tuple[int, int],
              site: SunSite, params, reason: str) -> GlintFit:
    """The glints against a given circle (``geometry``'s, e.g. one pinned in the config),
    without a fit: their residuals and inliers, ``used`` False, ``reason`` as given."""
    times = np.array([g.time_s for g in glints], np.float64)
    x, y, valid = predict_glints(times, geometry, image_shape, site)
    obs = np.array([[g.x, g.y] for g in glints], np.float64).reshape(-1, 2)
    dist = np.where(valid, np.hypot(x - obs[:, 0], y - obs[:, 1]), np.nan)
    return GlintFit(geometry.centre_x, geometry.centre_y, geometry.radius, clock_offset_s=0.0, sigma={},
                    glints=tuple(glints), residuals_px=tuple(dist.tolist()),
                    inliers=tuple((np.nan_to_num(dist, nan=np.inf) <= params.glint_outlier_px).tolist()),
                    spread_deg=sun_spread_deg(times, site), used=False, reason=reason)


# ----------------------------------------------------------------------------- fit

def fit_glints(glints: Sequence[Glint], rim_circle: tuple[float, float, float],
               geometry: ProbeGeometry, image_shape: tuple[int, int], site: SunSite, params
               ) -> GlintFit:
    """Circle and clock offset from the glints, with the rim's centre as a prior (module docstring).

    Parameters
    ----------
    glints : sequence of Glint.
    rim_circle : (cx, cy, r) pixels, the rim's circle (prior on the centre, start, fallback).
    geometry : ProbeGeometry, the probe camera (its circle is replaced).
    image_shape : (H, W) of the probe images.
    site : SunSite.
    params : :class:`stages.unwrap_detect.DetectParams` (its ``glint`` and ``rim`` settings).

    Returns
    -------
    GlintFit; ``used`` False (the rim's circle, with the reason) when step 3's
    conditions are not met.
    """
    times = np.array([g.time_s for g in glints], dtype=np.float64)
    obs = np.array([[g.x, g.y] for g in glints], dtype=np.float64).reshape(-1, 2)
    spread = sun_spread_deg(times, site)
    rim = tuple(map(float, rim_circle))

    def fallback(reason: str, circle=rim, dt=0.0, sigma=None, residuals=None, inliers=None) -> GlintFit:
        n = len(glints)
        return GlintFit(*circle, clock_offset_s=dt, sigma=sigma or {}, glints=tuple(glints),
                        residuals_px=tuple(residuals if residuals is not None else [math.nan] * n),
                        inliers=tuple(inliers if inliers is not None else [False] * n),
                        spread_deg=spread, used=False, reason=reason)

    need = (f"{params.min_glints} glints over {params.min_glint_spread_deg:g} deg of sun "
            "(a few hours of sunny frames)")
    if len(glints) < params.min_glints or spread < params.min_glint_spread_deg:
        return fallback(f"{len(glints)} glint(s) over {spread:.1f} deg of sun; needs {need}")

    def predicted(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        geo = dataclasses.replace(geometry, centre_x=p[0], centre_y=p[1], radius=p[2])
        x, y, valid = predict_glints(times - 60.0 * p[3], geo, image_shape, site)
        return np.stack([x, y], axis=1), valid

    _, seen = predicted(np.array([*rim, 0.0]))
    if seen.sum() < params.min_glints:
        return fallback(f"only {int(seen.sum())} of {len(glints)} glints have a sun the probe can see at "
                        f"their time (site, time zone or orientation wrong?); needs {need}")
    sigma_g, sigma_r = params.glint_sigma_px, params.rim_prior_px

    def residuals(p: np.ndarray) -> np.ndarray:
        xy, _ = predicted(p)
        glint = ((xy[seen] - obs[seen]) / sigma_g).ravel()
        return np.concatenate([glint, (p[:2] - np.array(rim[:2])) / sigma_r])

    # the clock offset in minutes (all four unknowns of order 1); bounds keep the circle
    # plausible while the solver explores: centre within a tenth of the radius, radius +-10%
    r0 = rim[2]
    lower = [rim[0] - 0.1 * r0, rim[1] - 0.1 * r0, 0.9 * r0, -_MAX_CLOCK_MIN]
    upper = [rim[0] + 0.1 * r0, rim[1] + 0.1 * r0, 1.1 * r0, _MAX_CLOCK_MIN]
    sol = least_squares(residuals, np.array([*rim, 0.0]), bounds=(lower, upper), loss="soft_l1",
                        f_scale=2.0, method="trf")
    xy, valid = predicted(sol.x)
    dist = np.where(valid, np.hypot(*(xy - obs).T), np.nan)
    inliers = np.nan_to_num(dist, nan=np.inf) <= params.glint_outlier_px
    sigma = _standard_errors(sol.jac, np.hypot(*(xy - obs)[seen].T), sigma_g)
    circle, dt = tuple(float(v) for v in sol.x[:3]), 60.0 * float(sol.x[3])
    args = dict(circle=circle, dt=dt, sigma=sigma, residuals=dist.tolist(), inliers=inliers.tolist())
    if inliers.sum() < params.min_glints:
        return fallback(f"only {int(inliers.sum())} of {len(glints)} glints within "
                        f"{params.glint_outlier_px:g} px of the fit (site, time zone or orientation "
                        f"wrong?); needs {need}", **args)
    off = math.hypot(circle[0] - rim[0], circle[1] - rim[1])
    if off > params.max_rim_disagreement_px:
        return fallback(f"the glints' centre is {off:.2f} px from the rim's > max_rim_disagreement_px "
                        f"{params.max_rim_disagreement_px:g} (site, time zone or orientation wrong?)", **args)
    worst = max(sigma[k] for k in FIT_PARAMETERS[:3])
    if not worst <= params.max_glint_sigma_px:
        return fallback(f"the glints fix centre and radius only to {worst:.2f} px (standard error) > "
                        f"max_glint_sigma_px {params.max_glint_sigma_px:g}", **args)
    rms = float(np.sqrt(np.mean(dist[inliers] ** 2)))
    return GlintFit(*circle, clock_offset_s=dt, sigma=sigma, glints=tuple(glints),
                    residuals_px=tuple(dist.tolist()), inliers=tuple(inliers.tolist()), spread_deg=spread,
                    used=True, reason=(f"{int(inliers.sum())} of {len(glints)} glints over {spread:.0f} deg "
                                       f"of sun, {rms:.2f} px RMS; centre {off:.2f} px from the rim's"))


def _standard_errors(jac: np.ndarray, residual_px: np.ndarray, sigma_px: float) -> dict[str, float]:
    """Standard errors of :data:`FIT_PARAMETERS` from the (loss-weighted) Jacobian of the
    scaled residuals (clock in minutes), the glints' scatter per axis measured robustly
    (median distance ``residual_px``, 1.18 sigma for a 2-D Gaussian)."""
    scatter = float(np.median(residual_px)) / 1.1774 / sigma_px
    try:
        cov = np.linalg.inv(jac.T @ jac) * scatter ** 2
    except np.linalg.LinAlgError:
        return {k: math.inf for k in FIT_PARAMETERS}
    std = np.sqrt(np.maximum(np.diag(cov), 0.0)) * [1, 1, 1, 60.0]
    return {k: float(v) for k, v in zip(FIT_PARAMETERS, std)}


# ----------------------------------------------------------------------------- calibration

def glint_scores(fit: GlintFit, params) -> tuple[dict[str, float], dict[str, str]]:
    """Scores in [0, 1] of a used glint fit, and each one's measure in words.

    ``inliers``: share of glints within ``glint_outlier_px`` (1 at 80%, 0 at 50%);
    ``residual``: their RMS distance from the fit (1 at 2, 0 at 5 ``glint_sigma_px``);
    ``precision``: the largest standard error of centre and radius (1 at half
    ``max_glint_sigma_px``, 0 at twice it).
    """
    from stages.unwrap_detect import score

    inl = np.array(fit.inliers, bool)
    dist = np.array(fit.residuals_px, np.float64)[inl]
    rms = float(np.sqrt(np.mean(dist ** 2))) if dist.size else math.inf
    worst = max(fit.sigma.get(k, math.inf) for k in FIT_PARAMETERS[:3])
    scores = {"inliers": score(inl.mean() if inl.size else 0.0, 0.8, 0.5),
              "residual": score(rms, 2 * params.glint_sigma_px, 5 * params.glint_sigma_px),
              "precision": score(worst, 0.5 * params.max_glint_sigma_px, 2 * params.max_glint_sigma_px)}
    measures = {"inliers": f"{int(inl.sum())} of {inl.size} glints on the fit",
                "residual": f"glints {rms:.2f} px RMS off their predicted places",
                "precision": f"centre and radius to {worst:.2f} px (standard error)"}
    return scores, measures


def calibrate_with_glints(rim, frames: Sequence[np.ndarray], names: Sequence[str],
                          times_s: Sequence[float], geometry: ProbeGeometry, site: SunSite, params):
    """The site's circle from the sun's glints where they suffice, else the rim's (module docstring).

    Parameters
    ----------
    rim : :class:`stages.unwrap_detect.SphereCalibration` from the rim
        (:func:`stages.unwrap_detect.calibrate_sphere`).
    frames, names, times_s : the probe frames ((H, W, 3) float, linear radiance), their
        names and their POSIX times on the probe clock.
    geometry : ProbeGeometry, the probe camera (heading, tilt, lens; its circle is replaced).
    site : SunSite.
    params : :class:`stages.unwrap_detect.DetectParams`.

    Returns
    -------
    SphereCalibration: ``method`` "glints" (confidence and scores from :func:`glint_scores`,
    the rim's confidence in the reason) or "rim" (the rim's circle and confidence, the
    reason saying why the glints were not used); ``glint_fit`` and ``rim_circle`` set.
    """
    glints = find_glints(frames, names, times_s, rim.circle, min_contrast=params.glint_contrast)
    fit = fit_glints(glints, rim.circle, geometry, tuple(rim.image_shape), site, params)
    if not fit.used:
        return dataclasses.replace(
            rim, reason=(f"circle from the rim, confidence {rim.confidence:.2f} ({rim.reason}); glints not "
                         f"used: {fit.reason}"), method="rim", glint_fit=fit, rim_circle=rim.circle)
    scores, measures = glint_scores(fit, params)
    weakest = min(scores, key=scores.get)
    return dataclasses.replace(
        rim, centre_x=fit.centre_x, centre_y=fit.centre_y, radius=fit.radius,
        confidence=float(scores[weakest]), scores=scores, method="glints", glint_fit=fit,
        rim_circle=rim.circle,
        reason=(f"circle from the sun's glints: {fit.reason}; weakest {weakest}: {measures[weakest]}; "
                f"rim confidence {rim.confidence:.2f}"))



# ----------------------------------------------------------------------------- orientation

@dataclass(frozen=True)
class OrientationCheck:
    """The probe's orientation against the sun (:func:`check_orientation`).

    Attributes
    ----------
    n_glints : int, glints on the sphere that entered the check.
    median_angle_deg : float, median angle between the direction each glint shows and
        the apparent sun at its time, degrees (NaN without glints).
    bearing_offset_deg : float, median compass bearing of the shown directions minus the
        sun's, degrees clockwise (a probe camera turned clockwise by ``b`` from the
        configured bearing shows the sun ``-b`` away).
    confirmed : bool, ``median_angle_deg`` within the allowed error.
    text : str, the finding in words.
    """

    n_glints: int
    median_angle_deg: float
    bearing_offset_deg: float
    confirmed: bool
    text: str


def check_orientation(glints: Sequence[Glint], geometry: ProbeGeometry, image_shape: tuple[int, int],
                      site: SunSite, *, clock_offset_s: float, max_angle_deg: float) -> OrientationCheck:
    """Does the configured orientation put the glints where the sun is? (issue 20 item 4)

    Each glint's pixel is traced forward (camera ray -> sphere -> reflection,
    :func:`stages.unwrap_geometry.trace_probe_pixels`) with ``geometry`` (the site's circle,
    the configured heading and tilt) into a world direction and compared with the
    apparent sun (:func:`stages.solar.sun_vectors`) at its time less ``clock_offset_s``.

    Returns
    -------
    OrientationCheck; not confirmed (with the reason) without glints.
    """
    xs = np.array([g.x for g in glints], np.float64)
    ys = np.array([g.y for g in glints], np.float64)
    shown, on, _, _ = trace_probe_pixels(xs, ys, geometry, image_shape)
    if not on.any():
        return OrientationCheck(0, math.nan, math.nan, False,
                                "orientation not checked from the data: no glint of the sun on the sphere")
    times = np.array([g.time_s for g in glints], np.float64)[on] - clock_offset_s
    sun = sun_vectors(times, site.latitude_deg, site.longitude_deg, site.north_heading_deg)
    shown = shown[on]
    angle = float(np.median(np.rad2deg(np.arccos(np.clip(np.sum(shown * sun, axis=1), -1, 1)))))

    def bearing(d: np.ndarray) -> np.ndarray:
        return bearing_to_longitude(np.rad2deg(np.arctan2(d[:, 0], d[:, 2])), site.north_heading_deg)

    offset = float(np.median(np.mod(bearing(shown) - bearing(sun) + 180.0, 360.0) - 180.0))
    probe_bearing = float(bearing_to_longitude(geometry.heading_deg, site.north_heading_deg))
    found = f"the sun's glints lie {angle:.2f} deg (median of {int(on.sum())}) from the solar position"
    if angle <= max_angle_deg:
        return OrientationCheck(int(on.sum()), angle, offset, True,
                                f"orientation confirmed: {found} (<= {max_angle_deg:g} deg)")
    return OrientationCheck(int(on.sum()), angle, offset, False, (
        f"orientation doubtful: {found} > {max_angle_deg:g} deg; the shown sun is {offset:+.1f} deg of "
        f"compass bearing off, as if the probe camera looked towards {(probe_bearing - offset) % 360:.1f} "
        f"deg (configured: {probe_bearing % 360:.1f} deg). Check probe.view_bearing_deg (or heading_deg), "
        "site.north_heading_deg and the sky camera's time zone"))
