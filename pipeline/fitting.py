"""One fit orchestration for every transport model, streaming from the training stack (issue 17).

Used by ``relume fit`` and by the pipeline's ``fit`` stage alike: the same holdout
rule (:func:`holdout_count`, :func:`split_holdout`), the same mask rule
(:func:`fit_mask`), the same passes, progress and record. Nothing holds frames x
pixels in memory: the city frames are read from the training stack
(:mod:`pipeline.trainstack`) a block of pixels at a time, and the sky maps one at a
time into what the model keeps of them (:meth:`stages.transport.TransportModel.sky_tables`).

The passes (see :mod:`stages.transport`):

1. **mask**: per chunk column, the pixels to fit: the configured mask, less the pixels
   never lit or never varying (when asked), less every pixel clipped in a training frame;
2. **skies**: the model's tables of the training and held-out maps;
3. **images** (models with a shared part): the image Gram summed over chunk columns, and
   the pixel sample; the shared part is fitted and written to the store first, so a
   resumed fit skips passes 3's work. The Gram is kept beside the stack
   (:mod:`pipeline.gramcache`): the next fit computes only the rows of frames it lacks;
4. **tiles**: every tile fitted (or, when already in the store, read back) and relit
   under the training and held-out skies, so the per-frame errors are sums over tiles.

The mask and image passes need a pixel's frames only as sums (ranges, Gram products of
the pixels they keep), so they read each chunk column of the stack once, a chunk of
frames at a time (:func:`column_blocks`); the image pass keeps only the pixels its Gram
sums (all fitted pixels, or a weighted sample of them), cut into pieces when they would
pass :data:`BLOCK_BYTES`. The tiles need every frame of a pixel at once: their blocks are
groups of tiles aligned with the stack's chunks, shrunk so that one block's frames stay
under :data:`BLOCK_BYTES` (at thousands of frames a block is smaller than a chunk, which
is then read by several blocks). Each block or piece is one task, in this process or on
Dask (workers open the stack themselves: only the bounds travel, and the model's shared
part once per worker). Finished tiles are written as they arrive, so an interrupted fit
resumes with the missing ones.
"""

from __future__ import annotations

import dataclasses
import logging
import operator
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.disktables import DiskTables, release_resident
from pipeline.distributed import map_tasks, uses_cluster, warm_workers
from pipeline.fieldstore import FieldStore, TileKey, load_field, new_meta
from pipeline.gramcache import GRAM_FILE, assemble_gram, frame_ids, load_gram, plan_gram, save_gram
from pipeline.trainstack import StackSource, TrainingStack, chunk_edge
from stages.errors import InputError, check_array
from stages.fit.params import TILE_SIZE
from stages.fit.weighting import range_mask
from stages.latlong import check_latlong_shape
from stages.metrics import errors_from_sums, sun_share
from stages.transport import TransportModel

log = logging.getLogger(__name__)

#: The folder beside the store holding the fit's sky tables while it runs (:mod:`pipeline.disktables`).
TABLES_SUFFIX = ".tables"
#: Bytes of city frames one block task reads at most (its observations, float32 RGB).
BLOCK_BYTES = 192 * 2 ** 20
#: Blocks a fit is cut into at least (while a block holds more than one tile).
MIN_BLOCKS = 8


# --------------------------------------------------------------------------- the rules

def holdout_count(n_pairs: int, fraction: float, count: int | None = None) -> int:
    """Pairs to hold out: ``count`` if given, else ``ceil(fraction * n_pairs)``, and at
    least one pair for training."""
    n = count if count is not None else int(np.ceil(fraction * n_pairs))
    return max(0, min(n, n_pairs - 1))


def split_holdout(pairs: list, n: int) -> tuple[list, list]:
    """``(train, held_out)``: ``n`` pairs evenly spaced over the sequence are held out."""
    if n <= 0 or len(pairs) <= n:
        return list(pairs), []
    picks = set(np.linspace(0, len(pairs) - 1, n + 2)[1:-1].round().astype(int).tolist())
    return ([p for i, p in enumerate(pairs) if i not in picks],
            [p for i, p in enumerate(pairs) if i in picks])


def fit_mask(observations: np.ndarray, clipped: np.ndarray, configured: np.ndarray | None,
             auto: bool) -> np.ndarray:
    """The pixels a fit fits (one block of them): the ``configured`` mask (or every pixel),
    and with ``auto`` only those lit and varying (:func:`stages.fit.auto_mask`), less
    any pixel clipped in a training frame (a clipped value is no measurement).

    Parameters
    ----------
    observations : (N, h, w, 3) float32 training values.
    clipped : (N, h, w) bool.
    configured : (h, w) bool or None.
    auto : bool
    """
    if auto:
        check_array("images", observations, ndim=4, last=3, finite=True)
    return _mask_rule(observations.max(axis=0), observations.min(axis=0), clipped.any(axis=0),
                      configured, auto)


