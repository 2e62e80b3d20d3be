"""Runner of the ``unwrap`` stage: sky HDR images -> lat-long maps (:mod:`stages.unwrap`).

Input per sky capture: its :class:`~pipeline.artefacts.HdrFrame` ``hdr/sky/<key>.exr``.
Output ``unwrap/<key>.exr``: a :class:`~pipeline.artefacts.SkyMap` (lat-long radiance,
valid where the sphere shows the direction, and the frame's saturation mask carried to
the map: a map pixel is saturated when any probe pixel it samples is).

Every frame is unwrapped with the **site's probe calibration**: the circle pinned in
the config (``probe.sphere``), or, with ``probe.sphere: detect``, the circle found
once from many frames (:func:`stages.unwrap_detect.calibrate_sphere`, the rim; then,
with ``probe.detect.glints``, the sun's glints where they suffice,
:func:`stages.glints.calibrate_with_glints`) and kept in the catalog with the frames
it came from (:func:`site_calibration`; ``relume calibrate`` redoes it). It is redone by
itself when the probe images change size, the detection settings, the site or the
probe's camera and orientation change, or the site has at least twice as many frames as
the calibration saw: for the rim while under ``probe.detect.max_frames``, for the glints
(where they were not yet enough) while under ``probe.detect.max_glint_frames``. A calibration below
``probe.detect.min_confidence`` (or none found) stops the stage instead of guessing: no
frame is unwrapped, each is recorded as failed with the reason (``relume status``).
Each frame's rim is checked against the circle (:func:`stages.unwrap_detect.check_frame`)
and its glint, where the sun is out, against its predicted place
(:func:`stages.glints.glint_offset_px`); the measured shift, resize and glint offset
go to the classifier, which labels a frame ``broken`` when they confirm a move.
The unwrap map (the expensive part) is built once per run.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.artefacts import FORMAT, SkyMap, read_hdr_frame, write_sky_map
from pipeline.schema import SphereConfig
from pipeline.errors import CatalogError, ImageFileError
from pipeline.runners import (ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items,
                              upstream)
from stages.errors import InputError
from stages.glints import (GlintFit, OrientationCheck, SunSite, calibrate_with_glints, check_orientation,
                           glint_offset_px)
from stages.unwrap import apply_unwrap_map, make_unwrap_map
from stages.unwrap_detect import SphereCalibration, calibrate_sphere, check_frame, pinned_calibration

log = logging.getLogger(__name__)

STAGE = "unwrap"
PREVIOUS = "hdr"
#: Pinned circles: frames read to measure the rim's step for the per-frame check.
_PINNED_STEP_FRAMES = 8


def sky_frames(ctx: RunContext) -> tuple[list[tuple[str, str]], tuple[int, int] | None]:
    """``[(key, hdr path)]`` of the sky frames of the site's usual size (sorted by key), and that
    size as (H, W) (None without frames)."""
    recs = {k: r for k, r in upstream(ctx, PREVIOUS).items() if k.startswith("sky-")}
    sizes = Counter((r.values.get("height"), r.values.get("width")) for r in recs.values())
    if not sizes:
        return [], None
    shape = sizes.most_common(1)[0][0]
    return [(k, r.output_path) for k, r in sorted(recs.items())
            if (r.values.get("height"), r.values.get("width")) == shape], shape


def _read_frames(files: list[tuple[str, str]], n: int) -> tuple[list[str], list[np.ndarray]]:
    picks = np.unique(np.linspace(0, len(files) - 1, min(n, len(files))).round().astype(int))
    keys = [files[i][0] for i in picks]
    return keys, [read_hdr_frame(files[i][1]).radiance for i in picks]


def site_calibration(ctx: RunContext, *, force: bool = False, check: bool = True
                     ) -> SphereCalibration | None:
    """The site's probe calibration: pinned, stored in the catalog, or computed now (and stored).

    Returns None when there is no sky frame yet. ``force`` recomputes a detected one.

    Raises
    ------
    InputError
        With ``check``, the calibration's confidence is below
        ``probe.detect.min_confidence`` (the message gives the circle, the confidence
        and what limits it); no circle at all.
    """
    probe = ctx.config.probe
    files, shape = sky_frames(ctx)
    if shape is None:
        return None
    params = ctx.params.detect
    if isinstance(probe.sphere, SphereConfig):
        circle = (probe.sphere.centre_x, probe.sphere.centre_y, probe.sphere.radius)
        return pinned_calibration(circle, shape, _read_frames(files, _PINNED_STEP_FRAMES)[1])
    source = frames_named(ctx, files)
    try:
        calibration = _detected(ctx, files, shape, params, force)
    except InputError as exc:
        raise InputError(f"probe calibration from {source}: {exc}") from None
    if check:
        require_confidence(calibration, params.min_confidence, source)
    return calibration


def frames_named(ctx: RunContext, files: list[tuple[str, str]]) -> str:
    """"N sky frame(s) (<inbox path>, ...)" for messages."""
    named = ", ".join(ctx.catalog.capture(k).path for k, _ in files[:3])
    return f"{len(files)} sky frame(s) ({named}{', ...' if len(files) > 3 else ''})"


def _detected(ctx: RunContext, files: list[tuple[str, str]], shape: tuple[int, int], params,
              force: bool) -> SphereCalibration:
    # the glints' fit depends on where the site is and how the probe looks at the sphere
    params_hash = hash_json([params, ctx.config.site.model_dump(mode="json"),
                             ctx.config.probe.model_dump(mode="json", include=_GLINT_PROBE_KEYS)])
    stored = ctx.catalog.latest_calibration()
    if (not force and stored is not None and stored.params_hash == params_hash
            and (stored.image_height, stored.image_width) == tuple(shape)
            and not _grown(stored, len(files), params)):
        calibration = _from_record(stored)
    else:
        keys, frames = _read_frames(files, params.max_frames)
        calibration = calibrate_sphere(frames, params)
        searched = 0
        if params.glints:
            calibration, searched = _with_glints(ctx, files, calibration, params)
            checked = orientation(ctx.config, calibration)
            if checked.n_glints and not checked.confirmed:
                log.warning("probe calibration: %s", checked.text)
        ctx.catalog.save_calibration(image_size=(shape[1], shape[0]), circle=calibration.circle,
                                     confidence=calibration.confidence, frames=keys,
                                     input_hash=hash_json(keys), params_hash=params_hash,
                                     details={**_details(calibration), "glint_frames": searched},
                                     run_id=ctx.run_id)
        log.info("probe calibration from %d frame(s): centre (%.2f, %.2f) px, radius %.2f px, "
                 "confidence %.2f (%s)", len(keys), *calibration.circle, calibration.confidence,
                 calibration.reason)
    return calibration


#: The probe settings the glints' fit uses (the camera and its orientation).
_GLINT_PROBE_KEYS = {"camera", "fov_deg", "focal_px", "heading_deg", "tilt_deg", "grazing_cutoff_deg"}


def _grown(stored, n_files: int, params) -> bool:
    """The site has twice the frames the stored calibration saw: for the rim (while under
    ``max_frames``), or, where the glints were not enough, for the glints (while under
    ``max_glint_frames``: later sunny days can still give them)."""
    rim = len(stored.frames) < params.max_frames and n_files >= 2 * len(stored.frames)
    searched = stored.details.get("glint_frames", 0)
    glints = (params.glints and stored.details.get("method") != "glints"
              and searched < params.max_glint_frames and n_files >= 2 * max(searched, 1))
    return rim or glints


def _with_glints(ctx: RunContext, files: list[tuple[str, str]], rim: SphereCalibration,
                 params) -> tuple[SphereCalibration, int]:
    """The rim's calibration improved by the sun's glints (:func:`stages.glints.calibrate_with_glints`),
    from up to ``max_glint_frames`` evenly spaced frames with a capture time; and how many
    frames were searched."""
    names, frames, times = timed_frames(ctx, files, params.max_glint_frames)
    if not frames:
        return rim, 0
    return calibrate_with_glints(rim, frames, names, times, ctx.config.probe.geometry(*rim.circle),
                                 sun_site(ctx.config), params), len(frames)


def timed_frames(ctx: RunContext, files: list[tuple[str, str]], n: int
                 ) -> tuple[list[str], list[np.ndarray], list[float]]:
    """Up to ``n`` evenly spaced sky frames with a capture time: their inbox paths, HDR radiance
    and POSIX times (probe clock)."""
    timed = [(k, p) for k, p in files if ctx.catalog.capture(k).timestamp_utc is not None]
    if not timed:
        return [], [], []
    keys, frames = _read_frames(timed, n)
    return ([ctx.catalog.capture(k).path for k in keys], frames,
            [ctx.catalog.capture(k).timestamp_utc for k in keys])


def orientation(config, cal: SphereCalibration) -> OrientationCheck:
    """The configured orientation against the calibration's glints
    (:func:`stages.glints.check_orientation`; without glints: not checked)."""
    fit = cal.glint_fit
    clock = fit.clock_offset_s if fit is not None and cal.method == "glints" else 0.0
    return check_orientation(() if fit is None else fit.glints, config.probe.geometry(*cal.circle),
                             tuple(cal.image_shape), sun_site(config), clock_offset_s=clock,
                             max_angle_deg=config.probe.detect.max_orientation_error_deg)


def sun_site(config) -> SunSite:
    """The config's site as :class:`stages.glints.SunSite`."""
    site = config.site
    return SunSite(site.latitude_deg, site.longitude_deg, site.north_heading_deg)


