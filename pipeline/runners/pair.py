"""Runner of the ``pair`` stage: clock offset and one-to-one sky <-> city pairs (:mod:`stages.pair`).

One item, ``pairing``, whose inputs are every classified sky frame that is not
``broken`` (camera time, upper-hemisphere irradiance) and every city frame with an
HDR image (camera time, mean luminance). The offset (city clock minus sky clock) is
estimated by correlating the two brightness series over ``pairing.search_s``
(with and without the ``too_dark`` sky frames, keeping the stronger correlation peak: at
night cameras may record only their noise floors, which drowns the daylight signal),
unless ``pairing.offset_override_s`` gives it; frames are then paired within
``pairing.tolerance_s``. Pairs, unpaired frames and the estimate are stored as a new
pairing in the catalog; the fit uses the pairs whose sky frame is ``ok``.
"""

from __future__ import annotations

import logging

import numpy as np

from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from stages.pair import PairParams, estimate_clock_offset, pair_by_time

log = logging.getLogger(__name__)

STAGE = "pair"
ITEM = "pairing"
#: Sky labels whose brightness may be only the noise floor (the offset is also estimated without them).
NO_SIGNAL_LABELS = ("too_dark",)
#: Fewest sky frames with signal for the estimate to leave the others out.
MIN_SIGNAL_FRAMES = 10


def series(ctx: RunContext) -> tuple[list[tuple[str, float, float, str]], list[tuple[str, float, float]]]:
    """``(sky, city)`` lists of ``(key, camera time, brightness[, sky label])``, sorted by time."""
    classes = ctx.catalog.classifications()
    sky, city = [], []
    for key, (label, _, measures) in classes.items():
        cap = ctx.catalog.capture(key)
        if label != "broken" and cap.timestamp_utc is not None:
            sky.append((key, cap.timestamp_utc, float(measures["irradiance_up"]), label))
    for key, rec in upstream(ctx, "hdr").items():
        cap = ctx.catalog.capture(key)
        if cap.camera == "city" and cap.timestamp_utc is not None:
            city.append((key, cap.timestamp_utc, float(rec.values["mean_luminance"])))
    return sorted(sky, key=lambda r: (r[1], r[0])), sorted(city, key=lambda r: (r[1], r[0]))


def run(ctx: RunContext) -> StageSummary:
    sky, city = series(ctx)
    params = ctx.params.pair
    item = WorkItem(key=ITEM, input_hash=hash_json([sky, city]), payload=(sky, city))
    summary = run_items(ctx, STAGE, [item] if sky and city else [], params,
                        lambda it: _pair(ctx, it, params))
    latest = ctx.catalog.latest_pairing()
    if latest is not None:
        summary.note = f"offset {latest.offset_s:+.1f} s ({latest.source}), {len(latest.pairs)} pairs"
    elif not (sky and city):
        summary.note = "nothing to pair yet"
    return summary


def _pair(ctx: RunContext, item: WorkItem, params: PairParams) -> ItemResult:
    cfg = params
    sky, city = item.payload
    st = np.array([s[1] for s in sky])
    ct = np.array([t for _, t, _ in city])
    details: dict = {}
    if cfg.offset_override_s is not None:
        offset, uncertainty, source = cfg.offset_override_s, None, "override"
    else:
        # Night frames help when both cameras still see the scene and spoil the estimate when
        # they record noise floors: estimate with and without them, keep the stronger peak.
        lit = [s for s in sky if s[3] not in NO_SIGNAL_LABELS]
        subsets = [sky] + ([lit] if MIN_SIGNAL_FRAMES <= len(lit) < len(sky) else [])
        est = max((estimate_clock_offset(np.array([s[1] for s in used]), [s[2] for s in used], ct,
                                         [v for *_, v in city],
                                         search_s=cfg.search_s, step_s=cfg.step_s,
                                         trend_window_s=cfg.trend_window_s, refine=cfg.refine,
                                         n_bootstrap=cfg.n_bootstrap, seed=cfg.seed)
                   for used in subsets), key=lambda e: e.peak_correlation)
        offset, uncertainty, source = est.offset_s, est.uncertainty_s, "estimated"
        details = {"method": est.method, "peak_offset_s": est.peak_offset_s,
                   "peak_correlation": est.peak_correlation,
                   "second_correlation": est.second_correlation, "n_overlap": est.n_overlap}
        lo, hi = cfg.search_s
        if min(est.peak_offset_s - lo, hi - est.peak_offset_s) <= cfg.step_s:
            log.warning("pair: the correlation peaks at %+.1f s, the edge of pairing.search_s "
                        "[%g, %g]: the true offset may lie outside; widen the range or set "
                        "pairing.offset_override_s", est.peak_offset_s, lo, hi)
    pairing = pair_by_time(st, ct, offset, cfg.tolerance_s)
    pairs = [(sky[i][0], city[j][0], float(r)) for (i, j), r in zip(pairing.pairs, pairing.residual_s)]
    unpaired = {"sky": [sky[i][0] for i in pairing.unpaired_sky],
                "city": [city[j][0] for j in pairing.unpaired_city]}

    def commit() -> None:
        ctx.catalog.save_pairing(offset_s=offset, uncertainty_s=uncertainty, source=source,
                                 pairs=pairs, unpaired=unpaired, input_hash=item.input_hash,
                                 params_hash=hash_json(params), details=details, run_id=ctx.run_id)

    return ItemResult(values={"offset_s": offset, "uncertainty_s": uncertainty, "pairs": len(pairs),
                              "unpaired_sky": len(unpaired["sky"]),
                              "unpaired_city": len(unpaired["city"])}, commit=commit)
