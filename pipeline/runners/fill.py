"""Runner of the ``fill`` stage: fill the blind spot and the camera's reflection (:mod:`stages.fill`).

Input: the :class:`~pipeline.artefacts.SkyMap` ``unwrap/<key>.exr``. The camera's reflection
is ``probe.occlusion_mask`` (a lat-long image of the map's size, non-zero = camera)
when configured, else detected per frame around the direction back at the probe
camera. Output ``fill/<key>.exr``: the filled :class:`~pipeline.artefacts.SkyMap`, valid
where the probe measured the sky (the unwrap's valid pixels less the camera's reflection;
every other pixel is filled), its saturation mask unchanged.
"""

from __future__ import annotations

import numpy as np

from pipeline.artefacts import FORMAT, SkyMap, read_sky_map, write_sky_map
from pipeline.digests import file_digest
from pipeline.imageio import read_mask
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, run_items,
                              upstream)
from stages.fill import detect_camera_reflection, fill_latlong


STAGE = "fill"
PREVIOUS = "unwrap"


def run(ctx: RunContext) -> StageSummary:
    probe = ctx.config.probe
    mask_path = probe.occlusion_mask
    params = {"method": probe.fill_method, "heading_deg": probe.heading_deg,
              "tilt_deg": probe.tilt_deg,
              "occlusion_mask": None if mask_path is None else file_digest(mask_path), "format": FORMAT}
    height = probe.latlong_height
    camera_mask = None if mask_path is None else read_mask(mask_path, (height, 2 * height),
                                                           "probe.occlusion_mask")
    items = [WorkItem(key=k, input_hash=r.output_hash, payload=r.output_path)
             for k, r in upstream(ctx, PREVIOUS).items()]
    return run_items(ctx, STAGE, items, params, lambda item: _fill(ctx, item, camera_mask))


def _fill(ctx: RunContext, item: WorkItem, camera_mask: np.ndarray | None) -> ItemResult:
    sky = read_sky_map(item.payload)
    if camera_mask is None:
        toward_camera = -ctx.config.probe.geometry(0.0, 0.0, 100.0).basis()[2]
        camera_mask = detect_camera_reflection(sky.radiance, sky.valid, toward_camera)
    result = fill_latlong(sky.radiance, sky.valid, camera_mask=camera_mask,
                          method=ctx.config.probe.fill_method)
    filled = SkyMap(radiance=result.latlong, valid=~result.filled, saturated=sky.saturated,
                    time=sky.time)
    path = write_sky_map(ctx.workdir.fill(item.key), filled)
    return ItemResult(output_path=path, values={"filled_fraction": float(result.fraction),
                                                "camera_pixels": int(camera_mask.sum())})
