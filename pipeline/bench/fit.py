"""``relume bench fit``: kernel-fit speed, memory and relit error, side by side.

Scene: the exact-transport scene (:mod:`stages.synthetic.transport`), lit by
procedural skies over a site (:mod:`stages.synthetic.sky`: realistic sun 1e5 x the
sky, 0.53 degree, on its daily path, drifting clouds), training frames at seeded
daylight instants over 40 days. Held out: other skies (other days), split into
sun-dominated (sun visible) and overcast frames, plus the four CC0 HDR maps
rotated in azimuth (natural). Error: relative RMS of the relit image against the
exact relit truth, per frame, averaged over the frames of a group.

Rows:
- fit settings on the whole image (time: median of ``--repeats``; us/pixel wall;
  peak: the fit's traced allocations, process peak RSS at the end);
- the direct transcription (``stages.fit.reference``: Python loop, dense A,
  scipy NNLS per candidate and channel) against the engine on the same pixels in
  the same run, both on one thread: the per-core speed ratio and layout agreement;
- ``exhaustive`` against ``energy`` on a crop (exhaustive is O(K^2));
- error against the number of training maps on the crop;
- the smooth shared model (issue 10) side by side with the paper's kernels and a fixed
  grid of cells fitted by NNLS with the same frame weights (``median_norm``), on the
  same held-out lights plus vertical and horizontal white bars: fit time, bytes per
  pixel, relit error as median over lights of the image relative RMS and "typical"
  (median over pixels of the pixel's relative error over the group's lights); then
  speed against error as r and lambda change, and render speed;
- both with the prior across pixels off (``neighbours`` 0, issue 21), side by side;
- the same models on the path-traced validation scene (:mod:`pipeline.validation_scene`,
  printed always, alone with ``--only-pathtraced``): smooth (lambda by leave-one-day-out
  CV, then fixed lambdas), the paper's kernels with and without spatial correction, and
  fixed-grid NNLS, fitted and scored over the scene's mask against the path tracer's
  test images, with each group's noise floor (the images' own noise).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
import tracemalloc
from collections.abc import Iterator
from dataclasses import replace

import numba
import numpy as np

from pipeline.bench import description, floors
from pipeline.imageio import read_image
from pipeline.shipped import SHIPPED_MAPS, shipped_map
from pipeline.validation_scene import TEST_GROUPS, ValidationScene, load_validation_scene
from stages.field import KernelField
from stages.fit import FitParams, fit_field
from stages.fit.reference import reference_fit_prepared
from stages.fit.subdivision import dense_to_field, fit_tile, prepare, subdivide
from stages.fit.weighting import frame_weights
from stages.latlong import resample_latlong, rotate_azimuth, solid_angles
from stages.lights import sliding_bars
from stages.relight import relighter, render_batch
from stages.sat import corner_major_sat
from stages import threads
from stages.solar import solar_position
from stages.synthetic.sky import SkyParams, sky_sequence, sun_solid_angle
from stages.smooth import (SmoothParams, cell_grid, fit_smooth, frame_weights as smooth_frame_weights,
                           image_gram, render_smooth, render_smooth_batch)
from stages.synthetic.transport import KIND_NAMES, make_scene

SITE = (42.36, -71.06)
DAY0 = 1717200000.0          # 2024-06-01 00:00 UTC
SWEEP = (25, 50, 75, 100, 150)
HELD_OUT_SKIES = 200   # procedural held-out skies (about 6% sun-dominated)
SUN_DOMINATED = 0.5   # held-out sky with at least this share of its energy in the sun disk
OVERCAST = 0.05       # ... at most this share
NEXT_DAY_SKIES = 40   # held-out skies of the three days right after the training days
BAR_POSITIONS = 16    # vertical white bars (35 degrees wide); horizontal bars: half as many
NNLS_GRIDS = ((16, 8), (32, 8))   # fixed cell grids (columns x rows, upper hemisphere)
SMOOTH_RANKS = (10, 25, 50, 100)  # r of the speed-against-error sweep
PT_LAMBDAS = (0.01, 0.1, 1.0)     # fixed lambdas of the smooth model on the path-traced scene
RENDER_FRAMES = 32    # frames of the batched render-speed measurement


def _daylight_times(n: int, days: tuple[int, int], seed: int) -> np.ndarray:
    """n seeded instants with the sun above 3 degrees, on days [d0, d1) after DAY0."""
    rng = np.random.default_rng(seed)
    out = np.empty(0)
    while len(out) < n:
        t = DAY0 + rng.uniform(days[0], days[1], 4 * n) * 86400.0
        elevation, _ = solar_position(t, *SITE)
        out = np.concatenate([out, t[elevation > np.deg2rad(3.0)]])
    return np.sort(out[:n])


def _sun_share(sky) -> np.ndarray:
    """(N,) fraction of each map's energy (solid-angle weighted, mean of RGB) in the sun."""
    omega = solid_angles(sky.maps.shape[1])
    total = (sky.maps.astype(np.float64) * omega[None, :, None, None]).sum(axis=(1, 2)).mean(-1)
    sun = sky.sun_disk_radiance.mean(-1) * sun_solid_angle(SkyParams().sun_diameter_deg)
    return np.where(sky.sun_elevation > 0, sun, 0.0) / np.maximum(total, 1e-300)


