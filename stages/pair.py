"""Clock offset between the sky and city cameras, and one-to-one pairing by time.

The paper's cameras sat on "two PCs that have approximately synchronized clocks"
(§6). We estimate the offset from the data: the sky's total irradiance and the
city's mean brightness rise and fall together (clouds passing the sun), so the
city series, shifted by the right offset, correlates best with the sky series.

The correlation finds which city frame goes with which sky frame, but sampled every
two minutes it pins the offset only to a few seconds (the peak is a tent whose apex
moves with each frame's timestamp jitter). Where both cameras shoot at the same
instants (the paper's "simultaneously captured" setup), the stamps of the frames the
correlation matched then give the offset directly: their mean difference (trimmed),
with a standard error that shrinks as 1 / sqrt(pairs). ``refine="peak"`` keeps the
correlation peak instead (cameras on independent schedules).

Convention: ``offset_s = city clock - sky clock`` (seconds the city clock is ahead).
A city frame stamped ``c`` was taken when the sky clock read ``c - offset_s``.
Times are float POSIX seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.errors import InputError, check_at_most


#: Upper bounds of the pair settings: what the stage can do in a run (seconds, counts).
PAIR_LIMITS = {"tolerance_s": 86400.0, "search_s": 7 * 86400.0, "offset_override_s": 7 * 86400.0,
               "trend_window_s": 30 * 86400.0, "n_bootstrap": 10_000, "seed": 2**32 - 1}
#: Most offsets on the search grid ((high - low) / step_s).
MAX_SEARCH_STEPS = 1_000_000


@dataclass(frozen=True)
class PairParams:
    """Settings of the pair stage (the ``pairing`` config section).

    Attributes
    ----------
    tolerance_s : float
        Largest time difference of a pair after the offset is applied, seconds (> 0).
    search_s : (lo, hi) float
        Range of clock offsets (city clock minus sky clock) searched, seconds.
    offset_override_s : float or None
        A known offset: skips the estimate.
    step_s : float
        Offset search grid step, seconds (> 0).
    trend_window_s : float
        Slow trend removed before correlating (Gaussian sigma), seconds (> 0).
    refine : {"pairs", "peak"}
        ``pairs``: cameras shoot together, refine from matched stamps; ``peak``:
        independent schedules, keep the correlation peak.
    n_bootstrap : int
        Bootstrap resamples for the offset's uncertainty (0: the grid step).
    seed : int
        Seed of the bootstrap of the offset's uncertainty.
    """

    tolerance_s: float = 30.0
    search_s: tuple[float, float] = (-900.0, 900.0)
    offset_override_s: float | None = None
    step_s: float = 1.0
    trend_window_s: float = 1800.0
    refine: str = "pairs"
    n_bootstrap: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.search_s) != 2 or not self.search_s[0] < self.search_s[1]:
            raise InputError(f"search_s: expected [low, high] with low < high, got {list(self.search_s)}")
        for name in ("tolerance_s", "step_s", "trend_window_s"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if self.refine not in ("pairs", "peak"):
            raise InputError(f"refine: expected 'pairs' or 'peak', got {self.refine!r}")
        if int(self.n_bootstrap) != self.n_bootstrap or self.n_bootstrap < 0:
            raise InputError(f"n_bootstrap: expected an integer >= 0, got {self.n_bootstrap!r}")
        for name, high in PAIR_LIMITS.items():
            check_at_most(name, getattr(self, name), high)
        steps = (self.search_s[1] - self.search_s[0]) / self.step_s
        if steps > MAX_SEARCH_STEPS:
            raise InputError(f"step_s: {self.step_s!r} s makes {steps:.3g} offsets over search_s "
                             f"{list(self.search_s)}, at most {MAX_SEARCH_STEPS} expected; use a coarser step")


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of :func:`estimate_clock_offset`.

    Attributes
    ----------
    offset_s : float
        City clock minus sky clock, seconds.
    uncertainty_s : float
        One standard error of ``offset_s``, seconds.
    method : str
        "pairs" (refined from matched frames' stamps) or "peak" (correlation peak).
    peak_offset_s : float
        The correlation peak, refined by a parabola through it and its neighbours.
    peak_uncertainty_s : float
        Standard deviation of the peak over bootstrap resamples of the sky frames.
    peak_correlation : float
        Pearson correlation of the two high-passed series at ``offset_s``.
    second_correlation : float
        Best correlation more than one frame interval away from the peak (an
        ambiguity check: close to ``peak_correlation`` means an unreliable estimate).
    n_overlap : int
        Number of sky frames compared at the peak.
    offsets_s : (K,) float64
        The searched offset grid.
    correlation : (K,) float64
        Correlation at each searched offset (NaN where too few frames overlap).
    """

    offset_s: float
    uncertainty_s: float
    method: str
    peak_offset_s: float
    peak_uncertainty_s: float
    peak_correlation: float
    second_correlation: float
    n_overlap: int
    offsets_s: np.ndarray
    correlation: np.ndarray


