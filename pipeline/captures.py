"""Captures in an inbox: find them, read their timestamps, load them as HDR radiance.

A capture (docs/FORMATS.md) is either a single HDR file (``.exr`` / ``.hdr``, linear
float) or an exposure bracket: frames plus a sidecar ``<stem>.bracket.json`` written
last (the commit marker; frames without a sidecar are never looked at)::

    {"format": "relume-bracket/1", "camera": "sky", "device_id": "..." | null,
     "time_utc": "2026-06-01T12:00:00.123+00:00" | null, "device_timestamp_s": 12.5 | null,
     "frames": [{"file": "<stem>_e0.tif", "exposure_time_s": 0.001, "iso": 100}, ...]}

Timestamp order (docs/CONVENTIONS.md): file metadata ``DateTime`` / ``DateTimeOriginal`` /
``Exif:DateTimeOriginal`` ("YYYY:MM:DD HH:MM:SS" camera-local; OpenEXR's ``capDate``
reads as ``DateTime``), in the offset the file states (OpenEXR ``utcOffset``, EXIF
``OffsetTimeOriginal``) or else the camera's configured time zone; then the sidecar's
``time_utc``; then a configured filename pattern (strptime, matched against the
stem, local camera time unless it has ``%z``); otherwise the capture is rejected.
File modification times are never used. Every problem is an :class:`ImageFileError`
naming the file.
"""

from __future__ import annotations

import errno
import fnmatch
import math
import os
import stat
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone as dt_timezone
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np

from pipeline import bounded
from pipeline.errors import ConfigError, ImageFileError, display_text
from pipeline.imageio import HDR_SUFFIXES, ImageInfo, read_image, read_info
from stages.errors import InputError
from stages.hdr import BracketParams, HdrMerge, merge_brackets

SIDECAR_SUFFIX = ".bracket.json"
SIDECAR_FORMAT = "relume-bracket/1"
METADATA_TIME_KEYS = ("DateTimeOriginal", "Exif:DateTimeOriginal", "DateTime")
_EXIF_TIME = "%Y:%m:%d %H:%M:%S"
_OFFSET_KEYS = ("Exif:OffsetTimeOriginal", "Exif:OffsetTime")
_SUBSEC_KEYS = ("Exif:SubsecTimeOriginal", "Exif:SubsecTime")
#: Largest capture file read (bytes): a bigger one is refused, never read.
MAX_FILE_BYTES = 2 << 30
#: Largest sidecar read (bytes) and deepest JSON nesting accepted in it.
MAX_SIDECAR_BYTES = 1 << 20
MAX_JSON_DEPTH = 8
#: Most exposures in one bracket.
MAX_BRACKET_FRAMES = 64
#: Largest exposure time (s), ISO and device timestamp (s, the OAK's clock since boot) of a sidecar.
MAX_EXPOSURE_S = 1e6
MAX_ISO = 1e7
MAX_DEVICE_TIMESTAMP_S = 1e10
#: The cameras a capture can belong to (config ``cameras``).
CAMERAS = ("sky", "city")
#: Radiance above this (any unit) is no measurement: a corrupt or uninitialised file.
MAX_RADIANCE = 1e20
#: Capture times before this year or more than :data:`MAX_FUTURE_S` ahead of the
#: machine's clock are impossible (an unset camera clock, a typo).
MIN_YEAR = 1990
MAX_FUTURE_S = 86400.0


@dataclass(frozen=True)
class BracketFrame:
    """One exposure of a bracket: file (absolute), exposure time in seconds, ISO (or None)."""

    file: Path
    exposure_time_s: float
    iso: float | None


@dataclass(frozen=True)
class Sidecar:
    """A parsed ``.bracket.json``."""

    path: Path
    camera: str | None
    device_id: str | None
    time_utc: datetime | None
    device_timestamp_s: float | None
    frames: tuple[BracketFrame, ...]


@dataclass(frozen=True)
class LoadedCapture:
    """A capture as linear HDR radiance.

    Attributes
    ----------
    path : the capture's main file (HDR file or sidecar).
    kind : "hdr" or "bracket".
    radiance : (H, W, 3) float32 linear radiance.
    saturated : (H, W) bool, clipped in every exposure (all False for HDR files).
    n_saturated, n_nonfinite : int counts (pixels).
    exposure_times_s : tuple of float (empty for HDR files).
    """

    path: Path
    kind: str
    radiance: np.ndarray
    saturated: np.ndarray
    n_saturated: int
    n_nonfinite: int
    exposure_times_s: tuple[float, ...]


