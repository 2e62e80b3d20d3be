"""The validation report: one self-contained HTML page plus the numbers as JSON (paper §7).

:func:`build_report` takes every number from its caller as plain dicts and arrays (it
never runs a fit) and writes ``report.html`` (plots and pictures embedded as base64
PNG) and ``report.json`` (the same numbers, machine-readable) atomically.

Sections, in order (:data:`SECTIONS`): checks (:func:`implausible_errors`: groups,
models and relit sequences whose error no working fit produces, training curves that rise,
each with its likely cause; also logged as warnings); held-out frames (relative RMS and PSNR
per frame, summaries per label such as sun / overcast, each group's PSNR from its pooled
squared error, comparison sheets of the worst frames); both models side by side; the demo's
relit sequences against its exact transport (demo only); error against the number of training frames with and without spatial
correction (the paper's Figure 7); speed against error; kernel statistics (Table 1);
stage timings; classification and pairing summaries; the estimated clock offset;
extra figures (kernel pictures, relit frames).
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from pipeline.atomic import atomic_write_text, prepare_destination
from pipeline.errors import ImageFileError
from pipeline.figures import comparison_figure, figure_to_rgb, png_bytes
from pipeline.imageio import read_image
from pipeline.jsonable import jsonable
from stages.errors import InputError
from stages.metrics import frame_metrics, pooled_psnr_db, psnr_db
from stages.tonemap import tonemap

log = logging.getLogger(__name__)

REPORT_FORMAT = "relume-report/1"
#: Section keys and their headings, in page order.
SECTIONS = {
    "checks": "Checks: implausible errors",
    "held_out": "Held-out frames",
    "models": "Models side by side: the paper kernels and the shared smooth transport",
    "demo_truth": "Relit sequences against the exact transport (demo only)",
    "training_curve": "Error against number of training frames (Figure 7)",
    "speed_error": "Speed against error",
    "kernel_stats": "Kernel statistics (Table 1)",
    "stage_timings": "Stage timings",
    "classification": "Sky classification",
    "pairing": "Sky / city pairing",
    "clock_offset": "Clock offset",
    "figures": "Figures",
}
#: Sections computed from the others (never given to :func:`build_report`).
DERIVED_SECTIONS = ("checks",)
#: A held-out median relative RMS above this is flagged: a prediction that far off is not a
#: fit's honest error but a sign of light the training never had or of mismatched data.
IMPLAUSIBLE_RMS = 0.5
#: A training curve whose error at its largest training set exceeds the one at its smallest
#: by more than this factor is flagged as rising.
RISING_FACTOR = 1.1
#: The likely cause shown beside a flag, by held-out group (sun share) or model.
LIKELY_CAUSES = {
    "sun": "frames lit mostly by the sun: its glints in glossy, mirror and refracting surfaces "
           "are seen by few training frames (or the sun was clipped, or hidden in the probe's "
           "blind spot, in those skies)",
    "group": "light of a direction or balance the training skies never had (too few or too "
             "similar training days), or sky maps that do not match their city frames (pairing, "
             "clock offset, a hidden or clipped sun)",
    "model": "the model cannot represent this transport from these training skies (compare the "
             "other model on the same frames)",
    "extrapolation": "relit under light unlike any training sky (a real HDR map turned in "
                     "azimuth, a sliding bar): the model extrapolates to directions and balances "
                     "of light the site's skies never had; the demo's labelled hard part",
    "rising": "more training frames made the held-out error worse: the added frames disagree with "
              "the held-out ones (mis-paired frames, skies lacking light the city saw) or the "
              "model over-fits a growing set of similar skies",
}


# --------------------------------------------------------------------------- numbers

def _summary(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"count": 0}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"count": int(v.size), "mean": float(v.mean()), "median": float(med),
            "q1": float(q1), "q3": float(q3), "min": float(v.min()), "max": float(v.max())}


def held_out_numbers(frames: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per-frame errors and their summaries.

    Parameters
    ----------
    frames : sequence of dicts, each with ``name`` and either ``actual`` and
        ``predicted`` (H, W, 3) arrays (optionally ``mask`` (H, W) bool), from which
        :func:`stages.metrics.frame_metrics` computes the errors, or the numbers
        ``relative_rms`` and ``psnr_db`` themselves (None = not finite, as report.json
        stores an infinite PSNR); with ``mse`` and ``peak`` beside them, the frame's PSNR is
        computed from those (:func:`stages.metrics.psnr_db`) and the groups' pooled PSNR
        from their sum. Optional ``label`` (e.g. "sun", "overcast") groups the summaries;
        optional ``confidence`` (``{"median", "low_share"}`` of the frame's confidence map,
        :func:`stages.smooth.coverage.frame_confidence`) and ``confidence_sheet`` (the path
        of its picture) are kept in the frame's row.

    Returns
    -------
    dict: ``frames`` (list of ``{name, label, relative_rms, psnr_db}``) and ``summary``
    (``{"all": {...}, <label>: {...}}``, each ``{"relative_rms": stats, "psnr_db": stats}``
    with count/mean/median/min/max).
    """
    rows = []
    for i, f in enumerate(frames):
        if "name" not in f:
            raise InputError(f"held_out[{i}]: missing 'name'")
        if "actual" in f and "predicted" in f:
            m = frame_metrics(f["actual"], f["predicted"], mask=f.get("mask"))
            m["mse"] = m["rmse"] ** 2
        elif "relative_rms" in f and "psnr_db" in f:
            m = {k: None if f[k] is None else float(f[k]) for k in ("relative_rms", "psnr_db")}
        else:
            raise InputError(f"held_out[{i}] ({f['name']}): expected 'actual' and 'predicted' arrays "
                             "or 'relative_rms' and 'psnr_db' numbers")
        if "mse" in f and "peak" in f:  # the frame's PSNR from them, as its comparison sheet has it
            m.update(mse=float(f["mse"]), peak=float(f["peak"]))
            m["psnr_db"] = _finite_or_none(psnr_db(m["mse"], m["peak"]))
        rows.append({"name": str(f["name"]), "label": f.get("label"),
                     "relative_rms": m["relative_rms"], "psnr_db": m["psnr_db"],
                     **({"mse": m["mse"], "peak": m["peak"]} if "mse" in m else {}),
                     **({"confidence": _confidence(i, f)} if "confidence" in f else {}),
                     **({"confidence_sheet": str(Path(f["confidence_sheet"]).resolve())}
                        if "confidence_sheet" in f else {})})
    groups: dict[str, list[dict]] = {"all": rows}
    for r in rows:
        if r["label"] is not None:
            groups.setdefault(str(r["label"]), []).append(r)
    summary = {}
    for g, rs in groups.items():
        summary[g] = {"relative_rms": _summary([r["relative_rms"] for r in rs]),
                      "psnr_db": _summary([r["psnr_db"] for r in rs])}
        if all("mse" in r for r in rs):  # the group's PSNR from its pooled squared error
            summary[g]["pooled_psnr_db"] = pooled_psnr_db([r["mse"] for r in rs],
                                                          [r["peak"] for r in rs])
    return {"frames": rows, "summary": summary}


