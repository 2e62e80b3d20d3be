"""``relume bench capture``: the capture stages side by side, in one run.

1. HDR merge error and time, ours vs colour-hdri vs OpenCV (:mod:`pipeline.bench.hdr`).
2. Chrome-sphere unwrap error and time, ours vs the exact inverse and skylibs on
   perspective captures (:mod:`pipeline.bench.unwrap`, when installed).
3. Site probe calibration (:func:`stages.unwrap_detect.calibrate_sphere`) on synthetic
   probe sites (:func:`stages.synthetic.probe.probe_site_frames`: the sky visible all
   around a chrome sphere of reflectance 0.8): a rooftop probe filling 90% of a 256 px
   frame (200 frames; 40 with ``--quick``) and hard sites (overcast, rim glints,
   buildings, a small off-centre sphere): centre and radius error, confidence, time,
   and how many circles more than 0.5 px off passed the confidence bar.
4. On a synthetic site written by :func:`pipeline.demo_site.write_demo_site` and read
   back from its files (brackets merged, sphere unwrapped with the known geometry,
   holes filled): classification against the truth (confusion matrix, accuracy; too_dark
   relative to the site's lit median energy) and the recovered clock offset against the
   truth, with the pairing it gives.
5. Raw probe photographs of the path-traced validation scene's skies, a perfect mirror
   and a chrome of reflectance 0.6 (:mod:`pipeline.bench.probe_path`): circle error,
   unwrap error against the true maps, classification against the truth labels and the
   capture path's relit error beside the same model fitted on the true maps
   (``--probe-size``, ``--probe-supersample``, ``--probe-reflectances``; ``--only-probe``
   runs this section alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline import captures
from pipeline.bench import description
from pipeline.bench import hdr as bench_hdr
from pipeline.demo_site import write_demo_site
from stages.classify import LABELS, ClassifyThresholds, classify_sky, site_reference_energy, sky_measures
from stages.fill import detect_camera_reflection, fill_latlong
from stages.pair import estimate_clock_offset, pair_by_time
from stages.solar import sun_vectors
from stages.synthetic.probe import probe_site_frames, rooftop_geometry
from stages.unwrap import apply_unwrap_map, make_unwrap_map
from stages.unwrap_detect import DetectParams, calibrate_sphere
from stages.unwrap_geometry import ProbeGeometry

LATLONG_HEIGHT = 32
PAIR_TOLERANCE_S = 30.0
MAX_LISTED = 6  # misclassified frames printed
CIRCLE_TOL_PX = 0.5  # issue 11: a circle further off than this must not pass the confidence bar


def synthetic_sequence(root: Path, *, quick: bool, seed: int = 2004) -> dict:
    """Write a demo site under ``root``, run merge/unwrap/fill/classify/pair on its files.

    Returns
    -------
    dict with ``confusion`` ({truth: {predicted: count}}), ``accuracy``, ``n_sky``,
    ``misclassified`` (one line per wrong frame, with the classifier's reason),
    ``offset_truth_s``, ``offset`` (OffsetEstimate), ``pairs_correct``, ``pairs``,
    ``unpaired_sky``, ``unpaired_city`` and ``seconds`` per step.
    """
    t0 = time.perf_counter()
    if quick:  # half a day of daylight every 10 minutes, with a clear spell
        site = dict(days=0.5, interval_s=600.0, start_utc="2026-06-20T03:00:00+00:00", sky_size=96,
                    clear_spans_h=((3.0, 6.0),))
    else:
        site = dict(days=2.0, interval_s=600.0, sky_size=128, clear_spans_h=((28.0, 34.0),))
    truth = write_demo_site(root, seed=seed, **site)
    seconds = {"write_site": time.perf_counter() - t0}
    fields = {f.name for f in dataclasses.fields(ProbeGeometry)}
    geometry = ProbeGeometry(**{k: v for k, v in truth.probe.items() if k in fields})
    size = truth.probe["size"]
    umap = make_unwrap_map(geometry, (size, size), LATLONG_HEIGHT)
    thresholds = ClassifyThresholds()

    t0 = time.perf_counter()
    sky_t, sky_signal, wrong, measured = [], [], [], []
    confusion = {a: {b: 0 for b in LABELS} for a in LABELS}
    for frame in truth.frames:
        if frame.sky_file is None:
            continue
        path = root / frame.sky_file
        cap = captures.read_capture(path)
        when, _ = captures.capture_time(path, timezone=truth.sky_timezone)
        latlong, valid = apply_unwrap_map(np.nan_to_num(cap.radiance), umap)
        sat, _ = apply_unwrap_map(np.repeat(cap.saturated[..., None], 3, axis=2).astype(np.float32), umap)
        camera = detect_camera_reflection(latlong, valid, -geometry.basis()[2])
        filled = fill_latlong(latlong, valid, camera_mask=camera)
        # the apparent sun, as the classify stage predicts it (pipeline.runners.classify)
        sun = sun_vectors(np.array([when.timestamp()]), truth.latitude_deg, truth.longitude_deg,
                          truth.north_heading_deg)[0]
        m = sky_measures(filled.latlong, saturated=sat[..., 0] > 0, sun_direction=sun, params=thresholds)
        measured.append((frame, m))
        sky_t.append(when.timestamp())
        sky_signal.append(m["total_energy"])
    reference = site_reference_energy(sky_signal, thresholds.lit_fraction)
    for frame, m in measured:
        label, reason = classify_sky(m, thresholds, reference_energy=reference)
        confusion[frame.label][label] += 1
        if label != frame.label:
            wrong.append(f"{frame.true_time_utc} truth {frame.label} (cover {frame.cover:.2f}, sun "
                         f"{frame.sun_elevation_deg:.1f} deg) -> {label}: {reason}")
    seconds["sky_stages"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    city_t, city_signal = [], []
    for frame in truth.frames:
        if frame.city_file is None:
            continue
        path = root / frame.city_file
        city_signal.append(float(np.mean(captures.read_capture(path).radiance)))
        city_t.append(captures.capture_time(path, timezone=truth.city_timezone)[0].timestamp())
    offset = estimate_clock_offset(np.asarray(sky_t), np.asarray(sky_signal), np.asarray(city_t),
                                   np.asarray(city_signal), search_s=(-600.0, 600.0))
    pairing = pair_by_time(np.asarray(sky_t), np.asarray(city_t), offset.offset_s, PAIR_TOLERANCE_S)
    seconds["city_and_pairing"] = time.perf_counter() - t0

    sky_frames = [f.index for f in truth.frames if f.sky_file is not None]
    city_frames = [f.index for f in truth.frames if f.city_file is not None]
    correct = sum(sky_frames[i] == city_frames[j] for i, j in pairing.pairs)
    n = sum(sum(row.values()) for row in confusion.values())
    return {"confusion": confusion, "accuracy": sum(confusion[a][a] for a in LABELS) / max(n, 1),
            "n_sky": n, "misclassified": wrong, "offset_truth_s": truth.offset_s, "offset": offset,
            "pairs": len(pairing.pairs), "pairs_correct": int(correct),
            "possible_pairs": len(set(sky_frames) & set(city_frames)),
            "unpaired_sky": int(pairing.unpaired_sky.size), "unpaired_city": int(pairing.unpaired_city.size),
            "seconds": seconds}


def detection_sites(quick: bool, seed: int = 11) -> list[dict]:
    """Calibrate synthetic probe sites; one row per site (errors in px, confidence, seconds)."""
    small = ProbeGeometry(60.3, 92.6, 33.4, fov_deg=16.0, heading_deg=20.0, tilt_deg=-3.0)
    n_hard = 8 if quick else 16
    sites = [("rooftop 90% fill", rooftop_geometry(256), 256, "mixed", 40 if quick else 200, 0.8, 0.01)]
    sites += [(f"{kind} (160 px)", rooftop_geometry(160), 160, kind, n_hard, 0.9 if kind == "overcast" else 0.8,
               0.02 if kind == "overcast" else 0.01) for kind in ("overcast", "glint", "buildings")]
    sites.append(("small off-centre, buildings", small, 160, "buildings", n_hard, 0.8, 0.01))
    rows = []
    for k, (name, geometry, size, kind, n, reflectance, noise) in enumerate(sites):
        t0 = time.perf_counter()
        frames = probe_site_frames(geometry, size, n, kind=kind, seed=seed + k, supersample=2,
                                   reflectance=reflectance, noise=noise)
        rendered = time.perf_counter() - t0
        t0 = time.perf_counter()
        cal = calibrate_sphere(frames)
        seconds = time.perf_counter() - t0
        err = (cal.centre_x - geometry.centre_x, cal.centre_y - geometry.centre_y, cal.radius - geometry.radius)
        rows.append({"site": name, "frames": n, "size": size, "err": err, "confidence": cal.confidence,
                     "reason": cal.reason, "seconds": seconds, "render_s": rendered,
                     "wrong": max(map(abs, err)) > CIRCLE_TOL_PX and cal.confidence >= DetectParams().min_confidence})
    return rows


def format_detection(rows: list[dict]) -> str:
    lines = [f"{'site':<30}{'frames':>7}{'dx':>8}{'dy':>8}{'dr':>8}{'conf':>6}{'cal_s':>7}  limited by"]
    for r in rows:
        dx, dy, dr = r["err"]
        lines.append(f"{r['site']:<30}{r['frames']:>7}{dx:>+8.3f}{dy:>+8.3f}{dr:>+8.3f}{r['confidence']:>6.2f}"
                     f"{r['seconds']:>7.2f}  {r['reason']}")
    worst = max(max(map(abs, r["err"])) for r in rows)
    lines.append(f"largest error {worst:.3f} px; circles off by > {CIRCLE_TOL_PX} px passing the "
                 f"confidence bar ({DetectParams().min_confidence}): {sum(r['wrong'] for r in rows)}")
    return "\n".join(lines)


def _unwrap_medians(quick: bool) -> list[dict] | None:
    try:
        module = importlib.import_module("pipeline.bench.unwrap")
    except ModuleNotFoundError:
        return None
    return [r for r in module.run(quick) if r["scene"].startswith("MEDIAN") or r["scene"] == "map build"]


def format_sequence(result: dict) -> str:
    """Confusion matrix, accuracy, offset and pairing lines."""
    lines = ["truth \\ predicted " + "".join(f"{b:>10}" for b in LABELS)]
    for a in LABELS:
        lines.append(f"{a:<18}" + "".join(f"{result['confusion'][a][b]:>10d}" for b in LABELS))
    off = result["offset"]
    lines += [f"accuracy {result['accuracy']:.3f} over {result['n_sky']} sky frames"]
    lines += ["  " + w for w in result["misclassified"][:MAX_LISTED]]
    lines += [
              f"clock offset (city - sky): truth {result['offset_truth_s']:+.2f} s, recovered "
              f"{off.offset_s:+.2f} +- {off.uncertainty_s:.2f} s ({off.method}; correlation peak "
              f"{off.peak_offset_s:+.1f} s, r={off.peak_correlation:.3f}, next best r={off.second_correlation:.3f}); "
              f"error {off.offset_s - result['offset_truth_s']:+.2f} s",
              f"pairing (tolerance {PAIR_TOLERANCE_S:g} s): {result['pairs']} pairs, "
              f"{result['pairs_correct']} correct of {result['possible_pairs']} possible; unpaired "
              f"{result['unpaired_sky']} sky, {result['unpaired_city']} city",
              "seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in result["seconds"].items())]
    return "\n".join(lines)


def _probe_section(args: argparse.Namespace) -> None:
    from pipeline.bench import probe_path
    from pipeline.probe_scene import ProbeRig
    from pipeline.validation_scene import load_validation_scene

    print("\n== Raw probe photographs of the validation scene: the whole capture path "
          "(pipeline.bench.probe_path) ==")
    rigs = [ProbeRig(size=args.probe_size, supersample=args.probe_supersample, reflectance=r)
            for r in args.probe_reflectances]
    print(probe_path.format_rows(probe_path.run(load_validation_scene(), rigs,
                                                unwrap_supersample=args.probe_unwrap_supersample)))


def _handler(args: argparse.Namespace) -> int:
    if args.only_probe:
        _probe_section(args)
        return 0
    print("== HDR merge (median over images, bit depths and responses) ==")
    rows = bench_hdr.run(args.quick)
    print(bench_hdr.format_rows([r for r in rows if r["image"] == "MEDIAN"]))
    print("\n== Chrome sphere unwrap, perspective probes (pipeline.bench.unwrap) ==")
    unwrap = _unwrap_medians(args.quick)
    if unwrap is None:
        print("pipeline.bench.unwrap is not installed: no unwrap numbers")
    else:
        print(f"{'scene':<22}{'method':<15}{'rel_rms':>9}{'sun_err_deg':>13}{'energy_err':>12}{'time_ms':>10}")
        for r in unwrap:
            print(f"{r['scene']:<22}{r['method']:<15}{r['rel_rms']:>9.4f}{r['sun_err_deg']:>13.3f}"
                  f"{r['energy_err']:>+12.4f}{r['time_ms']:>10.2f}")
    print("\n== Site probe calibration: synthetic probe sites (stages.unwrap_detect) ==")
    print(format_detection(detection_sites(args.quick)))
    print("\n== Synthetic site: classification and clock offset ==")
    with tempfile.TemporaryDirectory(prefix="relume-bench-") as tmp:
        print(format_sequence(synthetic_sequence(Path(tmp), quick=args.quick)))
    _probe_section(args)
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def register(subparsers) -> None:
    """Add ``relume bench capture [--quick]``."""
    parser = subparsers.add_parser(
        "capture", help="capture stages: HDR merge, unwrap, classification, clock offset",
        description=description(__doc__))
    parser.add_argument("--quick", action="store_true", help="smaller inputs, fewer repetitions")
    parser.add_argument("--probe-size", type=_positive_int, default=256,
                        help="side of the validation scene's probe photographs, pixels (default 256)")
    parser.add_argument("--probe-supersample", type=_positive_int, default=2,
                        help="rays per probe pixel along each axis (default 2)")
    parser.add_argument("--probe-reflectances", type=float, nargs="+", default=[1.0, 0.6],
                        help="mirror reflectances of the probe rigs (default 1.0 0.6)")
    parser.add_argument("--probe-unwrap-supersample", type=_positive_int, default=4,
                        help="the unwrap's sub-samples per map pixel along each axis (default 4, the "
                             "config's probe.supersample default)")
    parser.add_argument("--only-probe", action="store_true",
                        help="run only the validation scene's probe section")
    parser.set_defaults(func=_handler)
