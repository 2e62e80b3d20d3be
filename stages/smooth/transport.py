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
from stages.smooth.neighbours import NEIGHBOUR_HALO
from stages.smooth.params import SmoothParams
from stages.smooth.render import project_cells, render_projected
from stages.smooth.sharp import SharpPixels, texel_powers
from stages.tables import MEMORY, TableSpace, counted
from stages.transport import TransportModel


@dataclass(frozen=True)
class SmoothTables:
    """What the smooth fit keeps of the skies.

    Attributes
    ----------
    sky : SkyTables of the training maps (their texel powers, frames last in fold order,
        also score the training frames: no second copy).
    scored_cells : (F, n_cells, 3) float64 cell integrals of the scored maps.
    scored_texels : (F, band, 2h, 3) float32 texel powers of the scored maps, or None with
        the sharp refinement off.
    """

    sky: SkyTables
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
    overfit_hint = "a larger fit.smooth.lambdas grid or more training frames"

    def halo(self, params: SmoothParams) -> int:
        return NEIGHBOUR_HALO if params.neighbours else 0

    def sky_tables(self, params: SmoothParams, train: Iterable[np.ndarray], n_train: int,
                   scored: Iterable[np.ndarray], n_scored: int, map_height: int,
                   groups: np.ndarray | None, space: TableSpace = MEMORY) -> SmoothTables:
        sky = sky_tables(train, n_train, map_height, params, groups, space)
        scored_cells = np.empty((n_scored, sky.grid.n_cells, 3))

        def cells_of(maps):
            for i, light in enumerate(maps):
                scored_cells[i] = cell_integrals(light[None], sky.grid)[0]
                yield light

        if not params.sharp_window:
            for _ in counted(cells_of(scored), n_scored, (map_height, 2 * map_height, 3), "scored maps"):
                pass
            return SmoothTables(sky, scored_cells, None)
        band = int(sky.grid.row_edges[-1])
        powers = (texel_powers(light[None], sky.grid)[0] for light in cells_of(scored))
        scored_texels = space.frames("scored_texel_power", powers, n_scored,
                                     (band, 2 * map_height, 3), 0, np.float32)
        return SmoothTables(sky, scored_cells, scored_texels)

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
        texels = tables.sky.texels
        order = np.arange(len(tables.sky.cells)) if texels is None else texels.order
        return SmoothShared(fit, tables, project_cells(fit.basis, tables.sky.cells[order]),
                            project_cells(fit.basis, tables.scored_cells))

    def fit_tile(self, shared: SmoothShared, observations: np.ndarray, mask: np.ndarray,
                 crop: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> SmoothTile:
        r0, r1, c0, c1 = crop
        # the tile and the pixels the prior across pixels needs round it (halo), in the window
        halo = self.halo(shared.fit.params)
        h, w = observations.shape[1:3]
        s0, s1, t0, t1 = max(r0 - halo, 0), min(r1 + halo, h), max(c0 - halo, 0), min(c1 + halo, w)
        coeffs, scale, error, sharp = fit_pixels(shared.fit, observations[:, s0:s1, t0:t1],
                                                 mask[s0:s1, t0:t1], (r0 - s0, r1 - s0, c0 - t0, c1 - t0))
        return SmoothTile(r1 - r0, c1 - c0, coeffs, scale, error, sharp)

    def render_tile(self, shared: SmoothShared, result: SmoothTile, scored: bool) -> np.ndarray:
        params = shared.fit.params
        field = assemble_field(shared.fit.basis, result.height, result.width, result.coeffs,
                               result.scale, [result.sharp], params.sharp_window)
        if scored:
            texels = shared.tables.scored_texels
            out = render_projected(field, shared.v_scored, lambda f0, f1: texels[f0:f1])
            return out.reshape(len(shared.v_scored), result.height, result.width, 3)
        # training frames in the texel tables' fold order (a view of their frames-last
        # table, not a copy), put back in training order
        train = shared.tables.sky.texels
        frames_first = None if train is None else train.power.transpose(3, 0, 1, 2)
        out = render_projected(field, shared.v_train, lambda f0, f1: frames_first[f0:f1])
        if train is not None:
            out = out[np.argsort(train.order)]
        return out.reshape(len(shared.v_train), result.height, result.width, 3)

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