@dataclass(frozen=True)
class Pairing:
    """Result of :func:`pair_by_time`.

    Attributes
    ----------
    pairs : (K, 2) int64
        ``(sky index, city index)`` rows, sorted by sky index.
    unpaired_sky, unpaired_city : (.,) int64 indices without a partner.
    residual_s : (K,) float64
        Corrected city time minus sky time of each pair, seconds.
    """

    pairs: np.ndarray
    unpaired_sky: np.ndarray
    unpaired_city: np.ndarray
    residual_s: np.ndarray


def _check_series(name: str, times, signal) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(times, dtype=np.float64)
    s = np.asarray(signal, dtype=np.float64)
    if t.ndim != 1 or s.shape != t.shape:
        raise InputError(f"{name}: times and signal must be 1-D of equal length, got {t.shape} and {s.shape}")
    if not np.isfinite(t).all():
        raise InputError(f"{name}_times: {int((~np.isfinite(t)).sum())} non-finite timestamps")
    order = np.argsort(t, kind="stable")
    return t[order], s[order]


def highpass_log(times: np.ndarray, signal: np.ndarray, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Log of a positive series minus its Gaussian-smoothed trend, then z-scored.

    Parameters
    ----------
    times : (N,) sorted seconds; signal : (N,) values (non-positive or non-finite ones are dropped).
    window_s : standard deviation of the Gaussian trend, seconds (removes the diurnal cycle).

    Returns
    -------
    times, values : the kept samples' times and their normalised residuals (float64).
    """
    keep = np.isfinite(signal) & (signal > 0)
    t, v = times[keep], np.log(signal[keep])
    if t.size < 3:
        return t, np.zeros_like(t)
    # Trend by Gaussian weights over neighbours within 3 sigma (irregular sampling).
    lo = np.searchsorted(t, t - 3 * window_s)
    hi = np.searchsorted(t, t + 3 * window_s)
    trend = np.empty_like(v)
    for i in range(t.size):
        d = (t[lo[i]:hi[i]] - t[i]) / window_s
        w = np.exp(-0.5 * d * d)
        trend[i] = np.dot(w, v[lo[i]:hi[i]]) / w.sum()
    r = v - trend
    sd = r.std()
    return t, (r - r.mean()) / (sd if sd > 0 else 1.0)


def _interp_with_gaps(tq: np.ndarray, t: np.ndarray, v: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Linear interpolation of (t, v) at tq; NaN outside the data or across gaps > max_gap_s."""
    out = np.interp(tq, t, v)
    j = np.searchsorted(t, tq)
    inside = (j > 0) & (j < t.size)
    jc = np.clip(j, 1, t.size - 1)
    gap = t[jc] - t[jc - 1]
    exact = np.isin(tq, t)
    ok = (inside & (gap <= max_gap_s)) | exact
    return np.where(ok, out, np.nan)


def _correlations(sky_t, sky_v, city_t, city_v, offsets, max_gap_s, min_overlap):
    """Pearson correlation of sky_v with the city series read at sky_t + offset, per offset."""
    corr = np.full(offsets.shape, np.nan)
    count = np.zeros(offsets.shape, dtype=np.int64)
    for k, off in enumerate(offsets):
        c = _interp_with_gaps(sky_t + off, city_t, city_v, max_gap_s)
        ok = np.isfinite(c)
        n = int(ok.sum())
        count[k] = n
        if n < min_overlap:
            continue
        a, b = sky_v[ok] - sky_v[ok].mean(), c[ok] - c[ok].mean()
        den = np.sqrt(np.dot(a, a) * np.dot(b, b))
        corr[k] = np.dot(a, b) / den if den > 0 else np.nan
    return corr, count


def _parabolic_peak(offsets: np.ndarray, corr: np.ndarray, k: int) -> float:
    if 0 < k < offsets.size - 1 and np.isfinite(corr[k - 1:k + 2]).all():
        ym, y0, yp = corr[k - 1], corr[k], corr[k + 1]
        den = ym - 2 * y0 + yp
        if den < 0:
            step = offsets[k + 1] - offsets[k]
            return float(offsets[k] + 0.5 * step * (ym - yp) / den)
    return float(offsets[k])


def estimate_clock_offset(sky_times, sky_signal, city_times, city_signal, *,
                          search_s: tuple[float, float] = (-600.0, 600.0), step_s: float = 1.0,
                          trend_window_s: float = 1800.0, max_gap_s: float | None = None,
                          min_overlap: int = 10, n_bootstrap: int = 50, refine: str = "pairs",
                          trim: float = 0.1, seed: int = 0) -> OffsetEstimate:
    """Estimate ``city clock - sky clock`` by correlating the two brightness series.

    Both series are log-transformed, detrended (Gaussian trend of ``trend_window_s``)
    and normalised; for each offset on a grid of ``step_s`` over ``search_s`` the city
    series is linearly interpolated at the sky times + offset and correlated with the
    sky series; the best offset is refined by a parabola through the peak and its
    two neighbours; its uncertainty is the spread of the refined peak over bootstrap
    resamples of the sky frames. With ``refine="pairs"`` the frames are then paired
    at the peak offset (tolerance: half the median sky interval) and the offset is
    the trimmed mean of the pairs' stamp differences (see the module docstring).

    Parameters
    ----------
    sky_times, city_times : (N,), (M,) float POSIX seconds, each camera's own clock.
    sky_signal : (N,) float, e.g. total irradiance of each sky map (> 0; others ignored).
    city_signal : (M,) float, e.g. mean brightness of each city frame (> 0).
    search_s : (lo, hi) offsets searched, seconds.
    step_s : grid step, seconds.
    trend_window_s : Gaussian sigma of the removed trend, seconds.
    max_gap_s : city samples further apart are not interpolated across; default 3 x
        the median city frame interval.
    min_overlap : fewest compared frames for an offset to count.
    n_bootstrap : bootstrap resamples for the peak's uncertainty (0: step_s).
    refine : "pairs" or "peak".
    trim : fraction cut from each end of the stamp differences before averaging.
    seed : seed of the bootstrap generator.

    Returns
    -------
    OffsetEstimate

    Raises
    ------
    InputError
        If the series are too short or no offset in the range overlaps enough frames.
    """
    if refine not in ("pairs", "peak"):
        raise InputError(f"refine: expected 'pairs' or 'peak', got {refine!r}")
    lo, hi = float(search_s[0]), float(search_s[1])
    if not hi > lo or step_s <= 0:
        raise InputError(f"search_s/step_s: expected lo < hi and step > 0, got {search_s}, {step_s}")
    st, sv = highpass_log(*_check_series("sky", sky_times, sky_signal), trend_window_s)
    ct, cv = highpass_log(*_check_series("city", city_times, city_signal), trend_window_s)
    if st.size < min_overlap or ct.size < min_overlap:
        raise InputError(f"sky/city signals: need at least {min_overlap} positive samples each, "
                         f"got {st.size} sky and {ct.size} city")
    if max_gap_s is None:
        max_gap_s = 3.0 * float(np.median(np.diff(ct)))
    offsets = np.arange(lo, hi + 0.5 * step_s, step_s)
    corr, count = _correlations(st, sv, ct, cv, offsets, max_gap_s, min_overlap)
    if not np.isfinite(corr).any():
        raise InputError(f"search_s: no offset in {search_s} overlaps {min_overlap} frames of both cameras")
    k = int(np.nanargmax(corr))
    offset = _parabolic_peak(offsets, corr, k)

    interval = float(np.median(np.diff(st)))
    far = np.abs(offsets - offsets[k]) > interval
    second = float(np.nanmax(corr[far])) if np.isfinite(corr[far]).any() else float("nan")

    peak_unc = _bootstrap_peak(st, sv, ct, cv, offsets, k, interval, step_s, max_gap_s,
                               min_overlap, n_bootstrap, seed)
    result = dict(offset_s=offset, uncertainty_s=peak_unc, method="peak", peak_offset_s=offset,
                  peak_uncertainty_s=peak_unc, peak_correlation=float(corr[k]),
                  second_correlation=second, n_overlap=int(count[k]), offsets_s=offsets,
                  correlation=corr)
    if refine == "pairs":
        sky_t = np.asarray(sky_times, dtype=np.float64)
        city_t = np.asarray(city_times, dtype=np.float64)
        pairing = pair_by_time(sky_t, city_t, offset, 0.5 * interval)
        if len(pairing.pairs) >= min_overlap:
            d = np.sort(city_t[pairing.pairs[:, 1]] - sky_t[pairing.pairs[:, 0]])
            cut = int(trim * d.size)
            core = d[cut:d.size - cut]
            result.update(offset_s=float(core.mean()), method="pairs",
                          uncertainty_s=float(d.std(ddof=1) / np.sqrt(d.size)))
    return OffsetEstimate(**result)


def _bootstrap_peak(st, sv, ct, cv, offsets, k, interval, step_s, max_gap_s, min_overlap,
                    n_bootstrap, seed) -> float:
    """Spread of the correlation peak over bootstrap resamples of the sky frames."""
    if n_bootstrap <= 0:
        return float(step_s)
    rng = np.random.default_rng(seed)
    # The refined peak moves by seconds: +-100 steps (at most one frame interval) is ample.
    local = offsets[np.abs(offsets - offsets[k]) <= max(min(interval, 100 * step_s), 5 * step_s)]
    peaks = []
    for _ in range(n_bootstrap):
        idx = np.sort(rng.integers(0, st.size, st.size))
        c, _ = _correlations(st[idx], sv[idx], ct, cv, local, max_gap_s, min_overlap)
        if np.isfinite(c).any():
            peaks.append(_parabolic_peak(local, c, int(np.nanargmax(c))))
    if len(peaks) < 2:
        return float(step_s)
    return max(float(np.std(peaks)), step_s / np.sqrt(12.0))


def pair_by_time(sky_times, city_times, offset_s: float, tolerance_s: float) -> Pairing:
    """Pair sky and city frames one-to-one by corrected timestamp.

    City times are corrected to the sky clock (``city - offset_s``); every candidate
    pair within ``tolerance_s`` is considered, closest first, and accepted when
    neither frame is taken yet (greedy by closeness; optimal whenever the tolerance
    is below half the frame interval, as then each frame has at most one candidate).

    Parameters
    ----------
    sky_times : (N,) float POSIX seconds (sky clock).
    city_times : (M,) float POSIX seconds (city clock).
    offset_s : city clock - sky clock, seconds (estimated or configured).
    tolerance_s : largest accepted |time difference|, seconds.

    Returns
    -------
    Pairing (indices refer to the input order).
    """
    s = np.asarray(sky_times, dtype=np.float64)
    c = np.asarray(city_times, dtype=np.float64)
    if s.ndim != 1 or c.ndim != 1:
        raise InputError(f"sky_times/city_times: expected 1-D arrays, got {s.shape} and {c.shape}")
    if not (np.isfinite(s).all() and np.isfinite(c).all()):
        raise InputError("sky_times/city_times: timestamps must be finite")
    if not tolerance_s >= 0 or not np.isfinite(offset_s):
        raise InputError(f"tolerance_s/offset_s: expected tolerance >= 0 and a finite offset, "
                         f"got {tolerance_s}, {offset_s}")
    cc = c - offset_s
    order = np.argsort(cc, kind="stable")
    sorted_c = cc[order]
    lo = np.searchsorted(sorted_c, s - tolerance_s, side="left")
    hi = np.searchsorted(sorted_c, s + tolerance_s, side="right")
    counts = hi - lo
    sky_idx = np.repeat(np.arange(s.size), counts)
    pos = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if counts.sum() else np.zeros(0, np.int64)
    city_idx = order[pos.astype(np.int64)]
    diff = cc[city_idx] - s[sky_idx]
    rank = np.lexsort((city_idx, sky_idx, np.abs(diff)))
    sky_used = np.zeros(s.size, dtype=bool)
    city_used = np.zeros(c.size, dtype=bool)
    chosen = []
    for r in rank:
        i, j = sky_idx[r], city_idx[r]
        if not sky_used[i] and not city_used[j]:
            sky_used[i] = city_used[j] = True
            chosen.append(r)
    chosen = np.asarray(sorted(chosen, key=lambda r: sky_idx[r]), dtype=np.int64)
    pairs = np.stack([sky_idx[chosen], city_idx[chosen]], axis=1).astype(np.int64).reshape(-1, 2)
    return Pairing(pairs=pairs, unpaired_sky=np.flatnonzero(~sky_used),
                   unpaired_city=np.flatnonzero(~city_used), residual_s=diff[chosen])
