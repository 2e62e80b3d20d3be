"""Runner of the ``fit`` stage: the reflectance field from the usable pairs (paper §5, :mod:`stages.fit`).

Usable pairs: the latest pairing's pairs whose sky frame is classified ``ok`` and
whose filled sky map and city image exist. ``fit.holdout_pairs`` of them, evenly
spaced in time, are kept out for validation (the ``heldout`` render sequence); the
rest train the field with :func:`pipeline.distributed.fit_tiled` (tiles on Dask,
every tile checkpointed, so a killed fit resumes).

One item, ``field``. Its input hash covers the training pairs' files, so a new frame
means a new fit; when a previous field of the same parameters exists, the new fit
starts from it (progressive refinement, ``init_store``) unless ``--force``. Under
``relume ingest``/``watch`` a refit waits until ``fit.refine_min_new_pairs`` new
usable pairs have arrived. Each fit has its own store
``field/field-<hash>.relume``, named by its inputs, parameters and starting field,
so a resumed fit finds exactly its own tiles.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import numpy as np

from pipeline.distributed import fit_tiled
from pipeline.fieldstore import HEADER_NAME, FieldStore
from pipeline.imageio import read_channels, read_image
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, file_hash, hash_json,
                              run_items, upstream)
from stages.errors import InputError
from stages.fit import auto_mask

log = logging.getLogger(__name__)

STAGE = "fit"
ITEM = "field"


def usable_pairs(ctx: RunContext) -> list[tuple[str, str]]:
    """(sky key, city key) of the latest pairing usable for fitting, in sky-time order."""
    pairing = ctx.catalog.latest_pairing()
    if pairing is None:
        return []
    classes = ctx.catalog.classifications()
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    pairs = [(s, c) for s, c, _ in pairing.pairs
             if classes.get(s, ("",))[0] == "ok" and s in fills and c in hdrs]
    # A city frame of another size than most (a stray file) is left out, not the whole fit.
    size = lambda c: (hdrs[c].values.get("width"), hdrs[c].values.get("height"))  # noqa: E731
    common = Counter(size(c) for _, c in pairs).most_common(1)
    odd = [c for _, c in pairs if size(c) != common[0][0]]
    if odd:
        log.warning("fit: %d city frame(s) are not %sx%s like the others, left out: %s", len(odd),
                    *common[0][0], ", ".join(ctx.catalog.capture(c).path for c in odd))
        pairs = [p for p in pairs if p[1] not in odd]
    times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
    return sorted(pairs, key=lambda p: (times[p[0]], p[0]))


def split_holdout(pairs: list[tuple[str, str]], n: int) -> tuple[list, list]:
    """``(train, held_out)``: ``n`` pairs evenly spaced over the sequence are held out."""
    if n <= 0 or len(pairs) <= n:
        return list(pairs), []
    picks = set(np.linspace(0, len(pairs) - 1, n + 2)[1:-1].round().astype(int).tolist())
    return ([p for i, p in enumerate(pairs) if i not in picks],
            [p for i, p in enumerate(pairs) if i in picks])


def fit_params(ctx: RunContext) -> dict:
    """What decides the field's content (not where it runs: workers, scheduler)."""
    fit = ctx.config.fit
    return {"params": fit.params(), "tile_size": fit.tile_size, "holdout_pairs": fit.holdout_pairs,
            "mask": file_hash(fit.mask) if fit.mask is not None else None}


def run(ctx: RunContext) -> StageSummary:
    pairs = usable_pairs(ctx)
    train, held_out = split_holdout(pairs, ctx.config.fit.holdout_pairs)
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    input_hash = hash_json([[s, fills[s].output_hash, c, hdrs[c].output_hash] for s, c in train])
    params = fit_params(ctx)
    previous = ctx.catalog.latest_field()
    summary = StageSummary(STAGE)
    if not train:
        summary.note = "no usable pairs yet"
        return summary
    if ctx.refine_only and previous is not None and previous.input_hash != input_hash:
        new = len(set(map(tuple, train)) - set(map(tuple, previous.pair_keys)))
        if new < ctx.config.fit.refine_min_new_pairs:
            summary.note = (f"{new} new usable pair(s); refining at "
                            f"{ctx.config.fit.refine_min_new_pairs} (fit.refine_min_new_pairs)")
            return summary
    item = WorkItem(key=ITEM, input_hash=input_hash, payload=(train, held_out))
    summary = run_items(ctx, STAGE, [item], params, lambda it: _fit(ctx, it, params, previous))
    latest = ctx.catalog.latest_field()
    if latest is not None:
        summary.note = f"{latest.mode}, {len(latest.pair_keys)} training pairs"
        summary.outputs["field"] = Path(latest.path)
    return summary


