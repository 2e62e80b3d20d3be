"""What the training data constrain (issue 21, item 2): per-direction coverage and a new
light's per-pixel confidence, against plain loops over map pixels and dense transports."""

import numpy as np
import pytest

from stages import latlong
from stages.errors import InputError
from stages.smooth import SmoothParams, cell_grid, cell_integrals, fit_smooth
from stages.smooth.coverage import REFERENCE, direction_coverage, frame_confidence, light_confidence

MAP_H = 16
PARAMS = SmoothParams(cell_rows=4, cell_cols=8, rank=32, lam=0.1, sharp_window=0)
#: Confidence from two float16 relights against the float64 dense ratio.
CONFIDENCE_ATOL = 2e-3


def reference_coverage(lights, f, grid):
    """Per cell, the weighted mean-radiance exposure by plain loops over map pixels."""
    omega = latlong.solid_angles(lights.shape[1])
    rho = np.zeros(grid.n_cells)
    k = 0
    for i in range(grid.rows):
        for j in range(grid.cols):
            rows = range(grid.row_edges[i], grid.row_edges[i + 1])
            cols = slice(grid.col_edges[j], grid.col_edges[j + 1])
            area = sum(omega[r] * (cols.stop - cols.start) for r in rows)
            for n in range(len(lights)):
                power = sum(lights[n, r, cols].astype(np.float64).sum(axis=0) * omega[r] for r in rows)
                rho[k] += f[n] ** 2 * ((power / area) ** 2).sum() / 3
            k += 1
    return rho / (rho + REFERENCE * np.median(rho))


def lights_with_a_dark_cone(rng, n):
    """Random skies whose top-left cell (north, near the zenith) is never lit."""
    maps = rng.gamma(2.0, 0.5, (n, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    maps[:, :2, :4] = 0.0
    return maps


def test_coverage_against_loops_and_zero_where_never_lit(rng):
    grid = cell_grid(MAP_H, PARAMS)
    lights = lights_with_a_dark_cone(rng, 12)
    f = rng.uniform(0.5, 2.0, 12)
    cov = direction_coverage(cell_integrals(lights, grid), f, grid)
    np.testing.assert_allclose(cov, reference_coverage(lights, f, grid), rtol=1e-10)
    assert cov[0] == 0.0 and cov[1:].min() > 0.5 and cov.max() <= 1.0


def test_coverage_of_uniform_skies_is_the_same_everywhere():
    grid = cell_grid(MAP_H, PARAMS)
    cells = cell_integrals(np.ones((3, MAP_H, 2 * MAP_H, 3), np.float32), grid)
    np.testing.assert_allclose(direction_coverage(cells, np.ones(3), grid), 1 / (1 + REFERENCE),
                               rtol=1e-12)


def _field(rng):
    lights = lights_with_a_dark_cone(rng, 40)
    t = rng.uniform(0, 1, (5 * 6, 3, MAP_H, 2 * MAP_H)) ** 3
    omega = latlong.solid_angles(MAP_H)
    images = np.einsum("pchw,nhwc,h->npc", t, lights.astype(np.float64), omega)
    field, basis = fit_smooth(lights, images.reshape(40, 5, 6, 3).astype(np.float32), PARAMS)
    return field, direction_coverage(cell_integrals(lights, field.grid), basis.frame_weights, field.grid)


def test_confidence_against_the_dense_transport(rng):
    field, cov = _field(rng)
    test = rng.gamma(2.0, 0.5, (3, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    test[2, : MAP_H // 2] = 0.0       # light from below the horizon only: nothing modelled
    got = light_confidence(field, cov, test)
    # dense reference: every pixel's transport over the cells, values clipped at 0 per channel
    cells = cell_integrals(test, field.grid)
    t = np.einsum("kr,pcr->pck", field.basis.astype(np.float64),
                  field.coeffs.astype(np.float64) * field.scale[:, None, None])
    omega = latlong.solid_angles(MAP_H)
    total_power = np.einsum("fhwc,h->f", test.astype(np.float64), omega)
    for i in range(2):
        whole = np.maximum(np.einsum("pck,kc->pc", t, cells[i]), 0).sum(axis=1)
        part = np.maximum(np.einsum("pck,kc->pc", t, cells[i] * cov[:, None]), 0).sum(axis=1)
        modelled = cells[i].sum() / total_power[i]
        assert whole.min() > 0
        want = np.clip(np.minimum(part / whole, 1.0) * modelled, 0, 1)
        np.testing.assert_allclose(got[i].ravel(), want, atol=CONFIDENCE_ATOL)
    assert np.all(got[2] == 0.0)    # the dark fallback: none of its power falls on the cells


def test_a_light_only_from_well_lit_directions_is_trusted_and_from_the_dark_cone_not(rng):
    field, cov = _field(rng)
    lit = np.zeros((2, MAP_H, 2 * MAP_H, 3), np.float32)
    lit[0, 4:8, 10:20] = 1.0                # well-lit directions above the horizon
    lit[1, :2, :4] = 1.0                    # the never-lit cell only
    conf = light_confidence(field, cov, lit)
    assert conf[0].min() > 0.8
    assert conf[1].max() == 0.0
    numbers = frame_confidence(conf[0], np.ones(conf[0].shape, bool))
    assert numbers["low_share"] == 0.0 and numbers["median"] > 0.8


def test_bad_inputs_name_the_argument(rng):
    field, cov = _field(rng)
    with pytest.raises(InputError, match="coverage"):
        light_confidence(field, cov[:-1], np.ones((1, MAP_H, 2 * MAP_H, 3), np.float32))
    with pytest.raises(InputError, match="coverage"):
        light_confidence(field, cov * 2, np.ones((1, MAP_H, 2 * MAP_H, 3), np.float32))
    with pytest.raises(InputError, match="frame_weights"):
        direction_coverage(np.ones((3, field.grid.n_cells, 3)), np.ones(2), field.grid)
    with pytest.raises(InputError, match="cells"):
        direction_coverage(np.ones((3, 5, 3)), np.ones(3), field.grid)


def test_the_smoothness_prior_gives_a_never_lit_cell_its_neighbours_transport(rng):
    """Issue 21 item 2's check: unseen directions are not left at zero transport; the Laplacian
    prior over the hemisphere's cells makes the dark cell the mean of its 4 neighbours (harmonic)."""
    from stages.smooth.diagnostics import _transport

    field, cov = _field(rng)
    assert cov[0] == 0.0
    t = _transport(field, np.arange(field.height * field.width)).sum(axis=2)     # (P, m)
    cols = field.grid.cols
    neighbours = [1, cols - 1, cols]                 # east, west (wrapping), south; none north
    mean = t[:, neighbours].mean(axis=1)
    assert np.all(np.abs(t[:, 0] - mean) <= 0.1 * np.abs(mean))
    assert np.abs(t[:, 0]).min() > 0.1 * np.abs(t).mean()