def _test_lights(map_height: int, n_sky: int, seed: int):
    sky = sky_sequence(_daylight_times(n_sky, (60, 80), seed + 1), *SITE, map_height, seed=seed + 1)
    natural = []
    rng = np.random.default_rng(seed)
    for name in SHIPPED_MAPS:
        latlong, _ = read_image(shipped_map(name))
        natural.append(rotate_azimuth(resample_latlong(latlong, map_height), rng.uniform(0, 360)))
    lights = np.concatenate([sky.maps, np.stack(natural)]).astype(np.float32)
    share = _sun_share(sky)
    groups = {"sun": np.flatnonzero(share >= SUN_DOMINATED),
              "mixed": np.flatnonzero((share > OVERCAST) & (share < SUN_DOMINATED)),
              "overcast": np.flatnonzero(share <= OVERCAST),
              "natural": np.arange(n_sky, n_sky + len(natural))}
    return lights, groups


def _relit_chunks(field: KernelField, lights, truth, crop=None, chunk: int = 16):
    """(frames slice, relit (n, H, W, 3) float64, truth float64) over chunks of the
    held-out lights: a full-size relit stack in float64 would take gigabytes."""
    for i0 in range(0, len(lights), chunk):
        sl = slice(i0, min(i0 + chunk, len(lights)))
        t = truth[sl] if crop is None else truth[sl, crop[0], crop[1]]
        yield sl, render_batch(field, lights[sl]).astype(np.float64), t.astype(np.float64)


def _relit_errors(field: KernelField, lights, truth, groups, crop=None) -> dict[str, float]:
    rel = np.empty(len(lights))
    for sl, pred, t in _relit_chunks(field, lights, truth, crop):
        rel[sl] = np.sqrt(((pred - t) ** 2).mean(axis=(1, 2, 3))
                          / np.maximum((t ** 2).mean(axis=(1, 2, 3)), 1e-300))
    return {g: float(rel[idx].mean()) if len(idx) else float("nan") for g, idx in groups.items()}


def _errors_by_kind(field: KernelField, lights, truth, groups, kind) -> list[str]:
    """Relit error of each scene kind's pixels alone (where the representation fails)."""
    kinds = [k for k in range(len(KIND_NAMES)) if (kind == k).any()]
    masks = [kind == k for k in kinds]
    rel = np.empty((len(kinds), len(lights)))
    for sl, pred, t in _relit_chunks(field, lights, truth):
        for row, m in enumerate(masks):
            rel[row, sl] = np.sqrt(((pred[:, m] - t[:, m]) ** 2).mean(axis=(1, 2))
                                   / np.maximum((t[:, m] ** 2).mean(axis=(1, 2)), 1e-300))
    return [f"{KIND_NAMES[k]} " + "/".join(f"{rel[row, i].mean():.3f}" if len(i) else "-"
                                           for i in groups.values())
            for row, k in enumerate(kinds)]


def _grid_field(height: int, width: int, h: int, w: int, n: int = 5) -> KernelField:
    """The naive baseline layout: a fixed n x n grid of kernels for every pixel."""
    rows = np.linspace(0, h, n + 1).round().astype(int)
    cols = np.linspace(0, w, n + 1).round().astype(int)
    grid = np.array([(rows[i], rows[i + 1], cols[j], cols[j + 1])
                     for i in range(n) for j in range(n)], dtype=np.int32)
    p = height * width
    return KernelField(height, width, h, w, np.arange(p + 1, dtype=np.int64) * n * n,
                       np.tile(grid, (p, 1)), np.zeros((p * n * n, 3), np.float32))


def _timed_fit(fn, repeats: int):
    """(result, median wall s, peak traced MiB) of ``repeats`` calls."""
    walls = []
    peak = 0.0
    result = None
    for _ in range(repeats):
        tracemalloc.start()
        t = time.perf_counter()
        result = fn()
        walls.append(time.perf_counter() - t)
        peak = max(peak, tracemalloc.get_traced_memory()[1] / 2 ** 20)
        tracemalloc.stop()
    return result, statistics.median(walls), peak


