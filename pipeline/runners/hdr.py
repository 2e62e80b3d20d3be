"""Runner of the ``hdr`` stage: every timestamped capture -> linear HDR radiance (:mod:`stages.hdr`).

A bracket is merged with the camera's ``bracket`` settings and ``response`` curve; an HDR
file is checked (linear float) and passed through (:func:`pipeline.captures.read_capture`).
Output ``hdr/<camera>/<key>.exr``: a :class:`pipeline.artefacts.HdrFrame` (radiance and the
mask of pixels clipped in every exposure) stamped with the capture's time, so an item's
input hash covers the capture's content and its timestamp. A capture with non-finite
pixels fails here with their count, so no NaN ever reaches the unwrap or the fit. Values
recorded: saturation counts and the mean luminance (the city's brightness series for the
clock-offset estimate).
"""

from __future__ import annotations

import numpy as np

from pipeline.artefacts import FORMAT, HdrFrame, utc_time, write_hdr_frame
from pipeline.captures import load_response, read_capture
from pipeline.digests import file_digest
from pipeline.errors import ImageFileError
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json,
                              run_items, upstream)
from stages.colour import luminance

STAGE = "hdr"
PREVIOUS = "ingest"


def run(ctx: RunContext) -> StageSummary:
    cams = ctx.config.cameras
    params, responses = {}, {}
    for name in ("sky", "city"):
        cam = getattr(cams, name)
        responses[name] = load_response(cam.response, key=f"cameras.{name}.response")
        params[name] = {"bracket": ctx.params.bracket[name],
                        "response": "linear" if responses[name] is None else file_digest(cam.response)}
    items = []
    for key in upstream(ctx, PREVIOUS):
        cap = ctx.catalog.capture(key)
        # Each item's parameters are its own camera's, so a sky setting leaves city frames be.
        # The time is an input: the frame carries it, so a re-timed capture (a new time zone)
        # is merged again and the new output hash redoes the stages after.
        items.append(WorkItem(key=key, input_hash=hash_json([cap.content_hash, cap.timestamp_utc]),
                              payload=cap, params=params[cap.camera]))
    return run_items(ctx, STAGE, items, {"stage": STAGE, "format": FORMAT},
                     lambda item: _merge(ctx, item, responses))


def _merge(ctx: RunContext, item: WorkItem, responses: dict) -> ItemResult:
    cap = item.payload
    loaded = read_capture(cap.path, response=responses[cap.camera],
                          bracket=ctx.params.bracket[cap.camera])
    if loaded.n_nonfinite:
        raise ImageFileError(f"{cap.path}: {loaded.n_nonfinite} pixels are NaN/inf after the "
                             "merge; the capture is not used")
    frame = HdrFrame(radiance=loaded.radiance, saturated=loaded.saturated,
                     time=utc_time(cap.timestamp_utc), camera=cap.camera)
    path = write_hdr_frame(ctx.workdir.hdr(cap.camera, cap.key), frame)
    mean_lum = float(luminance(loaded.radiance, np.float32).mean())
    return ItemResult(output_path=path, values={
        "n_saturated": loaded.n_saturated, "saturated_fraction": loaded.n_saturated / loaded.saturated.size,
        "mean_luminance": mean_lum, "height": int(loaded.radiance.shape[0]),
        "width": int(loaded.radiance.shape[1]), "kind": loaded.kind})
