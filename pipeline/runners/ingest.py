"""Runner of the ``ingest`` stage: catalog every complete capture in the inbox.

Two steps, each safe to interrupt:

1. **Discover.** Walk each camera's folder for files matching its patterns, ignoring
   dot-files, temporary suffixes (``ingest.temp_suffixes``) and files modified less
   than ``ingest.settle`` ago (still being written). A bracket is found by its sidecar
   (written last, the commit marker) and counts as complete when the sidecar and every
   frame it lists have settled (or, with frames still missing, once the sidecar is
   older than :data:`STUCK_BRACKET_S`: the hdr stage then fails it with the reason).
   Files whose size and mtime match what the catalog
   saw before are not read again; others are hashed (sha256 over the capture's files),
   and a content hash the catalog knows is a duplicate (recorded, not added). Each new
   capture is one transaction, so a kill loses nothing that was committed and never
   adds a capture twice; arrival order does not matter.
2. **Timestamp** (through :func:`~pipeline.runners.run_items`): each capture's camera
   time from its metadata, sidecar or filename pattern (:mod:`pipeline.captures`), in
   the camera's time zone; a capture without one fails with the reason. Changing a
   camera's time settings re-reads every capture of that camera.

Raw captures are only ever read.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pipeline import captures
from pipeline.catalog import CaptureRecord
from pipeline.runners import ItemResult, RunContext, StageSummary, WorkItem, hash_json, run_items

log = logging.getLogger(__name__)

STAGE = "ingest"
CAMERAS = ("sky", "city")
#: A bracket sidecar older than this with frames still missing is taken as it is, so that the
#: hdr stage fails it naming the missing exposure (``relume status`` lists it; a frame that
#: turns up later is used by ``relume run --retry-failed``).
STUCK_BRACKET_S = 3600.0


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
    pending, duplicates, added = 0, 0, 0
    for camera in CAMERAS:
        for cand in find_candidates(ctx, camera):
            outcome = discover(ctx, cand)
            pending += outcome == "pending"
            duplicates += outcome == "duplicate"
            added += outcome == "new"
    # Each camera's time settings are in its items' input hashes (see _timestamp_items).
    summary = run_items(ctx, STAGE, _timestamp_items(ctx), {"stage": STAGE},
                        lambda item: _timestamp(ctx, item))
    summary.note = f"{added} new, {duplicates} duplicate(s), {pending} still being written"
    return summary


# -- discovery -----------------------------------------------------------------------


def find_candidates(ctx: RunContext, camera: str) -> Iterator[Candidate]:
    """Captures of ``camera`` in the inbox (:func:`pipeline.captures.find_captures`), sorted,
    without temporary files; whether they have settled is checked by :func:`discover`."""
    cam = getattr(ctx.config.cameras, camera)
    folder = ctx.config.camera_folder(camera)
    if not folder.is_dir():
        log.warning("ingest: %s folder %s does not exist (yet)", camera, folder)
        return
    temp = tuple(s.lower() for s in ctx.config.ingest.temp_suffixes)
    for path in captures.find_captures(folder, cam.patterns):
        if not path.name.lower().endswith(temp):
            yield Candidate(camera=camera, path=path, files=tuple(captures.capture_files(path)),
                            kind=captures.capture_kind(path))


def discover(ctx: RunContext, cand: Candidate) -> str:
    """Catalog one candidate; returns 'new', 'duplicate', 'known' or 'pending'."""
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
    if seen is not None and (seen[0], seen[1]) == (main_size, main_mtime):
        return "known"
    digest = _content_hash(files)
    if _stats(files) != stats:  # changed while we read it: not complete after all
        return "pending"
    with ctx.catalog.transaction():
        existing = ctx.catalog.capture_by_hash(digest)
        if existing is not None:
            note = "known" if existing.path == str(cand.path) else "duplicate"
            ctx.catalog.mark_seen(str(cand.path), main_size, main_mtime, existing.key,
                                  "new" if note == "known" else "duplicate")
            if note == "duplicate":
                log.info("ingest: %s duplicates %s (same content)", cand.path, existing.path)
            return note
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
    """sha256 over the files' bytes, in the capture's own order (sidecar first)."""
    h = hashlib.sha256()
    for f in files:
        with open(f, "rb") as fh:
            h.update(hashlib.file_digest(fh, "sha256").digest())
    return h.hexdigest()


# -- timestamps ----------------------------------------------------------------------


def _time_params(ctx: RunContext) -> dict:
    cams = ctx.config.cameras
    return {c: {"timezone": getattr(cams, c).timezone,
                "filename_time_pattern": getattr(cams, c).filename_time_pattern} for c in CAMERAS}


def _timestamp_items(ctx: RunContext) -> list[WorkItem]:
    # Changing the sky's time zone re-reads only the sky captures.
    settings = _time_params(ctx)
    return [WorkItem(key=c.key, input_hash=hash_json([c.content_hash, settings[c.camera]]),
                     payload=c) for c in ctx.catalog.captures()]


def _timestamp(ctx: RunContext, item: WorkItem) -> ItemResult:
    cap: CaptureRecord = item.payload
    cam = getattr(ctx.config.cameras, cap.camera)
    when, source = captures.capture_time(Path(cap.path), timezone=cam.timezone,
                                         filename_pattern=cam.filename_time_pattern)
    posix = when.timestamp()

    def commit() -> None:
        ctx.catalog.set_capture_time(cap.key, posix, source)

    return ItemResult(values={"timestamp_utc": posix, "time_source": source}, commit=commit)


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

    for stale in inbox.parent.glob(f".{inbox.name}.writing*"):  # we hold the lock: a killed run's
        shutil.rmtree(stale, ignore_errors=True)
    staging = inbox.with_name(f".{inbox.name}.writing{os.getpid()}")
    log.info("demo: writing the synthetic site into %s", inbox)
    write_demo_site(staging, seed=demo.seed, **demo.options)
    if inbox.exists():
        inbox.rmdir()  # empty (checked above)
    os.replace(staging, inbox)