def _speed_ratio(lights, images, params: FitParams, n_pixels: int, seed: int):
    """Per-core speed of the engine against the transcription on the same pixels and
    the same prepared problem (the shared SAT set-up is timed by neither)."""
    rng = np.random.default_rng(seed)
    flat = images.reshape(images.shape[0], -1, 3)
    lit = np.flatnonzero((flat.max(axis=(0, 2)) > 0))
    pick = np.sort(rng.choice(lit, min(n_pixels, len(lit)), replace=False))
    obs = np.ascontiguousarray(flat[:, pick][:, None])              # (N, 1, R, 3)
    prob = prepare(corner_major_sat(lights), obs, None, params,
                   frame_weights(lights, params.frame_weighting))
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        subdivide(prob, params)                                        # warm: thread pool
        t = time.perf_counter()
        rects, weights, counts, err = subdivide(prob, params)
        fast_s = time.perf_counter() - t
    finally:
        numba.set_num_threads(threads)
    t = time.perf_counter()
    slow = reference_fit_prepared(prob, params)
    slow_s = time.perf_counter() - t
    f = dense_to_field(prob, rects, weights, counts)
    same = np.array([[tuple(r) for r in f.rects[f.offsets[p]:f.offsets[p + 1]]]
                     == [tuple(r) for r in s[0]] for p, s in enumerate(slow)])
    fast_err = err.ravel()
    slow_err = np.array([s[2] for s in slow])
    not_worse = int((fast_err[~same] <= slow_err[~same] + 1e-6).sum())
    return (len(pick), fast_s, slow_s, int(same.sum()), not_worse, float(fast_err.mean()),
            float(slow_err.mean()))


def group_errors(render_fn, lights: np.ndarray, truth: np.ndarray, groups: dict[str, np.ndarray],
                 mask: np.ndarray | None = None, chunk: int = 16) -> dict[str, tuple[float, float]]:
    """Relit error of a model per group of test lights.

    Parameters
    ----------
    render_fn : callable, (n, h, 2h, 3) float maps -> (n, H, W, 3) relit images.
    lights : (F, h, 2h, 3) float test maps.
    truth : (F, H, W, 3) float, the images under them.
    groups : group name -> (n_g,) int indices into ``lights``.
    mask : (H, W) bool, optional; only these pixels count (default every pixel).
    chunk : lights relit per pass.

    Returns
    -------
    Per group ``(median over its lights of the image relative RMS over the mask,
    "typical": median over the lit masked pixels of each pixel's relative error over the
    group's lights and channels)``; NaN for an empty group.
    """
    pix = slice(None) if mask is None else np.flatnonzero(np.asarray(mask, dtype=bool).ravel())
    n_pix = truth.shape[1] * truth.shape[2] if mask is None else len(pix)
    member = np.empty(len(lights), dtype=object)
    for g, idx in groups.items():
        member[idx] = g
    rel = np.empty(len(lights))
    err2 = {g: np.zeros(n_pix) for g in groups}
    true2 = {g: np.zeros(n_pix) for g in groups}
    for i0 in range(0, len(lights), chunk):
        sl = slice(i0, min(i0 + chunk, len(lights)))
        pred = render_fn(lights[sl]).astype(np.float64)
        t = truth[sl].astype(np.float64)
        d2 = ((pred - t) ** 2).sum(axis=-1).reshape(len(pred), -1)[:, pix]
        t2 = (t ** 2).sum(axis=-1).reshape(len(pred), -1)[:, pix]
        rel[sl] = np.sqrt(d2.sum(axis=1) / np.maximum(t2.sum(axis=1), 1e-300))
        for j, f in enumerate(range(sl.start, sl.stop)):
            if member[f] is not None:
                err2[member[f]] += d2[j]
                true2[member[f]] += t2[j]
    out = {}
    for g, idx in groups.items():
        lit = true2[g] > 0
        typical = float(np.median(np.sqrt(err2[g][lit] / true2[g][lit]))) if lit.any() else float("nan")
        out[g] = (float(np.median(rel[idx])) if len(idx) else float("nan"), typical)
    return out


def _cell_field(height: int, width: int, grid) -> KernelField:
    """The fixed-grid baseline layout: every pixel owns one kernel per cell of ``grid``."""
    rects = grid.rects().astype(np.int32)
    p, m = height * width, len(rects)
    return KernelField(height, width, grid.map_height, grid.map_width,
                       np.arange(p + 1, dtype=np.int64) * m, np.tile(rects, (p, 1)),
                       np.zeros((p * m, 3), np.float32))


def _fit_cell_nnls(lights, images, cols: int, rows: int, mask=None):
    """Per-pixel NNLS on a fixed grid of cells, frames weighted like the smooth model."""
    grid = cell_grid(lights.shape[1], SmoothParams(cell_rows=rows, cell_cols=cols))
    fw = smooth_frame_weights(image_gram(images, mask), "median_norm")
    return fit_tile(corner_major_sat(lights), images, mask,
                    FitParams(kernels=grid.n_cells, spatial_correction=False),
                    init=_cell_field(images.shape[1], images.shape[2], grid), frame_weights=fw)


