"""Runner of the ``ingest`` stage: catalog every complete capture in the inbox.

Two steps, each safe to interrupt:

1. **Discover.** Walk each camera's folder for files matching its patterns (ignoring
   case), ignoring dot-files, temporary suffixes (``ingest.temp_suffixes``) and files
   modified less than ``ingest.settle`` ago (still being written). Only regular
   files are opened (never FIFOs, devices or folders, even behind symlinks; reads are
   bounded); a name that matches but cannot be taken (dangling or looping link,
   folder, FIFO, undecodable name, unreadable file, a sidecar naming frames outside
   its folder, any error at all) is *rejected*: named by its inbox path in the run log
   and in ``relume status``, and the batch goes on. Files matching no pattern are
   counted by extension in the run log. A missing inbox is an error. A bracket is found by its sidecar
   (written last, the commit marker) and counts as complete when the sidecar and every
   frame it lists have settled (or, with frames still missing, once the sidecar is
   older than :data:`STUCK_BRACKET_S`: the hdr stage then fails it with the reason).
   Files whose size and mtime match what the catalog
   saw before are not read again; others are hashed (sha256 over the capture's files),
   and a content hash the catalog knows for the same camera is a duplicate (recorded,
   not added); the same content under the other camera is added and reported (a stray
   copy must not claim the other camera's frame). Each new
   capture is one transaction, so a kill loses nothing that was committed and never
   adds a capture twice; arrival order does not matter.
2. **Timestamp** (through :func:`~pipeline.runners.run_items`): each capture's camera
   time from its metadata, sidecar or filename pattern (:mod:`pipeline.captures`), in
   the camera's time zone; a capture without one fails with the reason. One capture per
   camera and time (within :data:`SAME_TIME_S`): of two, the one that reads whole is kept
   (of two alike, the smaller catalog key; never arrival order) and the other fails with a
   reason naming both files. Changing a camera's time settings re-reads every capture of
   that camera.

Raw captures are only ever read.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from pipeline import captures
from pipeline.atomic import atomic_directory
from pipeline.catalog import CaptureRecord
from pipeline.digests import files_digest
from pipeline.errors import CatalogError, ConfigError, ImageFileError, display_text
from pipeline.runners import ItemResult, RunContext, StageSummary, WorkItem, params_hash, run_items
from stages.errors import RelumeError

log = logging.getLogger(__name__)

STAGE = "ingest"
CAMERAS = captures.CAMERAS
#: A bracket sidecar older than this with frames still missing is taken as it is, so that the
#: hdr stage fails it naming the missing exposure (``relume status`` lists it; a frame that
#: turns up later is used by ``relume run --retry-failed``).
STUCK_BRACKET_S = 3600.0
#: OS errors that stop the run instead of rejecting one file (as in :func:`run_items`).
_STOP_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)
#: Two captures of one camera closer in time than this have "the same" timestamp (EXIF times
#: have whole seconds, so a bracket 0.5 s after a frame is the same moment).
SAME_TIME_S = 0.999
#: The stage's own parameters (hashed with each capture's camera settings).
_PARAMS = {"stage": STAGE}


@dataclass(frozen=True)
class Candidate:
    """A capture found in the inbox: its main file and every file it consists of."""

    camera: str
    path: Path
    files: tuple[Path, ...]
    kind: str


def run(ctx: RunContext) -> StageSummary:
    """Discover new captures, then timestamp every capture whose settings changed."""
    ensure_demo_inbox(ctx)
    check_inbox(ctx.config)
    outcomes: Counter = Counter()
    rejected: dict[str, tuple[Path, str]] = {}
    for camera in CAMERAS:
        scan = scan_camera(ctx, camera)
        for path, reason in scan.rejected:
            rejected[display_text(path)] = (path, reason)
        for path in scan.captures:
            try:
                outcomes[discover(ctx, candidate(camera, path))] += 1
            except CatalogError:
                raise
            except OSError as exc:
                if exc.errno in _STOP_ERRNOS:
                    raise
                rejected[display_text(path)] = (path, _reason(exc))
            except Exception as exc:  # noqa: BLE001 - one file never stops the batch
                rejected[display_text(path)] = (path, _reason(exc))
        if scan.unmatched:
            log.info("ingest: %d %s file(s) match no pattern (%s): %s", sum(scan.unmatched.values()),
                     camera, ", ".join(getattr(ctx.config.cameras, camera).patterns),
                     ", ".join(f"{ext} {n}" for ext, n in sorted(scan.unmatched.items())))
        outcomes["unmatched"] += sum(scan.unmatched.values())
    _record_rejected(ctx, rejected)
    # Each camera's time settings are in its items' input hashes (see _timestamp_items).
    summary = run_items(ctx, STAGE, _timestamp_items(ctx), _PARAMS,
                        lambda item: _timestamp(ctx, item))
    summary.note = (f"{outcomes['new']} new, {outcomes['duplicate']} duplicate(s), "
                    f"{outcomes['pending']} still being written, {len(rejected)} rejected, "
                    f"{outcomes['unmatched']} matching no pattern")
    return summary


def check_inbox(config) -> None:
    """ConfigError unless ``paths.inbox`` is a folder.

    Checked before a run touches the work folder (:func:`pipeline.commands.run.run_pipeline`,
    unless a demo config's writer is to make the inbox) and again by the stage.
    """
    inbox = config.paths.inbox
    if not inbox.is_dir():
        raise ConfigError(f"paths.inbox: {inbox} is not a folder (missing or a file); create it or "
                          "fix the config")


def _reason(exc: BaseException) -> str:
    text = str(exc) if isinstance(exc, (ImageFileError, CatalogError)) else f"{type(exc).__name__}: {exc}"
    return display_text(text) if not captures.is_utf8_name(text) else text


# -- discovery -----------------------------------------------------------------------


def scan_camera(ctx: RunContext, camera: str) -> captures.InboxScan:
    """Captures, rejected names and unmatched files of ``camera``'s folder
    (:func:`pipeline.captures.scan_captures`); an absent folder is warned about."""
    cam = getattr(ctx.config.cameras, camera)
    folder = ctx.config.camera_folder(camera)
    if not folder.is_dir():
        log.warning("ingest: %s folder %s does not exist (yet)", camera, folder)
        return captures.InboxScan()
    return captures.scan_captures(folder, cam.patterns, ignore_suffixes=ctx.config.ingest.temp_suffixes)


def candidate(camera: str, path: Path) -> Candidate:
    """The capture at ``path`` with every file it consists of."""
    return Candidate(camera=camera, path=path, files=tuple(captures.capture_files(path)),
                     kind=captures.capture_kind(path))


def _record_rejected(ctx: RunContext, rejected: dict[str, tuple[Path, str]]) -> None:
    """Record every rejected inbox file (warned about when new or changed); forget rejections
    of files that are gone or were taken since."""
    for shown, (path, reason) in sorted(rejected.items()):
        try:
            st = os.lstat(path)
            size, mtime = st.st_size, st.st_mtime_ns
        except OSError:
            size, mtime = 0, 0
        note = f"rejected: {reason}"
        seen = ctx.catalog.seen_file(shown)
        if seen is None or (seen[0], seen[1], seen[3]) != (size, mtime, note):
            log.warning("ingest: rejected %s: %s", shown, reason)
            ctx.catalog.mark_seen(shown, size, mtime, None, note)
    ctx.catalog.forget_rejected(keep=set(rejected))
    known = len(rejected)
    if known:
        log.info("ingest: %d inbox file(s) rejected (relume status lists them with reasons)", known)


def discover(ctx: RunContext, cand: Candidate) -> str:
    """Catalog one candidate; returns 'new', 'duplicate', 'known' or 'pending'.

    Raises
    ------
    ImageFileError
        A file of the capture is not a regular file (or over the size limit).
    """
    files = cand.files
    stats = _stats(files)
    if stats is None:
        if not _stuck(cand):
            return "pending"
        files = tuple(f for f in files if f.exists())
        stats = _stats(files)
        if stats is None:
            return "pending"
    if not _settled(stats, ctx.config.ingest.settle.total_seconds()):
        return "pending"
    main_size, main_mtime = stats[0]
    seen = ctx.catalog.seen_file(str(cand.path))
    if seen is not None and (seen[0], seen[1]) == (main_size, main_mtime) and \
            not seen[3].startswith("rejected"):
        return "known"
    digest = _content_hash(files)
    if _stats(files) != stats:  # changed while we read it: not complete after all
        return "pending"
    with ctx.catalog.transaction():
        existing = ctx.catalog.capture_by_hash(digest, camera=cand.camera)
        if existing is not None:
            note = "known" if existing.path == str(cand.path) else "duplicate"
            ctx.catalog.mark_seen(str(cand.path), main_size, main_mtime, existing.key,
                                  "new" if note == "known" else "duplicate")
            if note == "duplicate":
                log.info("ingest: %s duplicates %s (same content)", cand.path, existing.path)
            return note
        other = ctx.catalog.capture_by_hash(digest)
        if other is not None:
            log.warning("ingest: %s (%s) has the same content as %s capture %s: a stray copy? Both "
                        "are kept, each for its own camera", cand.path, cand.camera, other.camera,
                        other.path)
        key = f"{cand.camera}-{digest[:16]}"
        ctx.catalog.add_capture(CaptureRecord(
            key=key, camera=cand.camera, path=str(cand.path), content_hash=digest, kind=cand.kind,
            timestamp_utc=None, time_source=None, origin=ctx.config.ingest.origin,
            size=sum(s for s, _ in stats)), run_id=ctx.run_id)
        ctx.catalog.mark_seen(str(cand.path), main_size, main_mtime, key, "new")
    return "new"


def _stats(files: tuple[Path, ...]) -> list[tuple[int, int]] | None:
    """(size, mtime_ns) of every file, or None if one is missing (bracket not complete)."""
    out = []
    for f in files:
        try:
            st = f.stat()
        except FileNotFoundError:
            return None
        out.append((st.st_size, st.st_mtime_ns))
    return out


def _stuck(cand: Candidate) -> bool:
    """True for a bracket whose sidecar (written last) is old but whose frames are missing:
    it will not complete by itself."""
    try:
        age = time.time() - cand.path.stat().st_mtime
    except FileNotFoundError:
        return False
    if age <= STUCK_BRACKET_S:
        return False
    missing = [f.name for f in cand.files if not f.exists()]
    log.warning("ingest: %s lists missing frame(s) %s (sidecar %.0f min old); taken without them",
                cand.path, ", ".join(missing), age / 60)
    return True


def _settled(stats: list[tuple[int, int]], settle_s: float) -> bool:
    newest = max(m for _, m in stats) / 1e9
    return time.time() - newest >= settle_s


def _content_hash(files: tuple[Path, ...]) -> str:
    """sha256 over the files' bytes, in the capture's own order (sidecar first); only regular
    files within :data:`pipeline.captures.MAX_FILE_BYTES` are opened."""
    return files_digest(files, opener=captures.open_regular)


# -- timestamps ----------------------------------------------------------------------


def _time_params(ctx: RunContext) -> dict:
    cams = ctx.config.cameras
    return {c: {"timezone": getattr(cams, c).timezone,
                "filename_time_pattern": getattr(cams, c).filename_time_pattern} for c in CAMERAS}


def _timestamp_items(ctx: RunContext) -> list[WorkItem]:
    # Changing the sky's time zone re-reads only the sky captures.
    settings = _time_params(ctx)
    return [WorkItem(key=c.key, input_hash=c.content_hash, payload=c, params=settings[c.camera])
            for c in ctx.catalog.captures()]


def _timestamp(ctx: RunContext, item: WorkItem) -> ItemResult:
    """Time one capture; one capture per (camera, time): of two, the readable and complete one
    is kept, and the loser is recorded as failed naming both files."""
    cap: CaptureRecord = item.payload
    cam = getattr(ctx.config.cameras, cap.camera)
    when, source = captures.capture_time(Path(cap.path), timezone=cam.timezone,
                                         filename_pattern=cam.filename_time_pattern,
                                         camera=cap.camera)
    posix = when.timestamp()
    rival = _rival(ctx, cap, posix)
    lost = None
    if rival is not None:
        winner, loser, why = _same_time_winner(ctx, cap, rival)
        lost = (loser, f"{loser.path}: camera time {when.isoformat()} ({source}) is that of "
                       f"{winner.path}, which is kept: {why}")
        if loser is cap:
            raise ImageFileError(lost[1])

    def commit() -> None:
        ctx.catalog.set_capture_time(cap.key, posix, source)
        if lost is not None:
            loser, reason = lost
            log.warning("%s: %s failed: %s", STAGE, loser.key, reason)
            ctx.catalog.record_stage(STAGE, loser.key, "failed", input_hash=loser.content_hash,
                                     params_hash=params_hash(_PARAMS, item), reason=reason,
                                     run_id=ctx.run_id)

    return ItemResult(values={"timestamp_utc": posix, "time_source": source}, commit=commit)


def _rival(ctx: RunContext, cap: CaptureRecord, posix: float) -> CaptureRecord | None:
    """The timestamped capture of ``cap``'s camera at the same time (within :data:`SAME_TIME_S`)."""
    for other in ctx.catalog.captures_near(cap.camera, posix, SAME_TIME_S, exclude=cap.key):
        record = ctx.catalog.stage_record(STAGE, other.key)
        if record is not None and record.status == "done":
            return other
    return None


def _same_time_winner(ctx: RunContext, a: CaptureRecord,
                      b: CaptureRecord) -> tuple[CaptureRecord, CaptureRecord, str]:
    """``(winner, loser, why)`` of two captures of one camera at the same time: a capture that
    reads whole beats one that does not; of two alike, the smaller key (never arrival order)."""
    problems = {c.key: _unreadable(ctx, c) for c in (a, b)}
    if (problems[a.key] is None) != (problems[b.key] is None):
        winner, loser = (a, b) if problems[a.key] is None else (b, a)
        return winner, loser, f"this file is unreadable ({problems[loser.key]})"
    winner, loser = sorted((a, b), key=lambda c: c.key)
    state = "both read whole" if problems[a.key] is None else "neither reads whole"
    return winner, loser, (f"{state}; one capture per camera and time, the one of smaller "
                           f"catalog key ({winner.key}) is kept")


def _unreadable(ctx: RunContext, cap: CaptureRecord) -> str | None:
    """Why a capture does not read as whole HDR radiance (None if it does)."""
    try:
        captures.read_capture(Path(cap.path), bracket=ctx.params.bracket[cap.camera])
    except RelumeError as exc:
        return str(exc)
    return None


# -- the demo site -------------------------------------------------------------------


def ensure_demo_inbox(ctx: RunContext) -> None:
    """Write the synthetic demo site into an empty inbox when the config has a ``demo`` section.

    The site is written into a temporary sibling folder and renamed into place, so a
    kill never leaves half a demo inbox behind.
    """
    demo = ctx.config.demo
    inbox = ctx.config.paths.inbox
    if demo is None or (inbox.exists() and any(inbox.iterdir())):
        return
    from pipeline.demo_site import write_demo_site

    for stale in inbox.parent.glob(f".{inbox.name}.tmp*"):  # we hold the lock: a killed run's
        shutil.rmtree(stale, ignore_errors=True)
    log.info("demo: writing the synthetic site into %s", inbox)
    try:
        with atomic_directory(inbox) as staging:  # replaces the empty inbox checked above
            write_demo_site(staging, seed=demo.seed, **demo.options)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"demo.options: {exc}") from None

