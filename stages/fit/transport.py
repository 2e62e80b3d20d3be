"""The paper's per-pixel kernels behind :class:`stages.transport.TransportModel` (issue 17).

The sky pass builds the corner-major summed-area tables of the training maps (the
fit's only view of the skies, paper §5.2) and of the scored maps, a map at a time;
there is no image pass (every pixel is its own problem); each tile is
:func:`stages.fit.fit_tile` on a window grown by the halo, so spatial correction
(§5.3) sees across tile borders, cropped to the tile.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.errors import InputError, check_array
from stages.field import KernelField, crop_field
from stages.fit.params import FitParams
from stages.fit.subdivision import PreparedLights, fit_tile, prepare_lights
from stages.tables import MEMORY, TableSpace, counted
from stages.transport import TransportModel

#: Halo (pixels) of each tile when spatial correction is on (see pipeline.fitting).
DEFAULT_HALO = 2


@dataclass(frozen=True)
class KernelShared:
    """What every tile of a kernel fit needs.

    Attributes
    ----------
    params : FitParams
    lights : PreparedLights of the training maps: their corner-major SATs ``lights.sat``
        ((h+1, 2h+1, N, 3) float64), the whole training set's row factors ``lights.fw``
        and the weighted copy the kernels read, prepared once for every tile.
    scored_sat : (h+1, 2h+1, F, 3) float64, the SATs of the scored maps.
    init : KernelField of the whole image or None: the previous field each tile starts
        from (progressive refinement).
    """

    params: FitParams
    lights: PreparedLights
    scored_sat: np.ndarray
    init: KernelField | None = None


@dataclass(frozen=True)
class KernelTile:
    """One tile of a kernel field: its ``field`` and (th, tw) float32 fit ``error``."""

    field: KernelField
    error: np.ndarray


class KernelTransport(TransportModel):
    """The paper's reflectance functions: up to K rectangular kernels per pixel (§5)."""

    name = "kernels"
    params_type = FitParams
    config_section = "fit"
    cluster_by_default = True
    refines = True
    storage_options = ("halo", "weights")
    overfit_hint = "fewer kernels (fit.kernels) or more training frames"

    def halo(self, params: FitParams) -> int:
        return DEFAULT_HALO if params.spatial_correction else 0

    def sky_tables(self, params: FitParams, train: Iterable[np.ndarray], n_train: int,
                   scored: Iterable[np.ndarray], n_scored: int, map_height: int,
                   groups: np.ndarray | None, space: TableSpace = MEMORY
                   ) -> tuple[PreparedLights, np.ndarray]:
        sat = corner_major_sat_of(train, n_train, map_height, space, "sat")
        return (prepare_lights(sat, params, space=space),
                corner_major_sat_of(scored, n_scored, map_height, space, "scored_sat"))

    def shared(self, params: FitParams, tables: tuple[PreparedLights, np.ndarray], image_sum: Any,
               sample: np.ndarray | None, groups: np.ndarray | None,
               progress: Callable[[str], None] | None, init: KernelField | None = None
               ) -> KernelShared:
        lights, scored = tables
        return KernelShared(params, lights, scored, init)

    def fit_tile(self, shared: KernelShared, observations: np.ndarray, mask: np.ndarray,
                 crop: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> KernelTile:
        init = None if shared.init is None else crop_field(shared.init, *window)
        fit = fit_tile(None, observations, mask, shared.params, init=init, lights=shared.lights)
        r0, r1, c0, c1 = crop
        field = fit.field
        if (r0, c0, r1, c1) != (0, 0, field.height, field.width):
            field = crop_field(field, r0, r1, c0, c1)
        return KernelTile(field, np.asarray(fit.error[r0:r1, c0:c1], np.float32))

    def render_tile(self, shared: KernelShared, result: KernelTile, scored: bool) -> np.ndarray:
        return render_corner_major(result.field, shared.scored_sat if scored else shared.lights.sat)

    def write_tile(self, store, key: tuple[int, int], result: KernelTile) -> None:
        store.write_tile(key, result.field, result.error)

    def read_tile(self, store, key: tuple[int, int]) -> KernelTile:
        return KernelTile(*store.read_tile(key))

    def tile_counts(self, result: KernelTile) -> dict[str, int]:
        return {"kernels": int(result.field.n_kernels)}

    def describe(self, shared: KernelShared, counts: dict[str, int],
                 fitted_pixels: int) -> dict[str, Any]:
        kernels = int(counts.get("kernels", 0))
        return {"kernels": kernels, "kernels_per_pixel": kernels / max(1, fitted_pixels)}

    def summary_line(self, facts: dict[str, Any]) -> str:
        return (f"kernels: {facts['kernels']} total, {facts['kernels_per_pixel']:.2f} per fitted "
                "pixel")


def corner_major_sat_of(maps: Iterable[np.ndarray], n: int, map_height: int,
                        space: TableSpace = MEMORY, name: str = "sat") -> np.ndarray:
    """Corner-major summed-area tables of ``n`` maps given one at a time.

    Parameters
    ----------
    maps : n finite (h, 2h, 3) float lat-long maps.
    n : their number.
    map_height : h.
    space : TableSpace, where the table lives (default in memory; a fit from the training
        stack keeps it on disk).
    name : the table's name in ``space``.

    Returns
    -------
    (h+1, 2h+1, n, 3) float64, C-contiguous, ``out[r, c, i] = maps[i][:r, :c].sum((0, 1))``
    (the layout of :func:`stages.sat.corner_major_sat`, accumulated in float64).
    """
    h, w = map_height, 2 * map_height

    def tables():
        for i, light in enumerate(counted(maps, n, (h, w, 3), "maps")):
            arr = check_array(f"maps[{i}]", light, ndim=3, last=3, finite=True)
            sat = np.zeros((h + 1, w + 1, 3))
            sat[1:, 1:] = arr.astype(np.float64).cumsum(axis=0).cumsum(axis=1)
            yield sat

    return space.frames(name, tables(), n, (h + 1, w + 1, 3), 2, np.float64)


def render_corner_major(field: KernelField, sat: np.ndarray) -> np.ndarray:
    """Relight a kernel field under maps given by their corner-major SATs.

    Parameters
    ----------
    field : KernelField of ``(H, W)`` pixels (e.g. one tile).
    sat : (h+1, 2h+1, F, 3) float64 (:func:`corner_major_sat_of`), the field's map size.

    Returns
    -------
    (F, H, W, 3) float32, ``sum_k weights_k * sum(L[rect_k])`` per pixel.
    """
    if sat.shape[:2] != (field.map_height + 1, field.map_width + 1):
        raise InputError(f"sat: corners {sat.shape[:2]}, the field's maps are "
                         f"{field.map_width}x{field.map_height}")
    n_frames = sat.shape[2]
    n_pix = field.height * field.width
    out = np.zeros((n_pix, n_frames, 3))
    r0, r1, c0, c1 = (field.rects[:, i].astype(np.int64) for i in range(4))
    sums = sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]          # (M, F, 3)
    has = np.diff(field.offsets) > 0
    if has.any():  # kernels are in pixel order: a segment sum per pixel that has kernels
        out[has] = np.add.reduceat(sums * field.weights[:, None, :].astype(np.float64),
                                   field.offsets[:-1][has], axis=0)
    return np.ascontiguousarray(out.transpose(1, 0, 2), np.float32).reshape(
        n_frames, field.height, field.width, 3)
