"""Runner of the ``export`` stage: MP4s, contact sheets, comparison sheets, kernel pictures, report.

One item per rendered sequence: its EXR frames (``render/<name>/frames.json``) are
tone-mapped (``export.operator``, one exposure per sequence unless ``export.exposure``)
into ``export/<name>.mp4`` and ``export/<name>_contact.png``
(:func:`pipeline.export.export_sequence`); held-out frames also get an
actual | predicted | error sheet each. Then one item ``report``: kernel pictures
(paper Figure 8) and the kernels-per-pixel map, and ``export/report/report.html`` +
``report.json`` (:func:`pipeline.report.build_report`) with the held-out errors (for a
smooth field each with its confidence map and numbers, :mod:`stages.smooth.coverage`),
Table 1's kernel statistics, the classification, pairing and clock offset, and, with
``export.study.enabled``, the validation studies of :mod:`pipeline.study` (error against
training frames, speed against error) on a crop, from the field's own training and
held-out pairs. ``export.study`` is a parameter of the report only, not of the videos.
The report leaves out, with a warning naming the files, the field's pairs whose filled sky
map or city image is gone; with none left it goes without the figures of single pixels
and the study.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.artefacts import (RenderedSequence, read_hdr_frame, read_rendered_frames,
                                read_rendered_sequence, read_sky_map)
from pipeline.export import contact_indices, export_sequence
from pipeline.fieldstore import FieldStore, load_field
from pipeline.figures import write_comparison_sheet, write_confidence_sheet
from pipeline.graph import STAGE_NAMES
from pipeline.jit import warm_up_fit
from pipeline.kernel_figures import (write_component_energy, write_kernel_count_map, write_kernel_pictures,
                                    write_transport_pictures)
from pipeline.report import build_report
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from pipeline.runners.fit import day_groups, pair_frames, sky_radiance
from pipeline.runners.render import sequence_lights
from pipeline.demo_site import demo_scene, read_demo_truth
from pipeline.schema import HeldoutSequence
from pipeline.study import KeptNumbers, centre_crop, model_comparison, run_study, study_data
from pipeline.atomic import atomic_write_bytes
from stages.field import KernelField
from stages.kernelviz import kernel_statistics
from stages.metrics import error_map, relative_rms, spread
from stages.synthetic.transport import KIND_NAMES
from stages.tonemap import exposure_from_statistics
from stages.smooth import SmoothField, cell_integrals
from stages.smooth.coverage import direction_coverage, frame_confidence, light_confidence
from stages.smooth.diagnostics import transport_concentration, transport_map

log = logging.getLogger(__name__)

STAGE = "export"
REPORT = "report"
#: Folder under ``export/report`` of the crop study's finished fits and model rows
#: (:class:`pipeline.study.KeptNumbers`).
STUDY_FITS = "study-fits"
#: Sky maps the report holds at most: beyond, its pictures and crop study use evenly spaced
#: pairs (a campaign's thousands of maps do not fit in memory).
REPORT_SKY_BYTES = 512 * 2 ** 20


def run(ctx: RunContext) -> StageSummary:
    renders = upstream(ctx, "render")
    wanted = [s.name for s in ctx.config.render.sequences if s.name in renders]
    params = ctx.params.video
    items = [WorkItem(key=name, input_hash=renders[name].output_hash, payload=renders[name].output_path)
             for name in wanted]
    summary = run_items(ctx, STAGE, items, params, lambda item: _export(ctx, item))
    exports = {k: r for k, r in upstream(ctx, STAGE).items() if k in wanted}
    if ctx.config.export.report and exports:
        report_in = hash_json([[k, r.output_hash] for k, r in sorted(exports.items())]
                              + [_catalog_facts(ctx)])
        rep = run_items(ctx, STAGE, [WorkItem(key=REPORT, input_hash=report_in)],
                        ctx.config.export.model_dump(mode="json"), lambda item: _report(ctx, exports))
        summary.done += rep.done
        summary.unchanged += rep.unchanged
        summary.failed += rep.failed
        summary.failures += rep.failures
    for name in wanted:
        summary.outputs[f"video {name}"] = ctx.workdir.export / f"{name}.mp4"
    if ctx.config.export.report:
        summary.outputs["report"] = ctx.workdir.export / REPORT / "report.html"
    return summary


def _export(ctx: RunContext, item: WorkItem) -> ItemResult:
    video = ctx.params.video
    rendered = read_rendered_sequence(item.payload)

    def frames(indices) -> np.ndarray:  # a batch at a time: a long 4K sequence is gigabytes
        return read_rendered_frames(item.payload, rendered, indices)

    labels = None
    if rendered.kind == "heldout":  # the contact sheet captions each frame with its capture time
        times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
        labels = [_capture_time(times.get(sky)) for sky, _ in rendered.pairs]
    out = export_sequence(frames, ctx.workdir.export, name=item.key, n_frames=len(rendered.frames),
                          batch_size=ctx.params.render.batch_size, fps=video.fps, crf=video.crf,
                          operator=video.operator, exposure=video.exposure, exr=False, mp4=True,
                          contact=True, labels=labels)
    record = {"sequence": item.key, "frames": int(out["frames"]), "exposure": float(out["exposure"]),
              "mp4": str(out["mp4"]), "contact": str(out["contact"])}
    if rendered.kind == "heldout":
        record["held_out"] = _comparisons(ctx, item.key, rendered, frames)
    path = atomic_write_bytes(ctx.workdir.export / f"{item.key}.json",
                              json.dumps(record, indent=1).encode())
    return ItemResult(output_path=path, values={k: v for k, v in record.items() if k != "held_out"})


def _comparisons(ctx: RunContext, name: str, rendered: RenderedSequence,
                 predicted: Callable[[Sequence[int]], np.ndarray]) -> list[dict]:
    """actual | predicted | error sheets of the held-out frames, on one error colour scale and
    one exposure, titled with the capture time; errors over the fitted pixels.

    Two passes, a frame at a time: the error scale (the largest 99th percentile of a frame's
    error) and the exposure (of the per-pixel median of up to 16 evenly spaced actual frames,
    :func:`pipeline.export.contact_indices`), then the sheets."""
    times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
    pairs = list(rendered.pairs)
    if not pairs:
        return []
    hdrs = upstream(ctx, "hdr")

    def actual(i: int) -> np.ndarray:
        return read_hdr_frame(hdrs[pairs[i][1]].output_path).radiance

    mask = _fit_mask_of_latest(ctx, actual(0).shape[:2])
    error_max = max(max(float(np.percentile(np.where(mask, error_map(actual(i), predicted([i])[0]),
                                                     0.0), 99)) for i in range(len(pairs))), 1e-6)
    exposure = exposure_from_statistics(np.median([actual(i) for i in contact_indices(len(pairs))],
                                                  axis=0))
    rows = []
    for i, (sky, city) in enumerate(pairs):
        a, pred = actual(i), predicted([i])[0]
        when = _capture_time(times.get(sky))
        sheet, metrics = write_comparison_sheet(ctx.workdir.export / f"{name}_compare_{i:02d}.png",
                                                a, pred, operator=ctx.params.video.operator,
                                                mask=mask, error_max=error_max, exposure=exposure,
                                                title=f"held out, {when}")
        rows.append({"name": when, "sky": sky, "city": city, "sheet": str(sheet),
                     "relative_rms": metrics["relative_rms"], "psnr_db": _finite(metrics["psnr_db"])})
    return rows


def _fit_mask_of_latest(ctx: RunContext, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels the latest field covers (:meth:`FieldStore.covered`); every
    pixel when there is no field or it covers none of this shape."""
    latest = ctx.catalog.latest_field()
    if latest is None:
        return np.ones(shape, dtype=bool)
    ctx.verify_field()
    covered = FieldStore.open(latest.path).covered()
    return covered if covered.shape == shape and covered.any() else np.ones(shape, dtype=bool)


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _catalog_facts(ctx: RunContext) -> dict:
    """What the report states about the catalog (part of the report's input)."""
    pairing = ctx.catalog.latest_pairing()
    field = ctx.catalog.latest_field()
    return {
        "classification": ctx.catalog.class_counts(),
        "pairing": None if pairing is None else {
            "pairs": len(pairing.pairs), "tolerance_s": ctx.config.pairing.tolerance_s,
            **{f"unpaired_{k}": len(v) for k, v in sorted(pairing.unpaired.items())}},
        "clock_offset": None if pairing is None else {
            "offset_s": pairing.offset_s, "uncertainty_s": pairing.uncertainty_s,
            "source": pairing.source},
        "field": None if field is None else {"path": field.path, "mode": field.mode,
                                             "training_pairs": len(field.pair_keys)},
    }


