"""Runner of the ``classify`` stage: ok / sun_only / too_dark / broken per sky frame (:mod:`stages.classify`).

Input: the filled :class:`~pipeline.artefacts.SkyMap` ``fill/<key>.exr``, the capture's camera
time (for the predicted sun direction, ``classify.check_sun``) and the unwrap's
rim check and glint (rim shift, resize, glint offset; with the shift's persistence over
neighbouring frames, :func:`stages.classify.shift_persistence`: a confirmed move is
``broken``, :func:`stages.classify.shift_confirmation`). ``too_dark`` is judged
against the site's own energies (:func:`stages.classify.site_reference_energy`, the
median of its lit frames, rounded to two significant digits so that every new frame
does not relabel the site); the reference is part of the stage's parameters, so when
it moves every frame is relabelled. The measured values, the label and its reason
are the item's record (values ``label`` and ``measures``, the reason: what
:meth:`pipeline.catalog.Catalog.classifications` reads); a changed threshold re-labels every frame.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.artefacts import read_sky_map
from pipeline.catalog import CLASSIFY_STAGE
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from stages.classify import classify_sky, shift_persistence, site_reference_energy, sky_measures
from stages.solar import sun_vectors

STAGE = CLASSIFY_STAGE
PREVIOUS = "fill"


def run(ctx: RunContext) -> StageSummary:
    cfg = ctx.config
    items = []
    moves = _probe_moves(ctx)
    for key, rec in upstream(ctx, PREVIOUS).items():
        cap = ctx.catalog.capture(key)
        move = moves.get(key, {})
        items.append(WorkItem(key=key, input_hash=hash_json([rec.output_hash, cap.timestamp_utc, move]),
                              payload=(rec.output_path, cap.timestamp_utc, move)))
    measured = _measure_changed(ctx, items)
    known = ctx.catalog.classifications()
    energies = [measured[i.key]["total_energy"] if i.key in measured else known[i.key][2]["total_energy"]
                for i in items if i.key in measured or i.key in known]
    reference = _two_digits(site_reference_energy(energies, ctx.params.classify.lit_fraction))
    params = {"classify": ctx.params.classify, "site": cfg.site.model_dump(mode="json"),
              "reference_energy": reference}
    summary = run_items(ctx, STAGE, items, params,
                        lambda item: _classify(ctx, item, params, measured.get(item.key)))
    counts = ctx.catalog.class_counts()
    summary.note = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    if reference is not None:
        summary.note += f"; site lit median energy {reference:.3g}"
    return summary


#: The unwrap's measures of the probe's move that the classifier reads.
_MOVE_KEYS = ("rim_shift_px", "rim_resize_px", "glint_offset_px")


def _probe_moves(ctx: RunContext) -> dict[str, dict[str, float | None]]:
    """Per sky frame, the unwrap's rim shift, resize and glint offset, and whether a neighbouring
    frame in time shares the shift (:func:`stages.classify.shift_persistence`)."""
    unwraps = upstream(ctx, "unwrap")
    keys = sorted(unwraps)
    if not keys:
        return {}
    get = lambda k, name: unwraps[k].values.get(name)  # noqa: E731
    num = lambda v: np.nan if v is None else float(v)  # noqa: E731
    times = [num(ctx.catalog.capture(k).timestamp_utc) for k in keys]
    persists = shift_persistence(times, [num(get(k, "rim_dx")) for k in keys],
                                 [num(get(k, "rim_dy")) for k in keys],
                                 0.5 * ctx.params.classify.max_rim_shift_px)
    return {k: {**{name: get(k, name) for name in _MOVE_KEYS},
                "rim_shift_persists": None if np.isnan(p) else float(p)} for k, p in zip(keys, persists)}


def _two_digits(value: float) -> float | None:
    if not (math.isfinite(value) and value > 0):
        return None
    return float(f"{value:.2g}")


def _measure_changed(ctx: RunContext, items: list[WorkItem]) -> dict[str, dict]:
    """Measures of the items whose input changed since they were classified (the others' are
    in the catalog), for the site's reference energy."""
    known = ctx.catalog.classifications()
    records = ctx.catalog.stage_records(STAGE)
    out = {}
    for item in items:
        rec = records.get(item.key)
        if item.key in known and rec is not None and rec.input_hash == item.input_hash:
            continue
        try:
            out[item.key] = _measures(ctx, item)
        except Exception:  # noqa: BLE001 - the item's own pass records why it fails
            continue
    return out


def _measures(ctx: RunContext, item: WorkItem) -> dict:
    cfg = ctx.config
    path, when, move = item.payload
    sky = read_sky_map(path)
    sun = None
    thresholds = ctx.params.classify
    if thresholds.check_sun and when is not None:
        sun = sun_vectors([when], cfg.site.latitude_deg, cfg.site.longitude_deg,
                          cfg.site.north_heading_deg)[0]
    measures = sky_measures(sky.radiance, valid=sky.valid, saturated=sky.saturated, sun_direction=sun,
                            params=thresholds)
    measures.update({k: float("nan") if v is None else float(v) for k, v in move.items()})
    return measures


def _classify(ctx: RunContext, item: WorkItem, params: dict, measures: dict | None) -> ItemResult:
    measures = measures if measures is not None else _measures(ctx, item)
    label, reason = classify_sky(measures, ctx.params.classify,
                                 reference_energy=params["reference_energy"])
    return ItemResult(values={"label": label, "measures": measures}, reason=reason)
