"""Errors of relit frames against photographs, and how they are summarised.

What a user reads about a field is its error on frames the fit did not see, over
the pixels the fit covers: a pixel the fit mask leaves out (directly visible sky,
a clipped pixel) is predicted black on purpose and says nothing about the model.
Frames are grouped by how much of their light comes from the sun, because the
sun is where models of outdoor transport fail.
"""

from __future__ import annotations

import math

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import directions, solid_angles
from stages.relight import relighter

#: A frame is sun-dominated when at least this share of its light comes from the sun.
SUN_DOMINATED = 0.5
#: ... and overcast when at most this share does.
OVERCAST = 0.05
#: Half-angle (degrees) of the cone around the brightest map pixel counted as the sun.
SUN_CONE_DEG = 3.0


def _paired(actual: np.ndarray, predicted: np.ndarray, mask: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Checked frames as (F, pixels * 3) float64, the mask's pixels only."""
    a = check_array("actual", actual, ndim=4, last=3, finite=True)
    p = check_array("predicted", predicted, ndim=4, last=3, finite=True)
    if a.shape != p.shape:
        raise InputError(f"predicted: expected shape {a.shape} like actual, got {p.shape}")
    if mask is not None:
        mask = check_array("mask", mask, ndim=2).astype(bool)
        if mask.shape != a.shape[1:3]:
            raise InputError(f"mask: expected shape {a.shape[1:3]}, got {mask.shape}")
        a, p = a[:, mask], p[:, mask]
    return (a.reshape(a.shape[0], -1).astype(np.float64),
            p.reshape(p.shape[0], -1).astype(np.float64))


def relative_rms(actual: np.ndarray, predicted: np.ndarray, mask: np.ndarray | None = None
                 ) -> np.ndarray:
    """Image-level relative RMS error of each frame: ``||predicted - actual|| / ||actual||``.

    Parameters
    ----------
    actual, predicted : (F, H, W, 3) float, linear radiance, finite.
    mask : (H, W) bool, optional; True = the pixel counts (default every pixel).

    Returns
    -------
    (F,) float64; inf where a frame's actual pixels are all zero and the prediction is not.
    """
    a, p = _paired(actual, predicted, mask)
    return relative_rms_from_sums(np.sum((p - a) ** 2, axis=1), np.sum(a ** 2, axis=1))


def relative_rms_from_sums(diff: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """:func:`relative_rms` from per-frame sums over the pixels: ``sqrt(diff / ref)`` with
    ``diff`` (F,) the squared residuals and ``ref`` (F,) the squared actual values (sums
    over disjoint tiles add up, so a field scored tile by tile gives the same numbers)."""
    diff, ref = np.asarray(diff, np.float64), np.asarray(ref, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.sqrt(diff / ref)
    out[(ref == 0) & (diff == 0)] = 0.0
    out[(ref == 0) & (diff > 0)] = np.inf
    return out


def errors_from_sums(diff: np.ndarray, ref: np.ndarray, values: int) -> tuple[np.ndarray, np.ndarray]:
    """``(relative RMS, MSE)`` per frame, as :func:`relit_errors`, from the per-frame sums
    of :func:`relative_rms_from_sums` over ``values`` compared values (pixels x channels)."""
    mse = np.asarray(diff, np.float64) / values if values else np.full(len(diff), np.nan)
    return relative_rms_from_sums(diff, ref), mse


def mean_squared_error(actual: np.ndarray, predicted: np.ndarray, mask: np.ndarray | None = None
                       ) -> np.ndarray:
    """(F,) float64 mean squared error of each frame over its (masked) pixels and channels."""
    a, p = _paired(actual, predicted, mask)
    if a.shape[1] == 0:
        raise InputError("mask: no pixel left to compare")
    return np.mean((p - a) ** 2, axis=1)


def psnr_db(mse: float, peak: float) -> float:
    """PSNR in dB of one frame: ``10 log10(peak^2 / mse)`` (:func:`frame_metrics`); inf when exact."""
    return 10 * math.log10(peak ** 2 / mse) if mse > 0 and peak > 0 else math.inf


def pooled_psnr_db(mse, peak) -> float | None:
    """PSNR in dB of frames of equal pixel count from their pooled squared error:
    ``10 log10(mean(peak^2) / mean(mse))``, the ratio of the summed squared peaks to the
    summed squared errors; None when there is no frame, inf when exact.

    A pooled group's value lies between those of the parts it pools (a ratio of sums lies
    between the parts' ratios), so "all" never reads better than every one of its groups;
    with one peak for every frame it is ``10 log10(peak^2 / mean(mse))``.
    """
    mse, peak = np.asarray(mse, dtype=np.float64), np.asarray(peak, dtype=np.float64)
    if mse.size == 0:
        return None
    return psnr_db(float(mse.mean()), math.sqrt(float(np.mean(peak ** 2))))


def relit_errors(field, lights: np.ndarray, images: np.ndarray, mask: np.ndarray | None = None, *,
                 batch: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Relight a field (either model) under ``lights`` and score it against ``images``.

    Parameters
    ----------
    field : KernelField or SmoothField.
    lights : (F, h, 2h, 3) float lat-long maps of the field's map size.
    images : (F, H, W, 3) float, the photographs under them.
    mask : (H, W) bool, optional; the pixels that count.
    batch : frames relit per pass.

    Returns
    -------
    ``(relative RMS, MSE)``, (F,) float64 each.
    """
    relight = relighter(field, batch=batch)
    rel, mse = [], []
    for i in range(0, len(lights), batch):
        predicted = relight(lights[i:i + batch])
        rel.append(relative_rms(images[i:i + batch], predicted, mask))
        mse.append(mean_squared_error(images[i:i + batch], predicted, mask))
    return (np.concatenate(rel), np.concatenate(mse)) if rel else (np.zeros(0), np.zeros(0))


def sun_share(lights: np.ndarray) -> np.ndarray:
    """Share of each map's light (radiance x solid angle, mean of RGB) within
    :data:`SUN_CONE_DEG` of its brightest pixel.

    Parameters
    ----------
    lights : (F, h, 2h, 3) float lat-long maps (docs/CONVENTIONS.md convention), linear radiance.

    Returns
    -------
    (F,) float64 in [0, 1]; 0 for a black map.
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    h = lights.shape[1]
    omega = solid_angles(h)[:, None]
    power = lights.mean(axis=-1, dtype=np.float64) * omega          # (F, h, w)
    dirs = directions(h).reshape(-1, 3)
    cos_cone = math.cos(math.radians(SUN_CONE_DEG))
    out = np.zeros(lights.shape[0])
    radiance = lights.mean(axis=-1).reshape(lights.shape[0], -1)
    for f in range(lights.shape[0]):
        total = power[f].sum()
        if total <= 0:
            continue
        sun = dirs[int(np.argmax(radiance[f]))]
        near = (dirs @ sun) >= cos_cone
        out[f] = power[f].reshape(-1)[near].sum() / total
    return np.clip(out, 0.0, 1.0)


def sun_groups(share: np.ndarray) -> list[str]:
    """"sun" (>= :data:`SUN_DOMINATED`), "overcast" (<= :data:`OVERCAST`) or "mixed" per frame."""
    return ["sun" if s >= SUN_DOMINATED else "overcast" if s <= OVERCAST else "mixed"
            for s in np.asarray(share, dtype=np.float64)]


def spread(values) -> dict[str, float | int | None]:
    """Median and quartiles of finite values: ``{count, median, q1, q3}`` (None when empty)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"count": 0, "median": None, "q1": None, "q3": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"count": int(v.size), "median": float(med), "q1": float(q1), "q3": float(q3)}


def error_line(values: dict) -> str:
    """``smooth model: training error 0.05, held-out 0.08 [0.06-0.11] over 12 frames ...``
    from a fit record (``model``, ``training_error`` and ``held_out_error`` as :func:`spread`)."""
    train, held = values.get("training_error") or {}, values.get("held_out_error") or {}

    def fmt(d: dict) -> str:
        return "n/a" if d.get("median") is None else f"{d['median']:.3g}"

    text = f"{values.get('model', 'kernels')} model: training error {fmt(train)}"
    if held.get("median") is None:
        return text + ", no held-out frames"
    return (text + f", held-out {fmt(held)} [{held['q1']:.3g}-{held['q3']:.3g}] over "
            f"{held['count']} frames (image relative RMS over fitted pixels, median [quartiles])")


def frame_metrics(actual: np.ndarray, predicted: np.ndarray, *,
                  mask: np.ndarray | None = None) -> dict[str, float]:
    """Error of a predicted (relit) frame against the actual photograph.

    ``relative_rms = ||predicted - actual|| / ||actual||`` over the (masked) pixels and
    the three channels; ``psnr_db = 10 log10(peak^2 / MSE)`` with ``peak`` the
    actual frame's maximum (an HDR frame has no fixed white).

    Parameters
    ----------
    actual, predicted : (H, W, 3) linear radiance, finite.
    mask : (H, W) bool, optional; True = pixel counts.

    Returns
    -------
    dict with ``relative_rms``, ``psnr_db`` (inf for a perfect prediction), ``rmse``,
    ``peak`` and ``pixels`` (number of pixels compared).
    """
    a = check_array("actual", actual, ndim=3, last=3, finite=True).astype(np.float64)
    p = check_array("predicted", predicted, ndim=3, last=3, finite=True).astype(np.float64)
    if a.shape != p.shape:
        raise InputError(f"predicted: expected shape {a.shape} like actual, got {p.shape}")
    if mask is not None:
        m = check_array("mask", mask, ndim=2)
        if m.shape != a.shape[:2]:
            raise InputError(f"mask: expected shape {a.shape[:2]}, got {m.shape}")
        a, p = a[m.astype(bool)], p[m.astype(bool)]
    if a.size == 0:
        raise InputError("mask: no pixel left to compare")
    diff2 = float(np.sum((p - a) ** 2))
    ref2 = float(np.sum(a ** 2))
    mse = diff2 / a.size
    peak = float(a.max())
    return {
        "relative_rms": math.sqrt(diff2 / ref2) if ref2 > 0 else (0.0 if diff2 == 0 else math.inf),
        "psnr_db": psnr_db(mse, peak),
        "rmse": math.sqrt(mse),
        "peak": peak,
        "pixels": int(a.size // 3),
    }

def error_map(actual: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Per-pixel error ``||predicted - actual||_RGB / RMS(actual)``, shape (H, W) float64.

    The mean of its square is ``relative_rms ** 2`` of :func:`frame_metrics` (unmasked).
    """
    a = np.asarray(actual, dtype=np.float64)
    p = np.asarray(predicted, dtype=np.float64)
    ref = math.sqrt(float(np.mean(np.sum(a ** 2, axis=-1))))
    return np.sqrt(np.sum((p - a) ** 2, axis=-1)) / (ref if ref > 0 else 1.0)