def _usable_pairs(ctx: RunContext, pairs, what: str, needed_by: str) -> list[tuple[str, str]]:
    """The ``pairs`` whose filled sky map and city image are recorded and on disk.

    A warning names what the others lack (``what``: which of the field's pairs they are;
    ``needed_by``: what the report goes without when none is left).
    """
    fills, hdrs = upstream(ctx, "fill"), upstream(ctx, "hdr")
    usable, missing = [], []
    for sky, city in pairs:
        lacks = [m for m in (_missing(fills, "fill", sky), _missing(hdrs, "hdr", city)) if m]
        missing += lacks
        if not lacks:
            usable.append((sky, city))
    if missing:
        which = (f"{len(pairs) - len(usable)} of the field's {len(pairs)} {what} pairs lack their"
                 if usable else f"none of the field's {len(pairs)} {what} pairs has its")
        outcome = (f"the report uses the other {len(usable)}" if usable else
                   f"the report goes without {needed_by}")
        log.warning("export: %s filled sky map and city image (missing: %s); %s; rerun hdr and "
                    "fill (relume run --to fill) to write them again", which,
                    ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else ""), outcome)
    return usable


def _missing(records: dict, stage: str, key: str) -> str | None:
    """What ``stage``'s output of ``key`` lacks: the file's path, "<stage> <key> (no record)",
    or None when it is there."""
    if key not in records:
        return f"{stage} {key} (no record)"
    path = records[key].output_path
    return None if Path(path).exists() else path


