"""Runner of the ``classify`` stage: ok / sun_only / too_dark / broken per sky frame (:mod:`stages.classify`).

Input: the filled :class:`~pipeline.artefacts.SkyMap` ``fill/<key>.exr``, the capture's camera
time (for the predicted sun direction, ``classify.check_sun``) and the unwrap's
rim check (``rim_shift_px``: a bumped camera is ``broken``). ``too_dark`` is judged
against the site's own energies (:func:`stages.classify.site_reference_energy`, the
median of its lit frames, rounded to two significant digits so that every new frame
does not relabel the site); the reference is part of the stage's parameters, so when
it moves every frame is relabelled. The measured values, the label and its reason
are the item's record (values ``label`` and ``measures``, the reason: what
:meth:`pipeline.catalog.Catalog.classifications` reads); a changed threshold re-labels every frame.
"""

from __future__ import annotations

import math

from pipeline.artefacts import read_sky_map
from pipeline.catalog import CLASSIFY_STAGE
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from stages.classify import classify_sky, site_reference_energy, sky_measures
from stages.solar import solar_position, sun_direction

STAGE = CLASSIFY_STAGE
PREVIOUS = "fill"


def run(ctx: RunContext) -> StageSummary:
    cfg = ctx.config
    items = []
    unwraps = upstream(ctx, "unwrap")
    for key, rec in upstream(ctx, PREVIOUS).items():
        cap = ctx.catalog.capture(key)
        shift = unwraps[key].values.get("rim_shift_px") if key in unwraps else None
        items.append(WorkItem(key=key, input_hash=hash_json([rec.output_hash, cap.timestamp_utc, shift]),
                              payload=(rec.output_path, cap.timestamp_utc, shift)))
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
    path, when, shift = item.payload
    sky = read_sky_map(path)
    sun = None
    thresholds = ctx.params.classify
    if thresholds.check_sun and when is not None:
        elevation, azimuth = solar_position([when], cfg.site.latitude_deg, cfg.site.longitude_deg)
        sun = sun_direction(elevation, azimuth, cfg.site.north_heading_deg)[0]
    measures = sky_measures(sky.radiance, valid=sky.valid, saturated=sky.saturated, sun_direction=sun,
                            params=thresholds)
    measures["rim_shift_px"] = float("nan") if shift is None else float(shift)
    return measures


def _classify(ctx: RunContext, item: WorkItem, params: dict, measures: dict | None) -> ItemResult:
    measures = measures if measures is not None else _measures(ctx, item)
    label, reason = classify_sky(measures, ctx.params.classify,
                                 reference_energy=params["reference_energy"])
    return ItemResult(values={"label": label, "measures": measures}, reason=reason)
