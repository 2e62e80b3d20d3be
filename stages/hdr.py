"""Exposure brackets to HDR radiance (paper §6: "a least-squares linear fit to
determine the response line ... the slope of the response line" is the radiance).

Model, per pixel and channel: a linearised camera value ``x_e`` of exposure ``e``
with time ``t_e`` is ``x_e = L t_e + noise`` with variance
``read_noise**2 + shot_noise * L t_e`` (read noise plus photon noise, both in units
of full scale). The radiance ``L`` is the weighted least-squares slope over the
*usable* exposures (raw value strictly inside ``(low, high)``), with weights
``1 / variance`` evaluated at a first estimate ``L0 = sum(x) / sum(t)`` (the
photon-noise maximum-likelihood estimate), so that noisy low samples do not pull
the weights. ``fit="origin"`` fits the line through the origin (the sensor's black
level is already subtracted); ``fit="line"`` also fits an intercept (a residual
black offset) where at least two exposures are usable.

Pixels without a usable exposure:
- clipped high in every exposure (the sun): flagged in ``saturated`` and given the
  best lower bound, the largest value / time (the shortest exposure's);
- otherwise (too dark everywhere, or a gap between clipped and dark): the same
  weighted fit over the exposures that are not clipped high.

Radiance is in "full scale per second": a value of 1 means a pixel that reaches full
scale in one second of exposure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from stages.errors import InputError, check_array

FitKind = Literal["origin", "line"]


@dataclass(frozen=True)
class BracketParams:
    """Settings of :func:`merge_brackets` (one camera's ``bracket`` config section).

    Attributes
    ----------
    low : float
        Raw values <= low are below the noise floor (normalised camera values, [0, 1)).
    high : float
        Raw values >= high are clipped ((low, 1]).
    read_noise : float
        Read-noise standard deviation, in full-scale units (quantisation included).
    shot_noise : float
        Photon-noise variance per unit linear value (``var = shot_noise * x``).
    fit : {"origin", "line"}
        Line through the origin, or with an intercept (black offset) where >= 2
        exposures are usable.
    """

    low: float = 0.01
    high: float = 0.95
    read_noise: float = 0.002
    shot_noise: float = 0.002
    fit: FitKind = "origin"

    def __post_init__(self) -> None:
        if not 0.0 <= self.low < self.high <= 1.0:
            raise InputError(f"low/high: expected 0 <= low < high <= 1, got low={self.low}, "
                             f"high={self.high}")
        if not (self.read_noise >= 0.0 and self.shot_noise >= 0.0):
            raise InputError(f"read_noise/shot_noise: expected >= 0, got {self.read_noise}, "
                             f"{self.shot_noise}")
        if self.fit not in ("origin", "line"):
            raise InputError(f"fit: expected 'origin' or 'line', got {self.fit!r}")


@dataclass(frozen=True)
class HdrMerge:
    """Result of :func:`merge_brackets`.

    Attributes
    ----------
    radiance : (H, W, 3) float32
        Linear radiance (full scale per second); NaN only where a channel had no
        finite sample at all.
    saturated : (H, W) bool
        True where some channel was clipped high in every exposure (value is a lower bound).
    n_saturated : int
        Number of saturated pixels.
    n_nonfinite : int
        Number of pixels whose radiance is not finite (no finite input sample).
    n_nonfinite_samples : int
        Number of input samples (exposure, pixel, channel) that were NaN/inf and ignored.
    usable_count : (H, W, 3) uint8
        Number of exposures used for each channel's fit.
    """

    radiance: np.ndarray
    saturated: np.ndarray
    n_saturated: int
    n_nonfinite: int
    n_nonfinite_samples: int
    usable_count: np.ndarray


def _check_response(response) -> np.ndarray:
    """The inverse response as a (K, 3) float64 non-decreasing curve."""
    curve = np.asarray(response, dtype=np.float64)
    if curve.ndim == 1:
        curve = np.repeat(curve[:, None], 3, axis=1)
    if curve.ndim != 2 or curve.shape[1] != 3 or curve.shape[0] < 2:
        raise InputError(f"response: expected shape (K,) or (K, 3) with K >= 2, got {np.shape(response)}")
    if not np.isfinite(curve).all() or np.any(np.diff(curve, axis=0) < 0):
        raise InputError("response: the inverse response must be finite and non-decreasing")
    return np.ascontiguousarray(curve)


def linearise(values: np.ndarray, response: np.ndarray) -> np.ndarray:
    """Apply an inverse camera response curve to normalised camera values.

    Parameters
    ----------
    values : (..., 3) float array, camera values in [0, 1] (clamped).
    response : (K,) or (K, 3) float array
        Inverse response sampled at ``linspace(0, 1, K)`` (colour-hdri's
        ``camera_response_functions`` convention): camera value -> relative exposure.

    Returns
    -------
    (..., 3) float32 linear values (same scale as ``response``), linear interpolation.
    """
    curve = _check_response(response)
    grid = np.linspace(0.0, 1.0, curve.shape[0])
    out = np.empty(np.shape(values), dtype=np.float32)
    for c in range(3):
        out[..., c] = np.interp(values[..., c], grid, curve[:, c])
    return out


def merge_brackets(images: np.ndarray, exposure_times, *, response: np.ndarray | None = None,
                   params: BracketParams = BracketParams()) -> HdrMerge:
    """Merge an exposure bracket into linear radiance (weighted least-squares slope).

    Parameters
    ----------
    images : (E, H, W, 3) float array
        Normalised camera values in [0, 1] (16-bit / 65535, 8-bit / 255, ...), any order.
    exposure_times : (E,) float, seconds, all > 0.
    response : (K,) or (K, 3) array, optional
        Inverse camera response (see :func:`linearise`); None = linear sensor (paper's case).
    params : BracketParams
        Usable raw values lie strictly between ``params.low`` (noise floor) and
        ``params.high`` (clipping), compared before the response is applied; the noise
        model and the line (through the origin or with an intercept).

    Returns
    -------
    HdrMerge
    """
    stack = check_array("images", images, ndim=4, last=3)
    times = np.asarray(exposure_times, dtype=np.float64)
    if times.shape != (stack.shape[0],):
        raise InputError(f"exposure_times: expected shape ({stack.shape[0]},) to match images, "
                         f"got {times.shape}")
    if not np.all(np.isfinite(times) & (times > 0)):
        raise InputError(f"exposure_times: must be finite and > 0 seconds, got {times.tolist()}")
    if stack.dtype.kind != "f":
        raise InputError(f"images: expected normalised float values in [0, 1], got dtype {stack.dtype}")

    raw = np.ascontiguousarray(stack, dtype=np.float32)
    curve = np.zeros((2, 3)) if response is None else _check_response(response)
    e, h, w, _ = raw.shape
    radiance, clipped_all, usable, nonfinite_samples = _merge(
        raw.reshape(e, h * w * 3), times, curve, response is not None, float(params.low),
        float(params.high), float(params.read_noise) ** 2, float(params.shot_noise),
        params.fit == "line")
    radiance = radiance.reshape(h, w, 3)
    saturated = clipped_all.reshape(h, w, 3).any(axis=-1)
    nonfinite = ~np.isfinite(radiance).all(axis=-1)
    return HdrMerge(radiance=radiance, saturated=saturated, n_saturated=int(saturated.sum()),
                    n_nonfinite=int(nonfinite.sum()), n_nonfinite_samples=int(nonfinite_samples),
                    usable_count=usable.reshape(h, w, 3))


@numba.njit(cache=True)
def _merge(raw, times, curve, use_curve, low, high, read_var, shot_noise, with_intercept):
    """Kernel of :func:`merge_brackets` on (E, N) samples, N = pixels x 3 channels.

    Serial on purpose: runners already work in parallel (one capture per task).
    """
    n_exp, n = raw.shape
    radiance = np.empty(n, dtype=np.float32)
    clipped_all = np.zeros(n, dtype=np.bool_)
    usable_count = np.zeros(n, dtype=np.uint8)
    xs = np.empty(n_exp)
    state = np.empty(n_exp, dtype=np.int8)  # 0 NaN, 1 clipped, 2 dark, 3 usable
    last = curve.shape[0] - 1
    bad = 0
    for i in range(n):
        c = i % 3
        n_usable = 0
        n_dark = 0
        n_clipped = 0
        bound = 0.0
        t_usable = 0.0
        x_usable = 0.0
        t_dark = 0.0
        x_dark = 0.0
        for k in range(n_exp):
            v = raw[k, i]
            if not np.isfinite(v):
                state[k] = 0
                bad += 1
                continue
            x = float(v)
            if use_curve:
                pos = min(max(x, 0.0), 1.0) * last
                j = min(int(pos), last - 1)
                f = pos - j
                x = curve[j, c] * (1.0 - f) + curve[j + 1, c] * f
            xs[k] = x
            if v >= high:
                state[k] = 1
                n_clipped += 1
                bound = max(bound, x / times[k])
            elif v > low:
                state[k] = 3
                n_usable += 1
                t_usable += times[k]
                x_usable += x
            else:
                state[k] = 2
                n_dark += 1
                t_dark += times[k]
                x_dark += x
        usable_count[i] = min(n_usable, 255)
        if n_usable + n_dark == 0:
            if n_clipped == 0:
                radiance[i] = np.nan
            else:
                clipped_all[i] = True
                radiance[i] = bound
            continue
        if n_usable > 0:
            need = 3
            first = max(x_usable / t_usable, 0.0)
        else:  # no usable exposure: fall back to the dark ones
            need = 2
            first = max(x_dark / t_dark, 0.0)
        sw = 0.0
        swt = 0.0
        swx = 0.0
        swtt = 0.0
        swtx = 0.0
        m = 0
        for k in range(n_exp):
            if state[k] >= need:
                t = times[k]
                wk = 1.0 / max(read_var + shot_noise * first * t, 1e-12)
                sw += wk
                swt += wk * t
                swx += wk * xs[k]
                swtt += wk * t * t
                swtx += wk * t * xs[k]
                m += 1
        slope = swtx / swtt
        if with_intercept and m >= 2:
            det = sw * swtt - swt * swt
            if det > 1e-12 * sw * swtt:
                slope = (sw * swtx - swt * swx) / det
        radiance[i] = slope
    return radiance, clipped_all, usable_count, bad


#: Debevec & Malik's system has one equation per sample and exposure pair for 256
#: unknown curve values plus one log radiance per sample: N (E - 1) equations are
#: needed to exceed 256 at all. At OpenCV's default of 70 samples and 5 exposures
#: the system is barely over-determined (280 rows), and the recovered curve moved by
#: 5% between OpenCV 4.11, 4.12 and 4.13 (their Debevec weights changed, opencv
#: PR 27270). Four times the bare minimum keeps the answer the same to 1e-4 across
#: those versions.
OVERDETERMINATION = 4


def debevec_samples(n_exposures: int, n_pixels: int) -> int:
    """Pixel samples for a well-posed Debevec calibration of ``n_exposures`` frames.

    ``ceil(OVERDETERMINATION * 256 / (E - 1))``, at least 70 (OpenCV's default) and
    at most the number of pixels.
    """
    wanted = max(70, -(-OVERDETERMINATION * 256 // max(1, n_exposures - 1)))
    return int(min(wanted, n_pixels))


def recover_response(images: np.ndarray, exposure_times, *, method: str = "opencv",
                     samples: int | None = None, smoothing: float = 10.0) -> np.ndarray:
    """Recover an inverse camera response with Debevec & Malik (1997) calibration.

    Parameters
    ----------
    images : (E, H, W, 3) float array of normalised camera values in [0, 1] (8-bit data
        is the method's domain; other data are quantised to 256 levels).
    exposure_times : (E,) seconds.
    method : "opencv" (``cv2.createCalibrateDebevec``) or "colour"
        (``colour_hdri.camera_response_functions_Debevec1997``).
    samples : number of pixel samples (OpenCV: a regular grid of pixels; colour: Grossberg
        histogram samples); None = :func:`debevec_samples` (enough to make the system
        well over-determined).
    smoothing : lambda of the smoothness term.

    Returns
    -------
    (256, 3) float64 inverse response for :func:`merge_brackets` (``response=``),
    made non-decreasing. A Debevec calibration fixes each channel's curve only up
    to a scale; the channels are tied at mid-grey (Debevec's ``g(Z_mid) = 0``,
    the best-constrained part of the curve) and the overall scale maps full scale
    to 1 on average over the channels.
    """
    stack = check_array("images", images, ndim=4, last=3)
    times = np.asarray(exposure_times, dtype=np.float64)
    if times.shape != (stack.shape[0],) or not np.all(times > 0):
        raise InputError(f"exposure_times: expected {stack.shape[0]} positive seconds, got {times.tolist()}")
    codes = np.clip(np.rint(np.nan_to_num(stack, nan=0.0) * 255), 0, 255).astype(np.uint8)
    if samples is None:
        samples = debevec_samples(stack.shape[0], stack.shape[1] * stack.shape[2])
    if method == "opencv":
        import cv2

        calib = cv2.createCalibrateDebevec(samples=samples, lambda_=smoothing, random=False)
        curve = calib.process([np.ascontiguousarray(c) for c in codes], times.astype(np.float32))
        curve = np.asarray(curve, dtype=np.float64).reshape(256, 3)
    elif method == "colour":
        curve = _colour_response(codes, times, samples, smoothing)
    else:
        raise InputError(f"method: expected 'opencv' or 'colour', got {method!r}")
    curve = np.maximum.accumulate(np.maximum(curve, 0.0), axis=0)
    mid = curve[128]
    if not np.all(np.isfinite(curve)) or np.any(mid <= 0):
        raise InputError("images: Debevec calibration failed (bracket without enough variation?)")
    curve = curve / mid
    return curve / curve[-1].mean()


def _colour_response(codes: np.ndarray, times: np.ndarray, samples: int, smoothing: float) -> np.ndarray:
    from colour_hdri import ImageStack, camera_response_functions_Debevec1997
    from colour_hdri.utilities import Image, Metadata

    stack = ImageStack()
    for frame, t in zip(codes, times):
        # N = 1, ISO = 12.5 makes colour-hdri's photometric scale exactly 1 / t.
        stack.append(Image(data=frame.astype(np.float64) / 255.0,
                           metadata=Metadata(f_number=1.0, exposure_time=float(t), iso=12.5)))
    crfs = camera_response_functions_Debevec1997(
        stack, sampling_function_kwargs={"samples": samples}, l_s=smoothing)
    return np.asarray(crfs, dtype=np.float64)