def file_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be read as a capture file, or None for a regular file.

    Follows symlinks; names dangling and looping links, directories, FIFOs,
    devices and sockets, and files over :data:`MAX_FILE_BYTES`. Never opens the file.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return "dangling symlink" if os.path.islink(p) else "no such file"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "symlink loop"
        return f"cannot stat ({exc.strerror})"
    if stat.S_ISDIR(st.st_mode):
        return "a directory, not a file"
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode)
                or stat.S_ISBLK(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "special")
        return f"{kind}, not a regular file"
    if st.st_size > MAX_FILE_BYTES:
        return f"{st.st_size} bytes, over the {MAX_FILE_BYTES} byte limit of a capture file"
    return None


def check_file(path: str | os.PathLike) -> Path:
    """``path`` if it is a regular file within the size limit, else :class:`ImageFileError`."""
    problem = file_problem(path)
    if problem is not None:
        raise ImageFileError(f"{path}: {problem}")
    return Path(path)


def open_regular(path: str | os.PathLike, max_bytes: int = MAX_FILE_BYTES):
    """Open a regular file for binary reading without ever blocking on a FIFO or device
    (:func:`pipeline.bounded.open_regular`), saying first why a capture path is no file.

    Raises
    ------
    ImageFileError
        Not a regular file, missing, or larger than ``max_bytes``.
    """
    p = Path(path)
    problem = file_problem(p)
    if problem is not None:
        raise ImageFileError(f"{p}: {problem}")
    return bounded.open_regular(p, max_bytes, ImageFileError)


def is_utf8_name(path: str | os.PathLike) -> bool:
    """False for a file name holding bytes that are not UTF-8 (undecodable on this system)."""
    try:
        os.fspath(path).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


@dataclass
class InboxScan:
    """What :func:`scan_captures` found in a camera's folder.

    Attributes
    ----------
    captures : the capture files (HDR files and sidecars), sorted.
    rejected : ``(path, reason)`` of names matching a pattern that cannot be taken.
    unmatched : count of files matching no pattern, by lower-case extension.
    """

    captures: list[Path] = field(default_factory=list)
    rejected: list[tuple[Path, str]] = field(default_factory=list)
    unmatched: Counter = field(default_factory=Counter)


def matches(name: str, patterns: tuple[str, ...]) -> bool:
    """True when a file name matches one of the glob ``patterns``, ignoring case."""
    low = name.lower()
    return any(fnmatch.fnmatchcase(low, pat.lower()) for pat in patterns)


def scan_captures(folder: str | os.PathLike,
                  patterns: tuple[str, ...] = ("*.exr", "*.hdr", "*" + SIDECAR_SUFFIX), *,
                  ignore_suffixes: tuple[str, ...] = ()) -> InboxScan:
    """Walk ``folder`` (any depth, symlinked folders not followed, dot-names skipped).

    Names matching a pattern (case-insensitive) are captures when they are regular
    files with UTF-8 names; any other kind (directory, FIFO, device, dangling or
    looping symlink, oversized) is rejected with the reason. Frames named by a
    sidecar belong to that bracket. Names ending in ``ignore_suffixes`` (temporary
    files) are skipped; other names are counted by extension.
    """
    root = Path(folder)
    scan = InboxScan()
    found: list[Path] = []
    others: list[Path] = []
    ignore = tuple(s.lower() for s in ignore_suffixes)
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        base = Path(dirpath)
        for name in dirnames:  # a folder named like a capture is reported (and still walked)
            if matches(name, patterns) and not os.path.islink(base / name):
                scan.rejected.append((base / name, "a directory, not a file"))
        for name in filenames + [d for d in dirnames if os.path.islink(base / d)]:
            if name.startswith(".") or name.lower().endswith(ignore):
                continue
            p = base / name
            if not matches(name, patterns):
                others.append(p)
                continue
            problem = None if is_utf8_name(p) else "file name is not valid UTF-8"
            problem = problem or file_problem(p)
            if problem is None:
                found.append(p)
            else:
                scan.rejected.append((p, problem))
    found.sort()
    framed: set[Path] = set()
    for p in found:
        if is_sidecar(p):
            framed.update(capture_files(p)[1:])
    scan.captures = [p for p in found if p not in framed]
    scan.unmatched = Counter(p.suffix.lower() or "(none)" for p in others if p not in framed)
    scan.rejected.sort(key=lambda r: display_text(r[0]))
    return scan


