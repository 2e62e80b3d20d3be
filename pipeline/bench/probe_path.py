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
   (labelled ``ok``), once on the true maps and once on the captured maps for each way
   of filling what the probe did not measure (:data:`FILLS`, side by side), each relit
   under the test lights (true maps for the first, the test lights' own probe
   photographs through the same path and the same fill for the others), per test group
   (:func:`pipeline.bench.fit.group_errors`, the path-traced images as truth).

The same neighbouring frame cannot fill a direction (issue 19's option b): the probe does
not move, so the blind cone and the camera's reflection are the same directions in every
frame.
"""

from __future__ import annotations

import dataclasses
import math
import time
from datetime import datetime

import numpy as np

from pipeline.bench.fit import group_errors
from pipeline.probe_scene import ProbeRig, SiteFrames, probe_photos, scene_site, site_frames
from pipeline.validation_scene import TEST_GROUPS, ValidationScene
from stages.classify import (LABELS, ClassifyThresholds, classify_sky, shift_persistence,
                             site_reference_energy, sky_measures)
from stages.errors import InputError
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


#: How the directions the probe did not measure are filled, for the fit and for relighting:
#: today's inpainting, the Perez sky fitted to the measured sky (stages.skymodel), zeros (the
#: directions left unmeasured: no light from them in training or at relighting), and the
#: true values (a diagnostic bound, not a method).
FILLS = ("inpaint", "sky model", "unmeasured", "truth")


@dataclasses.dataclass(frozen=True)
class Captured:
    """Probe photographs unwrapped with one circle, not yet filled.

    Attributes
    ----------
    latlong : (N, h, 2h, 3) float32, the unwrapped maps (unmeasured directions as the unwrap left them).
    valid : (N, h, 2h) bool, the unwrap's valid directions.
    camera : (N, h, 2h) bool, the camera's reflection found in each.
    """

    latlong: np.ndarray
    valid: np.ndarray
    camera: np.ndarray

    @property
    def measured(self) -> np.ndarray:
        """(N, h, 2h) bool, valid and not the camera's reflection."""
        return self.valid & ~self.camera

    def take(self, index) -> Captured:
        return Captured(self.latlong[index], self.valid[index], self.camera[index])

    def filled(self, how: str, suns: np.ndarray, truth: np.ndarray | None = None) -> np.ndarray:
        """(N, h, 2h, 3) float32 maps filled as ``how`` (one of :data:`FILLS`; ``truth``
        needs the true maps, ``sky model`` the sun's (N, 3) directions)."""
        out = np.empty_like(self.latlong)
        for i, (latlong, valid, camera) in enumerate(zip(self.latlong, self.valid, self.camera)):
            holes = ~(valid & ~camera)
            if how == "inpaint":
                out[i] = fill_latlong(latlong, valid, camera_mask=camera).latlong
            elif how == "sky model":
                out[i] = fill_latlong(latlong, valid, camera_mask=camera, method="skymodel",
                                      sun_direction=suns[i]).latlong
            elif how == "unmeasured":
                out[i] = np.where(holes[..., None], 0.0, latlong)
            elif how == "truth":
                out[i] = np.where(holes[..., None], truth[i], latlong)
            else:
                raise InputError(f"how: expected one of {FILLS}, got {how!r}")
        return out


def capture(photos: np.ndarray, circle, rig: ProbeRig, height: int, supersample: int = 4) -> Captured:
    """Unwrap each photograph with ``circle`` (``supersample``: the unwrap's sub-samples per
    map pixel along each axis, :func:`stages.unwrap.make_unwrap_map`) and find the camera's
    reflection in it."""
    geometry = dataclasses.replace(rig.geometry(), centre_x=circle[0], centre_y=circle[1], radius=circle[2])
    umap = make_unwrap_map(geometry, photos.shape[1:3], height, supersample=supersample)
    toward_camera = -geometry.basis()[2]
    maps = np.empty((len(photos), height, 2 * height, 3), np.float32)
    valid = np.empty((len(photos), height, 2 * height), bool)
    camera = np.empty_like(valid)
    for i, photo in enumerate(photos):
        maps[i], valid[i] = apply_unwrap_map(photo, umap, reflectance=rig.reflectance)
        camera[i] = detect_camera_reflection(maps[i], valid[i], toward_camera)
    return Captured(maps, valid, camera)


def brightest_directions(captured: Captured) -> np.ndarray:
    """(N, 3) the brightest measured direction of each map (the sun of a map without a time)."""
    dirs = directions(captured.latlong.shape[1])
    lum = np.where(captured.measured, captured.latlong.mean(axis=-1), -np.inf).reshape(len(captured.latlong), -1)
    return dirs.reshape(-1, 3)[np.argmax(lum, axis=1)]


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


def classify_site(photos: np.ndarray, captured: Captured, filled: np.ndarray, frames: SiteFrames, calibration, rig: ProbeRig,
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
        m = sky_measures(filled[i], valid=captured.measured[i], sun_direction=suns[i],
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
            thresholds: ClassifyThresholds = ClassifyThresholds(), seed: int = 0,
            fills: tuple[str, ...] = FILLS, unwrap_supersample: int = 4) -> dict:
    """Every step of the capture path for one rig (module docstring).

    Returns
    -------
    dict: ``rig``; ``circle`` {"rim", "glints"} -> (dx, dy, dr) px against the truth,
    ``method``, ``confidence``, ``glints`` (count), ``clock_error_s`` (the glints' probe clock
    offset minus the rig's, NaN without glints); ``unwrap`` {"true circle", "detected"};
    ``confusion`` {truth: {label: count}}, ``accuracy``, ``wrong`` (lines); ``kept``
    (training frames labelled ok); ``relit`` {"true maps" or a fill of ``fills``: {group:
    median image relative RMS}}; ``seconds`` per step.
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
    site_cap = capture(photos, cal.circle, rig, height, unwrap_supersample)
    floor = unwrap_error(capture(photos[train], truth_circle, rig, height, unwrap_supersample),
                         frames.maps[train])
    unwrap = {"true circle": floor, "detected": unwrap_error(site_cap.take(train), frames.maps[train])}
    test_cap = capture(test_photos, cal.circle, rig, height, unwrap_supersample)
    site_today = site_cap.filled("inpaint", suns)
    seconds["unwrap_fill"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    labels = classify_site(photos, site_cap, site_today, frames, cal, rig, site, thresholds, params)
    seconds["classify"] = time.perf_counter() - t0
    confusion = {a: {b: 0 for b in LABELS} for a in LABELS}
    wrong = []
    for name, truth, (label, reason), el in zip(frames.names, frames.labels, labels, frames.sun_elevation_deg):
        confusion[truth][label] += 1
        if label != truth:
            wrong.append(f"{name} (sun {el:+.1f} deg) truth {truth} -> {label}: {reason}")

    t0 = time.perf_counter()
    kept = train[[labels[i][0] == "ok" for i in train]]
    test_suns = _test_suns(scene, site, test_cap)
    names = np.array(scene.test_groups)
    groups = {grp: np.flatnonzero(names == grp) for grp in TEST_GROUPS if (names == grp).any()}
    params_fit = SmoothParams(lam=lam)
    images = scene.train_images[kept]

    def errors(train_maps, test_maps):
        field, _ = fit_smooth(train_maps, images, params_fit, mask=scene.mask)
        found = group_errors(relighter(field), test_maps, scene.test_images, groups, scene.mask)
        return {grp: v[0] for grp, v in found.items()}

    relit = {"true maps": errors(frames.maps[kept], scene.test_lights)}
    kept_cap = site_cap.take(kept)
    for how in fills:
        relit[how] = errors(kept_cap.filled(how, suns[kept], frames.maps[kept]),
                            test_cap.filled(how, test_suns, scene.test_lights))
    seconds["fit_relight"] = time.perf_counter() - t0
    n = len(frames.labels)
    clock_error = fit.clock_offset_s - rig.clock_offset_s if cal.method == "glints" else math.nan
    return {"rig": rig, "unwrap_supersample": unwrap_supersample, "circle": circle, "method": cal.method,
            "confidence": cal.confidence, "glints": 0 if fit is None else len(fit.glints),
            "clock_error_s": clock_error, "unwrap": unwrap, "confusion": confusion,
            "accuracy": sum(confusion[a][a] for a in LABELS) / n, "n_frames": n, "wrong": wrong,
            "kept": len(kept), "n_train": len(train), "relit": relit, "seconds": seconds}


def _test_suns(scene: ValidationScene, site, captured: Captured) -> np.ndarray:
    """The sun of each test light: the solar model's at its time, else the brightest measured direction."""
    entries = {e["name"]: e for e in scene.manifest["lights"]}
    out = brightest_directions(captured)
    for i, name in enumerate(scene.test_names):
        when = entries[name].get("time_utc")
        if when:
            out[i] = sun_vectors(np.array([datetime.fromisoformat(when).timestamp()]), site.latitude_deg,
                                 site.longitude_deg, site.north_heading_deg)[0]
    return out


def run(scene: ValidationScene, rigs: list[ProbeRig], **options) -> list[dict]:
    """:func:`run_rig` for each rig on the scene's site frames (:func:`pipeline.probe_scene.site_frames`)."""
    frames = site_frames(scene)
    return [run_rig(scene, frames, rig, **options) for rig in rigs]


def format_rows(rows: list[dict]) -> str:
    """The bench's table: one block per rig."""
    lines = []
    for r in rows:
        rig = r["rig"]
        lines.append(f"-- reflectance {rig.reflectance:g}, {rig.size} px probe (x{rig.supersample} rays), unwrap "
                     f"supersample {r['unwrap_supersample']}, {r['n_frames']} site frames, clock error from the "
                     f"glints {r['clock_error_s']:+.1f} s, "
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
        columns = list(r["relit"])
        lines.append(f"     {'group':<12}" + "".join(f"{c:>12}" for c in columns)
                     + "".join(f"{c + '/true':>16}" for c in columns[1:]))
        for grp in r["relit"]["true maps"]:
            values = [r["relit"][c][grp] for c in columns]
            lines.append(f"     {grp:<12}" + "".join(f"{v:>12.4f}" for v in values)
                         + "".join(f"{v / values[0]:>16.3f}" for v in values[1:]))
        lines.append("   seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in r["seconds"].items()))
    return "\n".join(lines)
