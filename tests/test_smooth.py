"""The smooth shared light-transport model (issue 10) against slow, plainly correct references.

The reference here solves every pixel's regularised weighted least squares on its own
(stacked ``[F A; sqrt(lam s) D] t = [F b; 0]`` with D the incidence matrix of the cell
grid, by ``numpy.linalg.lstsq``), integrates cells by plain loops, and builds the
Laplacian from an explicit edge list: none of the model's closed forms, Grams or SATs.
"""

import dataclasses

import numpy as np
import pytest

from stages import latlong
from stages.errors import InputError
from stages.fit import FitParams, fit_field
from stages.latlong import resample_latlong
from stages.lights import sliding_bars
from stages.relight import render_batch
from stages.smooth import (CellGrid, SmoothField, SmoothParams, cell_grid, cell_integrals, fit_basis,
                           fit_smooth, frame_weights, image_gram, pixel_coefficients,
                           project_lights, render_smooth, render_smooth_batch)
from stages.smooth.model import GRAM_RTOL, fold_labels
from stages.synthetic.sky import sky_sequence
from stages.synthetic.transport import make_scene

#: Cell integrals (float64 SAT differences) against plain float64 loop sums, relative
#: to the map's total power (a 1e5 sun included).
CELL_RTOL = 1e-12
#: Predicted values of the full-rank model (float32 basis, float64 projector) against the
#: dense per-pixel float64 solve, relative to the RMS of the reference values of the light.
REFERENCE_RTOL = 1e-4
#: The same through the stored float16 coefficients and the float32 renderer.
RENDER_REFERENCE_RTOL = 3e-3
#: Renderer (float32 products) against float64 evaluation of the stored field's transport.
RENDER_RTOL = 1e-5
#: Cross-validation curve from the Grams against explicit refits of every pixel.
CV_RTOL = 1e-6
#: The same curve from float32 image Grams: their 1e-7 relative error is divided by the
#: held-out residual's share of the energy (rel RMS 0.025: 6e-4), 1e-4 measured.
CV_FLOAT32_RTOL = 1e-3
#: Relative training residual from the Grams (float32 ``L' b`` cancelling against
#: ``b . b``) against the explicit float64 residual: absolute, on the relative RMS.
RESIDUAL_ATOL = 1e-4
#: End to end on the exact-transport scene: median held-out image relative RMS must stay
#: under this (measured 0.040, held-out skies and vertical bars together; the paper's
#: kernels without correction 0.076) and under the kernels on the same data.
RECOVERY_BOUND = 0.06

MAP_H = 16                     # maps 32x16; upper band 8 rows
PARAMS = SmoothParams(cell_rows=4, cell_cols=8, rank=32, lam=0.1, neighbours=0.0)   # 32 cells


# The per-pixel solve is tested here pixel by pixel (neighbours=0.0): the prior across
# pixels has its own dense reference (tests/test_smooth_neighbours.py).

# --- slow references -------------------------------------------------------------------

def reference_cells(lights, grid):
    omega = latlong.solid_angles(lights.shape[1])
    out = np.zeros((lights.shape[0], grid.n_cells, 3))
    k = 0
    for i in range(grid.rows):
        for j in range(grid.cols):
            for r in range(grid.row_edges[i], grid.row_edges[i + 1]):
                block = lights[:, r, grid.col_edges[j]:grid.col_edges[j + 1]].astype(np.float64)
                out[:, k] += block.sum(axis=1) * omega[r]
            k += 1
    return out


def reference_incidence(rows, cols):
    """(edges, cells) incidence matrix of the 4-neighbour grid, wrapping in longitude."""
    edges = set()
    for i in range(rows):
        for j in range(cols):
            if i + 1 < rows:
                edges.add((i * cols + j, (i + 1) * cols + j))
            if cols > 1:
                a, b = i * cols + j, i * cols + (j + 1) % cols
                edges.add((min(a, b), max(a, b)))
    D = np.zeros((len(edges), rows * cols))
    for e, (a, b) in enumerate(sorted(edges)):
        D[e, a], D[e, b] = 1.0, -1.0
    return D