def _render_speed(field, repeats: int = 5) -> dict[str, float]:
    """Render speed of a smooth field beside this machine's floors, each alternated with its
    floor (:func:`pipeline.bench.floors.side_by_side`, median of ``repeats``): ``single_s``
    (one light, into a reused image) beside ``read_s`` (one read pass over the field's
    stored arrays), ``batch_s`` (RENDER_FRAMES lights in one batch, into a reused stack)
    beside ``gemm_s`` (the float32 products of that shape), and the median ratios
    ``single_x``, ``batch_x``."""
    lights = sliding_bars(field.map_height, positions=RENDER_FRAMES)
    image = np.empty((field.height, field.width, 3), np.float32)
    stack = np.empty((RENDER_FRAMES, field.height, field.width, 3), np.float32)
    stored = [field.coeffs, field.scale]
    if field.sharp is not None:
        stored += [field.sharp.pixels, field.sharp.origin, field.sharp.weights, field.sharp.gain]
    streams = floors.words(stored)
    gemm, _ = floors.best_blas(floors.gemm_products(RENDER_FRAMES, field.rank,
                                                    field.height * field.width), 3)
    out = {}
    out["single_s"], out["read_s"], out["single_x"] = floors.side_by_side(
        lambda: render_smooth(field, lights[0], out=image), lambda: floors.read_pass(streams), repeats)
    out["batch_s"], out["gemm_s"], out["batch_x"] = floors.side_by_side(
        lambda: render_smooth_batch(field, lights, batch=RENDER_FRAMES, out=stack), gemm, repeats)
    return out


def _error_text(errors: dict) -> str:
    """The relit error per group (median image relative RMS), for a speed line."""
    return ", ".join(f"{g} {e[0]:.3f}" for g, e in errors.items())


def _table_header(names) -> str:
    return f"{'model':<46}{'fit s':>7}{'peak MiB':>9}{'B/px':>7}" + "".join(f"{g:>14}" for g in names)


def _table_row(name, wall, peak, bytes_px, errors, names) -> str:
    """One row of the side-by-side table: error/typical per group."""
    pk = "-" if peak is None else f"{peak:.0f}"
    wl = "-" if wall is None else f"{wall:.1f}"
    return (f"{name:<46}{wl:>7}{pk:>9}{bytes_px:>7.0f}"
            + "".join(f"{errors[g][0]:>8.3f}/{errors[g][1]:.3f}"[-14:].rjust(14) for g in names))


def _cv_line(basis) -> str:
    return ("  CV curve (median held-out relative RMS): "
            + ", ".join(f"{lam:g}: {err:.4f}" for lam, err in basis.cv_curve.items()))