def is_sidecar(path: str | os.PathLike) -> bool:
    """True for a bracket sidecar (``*.bracket.json``)."""
    return Path(path).name.lower().endswith(SIDECAR_SUFFIX)


def capture_kind(path: str | os.PathLike) -> str:
    """"bracket" for a sidecar, "hdr" for anything else (a single-file capture)."""
    return "bracket" if is_sidecar(path) else "hdr"


def capture_stem(path: str | os.PathLike) -> str:
    """The capture's name without suffixes (``sky_0001.bracket.json`` -> ``sky_0001``)."""
    p = Path(path)
    return p.name[: -len(SIDECAR_SUFFIX)] if is_sidecar(p) else p.stem


def find_captures(folder: str | os.PathLike,
                  patterns: tuple[str, ...] = ("*.exr", "*.hdr", "*" + SIDECAR_SUFFIX)) -> list[Path]:
    """Captures under ``folder`` (any depth), sorted; dot-files and frames of brackets excluded.

    A bracket is listed by its sidecar; an EXR frame named by a sidecar is part of
    that bracket, not a capture of its own. :func:`scan_captures` also says what
    was left out and why.
    """
    return scan_captures(folder, patterns).captures


def capture_files(path: str | os.PathLike) -> list[Path]:
    """Every file of a capture, main file first (sidecar, then its frames in order).

    An unreadable sidecar gives just ``[sidecar]``; reading it later raises the reason.
    """
    p = Path(path)
    if not is_sidecar(p):
        return [p]
    try:
        return [p] + [f.file for f in read_sidecar(p).frames]
    except ImageFileError:
        return [p]


def read_sidecar(path: str | os.PathLike) -> Sidecar:
    """Parse and check a bracket sidecar.

    Raises
    ------
    ImageFileError
        Missing/unparsable file, wrong format tag, no frames, a frame without a
        positive exposure time, or an unparsable ``time_utc``.
    """
    p = Path(path)
    if file_problem(p) == "no such file":
        raise ImageFileError(f"{p}: no such sidecar")
    try:
        data = bounded.read_json(p, MAX_SIDECAR_BYTES, MAX_JSON_DEPTH, ImageFileError)
    except ImageFileError as exc:
        raise ImageFileError(f"{p}: unreadable bracket sidecar ({exc}; at most {MAX_SIDECAR_BYTES} "
                             f"bytes, JSON nesting depth {MAX_JSON_DEPTH})") from None
    except OSError as exc:
        raise ImageFileError(f"{p}: unreadable bracket sidecar ({exc.strerror})") from None
    if not isinstance(data, dict) or data.get("format") != SIDECAR_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ImageFileError(f"{p}: expected a sidecar with format {SIDECAR_FORMAT!r}, got {_short(got)}")
    frames_in = data.get("frames")
    if not isinstance(frames_in, list) or not frames_in:
        raise ImageFileError(f"{p}: 'frames' must be a non-empty list of exposures")
    if len(frames_in) > MAX_BRACKET_FRAMES:
        raise ImageFileError(f"{p}: {len(frames_in)} frames, at most {MAX_BRACKET_FRAMES} expected")
    frames = []
    for i, f in enumerate(frames_in):
        if not isinstance(f, dict) or not isinstance(f.get("file"), str):
            raise ImageFileError(f"{p}: frames[{i}] needs a 'file' name, got {_short(f)}")
        frames.append(BracketFrame(
            file=_frame_path(p, i, f["file"]),
            exposure_time_s=_number(p, f"frames[{i}].exposure_time_s", f.get("exposure_time_s"),
                                    MAX_EXPOSURE_S),
            iso=_number(p, f"frames[{i}].iso", f.get("iso"), MAX_ISO, optional=True)))
    times = [f.exposure_time_s for f in frames]
    repeated = sorted({t for t in times if times.count(t) > 1})
    if repeated:
        raise ImageFileError(f"{p}: exposure time(s) {', '.join(f'{t:g} s' for t in repeated)} appear "
                             "more than once; a bracket needs distinct exposures")
    files = [f.file for f in frames]
    if len(set(files)) < len(files):
        raise ImageFileError(f"{p}: a frame file is listed more than once")
    time_utc = data.get("time_utc")
    when = None
    if time_utc is not None:
        try:
            when = datetime.fromisoformat(str(time_utc))
        except ValueError:
            raise ImageFileError(f"{p}: time_utc {time_utc!r} is not an ISO 8601 time") from None
        if when.tzinfo is None:
            raise ImageFileError(f"{p}: time_utc {time_utc!r} has no UTC offset (expected e.g. '+00:00')")
        when = when.astimezone(dt_timezone.utc)
    for key in ("camera", "device_id"):
        if not isinstance(data.get(key), (str, type(None))):
            raise ImageFileError(f"{p}: {key} must be a name (text) or null, got {_short(data[key])}")
    if data.get("camera") not in (None, *CAMERAS):
        raise ImageFileError(f"{p}: camera must be one of {', '.join(CAMERAS)} (or null), got "
                             f"{_short(data['camera'])}")
    return Sidecar(path=p, camera=data.get("camera"), device_id=data.get("device_id"), time_utc=when,
                   device_timestamp_s=_number(p, "device_timestamp_s", data.get("device_timestamp_s"),
                                              MAX_DEVICE_TIMESTAMP_S, optional=True, zero=True),
                   frames=tuple(frames))


