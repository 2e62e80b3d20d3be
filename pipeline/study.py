"""The report's validation studies (paper §7): error against training frames, speed against error.

Both refit the field on a centred crop of the city image, in this process, with
:func:`stages.fit.fit_field` (and :func:`stages.smooth.fit_smooth` for the smooth
series), relight the crop under the held-out skies and score it with
:func:`stages.metrics.relit_errors` (image relative RMS over the crop's fitted pixels;
median and quartiles over the held-out frames).
The training and held-out pairs are the run's own (the fit runner's split).

- :func:`training_curve` (Figure 7): the run's fit settings, with and without spatial
  correction, on training subsets of increasing size, evenly spaced in time (a
  seeded phase); the largest subset is every training pair.
- :func:`speed_error`: the run's fit with K, split strategy and tolerance changed, on
  every training pair: wall time, held-out error, kernels per pixel.

A fit both studies need (the run's own settings on every training pair) runs once.

- :func:`model_comparison`: the paper's kernels and the shared smooth model
  (:mod:`stages.smooth`) fitted on the same crop and training frames, scored on the
  same held-out frames (split by sun share), with fit time, bytes per pixel and
  relighting speed (one frame, and a batch).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.atomic import atomic_write_text
from pipeline.digests import array_digest, text_digest

from stages.errors import InputError, check_array
from stages.fit import FitParams, auto_mask
from stages.field import KernelField
from stages.metrics import relative_rms, relit_errors, spread, sun_groups, sun_share
from stages.relight import relighter
from stages.smooth import SmoothParams
from stages.transport import model_of

log = logging.getLogger(__name__)

__all__ = ["StudyData", "KeptNumbers", "CropFits", "centre_crop", "crop_study_data", "study_data",
           "training_subset",
           "training_counts", "held_out_error", "training_curve", "speed_error", "run_study",
           "model_comparison"]
#: Repeats of the relighting timings (median).
RELIGHT_REPEATS = 5


@dataclass(frozen=True)
class StudyData:
    """The arrays both studies fit and score.

    Attributes
    ----------
    lights : (N, h, 2h, 3) float32 training sky maps, in time order.
    images : (N, H, W, 3) float32 training city crops.
    held_lights : (F, h, 2h, 3) float32 held-out sky maps.
    held_images : (F, H, W, 3) float32 held-out city crops.
    mask : (H, W) bool, the pixels fitted (:func:`stages.fit.auto_mask` of every training crop,
        as the fit runner masks the whole image).
    window : (row0, row1, col0, col1) of the crop in the city image, half-open.
    """

    lights: np.ndarray
    images: np.ndarray
    held_lights: np.ndarray
    held_images: np.ndarray
    mask: np.ndarray
    window: tuple[int, int, int, int]


def centre_crop(height: int, width: int, size: int) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)`` of the centred ``size x size`` window, clipped to the image."""
    if size < 1:
        raise InputError(f"crop size: expected >= 1 pixel, got {size!r}")
    h, w = min(size, height), min(size, width)
    r0, c0 = (height - h) // 2, (width - w) // 2
    return r0, r0 + h, c0, c0 + w


def crop_study_data(lights: np.ndarray, images: np.ndarray, held_lights: np.ndarray,
                    held_images: np.ndarray, crop_px: int) -> StudyData:
    """Cut the centred crop out of the training and held-out city images.

    Parameters
    ----------
    lights, held_lights : (N, h, 2h, 3) / (F, h, 2h, 3) float sky maps.
    images, held_images : (N, H, W, 3) / (F, H, W, 3) float city images, the same size.
    crop_px : edge of the square crop in city pixels (clipped to the image).
    """
    images = check_array("images", images, ndim=4, last=3)
    held_images = check_array("held_images", held_images, ndim=4, last=3)
    if held_images.shape[1:] != images.shape[1:]:
        raise InputError(f"held_images: expected frames of {images.shape[1:]} like images, "
                         f"got {held_images.shape[1:]}")
    window = centre_crop(images.shape[1], images.shape[2], crop_px)
    r0, r1, c0, c1 = window
    return study_data(lights, images[:, r0:r1, c0:c1], held_lights, held_images[:, r0:r1, c0:c1],
                      window)