def _details(cal: SphereCalibration) -> dict:
    """What the catalog keeps of a calibration besides its circle and confidence."""
    return {"reason": cal.reason, "scores": cal.scores, "support": cal.support,
            "residual_px": cal.residual_px,
            "spread_px": None if math.isnan(cal.spread_px) else cal.spread_px, "rim_step": cal.rim_step,
            "method": cal.method, "rim_circle": cal.rim_circle,
            "glint_fit": None if cal.glint_fit is None else cal.glint_fit.to_json()}


def require_confidence(calibration: SphereCalibration, min_confidence: float, source: str) -> None:
    """Raise :class:`InputError` (what was found from ``source``, why it is doubtful, what to do)
    below the bar."""
    if calibration.confidence >= min_confidence:
        return
    cx, cy, r = calibration.circle
    raise InputError(
        f"probe calibration from {source}: confidence {calibration.confidence:.2f} < probe.detect.min_confidence "
        f"{min_confidence} for the circle centre ({cx:.1f}, {cy:.1f}) px, radius {r:.1f} px "
        f"({calibration.reason}); not unwrapping from a doubtful circle. Check the overlay of "
        "`relume calibrate CONFIG`, or pin probe.sphere {centre_x, centre_y, radius} in the config")


def _from_record(rec) -> SphereCalibration:
    d = rec.details
    return SphereCalibration(
        centre_x=rec.centre_x, centre_y=rec.centre_y, radius=rec.radius, confidence=rec.confidence,
        reason=d["reason"], scores=d["scores"], support=d["support"], residual_px=d["residual_px"],
        spread_px=math.nan if d["spread_px"] is None else d["spread_px"], rim_step=d["rim_step"],
        image_shape=(rec.image_height, rec.image_width), n_frames=len(rec.frames),
        method=d.get("method", "rim"),  # records from before the glints: the rim's
        rim_circle=None if d.get("rim_circle") is None else tuple(d["rim_circle"]),
        glint_fit=None if d.get("glint_fit") is None else GlintFit.from_json(d["glint_fit"]))