def _number(path: Path, key: str, value: Any, high: float, *, optional: bool = False,
            zero: bool = False) -> float | None:
    """A sidecar's number at ``key``: finite, > 0 (>= 0 with ``zero``) and <= ``high``; None
    when absent and ``optional``; else :class:`ImageFileError` naming the file and key."""
    if value is None and optional:
        return None
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
          and (value >= 0 if zero else value > 0) and value <= high)
    if not ok:
        low = ">= 0" if zero else "> 0"
        raise ImageFileError(f"{path}: {key} must be a number {low} and at most {high:g}, got "
                             f"{_short(value)}")
    return float(value)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _frame_path(sidecar: Path, i: int, name: str) -> Path:
    """A frame's file: a plain name (or sub-path) inside the sidecar's folder, nothing else."""
    rel = Path(name)
    if (not name or rel.is_absolute() or ".." in rel.parts or "\0" in name
            or not is_utf8_name(name)):
        raise ImageFileError(f"{sidecar}: frames[{i}].file {_short(name)} must name a file in the "
                             f"sidecar's folder {sidecar.parent} (no absolute path, no '..')")
    target = sidecar.parent / rel
    try:
        inside = os.path.realpath(target).startswith(os.path.realpath(sidecar.parent) + os.sep)
    except (OSError, ValueError):
        inside = False
    if not inside:
        raise ImageFileError(f"{sidecar}: frames[{i}].file {_short(name)} leads outside the "
                             f"sidecar's folder {sidecar.parent} (a symlink?)")
    return target


def _zone(name: str) -> ZoneInfo:
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        raise ConfigError(f"timezone: unknown IANA time zone {name!r} (e.g. 'UTC', 'Europe/Zurich')") from None


def _parse_offset(text: str) -> dt_timezone | None:
    """EXIF OffsetTime "+02:00" as a fixed zone (None if unparsable)."""
    try:
        return datetime.strptime(text.strip().replace(":", ""), "%z").tzinfo  # type: ignore[return-value]
    except ValueError:
        return None


def metadata_time(info: ImageInfo, zone: ZoneInfo) -> tuple[datetime, str] | None:
    """The capture time in an image's metadata, as aware UTC (None if there is none).

    Raises
    ------
    ImageFileError
        If a time attribute is present but not "YYYY:MM:DD HH:MM:SS".
    """
    attrs = info.attributes
    for key in METADATA_TIME_KEYS:
        value = attrs.get(key)
        if not value:
            continue
        text = str(value).strip()
        try:
            local = datetime.strptime(text[:19], _EXIF_TIME)
        except ValueError:
            raise ImageFileError(f"{info.path}: metadata {key}={text!r} is not a time "
                                 f"'YYYY:MM:DD HH:MM:SS'") from None
        for sub_key in _SUBSEC_KEYS:
            sub = str(attrs.get(sub_key, "")).strip()
            if sub.isdigit():
                local += timedelta(seconds=float("0." + sub))
                break
        if "utcOffset" in attrs:  # OpenEXR: UTC = local time + utcOffset
            utc = local.replace(tzinfo=dt_timezone.utc) + timedelta(seconds=float(attrs["utcOffset"]))
            return utc, f"metadata:{key}+utcOffset"
        for off_key in _OFFSET_KEYS:
            tz = _parse_offset(str(attrs.get(off_key, "")))
            if tz is not None:
                return local.replace(tzinfo=tz).astimezone(dt_timezone.utc), f"metadata:{key}+{off_key}"
        return local.replace(tzinfo=zone).astimezone(dt_timezone.utc), f"metadata:{key}"
    return None