def reference_transport(cells, images, lam, rows, cols, weighting="median_norm", f=None):
    """(P, 3, n_cells) per-pixel regularised weighted least squares, one lstsq each (frame
    weights ``f``, default from ``weighting``)."""
    n = images.shape[0]
    B = images.reshape(n, -1, 3).astype(np.float64)
    norms = np.sqrt((B ** 2).sum(axis=(1, 2)))
    if f is None:
        f = np.median(norms[norms > 0]) / np.where(norms > 0, norms, np.inf) \
            if weighting == "median_norm" else np.ones(n)
    D = reference_incidence(rows, cols)
    out = np.zeros((B.shape[1], 3, cells.shape[1]))
    for c in range(3):
        FA = f[:, None] * cells[:, :, c]
        s = (FA ** 2).sum() / np.trace(D.T @ D)
        M = np.vstack([FA, np.sqrt(lam * s) * D])
        for p in range(B.shape[1]):
            rhs = np.concatenate([f * B[:, p, c], np.zeros(len(D))])
            out[p, c] = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return out


def reference_values(transport, light_cells):
    """(F, P, 3) values of the transports (P, 3, m) under lights' cells (F, m, 3)."""
    return np.einsum("pcm,fmc->fpc", transport, light_cells)


# --- data ------------------------------------------------------------------------------

def random_lights(rng, n, h=MAP_H):
    maps = rng.gamma(2.0, 0.5, (n, h, 2 * h, 3)).astype(np.float32)
    maps *= rng.uniform(0.5, 2.0, (n, 1, 1, 3)).astype(np.float32)
    return maps


def linear_images(rng, lights, grid, shape=(5, 6)):
    """Images of random non-negative smooth-ish transports (exact in the cell model)."""
    cells = reference_cells(lights, grid)
    t = rng.uniform(0, 1, (shape[0] * shape[1], 3, grid.n_cells)) ** 3
    images = np.einsum("pcm,nmc->npc", t, cells).reshape(len(lights), *shape, 3)
    return images.astype(np.float32), cells


def rel_rms(pred, truth):
    return np.sqrt(((pred - truth) ** 2).mean() / (truth ** 2).mean())


# --- params and grid -------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("cell_rows", 0), ("cell_cols", 1.5), ("coverage", "lower"), ("rank", 0), ("lambdas", ()),
    ("lambdas", (0.1, -1.0)), ("lam", 0.0), ("frame_weighting", "energy"), ("ridge", 0.0),
    ("cv_blocks", 1), ("sharp_window", -1), ("sharp_max_fraction", 1.5)])
def test_params_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(InputError, match=field):
        SmoothParams(**{field: value})


def test_cell_grid_clamps_to_the_map_and_covers_the_band():
    demo = cell_grid(32, SmoothParams())                  # 64x32 demo maps
    assert (demo.rows, demo.cols) == (16, 64)
    np.testing.assert_array_equal(demo.row_edges, np.arange(17))
    big = cell_grid(256, SmoothParams())
    assert (big.rows, big.cols, big.row_edges[-1], big.col_edges[-1]) == (16, 64, 128, 512)
    assert np.all(np.diff(big.row_edges) == 8) and np.all(np.diff(big.col_edges) == 8)
    full = cell_grid(256, SmoothParams(coverage="full", cell_rows=32))
    assert full.row_edges[-1] == 256 and full.n_cells == 32 * 64
    rects = full.rects()
    area = ((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])).sum()
    assert area == 256 * 512


def test_laplacian_and_its_eigenbasis_against_an_edge_list():
    for rows, cols in ((4, 8), (3, 2), (5, 1), (1, 6), (1, 1)):
        grid = cell_grid(64, SmoothParams(cell_rows=rows, cell_cols=cols, coverage="full"))
        D = reference_incidence(rows, cols)
        np.testing.assert_allclose(grid.laplacian(), D.T @ D, atol=1e-12)
        values, vectors = grid.laplacian_eigen()
        np.testing.assert_allclose(vectors @ np.diag(values) @ vectors.T, D.T @ D, atol=1e-12)
        np.testing.assert_allclose(vectors.T @ vectors, np.eye(grid.n_cells), atol=1e-12)
        assert values[0] == 0 and (values[1:] > 1e-9).all()


def test_cell_integrals_against_loops_with_a_sun(rng):
    lights = random_lights(rng, 3)
    lights[1, 2, 5] = 1e5                              # a sun
    for coverage in ("upper", "full"):
        grid = cell_grid(MAP_H, SmoothParams(cell_rows=3, cell_cols=5, coverage=coverage))
        got = cell_integrals(lights, grid)
        ref = reference_cells(lights, grid)
        assert got.shape == (3, 15, 3) and got.dtype == np.float64
        scale = ref.sum(axis=1, keepdims=True)
        assert np.abs(got - ref).max() <= CELL_RTOL * scale.max()
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=CELL_RTOL * scale.max())


