"""What the training skies constrain, and how far a new light relies on it (issue 21, item 2).

A sky cell the training skies never lit (the northern sky, the probe's blind cone) gets
its transport from the smoothness prior alone, and light from below the horizon (outside
the cells) is not modelled at all. A cell's exposure is the diagonal of the weighted
cell-space Gram ``G = sum_c A_c' F^2 A_c / 3`` (A_c: the (N, n_cells) cell integrals, F
the frame weights) per squared solid angle, ``rho_k = G_kk / omega_k^2 = sum_i f_i^2
L_ik^2`` (L_ik the cell's mean radiance in frame i): how much weighted light the
training frames sent from that direction, whatever the cell's size. Its coverage is

    coverage_k = rho_k / (rho_k + REFERENCE median(rho)),

1 where the direction was lit far more than the typical one, about 0.9 for a typical
direction, a half for one lit :data:`REFERENCE` times less, 0 for one no weighted
training light ever lit. (The diagonal of the resolution matrix ``(G + mu I)^-1 G`` is no
use per cell: the sky's cells are always lit together, so no single one is resolved and
the smoothness prior decides them all; what tells thin data from none is the exposure.)

A new light's confidence at a pixel is the share of its relit value that comes from
well-constrained cells, ``(T_p . (coverage * l)) / (T_p . l)`` (channels summed; T_p
the pixel's smooth transport, l the light's cell integrals), times the share of the
light's power the cells hold (light from below the grid is not modelled): two relights,
so it costs what relighting costs. Where the ratio is undefined (the pixel relights to
about zero) it is the light's own coverage-weighted share of power,
``sum coverage l / total power``. The sharp refinement of mirror-like pixels is not
counted (their cells are).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape, resample_latlong, solid_angles
from stages.smooth.grid import CellGrid, cell_integrals
from stages.smooth.model import SmoothField
from stages.smooth.render import project_cells, render_projected

#: A direction lit this many times less than the median direction has coverage 1/2.
REFERENCE = 0.1
#: A pixel whose relit value is below this share of the frame's median lit pixel falls
#: back on the light's coverage-weighted share of power (its ratio is noise over noise).
DARK_SHARE = 1e-3


def direction_coverage(cells: np.ndarray, frame_weights: np.ndarray, grid: CellGrid) -> np.ndarray:
    """Per sky cell, how well the training lights expose its direction.

    Parameters
    ----------
    cells : (N, n_cells, 3) float64 cell integrals of the training lights (radiance x sr).
    frame_weights : (N,) float64 frame weights of the fit (:attr:`SmoothBasis.frame_weights`).
    grid : CellGrid the cells were integrated on.

    Returns
    -------
    (n_cells,) float64 in [0, 1]: 0 for a cell no weighted light lit; all zeros when
    every weighted light is black.
    """
    if not isinstance(grid, CellGrid):
        raise InputError(f"grid: expected a CellGrid, got {type(grid).__name__}")
    a = check_array("cells", cells, ndim=3, last=3, finite=True).astype(np.float64)
    f = check_array("frame_weights", frame_weights, ndim=1, finite=True).astype(np.float64)
    if a.shape[1] != grid.n_cells:
        raise InputError(f"cells: expected {grid.n_cells} cells of the grid, got shape {a.shape}")
    if f.shape[0] != a.shape[0]:
        raise InputError(f"frame_weights: expected ({a.shape[0]},) to match cells' frames, got {f.shape}")
    rects = grid.rects()
    omega = np.cumsum(np.concatenate([[0.0], solid_angles(grid.map_height)]))
    cell_omega = (omega[rects[:, 1]] - omega[rects[:, 0]]) * (rects[:, 3] - rects[:, 2])
    gram_diag = ((a * f[:, None, None]) ** 2).sum(axis=(0, 2)) / 3.0
    rho = gram_diag / cell_omega ** 2
    if not rho.max() > 0:
        return np.zeros(grid.n_cells)
    ref = REFERENCE * float(np.median(rho))
    return rho / (rho + ref) if ref > 0 else (rho > 0).astype(np.float64)


def light_confidence(model: SmoothField, coverage: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Per pixel and light, the share of the relit value that comes from well-constrained cells.

    Parameters
    ----------
    model : SmoothField (its smooth part: sharp pixels count as their cells).
    coverage : (n_cells,) float in [0, 1], :func:`direction_coverage` of its training lights.
    lights : (F, h, 2h, 3) finite float linear radiance lat-long maps (any size: resampled
        to the grid's, preserving power).

    Returns
    -------
    (F, H, W) float32 in [0, 1]; masked pixels (scale 0) get the light's own
    coverage-weighted share of power.
    """
    if not isinstance(model, SmoothField):
        raise InputError(f"model: expected a SmoothField, got {type(model).__name__}")
    cov = check_array("coverage", coverage, ndim=1, finite=True).astype(np.float64)
    m = model.grid.n_cells
    if cov.shape[0] != m or cov.min() < 0 or cov.max() > 1:
        raise InputError(f"coverage: expected ({m},) values in [0, 1], got shape {cov.shape}")
    maps = check_array("lights", lights, ndim=4, last=3, finite=True)
    h, _ = check_latlong_shape("lights", maps.shape)
    if h != model.grid.map_height:
        maps = resample_latlong(maps, model.grid.map_height)
    cells = cell_integrals(maps, model.grid)                                   # (F, m, 3)
    total_power = np.einsum("fhwc,h->f", np.abs(maps).astype(np.float64),
                            solid_angles(model.grid.map_height))
    modelled = np.abs(cells).sum(axis=(1, 2)) / np.where(total_power > 0, total_power, 1.0)
    n = len(cells)
    plain = replace(model, sharp=None)
    both = np.concatenate([cells, cells * cov[None, :, None]])
    out = render_projected(plain, np.ascontiguousarray(project_cells(plain, both)),
                           lambda f0, f1: None)
    total, covered = out[:n].sum(axis=-1), out[n:].sum(axis=-1)              # (F, P)
    fallback = (np.abs(cells) * cov[None, :, None]).sum(axis=(1, 2)) \
        / np.where(total_power > 0, total_power, 1.0)
    conf = np.empty_like(total)
    for i in range(n):
        lit = total[i][total[i] > 0]
        floor = DARK_SHARE * float(np.median(lit)) if lit.size else np.inf
        bright = total[i] > floor
        conf[i] = fallback[i]
        conf[i, bright] = np.minimum(covered[i, bright] / total[i, bright], 1.0) * modelled[i]
    return np.clip(conf, 0.0, 1.0).reshape(n, model.height, model.width).astype(np.float32)


def frame_confidence(confidence: np.ndarray, mask: np.ndarray | None = None,
                     low: float = 0.5) -> dict[str, float]:
    """One relit frame's confidence in numbers.

    Parameters
    ----------
    confidence : (H, W) float in [0, 1], :func:`light_confidence` of one light.
    mask : (H, W) bool, optional, the pixels that count (default every pixel).
    low : a pixel below this confidence counts as thinly constrained.

    Returns
    -------
    ``{"median": median over the pixels, "low_share": share of the pixels below low}``
    (NaN for an empty mask).
    """
    c = check_array("confidence", confidence, ndim=2)
    values = c[np.ones(c.shape, bool) if mask is None else np.asarray(mask, bool)]
    if values.size == 0:
        return {"median": float("nan"), "low_share": float("nan")}
    return {"median": float(np.median(values)), "low_share": float((values < low).mean())}