def _smooth_table(lights, images, test, truth, groups, kernel_rows, repeats, nnls: bool):
    """The side-by-side table of issue 10: smooth model, the paper's kernels, fixed-grid NNLS."""
    n_pix = images.shape[1] * images.shape[2]
    names = list(groups)
    yield (f"side by side (issue 10): error = median over the group's lights of the image "
           f"relative RMS / typical = median over pixels of the pixel's relative error; sun/mixed/"
           f"overcast/natural as above (skies 20-40 days after training: the sun off the training "
           f"path), next days = {len(groups['next days'])} skies of the 3 days after training, vbars "
           f"{len(groups['vbars'])} vertical and hbars {len(groups['hbars'])} horizontal white bars")
    yield _table_header(names)

    def line(name, wall, peak, nbytes, errors):
        return _table_row(name, wall, peak, nbytes / n_pix, errors, names)

    (field, basis), wall, peak = _timed_fit(lambda: fit_smooth(lights, images, SmoothParams()), repeats)
    errors = group_errors(relighter(field), test, truth, groups)
    yield line(f"smooth 64x16 cells, r={basis.rank}, lambda {basis.lam:g} (CV)", wall, peak,
               field.nbytes(), errors)
    yield (_cv_line(basis) + f"; energy in the first 1/5/10/25 components: "
           + "/".join(f"{basis.component_energy[:k].sum():.4f}" for k in (1, 5, 10, 25)))
    floor = floors.fit_floor_s(images, basis.rank, 3)
    yield (f"  fit {wall:.1f} s = {wall / floor['total']:.1f}x this machine's fit floor measured now "
           f"({floor['total']:.2f} s: reading the {len(images)} training images {floor['read']:.2f} s + "
           f"float32 image Grams {floor['grams']:.2f} s + projection onto {basis.rank} components "
           f"{floor['projection']:.2f} s; target <= 3x); relit error {_error_text(errors)}; "
           f"{threads.describe()}")
    speed = _render_speed(field)
    yield (f"  render {images.shape[2]}x{images.shape[1]}: one frame {speed['single_s'] * 1e3:.1f} ms "
           f"({1 / speed['single_s']:.0f} frames/s) = {speed['single_x']:.2f}x one read "
           f"of the stored field ({speed['read_s'] * 1e3:.1f} ms for {field.nbytes() / 1e6:.0f} MB); batch of "
           f"{RENDER_FRAMES}: {speed['batch_s'] / RENDER_FRAMES * 1e3:.2f} ms/frame "
           f"({RENDER_FRAMES / speed['batch_s']:.0f} frames/s) = {speed['batch_x']:.2f}x the "
           f"float32 GEMM of that shape ({speed['gemm_s'] / RENDER_FRAMES * 1e3:.2f} ms/frame); targets at "
           f"1024x768: <= 1.2x and >= 100 frames/s, <= 2x and >= 300 frames/s; relit error "
           f"{_error_text(errors)}")
    alone = SmoothParams(neighbours=0.0)
    (f_0, b_0), wall_0, peak_0 = _timed_fit(lambda: fit_smooth(lights, images, alone), repeats)
    yield line(f"  no prior across pixels, lambda {b_0.lam:g} (CV)", wall_0, peak_0, f_0.nbytes(),
               group_errors(relighter(f_0), test, truth, groups))
    full_params = SmoothParams(coverage="full", cell_rows=32, lam=basis.lam)
    (full, _), wall_f, peak_f = _timed_fit(lambda: fit_smooth(lights, images, full_params), 1)
    yield line(f"smooth, full sphere 64x32 cells, lambda {basis.lam:g}", wall_f, peak_f, full.nbytes(),
               group_errors(relighter(full), test, truth, groups))
    for name, fit, wall_k in kernel_rows:
        yield line(name, wall_k, None, fit.field.nbytes(),
                   group_errors(lambda maps: render_batch(fit.field, maps), test, truth, groups))
    if nnls:
        for cols, rows in NNLS_GRIDS:
            fit, wall_n, peak_n = _timed_fit(lambda: _fit_cell_nnls(lights, images, cols, rows), 1)
            yield line(f"fixed {cols}x{rows} cells NNLS, median_norm", wall_n, peak_n, fit.field.nbytes(),
                       group_errors(lambda maps: render_batch(fit.field, maps), test, truth, groups))
    yield "speed against error (smooth, lambda fixed: no cross-validation in the time)"
    sweep = [(f"r={r}, lambda {basis.lam:g}", SmoothParams(rank=r, lam=basis.lam)) for r in SMOOTH_RANKS]
    sweep += [(f"r=50, lambda {lam:g}", SmoothParams(lam=lam)) for lam in SmoothParams().lambdas
              if lam != basis.lam or basis.rank != 50]
    for name, params in sweep:
        (f_s, _), wall_s, peak_s = _timed_fit(lambda: fit_smooth(lights, images, params), 1)
        yield line(f"  smooth {name}", wall_s, peak_s, f_s.nbytes(),
                   group_errors(relighter(f_s), test, truth, groups))


