"""Sharp pixels of the smooth model (issue 10, item 7): mirror-like pixels refined at texel
resolution, checked against scipy's NNLS, a float64 render reference, held-out lights and
the field store.

The scene: lights with cloud-like texture at texel scale (so a texel's radiance is not
predictable from its cell's), a mirror pixel that sees one texel, a diffuse pixel (a
cosine lobe over the whole sky) and a noisy diffuse pixel whose high residual is noise
only (a candidate that must not keep a refinement).
"""

import dataclasses
import json

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from scipy.optimize import nnls as scipy_nnls

from fitted import tiled_field
from pipeline.fieldstore import HEADER_NAME, FieldStore, _header_json, load_field
from stages import latlong
from stages.smooth import SmoothParams, cell_integrals, fit_smooth, render_smooth_batch
from stages.smooth.diagnostics import pixel_error
from stages.smooth.sharp import texel_powers
from stages.smooth.transport import SmoothTransport

MAP_H = 16                                  # 32x16 maps, upper band of 8 rows
MIRROR_TEXEL = (3, 11)                      # the texel the mirror pixel sees
PARAMS = SmoothParams(cell_rows=4, cell_cols=16, rank=24, lam=0.1, sharp_window=3, neighbours=0.0)
#: The mirror pixel relit under new skies (relative RMS over the lights): the refined model
#: must be within MIRROR_TOLERANCE of the truth and MIRROR_GAIN times closer than the cell
#: model alone (measured 0.090 against 0.454; what is left is the faint second texel,
#: outside the window).
MIRROR_TOLERANCE = 0.12
MIRROR_GAIN = 4.0
#: Our Lawson-Hanson against scipy's on the same weighted window system (residual norms).
NNLS_RTOL = 1e-6
#: Render with sharp pixels (float32) against a float64 evaluation of the stored model.
RENDER_RTOL = 1e-5


def _lights(rng, n):
    """(n, 16, 32, 3) skies: a smooth gradient plus clouds with texel-scale structure."""
    rows = np.linspace(0, 1, MAP_H)[:, None, None]
    base = 0.3 + 0.7 * (1 - rows) * np.ones((MAP_H, 2 * MAP_H, 3))
    out = np.empty((n, MAP_H, 2 * MAP_H, 3), np.float32)
    for i in range(n):
        clouds = gaussian_filter(rng.random((MAP_H, 2 * MAP_H)), 0.7, mode="wrap")
        clouds = (clouds - clouds.mean()) / clouds.std()
        tint = rng.uniform(0.6, 1.4, 3)
        out[i] = np.maximum(base * tint * (1 + 0.6 * clouds[..., None]), 0.01)
    return out


def _scene(rng, n):
    lights = _lights(rng, n)
    omega = latlong.solid_angles(MAP_H)[:, None, None]
    band = MAP_H // 2
    theta = (np.arange(band) + 0.5) / MAP_H * np.pi
    lobe = np.cos(theta)[:, None] * np.ones((band, 2 * MAP_H))            # diffuse, upward
    power = lights[:, :band].astype(np.float64) * omega[:band]
    diffuse = np.einsum("rc,nrcx->nx", lobe, power)
    # the mirror sees one texel; a faint second one elsewhere keeps its fit inexact
    mirror = (0.8 * lights[:, MIRROR_TEXEL[0], MIRROR_TEXEL[1]]
              + 0.15 * lights[:, 6, 27]).astype(np.float64)
    images = np.zeros((n, 1, 8, 3))
    images[:, 0, 0] = mirror
    for k in range(1, 7):                                      # diffuse pixels of several albedos
        images[:, 0, k] = diffuse * (0.2 + 0.15 * k)
    noise = np.random.default_rng(7).normal(0, 0.25, (n, 3))
    images[:, 0, 7] = np.maximum(diffuse * (1 + noise), 0)
    return lights, images.astype(np.float32)


def _relative(pred, truth):
    return float(np.sqrt(((pred - truth) ** 2).sum() / (truth ** 2).sum()))


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(3)
    lights, images = _scene(rng, 72)
    groups = np.repeat(np.arange(6), 12)
    field, basis = fit_smooth(lights, images, PARAMS, groups=groups)
    test_lights, test_images = _scene(np.random.default_rng(11), 24)
    return lights, images, groups, field, basis, test_lights, test_images


