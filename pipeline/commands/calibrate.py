"""``relume calibrate CONFIG``: find, show and store the site's probe calibration.

Brings the captures up to date through the ``hdr`` stage, then finds the sphere's
circle from many sky frames (:func:`pipeline.runners.unwrap.site_calibration`,
recomputed: the rim, then the sun's glints where they suffice; a circle pinned in the
config is shown as it is), stores it in the catalog, prints centre, radius and
confidence with what limits it, where the circle comes from (glints or rim, with the
rim's cross-check and the worst glints' residuals), and writes an overlay picture: the
circle, the edge of the trusted region (``grazing_cutoff_deg``), the camera's
reflection and the glints (magenta crosses, a red line 20 times their residual
towards their fitted place) drawn on a frame, beside the unwrapped map with the
blind region (red) and the camera's reflection (blue) marked. ``--yaml`` prints the
block that pins the circle in the config. Exits 1 when the confidence is below
``probe.detect.min_confidence``.
"""

from __future__ import annotations

from pipeline.commands import SUMMARIES, description

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from pipeline.artefacts import read_hdr_frame
from pipeline.catalog import Catalog
from pipeline.commands.run import add_progress_flag, run_pipeline
from pipeline.config import Config, load_config
from pipeline.schema import SphereConfig
from pipeline.errors import CatalogError
from pipeline.graph import select
from pipeline.imageio import write_image
from pipeline.locks import exclusive_lock
from pipeline.runners import RunContext
from pipeline.runners.unwrap import (frames_named, probe_to_latlong, require_confidence, site_calibration,
                                    orientation, sky_frames, sun_site, timed_frames)
from pipeline.workdir import WorkDir
from stages.glints import find_glints, glints_at, predict_glints
from stages.solar import COMPASS, bearing_to_longitude, compass_vectors
from stages.latlong import directions
from stages.unwrap_detect import SphereCalibration
from stages.unwrap_geometry import cutoff_beta, direction_to_sphere_pixel