@dataclass(frozen=True)
class _Views:
    """What the report reads of some pairs, a pair at a time (issue 17: a campaign's frames
    do not fit in memory, so it holds at most :data:`REPORT_SKY_BYTES` of sky maps and the
    frames' values only where it draws or fits them).

    Attributes
    ----------
    pairs : the pairs read: all, or evenly spaced ones when their maps pass the budget.
    lights : (n, h, 2h, 3) float32 their sky maps.
    city : (H, W, 3) float32 the mean of their city frames.
    values : (n, k, 3) float32 their city values at the pixels asked for.
    crop : (n, ch, cw, 3) float32 their city frames in the window asked for, or None.
    """

    pairs: list[tuple[str, str]]
    lights: np.ndarray
    city: np.ndarray
    values: np.ndarray
    crop: np.ndarray | None


def _views(ctx: RunContext, pairs: list[tuple[str, str]], pixels: list[tuple[int, int]],
           window: tuple[int, int, int, int] | None) -> _Views:
    """:class:`_Views` of ``pairs``: one pass over their files."""
    first_map = read_sky_map(upstream(ctx, "fill")[pairs[0][0]].output_path).radiance
    n = int(min(len(pairs), max(1, REPORT_SKY_BYTES // first_map.nbytes)))
    if n < len(pairs):
        log.info("export: the report's pictures and study use %d of the %d pairs, evenly spaced "
                 "(their sky maps would pass %d MiB)", n, len(pairs), REPORT_SKY_BYTES >> 20)
    used = [pairs[i] for i in np.unique(np.linspace(0, len(pairs) - 1, n).round().astype(int))]
    rows, cols = (np.array([p[i] for p in pixels], dtype=np.int64) for i in (0, 1))
    lights, values, crops, total = [], [], [], None
    for maps, frame in pair_frames(ctx, used):
        total = frame.astype(np.float64) if total is None else total + frame
        lights.append(maps)
        values.append(frame[rows, cols])
        if window is not None:
            r0, r1, c0, c1 = window
            crops.append(frame[r0:r1, c0:c1].copy())
    return _Views(used, np.stack(lights), (total / len(used)).astype(np.float32),
                  np.stack(values), np.stack(crops) if window is not None else None)


def _study_window(ctx: RunContext, shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """The crop study's window on a city of ``shape``, or None when the study is off."""
    cfg = ctx.config.export.study
    return centre_crop(shape[0], shape[1], cfg.crop_px) if cfg.enabled else None


def _study(ctx: RunContext, latest, pairs, views: _Views) -> dict | None:
    """:func:`pipeline.study.run_study` on the field's training and held-out pairs (None: no
    held-out pair to score)."""
    cfg = ctx.config.export.study
    held_out = latest.values.get("held_out", [])
    if not held_out:
        log.info("export: no held-out pairs (fit.holdout_pairs), the report has no study")
        return None
    held = _usable_pairs(ctx, held_out, "held-out", "the study")
    if not held:
        return None
    window = _study_window(ctx, views.city.shape[:2])
    held_views = _views(ctx, held, [], window)
    data = study_data(views.lights, views.crop, held_views.lights, held_views.crop, window)
    pairs = views.pairs
    ctx.fit_kernels_ready()
    params = ctx.params
    warm_up_fit(params.kernels)  # the paper's kernels are fitted here: say so when cold
    store = ctx.workdir.export / REPORT / STUDY_FITS
    r0, r1, c0, c1 = data.window
    log.info("export: crop study on a %dx%d crop (%d training, %d held-out frames): a fit per "
             "training-set size and setting, one log line each; finished fits are kept in %s, "
             "so an interrupted study resumes (export.study.enabled: false turns it off)",
             c1 - c0, r1 - r0, len(data.lights), len(data.held_lights), store)
    kept = KeptNumbers(store)
    with tqdm(desc="export: crop study", unit="fit", disable=not ctx.progress, leave=False) as bar:
        study = run_study(data, params.kernels, training_frames=cfg.training_frames,
                          settings=[s.model_dump() for s in cfg.settings], seed=cfg.seed,
                          smooth_params=params.smooth, kept=kept, progress=bar)
    study["models"] = model_comparison(data, [params.kernels, params.smooth],
                                       groups=day_groups(ctx, pairs), kept=kept)
    kept.forget_others()
    return study


def _report(ctx: RunContext, exports: dict) -> ItemResult:
    ctx.verify_field()  # the report reads the store: refused when it changed since the fit
    facts = _catalog_facts(ctx)
    latest = ctx.catalog.latest_field()
    field, _ = load_field(latest.path)
    out_dir = ctx.workdir.export / REPORT
    pairs = _usable_pairs(ctx, latest.pair_keys, "training",
                          "the pictures of single pixels and the study")
    error = np.nan_to_num(FieldStore.open(latest.path).assemble_error(), nan=0.0)
    kernels = isinstance(field, KernelField)
    pixels = _kernel_pixels(field, error) if kernels else _transport_pixels(field, error)
    views = (_views(ctx, pairs, pixels, _study_window(ctx, (field.height, field.width)))
             if pairs else None)
    if kernels:
        figures = _kernel_figures(ctx, field, pixels, views, out_dir)
    else:
        figures = _transport_figures(field, latest.path, pixels, views, out_dir)
    study_start = time.perf_counter()
    study = (_study(ctx, latest, pairs, views)
             if ctx.config.export.study.enabled and views is not None else None)
    study_s = time.perf_counter() - study_start
    times = {c.key: c.timestamp_utc for c in ctx.catalog.captures("sky")}
    held_frames = latest.values.get("held_out_frames", [])
    held_out = [{"name": _capture_time(times.get(r["sky"])), "label": r["group"],
                 "relative_rms": r["relative_rms"], "psnr_db": None, "mse": r["mse"],
                 "peak": r["peak"]} for r in held_frames]
    if isinstance(field, SmoothField) and views is not None and held_frames:
        _add_confidence(ctx, field, FieldStore.open(latest.path).read_shared(), latest.pair_keys,
                        views.pairs, views.lights, held_frames, held_out, out_dir)
    for name, rec in sorted(exports.items()):
        record = json.loads(Path(rec.output_path).read_text())
        figures[f"{name}: contact sheet"] = record["contact"]
    fitted, masked = latest.values.get("fitted_pixels"), latest.values.get("masked_pixels")
    note = (f"Image relative RMS over the {fitted} pixels the fit covers; the {masked} pixels "
            "the fit mask leaves out (never lit, constant, clipped in a training frame, or painted "
            "out) are predicted black and not counted. Groups by the share of the sky's light in "
            "the sun." if fitted is not None else "")
    timings = _stage_timings(ctx)
    if study:
        timings["export: crop study and models (this report)"] = round(study_s, 3)
    path = build_report(out_dir, title=f"relume report: {ctx.config.site.name}",
                        held_out=held_out or None, held_out_note=note,
                        models=study and study.get("models"), study_note=_study_note(study),
                        training_curve=study and study["training_curve"],
                        speed_error=study and study["speed_error"],
                        kernel_stats=kernel_statistics(field) if isinstance(field, KernelField)
                        else None,
                        stage_timings=timings or None, classification=facts["classification"],
                        pairing=facts["pairing"], clock_offset=facts["clock_offset"],
                        figures=figures, operator=ctx.params.video.operator,
                        demo_truth=_demo_truth(ctx),
                        meta={"site": ctx.config.site.name, "run_id": ctx.run_id,
                              "field": facts["field"], "study": study and study["facts"]})
    values = {"held_out_frames": len(held_out)}
    if study:
        values["study_seconds"] = study["facts"]["seconds"]
    return ItemResult(output_path=path, values=values)


def _add_confidence(ctx: RunContext, field: SmoothField, basis, fit_pairs, pairs, lights: np.ndarray,
                    held_frames: list[dict], held_out: list[dict], out_dir: Path) -> None:
    """Put a confidence map (:func:`stages.smooth.coverage.light_confidence`) and its numbers
    beside every held-out frame of the report whose filled sky map is there.

    ``lights``: the maps of the training ``pairs`` the report read (:func:`_views`: a subset
    of the fit's ``fit_pairs``, whose frame weights the basis holds; coverage is relative
    to the median direction, so evenly spaced pairs estimate it).
    """
    order = {tuple(p): i for i, p in enumerate(fit_pairs)}
    weights = np.asarray(basis.frame_weights)[[order[tuple(p)] for p in pairs]]
    coverage = direction_coverage(cell_integrals(lights, field.grid), weights, field.grid)
    fitted = field.scale.reshape(field.height, field.width) > 0
    held = [(r["sky"], r["city"]) for r in held_frames]
    usable = set(_usable_pairs(ctx, held, "held-out", "the confidence maps"))
    for i, (pair, row) in enumerate(zip(held, held_out)):
        if pair not in usable:
            continue
        conf = light_confidence(field, coverage, sky_radiance(ctx, [pair]))[0]
        row["confidence"] = frame_confidence(conf, fitted)
        row["confidence_sheet"] = str(write_confidence_sheet(
            out_dir / f"confidence_{i:02d}.png", conf, mask=fitted,
            title=f"confidence, held out {row['name']}"))


def _demo_truth(ctx: RunContext) -> list[dict] | None:
    """Demo configs only: every bars and rotation sequence's relit frames against the demo
    city's exact transport under the same lights (at the scene's own map size), over the
    fitted pixels, in all and per transport kind; None for a real site."""
    if ctx.config.demo is None:
        return None
    scene = demo_scene(read_demo_truth(ctx.config.paths.inbox))
    if scene is None:
        log.info("export: the demo inbox's truth.json has no scene (an older demo); the report "
                 "goes without the relit frames against the exact transport")
        return None
    renders = upstream(ctx, "render")
    fitted = _fit_mask_of_latest(ctx, (scene.height, scene.width))
    rows = []
    for seq in ctx.config.render.sequences:
        if isinstance(seq, HeldoutSequence) or seq.name not in renders:
            continue
        path = renders[seq.name].output_path
        rendered = read_rendered_sequence(path)
        relit = read_rendered_frames(path, rendered, range(len(rendered.frames)))  # the demo: tiny
        truth = scene.render(sequence_lights(ctx, seq, scene.map_height, []))
        kinds = {name: spread(relative_rms(truth, relit, fitted & (scene.kind == k)))["median"]
                 for k, name in enumerate(KIND_NAMES) if (fitted & (scene.kind == k)).any()}
        rows.append({"sequence": seq.name, "kind": seq.kind,
                     "relative_rms": spread(relative_rms(truth, relit, fitted)), "by_kind": kinds})
    return rows


def _stage_timings(ctx: RunContext) -> dict[str, float]:
    """Processing seconds of the items that made each stage's current outputs; the export's
    without its report item (the one being made, whose crop study the caller adds)."""
    timings = {}
    for stage in STAGE_NAMES:
        seconds = [r.values.get("seconds", 0.0) for key, r in upstream(ctx, stage).items()
                   if not (stage == STAGE and key == REPORT)]
        if seconds:
            timings[stage] = round(sum(seconds), 3)
    return timings


def _distinct_pixels(scores: list[np.ndarray], mask: np.ndarray) -> list[tuple[int, int]]:
    """One pixel per score map: its highest-scoring fitted pixel not already chosen."""
    chosen: list[tuple[int, int]] = []
    for score in scores:
        order = np.argsort(np.where(mask, score, -np.inf), axis=None, kind="stable")[::-1]
        for i in order:
            rc = tuple(int(v) for v in np.unravel_index(i, mask.shape))
            if mask[rc] and rc not in chosen:
                chosen.append(rc)
                break
    return chosen


def _kernel_pixels(field: KernelField, error: np.ndarray) -> list[tuple[int, int]]:
    """The pixel with the most kernels (ties: the larger error), the one with the largest fit
    error and a typical one (median error)."""
    counts = field.kernels_per_pixel()
    median = np.median(error[counts > 0]) if (counts > 0).any() else 0.0
    return _distinct_pixels([counts + error / (1.0 + error.max()), error, -np.abs(error - median)],
                            counts > 0)


def _kernel_figures(ctx: RunContext, field, pixels: list[tuple[int, int]], views: _Views | None,
                    out_dir: Path) -> dict[str, str]:
    """Kernel pictures (Figure 8) of ``pixels`` (:func:`_kernel_pixels`); the kernel-count map.

    ``views``: the training pairs (:func:`_views`); None when none is left, and only the
    kernel-count map is drawn, without the city behind it.
    """
    if views is None:
        count_map = write_kernel_count_map(out_dir / "kernels_per_pixel.png", field)
        return {"kernels per pixel": str(count_map)}
    pictures = write_kernel_pictures(out_dir / "kernel_pictures.png", views.lights, views.values,
                                     pixels, ctx.params.kernels, city=views.city)
    count_map = write_kernel_count_map(out_dir / "kernels_per_pixel.png", field, views.city)
    return {"kernel layouts after 1..24 subdivisions (Figure 8) of the pixel with the most "
            "kernels, the one with the largest fit error and a typical one": str(pictures),
            "kernels per pixel": str(count_map)}


def _transport_pixels(field, error: np.ndarray) -> list[tuple[int, int]]:
    """The smooth field's most concentrated (specular), least concentrated (diffuse) and
    worst-fitted pixel."""
    concentration = transport_concentration(field)
    fitted = field.scale.reshape(field.height, field.width) > 0
    return _distinct_pixels([concentration, -concentration, error], fitted)


def _transport_figures(field, store_path: str, pixels: list[tuple[int, int]],
                       views: _Views | None, out_dir: Path) -> dict[str, str]:
    """The smooth model's pictures: the transport of ``pixels`` (:func:`_transport_pixels`) as
    lat-long maps, and the light energy each basis component holds.

    ``views``: the training pairs (:func:`_views`, the city drawn behind); None when none is
    left, and only the component energy is drawn.
    """
    store = FieldStore.open(store_path)
    energy = write_component_energy(out_dir / "component_energy.png",
                                    store.read_shared().component_energy)
    energy_caption = "light energy held by the basis components (in place of Table 1)"
    if views is None:
        return {energy_caption: str(energy)}
    labels = ["specular", "diffuse", "worst fit"]
    maps = [transport_map(field, r * field.width + c) for r, c in pixels]
    pictures = write_transport_pictures(out_dir / "transport_pictures.png", views.city, pixels,
                                        maps, labels[:len(pixels)])
    return {"transport over the sky of three city pixels (smooth model): the most concentrated "
            "(specular), the least (diffuse) and the one with the largest fit error": str(pictures),
            energy_caption: str(energy)}


def _study_note(study: dict | None) -> str:
    """Which crop and frames the studies ran on."""
    if not study:
        return ""
    f = study["facts"]
    r0, r1, c0, c1 = f["crop"]
    return (f"Studies on a {c1 - c0}x{r1 - r0} pixel crop of the city image (rows {r0}-{r1}, "
            f"columns {c0}-{c1}; {f['pixels_fitted']} fitted pixels), {f['training_frames']} "
            f"training and {f['held_out_frames']} held-out frames; errors over the fitted pixels.")


def _capture_time(posix: float | None) -> str:
    """A capture's time (camera clock) for titles: ``2024-06-01 14:20 UTC``."""
    if posix is None:
        return "unknown time"
    return datetime.fromtimestamp(posix, timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