def _stack(files: list[tuple[str, str]], what: str, channels: tuple[str, ...] = ("R", "G", "B")
           ) -> np.ndarray:
    """(N, H, W, C) of the named channels of each file; all must have the first one's size."""
    arrays = [read_channels(path, channels)[0] for _, path in files]
    for (key, path), a in zip(files, arrays):
        if a.shape != arrays[0].shape:
            raise InputError(f"{what} of {key} ({path}) is {a.shape[1]}x{a.shape[0]}, the first one "
                             f"({files[0][0]}) {arrays[0].shape[1]}x{arrays[0].shape[0]}; every "
                             "frame of a fit needs the same size")
    return np.stack(arrays)


def _fit_mask(images: np.ndarray, saturated: np.ndarray, mask_path: Path | None
              ) -> tuple[np.ndarray, int]:
    """Pixels to fit: the configured mask (or those that vary), less any pixel clipped
    in a training frame (a clipped value is no measurement: DESIGN.md)."""
    if mask_path is None:
        mask = auto_mask(images)
    else:
        pixels, _ = read_image(mask_path)
        if pixels.shape[:2] != images.shape[1:3]:
            raise InputError(f"{mask_path}: fit.mask is {pixels.shape[1]}x{pixels.shape[0]}, the city "
                             f"images are {images.shape[2]}x{images.shape[1]}")
        mask = (pixels != 0).any(axis=2)
    clipped = saturated.any(axis=0) & mask
    if clipped.any():
        log.warning("fit: %d city pixels are clipped in at least one training frame; they get no "
                    "kernels", int(clipped.sum()))
    return mask & ~clipped, int(clipped.sum())


def _fit(ctx: RunContext, item: WorkItem, params: dict, previous) -> ItemResult:
    cfg = ctx.config.fit
    train, held_out = item.payload
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    init = None
    params_hash = hash_json(params)
    if (previous is not None and not ctx.force and previous.params_hash == params_hash
            and Path(previous.path, HEADER_NAME).exists()):
        init = previous.path
    store = ctx.workdir.field_dir / f"field-{hash_json([item.input_hash, params_hash, init])[:16]}.relume"
    lights = _stack([(s, fills[s].output_path) for s, _ in train], "sky map")
    city = _stack([(c, hdrs[c].output_path) for _, c in train], "city image", ("R", "G", "B", "S"))
    images = np.ascontiguousarray(city[..., :3])
    mask, n_saturated = _fit_mask(images, city[..., 3] > 0.5, cfg.mask)
    log.info("fit: %d pairs, city %dx%d (%d pixels fitted), sky maps %dx%d, %s", len(train),
             images.shape[2], images.shape[1], int(mask.sum()), lights.shape[2], lights.shape[1],
             f"refining {init}" if init else "from scratch")
    start = time.perf_counter()
    field = fit_tiled(lights, images, cfg.params(), store, mask=mask,
                      tile=(cfg.tile_size, cfg.tile_size), scheduler=ctx.scheduler,
                      workers=cfg.workers, threads_per_worker=cfg.threads_per_worker,
                      init_store=init, progress=ctx.progress,
                      provenance={"pairs": [list(p) for p in train], "run_id": ctx.run_id})
    seconds = time.perf_counter() - start
    error = FieldStore.open(store).assemble_error()
    values = {"training_pairs": len(train), "held_out": [list(p) for p in held_out],
              "saturated_pixels": n_saturated,
              "kernels": field.n_kernels, "kernels_per_pixel": field.n_kernels / max(1, int(mask.sum())),
              "fit_seconds": round(seconds, 3),
              "mean_error": float(error[np.isfinite(error)].mean()) if np.isfinite(error).any() else None,
              "mode": "refine" if init else "fit"}

    def commit() -> None:
        ctx.catalog.save_field_state(path=str(store), mode=values["mode"], pair_keys=train,
                                     input_hash=item.input_hash, params_hash=params_hash,
                                     values=values, run_id=ctx.run_id)

    return ItemResult(output_path=store / HEADER_NAME, values=values, commit=commit)