_CUTOFF_POINTS = 720


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate", help=SUMMARIES["calibrate"],
        description=description(__doc__))
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--overlay", type=Path, metavar="PNG",
                        help="overlay picture (default <paths.work>/calibration/overlay.png)")
    parser.add_argument("--yaml", action="store_true", help="print the YAML block that pins the circle")
    add_progress_flag(parser)
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    run_pipeline(config, select(start="ingest", stop="hdr"), command=f"calibrate {args.config}",
                 progress=not args.no_progress)
    workdir = WorkDir(config.paths.work)
    with exclusive_lock(workdir.lock, config.ingest.lock_timeout.total_seconds()), \
            Catalog.open(workdir.catalog) as catalog:
        ctx = RunContext(config=config, workdir=workdir, catalog=catalog, run_id=None, progress=False)
        calibration = site_calibration(ctx, force=True, check=False)
        if calibration is None:
            raise CatalogError(f"{workdir.catalog}: no sky frame with an HDR image yet; put captures "
                               f"into {config.camera_folder('sky')} and run again")
        files, _ = sky_frames(ctx)
        source = frames_named(ctx, files)
        frame = read_hdr_frame(files[len(files) // 2][1]).radiance
        if calibration.method == "pinned" and config.probe.detect.glints:
            calibration = _pinned_glints(ctx, files, calibration)
    overlay = args.overlay or workdir.root / "calibration" / "overlay.png"
    print("\n".join(describe(config, calibration, len(files))))
    write_image(overlay, overlay_picture(config, frame, calibration))
    print(f"overlay: {overlay}")
    if args.yaml:
        print(pin_block(calibration))
    require_confidence(calibration, config.probe.detect.min_confidence, source)
    return 0


def _pinned_glints(ctx: RunContext, files, cal: SphereCalibration) -> SphereCalibration:
    """A pinned circle with the sun's glints against it (shown, and the orientation checked;
    the circle stays as pinned)."""
    params = ctx.config.probe.detect
    names, frames, times = timed_frames(ctx, files, params.max_glint_frames)
    glints = find_glints(frames, names, times, cal.circle, min_contrast=params.glint_contrast)
    fit = glints_at(glints, ctx.config.probe.geometry(*cal.circle), tuple(cal.image_shape),
                    sun_site(ctx.config), params, "the circle is pinned: glints only checked against it")
    return dataclasses.replace(cal, glint_fit=fit)


def describe(config: Config, cal: SphereCalibration, n_frames: int) -> list[str]:
    """The calibration as text lines: the circle, where it comes from, and the glints."""
    pinned = isinstance(config.probe.sphere, SphereConfig)
    source = "the sun's glints" if cal.method == "glints" else "the rim"
    where = ("pinned in the config" if pinned else
             f"from {source}; rim found from {cal.n_frames} of {n_frames} sky frame(s)")
    lines = [f"probe calibration ({where}), {cal.image_shape[1]}x{cal.image_shape[0]} px images:",
             f"  centre ({cal.centre_x:.2f}, {cal.centre_y:.2f}) px, radius {cal.radius:.2f} px",
             f"  confidence {cal.confidence:.2f} ({cal.reason}; unwrap needs >= "
             f"{config.probe.detect.min_confidence})"]
    if cal.scores:
        lines.append("  scores: " + ", ".join(f"{k} {v:.2f}" for k, v in cal.scores.items()))
    return lines + _glint_lines(cal) + [f"  {orientation(config, cal).text}"]



#: Glints listed by ``relume calibrate``: the worst ones (all are in the catalog).
_LISTED_GLINTS = 8


def _glint_lines(cal: SphereCalibration) -> list[str]:
    fit = cal.glint_fit
    if fit is None:
        return []
    lines = []
    if cal.rim_circle is not None and cal.method == "glints":
        rx, ry, rr = cal.rim_circle
        lines.append(f"  rim cross-check: rim centre ({rx:.2f}, {ry:.2f}) px, radius {rr:.2f} px: "
                     f"centres {math.hypot(rx - cal.centre_x, ry - cal.centre_y):.2f} px apart, radius "
                     f"{rr - cal.radius:+.2f} px")
        sig = fit.sigma
        lines.append(f"  probe clock {fit.clock_offset_s:+.0f} s from UTC (+- {sig['clock_offset_s']:.0f} s); "
                     f"standard errors: centre {sig['centre_x']:.3f}, {sig['centre_y']:.3f} px, radius "
                     f"{sig['radius']:.3f} px")
    if not fit.glints:
        return lines + ["  glints: none (no frame with the sun out on the sphere)"]
    lines.append(f"  glints: {len(fit.glints)} over {fit.spread_deg:.0f} deg of sun; residual px (worst first):")
    order = sorted(range(len(fit.glints)), key=lambda i: -np.nan_to_num(fit.residuals_px[i], nan=np.inf))
    for i in order[:_LISTED_GLINTS]:
        g, res = fit.glints[i], fit.residuals_px[i]
        mark = "" if fit.inliers[i] else "  (outlier)"
        lines.append(f"    {g.frame}: ({g.x:.2f}, {g.y:.2f}) px, residual "
                     f"{'not seen' if math.isnan(res) else f'{res:.3f}'}{mark}")
    if len(order) > _LISTED_GLINTS:
        lines.append(f"    ... {len(order) - _LISTED_GLINTS} more")
    return lines


def pin_block(cal: SphereCalibration) -> str:
    """The YAML that pins this circle (``probe.sphere``)."""
    return (f"probe:\n  sphere: {{centre_x: {cal.centre_x:.3f}, centre_y: {cal.centre_y:.3f}, "
            f"radius: {cal.radius:.3f}}}")


def overlay_picture(config: Config, frame: np.ndarray, cal: SphereCalibration) -> np.ndarray:
    """(H, W + 2 H', 3) uint8: the frame with the circle (green), the trusted region's edge
    (yellow) and the camera's reflection (blue), beside the unwrapped map (blind region
    red, camera blue), tone-mapped."""
    import cv2

    from stages.tonemap import tonemap

    geometry = config.probe.geometry(*cal.circle)
    latlong, valid, camera = probe_to_latlong(config, frame, cal, name="overlay frame")
    left = np.ascontiguousarray(tonemap(frame))
    h, w = left.shape[:2]
    scale = 4  # sub-pixel drawing: OpenCV's shift bits
    cv2.circle(left, (round(cal.centre_x * 2 ** scale), round(cal.centre_y * 2 ** scale)),
               round(cal.radius * 2 ** scale), (0, 255, 0), 1, cv2.LINE_AA, scale)
    edge = _cutoff_outline(geometry, frame.shape[:2])
    cv2.polylines(left, [np.round(edge * 2 ** scale).astype(np.int32)], True, (255, 255, 0), 1,
                  cv2.LINE_AA, scale)
    if cal.glint_fit is not None and cal.glint_fit.glints:
        _draw_glints(left, config, cal, scale)
    hm = latlong.shape[0]
    dirs = directions(hm)[camera]
    if len(dirs):
        x, y, _ = direction_to_sphere_pixel(dirs, geometry, frame.shape[:2])
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        rows, cols = np.round(y[ok]).astype(int), np.round(x[ok]).astype(int)
        left[rows.clip(0, h - 1), cols.clip(0, w - 1)] = (0, 0, 255)
    right = tonemap(latlong).astype(np.float32)
    right[~valid & ~camera] = 0.5 * right[~valid & ~camera] + (127, 0, 0)
    right[camera] = 0.5 * right[camera] + (0, 0, 127)
    right = cv2.resize(right.clip(0, 255).astype(np.uint8), (2 * h, h), interpolation=cv2.INTER_NEAREST)
    right = np.ascontiguousarray(right)
    _label_compass(left, right, config, geometry)
    return np.concatenate([left, right], axis=1)


def _label_compass(probe: np.ndarray, latlong: np.ndarray, config: Config, geometry) -> None:
    """N, E, S, W written where the horizon's compass points are: on the probe image (where the
    sphere shows them) and above the horizon of the lat-long map (uint8 images, in place)."""
    h, w = latlong.shape[:2]
    north = config.site.north_heading_deg
    for letter, d in compass_vectors(north).items():
        x, y, seen = direction_to_sphere_pixel(d[None, :], geometry, probe.shape[:2])
        if seen[0]:
            _text(probe, letter, float(x[0]), float(y[0]))
        lon = float(bearing_to_longitude(COMPASS[letter], north))
        _text(latlong, letter, (180.0 - lon) / 360.0 * w - 0.5, 0.5 * h - 6)


def _text(image: np.ndarray, text: str, x: float, y: float) -> None:
    """``text`` centred at (x, y), white on a dark outline."""
    import cv2

    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    at = (int(round(x - tw / 2)), int(round(y + th / 2)))
    cv2.putText(image, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)


#: Residuals are drawn this many times longer than they are.
GLINT_RESIDUAL_SCALE = 20.0


def _draw_glints(image: np.ndarray, config: Config, cal: SphereCalibration, scale: int) -> None:
    """Each glint as a magenta cross (grey: outlier) with a red line towards its fitted place,
    :data:`GLINT_RESIDUAL_SCALE` times its residual long, drawn into ``image`` (uint8, in place)."""
    import cv2

    fit = cal.glint_fit
    times = np.array([g.time_s for g in fit.glints]) - fit.clock_offset_s
    px, py, seen = predict_glints(times, config.probe.geometry(*cal.circle), cal.image_shape,
                                  sun_site(config))
    for g, x, y, ok, inlier in zip(fit.glints, px, py, seen, fit.inliers):
        at = (round(g.x * 2 ** scale), round(g.y * 2 ** scale))
        if ok:
            end = (round((g.x + GLINT_RESIDUAL_SCALE * (x - g.x)) * 2 ** scale),
                   round((g.y + GLINT_RESIDUAL_SCALE * (y - g.y)) * 2 ** scale))
            cv2.line(image, at, end, (255, 0, 0), 1, cv2.LINE_AA, scale)
        cv2.drawMarker(image, (round(g.x), round(g.y)), (255, 0, 255) if inlier else (128, 128, 128),
                       cv2.MARKER_CROSS, 5, 1)


def _cutoff_outline(geometry, shape: tuple[int, int]) -> np.ndarray:
    """(N, 2) pixel points where the angle of incidence reaches ``grazing_cutoff_deg``."""
    right, up, forward = geometry.basis()
    beta = cutoff_beta(geometry.distance(shape[1]), geometry.grazing_cutoff_deg)
    phi = np.linspace(0, 2 * math.pi, _CUTOFF_POINTS, endpoint=False)
    dirs = (math.cos(beta) * -forward[None, :]
            + math.sin(beta) * (np.cos(phi)[:, None] * right + np.sin(phi)[:, None] * up))
    x, y, _ = direction_to_sphere_pixel(dirs, geometry, shape)
    return np.stack([x, y], axis=1)