def pathtraced_rows(scene: ValidationScene, *, kernel_params: FitParams = FitParams(),
                    nnls_grids: tuple[tuple[int, int], ...] = NNLS_GRIDS,
                    lambdas: tuple[float, ...] = PT_LAMBDAS, only_smooth: bool = False
                    ) -> Iterator[dict]:
    """Fit every model on the path-traced scene's training pairs and score it on its test lights.

    Parameters
    ----------
    scene : ValidationScene (:func:`pipeline.validation_scene.load_validation_scene`).
    kernel_params : FitParams of the paper's kernels (a second row without the spatial
        correction is added).
    nnls_grids : (columns, rows) of each fixed-grid NNLS baseline (upper hemisphere,
        frames weighted ``median_norm`` like the smooth model).
    lambdas : fixed lambdas of the smooth model's sweep rows.
    only_smooth : only the smooth model's rows (CV row and lambda sweep).

    Yields
    ------
    One dict per model, as it is fitted (numba warmed first, outside the time): ``model`` (str), ``fit_s`` (wall s), ``peak_mib`` (traced
    allocations of the fit), ``bytes_per_px`` (field bytes / image pixels), ``errors``
    (group -> (image relative RMS over the mask, median over the group's lights;
    typical pixel), as :func:`group_errors`), ``basis`` (the SmoothBasis, smooth rows; else None).
    """
    lights, images, mask = scene.train_lights, scene.train_images, scene.mask
    n_pix = mask.size
    groups = _pathtraced_groups(scene)

    def row(name, wall, peak, field, basis=None):
        errors = group_errors(relighter(field), scene.test_lights, scene.test_images, groups, mask)
        return {"model": name, "fit_s": wall, "peak_mib": peak,
                "bytes_per_px": field.nbytes() / n_pix, "errors": errors, "basis": basis}

    def smooth(params, groups_cv=None):
        return _timed_fit(lambda: fit_smooth(lights, images, params, mask=mask, groups=groups_cv), 1)

    fit_smooth(lights, images[:, :2, :2], SmoothParams(lam=1.0))            # warm: cache load
    (field, basis), wall, peak = smooth(SmoothParams(), scene.groups)
    sharp = 0 if field.sharp is None else field.sharp.count
    yield row(f"smooth r={basis.rank}, lambda {basis.lam:g} (CV), {sharp} sharp px", wall, peak,
              field, basis)
    (f_0, b_0), wall_0, peak_0 = smooth(SmoothParams(neighbours=0.0), scene.groups)
    yield row(f"  no prior across pixels, lambda {b_0.lam:g} (CV)", wall_0, peak_0, f_0, b_0)
    (f_c, b_c), wall_c, peak_c = smooth(SmoothParams(sharp_window=0), scene.groups)
    yield row(f"  cells only (no sharp px), lambda {b_c.lam:g} (CV)", wall_c, peak_c, f_c, b_c)
    if not only_smooth:
        fit_field(lights[:, :2, :4], images[:, :2, :2], kernel_params)      # warm: cache load
        for name, params in ((f"paper kernels K={kernel_params.kernels} + spatial correction",
                              kernel_params),
                             (f"paper kernels K={kernel_params.kernels}, no correction",
                              replace(kernel_params, spatial_correction=False))):
            fit, wall_k, peak_k = _timed_fit(lambda: fit_field(lights, images, params, mask=mask), 1)
            yield row(name, wall_k, peak_k, fit.field)
        for cols, cell_rows in nnls_grids:
            fit, wall_n, peak_n = _timed_fit(
                lambda: _fit_cell_nnls(lights, images, cols, cell_rows, mask), 1)
            yield row(f"fixed {cols}x{cell_rows} cells NNLS, median_norm", wall_n, peak_n, fit.field)
    for lam in lambdas:
        (f_s, b_s), wall_s, peak_s = smooth(SmoothParams(lam=lam))
        yield row(f"  smooth r={b_s.rank}, lambda {lam:g} (fixed)", wall_s, peak_s, f_s, b_s)


def _pathtraced_groups(scene: ValidationScene) -> dict[str, np.ndarray]:
    """Test group name -> indices of its lights, in :data:`TEST_GROUPS` order (present ones)."""
    names = np.array(scene.test_groups)
    return {g: np.flatnonzero(names == g) for g in TEST_GROUPS if (names == g).any()}


def pathtraced_section(scene: ValidationScene | None = None, only_smooth: bool = False):
    """Lines of the path-traced table (issue 10): every model side by side, the noise floor."""
    scene = load_validation_scene() if scene is None else scene
    groups = _pathtraced_groups(scene)
    names = list(groups)
    n, h = scene.train_lights.shape[:2]
    height, width = scene.mask.shape
    yield (f"path-traced scene (Mitsuba renders, stages/data/validation): {width}x{height} pixels, "
           f"{int(scene.mask.sum())} scored (mask), {n} training maps of {2 * h}x{h} over "
           f"{len(np.unique(scene.groups))} days; test lights "
           + ", ".join(f"{g} {len(i)}" for g, i in groups.items())
           + "; error = median over the group's lights of the image relative RMS over the mask / "
           "typical = median over masked pixels of the pixel's relative error; B/px = field bytes "
           f"over all {height * width} pixels; load average {os.getloadavg()[0]:.1f} on "
           f"{os.cpu_count()} cores (shared machine: fit times are loaded)")
    yield _table_header(names)
    for r in pathtraced_rows(scene, only_smooth=only_smooth):
        yield _table_row(r["model"], r["fit_s"], r["peak_mib"], r["bytes_per_px"], r["errors"], names)
        if r["basis"] is not None and r["basis"].cv_curve:
            yield _cv_line(r["basis"])
    noise = np.asarray(scene.noise)
    yield (f"{'noise floor (median of the test images own noise)':<69}"
           + "".join(f"{np.median(noise[i]):>14.3f}" for i in groups.values()))


