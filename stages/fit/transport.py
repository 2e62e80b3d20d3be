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
from stages.field import KernelField, assemble_tiles, crop_field
from stages.fit.params import FitParams
from stages.fit.subdivision import PreparedLights, fit_field, fit_tile, prepare_lights
from stages.tables import MEMORY, TableSpace, counted
from stages.transport import ArraySpecs, TileLayout, TransportModel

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
    held_out_cause = ("the paper's kernels are fitted pixel by pixel from that pixel's values "
                      "alone: with this few, this similar training skies they over-fit; the smooth "
                      "model shares one fit over all pixels")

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

    # ---- codec: a tile is its kernels as compressed sparse rows (docs/FORMATS.md)
    size_arrays = ("offsets",)

    def tile_spec(self, layout: TileLayout) -> ArraySpecs:
        spec = {"offsets": (("int64",), (layout.pixels + 1,)), "rects": (("int32",), ("M", 4)),
                "weights": ((layout.weights_dtype,), ("M", 3))}
        if layout.weights_dtype == "float16":
            spec["weight_scale"] = (("float32",), ())
        return spec, {"M": layout.pixels * layout.texels}

    def encode_tile(self, result: KernelTile, layout: TileLayout) -> dict[str, np.ndarray]:
        field = result.field
        if (field.height, field.width) != (layout.height, layout.width):
            raise InputError(f"field of {field.height}x{field.width} pixels, expected "
                             f"{layout.height}x{layout.width}")
        if (field.map_height, field.map_width) != (layout.map_height, layout.map_width):
            raise InputError(f"map {field.map_width}x{field.map_height}, expected "
                             f"{layout.map_width}x{layout.map_height}")
        w = field.weights
        if w.size and not (np.isfinite(w).all() and (w >= 0).all()):
            raise InputError("weights must be finite and non-negative")
        arrays = {"offsets": field.offsets, "rects": field.rects}
        if layout.weights_dtype == "float16":
            scale = np.float32(w.max()) if w.size and w.max() > 0 else np.float32(1)
            arrays.update(weights=(w / scale).astype(np.float16), weight_scale=scale)
        else:
            arrays["weights"] = w
        return arrays

    def decode_tile(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> KernelTile:
        weights = arrays["weights"]
        if layout.weights_dtype == "float16":
            scale = arrays["weight_scale"]
            if not (np.isfinite(scale) and scale > 0):
                raise InputError(f"weight_scale {scale}, expected a finite number > 0")
            weights = weights.astype(np.float32) * scale
        if not (np.isfinite(weights).all() and (weights >= 0).all()):
            raise InputError("weights must be finite and non-negative")
        rects = arrays["rects"]
        mh, mw = layout.map_height, layout.map_width
        if rects.size and ((rects[:, 0] < 0).any() or (rects[:, 1] > mh).any() or (rects[:, 2] < 0).any()
                           or (rects[:, 3] > mw).any() or (rects[:, 1] <= rects[:, 0]).any()
                           or (rects[:, 3] <= rects[:, 2]).any()):
            raise InputError(f"rectangles outside the {mw}x{mh} map or empty")
        check_offsets(arrays["offsets"], len(rects))
        field = KernelField(height=layout.height, width=layout.width, map_height=mh, map_width=mw,
                            offsets=arrays["offsets"], rects=rects, weights=weights)
        return KernelTile(field, arrays["error"])

    def pixel_sizes(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> np.ndarray:
        check_offsets(arrays["offsets"])
        return np.diff(arrays["offsets"])

    def assemble(self, layout: TileLayout, shared_part: None, sizes: np.ndarray,
                 tiles: Iterable[tuple[tuple[int, int, int, int], KernelTile]]) -> KernelField:
        # the counts come first (from the small offsets arrays), so the tiles are read
        # one at a time into the result and memory holds the field once, not twice
        return assemble_tiles(layout.height, layout.width, layout.map_height, layout.map_width,
                              (((r0, c0), tile.field) for (r0, _, c0, _), tile in tiles),
                              counts=sizes)

    def fit_field(self, lights: np.ndarray, images: np.ndarray, params: FitParams,
                  mask: np.ndarray | None = None, groups: np.ndarray | None = None) -> KernelField:
        return fit_field(lights, images, params, mask=mask).field

    def tile_counts(self, result: KernelTile) -> dict[str, int]:
        return {"kernels": int(result.field.n_kernels)}

    def describe(self, shared: KernelShared, counts: dict[str, int],
                 fitted_pixels: int) -> dict[str, Any]:
        kernels = int(counts.get("kernels", 0))
        return {"kernels": kernels, "kernels_per_pixel": kernels / max(1, fitted_pixels)}

    def summary_line(self, facts: dict[str, Any]) -> str:
        return (f"kernels: {facts['kernels']} total, {facts['kernels_per_pixel']:.2f} per fitted "
                "pixel")


def check_offsets(offsets: np.ndarray, kernels: int | None = None) -> None:
    """Refuse CSR offsets that do not rise from 0 to ``kernels`` (when known) (InputError)."""
    end = int(offsets[-1]) if kernels is None else kernels
    if offsets[0] != 0 or offsets[-1] != end or (np.diff(offsets) < 0).any():
        raise InputError(f"offsets must rise monotonically from 0 to the {end} kernels "
                         f"(got {offsets[0]} .. {offsets[-1]}, "
                         f"{int((np.diff(offsets) < 0).sum())} decreasing)")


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
