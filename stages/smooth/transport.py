"""The shared smooth model behind :class:`stages.transport.TransportModel` (issue 17).

The sky pass keeps the training maps' cell integrals and texel tables
(:func:`stages.smooth.fit.sky_tables`) and, for scoring, the texel powers of the
training and held-out maps; the image pass sums the image Grams of the fitted pixels
block by block and gathers the fixed pixel sample; the shared part is then
:func:`stages.smooth.fit.shared_fit`, and each tile :func:`stages.smooth.fit.fit_pixels`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from stages.errors import InputError
from stages.smooth.fit import (SharedFit, SkyTables, assemble_field, fit_pixels, fit_smooth,
                               sample_index, shared_fit, sky_tables)
from stages.smooth.gramsample import gram_weights
from stages.smooth.grid import CellGrid, cell_integrals
from stages.smooth.model import SmoothBasis, SmoothField, image_gram
from stages.smooth.neighbours import NEIGHBOUR_HALO
from stages.smooth.params import SmoothParams
from stages.smooth.render import project_cells, render_projected
from stages.smooth.sharp import SharpPixels, check_sharp, no_sharp_pixels, texel_powers
from stages.tables import MEMORY, TableSpace, counted
from stages.transport import ArraySpecs, TileLayout, TransportModel

#: Upper bound on the training frames a stored basis holds (its projector's last axis).
MAX_FRAMES = 1 << 20
#: Upper bound on the characters of a stored cross-validation curve.
MAX_CURVE_CHARS = 1 << 16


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

    def image_weights(self, params: SmoothParams, mask: np.ndarray, energy: np.ndarray,
                      n_frames: int) -> np.ndarray:
        return gram_weights(mask, energy, n_frames, 1e6 * params.gram_budget)

    def image_partial(self, params: SmoothParams, observations: np.ndarray, weights: np.ndarray,
                      rows: np.ndarray | None = None) -> np.ndarray:
        return image_gram(observations, rows=rows, weights=weights, dtype=np.float32)

    def shared(self, params: SmoothParams, tables: SmoothTables, image_sum: np.ndarray,
               sample: np.ndarray | None, groups: np.ndarray | None,
               progress: Callable[[str], None] | None, init: Any = None) -> SmoothShared:
        fit = shared_fit(tables.sky, image_sum, sample, params, groups=groups, progress=progress)
        return self._with_scoring(fit, tables)

    def resume(self, params: SmoothParams, tables: SmoothTables, store) -> SmoothShared | None:
        if not store.has_shared():
            return None
        fit = SharedFit(store.read_shared(), tables.sky.cells, tables.sky.texels, params)
        return self._with_scoring(fit, tables)

    def save_shared(self, store, shared: SmoothShared) -> None:
        store.write_shared(shared.fit.basis)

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

    # ---- codec: tiles of float16 coefficients, the basis in its own file (docs/FORMATS.md)
    size_arrays = ("scale",)
    shared_file = "basis.npz"

    def tile_spec(self, layout: TileLayout) -> ArraySpecs:
        n = layout.pixels
        spec = {"coeffs": (("float16",), (n, 3, "r")), "scale": (("float32",), (n,))}
        if layout.version >= 3:
            spec.update(sharp_pixels=(("int64",), ("k",)), sharp_origin=(("int32",), ("k", 2)),
                        sharp_weights=(("float32",), ("k", 3, "w2")),
                        sharp_gain=(("float32",), ("k", 3)), sharp_window=(("int64",), ()))
        return spec, {"r": layout.texels, "k": n, "w2": layout.texels}

    def encode_tile(self, result: SmoothTile, layout: TileLayout) -> dict[str, np.ndarray]:
        n, sharp = layout.pixels, result.sharp
        if (result.height, result.width) != (layout.height, layout.width):
            raise InputError(f"{result.height}x{result.width} pixels, expected "
                             f"{layout.height}x{layout.width}")
        if result.coeffs.ndim != 3 or result.coeffs.shape[:2] != (n, 3) \
                or result.coeffs.dtype != np.float16:
            raise InputError(f"coeffs {result.coeffs.shape} {result.coeffs.dtype}, expected "
                             f"({n}, 3, r) float16")
        if result.scale.shape != (n,) or result.scale.dtype != np.float32 \
                or not np.isfinite(result.scale).all():
            raise InputError(f"scale {result.scale.shape} {result.scale.dtype}, expected ({n},) "
                             "finite float32")
        if not isinstance(sharp, SharpPixels) or (sharp.count and sharp.pixels.max() >= n):
            raise InputError(f"sharp pixels must be SharpPixels with tile-local indices below {n}")
        return {"coeffs": result.coeffs, "scale": result.scale, "sharp_pixels": sharp.pixels,
                "sharp_origin": sharp.origin, "sharp_weights": sharp.weights,
                "sharp_gain": sharp.gain, "sharp_window": np.int64(sharp.window)}

    def decode_tile(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> SmoothTile:
        coeffs, scale = arrays["coeffs"], arrays["scale"]
        if not (np.isfinite(coeffs).all() and np.isfinite(scale).all()):
            raise InputError("non-finite coefficients or scale")
        return SmoothTile(layout.height, layout.width, coeffs, scale, arrays["error"],
                          stored_sharp(arrays, layout))

    def pixel_sizes(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> np.ndarray:
        return (arrays["scale"] > 0).astype(np.int64)

    def assemble(self, layout: TileLayout, shared_part: SmoothBasis, sizes: np.ndarray,
                 tiles: Iterable[tuple[tuple[int, int, int, int], SmoothTile]]) -> SmoothField:
        r = shared_part.rank
        n = layout.pixels
        coeffs = np.zeros((n, 3, r), dtype=np.float16)
        scale = np.zeros(n, dtype=np.float32)
        pixel = np.arange(n).reshape(layout.height, layout.width)
        sharp = []
        for (r0, r1, c0, c1), tile in tiles:
            if tile.coeffs.shape[2] != r:
                raise InputError(f"tile at ({r0}, {c0}): rank {tile.coeffs.shape[2]}, the basis "
                                 f"has {r}")
            idx = pixel[r0:r1, c0:c1].ravel()
            coeffs[idx] = tile.coeffs
            scale[idx] = tile.scale
            sharp.append(replace(tile.sharp, pixels=idx[tile.sharp.pixels]))
        windows = {p.window for p in sharp if p.count}
        if len(windows) > 1:
            raise InputError(f"tiles hold sharp windows of sizes {sorted(windows)}")
        field = assemble_field(shared_part, layout.height, layout.width, coeffs, scale, sharp,
                               windows.pop() if windows else 0)
        if field.sharp is not None and field.sharp.count:
            check_sharp(field.sharp, n, int(field.grid.row_edges[-1]), field.grid.map_width)
        return field

    def shared_spec(self, layout: TileLayout) -> ArraySpecs:
        mh, mw = layout.map_height, layout.map_width
        spec = {"row_edges": (("int64",), ("rows",)), "col_edges": (("int64",), ("cols",)),
                "basis": (("float32",), ("cells", "r")), "projector": (("float64",), (3, "r", "N")),
                "component_energy": (("float64",), ("r",)), "frame_weights": (("float64",), ("N",)),
                "lam": (("float64",), ()), "cv_curve": (("str",), ())}
        if layout.version >= 3:
            spec["sharp_cut"] = (("float64",), ())
        return spec, {"rows": mh + 1, "cols": mw + 1, "cells": mh * mw, "r": mh * mw,
                      "N": MAX_FRAMES}

    def encode_shared(self, part: SmoothBasis, layout: TileLayout) -> dict[str, np.ndarray]:
        g = part.grid
        if (g.map_height, g.map_width) != (layout.map_height, layout.map_width):
            raise InputError(f"basis: cell grid over a {g.map_width}x{g.map_height} map, the "
                             f"store's map is {layout.map_width}x{layout.map_height}")
        return {"row_edges": np.asarray(g.row_edges, np.int64),
                "col_edges": np.asarray(g.col_edges, np.int64),
                "basis": np.asarray(part.basis, np.float32),
                "projector": np.asarray(part.projector, np.float64),
                "component_energy": np.asarray(part.component_energy, np.float64),
                "frame_weights": np.asarray(part.frame_weights, np.float64),
                "lam": np.float64(part.lam), "sharp_cut": np.float64(part.sharp_cut),
                "cv_curve": np.array(json.dumps({str(float(k)): float(v)
                                                 for k, v in part.cv_curve.items()}))}

    def decode_shared(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> SmoothBasis:
        rows, cols = arrays["row_edges"], arrays["col_edges"]
        for edges, end in ((rows, layout.map_height), (cols, layout.map_width)):
            if len(edges) < 2 or edges[0] != 0 or edges[-1] > end or (np.diff(edges) <= 0).any():
                raise InputError(f"cell edges {edges.tolist()} do not rise from 0 within the "
                                 f"map's {end}")
        if arrays["basis"].shape[0] != (len(rows) - 1) * (len(cols) - 1):
            raise InputError(f"basis of {arrays['basis'].shape[0]} cells, the grid has "
                             f"{(len(rows) - 1) * (len(cols) - 1)}")
        names = ("basis", "projector", "component_energy", "frame_weights", "lam")
        bad = [n for n in names if not np.isfinite(arrays[n]).all()]
        cut = float(arrays["sharp_cut"]) if "sharp_cut" in arrays else float("inf")
        if bad or np.isnan(cut) or cut < 0:
            raise InputError(f"non-finite {bad} or sharp_cut {cut} (expected >= 0)")
        grid = CellGrid(map_height=layout.map_height, map_width=layout.map_width,
                        row_edges=rows, col_edges=cols)
        return SmoothBasis(grid=grid, basis=arrays["basis"], projector=arrays["projector"],
                           lam=float(arrays["lam"]), cv_curve=cv_curve(str(arrays["cv_curve"])),
                           component_energy=arrays["component_energy"],
                           frame_weights=arrays["frame_weights"], sharp_cut=cut)

    def fit_field(self, lights: np.ndarray, images: np.ndarray, params: SmoothParams,
                  mask: np.ndarray | None = None, groups: np.ndarray | None = None) -> SmoothField:
        return fit_smooth(lights, images, params, mask=mask, groups=groups)[0]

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


def stored_sharp(arrays: dict[str, np.ndarray], layout: TileLayout) -> SharpPixels:
    """The sharp pixels of a stored tile's arrays (none in a version 2 tile), checked:
    ascending pixels of the tile, windows on the map, finite non-negative weights and gains
    (InputError otherwise)."""
    n, map_height, map_width = layout.pixels, layout.map_height, layout.map_width
    if "sharp_pixels" not in arrays:
        return no_sharp_pixels(0)
    sharp = SharpPixels(arrays["sharp_pixels"], arrays["sharp_origin"], arrays["sharp_weights"],
                        arrays["sharp_gain"], int(arrays["sharp_window"]))
    k, w, p, o = sharp.count, sharp.window, sharp.pixels, sharp.origin
    if (sharp.weights.shape[2] != w * w or w < 0 or (k and (
            w < 1 or p[0] < 0 or p[-1] >= n or (np.diff(p) <= 0).any()
            or (o[:, 0] < 0).any() or (o[:, 0] > map_height - w).any()
            or (o[:, 1] < 0).any() or (o[:, 1] >= map_width).any()))
            or not (np.isfinite(sharp.weights).all() and np.isfinite(sharp.gain).all()
                    and (sharp.weights >= 0).all() and (sharp.gain >= 0).all())):
        raise InputError(f"sharp pixel arrays do not match ({k} pixels, window {w}): expected "
                         f"ascending pixels below {n}, windows on the {map_width}x{map_height} "
                         "map, finite weights and gains >= 0")
    return sharp


def cv_curve(text: str) -> dict[float, float]:
    """A stored cross-validation curve (JSON text of lambda -> error; JSON keys are text):
    finite errors by lambda (empty for a fixed lambda); InputError for anything else."""
    curve = None
    if len(text) <= MAX_CURVE_CHARS:
        try:
            curve = {float(k): float(v) for k, v in json.loads(text).items()}
        except (AttributeError, TypeError, ValueError, RecursionError):
            curve = None
    if curve is None or not np.isfinite([*curve, *curve.values()]).all():
        raise InputError(f"cv_curve {text[:60]!r} is no map of lambdas to finite errors")
    return curve