def filename_time(path: str | os.PathLike, pattern: str, zone: ZoneInfo) -> datetime | None:
    """Time encoded in the capture's stem by a strptime ``pattern`` (None if it does not match).

    The pattern must match the whole stem; local camera time unless it contains ``%z``.
    """
    stem = capture_stem(path)
    try:
        parsed = datetime.strptime(stem, pattern)
    except ValueError:
        return None
    if parsed.tzinfo is None:
        parsed = parsed.replace(tzinfo=zone)
    return parsed.astimezone(dt_timezone.utc)


def capture_time(path: str | os.PathLike, *, timezone: str = "UTC",
                 filename_pattern: str | None = None,
                 camera: str | None = None) -> tuple[datetime, str]:
    """The camera-clock time of a capture, as an aware UTC datetime, and where it came from.

    Parameters
    ----------
    path : the capture's main file (HDR file or sidecar).
    timezone : IANA zone of the camera clock, for local times without an offset.
    filename_pattern : strptime pattern for the stem, tried last.
    camera : the camera whose folder holds the capture; a sidecar naming another is refused.

    Returns
    -------
    (datetime in UTC, source) with source "metadata:<key>[+offset key]", "sidecar:time_utc"
    or "filename".

    Raises
    ------
    ImageFileError
        Unreadable file, unparsable metadata time, no timestamp at all, or a sidecar
        of another camera.
    """
    p = Path(path)
    zone = _zone(timezone)
    sidecar = read_sidecar(p) if is_sidecar(p) else None
    if sidecar is not None and camera is not None and sidecar.camera not in (None, camera):
        raise ImageFileError(f"{p}: the sidecar says camera {sidecar.camera!r}, but it is in the "
                             f"{camera} camera's folder; move it, or fix its camera")
    first = check_file(sidecar.frames[0].file if sidecar else p)
    info, _ = read_info(first)
    try:
        found = metadata_time(info, zone)
    except (OverflowError, ValueError, TypeError) as exc:  # year 1 less an offset, a bad utcOffset
        raise ImageFileError(f"{p}: metadata time out of range ({exc})") from None
    if found is not None:
        return _possible(p, *found)
    if sidecar is not None and sidecar.time_utc is not None:
        return _possible(p, sidecar.time_utc, "sidecar:time_utc")
    if filename_pattern:
        try:
            when = filename_time(p, filename_pattern, zone)
        except OverflowError as exc:
            raise ImageFileError(f"{p}: file-name time out of range ({exc})") from None
        if when is not None:
            return _possible(p, when, "filename")
    tried = "metadata " + "/".join(METADATA_TIME_KEYS) + (", sidecar time_utc" if sidecar else "")
    tried += f", filename pattern {filename_pattern!r}" if filename_pattern else ", no filename pattern set"
    raise ImageFileError(f"{p}: no timestamp (tried {tried}); file times are never used")


def _possible(path: Path, when: datetime, source: str) -> tuple[datetime, str]:
    """``(when, source)`` unless the time is impossible (before :data:`MIN_YEAR`, or more than
    :data:`MAX_FUTURE_S` ahead of this machine's clock)."""
    now = datetime.now(dt_timezone.utc)
    if when.year < MIN_YEAR or (when - now).total_seconds() > MAX_FUTURE_S:
        raise ImageFileError(f"{path}: capture time {when.isoformat()} ({source}) is impossible "
                             f"(before {MIN_YEAR} or in the future); is the camera clock set?")
    return when, source


def load_response(spec: str | os.PathLike | None, *, key: str = "response") -> np.ndarray | None:
    """The configured inverse response: None for "linear"/None, else a .npy or .csv curve.

    ``key`` is the config key path named in errors (e.g. ``cameras.city.response``).
    """
    if spec is None or str(spec) == "linear":
        return None
    p = Path(spec)
    try:
        curve = np.load(p) if p.suffix.lower() == ".npy" else np.loadtxt(p, delimiter=",", ndmin=1)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{key}: cannot read inverse response curve {p} ({exc})") from None
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim not in (1, 2) or (curve.ndim == 2 and curve.shape[1] != 3) or len(curve) < 2:
        raise ConfigError(f"{key}: {p} must hold a (K,) or (K, 3) curve, got shape {curve.shape}")
    return curve


