"""The shared smooth model behind :class:`stages.transport.TransportModel` (issue 17).

The sky pass keeps the training maps' cell integrals and texel tables
(:func:`stages.smooth.fit.sky_tables`) and, for scoring, the texel powers of the
training and held-out maps; the image pass sums the image Grams of the fitted pixels
block by block and gathers the fixed pixel sample; the shared part is then
:func:`stages.smooth.fit.shared_fit`, and each tile :func:`stages.smooth.fit.fit_pixels`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.smooth.fit import (SharedFit, SkyTables, assemble_field, fit_pixels, sample_index,
                               shared_fit, sky_tables)
from stages.smooth.grid import cell_integrals
from stages.smooth.model import image_gram
from stages.smooth.params import SmoothParams
from stages.smooth.render import project_cells, render_projected
from stages.smooth.sharp import SharpPixels, texel_powers
from stages.transport import TransportModel


@dataclass(frozen=True)
class SmoothTables:
    """What the smooth fit keeps of the skies.

    Attributes
    ----------
    sky : SkyTables of the training maps.
    train_texels : (N, band, 2h, 3) float32 texel powers of the training maps (scoring
        sharp pixels), or None with the sharp refinement off.
    scored_cells : (F, n_cells, 3) float64 cell integrals of the scored maps.
    scored_texels : (F, band, 2h, 3) float32 or None, as ``train_texels``.
    """

    sky: SkyTables
    train_texels: np.ndarray | None
    scored_cells: np.ndarray
    scored_texels: np.ndarray | None


@dataclass(frozen=True)
class SmoothShared:
    """What every tile of a smooth fit needs: the shared fit and the scored lights'
    coordinates on its basis."""

    fit: SharedFit
    tables: SmoothTables
    v_train: np.ndarray
    v_scored: np.ndarray


@dataclass(frozen=True)
class SmoothTile:
    """One tile of a smooth field: (th*tw, 3, r) float16 ``coeffs``, (th*tw,) float32
    ``scale``, (th, tw) float32 training ``error`` and its ``sharp`` pixels (tile-local)."""

    height: int
    width: int
    coeffs: np.ndarray
    scale: np.ndarray
    error: np.ndarray
    sharp: SharpPixels


class SmoothTransport(TransportModel):
    """The shared smooth transport model (:mod:`stages.smooth`)."""

    name = "smooth"
    params_type = SmoothParams
    config_section = "fit.smooth"

    def sky_tables(self, params: SmoothParams, train: Iterable[np.ndarray], n_train: int,
                   scored: Iterable[np.ndarray], n_scored: int, map_height: int,
                   groups: np.ndarray | None) -> SmoothTables:
        train_texels = _texel_stack(n_train, map_height, params)
        kept = _keeping_texels(train, train_texels, params, map_height)
        sky = sky_tables(kept, n_train, map_height, params, groups)
        scored_texels = _texel_stack(n_scored, map_height, params)
        scored_cells = np.empty((n_scored, sky.grid.n_cells, 3))
        for i, light in enumerate(_keeping_texels(scored, scored_texels, params, map_height)):
            scored_cells[i] = cell_integrals(light[None], sky.grid)[0]
        return SmoothTables(sky, train_texels, scored_cells, scored_texels)

    def needs_image_pass(self, params: SmoothParams) -> bool:
        return True

    def sample_index(self, params: SmoothParams, mask: np.ndarray, n_frames: int) -> np.ndarray:
        return sample_index(mask, mask.shape, n_frames)

    def image_partial(self, params: SmoothParams, observations: np.ndarray,
                      mask: np.ndarray) -> np.ndarray:
        return image_gram(observations, mask)

    def shared(self, params: SmoothParams, tables: SmoothTables, image_sum: np.ndarray,
               sample: np.ndarray | None, groups: np.ndarray | None,
               progress: Callable[[str], None] | None, init: Any = None) -> SmoothShared:
        fit = shared_fit(tables.sky, image_sum, sample, params, groups=groups, progress=progress)
        return self._with_scoring(fit, tables)

    def resume(self, params: SmoothParams, tables: SmoothTables, store) -> SmoothShared | None:
        if not store.has_basis():
            return None
        fit = SharedFit(store.read_basis(), tables.sky.cells, tables.sky.texels, params)
        return self._with_scoring(fit, tables)

    def save_shared(self, store, shared: SmoothShared) -> None:
        store.write_basis(shared.fit.basis)

    @staticmethod
    def _with_scoring(fit: SharedFit, tables: SmoothTables) -> SmoothShared:
        return SmoothShared(fit, tables, project_cells(fit.basis, tables.sky.cells),
                            project_cells(fit.basis, tables.scored_cells))

    def fit_tile(self, shared: SmoothShared, observations: np.ndarray, mask: np.ndarray,
                 crop: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> SmoothTile:
        r0, r1, c0, c1 = crop
        obs = observations[:, r0:r1, c0:c1]
        coeffs, scale, error, sharp = fit_pixels(shared.fit, obs, mask[r0:r1, c0:c1])
        return SmoothTile(r1 - r0, c1 - c0, coeffs, scale, error, sharp)

    def render_tile(self, shared: SmoothShared, result: SmoothTile, scored: bool) -> np.ndarray:
        params = shared.fit.params
        field = assemble_field(shared.fit.basis, result.height, result.width, result.coeffs,
                               result.scale, [result.sharp], params.sharp_window)
        v = shared.v_scored if scored else shared.v_train
        texels = shared.tables.scored_texels if scored else shared.tables.train_texels
        out = render_projected(field, v, lambda f0, f1: texels[f0:f1])
        return out.reshape(len(v), result.height, result.width, 3)

    def write_tile(self, store, key: tuple[int, int], result: SmoothTile) -> None:
        store.write_smooth_tile(key, result.coeffs, result.scale, result.error, result.sharp)

    def read_tile(self, store, key: tuple[int, int]) -> SmoothTile:
        r0, r1, c0, c1 = store.bounds(key)
        return SmoothTile(r1 - r0, c1 - c0, *store.read_smooth_tile(key))

    def tile_counts(self, result: SmoothTile) -> dict[str, int]:
        return {"sharp_pixels": int(result.sharp.count)}

    def describe(self, shared: SmoothShared, counts: dict[str, int],
                 fitted_pixels: int) -> dict[str, Any]:
        basis = shared.fit.basis
        return {"lam": float(basis.lam), "rank": basis.rank, "cells": basis.grid.n_cells,
                "cv_curve": {str(k): float(v) for k, v in basis.cv_curve.items()},
                "sharp_pixels": int(counts.get("sharp_pixels", 0))}

    def summary_line(self, facts: dict[str, Any]) -> str:
        curve = ", ".join(f"{k} {v:.4g}" for k, v in facts["cv_curve"].items()) or "fixed"
        return (f"smooth: rank {facts['rank']} over {facts['cells']} sky cells, lambda "
                f"{facts['lam']:.3g} (cross-validated: {curve}); {facts['sharp_pixels']} sharp "
                "pixels refined at texel resolution")


def _texel_stack(n: int, map_height: int, params: SmoothParams) -> np.ndarray | None:
    """An empty (n, band, 2h, 3) float32 texel-power stack (None with refinement off)."""
    if not params.sharp_window:
        return None
    from stages.smooth.grid import cell_grid

    band = int(cell_grid(map_height, params).row_edges[-1])
    return np.empty((n, band, 2 * map_height, 3), np.float32)


def _keeping_texels(lights: Iterable[np.ndarray], out: np.ndarray | None, params: SmoothParams,
                    map_height: int) -> Iterable[np.ndarray]:
    """The maps as they come, their texel powers written into ``out`` on the way."""
    if out is None:
        yield from lights
        return
    from stages.smooth.grid import cell_grid

    grid = cell_grid(map_height, params)
    for i, light in enumerate(lights):
        out[i] = texel_powers(np.asarray(light)[None], grid)[0]
        yield light
