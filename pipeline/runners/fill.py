"""Runner of the ``fill`` stage: fill the blind spot and the camera's reflection (:mod:`stages.fill`).

Input: ``unwrap/<key>.exr`` (R, G, B, V valid, S saturated). The camera's reflection
is ``probe.occlusion_mask`` (a lat-long image of the map's size, non-zero = camera)
when configured, else detected per frame around the direction back at the probe
camera. Output ``fill/<key>.exr``: R, G, B filled radiance, F (1 where filled), S.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import ImageFileError
from pipeline.imageio import read_channels, read_image, write_latlong_exr
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, file_hash, run_items,
                              same_time, upstream)
from stages.fill import detect_camera_reflection, fill_latlong


STAGE = "fill"
PREVIOUS = "unwrap"


def run(ctx: RunContext) -> StageSummary:
    probe = ctx.config.probe
    mask_path = probe.occlusion_mask
    params = {"method": probe.fill_method, "heading_deg": probe.heading_deg,
              "tilt_deg": probe.tilt_deg,
              "occlusion_mask": None if mask_path is None else file_hash(mask_path)}
    camera_mask = None if mask_path is None else _read_mask(mask_path, probe.latlong_height)
    items = [WorkItem(key=k, input_hash=r.output_hash, payload=r.output_path)
             for k, r in upstream(ctx, PREVIOUS).items()]
    return run_items(ctx, STAGE, items, params, lambda item: _fill(ctx, item, camera_mask))


def _read_mask(path: Path, height: int) -> np.ndarray:
    pixels, _ = read_image(path, rgb=False)
    if pixels.shape[:2] != (height, 2 * height):
        raise ImageFileError(f"{path}: probe.occlusion_mask is {pixels.shape[1]}x{pixels.shape[0]}, "
                             f"expected the lat-long size {2 * height}x{height}")
    return (pixels != 0).any(axis=2)


def _fill(ctx: RunContext, item: WorkItem, camera_mask: np.ndarray | None) -> ItemResult:
    pixels, info = read_channels(item.payload, ("R", "G", "B", "V", "S"))
    latlong, valid, saturated = pixels[..., :3], pixels[..., 3] > 0.5, pixels[..., 4]
    if camera_mask is None:
        toward_camera = -ctx.config.probe.geometry(0.0, 0.0, 100.0).basis()[2]
        camera_mask = detect_camera_reflection(latlong, valid, toward_camera)
    result = fill_latlong(latlong, valid, camera_mask=camera_mask, method=ctx.config.probe.fill_method)
    out = np.concatenate([result.latlong, result.filled[..., None].astype(np.float32),
                          saturated[..., None]], axis=2)
    path = write_latlong_exr(ctx.workdir.fill(item.key), out, attributes=same_time(info),
                             channels=("R", "G", "B", "F", "S"))
    return ItemResult(output_path=path, values={"filled_fraction": float(result.fraction),
                                                "camera_pixels": int(camera_mask.sum())})