def _issue10_lights(scene, test, truth, groups, seed: int):
    """The held-out lights and truth with skies of the days right after training ("next
    days": the sun on the training path) and vertical and horizontal white bars appended."""
    h = test.shape[1]
    extra = {"next days": sky_sequence(_daylight_times(NEXT_DAY_SKIES, (40, 43), seed + 2), *SITE, h,
                                       seed=seed + 2).maps,
             "vbars": sliding_bars(h, orientation="vertical", positions=BAR_POSITIONS),
             "hbars": sliding_bars(h, orientation="horizontal", positions=BAR_POSITIONS // 2)}
    out = dict(groups)
    start = len(test)
    for name, maps in extra.items():
        out[name] = np.arange(start, start + len(maps))
        start += len(maps)
    maps = np.concatenate(list(extra.values())).astype(np.float32)
    return np.concatenate([test, maps]), np.concatenate([truth, scene.render(maps)]), out


def run(height, width, map_height, frames, kernels, repeats, ref_pixels, crop_size, seed,
        only_smooth: bool = False):
    t0 = time.perf_counter()
    scene = make_scene(height, width, map_height, seed=seed)
    train = sky_sequence(_daylight_times(frames, (0, 40), seed), *SITE, map_height, seed=seed)
    lights = train.maps
    images = scene.render(lights)
    test, groups = _test_lights(map_height, HELD_OUT_SKIES, seed)
    truth = scene.render(test)
    if only_smooth:
        yield (f"relume bench fit --only-smooth: {width}x{height} field, {frames} training maps of "
               f"{2 * map_height}x{map_height}, load average {os.getloadavg()[0]:.1f} on "
               f"{os.cpu_count()} cores (shared machine); data {time.perf_counter() - t0:.0f} s")
        yield from _smooth_table(lights, images, *_issue10_lights(scene, test, truth, groups, seed), [],
                                 repeats, nnls=False)
        yield from pathtraced_section(only_smooth=True)
        yield (f"process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20:.2f} GiB "
               f"(data included)")
        return
    sun_share = float(train.sun_visible.mean())
    data_s = time.perf_counter() - t0
    n_pix = height * width
    ch, cw = min(crop_size[0], height), min(crop_size[1], width)
    crop = (slice((height - ch) // 2, (height - ch) // 2 + ch),
            slice((width - cw) // 2, (width - cw) // 2 + cw))

    plain = FitParams(kernels=kernels, split="energy", spatial_correction=False)
    paper = FitParams(kernels=kernels, split="energy", spatial_correction=True)
    fit_field(lights[:, :2, :4], images[:, :2, :2], paper)               # warm: cache load
    yield from [
        f"relume bench fit: {width}x{height} field, {frames} training maps of "
        f"{2 * map_height}x{map_height} ({100 * sun_share:.0f}% with the sun visible), K={kernels}, "
        f"{numba.get_num_threads()} threads, load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores; data {data_s:.0f} s",
        f"held-out skies: {len(groups['sun'])} sun-dominated (sun >= {SUN_DOMINATED:.0%} of the "
        f"energy), {len(groups['mixed'])} mixed, {len(groups['overcast'])} overcast (<= "
        f"{OVERCAST:.0%}); {len(groups['natural'])} natural HDR maps; error = relative RMS of the "
        f"relit image per frame, mean over the group; fit err = mean training residual",
        f"{'setting':<44}{'wall s':>8}{'us/px':>8}{'peak MiB':>9}{'B/px':>7}"
        f"{'fit err':>9}{'sun':>8}{'mixed':>8}{'overcast':>9}{'natural':>9}",
    ]

    def row(name, fit, wall, peak, n):
        e = _relit_errors(fit.field, test, truth, groups,
                          None if fit.field.height == height and fit.field.width == width else crop)
        wall_s = "-" if wall is None else f"{wall:.1f}"
        us = "-" if wall is None else f"{wall / n * 1e6:.0f}"
        pk = "-" if peak is None else f"{peak:.0f}"
        return (f"{name:<44}{wall_s:>8}{us:>8}{pk:>9}{fit.field.nbytes() / n:>7.0f}"
                f"{float(np.mean(fit.error)):>9.4f}{e['sun']:>8.4f}{e['mixed']:>8.4f}"
                f"{e['overcast']:>9.4f}{e['natural']:>9.4f}")

    fit_a, wall_a, peak_a = _timed_fit(lambda: fit_field(lights, images, plain), repeats)
    yield row("energy, no correction (target)", fit_a, wall_a, peak_a, n_pix)
    yield ("  by scene kind (" + "/".join(groups) + "): "
           + ", ".join(_errors_by_kind(fit_a.field, test, truth, groups, scene.kind)))
    fit_b, wall_b, peak_b = _timed_fit(lambda: fit_field(lights, images, paper), 1)
    yield row("paper: energy + spatial correction", fit_b, wall_b, peak_b, n_pix)
    grid = _grid_field(height, width, map_height, 2 * map_height)
    fit_g, wall_g, peak_g = _timed_fit(
        lambda: fit_field(lights, images, FitParams(kernels=25, spatial_correction=False),
                          init=grid), 1)
    yield row("fixed 5x5 grid NNLS (equal storage)", fit_g, wall_g, peak_g, n_pix)

    sub_l, sub_i = lights, images[:, crop[0], crop[1]]
    n_crop = ch * cw
    for name, params in (("crop: energy, no correction", plain),
                         ("crop: exhaustive, no correction", FitParams(
                             kernels=kernels, split="exhaustive", spatial_correction=False)),
                         ("crop: paper", paper),
                         ("crop: paper, unweighted frames", FitParams(
                             kernels=kernels, split="energy", frame_weighting="none")),
                         ("crop: paper, energy-weighted frames", FitParams(
                             kernels=kernels, split="energy", frame_weighting="energy"))):
        fit_c, wall_c, peak_c = _timed_fit(lambda: fit_field(sub_l, sub_i, params), 1)
        yield row(f"{name} ({cw}x{ch})", fit_c, wall_c, peak_c, n_crop)
    for n in SWEEP:
        if n > frames:
            break
        pick = np.linspace(0, frames - 1, n).round().astype(int)
        for name, params in (("paper", paper), ("no corr.", plain)):
            fit_n, wall_n, _ = _timed_fit(lambda: fit_field(sub_l[pick], sub_i[pick], params), 1)
            yield row(f"crop, {n} training maps, {name}", fit_n, wall_n, None, n_crop)

    r, fast_s, slow_s, same, not_worse, fast_err, slow_err = _speed_ratio(
        lights, images, plain, ref_pixels, seed)
    yield from [
        f"transcription vs engine on the same {r} pixels, one thread each: "
        f"{slow_s / r * 1e3:.2f} ms/px vs {fast_s / r * 1e6:.0f} us/px = "
        f"{slow_s / fast_s:.0f}x per core; layouts equal {same}/{r}; where they differ (splits "
        f"of equal residual with non-unique NNLS weights, e.g. uniformly lit ground) the engine's "
        f"fit error is <= the transcription's on {not_worse}/{r - same}; mean fit error "
        f"{fast_err:.4f} engine vs {slow_err:.4f} transcription",
        f"spatial correction adds {100 * (wall_b / wall_a - 1):.0f}% to the fit; "
        f"targets (full size): energy <= 90 s, peak <= 6 GB, correction <= +50%, ratio >= 40x; "
        f"process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20:.2f} GiB",
    ]
    yield from _smooth_table(lights, images, *_issue10_lights(scene, test, truth, groups, seed),
                             [(f"paper kernels K={kernels}, no correction", fit_a, wall_a),
                              (f"paper kernels K={kernels} + spatial correction", fit_b, wall_b)],
                             1, nnls=True)
    yield from pathtraced_section()


def _handler(args: argparse.Namespace) -> int:
    if args.only_pathtraced:
        for line in pathtraced_section(only_smooth=args.only_smooth):
            print(line, flush=True)
        return 0
    if args.quick:
        size = dict(height=64, width=96, map_height=32, frames=min(args.frames, 160))
        crop, ref_pixels = (32, 32), min(args.ref_pixels, 40)
    else:
        size = dict(height=args.height, width=args.width, map_height=args.map_height,
                    frames=args.frames)
        crop, ref_pixels = (args.crop, args.crop * 4 // 3), args.ref_pixels
    for line in run(**size, kernels=args.kernels, repeats=args.repeats, ref_pixels=ref_pixels,
                    crop_size=crop, seed=args.seed, only_smooth=args.only_smooth):
        print(line, flush=True)
    return 0


def register(subparsers) -> None:
    """Add ``relume bench fit [--quick] [--height --width --map-height --frames ...]``."""
    parser = subparsers.add_parser(
        "fit", help="kernel-fit speed, memory and relit error against baselines",
        description=description(__doc__))
    parser.add_argument("--quick", action="store_true",
                        help="96x64 field over 64x32 maps, small crop")
    parser.add_argument("--height", type=int, default=768, help="field height (pixels)")
    parser.add_argument("--width", type=int, default=1024, help="field width (pixels)")
    parser.add_argument("--map-height", type=int, default=256, help="lat-long height (width 2x)")
    parser.add_argument("--frames", type=int, default=180, help="training maps")
    parser.add_argument("--kernels", type=int, default=25, help="K, kernels per pixel")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the target setting")
    parser.add_argument("--ref-pixels", type=int, default=200,
                        help="pixels for the transcription speed ratio")
    parser.add_argument("--crop", type=int, default=96,
                        help="crop height for exhaustive and the training-map sweep")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only-smooth", action="store_true",
                        help="only the smooth model's rows (fit time, render speed, sweep; with "
                             "--only-pathtraced: its smooth rows)")
    parser.add_argument("--only-pathtraced", action="store_true",
                        help="only the path-traced scene's table (every model, or the smooth "
                             "model's rows with --only-smooth)")
    parser.set_defaults(func=_handler)