def _confidence(i: int, frame: Mapping[str, Any]) -> dict[str, float | None]:
    """A frame's confidence numbers (:func:`stages.smooth.coverage.frame_confidence`), checked."""
    c = frame["confidence"]
    if not isinstance(c, Mapping) or set(c) != {"median", "low_share"}:
        raise InputError(f"held_out[{i}] ({frame['name']}): 'confidence' must be "
                         "{'median': ..., 'low_share': ...}")
    return {k: _finite_or_none(float(c[k])) for k in ("median", "low_share")}


def _finite_or_none(x: float) -> float | None:
    """``x``, or None where it is not finite (report.json is strict JSON)."""
    return float(x) if math.isfinite(x) else None


def _note(text: str) -> str:
    return f"<p>{html.escape(text)}</p>" if text else ""


def _quartiles(stats: Mapping[str, Any]) -> str | None:
    q1, q3 = stats.get("q1"), stats.get("q3")
    return None if q1 is None or q3 is None else f"{q1:.4g} - {q3:.4g}"


def _check_curve(curve: Mapping[str, Any]) -> dict[str, Any]:
    if "frames" not in curve:
        raise InputError("training_curve: expected a 'frames' list (numbers of training frames)")
    n = len(curve["frames"])
    for key, values in curve.items():
        if key != "frames" and len(values) != n:
            raise InputError(f"training_curve[{key!r}]: {len(values)} values for {n} frame counts")
    return dict(curve)