def test_the_mirror_pixel_is_refined_and_relights_new_skies(fitted):
    lights, images, groups, field, basis, test_lights, test_images = fitted
    sharp = field.sharp
    assert 0 in sharp.pixels.tolist()
    q = sharp.pixels.tolist().index(0)
    r0, c0 = sharp.origin[q]
    assert r0 <= MIRROR_TEXEL[0] < r0 + sharp.window
    assert (MIRROR_TEXEL[1] - c0) % lights.shape[2] < sharp.window
    refined = _relative(render_smooth_batch(field, test_lights)[:, 0, 0], test_images[:, 0, 0])
    plain, _ = fit_smooth(lights, images, SmoothParams(**{**PARAMS.__dict__, "sharp_window": 0}),
                          groups=groups)
    assert plain.sharp is None
    cells_only = _relative(render_smooth_batch(plain, test_lights)[:, 0, 0], test_images[:, 0, 0])
    assert refined < MIRROR_TOLERANCE and MIRROR_GAIN * refined < cells_only


def test_smooth_and_noisy_pixels_keep_the_cell_model(fitted):
    lights, images, groups, field, basis, _, _ = fitted
    assert not set(range(1, 8)) & set(field.sharp.pixels.tolist())
    # the noisy pixel is a candidate (its residual is high) but its refinement would not
    # generalise: held out, it loses to the smooth model
    plain, _ = fit_smooth(lights, images, SmoothParams(**{**PARAMS.__dict__, "sharp_window": 0}),
                          groups=groups)
    cells = cell_integrals(lights, field.grid)
    error = pixel_error(basis, cells, images, plain.coeffs, plain.scale)
    assert error[0, 7] > basis.sharp_cut


def test_window_weights_are_the_nnls_solution(fitted):
    lights, images, groups, field, basis, _, _ = fitted
    sharp = field.sharp
    q = sharp.pixels.tolist().index(0)
    texels = texel_powers(lights, field.grid).astype(np.float64)
    w = sharp.window
    r0, c0 = sharp.origin[q]
    cols = (c0 + np.arange(w)) % lights.shape[2]
    window = texels[:, r0:r0 + w][:, :, cols].reshape(len(lights), w * w, 3)
    smooth_only = field.__class__(**{**field.__dict__, "sharp": None})
    smooth = render_smooth_batch(smooth_only, lights).astype(np.float64)[:, 0, 0]
    f = basis.frame_weights
    for c in range(3):
        X = np.c_[window[:, :, c], smooth[:, c]] * f[:, None]
        y = images[:, 0, 0, c].astype(np.float64) * f
        ref, ref_norm = scipy_nnls(X, y)
        ours = np.r_[sharp.weights[q, c], sharp.gain[q, c]].astype(np.float64)
        assert (ours >= 0).all()
        assert ref_norm > 1e-3 * np.linalg.norm(y)            # an inexact fit: constraints matter
        assert np.linalg.norm(X @ ours - y) == pytest.approx(ref_norm, rel=NNLS_RTOL)


def test_render_with_sharp_pixels_equals_a_float64_reference(fitted):
    lights, _, _, field, _, test_lights, _ = fitted
    relit = render_smooth_batch(field, test_lights).astype(np.float64).reshape(len(test_lights), -1, 3)
    cells = np.einsum("fmc,mk->fck", cell_integrals(test_lights, field.grid),
                      field.basis.astype(np.float64))
    coeffs = field.coeffs.astype(np.float64) * field.scale[:, None, None]
    expected = np.maximum(np.einsum("fck,pck->fpc", cells, coeffs), 0)
    texels = texel_powers(test_lights, field.grid).astype(np.float64)
    s = field.sharp
    for q, p in enumerate(s.pixels):
        r0, c0 = s.origin[q]
        cols = (c0 + np.arange(s.window)) % test_lights.shape[2]
        win = texels[:, r0:r0 + s.window][:, :, cols].reshape(len(test_lights), -1, 3)
        expected[:, p] = s.gain[q] * expected[:, p] + np.einsum("ftc,ct->fc", win, s.weights[q])
    np.testing.assert_allclose(relit, expected, rtol=RENDER_RTOL, atol=RENDER_RTOL * expected.max())


