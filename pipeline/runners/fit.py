"""Runner of the ``fit`` stage: the reflectance field from the usable pairs (paper §5, :mod:`stages.fit`).

Usable pairs: the latest pairing's pairs whose sky frame is classified ``ok`` and whose
filled sky map and city image exist, less those whose measured sky holds clipped pixels
(classify's ``saturated_fraction`` > 0, from the sky map's saturation mask: a clipped sun's
radiance is only a lower bound, so the light that lit the city is unknown; docs/CONVENTIONS.md keeps
clipped values out of every fit) and those whose city frame has another size than most; the
fit's record lists what was left out and why (``left_out``). ``fit.holdout_fraction`` of
them (or ``fit.holdout_pairs``), evenly spaced in time, are kept out for validation (the
``heldout`` render sequence); the rest train the field with ``fit.model``'s transport
model (:mod:`stages.transport`) through the one fit orchestration,
:func:`pipeline.fitting.fit_stack`, that ``relume fit`` also uses. Every usable pair's
frames are first written into the site's training stack (``field/training.stack``,
:mod:`pipeline.trainstack`), only the new or changed ones, and the fit streams from it;
every tile is checkpointed, so a killed fit resumes.

The fit's record holds the held-out error beside the training error, both as image
relative RMS over the fitted pixels (median and quartiles over frames), the
held-out frames split by sun share (:func:`stages.metrics.sun_groups`); a warning
says when the held-out error is far above the training error (overfitting).

One item, ``field``. Its input hash covers the training pairs' files, so a new frame
means a new fit; when a previous field of the same parameters exists, the new fit
starts from it (progressive refinement, ``init_store``) unless ``--force``; the
smooth model refits from scratch instead (closed form, seconds), and says so. Under
``relume ingest``/``watch`` a refit waits until ``fit.refine_min_new_pairs`` new
usable pairs have arrived. Each fit has its own store
``field/field-<hash>.relume``, named by its inputs, parameters and starting field,
so a resumed fit finds exactly its own tiles.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tqdm import tqdm

from pipeline.artefacts import read_hdr_frame, read_sky_map
from pipeline.digests import file_digest
from pipeline.fieldstore import HEADER_NAME
from pipeline.fitting import fit_stack, fit_values, holdout_count, split_holdout
from pipeline.imageio import read_mask
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json,
                              run_items, upstream)
from pipeline.trainstack import StackSource, TrainingStack, chunk_edge
from stages.errors import InputError
from stages.metrics import error_line
from stages.transport import model_named

log = logging.getLogger(__name__)

STAGE = "fit"
ITEM = "field"
#: The site's training stack in the field folder (every usable pair's frames, appended to).
STACK_NAME = "training.stack"
#: Warn when the held-out error's median exceeds the training error's by this factor.
OVERFIT_RATIO = 3.0  # the demo's healthy smooth fit sits at 2.2 (new days, noise); K=25 kernels at 4


def usable_pairs(ctx: RunContext) -> tuple[list[tuple[str, str]], dict[str, list[list[str]]]]:
    """The latest pairing's pairs usable for fitting, and the ones left out.

    Returns
    -------
    pairs : (sky key, city key) in sky-time order.
    left_out : ``{"clipped_sky": [[sky, city], ...], "odd_city_size": [...]}``, the pairs of
        frames classified ``ok`` whose sky map holds clipped measured pixels, or whose city
        frame is not of the size most have (a stray file is left out, not the whole fit).
    """
    pairing = ctx.catalog.latest_pairing()
    if pairing is None:
        return [], {"clipped_sky": [], "odd_city_size": []}
    classes = ctx.catalog.classifications()
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    pairs = [(s, c) for s, c, _ in pairing.pairs
             if classes.get(s, ("",))[0] == "ok" and s in fills and c in hdrs]
    clipped = [p for p in pairs if classes[p[0]][2]["saturated_fraction"] > 0]
    if clipped:
        log.warning("fit: %d sky frame(s) have clipped pixels in the measured sky (their light is "
                    "only a lower bound), left out: %s; shorter sky exposures (or an ND filter) keep "
                    "the sun unclipped", len(clipped),
                    ", ".join(ctx.catalog.capture(s).path for s, _ in clipped))
    pairs = [p for p in pairs if p not in clipped]
    size = {c: (hdrs[c].values.get("width"), hdrs[c].values.get("height")) for _, c in pairs}
    common = Counter(size.values()).most_common(1)
    odd = [p for p in pairs if size[p[1]] != common[0][0]]
    if odd:
        log.warning("fit: %d city frame(s) are not %sx%s like the others, left out: %s", len(odd),
                    *common[0][0], ", ".join(ctx.catalog.capture(c).path for _, c in odd))
    pairs = [p for p in pairs if p not in odd]
    times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
    left_out = {"clipped_sky": [list(p) for p in clipped], "odd_city_size": [list(p) for p in odd]}
    return sorted(pairs, key=lambda p: (times[p[0]], p[0])), left_out


def fit_params(ctx: RunContext) -> dict:
    """What decides the field's content (not where it runs: workers, scheduler)."""
    fit = ctx.config.fit
    return {"model": ctx.params.model, "params": ctx.params.fit, "tile_size": fit.tile_size,
            "holdout_fraction": fit.holdout_fraction, "holdout_pairs": fit.holdout_pairs,
            "mask": file_digest(fit.mask) if fit.mask is not None else None}