def _flag(what: str, value: float, limit: str, cause: str) -> dict[str, Any]:
    """A check's flag; ``cause`` is a key of :data:`LIKELY_CAUSES` or the text itself."""
    return {"what": what, "value": float(value), "limit": limit,
            "likely_cause": LIKELY_CAUSES.get(cause, cause)}


def _model_cause(name: str) -> str:
    """Why a transport model's held-out error is implausibly high: the model's own reason
    (:attr:`stages.transport.TransportModel.held_out_cause`) or the general one."""
    from stages.transport import models

    model = models().get(name)
    return (model.held_out_cause if model is not None and model.held_out_cause
            else LIKELY_CAUSES["model"])


def _too_high(what: str, stats: Mapping[str, Any], cause: str) -> list[dict[str, Any]]:
    median = stats.get("median")
    if median is None or not median > IMPLAUSIBLE_RMS:
        return []
    return [_flag(f"{what}: median relative RMS over {stats.get('count', '?')} frames",
                  median, f"> {IMPLAUSIBLE_RMS}", cause)]


def implausible_errors(numbers: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Flags of the report's numbers that no working fit produces, each with its likely cause.

    Flagged: a held-out group (:func:`held_out_numbers` summary), a model or one of its sun
    groups (:func:`pipeline.study.model_comparison` rows) whose median relative RMS exceeds
    :data:`IMPLAUSIBLE_RMS`, and a training-curve series that ends more than
    :data:`RISING_FACTOR` above where it starts.

    Parameters
    ----------
    numbers : the report's sections as :func:`build_report` stores them in report.json.

    Returns
    -------
    list of ``{"what", "value", "limit", "likely_cause"}``, in section order.
    """
    flags: list[dict[str, Any]] = []
    for group, stats in numbers.get("held_out", {}).get("summary", {}).items():
        flags += _too_high(f"held-out frames, group {group!r}", stats["relative_rms"],
                           "sun" if group == "sun" else "group")
    for row in numbers.get("models", []):
        model = str(row["model"])
        cause = _model_cause(model)
        flags += _too_high(f"model {model!r}", row["held_out"], cause)
        for group in ("sun", "mixed", "overcast"):
            flags += _too_high(f"model {model!r}, group {group!r}", row.get(group, {}),
                               "sun" if group == "sun" else cause)
    for row in numbers.get("demo_truth", []):
        flags += _too_high(f"relit sequence {row['sequence']!r} ({row['kind']}) against the "
                           "exact transport", row["relative_rms"], "extrapolation")
    curve = numbers.get("training_curve", {})
    for key, values in curve.items():
        if key == "frames" or key.endswith(("_q1", "_q3")):
            continue
        ends = [v for v in values if v is not None and math.isfinite(v)]
        if len(ends) >= 2 and ends[-1] > RISING_FACTOR * ends[0]:
            flags.append(_flag(f"training curve {key!r}: held-out median from {ends[0]:.3g} at "
                               f"{curve['frames'][0]} to {ends[-1]:.3g} at {curve['frames'][-1]} "
                               "training frames", ends[-1], f"> {RISING_FACTOR} x {ends[0]:.3g}",
                               "rising"))
    return flags


def _demo_truth_html(rows: Sequence[Mapping[str, Any]]) -> str:
    kinds = list(dict.fromkeys(k for r in rows for k in r.get("by_kind", {})))
    return _table([{"sequence": r["sequence"], "kind": r["kind"],
                    "frames": r["relative_rms"].get("count", 0),
                    "median rel. RMS": r["relative_rms"].get("median"),
                    "quartiles": _quartiles(r["relative_rms"]),
                    **{f"{k} (median)": r.get("by_kind", {}).get(k) for k in kinds}}
                   for r in rows]) + (
        "<p>The demo knows its city's light transport exactly, so its relit sequences are scored "
        "too: image relative RMS over the fitted pixels against the exact city under the same "
        "lights, in all and per kind of transport. A real HDR map or a bar is light no training "
        "sky resembled: these rows measure how far the model extrapolates (the demo's hard "
        "part); the held-out skies above are what the method is for.</p>")


def _checks_html(flags: Sequence[Mapping[str, Any]]) -> str:
    if not flags:
        return (f"<p>No held-out error above {IMPLAUSIBLE_RMS} relative RMS (median of a group or "
                "model) and no training curve rising with more frames.</p>")
    return (f"<p><strong>{len(flags)} implausible number(s)</strong>: a fit that works does not "
            "produce them; each with its likely cause.</p>"
            + _table([{"what": f["what"], "value": f["value"], "limit": f["limit"],
                       "likely cause": f["likely_cause"]} for f in flags]))


# --------------------------------------------------------------------------- plots

def _figure_png(fig: Figure) -> bytes:
    return png_bytes(figure_to_rgb(fig))


def _plot_training_curve(curve: Mapping[str, Any]) -> bytes:
    fig = Figure(figsize=(5.5, 3.6), dpi=100, layout="constrained")
    ax = fig.subplots()
    for key, values in curve.items():
        if key == "frames" or key.endswith(("_q1", "_q3")):
            continue
        y = [np.nan if v is None else v for v in values]
        line, = ax.plot(curve["frames"], y, marker="o", label=key.replace("_", " "))
        if f"{key}_q1" in curve and f"{key}_q3" in curve:  # quartiles over the held-out frames
            lo = [np.nan if v is None else v for v in curve[f"{key}_q1"]]
            hi = [np.nan if v is None else v for v in curve[f"{key}_q3"]]
            ax.fill_between(curve["frames"], lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("training frames")
    ax.set_ylabel("held-out relative RMS (median, quartiles)")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _figure_png(fig)


def _plot_speed_error(points: Sequence[Mapping[str, Any]]) -> bytes:
    fig = Figure(figsize=(5.5, 3.6), dpi=100, layout="constrained")
    ax = fig.subplots()
    for p in points:
        ax.scatter([p["fit_s"]], [p["relative_rms"]])
        ax.annotate(str(p.get("label", "")), (p["fit_s"], p["relative_rms"]), fontsize=7,
                    xytext=(4, 3), textcoords="offset points")
    ax.set_xlabel("fit time (s)")
    ax.set_ylabel("held-out relative RMS (median, quartiles)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    return _figure_png(fig)


def _plot_timings(timings: Mapping[str, float]) -> bytes:
    fig = Figure(figsize=(5.5, 0.4 * len(timings) + 1.0), dpi=100, layout="constrained")
    ax = fig.subplots()
    names = list(timings)
    ax.barh(names, [timings[n] for n in names])
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    return _figure_png(fig)


def _plot_held_out(rows: Sequence[Mapping[str, Any]]) -> bytes:
    fig = Figure(figsize=(max(5.5, 0.18 * len(rows) + 2), 3.4), dpi=100, layout="constrained")
    ax = fig.subplots()
    labels = sorted({str(r["label"]) for r in rows})
    for lab in labels:
        idx = [i for i, r in enumerate(rows) if str(r["label"]) == lab]
        ax.bar(idx, [rows[i]["relative_rms"] for i in idx], label=lab if lab != "None" else "frames")
    ax.set_xticks(range(len(rows)), [r["name"] for r in rows], rotation=90, fontsize=6)
    ax.set_ylabel("relative RMS error")
    ax.legend(fontsize=8)
    return _figure_png(fig)


def _figure_image_png(value: Any, caption: str, operator: str) -> bytes:
    if isinstance(value, (str, os.PathLike)):
        pixels, info = read_image(value)
        value = (tonemap(pixels, operator) if info.is_float
                 else np.round(np.clip(pixels, 0, 1) * 255).astype(np.uint8))
    arr = np.asarray(value)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[-1] != 3:
        raise InputError(f"figures[{caption!r}]: expected an (H, W, 3) uint8 image or a PNG path, "
                         f"got {arr.dtype} {arr.shape}")
    return png_bytes(arr)


# --------------------------------------------------------------------------- HTML

_CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.2em .6em;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}img{max-width:100%}
.none{color:#888;font-style:italic}figure{margin:1em 0}figcaption{font-size:.9em;color:#555}"""


def _img_tag(png: bytes, alt: str) -> str:
    return (f'<img alt="{html.escape(alt)}" src="data:image/png;base64,'
            f'{base64.b64encode(png).decode("ascii")}">')


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else f"{v:.4g}"
    if v is None:
        return "—"
    return html.escape(str(v))


def _table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    if not rows:
        return '<p class="none">no rows</p>'
    cols = list(columns or dict.fromkeys(k for r in rows for k in r))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _kv_table(d: Mapping[str, Any]) -> str:
    rows = []
    for k, v in d.items():
        rows.append({"": k, "value": json.dumps(jsonable(v)) if isinstance(v, (Mapping, list, tuple))
                     else v})
    return _table(rows, ["", "value"])


def _section(key: str, body: str) -> str:
    return f'<section id="{key}"><h2>{html.escape(SECTIONS[key])}</h2>{body}</section>'


def _atomic_write_text(dest: Path, text: str) -> Path:
    prepare_destination(dest)
    try:
        return atomic_write_text(dest, text)
    except OSError as exc:
        raise ImageFileError(f"{dest}: cannot write ({exc.strerror or exc})") from exc


def build_report(out_dir: str | os.PathLike, *, title: str = "relume validation report",
                 held_out: Sequence[Mapping[str, Any]] | Mapping[str, Any] | None = None,
                 training_curve: Mapping[str, Sequence[float]] | None = None,
                 speed_error: Sequence[Mapping[str, Any]] | None = None,
                 kernel_stats: Mapping[str, Any] | None = None,
                 stage_timings: Mapping[str, float] | None = None,
                 classification: Mapping[str, Any] | None = None,
                 pairing: Mapping[str, Any] | None = None,
                 clock_offset: Mapping[str, Any] | None = None,
                 figures: Mapping[str, Any] | None = None,
                 models: Sequence[Mapping[str, Any]] | None = None,
                 demo_truth: Sequence[Mapping[str, Any]] | None = None, held_out_note: str = "",
                 study_note: str = "",
                 comparisons: int = 3, operator: str = "filmic",
                 meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``report.html`` (self-contained) and ``report.json`` into ``out_dir``.

    Parameters
    ----------
    held_out : per held-out frame, see :func:`held_out_numbers` (or the ``held_out``
        section of a report.json, ``{"frames": [...]}``); the ``comparisons`` worst
        frames given with arrays get an actual | predicted | error sheet, and every frame
        given a ``confidence_sheet`` (a PNG path) shows it.
    training_curve : ``{"frames": [25, 50, ...], "with_correction": [...],
        "without_correction": [...]}`` held-out relative RMS per training-set size
        (any further series keys are plotted too; None = not measured).
    speed_error : list of ``{"label", "fit_s", "relative_rms", ...}`` (any extra keys,
        e.g. kernels, tolerance, strategy, bytes_per_pixel, appear in the table).
    kernel_stats : one :func:`stages.kernelviz.kernel_statistics` dict, or
        ``{scene: stats}`` for several rows.
    stage_timings : ``{stage: seconds}``.
    classification : e.g. ``{"ok": 97, "sun_only": 40, ...}`` (any JSON-able values).
    pairing : e.g. ``{"pairs": 120, "unpaired_sky": 3, "unpaired_city": 1, "tolerance_s": 30}``.
    clock_offset : e.g. ``{"offset_s": 12.5, "uncertainty_s": 0.4}``.
    figures : ``{caption: (H, W, 3) uint8 image or path of an image file}`` (kernel
        pictures, relit frames, contact sheets), embedded; HDR files are tone-mapped.
    models : rows of :func:`pipeline.study.model_comparison` (the models side by side).
    demo_truth : the demo only: per relit sequence ``{"sequence", "kind", "relative_rms":
        spread over its frames, "by_kind": {transport kind: median}}``, its frames against the
        demo city's exact transport under the same lights.
    held_out_note : a sentence above the held-out table (which pixels count, how many
        were masked).
    study_note : a sentence above the studies (models, Figure 7, speed against error):
        which crop, how many pixels and frames.
    comparisons : number of worst held-out frames that get a comparison sheet.
    operator : tone-mapping operator of the comparison sheets and HDR figures.
    meta : extra facts for the JSON's ``meta`` (config name, code version, ...).

    Returns
    -------
    Path of ``report.html``; ``report.json`` lies beside it.
    """
    out = Path(out_dir)
    numbers: dict[str, Any] = {}
    html_parts: dict[str, str] = {}

    if held_out is not None:
        if isinstance(held_out, Mapping):  # the "held_out" section of a report.json
            held_out = held_out.get("frames", [])
        ho = held_out_numbers(held_out)
        numbers["held_out"] = ho
        body = [_table([{"name": r["name"], "label": r["label"], "relative RMS": r["relative_rms"],
                         "PSNR (dB)": r["psnr_db"],
                         **({"confidence (median)": r["confidence"]["median"],
                             "share below 0.5": r["confidence"]["low_share"]}
                            if "confidence" in r else {})} for r in ho["frames"]]),
                "<h3>Summary</h3>",
                _table([{"group": g, "frames": s["relative_rms"].get("count", 0),
                         "median rel. RMS": s["relative_rms"].get("median"),
                         "quartiles": _quartiles(s["relative_rms"]),
                         "max rel. RMS": s["relative_rms"].get("max"),
                         "PSNR (dB, pooled MSE)": s.get("pooled_psnr_db")}
                        for g, s in ho["summary"].items()])]
        if held_out_note:
            body.insert(0, f"<p>{html.escape(held_out_note)}</p>")
        if ho["frames"]:
            body.append(_img_tag(_plot_held_out(ho["frames"]), "held-out errors"))
        with_arrays = [(i, f) for i, f in enumerate(held_out) if "actual" in f and "predicted" in f]
        with_arrays.sort(key=lambda t: -(ho["frames"][t[0]]["relative_rms"]))
        for i, f in with_arrays[:comparisons]:
            fig, _ = comparison_figure(f["actual"], f["predicted"], mask=f.get("mask"),
                                       operator=operator, title=str(f["name"]))
            body.append(f"<figure>{_img_tag(_figure_png(fig), str(f['name']))}"
                        f"<figcaption>{html.escape(str(f['name']))}</figcaption></figure>")
        maps = [f for f in held_out if "confidence_sheet" in f]
        if maps:
            body.append("<h3>Confidence</h3><p>Per fitted pixel, the share of the relit value that "
                        "comes from sky directions the training skies lit well (light from "
                        "directions they never lit, or from below the horizon, is the prior's "
                        "guess).</p>")
        for f in maps:
            caption = f"confidence, {f['name']}"
            body.append(f"<figure>{_img_tag(_figure_image_png(f['confidence_sheet'], caption, operator), caption)}"
                        f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        html_parts["held_out"] = "".join(body)

    if models is not None:
        numbers["models"] = [dict(r) for r in models]
        html_parts["models"] = _note(study_note) + _table([
            {"model": r["model"], "held-out median": r["held_out"].get("median"),
             "quartiles": _quartiles(r["held_out"]),
             **{f"{g} ({r[g].get('count', 0)})": r[g].get("median") for g in ("sun", "mixed", "overcast")},
             "fit s": r["fit_s"], "bytes/pixel": r["bytes_per_pixel"],
             "relight ms (1 frame)": r["relight_ms_single"],
             "relight ms/frame (batched)": r["relight_ms_batched"]} for r in models]) + (
            "<p>Image relative RMS over the fitted pixels of the study crop, median over the "
            "held-out frames [quartiles]; sun: at least half the frame's light from the sun, "
            "overcast: at most 5%. Relighting: median of repeated calls on this machine.</p>")

    if demo_truth is not None:
        numbers["demo_truth"] = [dict(r) for r in demo_truth]
        html_parts["demo_truth"] = _demo_truth_html(numbers["demo_truth"])

    if training_curve is not None:
        curve = _check_curve(training_curve)
        numbers["training_curve"] = curve
        keys = [k for k in curve if k != "frames"]
        rows = [{"training frames": n, **{k: curve[k][j] for k in keys}}
                for j, n in enumerate(curve["frames"])]
        html_parts["training_curve"] = _note(study_note) + _table(rows) + _img_tag(
            _plot_training_curve(curve), "error vs training frames")

    if speed_error is not None:
        for i, p in enumerate(speed_error):
            if "fit_s" not in p or "relative_rms" not in p:
                raise InputError(f"speed_error[{i}]: expected 'fit_s' and 'relative_rms'")
        numbers["speed_error"] = [dict(p) for p in speed_error]
        html_parts["speed_error"] = _note(study_note) + _table(speed_error) + (
            _img_tag(_plot_speed_error(speed_error), "speed vs error") if speed_error else "")

    if kernel_stats is not None:
        many = bool(kernel_stats) and all(isinstance(v, Mapping) for v in kernel_stats.values())
        table = kernel_stats if many else {"field": kernel_stats}
        numbers["kernel_stats"] = dict(kernel_stats)
        html_parts["kernel_stats"] = _table([{"scene": k, **v} for k, v in table.items()]) + (
            "<p>nonzero: share of kernels with a non-zero weight; energy_99 / energy_95: share of "
            "kernels needed per pixel to hold 99% / 95% of its energy (weight x area).</p>")

    if stage_timings is not None:
        numbers["stage_timings"] = {str(k): float(v) for k, v in stage_timings.items()}
        html_parts["stage_timings"] = _table([{"stage": k, "seconds": v} for k, v in
                                              numbers["stage_timings"].items()]) + (
            _img_tag(_plot_timings(numbers["stage_timings"]), "stage timings")
            if stage_timings else "")

    for key, value in (("classification", classification), ("pairing", pairing),
                       ("clock_offset", clock_offset)):
        if value is not None:
            numbers[key] = dict(value)
            html_parts[key] = _kv_table(value)

    if figures is not None:
        # the files' paths, so that relume report can embed the same pictures again
        numbers["figures"] = {k: str(Path(v).resolve()) if isinstance(v, (str, os.PathLike)) else None
                              for k, v in figures.items()}
        html_parts["figures"] = "".join(
            f"<figure>{_img_tag(_figure_image_png(v, k, operator), k)}<figcaption>{html.escape(k)}"
            f"</figcaption></figure>" for k, v in figures.items())

    numbers["checks"] = implausible_errors(numbers)
    for f in numbers["checks"]:
        log.warning("report: implausible %s = %.3g (%s); likely cause: %s", f["what"], f["value"],
                    f["limit"], f["likely_cause"])
    html_parts["checks"] = _checks_html(numbers["checks"])
    numbers = {k: numbers[k] for k in SECTIONS if k in numbers}  # page order
    created = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    doc = {"format": REPORT_FORMAT, "title": title, "created_utc": created,
           "meta": dict(meta or {}), "sections": numbers}
    json_text = json.dumps(jsonable(doc), indent=2, allow_nan=False)
    embedded = json_text.replace("</", "<\\/")  # keep the JSON from closing the script tag
    toc = "".join(f'<li><a href="#{k}">{html.escape(v)}</a></li>' for k, v in SECTIONS.items())
    sections = "".join(_section(k, html_parts.get(k, '<p class="none">not provided</p>'))
                       for k in SECTIONS)
    page = (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
            f"<p>created {created}</p><ul>{toc}</ul>{sections}"
            f"<section id=\"numbers\"><h2>Numbers (JSON)</h2>"
            f"<script type=\"application/json\" id=\"report-data\">{embedded}"
            f"</script><p>The same numbers are in report.json.</p></section></body></html>")
    _atomic_write_text(out / "report.json", json_text + "\n")
    return _atomic_write_text(out / "report.html", page)