def run(ctx: RunContext) -> StageSummary:
    probe = ctx.config.probe
    items = [WorkItem(key=k, input_hash=r.output_hash, payload=r.output_path)
             for k, r in upstream(ctx, PREVIOUS).items() if k.startswith("sky-")]
    # view_bearing_deg is carried by heading_deg (the same camera in other words)
    base = {**probe.model_dump(mode="json", exclude={"occlusion_mask", "fill_method", "view_bearing_deg"}),
            "format": FORMAT}
    try:
        calibration = site_calibration(ctx) if items else None
    except InputError as exc:  # no frame is unwrapped from a doubtful circle: each says why
        log.error("unwrap: %s", exc)
        summary = run_items(ctx, STAGE, items, {**base, "circle": None}, lambda item: _refuse(exc))
        summary.note = "stopped: no trusted probe calibration (relume calibrate CONFIG shows it)"
        return summary
    if calibration is None:
        return run_items(ctx, STAGE, [], {}, lambda item: ItemResult())
    params = {**base, "circle": [round(v, 4) for v in calibration.circle]}
    maps: dict = {}  # image shape -> UnwrapMap, for this run only
    summary = run_items(ctx, STAGE, items, params, lambda item: _unwrap(ctx, item, calibration, maps))
    summary.note = (f"circle ({calibration.centre_x:.2f}, {calibration.centre_y:.2f}) r "
                    f"{calibration.radius:.2f} px from the {calibration.method}, confidence "
                    f"{calibration.confidence:.2f}")
    return summary


def _refuse(exc: InputError) -> ItemResult:
    raise InputError(str(exc))


