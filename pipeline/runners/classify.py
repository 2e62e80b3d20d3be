"""Runner of the ``classify`` stage: ok / sun_only / too_dark / broken per sky frame (:mod:`stages.classify`).

Input: ``fill/<key>.exr`` (R, G, B, F filled, S saturated) and the capture's camera
time (for the predicted sun direction, ``classify.check_sun``). The measured values,
the label and its reason go into the catalog (table ``classification``); a changed
threshold re-labels every frame.
"""

from __future__ import annotations

from pipeline.imageio import read_channels
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from stages.classify import classify_sky, sky_measures
from stages.solar import solar_position, sun_direction

STAGE = "classify"
PREVIOUS = "fill"


def run(ctx: RunContext) -> StageSummary:
    cfg = ctx.config
    params = {"classify": cfg.classify.model_dump(mode="json"), "site": cfg.site.model_dump(mode="json")}
    items = []
    for key, rec in upstream(ctx, PREVIOUS).items():
        cap = ctx.catalog.capture(key)
        items.append(WorkItem(key=key, input_hash=hash_json([rec.output_hash, cap.timestamp_utc]),
                              payload=(rec.output_path, cap.timestamp_utc)))
    summary = run_items(ctx, STAGE, items, params, lambda item: _classify(ctx, item, params))
    counts = ctx.catalog.class_counts()
    summary.note = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    return summary


def _classify(ctx: RunContext, item: WorkItem, params: dict) -> ItemResult:
    cfg = ctx.config
    path, when = item.payload
    pixels, _ = read_channels(path, ("R", "G", "B", "F", "S"))
    sun = None
    thresholds = cfg.classify.thresholds()
    if thresholds.check_sun and when is not None:
        elevation, azimuth = solar_position([when], cfg.site.latitude_deg, cfg.site.longitude_deg)
        sun = sun_direction(elevation, azimuth, cfg.site.north_heading_deg)[0]
    measures = sky_measures(pixels[..., :3], valid=pixels[..., 3] < 0.5, saturated=pixels[..., 4] > 0.5,
                            sun_direction=sun, params=thresholds)
    label, reason = classify_sky(measures, thresholds)

    def commit() -> None:
        ctx.catalog.set_classification(item.key, label, reason, measures, hash_json(params))

    return ItemResult(values={"label": label, **measures}, reason=reason, commit=commit)
