"""The whole capture path on raw probe photographs of the validation scene (issue 19, item 4).

For each probe rig (:class:`pipeline.probe_scene.ProbeRig`: a perfect mirror and a
chrome of reflectance 0.6 by default) the site's frames and the scene's test lights are
photographed (:func:`pipeline.probe_scene.probe_photos`), then taken through relume's
capture stages as a site would be:

1. detection: the rim (:func:`stages.unwrap_detect.calibrate_sphere`) and the sun's
   glints (:func:`stages.glints.calibrate_with_glints`), each circle's error against the
   rig's true circle, pixels;
2. unwrap with the detected circle and the camera's reflection found
   (:func:`stages.fill.detect_camera_reflection`): relative RMS against the true maps
   over the directions measured (the sun's 5-degree cone left out), median over the
   frames, beside the same with the true circle (the resampling floor);
3. fill (:func:`stages.fill.fill_latlong`) and classification (rim check, glint offset,
   shift persistence, :func:`stages.classify.classify_sky` against the site's lit
   median): confusion against the truth labels;
4. relit error: the smooth model fitted on the training frames the capture path keeps
   (labelled ``ok``), once on the true maps and once on the captured maps, each relit
   under the test lights (true maps for the first, the test lights' own probe
   photographs through the same path for the second), per test group
   (:func:`pipeline.bench.fit.group_errors`, the path-traced images as truth).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from pipeline.bench.fit import group_errors
from pipeline.probe_scene import ProbeRig, SiteFrames, probe_photos, scene_site, site_frames
from pipeline.validation_scene import TEST_GROUPS, ValidationScene
from stages.classify import (LABELS, ClassifyThresholds, classify_sky, shift_persistence,
                             site_reference_energy, sky_measures)
from stages.fill import detect_camera_reflection, fill_latlong
from stages.glints import calibrate_with_glints, glint_offset_px
from stages.latlong import directions
from stages.relight import relighter
from stages.smooth import SmoothParams, fit_smooth
from stages.solar import sun_vectors
from stages.unwrap import apply_unwrap_map, make_unwrap_map
from stages.unwrap_detect import DetectParams, calibrate_sphere, check_frame

#: The smooth model's lambda in both fits (the cross-validated choice on the scene's true maps).
LAMBDA = 0.1
SUN_CONE_DEG = 5.0  # the unwrap error leaves out this cone round the truth's brightest pixel


@dataclasses.dataclass(frozen=True)
class Captured:
    """Probe photographs taken through unwrap and fill with one circle.

    Attributes
    ----------
    latlong : (N, h, 2h, 3) float32, the filled maps.
    measured : (N, h, 2h) bool, directions the probe measured (valid, not the camera's reflection).
    """

    latlong: np.ndarray
    measured: np.ndarray


def capture(photos: np.ndarray, circle, rig: ProbeRig, height: int) -> Captured:
    """Unwrap (with ``circle``), find the camera's reflection and fill each photograph."""
    geometry = dataclasses.replace(rig.geometry(), centre_x=circle[0], centre_y=circle[1], radius=circle[2])
    umap = make_unwrap_map(geometry, photos.shape[1:3], height)
    toward_camera = -geometry.basis()[2]
    maps = np.empty((len(photos), height, 2 * height, 3), np.float32)
    measured = np.empty((len(photos), height, 2 * height), bool)
    for i, photo in enumerate(photos):
        latlong, valid = apply_unwrap_map(photo, umap, reflectance=rig.reflectance)
        camera = detect_camera_reflection(latlong, valid, toward_camera)
        maps[i] = fill_latlong(latlong, valid, camera_mask=camera).latlong
        measured[i] = valid & ~camera
    return Captured(maps, measured)


def unwrap_error(captured: Captured, truth: np.ndarray) -> float:
    """Median over frames of the relative RMS against the true maps over the measured
    directions, the sun's cone left out."""
    dirs = directions(truth.shape[1])
    out = []
    for latlong, seen, true in zip(captured.latlong, captured.measured, truth):
        lum = true.mean(axis=-1)
        r, c = np.unravel_index(int(np.argmax(lum)), lum.shape)
        use = seen & (dirs @ dirs[r, c] < math.cos(math.radians(SUN_CONE_DEG)))
        diff = latlong[use].astype(np.float64) - true[use]
        out.append(math.sqrt(np.mean(diff ** 2) / np.mean(true[use].astype(np.float64) ** 2)))
    return float(np.median(out))


def classify_site(photos: np.ndarray, captured: Captured, frames: SiteFrames, calibration, rig: ProbeRig,
                  site, thresholds: ClassifyThresholds, params: DetectParams) -> list[tuple[str, str]]:
    """(label, reason) of each site frame, as the unwrap and classify stages judge it."""
    geometry = dataclasses.replace(rig.geometry(), centre_x=calibration.centre_x,
                                   centre_y=calibration.centre_y, radius=calibration.radius)
    clock = calibration.glint_fit.clock_offset_s if calibration.method == "glints" else 0.0
    probe_times = frames.times_s + rig.clock_offset_s
    suns = sun_vectors(probe_times - clock, site.latitude_deg, site.longitude_deg, site.north_heading_deg)
    measures = []
    for i, photo in enumerate(photos):
        check = check_frame(photo, calibration, params)
        glint = glint_offset_px(photo, probe_times[i], geometry, site, clock_offset_s=clock,
                                min_contrast=params.glint_contrast)
        m = sky_measures(captured.latlong[i], valid=captured.measured[i], sun_direction=suns[i],
                         params=thresholds)
        m.update(rim_shift_px=check.shift_px, rim_resize_px=check.radius_change_px, glint_offset_px=glint,
                 rim_dx=check.shift_x, rim_dy=check.shift_y)
        measures.append(m)
    persists = shift_persistence(probe_times, [m["rim_dx"] for m in measures], [m["rim_dy"] for m in measures],
                                 0.5 * thresholds.max_rim_shift_px)
    reference = site_reference_energy([m["total_energy"] for m in measures], thresholds.lit_fraction)
    out = []
    for m, p in zip(measures, persists):
        m["rim_shift_persists"] = p
        out.append(classify_sky(m, thresholds, reference_energy=reference))
    return out


def run_rig(scene: ValidationScene, frames: SiteFrames, rig: ProbeRig, *, lam: float = LAMBDA,
            thresholds: ClassifyThresholds = ClassifyThresholds(), seed: int = 0) -> dict:
    """Every step of the capture path for one rig (module docstring).

    Returns
    -------
    dict: ``rig``; ``circle`` {"rim", "glints"} -> (dx, dy, dr) px against the truth,
    ``method``, ``confidence``, ``glints`` (count); ``unwrap`` {"true circle", "detected"};
    ``confusion`` {truth: {label: count}}, ``accuracy``, ``wrong`` (lines); ``kept``
    (training frames labelled ok); ``relit`` {group: (true maps, capture path)} (median
    image relative RMS); ``seconds`` per step.
    """
    seconds = {}
    height = scene.train_lights.shape[1]
    site, params = scene_site(scene), DetectParams()
    t0 = time.perf_counter()
    suns = sun_vectors(frames.times_s, site.latitude_deg, site.longitude_deg, site.north_heading_deg)
    photos = probe_photos(frames.maps, rig, seed=seed, suns=suns)
    test_photos = probe_photos(scene.test_lights, rig, seed=seed + len(frames.maps))
    seconds["render"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    train = np.flatnonzero(np.array(frames.kinds) == "train")
    rim = calibrate_sphere(list(photos[train]), params)
    cal = calibrate_with_glints(rim, list(photos[train]), [frames.names[i] for i in train],
                                frames.times_s[train] + rig.clock_offset_s, rig.geometry(), site, params)
    seconds["detect"] = time.perf_counter() - t0
    g = rig.geometry()
    truth_circle = np.array([g.centre_x, g.centre_y, g.radius])
    fit = cal.glint_fit
    circle = {"rim": tuple(np.array(rim.circle) - truth_circle),
              "glints": tuple(np.array(fit.circle) - truth_circle) if fit is not None and fit.used else None}

    t0 = time.perf_counter()
    site_cap = capture(photos, cal.circle, rig, height)
    floor = unwrap_error(capture(photos[train], truth_circle, rig, height), frames.maps[train])
    unwrap = {"true circle": floor, "detected": unwrap_error(
        Captured(site_cap.latlong[train], site_cap.measured[train]), frames.maps[train])}
    test_cap = capture(test_photos, cal.circle, rig, height)
    seconds["unwrap_fill"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    labels = classify_site(photos, site_cap, frames, cal, rig, site, thresholds, params)
    seconds["classify"] = time.perf_counter() - t0
    confusion = {a: {b: 0 for b in LABELS} for a in LABELS}
    wrong = []
    for name, truth, (label, reason), el in zip(frames.names, frames.labels, labels, frames.sun_elevation_deg):
        confusion[truth][label] += 1
        if label != truth:
            wrong.append(f"{name} (sun {el:+.1f} deg) truth {truth} -> {label}: {reason}")

    t0 = time.perf_counter()
    kept = np.array([labels[i][0] == "ok" for i in train])
    names = np.array(scene.test_groups)
    groups = {grp: np.flatnonzero(names == grp) for grp in TEST_GROUPS if (names == grp).any()}
    params_fit = SmoothParams(lam=lam)
    true_field, _ = fit_smooth(scene.train_lights[kept], scene.train_images[kept], params_fit, mask=scene.mask)
    cap_field, _ = fit_smooth(site_cap.latlong[train][kept], scene.train_images[kept], params_fit,
                              mask=scene.mask)
    e_true = group_errors(relighter(true_field), scene.test_lights, scene.test_images, groups, scene.mask)
    e_cap = group_errors(relighter(cap_field), test_cap.latlong, scene.test_images, groups, scene.mask)
    seconds["fit_relight"] = time.perf_counter() - t0
    n = len(frames.labels)
    return {"rig": rig, "circle": circle, "method": cal.method, "confidence": cal.confidence,
            "glints": 0 if fit is None else len(fit.glints), "unwrap": unwrap, "confusion": confusion,
            "accuracy": sum(confusion[a][a] for a in LABELS) / n, "n_frames": n, "wrong": wrong,
            "kept": int(kept.sum()), "n_train": len(train),
            "relit": {grp: (e_true[grp][0], e_cap[grp][0]) for grp in groups}, "seconds": seconds}


def run(scene: ValidationScene, rigs: list[ProbeRig], **options) -> list[dict]:
    """:func:`run_rig` for each rig on the scene's site frames (:func:`pipeline.probe_scene.site_frames`)."""
    frames = site_frames(scene)
    return [run_rig(scene, frames, rig, **options) for rig in rigs]


def format_rows(rows: list[dict]) -> str:
    """The bench's table: one block per rig."""
    lines = []
    for r in rows:
        rig = r["rig"]
        lines.append(f"-- reflectance {rig.reflectance:g}, {rig.size} px probe, {r['n_frames']} site frames, "
                     f"circle from {r['method']} (confidence {r['confidence']:.2f}, {r['glints']} glints)")
        for source, err in r["circle"].items():
            text = "not used" if err is None else "  ".join(f"{k} {v:+.3f}" for k, v in zip(("dx", "dy", "dr"), err))
            lines.append(f"   circle error ({source:<6}) px: {text}")
        u = r["unwrap"]
        lines.append(f"   unwrap rel RMS vs true maps: true circle {u['true circle']:.4f}, detected "
                     f"{u['detected']:.4f} ({100 * (u['detected'] / u['true circle'] - 1):+.1f}%)")
        lines.append(f"   classification {r['accuracy']:.3f} over {r['n_frames']} frames; truth \\ label "
                     + ", ".join(f"{a}: " + "/".join(str(r['confusion'][a][b]) for b in LABELS) for a in LABELS)
                     + f"  (order {'/'.join(LABELS)})")
        lines += ["     " + w for w in r["wrong"][:6]]
        lines.append(f"   relit (median image rel RMS), smooth lambda {LAMBDA:g}, {r['kept']}/{r['n_train']} "
                     f"training frames kept:")
        lines.append(f"     {'group':<12}{'true maps':>10}{'capture':>10}{'ratio':>8}")
        for grp, (a, b) in r["relit"].items():
            lines.append(f"     {grp:<12}{a:>10.4f}{b:>10.4f}{b / a:>8.3f}")
        lines.append("   seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in r["seconds"].items()))
    return "\n".join(lines)