def _unwrap(ctx: RunContext, item: WorkItem, calibration: SphereCalibration, maps: dict) -> ItemResult:
    probe = ctx.config.probe
    frame = read_hdr_frame(item.payload)
    image = frame.radiance
    name = ctx.catalog.capture(item.key).path  # errors name the user's capture, not our copy
    if image.shape[:2] != tuple(calibration.image_shape):
        raise ImageFileError(f"{name}: probe image is {image.shape[1]}x{image.shape[0]}, the site's "
                             f"probe images (and calibration) are {calibration.image_shape[1]}x"
                             f"{calibration.image_shape[0]}; left out")
    check = check_frame(image, calibration, probe.detect.params(), name=name)
    if image.shape not in maps:
        maps[image.shape] = make_unwrap_map(probe.geometry(*calibration.circle), image.shape,
                                            probe.latlong_height, supersample=probe.supersample)
    umap = maps[image.shape]
    latlong, valid = apply_unwrap_map(image, umap, reflectance=probe.reflectance, name=name)
    sat_map, _ = apply_unwrap_map(np.repeat(frame.saturated[..., None].astype(np.float32), 3, axis=2),
                                  umap, name=name)
    sky = SkyMap(radiance=latlong, valid=valid, saturated=sat_map[..., 0] > 0, time=frame.time)
    path = write_sky_map(ctx.workdir.unwrap(item.key), sky)
    finite = lambda v: None if math.isnan(v) else float(v)  # noqa: E731
    glint = math.nan
    if frame.time is not None:  # where the sun is out: its glint against the calibration
        clock = calibration.glint_fit.clock_offset_s if calibration.method == "glints" else 0.0
        glint = glint_offset_px(image, frame.time.timestamp(), probe.geometry(*calibration.circle),
                                sun_site(ctx.config), clock_offset_s=clock,
                                min_contrast=probe.detect.glint_contrast, name=name)
    return ItemResult(output_path=path, values={
        "centre_x": calibration.centre_x, "centre_y": calibration.centre_y,
        "radius": calibration.radius, "valid_fraction": float(valid.mean()),
        "rim_shift_px": finite(check.shift_px), "rim_dx": finite(check.shift_x),
        "rim_dy": finite(check.shift_y), "rim_resize_px": finite(check.radius_change_px),
        "glint_offset_px": finite(glint), "rim_check": check.reason})


def probe_to_latlong(config, image: np.ndarray, calibration: SphereCalibration, *, name: str = "probe"
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A new sphere photograph of this site's probe -> filled lat-long map, with the site's
    calibration and the config's probe, occlusion and fill settings (as the unwrap and
    fill stages do).

    Returns
    -------
    latlong : (h, 2h, 3) float32 filled radiance; valid : (h, 2h) bool (measured, not
    filled); camera : (h, 2h) bool, the camera's reflection.
    """
    from pipeline.imageio import read_mask
    from stages.fill import detect_camera_reflection, fill_latlong

    probe = config.probe
    if image.shape[:2] != tuple(calibration.image_shape):
        raise ImageFileError(f"{name}: probe image is {image.shape[1]}x{image.shape[0]}, the site's "
                             f"calibration is for {calibration.image_shape[1]}x"
                             f"{calibration.image_shape[0]}")
    check = check_frame(image, calibration, probe.detect.params(), name=name)
    if check.shift_px > config.classify.params().max_rim_shift_px:
        log.warning("%s: %s; the probe camera may have moved since the site was calibrated", name,
                    check.reason)
    geometry = probe.geometry(*calibration.circle)
    umap = make_unwrap_map(geometry, image.shape, probe.latlong_height, supersample=probe.supersample)
    latlong, valid = apply_unwrap_map(image, umap, reflectance=probe.reflectance, name=name)
    if probe.occlusion_mask is not None:
        height = probe.latlong_height
        camera = read_mask(probe.occlusion_mask, (height, 2 * height), "probe.occlusion_mask")
    else:
        camera = detect_camera_reflection(latlong, valid, -geometry.basis()[2])
    filled = fill_latlong(latlong, valid, camera_mask=camera, method=probe.fill_method)
    return filled.latlong, valid & ~camera, camera


def probe_photo_reader(config) -> Callable[[Path], np.ndarray]:
    """For ``relume render --probe``: a function from a new sphere photograph of this site's
    probe (HDR file or bracket sidecar) to its filled lat-long map, with the site's
    calibration (pinned in the config, or the one in the catalog: ``relume calibrate``).

    Raises
    ------
    CatalogError
        With ``probe.sphere: detect`` and no calibration in the catalog yet.
    """
    from pipeline.captures import load_response, read_capture
    from pipeline.catalog import Catalog
    from pipeline.workdir import WorkDir

    probe = config.probe
    stored = None
    if not isinstance(probe.sphere, SphereConfig):
        catalog_path = WorkDir(config.paths.work).catalog
        if catalog_path.exists():
            with Catalog.open(catalog_path) as catalog:
                stored = catalog.latest_calibration()
        if stored is None:
            raise CatalogError(f"{catalog_path}: no probe calibration for this site yet; run "
                               "`relume calibrate CONFIG`, or pin probe.sphere in the config")
        stored = _from_record(stored)
        require_confidence(stored, probe.detect.min_confidence, "the catalog's calibration")
    cam = config.cameras.sky
    response = load_response(cam.response, key="cameras.sky.response")

    def read(path: Path) -> np.ndarray:
        loaded = read_capture(path, response=response, bracket=cam.bracket.params())
        if loaded.n_nonfinite:
            raise ImageFileError(f"{path}: {loaded.n_nonfinite} NaN/inf pixels; not a usable probe photo")
        cal = stored or pinned_calibration((probe.sphere.centre_x, probe.sphere.centre_y,
                                            probe.sphere.radius), loaded.radiance.shape[:2],
                                           [loaded.radiance])
        return probe_to_latlong(config, loaded.radiance, cal, name=str(path))[0]

    return read