def test_tiled_fit_stores_the_same_sharp_pixels_and_old_stores_load(fitted, tmp_path):
    lights, images, groups, field, _, test_lights, _ = fitted
    path = tmp_path / "s.relume"
    tiled = tiled_field(lights, images, PARAMS, path, groups=groups, tile=(1, 2), progress=False)
    np.testing.assert_array_equal(tiled.sharp.pixels, field.sharp.pixels)
    np.testing.assert_array_equal(tiled.sharp.origin, field.sharp.origin)
    # the tiled fit reads a float32 stack (float32 Gram products, 1e-7 relative), the
    # in-memory one float64 images: equal within 1e-7 of the largest weight
    np.testing.assert_allclose(tiled.sharp.weights, field.sharp.weights, rtol=1e-5,
                               atol=1e-7 * np.abs(field.sharp.weights).max())
    again, _ = load_field(path)
    np.testing.assert_array_equal(again.sharp.weights, tiled.sharp.weights)
    # a format-2 store (no sharp arrays, no cut) still loads, as the cell model alone
    store = FieldStore.open(path)
    v2 = dataclasses.replace(store.meta, format_version=2)
    (path / HEADER_NAME).write_text(json.dumps(_header_json(v2)))
    for npz in [store.tile_path(k) for k in store.keys()] + [path / SmoothTransport.shared_file]:
        with np.load(npz) as data:
            kept = {k: data[k] for k in data.files if not k.startswith("sharp_")}
        kept.update(format_version=np.int64(2), fingerprint=np.array(v2.fingerprint()))
        np.savez(npz, **kept)
    old, meta = load_field(path)
    assert meta.format_version == 2 and old.sharp is None
    np.testing.assert_array_equal(old.coeffs, tiled.coeffs)


def test_transport_map_of_a_sharp_pixel_shows_its_texels(fitted):
    *_, field, _, _, _ = fitted
    from stages.smooth.diagnostics import transport_map

    s = field.sharp
    q = s.pixels.tolist().index(0)
    picture = transport_map(field, 0)
    r0, c0 = s.origin[q]
    k = int(np.argmax(s.weights[q].sum(axis=0)))
    row, col = r0 + k // s.window, (c0 + k % s.window) % field.map_width
    assert (row, col) == MIRROR_TEXEL
    assert picture[row, col].sum() == pytest.approx(picture.sum(axis=2).max())


# --- the kernels' floating-point semantics (issue 18, item 1) ---------------------------

def _ieee_unsafe_flags(kernel):
    from numba.core.cpu import FastMathOptions

    return FastMathOptions(kernel.targetoptions.get("fastmath", False)).flags & {"nnan", "ninf", "fast"}


def test_smooth_kernels_keep_nan_and_infinity_semantics():
    from stages.smooth import render, sharp

    for kernel in (sharp._best_texels, sharp._fit_windows, sharp._apply, sharp.refine_pixel,
                   render._render_half):
        assert not _ieee_unsafe_flags(kernel), kernel.__name__


def _reference_best_texel(lum, centred, row_lo, row_hi, col_lo, col_n, train):
    """Plain loops in float64: the first texel (row-major in the region) of largest
    correlation with ``centred`` over the ``train`` frames (a constant texel: 0)."""
    width = lum.shape[1]
    y = centred[train].astype(np.float64)
    best, where = None, None
    for r in range(row_lo, row_hi):
        for j in range(col_n):
            c = (col_lo + j) % width
            x = lum[r, c, train].astype(np.float64)
            x = x - x.mean()
            score = float(x @ y / np.linalg.norm(x)) if np.linalg.norm(x) > 1e-6 else 0.0
            if best is None or score > best:
                best, where = score, (r, c)
    return where


@pytest.mark.parametrize("case", ["random", "random_held", "equal", "tiny"])
def test_best_texel_search_matches_loops_and_never_falls_to_texel_0_0(case):
    from stages.smooth.sharp import _best_texels

    rng = np.random.default_rng(5)
    lum = rng.standard_normal((8, 32, 20)).astype(np.float32)
    centred = rng.standard_normal((6, 20))
    skip = (5, 9) if case == "random_held" else (0, 0)
    train = np.ones(20, bool)
    train[skip[0]:skip[1]] = False
    centred[:, ~train] = 0
    centred[:, train] -= centred[:, train].mean(axis=1, keepdims=True)
    if case == "equal":        # a constant pixel: every candidate correlates 0
        centred[:] = 0
    elif case == "tiny":       # equal texels, constant over the frames: all correlate 0
        lum[:] = np.float32(1e-30)
    row_lo, row_hi = np.array([2, 3, 0, 5, 1, 4]), np.array([5, 6, 3, 8, 4, 7])
    col_lo, col_n = np.array([10, 30, 20, 3, 27, 8]), np.array([6, 5, 3, 4, 9, 2])
    out = np.zeros((6, 2), np.int64)
    _best_texels(lum, centred, row_lo, row_hi, col_lo, col_n, *skip, out)
    for p in range(6):
        assert tuple(out[p]) == _reference_best_texel(lum, centred[p], row_lo[p], row_hi[p],
                                                      col_lo[p], col_n[p], train)
    if case in ("equal", "tiny"):            # no region holds texel (0, 0): the first candidate
        np.testing.assert_array_equal(out, np.c_[row_lo, col_lo])


