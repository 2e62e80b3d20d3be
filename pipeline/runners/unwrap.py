"""Runner of the ``unwrap`` stage: sky HDR images -> lat-long maps (:mod:`stages.unwrap`).

Input per sky capture: its HDR image ``hdr/sky/<key>.exr`` (channels R, G, B, S with
S = 1 where the bracket was clipped in every exposure). Output ``unwrap/<key>.exr``:
channels R, G, B (lat-long radiance), V (1 where the sphere shows the direction) and
S (the saturation mask carried to the map). The sphere is detected per frame
(``probe.sphere: detect``) or taken from the config; the unwrap map (the expensive
part) is built once per geometry and image size within a run.
"""

from __future__ import annotations

import numpy as np

from pipeline.imageio import read_channels, write_latlong_exr
from pipeline.config import SphereConfig
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, run_items, same_time,
                              upstream)
from stages.unwrap import apply_unwrap_map, detect_sphere, make_unwrap_map


STAGE = "unwrap"
PREVIOUS = "hdr"


def run(ctx: RunContext) -> StageSummary:
    probe = ctx.config.probe
    params = probe.model_dump(mode="json", exclude={"occlusion_mask", "fill_method"})
    maps: dict = {}  # (geometry, image shape) -> UnwrapMap, for this run only
    items = [WorkItem(key=k, input_hash=r.output_hash, payload=r.output_path)
             for k, r in upstream(ctx, PREVIOUS).items() if k.startswith("sky-")]
    return run_items(ctx, STAGE, items, params, lambda item: _unwrap(ctx, item, maps))


def _unwrap(ctx: RunContext, item: WorkItem, maps: dict) -> ItemResult:
    probe = ctx.config.probe
    pixels, info = read_channels(item.payload, ("R", "G", "B", "S"))
    image, saturated = pixels[..., :3], pixels[..., 3]
    name = ctx.catalog.capture(item.key).path  # errors name the user's capture, not our copy
    if isinstance(probe.sphere, SphereConfig):
        cx, cy, r = probe.sphere.centre_x, probe.sphere.centre_y, probe.sphere.radius
    else:
        # Detection is good to ~0.5 px; a 0.25 px grid lets frames share one map.
        cx, cy, r = (round(4 * v) / 4 for v in detect_sphere(image, name=name))
    geometry = probe.geometry(cx, cy, r)
    key = (geometry, image.shape)
    if key not in maps:
        maps[key] = make_unwrap_map(geometry, image.shape, probe.latlong_height,
                                    supersample=probe.supersample)
    umap = maps[key]
    latlong, valid = apply_unwrap_map(image, umap, reflectance=probe.reflectance, name=name)
    sat_map, _ = apply_unwrap_map(np.repeat(saturated[..., None], 3, axis=2), umap, name=name)
    out = np.concatenate([latlong, valid[..., None].astype(np.float32),
                          (sat_map[..., :1] > 0).astype(np.float32)], axis=2)
    path = write_latlong_exr(ctx.workdir.unwrap(item.key), out, attributes=same_time(info),
                             channels=("R", "G", "B", "V", "S"))
    return ItemResult(output_path=path, values={
        "centre_x": float(cx), "centre_y": float(cy), "radius": float(r),
        "valid_fraction": float(valid.mean())})