def study_data(lights: np.ndarray, crop: np.ndarray, held_lights: np.ndarray,
               held_crop: np.ndarray, window: tuple[int, int, int, int]) -> StudyData:
    """The studies' arrays from crops already cut (e.g. read a frame at a time): (N, h, 2h, 3)
    ``lights``, (N, ch, cw, 3) ``crop`` and the held-out ones, the crop's ``window``."""
    crop = np.ascontiguousarray(check_array("crop", crop, ndim=4, last=3))
    held_crop = np.ascontiguousarray(check_array("held_crop", held_crop, ndim=4, last=3))
    return StudyData(lights=lights, images=crop, held_lights=held_lights, held_images=held_crop,
                     mask=auto_mask(crop), window=tuple(int(v) for v in window))


def training_counts(requested: Sequence[int], available: int) -> list[int]:
    """The requested training-set sizes below ``available``, then ``available`` itself."""
    return sorted({int(n) for n in requested if 0 < n < available} | {int(available)})


def training_subset(total: int, n: int, seed: int) -> np.ndarray:
    """``n`` of ``total`` time-ordered frames, evenly spaced, the phase drawn with ``seed``.

    Returns
    -------
    (n,) int64 increasing indices; ``arange(total)`` when ``n == total``.
    """
    if not 1 <= n <= total:
        raise InputError(f"training frames: expected 1..{total}, got {n!r}")
    phase = np.random.default_rng(seed).uniform()
    return np.floor((np.arange(n) + phase) * (total / n)).astype(np.int64)


def held_out_error(field, held_lights: np.ndarray, held_images: np.ndarray,
                   mask: np.ndarray | None = None) -> dict[str, Any]:
    """Median and quartiles over the held-out frames of the relit crop's relative RMS.

    Parameters
    ----------
    field : KernelField or SmoothField of the crop.
    held_lights : (F, h, 2h, 3) float held-out sky maps.
    held_images : (F, H, W, 3) float the crop photographed under them.
    mask : (H, W) bool, the fitted pixels (the only ones that count); default all.

    Returns
    -------
    :func:`stages.metrics.spread` of the per-frame errors (``count``, ``median``, ``q1``, ``q3``).
    """
    return spread(relit_errors(field, held_lights, held_images, mask)[0])


class KeptNumbers:
    """A folder of finished computations' numbers, one JSON file each, named by a digest of
    what they were computed from, so that a study stopped part way (Ctrl-C) reads them when
    run again instead of computing them again.

    Parameters
    ----------
    folder : where the files go; None keeps nothing (every :meth:`get` computes).
    """

    def __init__(self, folder: Path | None):
        self.folder = folder
        self.reused = 0
        self._used: set[str] = set()

    def get(self, key: str, compute) -> dict[str, Any]:
        """The numbers kept under ``key``, or ``compute()``'s (then kept)."""
        if self.folder is None:
            return compute()
        path = self.folder / f"{text_digest(key)[:24]}.json"
        self._used.add(path.name)
        if path.is_file():
            try:
                got = json.loads(path.read_text(encoding="utf-8"))
                self.reused += 1
                return got
            except (OSError, ValueError):
                log.warning("study: %s unreadable, computing it again", path)
        got = compute()
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(got))
        return got

    def forget_others(self) -> None:
        """Delete the kept numbers not asked for since this object was made (older crops or
        settings)."""
        if self.folder is None or not self.folder.is_dir():
            return
        for path in self.folder.glob("*.json"):
            if path.name not in self._used:
                path.unlink(missing_ok=True)


def _data_key(data: StudyData) -> str:
    """Digest of the crop's frames and mask (part of every kept number's key)."""
    return array_digest(data.lights, data.images, data.held_lights, data.held_images, data.mask)


def _params_key(params: FitParams | SmoothParams) -> str:
    return json.dumps([type(params).__name__, dataclasses.asdict(params)], sort_keys=True,
                      default=str)