def test_a_bright_pixel_lands_in_its_cell():
    h = 32
    grid = cell_grid(h, SmoothParams(cell_rows=4, cell_cols=8))   # 4 x 4 map pixels per cell
    # +z at 45 degrees elevation: image centre column, a quarter of the way down
    col, row = latlong.direction_to_pixel(np.array([0.0, 1.0, 1.0]), h)
    assert (int(col), int(row)) == (h, h // 4)
    light = np.zeros((1, h, 2 * h, 3), np.float32)
    light[0, int(row), int(col)] = [1.0, 2.0, 3.0]
    cells = cell_integrals(light, grid)[0]
    # row 8 of a 32-row map lies in cell row 2 (rows 8-11); column 32 in cell column 4
    expected = 2 * grid.cols + 4
    assert np.flatnonzero(cells[:, 0]) .tolist() == [expected]
    omega = latlong.solid_angles(h)[int(row)]
    np.testing.assert_allclose(cells[expected], omega * np.array([1.0, 2.0, 3.0]), rtol=1e-12)
    # a pixel below the horizon is outside the upper hemisphere's cells
    light[0] = 0
    light[0, h - 3, 5] = 1.0
    assert not cell_integrals(light, grid).any()


# --- Grams -----------------------------------------------------------------------------

def _assert_gram_close(gram, reference):
    """Within the float32 chunk products' bound, relative to the largest entry per channel."""
    for c in range(3):
        assert np.abs(gram[c] - reference[c]).max() <= GRAM_RTOL * np.abs(reference[c]).max()


def test_grams_of_tiles_add_up_to_the_whole(rng):
    images = rng.uniform(0, 1, (7, 10, 12, 3)).astype(np.float32)
    mask = rng.uniform(size=(10, 12)) > 0.3
    whole = image_gram(images, mask)
    B = images.reshape(7, -1, 3)[:, mask.ravel()].astype(np.float64)
    _assert_gram_close(whole, np.einsum("npc,mpc->cnm", B, B))
    tiles = sum(image_gram(images[:, r0:r0 + 5, c0:c0 + 4], mask[r0:r0 + 5, c0:c0 + 4])
                for r0 in (0, 5) for c0 in (0, 4, 8))
    _assert_gram_close(tiles, whole)


def test_float32_gram_of_many_pixels_against_float64(rng):
    """Several chunks of pixels spanning six decades (a sunlit few among dim ones): the
    float32 chunk products stay within GRAM_RTOL of the float64 Gram, and the frame
    weights from them agree to 1e-6."""
    n, h, w = 40, 96, 200                     # 19200 pixels: three chunks
    images = (rng.lognormal(0.0, 1.0, (n, h, w, 3))
              * np.where(rng.uniform(size=(1, h, w, 1)) < 0.01, 1e4, 1.0)).astype(np.float32)
    gram = image_gram(images)
    B = images.reshape(n, -1, 3).astype(np.float64)
    reference = np.einsum("npc,mpc->cnm", B, B)
    _assert_gram_close(gram, reference)
    np.testing.assert_allclose(frame_weights(gram, "median_norm"),
                               frame_weights(reference, "median_norm"), rtol=1e-6)


def test_frame_weights_equalise_frame_norms(rng):
    images = rng.uniform(0, 1, (5, 4, 4, 3)) * np.array([1, 10, 1e4, 0, 3])[:, None, None, None]
    gram = image_gram(images)
    f = frame_weights(gram, "median_norm")
    norms = np.sqrt((images ** 2).sum(axis=(1, 2, 3)))
    assert f[3] == 0
    lit = norms > 0
    np.testing.assert_allclose(f[lit] * norms[lit], np.median(norms[lit]), rtol=1e-12)
    np.testing.assert_array_equal(frame_weights(gram, "none"), np.ones(5))


def test_a_dim_frame_keeps_its_large_weight_in_the_fit(rng):
    """Frame weights have no upper bound, deliberately: capping them at 3x the median made
    every held-out group worse. A frame 1000x dimmer than the others weighs 1000x more,
    and the fit is the dense solve with that weight (a capped weight moves it far more
    than REFERENCE_RTOL)."""
    grid = cell_grid(MAP_H, PARAMS)
    lights = random_lights(rng, 30)
    images, cells = linear_images(rng, lights, grid)
    other, _ = linear_images(rng, lights, grid)
    dim = 7                      # a dark sky whose frame the cell model does not fit exactly
    lights[dim] *= 1e-3
    cells[dim] *= 1e-3
    images[dim] = 1e-3 * other[dim]
    gram = image_gram(images)
    f = frame_weights(gram, "median_norm")
    assert f[dim] > 300 * np.median(f)
    lam = 0.1
    params = SmoothParams(cell_rows=4, cell_cols=8, rank=grid.n_cells, lam=lam, neighbours=0.0)
    basis = fit_basis(cell_integrals(lights, grid), gram, params, grid=grid)
    np.testing.assert_array_equal(basis.frame_weights, f)
    test_cells = reference_cells(random_lights(rng, 4), grid)
    C = np.einsum("ckn,npc->pck", basis.projector, images.reshape(30, -1, 3).astype(np.float64))
    got = np.einsum("pck,fck->fpc", C, np.einsum("fmc,mk->fck", test_cells, basis.basis.astype(np.float64)))
    ref = reference_values(reference_transport(cells, images, lam, grid.rows, grid.cols, f=f), test_cells)
    capped = reference_values(reference_transport(cells, images, lam, grid.rows, grid.cols,
                                                  f=np.minimum(f, 3 * np.median(f))), test_cells)
    for k in range(len(test_cells)):
        assert rel_rms(got[k], ref[k]) <= REFERENCE_RTOL
        assert rel_rms(capped[k], ref[k]) > 100 * REFERENCE_RTOL


# --- the fit against the dense reference -----------------------------------------------

def _case(rng, name):
    grid = cell_grid(MAP_H, PARAMS)
    n = 40
    lights = random_lights(rng, n)
    if name == "near_duplicate":
        lights[1::2] = lights[0::2] * (1 + 1e-6 * rng.standard_normal(lights[0::2].shape))
    elif name == "energy_1e4":
        lights *= np.logspace(-2, 2, n, dtype=np.float32)[:, None, None, None]
    elif name == "sun_1e5":
        lights[::3, 2, 7] = 1e5
    elif name == "fewer_frames_than_cells":
        lights = lights[:12]
    elif name == "frames_outnumber_cells":   # the solve runs in cell space
        lights = random_lights(rng, 8 * grid.n_cells)
    images, cells = linear_images(rng, lights, grid)
    images += 0.01 * images.mean() * rng.standard_normal(images.shape).astype(np.float32)  # noise
    return grid, lights, images, cells


@pytest.mark.parametrize("name", ["plain", "near_duplicate", "energy_1e4", "sun_1e5",
                                  "fewer_frames_than_cells", "frames_outnumber_cells"])
def test_full_rank_fit_matches_the_dense_reference(rng, name):
    grid, lights, images, cells = _case(rng, name)
    test = random_lights(rng, 6)
    test[0, 1, 3] = 1e5
    test_cells = reference_cells(test, grid)
    for lam in (1e-6, 0.1, 3.0):
        params = SmoothParams(cell_rows=4, cell_cols=8, rank=grid.n_cells, lam=lam, neighbours=0.0)
        basis = fit_basis(cell_integrals(lights, grid), image_gram(images), params, grid=grid)
        ref = reference_values(reference_transport(cells, images, lam, grid.rows, grid.cols),
                               test_cells)
        B = images.reshape(len(images), -1, 3).astype(np.float64)
        C = np.einsum("ckn,npc->pck", basis.projector, B)              # float64 coefficients
        v = np.einsum("fmc,mk->fck", test_cells, basis.basis.astype(np.float64))
        got = np.einsum("pck,fck->fpc", C, v)
        for f in range(len(test)):
            assert rel_rms(got[f], ref[f]) <= REFERENCE_RTOL, (name, lam, f)
    # the normal matrix is positive definite for any lambda > 0 (Cholesky succeeds)
    D = reference_incidence(grid.rows, grid.cols)
    w = basis.frame_weights
    for c in range(3):
        G = (cells[:, :, c] * w[:, None] ** 2).T @ cells[:, :, c]
        s = np.trace(G) / np.trace(D.T @ D)
        for lam in (1e-12, 1e-6, 1.0, 1e6):
            np.linalg.cholesky(G + lam * s * (D.T @ D))


def test_stored_field_renders_the_reference_within_float16(rng):
    grid, lights, images, cells = _case(rng, "sun_1e5")
    params = SmoothParams(cell_rows=4, cell_cols=8, rank=grid.n_cells, lam=0.1, neighbours=0.0)
    field, basis = fit_smooth(lights, images, params)
    assert field.coeffs.dtype == np.float16 and field.scale.dtype == np.float32
    assert basis.rank == grid.n_cells and basis.lam == 0.1 and basis.cv_curve == {}
    test = random_lights(rng, 4)
    ref = reference_values(reference_transport(cells, images, 0.1, grid.rows, grid.cols),
                           reference_cells(test, grid)).reshape(4, 5, 6, 3)
    got = render_smooth_batch(field, test)
    for f in range(4):
        assert rel_rms(got[f], np.maximum(ref[f], 0)) <= RENDER_REFERENCE_RTOL


def test_compression_keeps_the_energy_in_order_and_an_exact_low_rank_case(rng):
    grid = cell_grid(MAP_H, PARAMS)
    lights = np.repeat(random_lights(rng, 60)[..., :1], 3, axis=-1)     # grey: one K for all channels
    cells = reference_cells(lights, grid)
    # every pixel's transport is a mix of 3 fixed functions: rank 3 is exact
    basis_t = rng.uniform(0, 1, (3, grid.n_cells))
    mix = rng.uniform(0, 1, (30, 3))
    t = np.repeat((mix @ basis_t)[:, None, :], 3, axis=1)                  # (P, 3, m)
    images = np.einsum("pcm,nmc->npc", t, cells).reshape(60, 5, 6, 3)
    full = fit_basis(cells, image_gram(images), SmoothParams(cell_rows=4, cell_cols=8, rank=32,
                                                             lam=0.1), grid=grid)
    low = fit_basis(cells, image_gram(images), SmoothParams(cell_rows=4, cell_cols=8, rank=3,
                                                            lam=0.1), grid=grid)
    e = full.component_energy
    assert np.all(np.diff(e) <= 1e-15) and abs(e.sum() - 1) < 1e-9 and e[:3].sum() > 1 - 1e-9
    test_cells = reference_cells(random_lights(rng, 3), grid)
    B = images.reshape(60, -1, 3)

    def values(b):
        C = np.einsum("ckn,npc->pck", b.projector, B)
        return np.einsum("pck,fck->fpc", C, np.einsum("fmc,mk->fck", test_cells,
                                                      b.basis.astype(np.float64)))
    assert rel_rms(values(low), values(full)) <= REFERENCE_RTOL


def test_cv_curve_matches_explicit_refits_and_picks_its_minimum(rng):
    grid, lights, images, cells = _case(rng, "plain")
    groups = np.repeat(np.arange(4), 10)
    lambdas = (0.01, 0.3)
    params = SmoothParams(cell_rows=4, cell_cols=8, rank=8, lambdas=lambdas, neighbours=0.0)
    basis = fit_basis(cells, image_gram(images.astype(np.float64)), params, grid=grid, groups=groups)
    # the float32 Grams of float32 images: the same choice, the curve within CV_FLOAT32_RTOL
    basis32 = fit_basis(cells, image_gram(images.astype(np.float32)), params, grid=grid, groups=groups)
    assert basis32.lam == basis.lam
    for lam in lambdas:
        assert basis32.cv_curve[lam] == pytest.approx(basis.cv_curve[lam], rel=CV_FLOAT32_RTOL)
    n = len(images)
    B = images.reshape(n, -1, 3).astype(np.float64)
    norms = np.sqrt((B ** 2).sum(axis=(1, 2)))
    f_all = np.median(norms) / norms
    D = reference_incidence(grid.rows, grid.cols)
    for lam in lambdas:
        errors = []
        for g in range(4):
            held, train = groups == g, groups != g
            pred = np.zeros((held.sum(), B.shape[1], 3))
            for c in range(3):
                FA = f_all[train, None] * cells[train, :, c]
                s = (FA ** 2).sum() / np.trace(D.T @ D)
                M = np.vstack([FA, np.sqrt(lam * s) * D])
                rhs = np.vstack([f_all[train, None] * B[train, :, c], np.zeros((len(D), B.shape[1]))])
                t = np.linalg.lstsq(M, rhs, rcond=None)[0]                # (m, P)
                pred[:, :, c] = cells[held, :, c] @ t
            errors += [rel_rms(p, b) for p, b in zip(pred, B[held])]
        assert basis.cv_curve[lam] == pytest.approx(np.median(errors), rel=CV_RTOL)
    assert basis.lam == min(basis.cv_curve, key=basis.cv_curve.get)


def test_a_second_cross_validation_reuses_the_basis_only_for_the_same_lambda(rng):
    grid, lights, images, cells = _case(rng, "plain")
    groups = np.repeat(np.arange(4), 10)
    params = SmoothParams(cell_rows=4, cell_cols=8, rank=8, lambdas=(0.01, 0.3))
    gram = image_gram(images)
    first = fit_basis(cells, gram, params, grid=grid, groups=groups)
    cv_gram = image_gram(images[:, :2])
    fresh = fit_basis(cells, gram, params, grid=grid, groups=groups, cv_gram=cv_gram)
    again = fit_basis(cells, gram, params, grid=grid, groups=groups, cv_gram=cv_gram, previous=first)
    assert again.cv_curve == fresh.cv_curve
    if fresh.lam == first.lam:
        assert again.basis is first.basis
    np.testing.assert_array_equal(again.basis, fresh.basis)
    np.testing.assert_array_equal(again.projector, fresh.projector)
    # a previous basis of another lambda is not reused: the basis of the chosen one is fitted
    other = dataclasses.replace(first, lam=0.3 if first.lam != 0.3 else 0.01)
    moved = fit_basis(cells, gram, params, grid=grid, groups=groups, previous=other)
    assert moved.lam == first.lam
    np.testing.assert_array_equal(moved.basis, first.basis)


# --- rendering -------------------------------------------------------------------------

def test_render_equals_float64_transport_dotted_with_cells(rng):
    grid, lights, images, _ = _case(rng, "plain")
    field, _ = fit_smooth(lights, images, SmoothParams(cell_rows=4, cell_cols=8, rank=10, lam=0.1, neighbours=0.0))
    test = random_lights(rng, 5)
    test[2, 3, 9] = 1e5
    C = field.coeffs.astype(np.float64) * field.scale[:, None, None]
    T = np.einsum("mk,pck->pcm", field.basis.astype(np.float64), C)     # each pixel's V C_p
    ref = np.maximum(reference_values(T, reference_cells(test, grid)), 0).reshape(5, 5, 6, 3)
    got = render_smooth_batch(field, test, batch=2)
    assert got.shape == (5, 5, 6, 3) and got.dtype == np.float32
    for f in range(5):
        assert rel_rms(got[f], ref[f]) <= RENDER_RTOL
        np.testing.assert_allclose(render_smooth(field, test[f]), got[f], rtol=RENDER_RTOL,
                                   atol=RENDER_RTOL * np.abs(got[f]).max())
    reused = np.full_like(got, np.nan)
    assert render_smooth_batch(field, test, batch=2, out=reused) is reused
    np.testing.assert_array_equal(reused, got)
    # a batch above _FUSED_FRAMES takes the float32 products: the same values
    np.testing.assert_allclose(render_smooth_batch(field, test, batch=5), got,
                               rtol=RENDER_RTOL, atol=RENDER_RTOL * np.abs(got).max())
    with pytest.raises(InputError, match="out"):
        render_smooth(field, test[0], out=np.empty((5, 6, 3), np.float64))
    v = project_lights(field, test)
    assert v.shape == (5, 3, 10) and v.dtype == np.float32


def test_negative_outputs_are_clipped_and_counted():
    grid = cell_grid(8, SmoothParams(cell_rows=2, cell_cols=4))
    coeffs = np.zeros((3, 3, 8), np.float16)
    coeffs[0] = -1.0                                      # a pixel that goes negative
    coeffs[1] = 0.5
    coeffs[2, 1] = -0.25                                  # only its green channel does
    coeffs[2, [0, 2]] = 0.25
    field = SmoothField(height=1, width=3, map_height=8, map_width=16, grid=grid,
                        basis=np.eye(8, dtype=np.float32), coeffs=coeffs,
                        scale=np.array([2.0, 1.0, 4.0], np.float32), lam=0.1)
    lights = np.ones((6, 8, 16, 3), np.float32)
    for batch in (2, 6):  # the fused kernel and the BLAS path count alike
        negatives = np.zeros(6, np.int64)
        out = render_smooth_batch(field, lights, batch=batch, negatives=negatives)
        assert (out >= 0).all()
        np.testing.assert_array_equal(negatives, [4] * 6)
    power = cell_integrals(lights[:1], grid)[0, :, 0].sum()
    np.testing.assert_allclose(out[0, 0, 1], 0.5 * power, rtol=1e-6)
    np.testing.assert_allclose(out[0, 0, 2], [power, 0.0, power], rtol=1e-6)
    assert field.nbytes() == coeffs.nbytes + 12 + 8 * 8 * 4 + grid.row_edges.nbytes \
        + grid.col_edges.nbytes


def test_lights_of_another_size_are_resampled_keeping_energy(rng):
    grid, lights, images, _ = _case(rng, "plain")
    field, _ = fit_smooth(lights, images, PARAMS)
    fine = rng.uniform(0, 1, (2, 4 * MAP_H, 8 * MAP_H, 3)).astype(np.float32)
    np.testing.assert_allclose(render_smooth_batch(field, fine),
                               render_smooth_batch(field, resample_latlong(fine, MAP_H)), rtol=1e-5)
    with pytest.raises(InputError, match="lights"):
        render_smooth(field, np.ones((16, 16, 3), np.float32))


def test_pixel_coefficients_by_tile_and_mask(rng):
    grid, lights, images, _ = _case(rng, "plain")
    mask = np.ones((5, 6), bool)
    mask[1, 2] = mask[4, 0] = False
    field, basis = fit_smooth(lights, images, PARAMS, mask=mask)
    assert not field.coeffs[[1 * 6 + 2, 4 * 6]].any() and not field.scale[[8, 24]].any()
    top, _ = pixel_coefficients(basis, images[:, :3], mask[:3])
    bottom, _ = pixel_coefficients(basis, images[:, 3:], mask[3:])
    tiles = np.concatenate([top, bottom]).astype(np.float32)
    np.testing.assert_allclose(tiles, field.coeffs.astype(np.float32), rtol=1e-3, atol=1e-3)
    assert not render_smooth(field, lights[0])[1, 2].any()


@pytest.mark.parametrize("name", ["plain", "energy_1e4", "sun_1e5"])
def test_one_pass_coefficients_and_residuals_against_float64(rng, name):
    """pixel_fit's residuals (from the Grams L'b, L'L) equal the float64 residual of the
    stored coefficients' explicit prediction within RESIDUAL_ATOL, its coefficients are
    pixel_coefficients' (to float16's last place), and diagnostics.pixel_error agrees."""
    from stages.smooth.diagnostics import pixel_error
    from stages.smooth.model import pixel_fit

    grid, lights, images, cells = _case(rng, name)
    images = np.concatenate([images, images[:, :, ::-1] * 3.0], axis=1)          # (N, 10, 6, 3)
    images[:, 0, 0] = np.einsum("nm,m->n", cells[:, :, 0], rng.uniform(0, 1, grid.n_cells))[:, None]
    mask = np.ones(images.shape[1:3], bool)
    mask[2, 3] = False
    _, basis = fit_smooth(lights, images, PARAMS, mask=mask)
    coeffs, scale, error = pixel_fit(basis, cells, images, mask)
    plain_coeffs, plain_scale = pixel_coefficients(basis, images, mask)
    # one stacked product rounds as the projector's alone to float16's last place
    np.testing.assert_allclose(coeffs.astype(np.float32), plain_coeffs.astype(np.float32), atol=1e-3)
    np.testing.assert_allclose(scale, plain_scale, rtol=1e-6)
    c = coeffs.astype(np.float64) * scale[:, None, None].astype(np.float64)         # (P, 3, r)
    pred = np.einsum("nmc,mr,pcr->npc", cells, basis.basis.astype(np.float64), c)
    b = images.reshape(len(images), -1, 3).astype(np.float64)
    reference = np.sqrt(((pred - b) ** 2).sum(axis=(0, 2)) / (b ** 2).sum(axis=(0, 2)))
    reference[~mask.ravel()] = 0.0
    np.testing.assert_allclose(error.ravel(), reference, rtol=0, atol=RESIDUAL_ATOL)
    assert error[2, 3] == 0
    np.testing.assert_allclose(pixel_error(basis, cells, images, coeffs, scale, mask), error,
                               rtol=0, atol=RESIDUAL_ATOL)


# --- bad input -------------------------------------------------------------------------

def test_bad_inputs_raise_input_errors(rng):
    grid, lights, images, cells = _case(rng, "plain")
    gram = image_gram(images)
    with pytest.raises(InputError, match="gram"):
        fit_basis(cells, gram[:, :5, :5], PARAMS, grid=grid)
    with pytest.raises(InputError, match="cells"):
        fit_basis(cells[:, :7], gram, PARAMS, grid=grid)
    with pytest.raises(InputError, match="groups"):
        fit_basis(cells, gram, SmoothParams(cell_rows=4, cell_cols=8), grid=grid,
                  groups=np.zeros(len(images), int))
    with pytest.raises(InputError, match="black"):
        fit_basis(np.zeros_like(cells), gram, PARAMS, grid=grid)
    with pytest.raises(InputError, match="32x16"):
        cell_integrals(random_lights(rng, 1, h=8), grid)
    bad = images.copy()
    bad[3, 2, 1, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        image_gram(bad)
    with pytest.raises(InputError, match="mask"):
        image_gram(images, np.ones((6, 5), bool))
    with pytest.raises(InputError, match="frames"):
        fit_smooth(lights[:10], images, PARAMS)
    assert isinstance(grid, CellGrid)


# --- end to end on the exact-transport scene ---------------------------------------------

SITE = (42.36, -71.06)
DAY0 = 1717200000.0


def _sky_times(n, day0, days, seed):
    from stages.solar import solar_position
    rng = np.random.default_rng(seed)
    t = DAY0 + (day0 + rng.uniform(0, days, 6 * n)) * 86400.0
    elevation, _ = solar_position(t, *SITE)
    return np.sort(t[elevation > np.deg2rad(3.0)][:n])


def test_recovers_the_exact_transport_scene_better_than_the_kernels():
    h = MAP_H
    scene = make_scene(24, 32, h, seed=5)
    times = _sky_times(120, 0, 4, seed=1)
    train = sky_sequence(times, *SITE, h, seed=1).maps
    test = np.concatenate([sky_sequence(_sky_times(30, 10, 3, seed=2), *SITE, h, seed=2).maps,
                           sliding_bars(h, positions=6)])
    images, truth = scene.render(train), scene.render(test)
    groups = ((times - DAY0) // 86400).astype(np.int64)
    field, basis = fit_smooth(train, images, SmoothParams(rank=40), groups=groups)
    assert basis.lam in SmoothParams().lambdas and len(basis.cv_curve) == 5
    smooth_err = np.median([rel_rms(p, t) for p, t in zip(render_smooth_batch(field, test), truth)])
    kernels = fit_field(train, images, FitParams(spatial_correction=False)).field
    kernel_err = np.median([rel_rms(p, t) for p, t in zip(render_batch(kernels, test), truth)])
    assert smooth_err <= RECOVERY_BOUND
    assert smooth_err < kernel_err


# --- float16 conversion ------------------------------------------------------------------

def test_half_conversion_is_bit_exact_with_numpy(rng):
    from stages.smooth._half import from_half, to_half
    every = np.arange(65536, dtype=np.uint16).view(np.float16)
    finite = every[np.isfinite(every)]
    np.testing.assert_array_equal(from_half(finite).view(np.uint32),
                                  finite.astype(np.float32).view(np.uint32))
    x = np.concatenate([rng.uniform(-1, 1, 20000), rng.uniform(-1, 1, 20000) * 1e-5,
                        rng.uniform(-1, 1, 5000) * 1e-7, [0.0, -0.0, 1.0, -1.0, 2.0 ** -25,
                                                          3 * 2.0 ** -26, 65504.0]]).astype(np.float32)
    x = np.concatenate([x, finite.astype(np.float32) + np.float32(0)])
    mid = (finite[:-1].astype(np.float64) + finite[1:].astype(np.float64)) / 2   # exact ties
    x = np.concatenate([x, mid[np.isfinite(mid)].astype(np.float32)])
    np.testing.assert_array_equal(to_half(x).view(np.uint16), x.astype(np.float16).view(np.uint16))
    with pytest.raises(InputError, match="float16"):
        to_half(np.array([1e6], np.float32))


@pytest.mark.parametrize("bits", [0x7C00, 0xFC00, 0x7E00, 0xFE01, 0x7C01])
def test_half_decoding_refuses_infinities_and_nans(bits):
    from stages.smooth._half import from_half
    values = np.array([0x3C00, bits, 0x0001], np.uint16).view(np.float16)     # 1, bad, subnormal
    with pytest.raises(InputError, match=f"flat index 1, bits {bits:#06x}"):
        from_half(values)
    with pytest.raises(InputError, match="infinities or NaNs"):
        from_half(values.reshape(1, 3), np.float32(2.0))


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan, 65520.0, -1e5])
def test_half_encoding_never_yields_infinities_or_nans(value):
    from stages.smooth._half import to_half
    with pytest.raises(InputError, match="float16"):
        to_half(np.array([0.5, value], np.float32))
    largest = to_half(np.array([65504.0, -65504.0], np.float32)).view(np.uint16)
    np.testing.assert_array_equal(largest, [0x7BFF, 0xFBFF])   # the largest finite halves


def test_more_days_than_folds_are_merged_into_runs_of_days():
    days = np.repeat(np.arange(12), 3)[np.random.default_rng(2).permutation(36)]
    labels = fold_labels(36, days, 5)
    assert sorted(set(labels.tolist())) == [0, 1, 2, 3, 4]
    for day in range(12):                                   # a day is never split
        assert len(set(labels[days == day].tolist())) == 1
    first_day = [days[labels == k].min() for k in range(5)]
    assert first_day == sorted(first_day)                   # runs of consecutive days
    assert [len(set(days[labels == k].tolist())) for k in range(5)] == [3, 3, 2, 2, 2]
    few = fold_labels(36, days % 4, 5)                      # 4 days: one fold each
    assert all(len(set((days % 4)[few == k].tolist())) == 1 for k in range(4))
