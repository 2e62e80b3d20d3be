"""Sky-frame measures and classification: ok / sun_only / too_dark / broken (issue 3, item 4).

The paper (§6-§7) discarded "all of the sky images where only the sun was visible":
a clear sky is a near point source and gives the fit nothing to learn from. For each
lat-long sky map :func:`sky_measures` computes what the decision needs, and
:func:`classify_sky` applies thresholds and says which measured value crossed which
threshold, so a user can see why a frame was dropped and tune the config.

Measures (radiance weighted by solid angle, :func:`stages.latlong.solid_angles`; the
luminance is Rec. 709 Y of the linear RGB; non-finite and invalid pixels are left out):

- ``total_energy``: integral of luminance over the sphere (sr x radiance).
- ``irradiance_up``: cosine-weighted integral over the upper hemisphere (what lights
  a horizontal surface; a good brightness signal for clock pairing).
- ``upper_energy``: integral of luminance over the upper hemisphere (the sky that lights
  the scene).
- ``sun_fraction``: share of ``upper_energy`` within ``cone_deg`` (at least 1.5 pixels)
  of the brightest pixel: how much of the sky's light the sun carries. ``sun_only``
  needs the majority (``max_sun_fraction`` 0.5), the same on every site: a low sun
  that carries a third of the light leaves two thirds for the fit to learn from.
- ``brightest_elevation_deg``: elevation of the brightest spot (the energy centroid
  of that cone).
- ``sun_angle_deg``: angle between the brightest spot and the predicted sun (NaN
  without a prediction), a cross-check of timestamp and probe orientation.
- ``cloud_fraction``: share of the sky (above ``structure_min_elevation_deg``, more
  than ``structure_exclusion_deg`` plus half a window from the brightest spot and the
  predicted sun) whose
  local detail of log luminance (RMS, over a window ``structure_window_deg`` wide and
  at least 3 pixels, of log luminance minus its local mean, sky pixels only) exceeds
  ``structure_contrast``: clear sky is a smooth gradient, which the local mean
  follows, cloud edges are not. Overcast skies are uniform but then
  ``sun_fraction`` is small.
- ``sun_elevation_deg``: elevation of the predicted sun (NaN without a prediction).
- ``sun_hidden``: 1 if the predicted sun is above the horizon and its pixel is
  invalid (the probe's blind spot or the camera's reflection, filled from
  neighbours: the map then lacks the sun's energy while the city saw it), else 0;
  NaN without a prediction.
- ``saturated_fraction``: solid-angle share of valid pixels flagged saturated.
- ``nonfinite_count``: valid pixels with a NaN/inf channel.
- ``valid_fraction``: solid-angle share of the sphere that is valid.

``too_dark`` is relative to the site, not a number in camera units: a frame is too
dark when its ``total_energy`` is below ``min_energy_fraction`` of the site's
reference energy (:func:`site_reference_energy`: the median energy of the site's lit
frames), so the same thresholds hold for any camera, exposure and unit. Where the sun's place
is known, a frame past civil twilight (the predicted apparent sun below
``twilight_sun_elevation_deg``, :data:`CIVIL_TWILIGHT_DEG`) is ``too_dark`` as well while its energy is below
``twilight_energy_fraction`` (2%) of the reference: just past twilight a sky still holds
0.3-0.6% of the lit median (more under cloud and in summer: rendered probe frames,
:mod:`pipeline.probe_scene`, and the demo site), on either side of the 0.3% cut, so the
energy alone cannot tell civil twilight on every site; the 2% ceiling keeps a wrong clock or
site from darkening a lit frame. A frame
whose probe rim moved from the site calibration by more than ``max_rim_shift_px``
(``rim_shift_px``, measured by the unwrap) is ``broken`` only when the shift is
confirmed (:func:`shift_confirmation`): the circle moved without resizing (a rim
read off cloud edges near an invisible rim changes its radius as much as its
centre), the shift persists (a neighbouring frame in time moved the same way), and
the sun's glint, when the sun is out, is off its predicted place too. An unconfirmed
shift leaves the frame's label to the other rules; its reason says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages import latlong
from stages.colour import luminance
from stages.errors import InputError, check_array
from stages.solar import refraction_deg

LABELS = ("ok", "sun_only", "too_dark", "broken")
#: Civil twilight (the sun's centre 6 degrees below the horizon) as the predicted sun's
#: elevation: the predictions are of the apparent sun (:func:`stages.solar.sun_vectors`),
#: which below the horizon is lifted by a constant :func:`stages.solar.refraction_deg` (-5.35).
CIVIL_TWILIGHT_DEG = -6.0 + float(refraction_deg(-6.0))


@dataclass(frozen=True)
class ClassifyThresholds:
    """Settings of :func:`sky_measures` and thresholds of :func:`classify_sky` (the
    config's ``classify`` section).

    Attributes
    ----------
    check_sun : bool
        Compare the brightest spot with the predicted solar position.
    cone_deg : float
        Half-angle of the sun cone, degrees (at least 1.5 map pixels are used).
    structure_window_deg, structure_contrast, structure_min_elevation_deg, structure_exclusion_deg
        The cloud-structure measure: window width (degrees), threshold on the local
        detail of natural-log luminance, lowest elevation (degrees) and the exclusion
        around the sun (degrees).
    min_energy_fraction : float
        ``total_energy`` below this fraction of the site's reference energy
        (:func:`site_reference_energy`) is ``too_dark``.
    twilight_energy_fraction, twilight_sun_elevation_deg : float
        ... and so is ``total_energy`` below ``twilight_energy_fraction`` of it with the
        predicted (apparent) sun below ``twilight_sun_elevation_deg`` (degrees; default
        :data:`CIVIL_TWILIGHT_DEG`).
    lit_fraction : float
        Frames with more than this fraction of the site's 95th-percentile energy count
        as lit for the reference energy (their median).
    max_sun_fraction : float
        ``sun_fraction`` at or above this ...
    min_cloud_fraction : float
        ... together with ``cloud_fraction`` below this is ``sun_only``.
    max_sun_angle_deg : float
        With ``check_sun``, a dominant point source (``sun_fraction >= max_sun_fraction``)
        further than this from the predicted sun is ``broken`` (wrong time or orientation).
    max_nonfinite : int
        More non-finite valid pixels than this is ``broken``.
    max_rim_shift_px : float
        A probe rim further than this from the site calibration (pixels) is ``broken``
        when the shift is confirmed (:func:`shift_confirmation`).
    max_rim_resize_ratio : float
        A shift is a move only when the rim's radius changed by at most this share of it.
    max_saturated_fraction : float
        More saturated sky (solid-angle share) than this is ``broken`` (the sun
        alone is ~5e-6 of the sphere, but blurred over a few map pixels of a coarse map).
    min_valid_fraction : float
        Less valid sphere than this is ``broken``.
    reject_hidden_sun : bool
        With ``check_sun``, a frame whose predicted sun is hidden (``sun_hidden``) is
        ``broken``: its filled map misses the light that lit the city. Turn off only
        for overcast-only sites.
    """

    check_sun: bool = True
    cone_deg: float = 3.0
    structure_window_deg: float = 8.0
    structure_contrast: float = 0.08
    structure_min_elevation_deg: float = 5.0
    structure_exclusion_deg: float = 12.0
    min_energy_fraction: float = 0.003
    twilight_energy_fraction: float = 0.02
    twilight_sun_elevation_deg: float = CIVIL_TWILIGHT_DEG
    lit_fraction: float = 0.05
    max_sun_fraction: float = 0.5
    min_cloud_fraction: float = 0.015
    max_sun_angle_deg: float = 10.0
    max_nonfinite: int = 0
    max_rim_shift_px: float = 1.5
    max_rim_resize_ratio: float = 0.3
    max_saturated_fraction: float = 0.01
    min_valid_fraction: float = 0.5
    reject_hidden_sun: bool = True

    def __post_init__(self) -> None:
        for name in ("max_sun_fraction", "min_cloud_fraction", "max_saturated_fraction",
                     "min_valid_fraction", "min_energy_fraction", "lit_fraction", "max_rim_resize_ratio",
                     "twilight_energy_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"{name}: expected a fraction in [0, 1], got {value}")
        for name in ("cone_deg", "structure_window_deg", "structure_exclusion_deg", "max_sun_angle_deg"):
            value = getattr(self, name)
            if not 0.0 < value <= 180.0:
                raise InputError(f"{name}: expected an angle in (0, 180] degrees, got {value}")
        if not -90.0 <= self.twilight_sun_elevation_deg <= 0.0:
            raise InputError(f"twilight_sun_elevation_deg: expected [-90, 0], got {self.twilight_sun_elevation_deg}")
        if not -90.0 <= self.structure_min_elevation_deg < 90.0:
            raise InputError(f"structure_min_elevation_deg: expected [-90, 90), "
                             f"got {self.structure_min_elevation_deg}")
        if not (self.max_rim_shift_px > 0 and np.isfinite(self.max_rim_shift_px)):
            raise InputError(f"max_rim_shift_px: expected a finite number > 0, got {self.max_rim_shift_px}")
        if self.max_nonfinite < 0 or self.structure_contrast <= 0:
            raise InputError(
                f"max_nonfinite/structure_contrast: expected >= 0 and > 0, got "
                f"{self.max_nonfinite}, {self.structure_contrast}")


def _local_mean(values: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """Mean of ``values`` over mask pixels in a size x size window (longitude wraps; 0 if none)."""
    m = mask.astype(np.float64)
    pad = size // 2

    def box(a: np.ndarray) -> np.ndarray:
        wrapped = np.pad(a, ((0, 0), (pad, pad)), mode="wrap")
        return ndimage.uniform_filter(wrapped, size=size, mode="nearest")[:, pad:wrapped.shape[1] - pad]

    n = box(m)
    s = box(np.where(mask, values, 0.0) * m)
    return np.divide(s, n, out=np.zeros_like(s), where=n > 0.5 / (size * size))


def _detail(values: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """Local RMS of ``values`` minus their local mean: ~0 on smooth gradients, large on edges."""
    residual = np.where(mask, values - _local_mean(values, mask, size), 0.0)
    # a running box sum of exact zeros can round to -1e-17: no square root of that
    return np.sqrt(np.maximum(_local_mean(residual * residual, mask, size), 0.0))


def sky_measures(latlong_map: np.ndarray, valid: np.ndarray | None = None, *,
                 saturated: np.ndarray | None = None, sun_direction: np.ndarray | None = None,
                 params: ClassifyThresholds | None = None) -> dict[str, float]:
    """Measure a lat-long sky map for classification (see the module docstring).

    Parameters
    ----------
    latlong_map : (h, 2h, 3) float, linear radiance.
    valid : (h, 2h) bool, optional; True = measured (default: all).
    saturated : (h, 2h) bool, optional; True = clipped in every exposure.
    sun_direction : (3,) float, optional; predicted world direction of the sun
        (:func:`stages.solar.sun_direction`).
    params : ClassifyThresholds, optional; its cone and structure settings are used
        (defaults if None).

    Returns
    -------
    dict of str -> float (keys in the module docstring).
    """
    p = params or ClassifyThresholds()
    sky = check_array("latlong_map", latlong_map, ndim=3, last=3)
    h, w = latlong.check_latlong_shape("latlong_map", sky.shape)
    mask = np.ones((h, w), bool) if valid is None else check_array("valid", valid, ndim=2).astype(bool)
    if mask.shape != (h, w):
        raise InputError(f"valid: expected shape {(h, w)}, got {mask.shape}")
    sat = np.zeros((h, w), bool) if saturated is None else np.asarray(saturated, dtype=bool)
    if sat.shape != (h, w):
        raise InputError(f"saturated: expected shape {(h, w)}, got {sat.shape}")

    omega = np.broadcast_to(latlong.solid_angles(h)[:, None], (h, w))
    finite = np.isfinite(sky).all(axis=-1)
    good = mask & finite
    clean = np.nan_to_num(sky.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    lum = np.where(good, luminance(clean), 0.0)
    lum = np.maximum(lum, 0.0)
    dirs = latlong.directions(h)
    energy = lum * omega
    total = float(energy.sum())
    valid_omega = float(omega[mask].sum())

    upper = dirs[..., 1] > 0
    out = {
        "total_energy": total,
        "upper_energy": float(energy[upper].sum()),
        "irradiance_up": float((energy * np.maximum(dirs[..., 1], 0.0)).sum()),
        "nonfinite_count": float(np.count_nonzero(mask & ~finite)),
        "valid_fraction": valid_omega / (4 * np.pi),
        "saturated_fraction": float(omega[sat & mask].sum() / valid_omega) if valid_omega > 0 else 0.0,
        "sun_fraction": float("nan"), "brightest_elevation_deg": float("nan"),
        "sun_angle_deg": float("nan"), "cloud_fraction": float("nan"), "sun_hidden": float("nan"),
        "sun_elevation_deg": float("nan"),
    }
    if sun_direction is not None:
        sun = check_array("sun_direction", sun_direction, ndim=1, last=3, finite=True).astype(np.float64)
        sun = sun / np.linalg.norm(sun)
        col, row = latlong.direction_to_pixel(sun, h)
        out["sun_hidden"] = float(sun[1] > 0 and not mask[min(int(row), h - 1), int(col) % w])
        out["sun_elevation_deg"] = float(np.rad2deg(np.arcsin(np.clip(sun[1], -1, 1))))
    if not good.any() or total <= 0:
        return out
    r, c = np.unravel_index(int(np.argmax(lum)), lum.shape)
    # A sub-pixel sun spreads over up to four pixels: the cone spans at least 1.5 pixels.
    cone = np.cos(np.deg2rad(max(p.cone_deg, 1.5 * 180.0 / h)))
    in_cone = dirs @ dirs[r, c] >= cone
    if out["upper_energy"] > 0:
        out["sun_fraction"] = float(energy[in_cone & upper].sum() / out["upper_energy"])
    peak = (lum[in_cone] - lum[in_cone].min()) * omega[in_cone]  # background-free sun weights
    centroid = (peak[:, None] * dirs[in_cone]).sum(axis=0)
    norm = np.linalg.norm(centroid)
    bright = centroid / norm if norm > 0 else dirs[r, c]
    cos_b = dirs @ bright
    out["brightest_elevation_deg"] = float(np.rad2deg(np.arcsin(np.clip(bright[1], -1, 1))))
    size = max(3, 2 * int(round(p.structure_window_deg / (180.0 / h) / 2)) + 1)
    # The sun's own edge reaches half a window beyond the excluded cone.
    exclusion = np.cos(np.deg2rad(min(p.structure_exclusion_deg + (size / 2) * 180.0 / h, 180.0)))
    away = cos_b < exclusion
    if sun_direction is not None:
        out["sun_angle_deg"] = float(np.rad2deg(np.arccos(np.clip(bright @ sun, -1, 1))))
        away &= dirs @ sun < exclusion

    floor = 1e-9 * lum.max()
    logl = np.log(np.maximum(lum, floor))
    # Only sky pixels enter the windows: the horizon's edge against the ground is no cloud.
    sky_part = good & (lum > floor) & (dirs[..., 1] > np.sin(np.deg2rad(p.structure_min_elevation_deg)))
    spread = _detail(logl, sky_part, size)
    region = sky_part & away
    region_omega = float(omega[region].sum())
    if region_omega > 0:
        out["cloud_fraction"] = float(omega[region & (spread > p.structure_contrast)].sum() / region_omega)
    return out


def site_reference_energy(energies, lit_fraction: float = 0.05) -> float:
    """The site's reference energy: the median ``total_energy`` of its lit frames.

    Lit frames have more than ``lit_fraction`` of the 95th percentile of the finite,
    positive energies (the percentile, not the maximum, so a few absurd frames do
    not move it). NaN without any such energy.

    Parameters
    ----------
    energies : (N,) array of float, ``total_energy`` of the site's frames.
    lit_fraction : float in [0, 1].

    Returns
    -------
    float, same units as the energies.
    """
    e = np.asarray(energies, dtype=np.float64).ravel()
    e = e[np.isfinite(e) & (e > 0)]
    if e.size == 0:
        return float("nan")
    lit = e[e > lit_fraction * np.percentile(e, 95)]
    return float(np.median(lit)) if lit.size else float(np.median(e))


def classify_sky(measures: dict[str, float], thresholds: ClassifyThresholds, *,
                 reference_energy: float | None = None) -> tuple[str, str]:
    """Label a sky frame from its :func:`sky_measures`.

    Checks in order: broken (non-finite pixels, too little valid sphere, too much
    saturation, no energy, a confirmed move of the probe (:func:`shift_confirmation`), or, with
    ``check_sun``, a dominant point source far from the predicted sun), too_dark,
    sun_only, else ok.

    Parameters
    ----------
    measures : dict from :func:`sky_measures`, plus the probe's move where measured
        (:func:`shift_confirmation`'s keys).
    thresholds : ClassifyThresholds
    reference_energy : float, optional, the site's :func:`site_reference_energy`;
        without it ``too_dark`` is not judged.

    Returns
    -------
    (label, reason) : label in :data:`LABELS`; reason names the measured value and
    the threshold it crossed (or why the frame is ok).
    """
    m, t = measures, thresholds
    missing = [k for k in ("total_energy", "sun_fraction", "cloud_fraction", "nonfinite_count",
                           "saturated_fraction", "valid_fraction", "sun_angle_deg") if k not in m]
    if missing:
        raise InputError(f"measures: missing {missing}; pass the dict sky_measures returned")
    if m["nonfinite_count"] > t.max_nonfinite:
        return "broken", f"nonfinite_count {m['nonfinite_count']:.0f} > max_nonfinite {t.max_nonfinite}"
    if m["valid_fraction"] < t.min_valid_fraction:
        return "broken", (f"valid_fraction {m['valid_fraction']:.3f} < min_valid_fraction "
                          f"{t.min_valid_fraction}")
    if m["saturated_fraction"] > t.max_saturated_fraction:
        return "broken", (f"saturated_fraction {m['saturated_fraction']:.4g} > max_saturated_fraction "
                          f"{t.max_saturated_fraction}")
    if not np.isfinite(m["total_energy"]) or m["total_energy"] <= 0:
        return "broken", f"total_energy {m['total_energy']:.4g} is not a positive number"
    moved, why = shift_confirmation(m, t)
    if moved:
        return "broken", why
    label, reason = _unmoved_label(m, t, reference_energy)
    return label, f"{reason}; {why}" if why else reason


def _unmoved_label(m: dict[str, float], t: ClassifyThresholds, reference_energy: float | None
                   ) -> tuple[str, str]:
    """:func:`classify_sky`'s rules after the probe's move: darkness, the sun, the sky."""
    ref = reference_energy
    if ref is not None and np.isfinite(ref) and ref > 0:
        share = m["total_energy"] / ref
        said = f"total_energy {m['total_energy']:.4g} is {share:.4f} of the site's lit median {ref:.4g}"
        if share < t.min_energy_fraction:
            return "too_dark", f"{said} < min_energy_fraction {t.min_energy_fraction}"
        elevation = m.get("sun_elevation_deg", float("nan"))
        if share < t.twilight_energy_fraction and elevation < t.twilight_sun_elevation_deg:
            return "too_dark", (f"{said} < twilight_energy_fraction {t.twilight_energy_fraction} with the "
                                f"sun {elevation:.1f} deg < twilight_sun_elevation_deg "
                                f"{t.twilight_sun_elevation_deg} (past civil twilight)")
    if t.check_sun and t.reject_hidden_sun and m.get("sun_hidden") == 1.0:
        return "broken", ("the predicted sun lies in the probe's blind spot or camera reflection "
                          "(filled, so the map lacks its energy); reject_hidden_sun is on")
    point_source = m["sun_fraction"] >= t.max_sun_fraction
    if t.check_sun and point_source and m["sun_angle_deg"] > t.max_sun_angle_deg:
        return "broken", (f"brightest spot {m['sun_angle_deg']:.1f} deg from the predicted sun > "
                          f"max_sun_angle_deg {t.max_sun_angle_deg} (timestamp or orientation wrong?)")
    cloud = m["cloud_fraction"]
    if point_source and not cloud >= t.min_cloud_fraction:
        return "sun_only", (f"sun_fraction {m['sun_fraction']:.3f} >= max_sun_fraction {t.max_sun_fraction} "
                            f"and cloud_fraction {cloud:.3f} < min_cloud_fraction {t.min_cloud_fraction}")
    if point_source:
        return "ok", (f"sun_fraction {m['sun_fraction']:.3f} >= {t.max_sun_fraction} but cloud_fraction "
                      f"{cloud:.3f} >= min_cloud_fraction {t.min_cloud_fraction}")
    return "ok", f"sun_fraction {m['sun_fraction']:.3f} < max_sun_fraction {t.max_sun_fraction}"


def shift_confirmation(measures: dict[str, float], thresholds: ClassifyThresholds) -> tuple[bool, str]:
    """Is this frame's rim shift a move of the probe camera? (module docstring)

    Parameters
    ----------
    measures : dict with ``rim_shift_px`` (centre's shift from the site calibration, px),
        and where measured ``rim_resize_px`` (the rim radius's change, px),
        ``rim_shift_persists`` (1.0 / 0.0, :func:`shift_persistence`) and
        ``glint_offset_px`` (the sun's glint from its predicted place, px; NaN when the sun
        is not out). A missing or NaN measure neither confirms nor refutes.
    thresholds : ClassifyThresholds (``max_rim_shift_px``, ``max_rim_resize_ratio``).

    Returns
    -------
    (confirmed, why) : ``why`` is empty when the rim did not shift beyond ``max_rim_shift_px``.
    """
    nan = float("nan")
    shift = measures.get("rim_shift_px", nan)
    if shift is None or not shift > thresholds.max_rim_shift_px:
        return False, ""
    resize = _number(measures.get("rim_resize_px", nan))
    persists = _number(measures.get("rim_shift_persists", nan))
    glint = _number(measures.get("glint_offset_px", nan))
    against = []
    if abs(resize) > thresholds.max_rim_resize_ratio * shift:
        against.append(f"its radius changed {resize:+.2f} px too (> max_rim_resize_ratio "
                       f"{thresholds.max_rim_resize_ratio} of the shift: edges read off the sky, not a move)")
    if persists == 0.0:
        against.append("no neighbouring frame moved the same way")
    if glint < 0.5 * thresholds.max_rim_shift_px:
        against.append(f"the sun's glint is {glint:.2f} px from its predicted place")
    said = f"probe rim {shift:.2f} px from the site calibration > max_rim_shift_px {thresholds.max_rim_shift_px}"
    if against:
        return False, f"{said} not confirmed: " + "; ".join(against)
    evidence = [f"radius {resize:+.2f} px" if math.isfinite(resize) else "",
                "persists in a neighbouring frame" if persists == 1.0 else "",
                f"glint {glint:.2f} px off" if math.isfinite(glint) else ""]
    return True, f"{said} ({', '.join(e for e in evidence if e) or 'unconfirmed measures absent'}): camera bumped"


def _number(value) -> float:
    return float("nan") if value is None else float(value)


def shift_persistence(times_s, shift_x, shift_y, tolerance_px: float) -> np.ndarray:
    """Whether each frame's rim shift is shared by a neighbouring frame in time.

    Parameters
    ----------
    times_s : (N,) float, capture times (any order).
    shift_x, shift_y : (N,) float, rim centre shifts from the site calibration, px (NaN:
        not measured).
    tolerance_px : float, largest difference of two shift vectors that counts as the same move.

    Returns
    -------
    (N,) float64: 1.0 when the previous or next frame with a measured shift moved the
    same way, 0.0 when neither did, NaN without a measured shift or neighbour.
    """
    t = check_array("times_s", times_s, ndim=1).astype(np.float64)
    v = np.stack([np.asarray(shift_x, np.float64), np.asarray(shift_y, np.float64)], axis=1)
    if v.shape != (len(t), 2):
        raise InputError(f"shift_x/shift_y: expected {len(t)} values each, got {v.shape}")
    out = np.full(len(t), np.nan)
    measured = np.flatnonzero(np.isfinite(v).all(axis=1) & np.isfinite(t))
    order = measured[np.argsort(t[measured], kind="stable")]
    for k, i in enumerate(order):
        near = [order[j] for j in (k - 1, k + 1) if 0 <= j < len(order)]
        if near:
            out[i] = float(any(np.hypot(*(v[i] - v[j])) <= tolerance_px for j in near))
    return out