class CropFits:
    """Fits of a study's crop, by (params, training indices), each run, timed and scored once.

    :meth:`get` returns ``{"fit_s", "fit_ms_per_pixel", "relative_rms", "q1", "q3",
    "kernels_per_pixel"}`` (held-out median and quartiles over frames, fitted pixels only)
    for kernel settings, and the same without ``kernels_per_pixel`` for smooth ones.

    Parameters
    ----------
    data : the crop's frames.
    kept : where finished fits are kept for a rerun (:class:`KeptNumbers`), optional.
    progress : a tqdm-like bar advanced by one per fit (fitted or reused), optional.
    """

    def __init__(self, data: StudyData, *, kept: KeptNumbers | None = None, progress=None):
        self.data = data
        self.kept = kept or KeptNumbers(None)
        self.progress = progress
        self._data_key = _data_key(data) if self.kept.folder is not None else ""
        self._done: dict[tuple, dict[str, Any]] = {}

    def __len__(self) -> int:
        """Number of distinct fits asked for so far (fitted or reused)."""
        return len(self._done)

    def get(self, params: FitParams | SmoothParams, idx: np.ndarray) -> dict[str, Any]:
        key = (params, idx.tobytes())
        if key not in self._done:
            self._done[key] = self.kept.get(self._data_key + _params_key(params) + idx.tobytes().hex(),
                                            lambda: self._fit(params, idx))
            if self.progress is not None:
                self.progress.update(1)
        return self._done[key]

    def _fit(self, params: FitParams | SmoothParams, idx: np.ndarray) -> dict[str, Any]:
        """Fit, time and score one setting on the training frames ``idx``; one log line."""
        d = self.data
        start = time.perf_counter()
        field = model_of(params).fit_field(d.lights[idx], d.images[idx], params, mask=d.mask)
        seconds = time.perf_counter() - start
        pixels = int(d.mask.sum())
        err = held_out_error(field, d.held_lights, d.held_images, d.mask)
        got = {"fit_s": seconds, "fit_ms_per_pixel": 1e3 * seconds / max(1, pixels),
               "relative_rms": err["median"], "q1": err["q1"], "q3": err["q3"]}
        if isinstance(field, KernelField):
            got["kernels_per_pixel"] = field.n_kernels / max(1, pixels)
        log.info("study: %s on %d training frames: fitted in %.1f s, held-out median %.4g",
                 _setting_name(params), len(idx), seconds, got["relative_rms"])
        return got


def _setting_name(params: FitParams | SmoothParams) -> str:
    """A fit setting in a few words, for log lines."""
    if isinstance(params, SmoothParams):
        return f"smooth rank {params.rank}"
    return _label(params) + ("" if params.spatial_correction else " without correction")


def training_curve(fits: CropFits, params: FitParams, counts: Sequence[int],
                   seed: int, smooth_params: SmoothParams | None = None) -> dict[str, list]:
    """Held-out error against the number of training frames (paper Figure 7).

    Returns
    -------
    ``{"frames": [n, ...], "with_correction": [...], "without_correction": [...]}``
    (median held-out relative RMS over the fitted pixels), each with ``<key>_q1`` and
    ``<key>_q3`` quartiles beside it, and a ``smooth`` series when ``smooth_params`` is
    given: the form :func:`pipeline.report.build_report` takes.
    """
    total = fits.data.lights.shape[0]
    frames = training_counts(counts, total)
    series = {"without_correction": dataclasses.replace(params, spatial_correction=False),
              "with_correction": dataclasses.replace(params, spatial_correction=True)}
    if smooth_params is not None:
        series["smooth"] = smooth_params
    curve: dict[str, list] = {"frames": frames}
    for key in series:
        curve.update({key: [], f"{key}_q1": [], f"{key}_q3": []})
    for n in frames:
        idx = training_subset(total, n, seed)
        for key, p in series.items():
            got = fits.get(p, idx)
            curve[key].append(got["relative_rms"])
            curve[f"{key}_q1"].append(got["q1"])
            curve[f"{key}_q3"].append(got["q3"])
    return curve


def _label(p: FitParams) -> str:
    return f"K={p.kernels} {p.split}" + (f" tol={p.tolerance:g}" if p.tolerance > 0 else "")


