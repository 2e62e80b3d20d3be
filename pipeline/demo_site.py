"""The built-in synthetic site: a rooftop chrome-sphere camera and a city camera (issue 3, item 6).

:func:`write_demo_site` writes an inbox exactly as two real cameras would leave it
(docs/FORMATS.md), with a known truth:

- ``<root>/sky/<date>/sky_<stamp>.bracket.json`` + ``sky_<stamp>_e<k>.tif``: 16-bit TIFF
  exposure brackets (photon and read noise, clipping, quantisation) of a perspective
  chrome-sphere photograph (:func:`stages.synthetic.probe.render_probe`) of the
  procedural sky (:func:`stages.synthetic.sky.sky_sequence`: the sun at its true
  position for the site, drifting clouds whose cover changes over the days, forced
  clear "sun-only" spells, nights). ``DateTime`` (camera-local, with
  ``Exif:SubsecTimeOriginal``) and ``ExposureTime`` in every frame; the sidecar,
  written last, lists the exposures and the host clock's ``time_utc``.
- ``<root>/city/<date>/city_<stamp>.exr``: the exact-transport scene
  (:mod:`stages.synthetic.transport`) under the same sky, linear float with a little
  noise (or brackets, ``city_format="bracket"``).
- Both cameras shoot at the same true instants (the paper's "simultaneously
  captured"), stamped by two clocks with constant errors and uniform jitter; each
  camera drops a few frames.
- ``<root>/truth.json``: :class:`DemoTruth` (clock offset, per-frame class, files).

Everything is seeded by ``seed``; files are written atomically, sidecars last.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np

from pipeline.atomic import atomic_write_text
from pipeline.captures import SIDECAR_FORMAT, SIDECAR_SUFFIX
from pipeline.errors import ConfigError
from pipeline.imageio import write_image
from pipeline.jsonable import jsonable
from stages.synthetic.captures import BracketCamera, expose_bracket, to_integer, two_clocks
from stages.synthetic.probe import render_probe
from stages.synthetic.sky import cloud_cover_series, sky_sequence
from stages.synthetic.transport import KIND_NAMES, TransportScene, make_scene
from stages.unwrap_geometry import ProbeGeometry

log = logging.getLogger(__name__)

TRUTH_FILE = "truth.json"
DARK_ELEVATION_DEG = -6.0   # truth: below civil twilight a frame is too_dark
CLEAR_COVER = 0.02          # truth: a visible sun under less cover than this is sun_only


@dataclass(frozen=True)
class DemoFrame:
    """One true instant: what each camera wrote for it and what it should be classified as."""

    index: int
    true_time_utc: str
    true_time_s: float
    cover: float
    sun_elevation_deg: float
    label: str
    sky_file: str | None
    sky_stamp_s: float | None
    city_file: str | None
    city_stamp_s: float | None


@dataclass(frozen=True)
class DemoTruth:
    """The truth behind a demo inbox (also written as ``truth.json``).

    ``offset_s`` is city clock - sky clock (:mod:`stages.pair` convention); file
    paths are relative to the inbox root; stamps are each camera's clock, POSIX seconds.
    ``kind_share``: the share of the city's pixels of each transport kind
    (:data:`stages.synthetic.transport.KIND_NAMES`; mirror and refraction are the hard part);
    ``scene``: the keyword arguments of :func:`stages.synthetic.transport.make_scene` that
    built the city (:func:`demo_scene` builds it again).
    """

    seed: int
    offset_s: float
    sky_clock_error_s: float
    city_clock_error_s: float
    jitter_s: float
    interval_s: float
    start_utc: str
    latitude_deg: float
    longitude_deg: float
    north_heading_deg: float
    sky_timezone: str
    city_timezone: str
    probe: dict
    sky_exposure_times_s: tuple[float, ...]
    frames: tuple[DemoFrame, ...]
    class_counts: dict[str, int] = field(default_factory=dict)
    kind_share: dict[str, float] = field(default_factory=dict)
    scene: dict = field(default_factory=dict)

    def to_json(self) -> str:
        """The truth as indented JSON."""
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> DemoTruth:
        """Inverse of :meth:`to_json`."""
        data = json.loads(text)
        data["frames"] = tuple(DemoFrame(**f) for f in data["frames"])
        data["sky_exposure_times_s"] = tuple(data["sky_exposure_times_s"])
        return cls(**data)


def _exif_local(posix: float, zone: ZoneInfo) -> tuple[str, str]:
    """EXIF DateTime ("YYYY:MM:DD HH:MM:SS", camera-local) and SubsecTime (milliseconds)."""
    local = datetime.fromtimestamp(posix, tz=timezone.utc).astimezone(zone)
    ms = int(round(local.microsecond / 1000.0))
    if ms == 1000:
        return _exif_local(np.floor(posix) + 1.0, zone)
    return local.strftime("%Y:%m:%d %H:%M:%S"), f"{ms:03d}"


def _stem(camera: str, posix: float, zone: ZoneInfo) -> tuple[str, str]:
    local = datetime.fromtimestamp(posix, tz=timezone.utc).astimezone(zone)
    return local.strftime("%Y-%m-%d"), f"{camera}_{local.strftime('%Y%m%d_%H%M%S')}"


def _write_bracket(folder: Path, stem: str, camera: str, frames: np.ndarray, times, posix: float,
                   zone: ZoneInfo, device_s: float) -> Path:
    stamp, subsec = _exif_local(posix, zone)
    entries = []
    for k, (frame, t) in enumerate(zip(frames, times)):
        name = f"{stem}_e{k}.tif"
        write_image(folder / name, to_integer(frame, 16), attributes={
            "DateTime": stamp, "Exif:SubsecTimeOriginal": subsec, "ExposureTime": float(t)})
        entries.append({"file": name, "exposure_time_s": float(t), "iso": 100})
    sidecar = folder / f"{stem}{SIDECAR_SUFFIX}"
    utc = datetime.fromtimestamp(posix, tz=timezone.utc).isoformat(timespec="milliseconds")
    atomic_write_text(sidecar, json.dumps({
        "format": SIDECAR_FORMAT, "camera": camera, "device_id": f"demo-{camera}",
        "time_utc": utc, "device_timestamp_s": round(device_s, 3), "frames": entries}, indent=1))
    return sidecar


def _check_cover_range(cover_range) -> tuple[float, float]:
    """``demo.options.cover_range`` as (low, high) with 0 <= low <= high <= 1."""
    try:
        low, high = (float(v) for v in cover_range)
    except (TypeError, ValueError):
        raise ConfigError(f"demo.options.cover_range: expected [low, high], got {cover_range!r}") from None
    if not 0.0 <= low <= high <= 1.0:
        raise ConfigError(f"demo.options.cover_range: expected 0 <= low <= high <= 1, got {cover_range!r}")
    return low, high


def _kind_share(kind: np.ndarray) -> dict[str, float]:
    """Share of the pixels of each transport kind, by name."""
    counts = np.bincount(kind.ravel(), minlength=len(KIND_NAMES))
    return {name: round(float(c) / kind.size, 4) for name, c in zip(KIND_NAMES, counts)}


def _labels(cover: np.ndarray, elevation_deg: np.ndarray, sun_visible: np.ndarray) -> list[str]:
    out = []
    for c, e, v in zip(cover, elevation_deg, sun_visible):
        if e < DARK_ELEVATION_DEG:
            out.append("too_dark")
        elif v and e > 0 and c < CLEAR_COVER:
            out.append("sun_only")
        else:
            out.append("ok")
    return out


def write_demo_site(root: str | os.PathLike, *, days: float = 2.0, interval_s: float = 1200.0,
                    seed: int = 2004, start_utc: str = "2026-06-20T00:00:00+00:00",
                    latitude_deg: float = 47.3769, longitude_deg: float = 8.5417,
                    north_heading_deg: float = 0.0, sky_size: int = 128, sky_map_height: int = 64,
                    city_height: int = 60, city_width: int = 80, city_format: str = "exr",
                    sky_exposure_times_s: tuple[float, ...] = (5e-4, 5e-3, 5e-2, 0.5),
                    sky_clock_error_s: float = 17.3, city_clock_error_s: float = -66.1,
                    jitter_s: float = 4.0, drop_fraction: float = 0.03,
                    clear_spans_h: tuple[tuple[float, float], ...] = ((28.0, 34.0),),
                    sky_timezone: str = "UTC", city_timezone: str = "UTC",
                    city_noise: float = 0.01, cover_range: tuple[float, float] = (0.0, 1.0),
                    scene_blocks: int | None = None,
                    scene_kind_weights: tuple[float, ...] | None = None) -> DemoTruth:
    """Write a synthetic site's inbox under ``root`` and return (and write) its truth.

    Parameters
    ----------
    root : inbox folder (created; ``sky/``, ``city/`` and ``truth.json`` go inside).
    days, interval_s : length of the sequence and the true shot interval (seconds).
    seed : seeds everything (sky, clouds, noise, clocks, drops, scene).
    start_utc : ISO time of the first shot (true UTC).
    latitude_deg, longitude_deg, north_heading_deg : the site and the world +z bearing.
    sky_size : probe image side, pixels (sphere radius 0.45 of it, perspective, 16 deg FOV).
    sky_map_height : lat-long height of the rendered sky (and of the city's transport).
    city_height, city_width : city image size, pixels.
    city_format : "exr" (linear float) or "bracket" (16-bit TIFF brackets).
    sky_exposure_times_s : the sky camera's bracket.
    sky_clock_error_s, city_clock_error_s : constant clock errors (clock - true), seconds.
    jitter_s : uniform stamp jitter, +- seconds.
    drop_fraction : share of frames each camera loses.
    clear_spans_h : (from, to) hours after the start forced cloudless (sun-only spells).
    sky_timezone, city_timezone : IANA zones the cameras' EXIF DateTime is written in.
    city_noise : relative Gaussian noise of the city images.
    cover_range : (low, high) the weather's cloud cover (:func:`cloud_cover_series`, 0..1)
        mapped linearly onto this range before the clear spans: (0.05, 0.7) gives partly
        cloudy days whose sun lights the scene from many positions, which the fit needs to
        learn directional light; (0, 1) has long overcast spells.
    scene_blocks, scene_kind_weights : ``n_blocks`` and ``kind_weights`` of
        :func:`stages.synthetic.transport.make_scene` (default: its own).

    Returns
    -------
    DemoTruth
    """
    if city_format not in ("exr", "bracket"):
        raise ConfigError(f"demo.options.city_format: expected 'exr' or 'bracket', got {city_format!r}")
    if days <= 0 or interval_s <= 0:
        raise ConfigError(f"demo.options days/interval_s: expected > 0, got {days}, {interval_s}")
    zones = {"sky": ZoneInfo(sky_timezone), "city": ZoneInfo(city_timezone)}
    root = Path(root)
    t0 = datetime.fromisoformat(start_utc).astimezone(timezone.utc).timestamp()
    true = t0 + interval_s * np.arange(int(round(days * 86400 / interval_s)))

    low, high = _check_cover_range(cover_range)
    cover = low + (high - low) * cloud_cover_series(true, seed=seed)
    hours = (true - t0) / 3600.0
    for lo, hi in clear_spans_h:
        cover[(hours >= lo) & (hours < hi)] = 0.0
    log.info("demo: rendering %d skies at %dx%d", true.size, 2 * sky_map_height, sky_map_height)
    skies = sky_sequence(true, latitude_deg, longitude_deg, sky_map_height, seed=seed, cover=cover,
                         north_heading_deg=north_heading_deg)
    scene_args = {"height": city_height, "width": city_width, "map_height": sky_map_height,
                  "seed": seed + 1, **{k: v for k, v in (("n_blocks", scene_blocks),
                                                         ("kind_weights", scene_kind_weights))
                                       if v is not None}}
    scene = make_scene(**scene_args)
    city_images = scene.render(skies.maps)
    clocks = two_clocks(true, sky_error_s=sky_clock_error_s, city_error_s=city_clock_error_s,
                        jitter_s=jitter_s, drop_fraction=drop_fraction, seed=seed + 2)
    c = (sky_size - 1) / 2.0
    geometry = ProbeGeometry(centre_x=c, centre_y=c, radius=0.45 * sky_size, camera="perspective",
                             fov_deg=16.0, heading_deg=0.0, tilt_deg=0.0)
    sky_cam = BracketCamera(exposure_times=tuple(sky_exposure_times_s), bits=16)
    city_cam = BracketCamera(exposure_times=(0.01, 0.1, 1.0), bits=16)
    rng = np.random.default_rng(seed + 3)

    sky_files: dict[int, tuple[str, float]] = {}
    for i, stamp in zip(clocks.sky_index, clocks.sky_times):
        image, _ = render_probe(skies.maps[i], geometry, sky_size, seed=seed + 4)
        frames = expose_bracket(image, sky_cam, seed=seed + 1000 + int(i))
        day, stem = _stem("sky", stamp, zones["sky"])
        folder = root / "sky" / day
        folder.mkdir(parents=True, exist_ok=True)
        path = _write_bracket(folder, stem, "sky", frames, sky_cam.exposure_times, stamp, zones["sky"],
                              device_s=float(stamp - clocks.sky_times[0]))
        sky_files[int(i)] = (str(path.relative_to(root)), float(stamp))

    city_files: dict[int, tuple[str, float]] = {}
    for i, stamp in zip(clocks.city_index, clocks.city_times):
        img = city_images[i] * (1.0 + city_noise * rng.standard_normal(city_images[i].shape))
        img = np.maximum(img, 0.0).astype(np.float32)
        day, stem = _stem("city", stamp, zones["city"])
        folder = root / "city" / day
        folder.mkdir(parents=True, exist_ok=True)
        if city_format == "exr":
            dt, subsec = _exif_local(stamp, zones["city"])
            path = write_image(folder / f"{stem}.exr", img, attributes={
                "DateTime": dt, "Exif:SubsecTimeOriginal": subsec}, pixel_type="half")
        else:
            scale = 0.5 / max(float(np.percentile(img, 99.9)), 1e-6)  # auto-exposure of the city camera
            frames = expose_bracket(img * scale, city_cam, seed=seed + 5000 + int(i))
            path = _write_bracket(folder, stem, "city", frames, city_cam.exposure_times, stamp,
                                  zones["city"], device_s=float(stamp - clocks.city_times[0]))
        city_files[int(i)] = (str(path.relative_to(root)), float(stamp))

    elevation = np.rad2deg(skies.sun_elevation)
    labels = _labels(cover, elevation, skies.sun_visible)
    frames_out = tuple(DemoFrame(
        index=k, true_time_utc=datetime.fromtimestamp(t, tz=timezone.utc).isoformat(),
        true_time_s=float(t), cover=float(cover[k]), sun_elevation_deg=float(elevation[k]),
        label=labels[k], sky_file=sky_files.get(k, (None, None))[0], sky_stamp_s=sky_files.get(k, (None, None))[1],
        city_file=city_files.get(k, (None, None))[0], city_stamp_s=city_files.get(k, (None, None))[1])
        for k, t in enumerate(true))
    counts = {lab: labels.count(lab) for lab in ("ok", "sun_only", "too_dark", "broken")}
    truth = DemoTruth(
        seed=seed, offset_s=clocks.offset_s, sky_clock_error_s=sky_clock_error_s,
        city_clock_error_s=city_clock_error_s, jitter_s=jitter_s, interval_s=interval_s,
        start_utc=datetime.fromtimestamp(t0, tz=timezone.utc).isoformat(), latitude_deg=latitude_deg,
        longitude_deg=longitude_deg, north_heading_deg=north_heading_deg, sky_timezone=sky_timezone,
        city_timezone=city_timezone, probe=asdict(geometry) | {"size": sky_size},
        sky_exposure_times_s=tuple(float(t) for t in sky_exposure_times_s), frames=frames_out,
        class_counts=counts, kind_share=_kind_share(scene.kind),
        scene=jsonable(scene_args))
    atomic_write_text(root / TRUTH_FILE, truth.to_json())
    log.info("demo: %d sky and %d city captures in %s (offset %.1f s; %s; city pixels by "
             "transport kind %s: mirror and refraction are the hard part)", len(sky_files),
             len(city_files), root, truth.offset_s, counts, truth.kind_share)
    return truth


def demo_scene(truth: DemoTruth) -> TransportScene | None:
    """The demo city's exact transport, built again from its truth (None for a truth written
    before the scene was recorded)."""
    return make_scene(**truth.scene) if truth.scene else None


def read_demo_truth(root: str | os.PathLike) -> DemoTruth:
    """The :class:`DemoTruth` written by :func:`write_demo_site` into ``root``."""
    path = Path(root) / TRUTH_FILE
    try:
        return DemoTruth.from_json(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ConfigError(f"{path}: not a demo truth file ({exc})") from None