def read_capture(path: str | os.PathLike, *, response: np.ndarray | None = None,
                 bracket: BracketParams = BracketParams()) -> LoadedCapture:
    """Load a capture as linear radiance: an HDR file as is, a bracket merged.

    Parameters
    ----------
    path : HDR file (``.exr``/``.hdr``) or bracket sidecar.
    response : inverse camera response for brackets (:func:`stages.hdr.merge_brackets`).
    bracket : settings of ``merge_brackets`` (the camera's ``bracket`` section).

    Raises
    ------
    ImageFileError
        Corrupt/truncated files, integer (8/16-bit) data where HDR was expected, a
        bracket exposure missing or of another size. NaN/inf pixels are not an
        error: they are counted in ``n_nonfinite`` for the stage to mask.
    """
    p = Path(path)
    if not is_sidecar(p):
        return _read_hdr(p)
    sidecar = read_sidecar(p)
    frames, times = [], []
    for i, frame in enumerate(sidecar.frames):
        problem = file_problem(frame.file)
        if problem is not None:
            what = "is missing" if problem == "no such file" else f"is {problem}"
            raise ImageFileError(f"{p}: bracket exposure {i} ({frame.file.name}, "
                                 f"{frame.exposure_time_s:g} s) {what}")
        pixels, info = read_image(frame.file, rgb=False)
        if info.channels != 3:
            raise ImageFileError(f"{frame.file}: {info.channels} channel(s) "
                                 f"({', '.join(info.channel_names)}); a bracket frame must be RGB")
        if frames and pixels.shape != frames[0].shape:
            raise ImageFileError(f"{frame.file}: size {pixels.shape[1]}x{pixels.shape[0]} differs from "
                                 f"the bracket's first exposure ({frames[0].shape[1]}x{frames[0].shape[0]})")
        _check_values(frame.file, pixels)
        frames.append(pixels)
        times.append(frame.exposure_time_s)
    try:
        merged: HdrMerge = merge_brackets(np.stack(frames), np.asarray(times), response=response,
                                          params=bracket)
    except InputError as exc:
        raise ImageFileError(f"{p}: cannot merge the bracket ({exc})") from None
    return LoadedCapture(path=p, kind="bracket", radiance=merged.radiance, saturated=merged.saturated,
                         n_saturated=merged.n_saturated, n_nonfinite=merged.n_nonfinite,
                         exposure_times_s=tuple(times))


def _check_values(path: Path, pixels: np.ndarray) -> None:
    """Refuse pixel values no camera records: negative, absurdly large, or all zero."""
    finite = pixels[np.isfinite(pixels)]
    if finite.size == 0:
        return  # every pixel NaN/inf: counted and failed by the caller
    low, high = float(finite.min()), float(finite.max())
    if low < 0:
        raise ImageFileError(f"{path}: {int((finite < 0).sum())} negative value(s) (lowest {low:.4g}); "
                             "radiance cannot be negative")
    if high > MAX_RADIANCE:
        raise ImageFileError(f"{path}: value(s) up to {high:.4g}, over {MAX_RADIANCE:g}: not a "
                             "measurement (corrupt or uninitialised data?)")
    if high == 0:
        raise ImageFileError(f"{path}: every pixel is 0 (lens cap, or an empty frame)")


def _read_hdr(p: Path) -> LoadedCapture:
    if p.suffix.lower() not in HDR_SUFFIXES:
        raise ImageFileError(f"{p}: a single-file capture must be HDR ({', '.join(HDR_SUFFIXES)}); "
                             f"for 8/16-bit frames write an exposure bracket with a sidecar")
    check_file(p)
    pixels, info = read_image(p, rgb=False)
    if not info.is_float:
        raise ImageFileError(f"{p}: holds {info.pixel_type} pixels where linear float HDR was expected")
    names = info.channel_names
    if info.format == "hdr" and info.channels == 3:
        rgb = pixels
    elif all(c in names for c in "RGB"):
        rgb = np.ascontiguousarray(pixels[..., [names.index(c) for c in "RGB"]])
    else:
        raise ImageFileError(f"{p}: channels {', '.join(names) or '(none)'}; an HDR capture needs R, G "
                             "and B (grey, XYZ or two-channel images are not RGB radiance)")
    _check_values(p, rgb)
    finite = np.isfinite(rgb).all(axis=-1)
    return LoadedCapture(path=p, kind="hdr", radiance=rgb, saturated=np.zeros(rgb.shape[:2], bool),
                         n_saturated=0, n_nonfinite=int((~finite).sum()), exposure_times_s=())