def speed_error(fits: CropFits, params: FitParams,
                settings: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Fit time and held-out error of the run's fit with each setting's changes, all frames.

    Parameters
    ----------
    settings : FitParams field overrides, e.g. ``{"kernels": 5, "split": "exhaustive"}``.

    Returns
    -------
    One row per setting: ``label``, ``kernels``, ``split``, ``tolerance``, ``fit_s``
    (wall time of the crop's fit), ``fit_ms_per_pixel`` (per fitted pixel),
    ``relative_rms``, ``kernels_per_pixel``.
    """
    idx = np.arange(fits.data.lights.shape[0])
    rows = []
    for s in settings:
        p = dataclasses.replace(params, **dict(s))
        rows.append({"label": _label(p), "kernels": p.kernels, "split": p.split,
                     "tolerance": p.tolerance, **fits.get(p, idx)})
    return rows


def run_study(data: StudyData, params: FitParams, *, training_frames: Sequence[int],
              settings: Sequence[Mapping[str, Any]], seed: int = 0,
              smooth_params: SmoothParams | None = None, kept: KeptNumbers | None = None,
              progress=None) -> dict[str, Any]:
    """Both studies on one crop.

    Parameters
    ----------
    data : the crop's frames (:func:`crop_study_data`).
    params : the run's kernel fit settings.
    training_frames, settings, seed, smooth_params : see :func:`training_curve` and
        :func:`speed_error`.
    kept, progress : see :class:`CropFits` (finished fits kept for a rerun; a bar).

    Returns
    -------
    ``{"training_curve": ..., "speed_error": ..., "facts": {...}}``: the first two as
    :func:`training_curve` and :func:`speed_error` return them; ``facts``: the crop
    window, fitted pixels, training and held-out frame counts, the study's seconds.
    """
    if data.held_images.shape[0] == 0:
        raise InputError("study: no held-out frames to score (fit.holdout_pairs is 0?)")
    start = time.perf_counter()
    fits = CropFits(data, kept=kept, progress=progress)
    reused_before = fits.kept.reused
    curve = training_curve(fits, params, training_frames, seed, smooth_params)
    speed = speed_error(fits, params, settings)
    facts = {"crop": list(data.window), "pixels_fitted": int(data.mask.sum()),
             "training_frames": int(data.lights.shape[0]),
             "held_out_frames": int(data.held_images.shape[0]), "seed": seed,
             "fits": len(fits), "fits_reused": fits.kept.reused - reused_before,
             "seconds": round(time.perf_counter() - start, 3)}
    log.info("study on %s: %s; speed: %s", facts, curve,
             [(r["label"], round(r["fit_s"], 3), round(r["relative_rms"], 4)) for r in speed])
    return {"training_curve": curve, "speed_error": speed, "facts": facts}


def _median_ms(fn, repeats: int = RELIGHT_REPEATS) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def _model_row(data: StudyData, params: Any, groups: np.ndarray | None) -> dict[str, Any]:
    """One row of :func:`model_comparison`: fit the model of ``params`` on the crop, score and
    time it."""
    model = model_of(params)
    log.info("study: fitting the %s model for the models side by side", model.name)
    labels = sun_groups(sun_share(data.held_lights))
    pixels = max(1, int(data.mask.sum()))
    start = time.perf_counter()
    field = model.fit_field(data.lights, data.images, params, mask=data.mask, groups=groups)
    fit_s = time.perf_counter() - start
    relight = relighter(field)
    err = relative_rms(data.held_images, relight(data.held_lights), data.mask)
    one = data.held_lights[:1]
    relight(one)  # first call: plan, caches
    return {"model": model.name, "held_out": spread(err),
            **{g: spread(err[[lab == g for lab in labels]]) for g in ("sun", "mixed", "overcast")},
            "fit_s": round(fit_s, 3), "bytes_per_pixel": round(field.nbytes() / pixels, 1),
            "relight_ms_single": round(_median_ms(lambda: relight(one)), 3),
            "relight_ms_batched": round(_median_ms(lambda: relight(data.held_lights))
                                        / len(data.held_lights), 3)}


def model_comparison(data: StudyData, params: Sequence[Any], *,
                     groups: np.ndarray | None = None,
                     kept: KeptNumbers | None = None) -> list[dict[str, Any]]:
    """The models on the crop: held-out error by sun share, fit time, size, relight speed.

    Parameters
    ----------
    data : the crop's training and held-out frames.
    params : the settings of each model compared (a model's parameter type names it), in
        the rows' order.
    groups : (N,) int day of each training frame (the smooth model's cross-validation).
    kept : where each model's finished row is kept for a rerun (:class:`KeptNumbers`), optional.

    Returns
    -------
    One row per model: ``model``, ``held_out`` (:func:`stages.metrics.spread` of the
    per-frame relative RMS over the crop's fitted pixels), ``sun`` / ``mixed`` /
    ``overcast`` (the same per group), ``fit_s``, ``bytes_per_pixel``,
    ``relight_ms_single`` (one frame, median of :data:`RELIGHT_REPEATS`) and
    ``relight_ms_batched`` (per frame, all held-out frames in one call).
    """
    kept = kept or KeptNumbers(None)
    base = _data_key(data) + array_digest(groups) if kept.folder is not None else ""
    rows = []
    for setting in params:
        rows.append(kept.get(base + "models side by side" + _params_key(setting),
                             lambda p=setting: _model_row(data, p, groups)))
    log.info("model comparison on the crop: %s", [(r["model"], r["held_out"]["median"]) for r in rows])
    return rows
