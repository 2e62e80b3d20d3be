"""The chrome sphere's circle as a site-level fact: found once from many frames (issue 11 item 1).

The probe camera does not move, so the sphere's outline is a fixed circle while the
sky it reflects changes. Each frame's luminance is divided by its own median
(exposure and daylight cancel) and the temporal median over frames is the
*evidence image*: moving content (clouds, the sun and its glints on the rim) fades,
fixed edges (the rim, fixed scenery) stay. On its logarithm:

1. **Candidates.** Strong edge pixels vote along their gradient lines, both ways,
   for centres at every radius in range; each peak of the smoothed accumulator gets
   the radius its edge pixels agree on (a histogram of their distances, weighted by
   how radial their gradients are).
2. **Refinement.** Along :data:`N_RAYS` radial lines the edge nearest the candidate
   circle is located to sub-pixel (parabola through the gradient peak), and a circle
   is fitted robustly (RANSAC over triples, then geometric least squares on the
   inliers), again with a narrower window around the result.
3. **Confidence**, the smallest of five scores in [0, 1] (the weakest names the
   reason): rim *support* (share of radial lines with an edge on the circle), the
   fit's *residual*, the *spread* between circles refitted on disjoint thirds of the
   frames, the rim's *contrast* against the texture around it, and *uniqueness* (no
   other candidate circle fits nearly as well). A wrong circle (a building's arc, the
   wrong one of two rings) fails at least one of them, so it comes out as low
   confidence, never as a silent answer.

:func:`check_frame` is the cheap per-frame test that the rim is still on the
calibrated circle (a bumped camera): the rim is located near the circle in that one
frame and the centre's shift measured.

Pixel coordinates follow :mod:`stages.unwrap_geometry` (OpenCV: pixel centres at integers).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from stages.colour import luminance
from stages.errors import InputError, check_array, check_at_most

N_RAYS = 360
_EDGE_PIXELS = 6000          # strongest edge pixels that vote for centres
_CANDIDATES = 6              # accumulator peaks refined
_RANSAC_TRIALS = 400
_INLIER_PX = 1.0             # rim points within this of the circle support it
_TUKEY_PX = 1.0              # scale of the final fit's robust (biweight) weights
_PROFILE_STEP = 0.25         # px between samples along a radial line
_LOG_FLOOR = 1e-4            # evidence below this (relative to the median) is clipped in the log


@dataclass(frozen=True)
class DetectParams:
    """Settings of :func:`calibrate_sphere` and :func:`check_frame` (config ``probe.detect``).

    Attributes
    ----------
    min_radius_frac, max_radius_frac : float
        Radius range searched, as fractions of the shorter image side.
    max_frames : int
        Most frames entering the temporal median (evenly spaced over those given).
    min_confidence : float
        Below this the calibration is refused (the unwrap stops with the reason).
    search_px : float
        Half-width of the window around the calibrated rim searched per frame, pixels.
    seed : int
        Seeds the RANSAC triples.
    glints : bool
        Calibrate from the sun's glints where the frames allow it (:mod:`stages.glints`),
        the rim being the prior on the centre and the fallback.
    max_glint_frames : int
        Most frames (evenly spaced) searched for glints.
    glint_contrast : float
        Least peak luminance of a glint over the sphere's median luminance.
    min_glints, min_glint_spread_deg : int, float
        Glints needed, and the least angle (degrees) their sun directions must span.
    glint_sigma_px : float
        Expected scatter of a glint's position, pixels (sets the robust loss).
    glint_outlier_px : float
        A glint further than this from its fitted place is an outlier, pixels.
    rim_prior_px : float
        Standard deviation of the rim's centre as a prior of the glint fit, pixels.
    max_rim_disagreement_px : float
        Largest distance between the glints' and the rim's centres still trusted, pixels.
    max_glint_sigma_px : float
        The glints replace the rim only when they fix centre and radius to this standard
        error or better, pixels.
    max_orientation_error_deg : float
        The configured orientation is confirmed when the glints show the sun within this
        angle of its solar position (median, degrees); a warning otherwise.
    """

    min_radius_frac: float = 0.15
    max_radius_frac: float = 0.5
    max_frames: int = 64
    min_confidence: float = 0.5
    search_px: float = 8.0
    seed: int = 0
    glints: bool = True
    max_glint_frames: int = 400
    glint_contrast: float = 100.0
    min_glints: int = 10
    min_glint_spread_deg: float = 20.0
    glint_sigma_px: float = 0.2
    glint_outlier_px: float = 1.0
    rim_prior_px: float = 0.3
    max_rim_disagreement_px: float = 1.0
    max_glint_sigma_px: float = 0.1
    max_orientation_error_deg: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.min_radius_frac < self.max_radius_frac <= 1.0:
            raise InputError("DetectParams.min_radius_frac: expected 0 < min_radius_frac < "
                             f"max_radius_frac <= 1, got {self.min_radius_frac}, {self.max_radius_frac}")
        if self.max_frames < 1:
            raise InputError(f"DetectParams.max_frames: expected >= 1, got {self.max_frames}")
        if not 0 <= self.min_confidence <= 1:
            raise InputError(f"DetectParams.min_confidence: expected in [0, 1], got {self.min_confidence}")
        if not (math.isfinite(self.search_px) and self.search_px > 0):
            raise InputError(f"DetectParams.search_px: expected a finite number > 0, got {self.search_px}")
        check_at_most("DetectParams.max_frames", self.max_frames, 10_000)
        if not 2 <= self.min_glints <= self.max_glint_frames <= 100_000:
            raise InputError("DetectParams.min_glints: expected 2 <= min_glints <= max_glint_frames <= "
                             f"100000, got {self.min_glints}, {self.max_glint_frames}")
        for name in ("glint_contrast", "glint_sigma_px", "glint_outlier_px", "rim_prior_px",
                     "max_rim_disagreement_px", "max_glint_sigma_px", "max_orientation_error_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"DetectParams.{name}: expected a finite number > 0, got {value}")
            check_at_most(f"DetectParams.{name}", value, 1e6)
        if not 0 <= self.min_glint_spread_deg <= 180:
            raise InputError("DetectParams.min_glint_spread_deg: expected degrees in [0, 180], got "
                             f"{self.min_glint_spread_deg}")
        check_at_most("DetectParams.search_px", self.search_px, 1024.0)
        check_at_most("DetectParams.seed", self.seed, 2**32 - 1)


@dataclass(frozen=True)
class SphereCalibration:
    """The sphere's circle in a site's probe images, with how far to trust it.

    Attributes
    ----------
    centre_x, centre_y, radius : float, pixels.
    confidence : float in [0, 1], the smallest of ``scores``.
    reason : str, what limits the confidence (the weakest score, with its measure).
    scores : dict of the five scores (support, residual, spread, contrast, uniqueness).
    support : float, share of radial lines with a rim edge within 1 px of the circle.
    residual_px : float, RMS distance of those edges from the circle.
    spread_px : float, largest change of centre or radius between frame subsets (NaN
        with fewer than 3 frames).
    rim_step : float, median step of log luminance across the rim, outward (the
        per-frame check compares against it).
    image_shape : (H, W) the circle is for.
    n_frames : int, frames in the temporal median.
    method : str, where the circle comes from: "rim", "glints" (:mod:`stages.glints`) or
        "pinned".
    glint_fit : :class:`stages.glints.GlintFit` or None, the glints and their residuals
        (also when they were not enough and the rim's circle stands).
    rim_circle : (cx, cy, r) or None, the rim's own circle (the cross-check).
    """

    centre_x: float
    centre_y: float
    radius: float
    confidence: float
    reason: str
    scores: dict
    support: float
    residual_px: float
    spread_px: float
    rim_step: float
    image_shape: tuple[int, int]
    n_frames: int
    method: str = "rim"
    glint_fit: object = None
    rim_circle: tuple[float, float, float] | None = None

    @property
    def circle(self) -> tuple[float, float, float]:
        return self.centre_x, self.centre_y, self.radius


@dataclass(frozen=True)
class FrameCheck:
    """One frame against the site calibration (:func:`check_frame`).

    ``shift_px`` (centre moved), ``shift_x``/``shift_y``, ``radius_change_px``: NaN
    when the rim is not found near the circle; ``support``: share of radial lines with
    a rim edge; ``step_ratio``: the frame's rim step over the calibration's;
    ``reason``: the measurement in words. Whether a shift means a bumped camera is
    the classifier's decision (``classify.max_rim_shift_px``).
    """

    shift_x: float
    shift_y: float
    shift_px: float
    radius_change_px: float
    support: float
    step_ratio: float
    reason: str


# ----------------------------------------------------------------------------- evidence

def _relative_luminance(image: np.ndarray, name: str) -> np.ndarray:
    image = check_array(name, image, ndim=3, last=3)
    lum = luminance(np.nan_to_num(image.astype(np.float32, copy=False), nan=0.0, posinf=0.0), np.float32)
    lum = np.maximum(lum, 0.0)
    scale = float(np.median(lum))
    if not scale > 0:
        scale = float(lum.mean()) or 1.0
    return lum / scale


def evidence_image(frames: Sequence[np.ndarray], max_frames: int = 64) -> np.ndarray:
    """Temporal median of the frames' luminance, each divided by its own median.

    Parameters
    ----------
    frames : sequence of (H, W, 3) float arrays, linear radiance, all one size.
    max_frames : int, at most this many (evenly spaced) enter the median.

    Returns
    -------
    (H, W) float32, about 1 where a frame is typical (values below 1e-4 read as 1e-4).
    """
    return np.exp(np.median(_log_stack(frames, max_frames), axis=0)).astype(np.float32)


def _log_stack(frames: Sequence[np.ndarray], max_frames: int) -> np.ndarray:
    """(n, H, W) float32 log relative luminance of up to ``max_frames`` evenly spaced frames."""
    if len(frames) == 0:
        raise InputError("frames: expected at least one probe image, got none")
    picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int))
    shape = np.shape(frames[picks[0]])
    stack = np.empty((len(picks), *shape[:2]), np.float32)
    for k, i in enumerate(picks):
        if np.shape(frames[i]) != shape:
            raise InputError(f"frames[{i}]: shape {np.shape(frames[i])} differs from frames[{picks[0]}] "
                             f"{shape}; a site's probe images share one size")
        stack[k] = _log_image(_relative_luminance(frames[i], f"frames[{i}]"))
    return stack


def _log_image(evidence: np.ndarray) -> np.ndarray:
    return np.log(np.maximum(evidence, _LOG_FLOOR)).astype(np.float32)


# ----------------------------------------------------------------------------- candidates

def _candidates(logimg: np.ndarray, rmin: float, rmax: float) -> list[tuple[float, float, float]]:
    """Circles suggested by gradient voting, best first."""
    h, w = logimg.shape
    g = cv2.GaussianBlur(logimg, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
    mag = np.hypot(gx, gy)
    flat = mag.ravel()
    n = min(_EDGE_PIXELS, int(np.count_nonzero(flat > 0)))
    if n < 16:
        return []
    idx = np.argpartition(flat, flat.size - n)[flat.size - n:]
    ys, xs = np.divmod(idx, w)
    m = flat[idx]
    ux, uy = gx.ravel()[idx] / m, gy.ravel()[idx] / m
    radii = np.arange(math.floor(rmin), math.ceil(rmax) + 1, 1.0)
    acc = np.zeros(h * w, np.float64)
    for sign in (1.0, -1.0):
        cx = np.rint(xs[:, None] + sign * ux[:, None] * radii[None, :]).astype(np.int64)
        cy = np.rint(ys[:, None] + sign * uy[:, None] * radii[None, :]).astype(np.int64)
        ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        acc += np.bincount((cy * w + cx)[ok], weights=np.broadcast_to(m[:, None], ok.shape)[ok],
                           minlength=h * w)
    acc = cv2.GaussianBlur(acc.reshape(h, w).astype(np.float32), (0, 0), 1.5)
    out = []
    for _ in range(_CANDIDATES):
        k = int(np.argmax(acc))
        if acc.flat[k] <= 0:
            break
        cy0, cx0 = divmod(k, w)
        acc[max(cy0 - 6, 0):cy0 + 7, max(cx0 - 6, 0):cx0 + 7] = 0
        dx, dy = xs - cx0, ys - cy0
        d = np.hypot(dx, dy)
        radial = np.abs(dx * ux + dy * uy) / np.maximum(d, 1e-9)
        hist = np.bincount(np.rint(d).astype(np.int64), weights=m * radial ** 4,
                           minlength=int(rmax) + 2)[: int(rmax) + 2]
        hist[: int(rmin)] = 0
        hist = np.convolve(hist, [0.25, 0.5, 0.25], mode="same")
        for _ in range(2):  # two radii per centre: the rim and a strong ring inside it
            r0 = int(np.argmax(hist))
            if hist[r0] <= 0:
                break
            out.append((float(cx0), float(cy0), float(r0)))
            hist[max(r0 - 4, 0):r0 + 5] = 0
    return out


# ----------------------------------------------------------------------------- refinement

def _profiles(logimg: np.ndarray, cx: float, cy: float, r: float, half: float):
    """Smoothed log luminance along N_RAYS radial lines, radii r +- half."""
    smooth = cv2.GaussianBlur(logimg, (0, 0), 0.7)
    angles = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
    radii = r + np.arange(-half, half + _PROFILE_STEP / 2, _PROFILE_STEP)
    ca, sa = np.cos(angles), np.sin(angles)
    xs = (cx + ca[:, None] * radii[None, :]).astype(np.float32)
    ys = (cy + sa[:, None] * radii[None, :]).astype(np.float32)
    prof = cv2.remap(smooth, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = (xs >= 0) & (xs <= logimg.shape[1] - 1) & (ys >= 0) & (ys <= logimg.shape[0] - 1)
    gy, gx = np.gradient(smooth)
    noise = float(np.median(np.hypot(gx, gy))) + 1e-6  # the image's typical gradient, per pixel
    return prof, radii, ca, sa, inside, noise


def _rim_points(logimg: np.ndarray, cx: float, cy: float, r: float, half: float,
                outermost: bool = False):
    """The edge nearest the circle on each radial line (``outermost``: the outermost edge in
    the window), to sub-pixel.

    Returns x, y (N_RAYS,) float64, found (N_RAYS,) bool and the outward step of log
    luminance across each found edge.
    """
    prof, radii, ca, sa, inside, noise = _profiles(logimg, cx, cy, r, half)
    grad = np.gradient(prof, _PROFILE_STEP, axis=1)
    mag = np.abs(grad)
    peak = np.zeros_like(mag, bool)
    peak[:, 1:-1] = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] > mag[:, 2:])
    ray_max = mag.max(axis=1, keepdims=True)
    strong = peak & (mag >= 0.3 * ray_max) & (mag >= 3 * noise) & inside
    key = -radii if outermost else np.abs(radii - r)
    dist = np.where(strong, key[None, :], np.inf)
    k = np.argmin(dist, axis=1)
    rows = np.arange(N_RAYS)
    found = np.isfinite(dist[rows, k]) & (k > 0) & (k < len(radii) - 1)
    k = np.clip(k, 1, len(radii) - 2)
    # Locate the edge on linear luminance: a pixel mixes the radiance on either side of the
    # rim by area, so the linear profile's steepest point is the rim (the log's is pulled
    # towards the darker side).
    lin = np.abs(np.gradient(np.exp(prof), _PROFILE_STEP, axis=1))
    near = np.clip(k[:, None] + np.arange(-2, 3)[None, :], 1, len(radii) - 2)
    k = near[rows, np.argmax(lin[rows[:, None], near], axis=1)]
    mag = lin
    g0, g1, g2 = mag[rows, k - 1], mag[rows, k], mag[rows, k + 1]
    denom = g0 - 2 * g1 + g2
    shift = np.where(np.abs(denom) > 1e-12, 0.5 * (g0 - g2) / np.where(np.abs(denom) > 1e-12, denom, 1),
                     0.0)
    rr = radii[k] + np.clip(shift, -1, 1) * _PROFILE_STEP
    span = max(1, int(round(1.5 / _PROFILE_STEP)))
    lo, hi = np.clip(k - span, 0, len(radii) - 1), np.clip(k + span, 0, len(radii) - 1)
    step = prof[rows, hi] - prof[rows, lo]
    return cx + ca * rr, cy + sa * rr, found, step


def _circle_lsq(px: np.ndarray, py: np.ndarray, init: tuple[float, float, float] | None = None,
                robust_px: float | None = None) -> tuple[float, float, float]:
    """Circle through points: algebraic (Kasa) start, then geometric Gauss-Newton; with
    ``robust_px``, Tukey-biweight weights of that scale (edges pulled by a neighbouring
    edge weigh less)."""
    if init is None:
        a = np.column_stack([px, py, np.ones(len(px))])
        sol = np.linalg.lstsq(a, px ** 2 + py ** 2, rcond=None)[0]
        cx, cy = sol[0] / 2, sol[1] / 2
        init = (cx, cy, math.sqrt(max(sol[2] + cx ** 2 + cy ** 2, 0.0)))
    cx, cy, r = init
    for _ in range(15):
        dx, dy = px - cx, py - cy
        d = np.maximum(np.hypot(dx, dy), 1e-9)
        res = d - r
        wgt = np.ones_like(d) if robust_px is None else np.clip(1 - (res / robust_px) ** 2, 0, None) ** 2
        sw = np.sqrt(wgt)[:, None]
        jac = np.column_stack([-dx / d, -dy / d, -np.ones_like(d)])
        delta = np.linalg.lstsq(sw * jac, -(sw[:, 0] * res), rcond=None)[0]
        cx, cy, r = cx + delta[0], cy + delta[1], r + delta[2]
        if np.abs(delta).max() < 1e-6:
            break
    return float(cx), float(cy), float(r)


def _ransac_circle(px: np.ndarray, py: np.ndarray, rng: np.random.Generator,
                   trials: int = _RANSAC_TRIALS) -> tuple[tuple[float, float, float], np.ndarray] | None:
    """Robust circle (RANSAC over triples, least squares on the inliers) and its inlier mask."""
    n = len(px)
    if n < 8:
        return None
    i, j, k = rng.integers(0, n, size=(3, trials))
    ax, ay, bx, by, qx, qy = px[i], py[i], px[j], py[j], px[k], py[k]
    d = 2 * (ax * (by - qy) + bx * (qy - ay) + qx * (ay - by))
    ok = np.abs(d) > 1e-6
    d = np.where(ok, d, 1.0)
    a2, b2, q2 = ax * ax + ay * ay, bx * bx + by * by, qx * qx + qy * qy
    ux = (a2 * (by - qy) + b2 * (qy - ay) + q2 * (ay - by)) / d
    uy = (a2 * (qx - bx) + b2 * (ax - qx) + q2 * (bx - ax)) / d
    ur = np.hypot(ax - ux, ay - uy)
    inl = np.abs(np.hypot(px[None, :] - ux[:, None], py[None, :] - uy[:, None]) - ur[:, None]) < _INLIER_PX
    inl &= ok[:, None]
    best = inl[int(np.argmax(inl.sum(axis=1)))]
    if best.sum() < 8:
        return None
    circle = _circle_lsq(px[best], py[best])
    for _ in range(2):
        mask = np.abs(np.hypot(px - circle[0], py - circle[1]) - circle[2]) < _INLIER_PX
        if mask.sum() < 8:
            break
        circle = _circle_lsq(px[mask], py[mask], circle, robust_px=_TUKEY_PX)
    mask = np.abs(np.hypot(px - circle[0], py - circle[1]) - circle[2]) < _INLIER_PX
    return (circle, mask) if mask.sum() >= 8 and np.isfinite(circle).all() else None


def _refine(logimg: np.ndarray, circle: tuple[float, float, float], rng: np.random.Generator,
            windows: tuple[float, ...]):
    """Refine a circle on the evidence with narrowing windows; returns (circle, support,
    residual_px, rim steps of the inliers) or None."""
    result = None
    for half in windows:
        px, py, found, step = _rim_points(logimg, *circle, half=max(half, 2.0))
        fit = _ransac_circle(px[found], py[found], rng)
        if fit is None:
            return result
        circle, inl = fit
        res = np.hypot(px[found][inl] - circle[0], py[found][inl] - circle[1]) - circle[2]
        result = (circle, float(inl.sum() / N_RAYS), float(np.sqrt(np.mean(res ** 2))),
                  step[found][inl])
    return result


def _consensus(stack: np.ndarray, circle: tuple[float, float, float], rng: np.random.Generator):
    """Rim found in every frame near ``circle``; per radial line the median radius over the
    frames that show an edge there (a glint or a cloud edge in a few frames does not move
    it), then a robust circle. Returns (circle, support, residual_px) or None."""
    cx, cy, r = circle
    radii = np.full((len(stack), N_RAYS), np.nan)
    for i, logimg in enumerate(stack):
        px, py, found, _ = _rim_points(logimg, cx, cy, r, 2.0, outermost=True)
        radii[i, found] = np.hypot(px[found] - cx, py[found] - cy)
    count = np.isfinite(radii).sum(axis=0)
    srt = np.sort(radii, axis=0)  # NaN last
    lo = np.clip((count - 1) // 2, 0, len(stack) - 1)
    hi = np.clip(count // 2, 0, len(stack) - 1)
    cols = np.arange(N_RAYS)
    med = 0.5 * (srt[lo, cols] + srt[hi, cols])
    seen = count >= max(1, (len(stack) + 1) // 2)
    angles = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)[seen]
    px, py = cx + np.cos(angles) * med[seen], cy + np.sin(angles) * med[seen]
    fit = _ransac_circle(px, py, rng)
    if fit is None:
        return None
    found_circle, inl = fit
    res = np.hypot(px[inl] - found_circle[0], py[inl] - found_circle[1]) - found_circle[2]
    return found_circle, float(inl.sum() / N_RAYS), float(np.sqrt(np.mean(res ** 2)))


# ----------------------------------------------------------------------------- calibration

def score(value: float, good: float, bad: float) -> float:
    """1 at ``good``, 0 at ``bad``, linear between (either order)."""
    if not math.isfinite(value):
        return 0.0
    return float(np.clip((value - bad) / (good - bad), 0.0, 1.0))


def calibrate_sphere(frames: Sequence[np.ndarray], params: DetectParams | None = None
                     ) -> SphereCalibration:
    """Find the sphere's circle from many frames of one probe camera (module docstring).

    Parameters
    ----------
    frames : sequence of (H, W, 3) float arrays, linear radiance, one size (NaN/inf
        pixels are read as 0).
    params : DetectParams, optional.

    Returns
    -------
    SphereCalibration. Check ``confidence`` against ``params.min_confidence``.

    Raises
    ------
    InputError
        No frames, frames of different sizes, or no circle candidate at all (the
        message says so; a found but doubtful circle is returned with low confidence).
    """
    p = params or DetectParams()
    rng = np.random.default_rng(p.seed)
    stack = _log_stack(frames, p.max_frames)
    logimg = np.median(stack, axis=0) if len(stack) > 1 else stack[0]
    h, w = logimg.shape
    side = min(h, w)
    rmin, rmax = p.min_radius_frac * side, p.max_radius_frac * side
    fits = []
    for cand in _candidates(logimg, rmin, rmax):
        found = _refine(logimg, cand, rng, (0.1 * cand[2], 3.0, 2.0))
        if found is not None and 0.9 * rmin <= found[0][2] <= 1.05 * rmax:
            fits.append(found)
    if not fits:
        raise InputError(f"no sphere found: no circle of radius {rmin:.0f}-{rmax:.0f} px in the "
                         f"{w}x{h} probe images ({len(frames)} frame(s))")
    fits.sort(key=lambda f: -f[1])
    (cx, cy, r), support, residual, steps = fits[0]
    rival = max((f[1] for f in fits[1:] if max(abs(f[0][0] - cx), abs(f[0][1] - cy),
                                               abs(f[0][2] - r)) > 2.0), default=0.0)
    agreed = _consensus(stack, (cx, cy, r), rng)
    if agreed is not None:
        (cx, cy, r), support, residual = agreed
    spread = _spread(stack, (cx, cy, r), rng)
    contrast = _contrast(logimg, (cx, cy, r), steps)
    scores = {"support": score(support, 0.7, 0.35), "residual": score(residual, 0.25, 0.45),
              "spread": score(spread, 0.3, 1.0) if math.isfinite(spread) else 0.6,
              "contrast": score(contrast, 2.0, 1.2),
              "uniqueness": score(rival / max(support, 1e-9), 0.7, 0.95)}
    measures = {"support": f"rim edges along {100 * support:.0f}% of the circle",
                "residual": f"rim edges {residual:.2f} px RMS off the circle",
                "spread": (f"circles of frame subsets {spread:.2f} px apart" if math.isfinite(spread)
                           else "fewer than 3 frames: no cross-check between frame subsets"),
                "contrast": f"rim step {contrast:.1f}x the texture around it",
                "uniqueness": f"another circle fits {100 * rival:.0f}% of its outline"}
    weakest = min(scores, key=scores.get)
    return SphereCalibration(
        centre_x=cx, centre_y=cy, radius=r, confidence=float(scores[weakest]),
        reason=f"{weakest}: {measures[weakest]}", scores=scores, support=support, residual_px=residual,
        spread_px=spread, rim_step=float(np.median(steps)) if len(steps) else float("nan"),
        image_shape=(h, w), n_frames=len(stack))


def _spread(stack: np.ndarray, circle: tuple[float, float, float], rng: np.random.Generator) -> float:
    """Largest change of centre or radius when refitting on three disjoint frame subsets."""
    if len(stack) < 3:
        return float("nan")
    worst = 0.0
    for k in range(3):
        found = _consensus(stack[k::3], circle, rng)
        if found is None:
            return float("inf")
        worst = max(worst, *(abs(a - b) for a, b in zip(found[0], circle)))
    return worst


def _contrast(logimg: np.ndarray, circle: tuple[float, float, float], steps: np.ndarray) -> float:
    """Median rim step over the median step of the texture in an annulus around the rim."""
    if len(steps) == 0:
        return 0.0
    cx, cy, r = circle
    prof, _, _, _, inside, _ = _profiles(logimg, cx, cy, r, 0.2 * r)
    span = max(1, int(round(1.5 / _PROFILE_STEP)))
    texture = np.abs(prof[:, 2 * span:] - prof[:, :-2 * span])[inside[:, 2 * span:] & inside[:, :-2 * span]]
    if texture.size == 0:
        return 0.0
    return float(np.median(np.abs(steps)) / (np.median(texture) + 1e-6))


# ----------------------------------------------------------------------------- per frame

def check_frame(image: np.ndarray, calibration: SphereCalibration, params: DetectParams | None = None,
                *, name: str = "image") -> FrameCheck:
    """Is the rim of this frame still on the calibrated circle? (cheap: one frame, one window)

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance, of the calibration's size.
    calibration : SphereCalibration (or one built from a pinned circle).
    params : DetectParams, optional (``search_px``, ``seed``).

    Returns
    -------
    FrameCheck: the rim is looked for within ``search_px`` of the site's rim circle
    (``rim_circle``, else ``circle``), then within three times that.
    """
    p = params or DetectParams()
    lum = _relative_luminance(image, name)
    if lum.shape != tuple(calibration.image_shape):
        raise InputError(f"{name}: probe image is {lum.shape[1]}x{lum.shape[0]}, the site calibration "
                         f"is for {calibration.image_shape[1]}x{calibration.image_shape[0]}")
    logimg = _log_image(lum)
    # rim against rim: a circle from the glints sits where the rim cannot be seen (its radius
    # larger), so the frame's rim is compared with the site's rim circle
    cx, cy, r = calibration.rim_circle or calibration.circle
    expected = calibration.rim_step
    for half in (p.search_px, 3 * p.search_px):  # a wider look only when the rim is not near
        px, py, found, step = _rim_points(logimg, cx, cy, r, half)
        fit = _ransac_circle(px[found], py[found], np.random.default_rng(p.seed), trials=150)
        if fit is not None and fit[1].sum() >= 0.3 * N_RAYS:
            break
    if fit is not None and fit[1].sum() >= 0.3 * N_RAYS:  # once more, centred on the rim found
        px, py, found, step = _rim_points(logimg, *fit[0], 3.0)
        fit = _ransac_circle(px[found], py[found], np.random.default_rng(p.seed), trials=150) or fit
    ratio = float(np.median(step[found]) / expected) if found.any() and expected else float("nan")
    if fit is None or fit[1].sum() < 0.3 * N_RAYS:
        support = 0.0 if fit is None else float(fit[1].sum() / N_RAYS)
        return FrameCheck(math.nan, math.nan, math.nan, math.nan, support, ratio,
                          f"rim not measurable in this frame (edges along {100 * support:.0f}% of the "
                          "circle); not judged")
    (fx, fy, fr), inl = fit
    dx, dy = fx - cx, fy - cy
    shift = math.hypot(dx, dy)
    reason = (f"rim centre {shift:.2f} px from the site calibration (dx {dx:+.2f}, dy {dy:+.2f}, "
              f"radius {fr - r:+.2f} px)")
    return FrameCheck(dx, dy, shift, fr - r, float(inl.sum() / N_RAYS), ratio, reason)


def pinned_calibration(circle: tuple[float, float, float], image_shape: tuple[int, int],
                       frames: Sequence[np.ndarray] = ()) -> SphereCalibration:
    """A calibration from a circle typed into the config (confidence 1, rim step measured on
    ``frames`` when given, for :func:`check_frame`)."""
    step = float("nan")
    if len(frames):
        logimg = _log_image(evidence_image(frames))
        _, _, found, steps = _rim_points(logimg, *circle, half=2.0)
        step = float(np.median(steps[found])) if found.any() else step
    return SphereCalibration(*map(float, circle), confidence=1.0, reason="pinned in the config",
                             scores={}, support=float("nan"), residual_px=float("nan"),
                             spread_px=float("nan"), rim_step=step,
                             image_shape=tuple(image_shape), n_frames=len(frames), method="pinned")


def detect_sphere(image: np.ndarray, *, radius_range: tuple[float, float] | None = None,
                  name: str = "image") -> tuple[float, float, float]:
    """Find the chrome sphere's outline in one photograph (:mod:`stages.unwrap_detect` on a
    single frame; a site calibrates from many frames with
    :func:`stages.unwrap_detect.calibrate_sphere`).

    Parameters
    ----------
    image : (H, W, 3) float array, linear radiance (any scale).
    radius_range : (min, max) radius in pixels, optional (default 15%-50% of the
        shorter side).
    name : str
        Name of the image (file) for error messages.

    Returns
    -------
    (cx, cy, r) : float pixels, OpenCV convention (pixel centres at integers).

    Raises
    ------
    InputError
        "no sphere found in <name>" when no circle is found or the one found is doubtful
        (confidence below the default ``min_confidence``), or bad pixels.
    """
    image = check_array(name, image, ndim=3, last=3, finite=True)
    side = min(image.shape[:2])
    lo, hi = radius_range or (0.15 * side, 0.5 * side)
    params = DetectParams(min_radius_frac=lo / side, max_radius_frac=min(hi / side, 1.0))
    try:
        found = calibrate_sphere([image], params)
    except InputError as exc:
        raise InputError(f"no sphere found in {name}: {str(exc).removeprefix('no sphere found: ')}") from None
    if found.confidence < params.min_confidence:
        raise InputError(f"no sphere found in {name}: the best circle (centre {found.centre_x:.1f}, "
                         f"{found.centre_y:.1f}, radius {found.radius:.1f} px) is doubtful, confidence "
                         f"{found.confidence:.2f} ({found.reason})")
    return found.circle