def run(ctx: RunContext) -> StageSummary:
    pairs, left_out = usable_pairs(ctx)
    cfg = ctx.config.fit
    train, held_out = split_holdout(pairs, holdout_count(len(pairs), cfg.holdout_fraction,
                                                         cfg.holdout_pairs))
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
        if new < cfg.refine_min_new_pairs:
            summary.note = (f"{new} new usable pair(s); refining at "
                            f"{cfg.refine_min_new_pairs} (fit.refine_min_new_pairs)")
            return summary
    item = WorkItem(key=ITEM, input_hash=input_hash, payload=(train, held_out, left_out))
    summary = run_items(ctx, STAGE, [item], params, lambda it: _fit(ctx, it, params, previous))
    latest = ctx.catalog.latest_field()
    if latest is not None:
        summary.note = f"{latest.mode}, {len(latest.pair_keys)} training pairs; " + error_line(latest.values)
        summary.outputs["field"] = Path(latest.path)
    return summary



def _same_size(files: list[tuple[str, str]], what: str,
               read: Callable[[str], Any]) -> Iterator[np.ndarray]:
    """The ``radiance`` of ``read(path)`` for each ``(key, path)``, one at a time, each of the
    first one's size (InputError naming the file otherwise)."""
    first = None
    for key, path in files:
        radiance = read(path).radiance
        if first is None:
            first = (radiance.shape, key)
        if radiance.shape != first[0]:
            raise InputError(f"{what} of {key} ({path}) is {radiance.shape[1]}x{radiance.shape[0]}, "
                             f"the first one ({first[1]}) {first[0][1]}x{first[0][0]}; every frame "
                             "of a fit needs the same size")
        yield radiance


def sky_radiance(ctx: RunContext, pairs: list[tuple[str, str]]) -> np.ndarray:
    """(N, h, 2h, 3) float32 radiance of the pairs' filled sky maps (all of one size)."""
    fills = upstream(ctx, "fill")
    return np.stack(list(_same_size([(s, fills[s].output_path) for s, _ in pairs], "sky map",
                                    read_sky_map)))


