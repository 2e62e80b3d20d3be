"""Fill the probe camera's reflection and the blind spot from neighbouring pixels (paper §6).

"We automatically fill in the region where the camera is visible with neighboring
pixels." The camera's reflection is a dark compact region around the direction
pointing back at the camera (:func:`detect_camera_reflection`; a mask from the
config overrides it); the blind spot behind the sphere and the grazing band are the
unwrap's invalid pixels. :func:`fill_latlong` fills both, with OpenCV inpainting
(Telea or Navier-Stokes) or push-pull, on a lat-long map padded so that longitude
wraps around and rows continue across the poles (the row above the zenith is the
top row turned by 180 degrees of longitude), wherever the camera's heading and tilt
put the holes.

HDR maps are filled in linear radiance by default, with the fill's source highlights
capped at the 99th percentile of the valid luminance (colour kept), so a sun next to a
hole cannot smear a bright halo across it and the filled mean stays close to its
neighbours' (measured on the shipped HDR maps: 0.7-1.3 of the surrounding ring's
mean). ``domain="log"`` fills log radiance instead; it pulls the fill towards the
neighbours' geometric mean, i.e. darker (0.5-1.0 of the ring's mean).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stages.colour import luminance
from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape, direction_to_pixel, directions, solid_angles

INPAINT_METHODS = ("telea", "ns", "pushpull")
FILL_METHODS = INPAINT_METHODS + ("skymodel",)
FILL_DOMAINS = ("linear", "log")
# Log-domain floor relative to the median valid luminance (zeros become this).
_LOG_FLOOR = 1e-6
# Linear domain: source highlights above this percentile of valid luminance are capped.
_HIGHLIGHT_PERCENTILE = 99.0


@dataclass(frozen=True)
class FillResult:
    """Output of :func:`fill_latlong`.

    Attributes
    ----------
    latlong : (h, 2h, 3) float32, the filled map (valid pixels unchanged).
    filled : (h, 2h) bool, pixels that were filled.
    fraction : float, solid-angle fraction of the sphere that was filled, in [0, 1].
    """

    latlong: np.ndarray
    filled: np.ndarray
    fraction: float


def _check_inputs(latlong, valid) -> tuple[np.ndarray, np.ndarray]:
    latlong = check_array("latlong", latlong, ndim=3, last=3, finite=True)
    check_latlong_shape("latlong", latlong.shape)
    valid = check_array("valid", valid, ndim=2)
    if valid.shape != latlong.shape[:2] or valid.dtype != bool:
        raise InputError(f"valid: expected a bool mask of shape {latlong.shape[:2]}, "
                         f"got {valid.dtype} {valid.shape}")
    return latlong, valid


def detect_camera_reflection(latlong: np.ndarray, valid: np.ndarray, toward_camera, *,
                             search_deg: float = 20.0, darkness: float = 0.3,
                             dilate_px: int = 2) -> np.ndarray:
    """Mask of the probe camera's reflection: the dark compact region around the
    direction pointing back at the camera.

    Parameters
    ----------
    latlong : (h, 2h, 3) float array, unwrapped probe.
    valid : (h, 2h) bool, the unwrap's validity mask.
    toward_camera : (3,) world direction from the sphere to the camera
        (``-ProbeGeometry.basis()[2]``).
    search_deg : float, the camera body is looked for within this angle of it.
    darkness : float, pixels darker than this fraction of the median luminance of
        the ring around the search cone are camera candidates.
    dilate_px : int, grow the region by this many pixels to cover its blurred edge.

    Returns
    -------
    (h, 2h) bool, True on the camera's reflection (empty if none is found).
    """
    latlong, valid = _check_inputs(latlong, valid)
    t = np.asarray(toward_camera, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) == 0:
        raise InputError(f"toward_camera: expected a finite non-zero 3-vector, got {t}")
    t = t / np.linalg.norm(t)
    h, w = valid.shape
    angle = np.degrees(np.arccos(np.clip(directions(h) @ t, -1, 1)))
    lum = luminance(latlong, np.float32)
    ring = valid & (angle >= search_deg) & (angle < 1.8 * search_deg)
    reference = float(np.median(lum[ring])) if ring.any() else float(np.median(lum[valid]))
    dark = valid & (angle < search_deg) & (lum < darkness * reference)
    # Centre the camera's column so that no component is cut by the longitude seam.
    col, _ = direction_to_pixel(t, h)
    shift = w // 2 - int(col)
    dark_r = np.roll(dark, shift, axis=1)
    count, labels = cv2.connectedComponents(dark_r.astype(np.uint8), connectivity=8)
    if count <= 1:
        return np.zeros((h, w), bool)
    angle_r = np.roll(angle, shift, axis=1)
    candidates = np.where(dark_r, angle_r, np.inf)
    seed = np.unravel_index(np.argmin(candidates), candidates.shape)
    blob = (labels == labels[seed]).astype(np.uint8)
    size = 2 * dilate_px + 1
    blob = cv2.morphologyEx(blob, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if dilate_px > 0:
        blob = cv2.dilate(blob, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return np.roll(blob.astype(bool), -shift, axis=1)


def _pad_sphere(a: np.ndarray, pad_rows: int, pad_cols: int) -> np.ndarray:
    """Pad a lat-long array so neighbourhoods continue across the seam and the poles."""
    w = a.shape[1]
    top = np.roll(a[:pad_rows][::-1], w // 2, axis=1)
    bottom = np.roll(a[a.shape[0] - pad_rows:][::-1], w // 2, axis=1)
    tall = np.concatenate([top, a, bottom], axis=0)
    return np.concatenate([tall[:, w - pad_cols:], tall, tall[:, :pad_cols]], axis=1)


def _push_pull(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown pixels of (H, W, C) values from a weighted pyramid (push-pull)."""
    weight = known.astype(np.float64)
    levels = [(values * weight[..., None], weight)]
    while min(levels[-1][1].shape) > 1:
        vw, wt = levels[-1]
        hh, ww = (vw.shape[0] + 1) // 2 * 2, (vw.shape[1] + 1) // 2 * 2
        vw = np.pad(vw, ((0, hh - vw.shape[0]), (0, ww - vw.shape[1]), (0, 0)), mode="edge")
        wt = np.pad(wt, ((0, hh - wt.shape[0]), (0, ww - wt.shape[1])), mode="edge")
        levels.append((vw.reshape(hh // 2, 2, ww // 2, 2, -1).sum(axis=(1, 3)),
                       wt.reshape(hh // 2, 2, ww // 2, 2).sum(axis=(1, 3))))
    vw, wt = levels[-1]
    estimate = vw / np.maximum(wt, 1e-12)[..., None]
    for vw, wt in reversed(levels[:-1]):
        # Upsample by pixel replication, then one 3x3 smoothing pass (bilinear-like).
        up = np.repeat(np.repeat(estimate, 2, axis=0), 2, axis=1)[:wt.shape[0], :wt.shape[1]]
        up = cv2.blur(up.astype(np.float32), (3, 3), borderType=cv2.BORDER_REPLICATE)
        up = up.reshape(wt.shape + (-1,)).astype(np.float64)
        coverage = np.minimum(wt, 1.0)[..., None]
        mean = vw / np.maximum(wt, 1e-12)[..., None]
        estimate = coverage * mean + (1 - coverage) * up
    return estimate


def _inpaint_channel(values: np.ndarray, holes: np.ndarray, method: str,
                     radius_px: float) -> np.ndarray:
    """OpenCV inpainting of one float channel.

    OpenCV's float path behaves like its 8-bit one (its thresholds assume a 0-255
    range: on values near 1, Telea is off by more than 100%), so the known values
    are stretched to [0, 255] first and mapped back after.
    """
    known = values[~holes]
    lo, hi = float(known.min()), float(known.max())
    span = hi - lo if hi > lo else 1.0
    scaled = np.where(holes, 0.0, (values - lo) * (255.0 / span)).astype(np.float32)
    flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
    out = cv2.inpaint(scaled, holes.astype(np.uint8), radius_px, flag)
    # Telea extrapolates gradients and can overshoot: keep within the known range.
    return np.clip(out.astype(np.float64), 0.0, 255.0) * (span / 255.0) + lo


def _fill_padded(work: np.ndarray, holes: np.ndarray, method: str, radius_px: float) -> np.ndarray:
    """Fill holes of (h, 2h, 3) values on the sphere-padded lat-long grid."""
    h, w = holes.shape
    pad_r, pad_c = max(1, h // 4), w // 4
    work_p = _pad_sphere(work, pad_r, pad_c)
    holes_p = _pad_sphere(holes, pad_r, pad_c)
    if method == "pushpull":
        filled_p = _push_pull(work_p, ~holes_p)
    else:
        filled_p = np.stack([_inpaint_channel(work_p[..., c], holes_p, method, radius_px)
                             for c in range(3)], axis=-1)
    return filled_p[pad_r:pad_r + h, pad_c:pad_c + w].astype(np.float64)


def _fill_from_sky_model(latlong: np.ndarray, holes: np.ndarray, sun_direction) -> np.ndarray:
    """Holes above the horizon from a Perez sky fitted to the measured sky
    (:func:`stages.skymodel.fit_perez`), below it from the median of the measured ground
    in the same map row (the nearest row with measured ground where a row has none)."""
    from stages.skymodel import fit_perez

    h, w = holes.shape
    dirs = directions(h)
    out = latlong.astype(np.float64, copy=True)
    up = holes & (dirs[..., 1] > 0)
    if up.any():
        out[up] = fit_perez(latlong, ~holes, sun_direction).radiance(dirs[up])
    ground_rows = [r for r in range(h) if dirs[r, 0, 1] <= 0 and (~holes[r]).any()]
    for r in range(h):
        down = holes[r] & (dirs[r, :, 1] <= 0)
        if down.any():
            if not ground_rows:
                raise InputError("valid: no measured pixel below the horizon to fill the ground from")
            nearest = min(ground_rows, key=lambda k: abs(k - r))
            out[r, down] = np.median(latlong[nearest][~holes[nearest]], axis=0)
    return out


def _fill_inpainted(latlong: np.ndarray, holes: np.ndarray, method: str, domain: str,
                    radius_px: float) -> np.ndarray:
    """Holes from their neighbours (OpenCV inpainting or push-pull), in log or capped linear radiance."""
    if domain == "log":
        lum = luminance(latlong[~holes])
        floor = max(float(np.median(lum)) * _LOG_FLOOR, 1e-30)
        return np.exp(_fill_padded(np.log(np.maximum(latlong, floor)), holes, method, radius_px))
    # A sun next to a hole must not bleed into it: highlights are capped (colour
    # kept) at a high percentile of the valid luminance for the fill's source.
    lum = luminance(latlong)
    cap = float(np.percentile(lum[~holes], _HIGHLIGHT_PERCENTILE))
    scale = np.where(lum > cap, cap / np.maximum(lum, 1e-30), 1.0)
    return _fill_padded(latlong.astype(np.float64) * scale[..., None], holes, method, radius_px)


def fill_latlong(latlong: np.ndarray, valid: np.ndarray, *, camera_mask: np.ndarray | None = None,
                 method: str = "telea", domain: str = "linear", radius_px: float = 3.0,
                 sun_direction=None) -> FillResult:
    """Fill invalid pixels (blind spot, grazing band) and the camera's reflection.

    Parameters
    ----------
    latlong : (h, 2h, 3) float array, linear radiance.
    valid : (h, 2h) bool, True where the probe measured the direction.
    camera_mask : (h, 2h) bool, optional, True on the camera's reflection (from
        :func:`detect_camera_reflection` or the config).
    method : {"telea", "ns", "pushpull", "skymodel"}, OpenCV inpainting (Telea 2004,
        Navier-Stokes), push-pull pyramid filling, or a Perez sky fitted to the measured
        sky above the horizon and the measured ground's row medians below it
        (:func:`_fill_from_sky_model`; needs ``sun_direction``).
    domain : {"linear", "log"}, radiance domain in which to fill (linear: with the
        source's highlights capped, see the module notes).
    radius_px : float, inpainting neighbourhood radius (OpenCV methods).
    sun_direction : (3,) float, towards the sun (:func:`stages.solar.sun_vectors`); ``skymodel`` only.

    Returns
    -------
    FillResult
    """
    latlong, valid = _check_inputs(latlong, valid)
    if method not in FILL_METHODS:
        raise InputError(f"method: expected one of {FILL_METHODS}, got {method!r}")
    if domain not in FILL_DOMAINS:
        raise InputError(f"domain: expected one of {FILL_DOMAINS}, got {domain!r}")
    holes = ~valid
    if camera_mask is not None:
        camera_mask = check_array("camera_mask", camera_mask, ndim=2)
        if camera_mask.shape != valid.shape or camera_mask.dtype != bool:
            raise InputError(f"camera_mask: expected a bool mask of shape {valid.shape}, "
                             f"got {camera_mask.dtype} {camera_mask.shape}")
        holes = holes | camera_mask
    h, w = valid.shape
    out = latlong.astype(np.float32, copy=True)
    if not holes.any():
        return FillResult(out, holes, 0.0)
    if holes.all():
        raise InputError("valid: no valid pixel to fill from (the whole map is masked)")
    if method == "skymodel":
        if sun_direction is None:
            raise InputError("sun_direction: the skymodel fill needs the sun's direction")
        filled = _fill_from_sky_model(latlong, holes, sun_direction)
    else:
        filled = _fill_inpainted(latlong, holes, method, domain, radius_px)
    out[holes] = filled[holes].astype(np.float32)
    weights = np.broadcast_to(solid_angles(h)[:, None], (h, w))
    fraction = float(weights[holes].sum() / (4 * math.pi))
    return FillResult(out, holes, fraction)
