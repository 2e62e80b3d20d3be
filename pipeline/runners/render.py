"""Runner of the ``render`` stage: relight the field under each configured sequence (paper §7).

One item per ``render.sequences`` entry:

- ``bars``: a bar of light sliding across the sky (:func:`stages.lights.sliding_bars`);
- ``rotation``: a shipped or given HDR map turned through a full circle
  (:func:`pipeline.imageio.load_light` + :func:`stages.lights.azimuth_sweep`);
- ``heldout``: the filled sky maps of the pairs the fit held out; each frame is named and
  tagged with its sky capture's time (``heldout_0003_20260620T164000Z.exr``, ``capDate``
  in UTC) and names both captures' files in its header.

Frames are rendered ``render.batch_size`` at a time (:func:`stages.relight.relighter`:
either model reads the field once per batch) and written as float EXR into
``render/<name>/``; ``frames.json`` (written last;
:class:`pipeline.artefacts.RenderedSequence`) lists them with digests of their pixels and,
for ``heldout``, the pairs. A sequence is redone when the field (the digest the fit recorded
for its store) or its settings change; the store is checked against that digest before it
is loaded (:func:`pipeline.runners.check_output`).
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.atomic import prepare_destination
from pipeline.artefacts import RenderedSequence, write_rendered_sequence
from pipeline.schema import BarsSequence, HeldoutSequence, RotationSequence
from pipeline.digests import array_digest, file_digest
from pipeline.fieldstore import load_field
from pipeline.imageio import load_light, write_exr_sequence, write_image
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, check_output,
                              hash_json, run_items, upstream)
from pipeline.runners.fit import sky_radiance
from pipeline.shipped import SHIPPED_MAPS, shipped_map
from stages.lights import azimuth_sweep, sliding_bars
from stages.relight import relighter

STAGE = "render"
MANIFEST = "frames.json"


def run(ctx: RunContext) -> StageSummary:
    latest = ctx.catalog.latest_field()
    fit = upstream(ctx, "fit").get("field")
    if latest is None or fit is None:
        summary = StageSummary(STAGE)
        summary.note = "no field yet"
        return summary
    fills = upstream(ctx, "fill")
    held_out = [(s, c) for s, c in fit.values.get("held_out", []) if s in fills]
    items = []
    for seq in ctx.config.render.sequences:
        inputs = [fit.output_hash, seq.model_dump(mode="json")]
        if isinstance(seq, HeldoutSequence):
            inputs.append([[s, fills[s].output_hash] for s, _ in held_out])
        elif isinstance(seq, RotationSequence) and seq.map not in SHIPPED_MAPS:
            inputs.append(file_digest(seq.map))
        items.append(WorkItem(key=seq.name, input_hash=hash_json(inputs), payload=seq))
    cache: dict = {}  # the field, loaded once per run when some sequence needs rendering

    def field():
        if "field" not in cache:
            check_output("fit", fit)
            cache["field"] = load_field(latest.path)[0]
        return cache["field"]

    summary = run_items(ctx, STAGE, items, ctx.params.render,
                        lambda item: _render(ctx, item, field, held_out))
    for seq in ctx.config.render.sequences:
        summary.outputs[f"render {seq.name}"] = ctx.workdir.render(seq.name)
    return summary


def sequence_lights(ctx: RunContext, seq, height: int, held_out: list[tuple[str, str]]
                    ) -> np.ndarray:
    """The sequence's lat-long maps at ``height``, (F, h, 2h, 3) float32 (held-out ones: the
    filled sky maps of ``held_out``, at the maps' own height)."""
    if isinstance(seq, BarsSequence):
        return sliding_bars(height, orientation=seq.orientation, width_deg=seq.width_deg,
                            positions=seq.positions, value=seq.value, soft_edge_px=seq.soft_edge_px)
    if isinstance(seq, RotationSequence):
        path = shipped_map(seq.map) if seq.map in SHIPPED_MAPS else Path(seq.map)
        return azimuth_sweep(seq.scale * load_light(path, height), seq.steps)
    if not held_out:
        raise ValueError("no held-out pairs (fit.holdout_pairs is 0 or too few usable pairs)")
    return sky_radiance(ctx, held_out)


def _render(ctx: RunContext, item: WorkItem, field, held_out: list[tuple[str, str]]) -> ItemResult:
    seq = item.payload
    kf = field()
    lights = sequence_lights(ctx, seq, kf.map_height, held_out)
    folder = ctx.workdir.render(seq.name)
    batch = ctx.params.render.batch_size
    frames, digests = [], []
    relight = relighter(kf, batch=batch)
    facts = _held_out_facts(ctx, held_out) if isinstance(seq, HeldoutSequence) else None
    for start in range(0, len(lights), batch):
        chunk = relight(lights[start:start + batch])
        if facts is None:
            frames += write_exr_sequence(folder, chunk, stem=seq.name, start=start,
                                         attributes={"DateTime": ""})
        else:
            frames += [write_image(prepare_destination(
                folder / f"{seq.name}_{start + i:04d}_{facts[start + i][0]}.exr"),
                frame, attributes=facts[start + i][1]) for i, frame in enumerate(chunk)]
        digests += [array_digest(f) for f in chunk]
    rendered = RenderedSequence(name=seq.name, kind=seq.kind, field=str(ctx.catalog.latest_field().path),
                                frames=tuple(p.name for p in frames), digests=tuple(digests),
                                pairs=tuple(held_out) if isinstance(seq, HeldoutSequence) else None)
    path = write_rendered_sequence(folder / MANIFEST, rendered)
    return ItemResult(output_path=path, values={"frames": len(frames)})


def _held_out_facts(ctx: RunContext, pairs: list[tuple[str, str]]) -> list[tuple[str, dict]]:
    """Per held-out pair: its sky capture's time for the file name (``20260620T164000Z``) and
    the EXR header (``capDate``/``utcOffset`` as OpenImageIO's ``DateTime``, UTC, and the two
    captures' inbox files as ``relume:sky_capture`` / ``relume:city_capture``)."""
    captures = {c.key: c for c in ctx.catalog.captures()}
    out = []
    for sky, city in pairs:
        when = captures[sky].timestamp_utc
        stamp = datetime.fromtimestamp(when, timezone.utc) if when is not None else None
        header = {"DateTime": stamp.strftime("%Y:%m:%d %H:%M:%S") if stamp else "",
                  "relume:sky_capture": captures[sky].path, "relume:city_capture": captures[city].path}
        if stamp:
            header["utcOffset"] = 0.0
        out.append((stamp.strftime("%Y%m%dT%H%M%SZ") if stamp else "unknown-time", header))
    return out