def _mask_rule(hi: np.ndarray, lo: np.ndarray, clipped: np.ndarray, configured: np.ndarray | None,
               auto: bool) -> np.ndarray:
    """:func:`fit_mask` from each pixel's (h, w, 3) range over the frames and (h, w) whether
    a frame clipped it."""
    mask = np.ones(clipped.shape, bool) if configured is None else configured.copy()
    if auto:
        mask &= range_mask(hi, lo)
    return mask & ~clipped


# --------------------------------------------------------------------------- blocks

@dataclass(frozen=True)
class Block:
    """A group of tiles fitted by one task.

    Attributes
    ----------
    bounds : (row0, row1, col0, col1) of the tiles' union.
    window : the same grown by the halo (clipped to the image): what the task reads.
    tiles : the store's tile keys inside, with their bounds.
    """

    bounds: tuple[int, int, int, int]
    window: tuple[int, int, int, int]
    tiles: tuple[tuple[TileKey, tuple[int, int, int, int]], ...]


def plan_blocks(store: FieldStore, chunk: int, n_frames: int, halo: int) -> list[Block]:
    """The store's tiles grouped into blocks of about one stack chunk, fewer tiles when
    ``n_frames`` frames of a block would pass :data:`BLOCK_BYTES` or when there would be
    fewer than :data:`MIN_BLOCKS` blocks (small images: enough tasks for every worker)."""
    meta = store.meta
    th, tw = meta.tile_height, meta.tile_width
    rows, cols = meta.grid
    per_row, per_col = max(1, chunk // th), max(1, chunk // tw)

    def too_big() -> bool:
        read = n_frames * 12 * (per_row * th + 2 * halo) * (per_col * tw + 2 * halo)
        count = -(-rows // per_row) * -(-cols // per_col)
        return read > BLOCK_BYTES or count < MIN_BLOCKS

    while per_row * per_col > 1 and too_big():
        if per_row >= per_col:
            per_row = max(1, per_row // 2)
        else:
            per_col = max(1, per_col // 2)
    blocks = []
    for i0 in range(0, rows, per_row):
        for j0 in range(0, cols, per_col):
            keys = [(i, j) for i in range(i0, min(i0 + per_row, rows))
                    for j in range(j0, min(j0 + per_col, cols))]
            tiles = tuple((k, store.bounds(k)) for k in keys)
            r0, c0 = tiles[0][1][0], tiles[0][1][2]
            r1, c1 = tiles[-1][1][1], tiles[-1][1][3]
            window = (max(r0 - halo, 0), min(r1 + halo, meta.height),
                      max(c0 - halo, 0), min(c1 + halo, meta.width))
            blocks.append(Block((r0, r1, c0, c1), window, tiles))
    return blocks


def column_blocks(stack: TrainingStack) -> list[Block]:
    """The stack's chunk columns (every frame of a chunk-sized square of pixels) as blocks
    without halo or tiles: the mask and image passes read each chunk once, a chunk of
    frames at a time (:meth:`pipeline.trainstack.TrainingStack.iter_city_groups`)."""
    height, width, _, edge = stack.shape
    return [Block((r0, min(r0 + edge, height), c0, min(c0 + edge, width)),
                  (r0, min(r0 + edge, height), c0, min(c0 + edge, width)), ())
            for r0 in range(0, height, edge) for c0 in range(0, width, edge)]


# --------------------------------------------------------------------------- the result

@dataclass
class FitResult:
    """What a fit did, for the record and the CLI summary.

    Attributes
    ----------
    store : the field store written.
    mask : (H, W) bool, the fitted pixels.
    clipped_pixels : pixels left out because a training frame clipped them.
    facts : the model's facts (:meth:`stages.transport.TransportModel.describe`).
    train_error, train_mse : (N,) float64 per training frame (relative RMS, MSE) over the mask.
    held_error, held_mse, held_peak, held_sun_share : (F,) float64 per held-out frame.
    reused_tiles : tiles found in the store (a resumed fit), not fitted again.
    reused_gram_frames : training frames whose image-Gram rows came from the Gram the
        previous fit on this stack kept (:mod:`pipeline.gramcache`), not computed again.
    """

    store: Path
    mask: np.ndarray
    clipped_pixels: int
    facts: dict[str, Any]
    train_error: np.ndarray
    train_mse: np.ndarray
    held_error: np.ndarray
    held_mse: np.ndarray
    held_peak: np.ndarray
    held_sun_share: np.ndarray
    reused_tiles: int = 0
    reused_gram_frames: int = 0
    notes: list[str] = dc_field(default_factory=list)


# --------------------------------------------------------------------------- the fit

def fit_stack(stack_path: str | os.PathLike, train_keys: list[str], held_keys: list[str],
              model: TransportModel, params: Any, store_path: str | os.PathLike, *,
              mask: np.ndarray | None = None, auto: bool = False,
              groups: np.ndarray | None = None, tile: tuple[int, int] = (TILE_SIZE, TILE_SIZE),
              halo: int | None = None, weights_dtype: str = "float32",
              init_store: str | os.PathLike | None = None, client=None,
              scheduler: str | None = None, workers: int = 2, threads_per_worker: int = 1,
              progress: bool = True, provenance: dict[str, Any] | None = None,
              input_hashes: dict[str, str] | None = None, resubmits: int = 3) -> FitResult:
    """Fit a field from the training stack's ``train_keys`` and score it on ``held_keys``.

    Parameters
    ----------
    stack_path : the training stack (:class:`pipeline.trainstack.TrainingStack`).
    train_keys, held_keys : frame keys of the stack to fit on and to score on.
    model : the transport model; ``params`` its parameters (``model.params_type``).
    store_path : the field store, created, or resumed when it holds this same fit.
    mask : (H, W) bool, optional, the configured pixels (True = fit).
    auto : also leave out pixels never lit or never varying.
    groups : (N,) int, optional, time block (day) of each training frame.
    tile : (tile_height, tile_width), the store's tiles.
    halo : pixels fitted round each tile; default ``model.halo(params)``.
    weights_dtype : storage of kernel weights ("float32" or "float16").
    init_store : a previous field of the same sizes to start from (models that refine).
    client, scheduler, workers, threads_per_worker : where the tasks run: the caller's
        Dask client, an existing scheduler, or (for models whose tiles pay for one) a
        LocalCluster of ``workers`` processes; else this process.
    progress : tqdm bars per pass.
    provenance, input_hashes : recorded in the store's header (a resumed fit must
        present the same input hashes).
    resubmits : times a task lost with its worker is sent again.
    """
    if client is not None and scheduler is not None:
        raise InputError(f"client and scheduler={scheduler!r}: give one of them, not both")
    if not isinstance(params, model.params_type):
        raise InputError(f"params: the {model.name} model takes {model.params_type.__name__}, "
                         f"got {type(params).__name__}")
    stack = TrainingStack.open(stack_path)
    train, held = stack.positions(train_keys), stack.positions(held_keys)
    if not len(train):
        raise InputError("train_keys: a fit needs at least one training frame")
    height, width, map_height, chunk = stack.shape
    if mask is not None:
        mask = check_array("mask", mask, ndim=2)
        if mask.shape != (height, width) or mask.dtype != bool:
            raise InputError(f"mask: expected ({height}, {width}) bool, got {mask.shape} {mask.dtype}")
    if groups is not None and np.shape(groups) != (len(train),):
        raise InputError(f"groups: expected ({len(train)},), got {np.shape(groups)}")
    halo = model.halo(params) if halo is None else int(halo)
    hashes = dict(input_hashes or {"frames": _keys_digest(stack, train)})
    if init_store is not None:
        hashes["init"] = FieldStore.open(init_store).meta.fingerprint()
    meta = new_meta(height, width, map_height, 2 * map_height, tile=tile, halo=halo,
                    weights_dtype=weights_dtype, fit_params=params, input_hashes=hashes,
                    provenance=dict(provenance or {}, frames=len(train)), model=model.name)
    store = FieldStore.create(store_path, meta, exist_ok=True)
    run = _Runner(client, scheduler, workers, threads_per_worker, progress, resubmits,
                  cluster=uses_cluster(model, client, scheduler))
    with run:
        return _fit(run, stack, train, held, model, params, store, mask, auto, groups, halo,
                    init_store)


def _fit(run, stack, train, held, model, params, store, configured, auto, groups, halo,
         init_store) -> FitResult:
    height, width, map_height, chunk = stack.shape
    blocks = plan_blocks(store, chunk, len(train) + len(held), halo)
    log.info("fit: %s model, %d training and %d held-out frames, city %dx%d, sky maps %dx%d, "
             "%d blocks of tiles", model.name, len(train), len(held), width, height,
             2 * map_height, map_height, len(blocks))
    mask, clipped, energy = _mask_pass(run, stack, train, configured, auto)
    if clipped:
        log.warning("fit: %d city pixels are clipped in at least one training frame; they are "
                    "not fitted", clipped)
    shares: list[float] = []
    space = DiskTables(Path(f"{store.path}{TABLES_SUFFIX}"))
    try:
        tables = model.sky_tables(params, stack.iter_sky(train), len(train),
                                  _with_sun_share(stack.iter_sky(held), shares), len(held),
                                  map_height, groups, space)
        release_resident()  # building them touched every page: the tiles touch a few
        return _fit_tables(run, stack, train, held, blocks, mask, clipped, energy, model, params,
                           store, tables, groups, init_store, shares)
    finally:
        space.remove()


def _fit_tables(run, stack, train, held, blocks, mask, clipped, energy, model, params, store,
                tables, groups, init_store, shares) -> FitResult:
    shared = model.resume(params, tables, store)
    reused = 0
    if shared is not None:
        log.info("%s: shared part found, resuming the tiles", store.path)
    else:
        shared, reused = _shared_part(run, stack, train, mask, energy, model, params, tables,
                                      groups, init_store)
        model.save_shared(store, shared)
    result = _tile_pass(run, stack, train, held, blocks, mask, clipped, model, shared, tables,
                        store, np.asarray(shares))
    return dataclasses.replace(result, reused_gram_frames=reused)


def _shared_part(run, stack, train, mask, energy, model, params, tables, groups, init_store):
    """The model's shared part, and how many frames' Gram rows were kept (the image Gram,
    600 MB at 5,000 frames, is let go before the tiles)."""
    height, width, map_height, _ = stack.shape
    image_sum, sample, reused = (_image_pass(run, stack, train, mask, energy, model, params)
                                 if model.needs_image_pass(params) else (None, None, 0))
    init = None if init_store is None else _load_init(init_store, height, width, map_height)
    shared = model.shared(params, tables, image_sum, sample, groups,
                          lambda message: log.info("%s", message), init=init)
    return shared, reused


def _with_sun_share(maps: Iterator[np.ndarray], shares: list[float]) -> Iterator[np.ndarray]:
    for light in maps:
        shares.append(float(sun_share(light[None])[0]))
        yield light


def _keys_digest(stack: TrainingStack, frames: np.ndarray) -> str:
    from pipeline.digests import text_digest

    entries = stack.digests
    return text_digest("\n".join(f"{stack.keys[i]}:{entries[i]}" for i in frames))


def _load_init(init_store, height: int, width: int, map_height: int):
    from pipeline.errors import FieldFormatError

    init, _ = load_field(init_store)
    if (init.height, init.width, init.map_height) != (height, width, map_height):
        raise FieldFormatError(
            f"{init_store}: field of {init.height}x{init.width} pixels over a {init.map_width}x"
            f"{init.map_height} map; this fit needs {height}x{width} over {2 * map_height}x{map_height}")
    return init


# --------------------------------------------------------------------------- passes

def _mask_pass(run, stack, train, configured, auto) -> tuple[np.ndarray, int, np.ndarray]:
    """The fitted pixels, how many were left out as clipped, and (H, W) float64 each fitted
    pixel's sum of squared training values (0 elsewhere)."""
    height, width = stack.shape[:2]
    mask = np.zeros((height, width), bool)
    energy = np.zeros((height, width))
    clipped_total = 0

    def args(block: Block):
        r0, r1, c0, c1 = block.bounds
        return (block.bounds, None if configured is None else configured[r0:r1, c0:c1])

    def handle(block: Block, result) -> None:
        nonlocal clipped_total
        r0, r1, c0, c1 = block.bounds
        mask[r0:r1, c0:c1], clipped, energy[r0:r1, c0:c1] = result
        clipped_total += clipped

    run.map(column_blocks(stack), _mask_task, (stack.path, train, auto), args, handle, "fit: mask")
    return mask, clipped_total, energy


def _mask_task(common, bounds, configured):
    """A chunk column's mask (:func:`fit_mask`), clipped count and energies, a chunk of
    frames at a time."""
    stack_path, train, auto = common
    r0, r1, c0, c1 = bounds
    shape = (r1 - r0, c1 - c0)
    hi = np.full(shape + (3,), -np.inf, np.float32)
    lo = np.full(shape + (3,), np.inf, np.float32)
    clipped = np.zeros(shape, bool)
    energy = np.zeros(shape)
    for _, obs, hit in _open_stack(stack_path).iter_city_groups(train, (r0, r1), (c0, c1)):
        if auto:   # the range of NaN/inf values means nothing
            check_array("images", obs, ndim=4, last=3, finite=True)
        np.maximum(hi, obs.max(axis=0), out=hi)
        np.minimum(lo, obs.min(axis=0), out=lo)
        clipped |= hit.any(axis=0)
        for frame in obs:                   # float64 sums without a float64 copy of the frames
            energy += np.einsum("hwc,hwc->hw", frame, frame, dtype=np.float64)
    base = np.ones(shape, bool) if configured is None else configured
    mask = _mask_rule(hi, lo, clipped, configured, auto)
    energy = np.where(mask, np.nan_to_num(energy, nan=0.0, posinf=0.0), 0.0)
    return mask, int((base & clipped).sum()), energy


@dataclass(frozen=True)
class _Piece:
    """Pixels ``start:stop`` (in raster order) of those a chunk column's image task sums
    (non-zero weight or change of weight): one task; a column's pixels of every frame that
    would pass :data:`BLOCK_BYTES` are cut into pieces, each reading the column again."""

    bounds: tuple[int, int, int, int]
    start: int
    stop: int


def _image_pieces(stack: TrainingStack, summed: np.ndarray, n_frames: int) -> list[_Piece]:
    """The image pass's tasks: each chunk column's ``summed`` (H, W) pixels, cut into pieces
    of at most :data:`BLOCK_BYTES` of float32 RGB over ``n_frames`` (a column with none has
    one empty piece, for its sampled pixels)."""
    step = max(1, BLOCK_BYTES // (12 * max(n_frames, 1)))
    pieces = []
    for column in column_blocks(stack):
        r0, r1, c0, c1 = column.bounds
        count = int(np.count_nonzero(summed[r0:r1, c0:c1]))
        pieces += [_Piece(column.bounds, p0, min(p0 + step, count))
                   for p0 in range(0, max(count, 1), step)]
    return pieces


def _image_pass(run, stack, train, mask, energy, model, params):
    """The image Gram (only the rows of frames the kept Gram lacks are computed, see
    :mod:`pipeline.gramcache`) and the pixel sample, from one pass over the chunk columns."""
    height, width = stack.shape[:2]
    index = model.sample_index(params, mask, len(train))
    sample = np.empty((len(train), 1, len(index), 3), np.float32)
    frames = frame_ids(stack.keys, stack.digests, train)
    kept = load_gram(stack.path, (height, width))
    plan = plan_gram(kept, frames, mask, model.image_weights(params, mask, energy, len(train)))
    summed = plan.weights != 0 if plan.change is None else (plan.weights != 0) | (plan.change != 0)
    pieces = _image_pieces(stack, summed, len(train))
    sums = _OrderedSum(pieces, {}, _add_partials)
    changed = 0 if plan.change is None else int(np.count_nonzero(plan.change))
    drawn = int(np.count_nonzero(plan.weights))
    if drawn < int(mask.sum()):
        log.info("fit: image Gram over a weighted sample of %d of the %d fitted pixels (%d^2 frames "
                 "x pixels above the budget)", drawn, int(mask.sum()), len(train))

    def args(piece: _Piece):
        r0, r1, c0, c1 = piece.bounds
        pixels = np.flatnonzero(summed[r0:r1, c0:c1].ravel())[piece.start:piece.stop]
        change = None if plan.change is None else plan.change[r0:r1, c0:c1].ravel()[pixels]
        local = _local_index(index, width, piece.bounds) if piece.start == 0 else None
        return (piece.bounds, pixels, plan.weights[r0:r1, c0:c1].ravel()[pixels], change, local)

    def handle(piece: _Piece, result) -> None:
        partials, where, values = result
        sums.add(piece, partials)
        if where is not None:
            sample[:, 0, where] = values

    log.info("fit: image pass over %d frames: Gram rows of %d kept from %s, %d computed; "
             "%d pixels changed weight since", len(train), len(plan.kept),
             stack.path / GRAM_FILE, len(plan.new), changed)
    run.map(pieces, _image_task, (stack.path, train, model, params, plan.kept, plan.new), args,
            handle, "fit: image pass")
    n = len(train)
    new_rows = sums.total.get("new", np.zeros((3, len(plan.new), n)) if len(plan.new) else None)
    gram = assemble_gram(kept, plan, n, new_rows, sums.total.get("correction"))
    save_gram(stack.path, frames, mask, plan.weights, gram)
    return gram, sample, len(plan.kept)


def _add_partials(total: dict, partial: dict) -> dict:
    """A block's image partials added by name into the running float64 total, in place (a
    block without one adds nothing to it)."""
    for name, value in partial.items():
        if name in total:
            total[name] += value
        else:
            total[name] = value.astype(np.float64)
    return total


class _OrderedSum:
    """The sum of one partial per block (any hashable task item), added in the blocks' order whatever order the
    workers return them in, so that it has the same bits on every run, resumed or not
    (floating-point addition is not associative). A partial that arrives before an earlier
    block's waits for it: in practice a few, those of the blocks in flight.

    ``start`` is the total before any block (None: the first block's partial), and
    ``combine(a, b)`` adds two partials (default ``a + b``).
    """

    def __init__(self, blocks: list, start: Any = None,
                 combine: Callable[[Any, Any], Any] = operator.add):
        self._position = {block: i for i, block in enumerate(blocks)}
        self._combine = combine
        self._waiting: dict[int, Any] = {}
        self._next = 0
        self.total: Any = start

    def add(self, block, partial: Any) -> None:
        self._waiting[self._position[block]] = partial
        while self._next in self._waiting:
            value = self._waiting.pop(self._next)
            self.total = value if self.total is None else self._combine(self.total, value)
            self._next += 1


def _local_index(index: np.ndarray, width: int, bounds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions in the sample, and rows and columns inside the block, of the sampled
    pixels that lie in the block."""
    r0, r1, c0, c1 = bounds
    rows, cols = index // width, index % width
    inside = np.flatnonzero((rows >= r0) & (rows < r1) & (cols >= c0) & (cols < c1))
    return inside, rows[inside] - r0, cols[inside] - c0


def _image_task(common, bounds, pixels, weights, change, local):
    """A piece's Gram rows of the new frames and the kept frames' Gram of its pixels whose
    weight changed (times the change), and (first piece of a column) the column's sampled
    pixels' values; the column read once, a chunk of frames at a time, keeping only the
    piece's (n, k, 3) values."""
    stack_path, train, model, params, kept, new = common
    r0, r1, c0, c1 = bounds
    values = np.empty((len(train), 1, len(pixels), 3), np.float32)
    where, rows, cols = local if local is not None else (None, np.zeros(0, int), np.zeros(0, int))
    sampled = np.empty((len(train), len(rows), 3), np.float32)
    if not len(pixels) and not len(rows):
        return {}, where, sampled                                # nothing of this column is used
    for at, obs, _ in _open_stack(stack_path).iter_city_groups(train, (r0, r1), (c0, c1),
                                                               clipped=False):
        values[at, 0] = obs.reshape(len(at), -1, 3)[:, pixels]
        sampled[at] = obs[:, rows, cols]
    partials = {}
    if not len(pixels):
        return partials, where, sampled
    if len(new):
        partials["new"] = model.image_partial(params, values, weights[None], new)
    if change is not None and change.any():
        partials["correction"] = model.image_partial(params, values[kept], change[None])
    return partials, where, sampled


def _tile_pass(run, stack, train, held, blocks, mask, clipped, model, shared, tables, store,
               held_share) -> FitResult:
    done = store.done_tiles()
    added = _OrderedSum(blocks, {name: np.zeros(n) for name, n in (
        ("train_diff", len(train)), ("train_ref", len(train)), ("held_diff", len(held)),
        ("held_ref", len(held)))}, lambda a, b: {name: a[name] + b[name] for name in a})
    held_peak = np.zeros(len(held))
    counts: dict[str, int] = {}

    def args(block: Block):
        w0, w1, v0, v1 = block.window
        todo = tuple(k for k, _ in block.tiles if k not in done)
        return (block, mask[w0:w1, v0:v1], todo)

    def handle(block: Block, result) -> None:
        fitted, block_sums, block_counts = result
        for key, tile_result in fitted:
            store.write_tile(key, tile_result)
        np.maximum(held_peak, block_sums["held_peak"], out=held_peak)
        added.add(block, {name: v for name, v in block_sums.items() if name != "held_peak"})
        for name, value in block_counts.items():
            counts[name] = counts.get(name, 0) + value

    common = (stack.path, train, held, model, shared, store.path)
    run.map(blocks, _tile_task, common, args, handle, "fit: tiles")
    sums = added.total
    fitted_pixels = int(mask.sum())
    train_err, train_mse = errors_from_sums(sums["train_diff"], sums["train_ref"], 3 * fitted_pixels)
    held_err, held_mse = errors_from_sums(sums["held_diff"], sums["held_ref"], 3 * fitted_pixels)
    return FitResult(store=store.path, mask=mask, clipped_pixels=clipped,
                     facts=model.describe(shared, counts, fitted_pixels),
                     train_error=train_err, train_mse=train_mse,
                     held_error=held_err, held_mse=held_mse, held_peak=held_peak,
                     held_sun_share=held_share, reused_tiles=len(done))


def _tile_task(common, block: Block, mask: np.ndarray, todo: tuple[TileKey, ...]):
    """Fit the block's tiles in ``todo`` (read the others from the store) and score all."""
    stack_path, train, held, model, shared, store_path = common
    stack = _open_stack(stack_path)
    w0, w1, v0, v1 = block.window
    obs, _ = stack.read_city(train, (w0, w1), (v0, v1), clipped=False)
    r0, r1, c0, c1 = block.bounds
    held_obs, _ = stack.read_city(held, (r0, r1), (c0, c1), clipped=False)
    store = None
    fitted, counts = [], {}
    sums = {"train_diff": np.zeros(len(train)), "train_ref": np.zeros(len(train)),
            "held_diff": np.zeros(len(held)), "held_ref": np.zeros(len(held)),
            "held_peak": np.zeros(len(held))}
    for key, (t0, t1, u0, u1) in block.tiles:
        crop = (t0 - w0, t1 - w0, u0 - v0, u1 - v0)
        if key in todo:
            result = model.fit_tile(shared, obs, mask, crop, block.window)
            fitted.append((key, result))
        else:
            store = store or FieldStore.open(store_path)
            result = store.read_tile(key)
        for name, value in model.tile_counts(result).items():
            counts[name] = counts.get(name, 0) + value
        tile_mask = mask[crop[0]:crop[1], crop[2]:crop[3]]
        _add_sums(sums, "train", obs[:, crop[0]:crop[1], crop[2]:crop[3]],
                  model.render_tile(shared, result, scored=False), tile_mask)
        if len(held):
            h0, h1, g0, g1 = t0 - r0, t1 - r0, u0 - c0, u1 - c0
            actual = held_obs[:, h0:h1, g0:g1]
            _add_sums(sums, "held", actual, model.render_tile(shared, result, scored=True), tile_mask)
            if tile_mask.any():
                np.maximum(sums["held_peak"], actual[:, tile_mask].max(axis=(1, 2)),
                           out=sums["held_peak"])
    release_resident()  # the block's pages of the sky tables: the next block maps its own
    return fitted, sums, counts


def _add_sums(sums: dict, prefix: str, actual: np.ndarray, predicted: np.ndarray,
              mask: np.ndarray) -> None:
    if not mask.any():
        return
    a = actual[:, mask].astype(np.float64)
    p = predicted[:, mask].astype(np.float64)
    sums[f"{prefix}_diff"] += ((p - a) ** 2).sum(axis=(1, 2))
    sums[f"{prefix}_ref"] += (a ** 2).sum(axis=(1, 2))


def _open_stack(path) -> TrainingStack:
    return TrainingStack.open(path)


# --------------------------------------------------------------------------- where tasks run

class _Runner:
    """Runs a pass's tasks in this process or on Dask, with one progress bar per pass."""

    def __init__(self, client, scheduler, workers, threads_per_worker, progress, resubmits, *,
                 cluster: bool):
        self.options = dict(client=client, scheduler=scheduler, workers=workers,
                            threads_per_worker=threads_per_worker, resubmits=resubmits)
        self.progress = progress
        self.cluster = cluster
        self._context = None
        self.client = None

    def __enter__(self):
        if self.cluster:
            from pipeline.distributed import cluster_client

            self._context = cluster_client(**{k: self.options[k] for k in
                                              ("client", "scheduler", "workers", "threads_per_worker")})
            self.client = self._context.__enter__()
            warm_workers(self.client, self.options["scheduler"])
        return self

    def __exit__(self, *exc):
        if self._context is not None:
            return self._context.__exit__(*exc)
        return False

    def map(self, items: list, task: Callable, common: Any, args: Callable, handle: Callable,
            desc: str) -> None:
        with tqdm(total=len(items), desc=desc, unit="block", disable=not self.progress,
                  dynamic_ncols=True) as bar:
            def done(item, result):
                handle(item, result)
                bar.update(1)

            if self.client is None:
                for item in items:
                    done(item, task(common, *args(item)))
            else:
                map_tasks(self.client, items, task, common, args, done,
                          resubmits=self.options["resubmits"])


# --------------------------------------------------------------------------- arrays in memory

def write_stack(path: str | os.PathLike, lights: np.ndarray, images: np.ndarray, *,
                clipped: np.ndarray | None = None, chunk: int = 128) -> list[str]:
    """A training stack from stacks in memory (tests, benchmarks, synthetic scenes).

    Parameters
    ----------
    path : the stack to write (replaced when it holds other sizes).
    lights : (N, h, 2h, 3) finite float32 lat-long maps.
    images : (N, H, W, 3) finite float32.
    clipped : (N, H, W) bool, optional.
    chunk : chunk edge in pixels.

    Returns
    -------
    The frames' keys (``"f0000"``, ...), in order.
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    h, _ = check_latlong_shape("lights", lights.shape)
    images = check_array("images", images, ndim=4, last=3, finite=True)
    if images.shape[0] != lights.shape[0]:
        raise InputError(f"images: {images.shape[0]} frames, lights: {lights.shape[0]}; "
                         "expected one image per light")
    n, height, width = images.shape[:3]
    none = np.zeros((height, width), bool)
    from pipeline.digests import array_digest

    sources = [StackSource(f"f{i:04d}", array_digest(lights[i], images[i],
                                                     None if clipped is None else clipped[i]))
               for i in range(n)]
    index = {s.key: i for i, s in enumerate(sources)}
    stack = TrainingStack.open_for(path, height, width, h, chunk)

    def read(source: StackSource):
        i = index[source.key]
        return (lights[i].astype(np.float32), images[i].astype(np.float32),
                none if clipped is None else clipped[i])

    stack.sync(sources, read)
    return [s.key for s in sources]


def fit_arrays(lights: np.ndarray, images: np.ndarray, params: Any,
               store_path: str | os.PathLike, *, held: int = 0, stack_path=None,
               **options) -> FitResult:
    """:func:`fit_stack` of stacks in memory: they are written to a training stack first
    (``stack_path``, default beside the store), the last ``held`` frames held out.

    Parameters
    ----------
    lights, images : as :func:`write_stack`.
    params : the model's parameters (the model is the one whose ``params_type`` it is).
    store_path : the field store.
    options : :func:`fit_stack`'s keywords (``mask``, ``groups``, ``tile``, ``client``, ...).
    """
    from stages.transport import model_of

    model = model_of(params)
    stack_path = Path(stack_path if stack_path is not None else f"{store_path}.stack")
    tile = options.get("tile", (TILE_SIZE, TILE_SIZE))
    keys = write_stack(stack_path, lights, images, chunk=chunk_edge(max(tile)))
    n_train = len(keys) - held
    return fit_stack(stack_path, keys[:n_train], keys[n_train:], model, params, store_path,
                     **options)


# --------------------------------------------------------------------------- the record

def fit_values(result: FitResult, model: TransportModel, held_labels: list[dict[str, Any]]
               ) -> dict[str, Any]:
    """The fit's record (JSON values): sizes, errors (training, held-out by sun share, per
    held-out frame) and the model's facts; the same for ``relume fit`` and the fit stage.

    Parameters
    ----------
    result : FitResult
    model : the model fitted.
    held_labels : per held-out frame what names it (e.g. ``{"sky": ..., "city": ...}``).
    """
    from stages.metrics import pooled_psnr_db, spread, sun_groups

    store = FieldStore.open(result.store)
    groups = sun_groups(result.held_sun_share)
    frames = [dict(label, relative_rms=float(e), mse=float(m), peak=float(p),
                   sun_share=round(float(f), 4), group=g)
              for label, e, m, p, f, g in zip(held_labels, result.held_error, result.held_mse,
                                              result.held_peak, result.held_sun_share, groups)]
    fitted = int(result.mask.sum())
    values = {"model": model.name, "training_pairs": len(result.train_error),
              "fitted_pixels": fitted, "masked_pixels": int(result.mask.size - fitted),
              "saturated_pixels": result.clipped_pixels,
              "bytes_per_pixel": round(store.bytes_per_pixel(), 1),
              "reused_tiles": result.reused_tiles,
              "reused_gram_frames": result.reused_gram_frames,
              "training_error": spread(result.train_error if fitted else []),
              "held_out_error": spread(result.held_error if fitted else []),
              "held_out_by_sun": {g: spread([r["relative_rms"] for r in frames if r["group"] == g])
                                  for g in ("sun", "mixed", "overcast")},
              "held_out_frames": frames,
              "held_out_psnr_db": pooled_psnr_db(result.held_mse, result.held_peak) if fitted else None}
    values.update(result.facts)
    return values