def pair_frames(ctx: RunContext, pairs: list[tuple[str, str]]
                ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Each pair's (h, 2h, 3) float32 filled sky map and (H, W, 3) float32 city frame, read one
    pair at a time (a campaign's pairs do not fit in memory), all of the first one's sizes."""
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    return zip(_same_size([(s, fills[s].output_path) for s, _ in pairs], "sky map", read_sky_map),
               _same_size([(c, hdrs[c].output_path) for _, c in pairs], "city image",
                          read_hdr_frame))


def overfit_warning(values: dict) -> str | None:
    """Why a fit record looks overfitted (held-out error above :data:`OVERFIT_RATIO` x the
    training error), with what to try; None when it does not."""
    train, held = values["training_error"]["median"], values["held_out_error"]["median"]
    if train is None or held is None or held <= OVERFIT_RATIO * train:
        return None
    hint = model_named(values["model"]).overfit_hint
    return (f"held-out error {held:.3g} is {held / train:.1f}x the training error {train:.3g} over "
            f"{values['held_out_error']['count']} frames: the field overfits its "
            f"{values['training_pairs']} training frames; try {hint}")


def day_groups(ctx: RunContext, train: list[tuple[str, str]]) -> np.ndarray | None:
    """(N,) int local solar day of each training pair's sky frame: the folds of lambda's
    cross-validation. None when the pairs span fewer than two days (the fit then holds
    out contiguous blocks of time instead)."""
    times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
    shift = ctx.config.site.longitude_deg / 15.0 * 3600.0
    days = np.array([int((times[s] + shift) // 86400) for s, _ in train], dtype=np.int64)
    if len(np.unique(days)) < 2:
        log.info("fit: the training pairs span one day; lambda is cross-validated on contiguous "
                 "blocks of time instead of days")
        return None
    return days


def _fit(ctx: RunContext, item: WorkItem, params: dict, previous) -> ItemResult:
    cfg = ctx.config.fit
    model = model_named(ctx.params.model)
    train, held_out, left_out = item.payload
    init = None
    params_hash = hash_json(params)
    if (model.refines and previous is not None and not ctx.force
            and previous.params_hash == params_hash and Path(previous.path, HEADER_NAME).exists()):
        init = previous.path
    store = ctx.workdir.field_dir / f"field-{hash_json([item.input_hash, params_hash, init])[:16]}.relume"
    stack_path = ctx.workdir.field_dir / STACK_NAME
    height, width = _write_stack(ctx, stack_path, train + held_out)
    mask = read_mask(cfg.mask, (height, width), "fit.mask") if cfg.mask is not None else None
    refit = not model.refines and previous is not None and previous.input_hash != item.input_hash
    log.info("fit: %s", f"refining {init}" if init else
             "refitting from scratch with the new frames (closed form)" if refit else "from scratch")
    ctx.fit_kernels_ready()
    start = time.perf_counter()
    result = fit_stack(stack_path, [_stack_key(p) for p in train], [_stack_key(p) for p in held_out],
                       model, ctx.params.fit, store, mask=mask, auto=cfg.mask is None,
                       groups=day_groups(ctx, train), tile=(cfg.tile_size, cfg.tile_size),
                       init_store=init, scheduler=ctx.scheduler, workers=cfg.workers,
                       threads_per_worker=cfg.threads_per_worker, progress=ctx.progress,
                       provenance={"pairs": [list(p) for p in train], "run_id": ctx.run_id},
                       input_hashes={"pairs": item.input_hash, "mask": params["mask"] or "none"})
    values = fit_values(result, model, [{"sky": s, "city": c} for s, c in held_out])
    values.update(held_out=[list(p) for p in held_out], left_out=left_out,
                  fit_seconds=round(time.perf_counter() - start, 3),
                  mode="refine" if init else "refit" if refit else "fit")
    warning = overfit_warning(values)
    if warning:
        log.warning("fit: %s", warning)

    def commit() -> None:
        ctx.catalog.save_field_state(path=str(store), mode=values["mode"], pair_keys=train,
                                     input_hash=item.input_hash, params_hash=params_hash,
                                     values=values, run_id=ctx.run_id)

    return ItemResult(output_path=store, values=values, commit=commit)


def _stack_key(pair: tuple[str, str]) -> str:
    return f"{pair[0]}|{pair[1]}"


def _write_stack(ctx: RunContext, stack_path: Path, pairs: list[tuple[str, str]]) -> tuple[int, int]:
    """Write the pairs' filled sky maps and city frames into the site's training stack
    (only new or changed ones: the stack keeps every pair it was given); ``(H, W)``."""
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    first_sky, first_city = pairs[0]
    height, width = (int(hdrs[first_city].values["height"]), int(hdrs[first_city].values["width"]))
    map_height = read_sky_map(fills[first_sky].output_path).radiance.shape[0]
    stack = TrainingStack.open_for(stack_path, height, width, map_height, chunk_edge(ctx.config.fit.tile_size))
    sources = [StackSource(_stack_key((s, c)), hash_json([fills[s].output_hash, hdrs[c].output_hash]))
               for s, c in pairs]
    paths = {_stack_key((s, c)): (fills[s].output_path, hdrs[c].output_path) for s, c in pairs}

    def read(source: StackSource):
        sky_path, city_path = paths[source.key]
        city = read_hdr_frame(city_path)
        return read_sky_map(sky_path).radiance, city.radiance, city.saturated

    with tqdm(desc="fit: training stack", unit="frame", disable=not ctx.progress,
              dynamic_ncols=True) as bar:
        def step(done: int, total: int) -> None:
            bar.total = total
            bar.update(1)

        report = stack.sync(sources, read, progress=step)
    log.info("fit: training stack %s: %d frame(s) written, %d reused", stack_path, report.written,
             report.reused)
    return height, width
