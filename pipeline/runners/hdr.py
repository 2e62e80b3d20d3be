"""Runner of the ``hdr`` stage: every timestamped capture -> linear HDR radiance (:mod:`stages.hdr`).

A bracket is merged with the camera's ``bracket`` settings and ``response`` curve; an
HDR file is checked (linear float) and passed through (:func:`pipeline.captures.read_capture`).
Output ``hdr/<camera>/<key>.exr``: channels R, G, B and S (1 where every exposure was
clipped). A capture with non-finite pixels fails here with their count, so no NaN
ever reaches the unwrap or the fit. Values recorded: saturation counts and the mean
luminance (the city's brightness series for the clock-offset estimate).
"""

from __future__ import annotations

import numpy as np

from pipeline.captures import load_response, read_capture
from pipeline.errors import ImageFileError
from pipeline.imageio import write_image
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, file_hash, hash_json,
                              run_items, time_attributes, upstream)

STAGE = "hdr"
PREVIOUS = "ingest"
_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


def run(ctx: RunContext) -> StageSummary:
    cams = ctx.config.cameras
    params, responses = {}, {}
    for name in ("sky", "city"):
        cam = getattr(cams, name)
        responses[name] = load_response(cam.response, key=f"cameras.{name}.response")
        params[name] = {"bracket": cam.bracket.model_dump(mode="json"),
                        "response": "linear" if responses[name] is None else file_hash(cam.response)}
    items = []
    for key in upstream(ctx, PREVIOUS):
        cap = ctx.catalog.capture(key)
        # The camera's own settings are part of the input, so a sky setting leaves city frames be.
        items.append(WorkItem(key=key, input_hash=f"{cap.content_hash}:{_short(params[cap.camera])}",
                              payload=cap))
    return run_items(ctx, STAGE, items, {"stage": STAGE}, lambda item: _merge(ctx, item, responses))


def _short(obj) -> str:
    return hash_json(obj)[:16]


def _merge(ctx: RunContext, item: WorkItem, responses: dict) -> ItemResult:
    cap = item.payload
    cam = getattr(ctx.config.cameras, cap.camera)
    loaded = read_capture(cap.path, response=responses[cap.camera],
                          merge_options=cam.bracket.model_dump())
    if loaded.n_nonfinite:
        raise ImageFileError(f"{cap.path}: {loaded.n_nonfinite} pixels are NaN/inf after the "
                             "merge; the capture is not used")
    out = np.concatenate([loaded.radiance, loaded.saturated[..., None].astype(np.float32)], axis=2)
    path = write_image(ctx.workdir.hdr(cap.camera, cap.key), out,
                       attributes=time_attributes(cap.timestamp_utc), channels=("R", "G", "B", "S"))
    mean_lum = float((loaded.radiance @ _LUMA).mean())
    return ItemResult(output_path=path, values={
        "n_saturated": loaded.n_saturated, "saturated_fraction": loaded.n_saturated / loaded.saturated.size,
        "mean_luminance": mean_lum, "height": int(out.shape[0]), "width": int(out.shape[1]),
        "kind": loaded.kind})