# --- the leave-one-day-out check chooses each day's window without that day (item 2) -----

def _noise_scene(n, n_noisy, sigma):
    """Diffuse pixels, then ``n_noisy`` diffuse pixels with zero-mean noise: whatever texel
    their luminance correlates with best is a fluke of the noise."""
    lights = _lights(np.random.default_rng(3), n)
    omega = latlong.solid_angles(MAP_H)[:MAP_H // 2, None, None]
    theta = (np.arange(MAP_H // 2) + 0.5) / MAP_H * np.pi
    diffuse = np.einsum("r,nrcx->nx", np.cos(theta), lights[:, :MAP_H // 2] * omega)
    clean = diffuse[:, None] * np.linspace(0.2, 0.7, 4 * n_noisy)[None, :, None]
    noise = np.random.default_rng(4).normal(0, sigma, (n, n_noisy, 1)) * diffuse.mean(axis=0)
    return lights, np.concatenate([clean, 0.5 * diffuse[:, None] + noise], axis=1)[:, None]


def _reference_window(grid, lights, lum, train, window):
    """First texel (row, column) of the window of a pixel of luminance ``lum`` (N,), chosen
    on the ``train`` frames by plain loops: the best correlating cell, then the best
    texel of the 3 x 3 cells round it."""
    def corr(x):
        x, y = x[train] - x[train].mean(), lum[train] - lum[train].mean()
        return float(x @ y / (np.linalg.norm(x) * np.linalg.norm(y))) if np.linalg.norm(x) > 1e-9 else 0.0

    texel_lum = texel_powers(lights, grid).astype(np.float64).sum(axis=3)     # (N, band, W)
    cells = cell_integrals(lights, grid).sum(axis=2)
    cell = max(range(grid.n_cells), key=lambda k: corr(cells[:, k]))
    row, col = divmod(cell, grid.cols)
    rows = range(grid.row_edges[max(row - 1, 0)], grid.row_edges[min(row + 2, grid.rows)])
    cols = [c % grid.map_width for k in (col - 1, col, col + 1)
            for c in range(grid.col_edges[k % grid.cols], grid.col_edges[k % grid.cols + 1])]
    r, c = max(((r, c) for r in rows for c in cols), key=lambda t: corr(texel_lum[:, t[0], t[1]]))
    band = texel_lum.shape[1]
    return min(max(r - window // 2, 0), band - window), (c - window // 2) % grid.map_width


def _reference_keeps(field, basis, lights, obs, smooth, groups, *, leaky):
    """Whether a pixel keeps its refinement, by scipy's NNLS per day held out: each day's
    window chosen without that day, or (``leaky``) once on every frame."""
    from stages.smooth.sharp import MIN_TRAINING_GAIN

    f, w = basis.frame_weights, field.sharp.window
    texels = texel_powers(lights, field.grid).astype(np.float64)
    everything = np.ones(len(obs), bool)

    def design(origin, c):
        cols = (origin[1] + np.arange(w)) % lights.shape[2]
        win = texels[:, origin[0]:origin[0] + w][:, :, cols, c].reshape(len(obs), -1)
        return np.c_[win, smooth[:, c]] * f[:, None]

    def fit(origin, c, train):
        return scipy_nnls(design(origin, c)[train], (f * obs[:, c])[train])[0]

    lum = obs.sum(axis=1)
    origin = _reference_window(field.grid, lights, lum, everything, w)
    rss = sum(np.sum((design(origin, c) @ fit(origin, c, everything) - f * obs[:, c]) ** 2)
              for c in range(3))
    if rss > (1 - MIN_TRAINING_GAIN) * np.sum((f[:, None] * (smooth - obs)) ** 2):
        return False
    cv_sharp = cv_smooth = 0.0
    for day in np.unique(groups):
        held = groups == day
        fold = origin if leaky else _reference_window(field.grid, lights, lum, ~held, w)
        for c in range(3):
            cv_sharp += np.sum((design(fold, c)[held] @ fit(fold, c, ~held) - (f * obs[:, c])[held]) ** 2)
            cv_smooth += np.sum((f * (smooth[:, c] - obs[:, c]))[held] ** 2)
    return cv_sharp < cv_smooth


def test_each_held_out_day_has_its_window_chosen_without_it():
    lights, images = _noise_scene(18, 150, 0.3)
    groups = np.repeat(np.arange(6), 3)
    params = dataclasses.replace(PARAMS, sharp_max_fraction=1.0, cv_blocks=6)  # a fold per day
    field, basis = fit_smooth(lights, images, params, groups=groups)
    plain = dataclasses.replace(field, sharp=None)
    smooth = render_smooth_batch(plain, lights).astype(np.float64)[:, 0]
    error = pixel_error(basis, cell_integrals(lights, field.grid), images, plain.coeffs, plain.scale)
    candidates = np.flatnonzero(error.ravel() > basis.sharp_cut)
    honest, leaky = [], []
    for p in candidates:
        obs = images[:, 0, p].astype(np.float64)
        args = (field, basis, lights, obs, smooth[:, p], groups)
        honest += [p] if _reference_keeps(*args, leaky=False) else []
        leaky += [p] if _reference_keeps(*args, leaky=True) else []
    assert set(honest) < set(leaky)           # the scene leaks: flukes a leaky check keeps
    assert field.sharp.pixels.tolist() == honest


# --- the render's kernel has no bounds checks: its wrapper and the loader check (item 3) --

def _one_sharp_pixel(**change):
    from stages.smooth.sharp import SharpPixels

    arrays = dict(pixels=np.array([2], np.int64), origin=np.array([[1, 30]], np.int32),
                  weights=np.ones((1, 3, 9), np.float32), gain=np.ones((1, 3), np.float32), window=3)
    return SharpPixels(**{**arrays, **change})


@pytest.mark.parametrize("change, match", [
    ({"pixels": np.array([5], np.int64)}, "sharp.pixels"),
    ({"pixels": np.array([-1], np.int64)}, "sharp.pixels"),
    ({"origin": np.array([[-1, 0]], np.int32)}, "sharp.origin rows"),
    ({"origin": np.array([[6, 0]], np.int32)}, "sharp.origin rows"),
    ({"origin": np.array([[0, 32]], np.int32)}, "sharp.origin columns"),
    ({"origin": np.array([[0, -3]], np.int32)}, "sharp.origin columns"),
    ({"origin": np.array([[0, 0]], np.int64)}, "sharp.origin"),
    ({"pixels": np.array([2], np.int32)}, "sharp.pixels"),
    ({"weights": np.ones((1, 3, 4), np.float32)}, "sharp.weights"),
    ({"window": 9, "weights": np.ones((1, 3, 81), np.float32)}, "sharp.window"),
])
def test_apply_sharp_refuses_indices_outside_the_render_or_the_map(change, match):
    from stages.errors import InputError
    from stages.smooth.sharp import apply_sharp

    texels = np.ones((2, 8, 32, 3), np.float32)             # 8 texel rows, 32 columns
    out = np.zeros((2, 5, 3), np.float32)                   # 5 pixels
    apply_sharp(_one_sharp_pixel(), texels, out)            # in range: fine (wraps in longitude)
    np.testing.assert_array_equal(out[:, 2], 9.0)
    with pytest.raises(InputError, match=match):
        apply_sharp(_one_sharp_pixel(**change), texels, out)


def test_a_store_with_a_window_outside_the_map_is_refused(fitted, tmp_path):
    from pipeline.errors import FieldFormatError

    lights, images, groups, *_ = fitted
    path = tmp_path / "s.relume"
    tiled_field(lights, images, PARAMS, path, groups=groups, tile=(1, 8), progress=False)
    store = FieldStore.open(path)
    tile = store.tile_path(store.keys()[0])
    with np.load(tile) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["sharp_origin"][0, 0] = -1                       # a negative texel row
    np.savez(tile, **arrays)
    with pytest.raises(FieldFormatError, match="windows on the 32x16 map|sharp.origin rows"):
        load_field(path)
