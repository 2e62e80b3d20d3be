"""The site catalog: one SQLite file per site (WAL mode), the pipeline's memory.

It holds every capture (path, content hash, camera, timestamp, origin, size), every stage's
status per item (done / failed with reason / skipped, the hashes of its inputs and
parameters, the output file and its hash, the item's values: the ``classify`` stage's label
and measures among them, :meth:`Catalog.classifications`), the pairing decisions with the
clock-offset estimate, the run history with each run's resolved config, and the reflectance
field's state.

Writes happen in ``BEGIN IMMEDIATE`` transactions (:meth:`Catalog.transaction`), so a
process killed at any point leaves either all or none of an item's records; WAL
journaling keeps readers (``relume status``) working while a run writes. A catalog
locked longer than the busy timeout, a full disk or a damaged file raise
:class:`~pipeline.errors.CatalogError` with the file name and what to do.

The schema is versioned (table ``schema_version``); :data:`MIGRATIONS` lists the SQL
that takes a catalog from version ``i`` to ``i + 1``, applied on open.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import CatalogError, display_text

MIGRATIONS: tuple[str, ...] = (
    # version 1
    """
    CREATE TABLE captures (
        key TEXT PRIMARY KEY,             -- <camera>-<hash[:16]>
        camera TEXT NOT NULL,
        path TEXT NOT NULL,               -- the file ingest found (sidecar for a bracket)
        content_hash TEXT NOT NULL UNIQUE, -- sha256 over the capture's files
        kind TEXT NOT NULL,               -- 'hdr' | 'bracket' | 'image'
        timestamp_utc REAL,               -- POSIX seconds, camera clock; NULL if rejected
        time_source TEXT,                 -- metadata / sidecar / filename
        origin TEXT NOT NULL,             -- where it came from ('inbox', 'oak', ...)
        size INTEGER NOT NULL,            -- bytes over the capture's files
        ingested_at REAL NOT NULL,
        run_id INTEGER
    );
    CREATE INDEX captures_camera ON captures(camera, timestamp_utc);
    CREATE TABLE seen_files (
        path TEXT PRIMARY KEY,            -- every inbox file ingest committed to
        size INTEGER NOT NULL,
        mtime_ns INTEGER NOT NULL,
        capture_key TEXT,                 -- the capture it holds (a duplicate names the original)
        note TEXT NOT NULL                -- 'new' | 'duplicate' | 'rejected: <reason>'
    );
    CREATE TABLE stage_status (
        stage TEXT NOT NULL,
        item TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('done', 'failed', 'skipped')),
        reason TEXT,
        input_hash TEXT NOT NULL,
        params_hash TEXT NOT NULL,
        output_path TEXT,
        output_hash TEXT,
        vals TEXT,                        -- JSON of per-item numbers (saturation, means, ...)
        run_id INTEGER,
        updated_at REAL NOT NULL,
        PRIMARY KEY (stage, item)
    );
    CREATE TABLE classification (
        key TEXT PRIMARY KEY,
        label TEXT NOT NULL,
        reason TEXT NOT NULL,
        measures TEXT NOT NULL,           -- JSON
        params_hash TEXT NOT NULL
    );
    CREATE TABLE pairings (
        id INTEGER PRIMARY KEY,
        created REAL NOT NULL,
        run_id INTEGER,
        offset_s REAL NOT NULL,           -- add to sky camera times to get city camera times
        uncertainty_s REAL,
        source TEXT NOT NULL,             -- 'estimated' | 'override'
        input_hash TEXT NOT NULL,
        params_hash TEXT NOT NULL,
        details TEXT NOT NULL             -- JSON (estimator diagnostics)
    );
    CREATE TABLE pairs (
        pairing_id INTEGER NOT NULL REFERENCES pairings(id),
        sky_key TEXT NOT NULL,
        city_key TEXT NOT NULL,
        dt_s REAL NOT NULL,               -- residual after the offset correction
        PRIMARY KEY (pairing_id, sky_key)
    );
    CREATE TABLE unpaired (
        pairing_id INTEGER NOT NULL REFERENCES pairings(id),
        camera TEXT NOT NULL,
        key TEXT NOT NULL,
        PRIMARY KEY (pairing_id, key)
    );
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        command TEXT NOT NULL,
        started REAL NOT NULL,
        ended REAL,
        status TEXT NOT NULL,             -- 'running' | 'done' | 'failed' | 'interrupted' (killed)
        message TEXT,
        config TEXT NOT NULL,             -- the fully resolved config, JSON
        log_path TEXT
    );
    CREATE TABLE field_state (
        id INTEGER PRIMARY KEY,
        created REAL NOT NULL,
        run_id INTEGER,
        path TEXT NOT NULL,
        mode TEXT NOT NULL,               -- 'fit' | 'refine'
        n_pairs INTEGER NOT NULL,
        pair_keys TEXT NOT NULL,          -- JSON list of [sky_key, city_key] used
        input_hash TEXT NOT NULL,
        params_hash TEXT NOT NULL,
        vals TEXT NOT NULL                -- JSON (kernels, timings, training error)
    );
    """,
    # version 2: captures unique per (camera, content), not per content alone (a stray copy of a
    # city frame in the sky folder must not claim the city frame); the site's probe calibration.
    """
    CREATE TABLE captures_v2 (
        key TEXT PRIMARY KEY,
        camera TEXT NOT NULL,
        path TEXT NOT NULL,
        content_hash TEXT NOT NULL,
        kind TEXT NOT NULL,
        timestamp_utc REAL,
        time_source TEXT,
        origin TEXT NOT NULL,
        size INTEGER NOT NULL,
        ingested_at REAL NOT NULL,
        run_id INTEGER,
        UNIQUE (camera, content_hash)
    );
    INSERT INTO captures_v2 SELECT * FROM captures;
    DROP TABLE captures;
    ALTER TABLE captures_v2 RENAME TO captures;
    CREATE INDEX captures_camera ON captures(camera, timestamp_utc);
    CREATE INDEX captures_hash ON captures(content_hash);
    CREATE TABLE calibration (
        id INTEGER PRIMARY KEY,
        created REAL NOT NULL,
        run_id INTEGER,
        image_width INTEGER NOT NULL,     -- probe image size the circle is for
        image_height INTEGER NOT NULL,
        centre_x REAL NOT NULL,           -- pixels, OpenCV convention
        centre_y REAL NOT NULL,
        radius REAL NOT NULL,
        confidence REAL NOT NULL,         -- 0..1 (stages.unwrap_detect)
        frames TEXT NOT NULL,             -- JSON list of the capture keys it came from
        input_hash TEXT NOT NULL,
        params_hash TEXT NOT NULL,
        details TEXT NOT NULL             -- JSON (per-frame checks, rim support, spread)
    );
    """,
    # version 3: a frame's class is stored once, in its classify stage record (vals: label and
    # measures, reason); the old records kept them flat beside the table: the frames are
    # classified again on the next run.
    """
    DROP TABLE classification;
    DELETE FROM stage_status WHERE stage = 'classify';
    """,
)

#: The stage whose records hold the sky frames' classes (:meth:`Catalog.classifications`).
CLASSIFY_STAGE = "classify"


@dataclass(frozen=True)
class CaptureRecord:
    """One capture as the catalog knows it (see table ``captures``)."""

    key: str
    camera: str
    path: str
    content_hash: str
    kind: str
    timestamp_utc: float | None
    time_source: str | None
    origin: str
    size: int


@dataclass(frozen=True)
class CalibrationRecord:
    """The site's probe calibration: the sphere's circle in the probe images."""

    id: int
    created: float
    image_width: int
    image_height: int
    centre_x: float
    centre_y: float
    radius: float
    confidence: float
    frames: list[str]
    input_hash: str
    params_hash: str
    details: dict[str, Any]


@dataclass(frozen=True)
class StageRecord:
    """The latest outcome of one stage on one item."""

    stage: str
    item: str
    status: str
    reason: str | None
    input_hash: str
    params_hash: str
    output_path: str | None
    output_hash: str | None
    values: dict[str, Any]


@dataclass(frozen=True)
class PairingRecord:
    """The latest pairing decision: clock offset and the one-to-one pairs."""

    id: int
    offset_s: float
    uncertainty_s: float | None
    source: str
    input_hash: str
    params_hash: str
    pairs: list[tuple[str, str, float]]
    unpaired: dict[str, list[str]]
    details: dict[str, Any]


@dataclass(frozen=True)
class FieldRecord:
    """The latest fitted field: where it is and what went into it."""

    id: int
    created: float
    path: str
    mode: str
    pair_keys: list[tuple[str, str]]
    input_hash: str
    params_hash: str
    values: dict[str, Any]


class Catalog:
    """A connection to one site's catalog; open it with :meth:`Catalog.open`."""

    def __init__(self, connection: sqlite3.Connection, path: Path, busy_timeout_s: float):
        self._conn = connection
        self.path = path
        self._busy_timeout_s = busy_timeout_s
        self._depth = 0

    # -- lifecycle -----------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike, *, busy_timeout_s: float = 30.0) -> Catalog:
        """Open (creating and migrating if needed) the catalog at ``path``.

        Raises
        ------
        CatalogError
            If the file is not a SQLite database, is from a newer relume, or stays
            locked longer than ``busy_timeout_s``.
        """
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            conn = sqlite3.connect(p, timeout=busy_timeout_s, isolation_level=None)
        except sqlite3.Error as exc:
            raise CatalogError(f"{p}: cannot open the catalog ({exc})") from exc
        conn.text_factory = display_text  # text that is not UTF-8 (a catalog edited by hand) reads escaped
        cat = cls(conn, p, busy_timeout_s)
        try:
            with cat._errors("opening"):
                conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
                mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if mode.lower() != "wal":
                    raise CatalogError(f"{p}: cannot switch the catalog to WAL mode (got {mode!r})")
                conn.execute("PRAGMA synchronous = FULL")
                conn.execute("PRAGMA foreign_keys = ON")
            cat._migrate()
        except BaseException:
            conn.close()
            raise
        return cat

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        with self._errors("reading the schema version"):
            row = self._conn.execute("SELECT version FROM schema_version").fetchone()
        return int(row[0])

    def _migrate(self) -> None:
        with self._errors("reading the schema version"):
            has_table = self._conn.execute(
                "SELECT 1 FROM sqlite_master WHERE name = 'schema_version'").fetchone()
            row = has_table and self._conn.execute("SELECT version FROM schema_version").fetchone()
        if row and int(row[0]) == len(MIGRATIONS):
            return  # current: no write transaction, so readers never wait for a busy writer
        with self.transaction():
            self._conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = self._conn.execute("SELECT version FROM schema_version").fetchone()
            if row is None:
                self._conn.execute("INSERT INTO schema_version VALUES (0)")
                version = 0
            else:
                version = int(row[0])
            if version > len(MIGRATIONS):
                raise CatalogError(
                    f"{self.path}: catalog schema version {version} is newer than this relume "
                    f"understands ({len(MIGRATIONS)}); upgrade relume")
            for v in range(version, len(MIGRATIONS)):
                for statement in _split_sql(MIGRATIONS[v]):
                    self._conn.execute(statement)
                self._conn.execute("UPDATE schema_version SET version = ?", (v + 1,))

    # -- transactions and errors ---------------------------------------------------

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """A write transaction (``BEGIN IMMEDIATE``); nested blocks join the outer one."""
        if self._depth:
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
            return
        with self._errors("starting a transaction"):
            self._conn.execute("BEGIN IMMEDIATE")
        self._depth = 1
        try:
            yield
        except BaseException:
            self._depth = 0
            with contextlib.suppress(sqlite3.Error):
                self._conn.execute("ROLLBACK")
            raise
        self._depth = 0
        with self._errors("committing"):
            self._conn.execute("COMMIT")

    @contextlib.contextmanager
    def _errors(self, doing: str) -> Iterator[None]:
        try:
            yield
        except sqlite3.OperationalError as exc:
            text = str(exc)
            if "locked" in text or "busy" in text:
                raise CatalogError(
                    f"{self.path}: catalog is locked by another process (waited "
                    f"{self._busy_timeout_s:g} s while {doing}); is another relume run active?"
                ) from exc
            if "full" in text:
                raise CatalogError(f"{self.path}: disk full while {doing}; free space and rerun") from exc
            raise CatalogError(f"{self.path}: SQLite error while {doing}: {text}") from exc
        except sqlite3.DatabaseError as exc:
            raise CatalogError(
                f"{self.path}: not a usable relume catalog ({exc}) while {doing}") from exc

    def _exec(self, sql: str, params: Sequence[Any] = (), *, doing: str) -> sqlite3.Cursor:
        with self._errors(doing):
            return self._conn.execute(sql, params)

    def _write(self, sql: str, params: Sequence[Any] = (), *, doing: str) -> sqlite3.Cursor:
        with self.transaction():
            return self._exec(sql, params, doing=doing)

    # -- captures ------------------------------------------------------------------

    def add_capture(self, rec: CaptureRecord, *, run_id: int | None = None) -> bool:
        """Insert a capture; False (and nothing written) if its camera has its content already."""
        with self.transaction():
            if self.capture_by_hash(rec.content_hash, camera=rec.camera) is not None:
                return False
            self._exec(
                "INSERT INTO captures VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (rec.key, rec.camera, rec.path, rec.content_hash, rec.kind, rec.timestamp_utc,
                 rec.time_source, rec.origin, rec.size, time.time(), run_id),
                doing=f"adding capture {rec.path}")
        return True

    def set_capture_time(self, key: str, timestamp_utc: float, time_source: str) -> None:
        """Set a capture's camera timestamp (POSIX seconds) and where it came from."""
        self._write("UPDATE captures SET timestamp_utc = ?, time_source = ? WHERE key = ?",
                    (float(timestamp_utc), time_source, key), doing=f"timestamping {key}")

    def capture_by_hash(self, content_hash: str, camera: str | None = None) -> CaptureRecord | None:
        """The capture with this content (of ``camera``; of any camera, first by key, if None)."""
        where, params = ("AND camera = ?", (content_hash, camera)) if camera else ("", (content_hash,))
        row = self._exec(f"SELECT {_CAPTURE_COLS} FROM captures WHERE content_hash = ? {where} "
                         "ORDER BY key LIMIT 1", params, doing="looking up a capture").fetchone()
        return CaptureRecord(*row) if row else None

    def captures_near(self, camera: str, timestamp_utc: float, within_s: float, *,
                      exclude: str | None = None) -> list[CaptureRecord]:
        """Captures of ``camera`` timestamped within ``within_s`` of ``timestamp_utc``."""
        rows = self._exec(
            f"SELECT {_CAPTURE_COLS} FROM captures WHERE camera = ? AND timestamp_utc BETWEEN ? AND ? "
            "AND key != ? ORDER BY key", (camera, timestamp_utc - within_s, timestamp_utc + within_s,
                                          exclude or ""), doing="looking up capture times").fetchall()
        return [CaptureRecord(*r) for r in rows]

    def capture(self, key: str) -> CaptureRecord | None:
        row = self._exec(f"SELECT {_CAPTURE_COLS} FROM captures WHERE key = ?", (key,),
                         doing="looking up a capture").fetchone()
        return CaptureRecord(*row) if row else None

    def captures(self, camera: str | None = None) -> list[CaptureRecord]:
        """Captures (of one camera), ordered by camera timestamp then key."""
        where, params = ("WHERE camera = ?", (camera,)) if camera else ("", ())
        rows = self._exec(
            f"SELECT {_CAPTURE_COLS} FROM captures {where} ORDER BY camera, timestamp_utc, key",
            params, doing="listing captures").fetchall()
        return [CaptureRecord(*r) for r in rows]

    def seen_file(self, path: str) -> tuple[int, int, str | None, str] | None:
        """``(size, mtime_ns, capture_key, note)`` of an inbox file ingest committed to."""
        return self._exec("SELECT size, mtime_ns, capture_key, note FROM seen_files WHERE path = ?",
                          (path,), doing="looking up a seen file").fetchone()

    def mark_seen(self, path: str, size: int, mtime_ns: int, capture_key: str | None,
                  note: str) -> None:
        self._write("INSERT OR REPLACE INTO seen_files VALUES (?,?,?,?,?)",
                    (path, size, mtime_ns, capture_key, note), doing=f"marking {path} seen")

    def rejected_files(self) -> list[tuple[str, str]]:
        """``(inbox path, reason)`` of every file ingest rejected (and that is still there)."""
        rows = self._exec("SELECT path, note FROM seen_files WHERE note LIKE 'rejected:%' ORDER BY path",
                          doing="listing rejected files").fetchall()
        return [(p, note.split(":", 1)[1].strip()) for p, note in rows]

    def forget_rejected(self, keep: set[str]) -> None:
        """Drop the rejections of files not in ``keep`` (gone, or taken since)."""
        with self.transaction():
            for path, _ in self.rejected_files():
                if path not in keep:
                    self._exec("DELETE FROM seen_files WHERE path = ? AND note LIKE 'rejected:%'",
                               (path,), doing="forgetting a rejection")

    def seen_counts(self) -> dict[str, int]:
        rows = self._exec("SELECT note, COUNT(*) FROM seen_files GROUP BY note",
                          doing="counting seen files").fetchall()
        out: dict[str, int] = {}
        for note, n in rows:
            kind = note.split(":", 1)[0]
            out[kind] = out.get(kind, 0) + n
        return out

    # -- stage status --------------------------------------------------------------

    def record_stage(self, stage: str, item: str, status: str, *, input_hash: str,
                     params_hash: str, output_path: str | None = None,
                     output_hash: str | None = None, reason: str | None = None,
                     values: dict[str, Any] | None = None, run_id: int | None = None) -> None:
        """Record (replace) the outcome of ``stage`` on ``item``; a ``reason`` quoting bytes
        that are not UTF-8 (a file's name or metadata) is stored with them escaped."""
        self._write(
            "INSERT OR REPLACE INTO stage_status VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (stage, item, status, None if reason is None else display_text(reason), input_hash, params_hash, output_path, output_hash,
             json.dumps(values or {}, sort_keys=True), run_id, time.time()),
            doing=f"recording {stage} of {item}")

    def stage_record(self, stage: str, item: str) -> StageRecord | None:
        row = self._exec(f"SELECT {_STAGE_COLS} FROM stage_status WHERE stage = ? AND item = ?",
                         (stage, item), doing=f"reading {stage} status").fetchone()
        return _stage_record(row) if row else None

    def stage_records(self, stage: str) -> dict[str, StageRecord]:
        rows = self._exec(f"SELECT {_STAGE_COLS} FROM stage_status WHERE stage = ? ORDER BY item",
                          (stage,), doing=f"reading {stage} status").fetchall()
        return {r[1]: _stage_record(r) for r in rows}

    def stage_counts(self) -> dict[str, dict[str, int]]:
        """``{stage: {status: count}}``."""
        rows = self._exec("SELECT stage, status, COUNT(*) FROM stage_status GROUP BY stage, status",
                          doing="counting stage status").fetchall()
        out: dict[str, dict[str, int]] = {}
        for stage, status, n in rows:
            out.setdefault(stage, {})[status] = n
        return out

    def failures(self) -> list[StageRecord]:
        rows = self._exec(f"SELECT {_STAGE_COLS} FROM stage_status WHERE status = 'failed' "
                          "ORDER BY stage, item", doing="listing failures").fetchall()
        return [_stage_record(r) for r in rows]

    # -- classification ------------------------------------------------------------

    def classifications(self) -> dict[str, tuple[str, str, dict[str, float]]]:
        """``{capture key: (label, reason, measures)}`` of every sky frame the ``classify``
        stage labelled (its ``done`` records: values ``{"label": ..., "measures": {...}}``)."""
        return {key: (rec.values["label"], rec.reason, rec.values["measures"])
                for key, rec in self.stage_records(CLASSIFY_STAGE).items() if rec.status == "done"}

    def class_counts(self) -> dict[str, int]:
        """``{label: frames}`` of :meth:`classifications`."""
        return dict(Counter(label for label, _, _ in self.classifications().values()))

    # -- pairing -------------------------------------------------------------------

    def save_pairing(self, *, offset_s: float, uncertainty_s: float | None, source: str,
                     pairs: Sequence[tuple[str, str, float]], unpaired: dict[str, Sequence[str]],
                     input_hash: str, params_hash: str, details: dict[str, Any],
                     run_id: int | None = None) -> int:
        """Store a new pairing decision (the latest one is the current one)."""
        with self.transaction():
            cur = self._exec(
                "INSERT INTO pairings (created, run_id, offset_s, uncertainty_s, source, "
                "input_hash, params_hash, details) VALUES (?,?,?,?,?,?,?,?)",
                (time.time(), run_id, float(offset_s),
                 None if uncertainty_s is None else float(uncertainty_s), source, input_hash,
                 params_hash, json.dumps(details, sort_keys=True)), doing="saving the pairing")
            pid = int(cur.lastrowid)
            with self._errors("saving pairs"):
                self._conn.executemany("INSERT INTO pairs VALUES (?,?,?,?)",
                                       [(pid, s, c, float(dt)) for s, c, dt in pairs])
                self._conn.executemany(
                    "INSERT INTO unpaired VALUES (?,?,?)",
                    [(pid, cam, k) for cam, keys in unpaired.items() for k in keys])
        return pid

    def latest_pairing(self) -> PairingRecord | None:
        row = self._exec("SELECT id, offset_s, uncertainty_s, source, input_hash, params_hash, "
                         "details FROM pairings ORDER BY id DESC LIMIT 1",
                         doing="reading the pairing").fetchone()
        if row is None:
            return None
        pid = row[0]
        pairs = self._exec("SELECT sky_key, city_key, dt_s FROM pairs WHERE pairing_id = ? "
                           "ORDER BY sky_key", (pid,), doing="reading pairs").fetchall()
        unpaired: dict[str, list[str]] = {}
        for cam, key in self._exec("SELECT camera, key FROM unpaired WHERE pairing_id = ? "
                                   "ORDER BY key", (pid,), doing="reading pairs").fetchall():
            unpaired.setdefault(cam, []).append(key)
        return PairingRecord(id=pid, offset_s=row[1], uncertainty_s=row[2], source=row[3],
                             input_hash=row[4], params_hash=row[5],
                             pairs=[tuple(p) for p in pairs], unpaired=unpaired,
                             details=json.loads(row[6]))

    # -- probe calibration -----------------------------------------------------------

    def save_calibration(self, *, image_size: tuple[int, int], circle: tuple[float, float, float],
                         confidence: float, frames: Sequence[str], input_hash: str, params_hash: str,
                         details: dict[str, Any], run_id: int | None = None) -> int:
        """Store the site's probe calibration (the latest one is the current one).

        ``image_size`` is (width, height) of the probe images, ``circle`` (cx, cy, r) pixels.
        """
        cur = self._write(
            "INSERT INTO calibration (created, run_id, image_width, image_height, centre_x, centre_y, "
            "radius, confidence, frames, input_hash, params_hash, details) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            (time.time(), run_id, int(image_size[0]), int(image_size[1]), *map(float, circle),
             float(confidence), json.dumps(list(frames)), input_hash, params_hash,
             json.dumps(details, sort_keys=True)), doing="saving the probe calibration")
        return int(cur.lastrowid)

    def latest_calibration(self) -> CalibrationRecord | None:
        row = self._exec("SELECT id, created, image_width, image_height, centre_x, centre_y, radius, "
                         "confidence, frames, input_hash, params_hash, details FROM calibration "
                         "ORDER BY id DESC LIMIT 1", doing="reading the probe calibration").fetchone()
        if row is None:
            return None
        return CalibrationRecord(*row[:8], frames=json.loads(row[8]), input_hash=row[9],
                                 params_hash=row[10], details=json.loads(row[11]))

    # -- runs ----------------------------------------------------------------------

    def start_run(self, command: str, config: dict[str, Any]) -> int:
        """Record a new run (status 'running') with its resolved config; returns its id."""
        cur = self._write("INSERT INTO runs (command, started, status, config) VALUES (?,?,?,?)",
                          (command, time.time(), "running", json.dumps(config, sort_keys=True)),
                          doing="starting a run")
        return int(cur.lastrowid)

    def set_run_log(self, run_id: int, log_path: str) -> None:
        self._write("UPDATE runs SET log_path = ? WHERE id = ?", (log_path, run_id),
                    doing="recording the run's log file")

    def finish_run(self, run_id: int, status: str, message: str | None = None) -> None:
        self._write("UPDATE runs SET ended = ?, status = ?, message = ? WHERE id = ?",
                    (time.time(), status, message, run_id), doing="finishing a run")

    def mark_interrupted_runs(self) -> int:
        """Runs still 'running' when the pipeline lock is free were killed: mark them."""
        cur = self._write("UPDATE runs SET status = 'interrupted' WHERE status = 'running'",
                          doing="marking interrupted runs")
        return cur.rowcount

    def runs(self, limit: int = 10) -> list[dict[str, Any]]:
        rows = self._exec("SELECT id, command, started, ended, status, message, log_path FROM runs "
                          "ORDER BY id DESC LIMIT ?", (limit,), doing="listing runs").fetchall()
        names = ("id", "command", "started", "ended", "status", "message", "log_path")
        return [dict(zip(names, r)) for r in rows]

    def run_config(self, run_id: int) -> dict[str, Any]:
        row = self._exec("SELECT config FROM runs WHERE id = ?", (run_id,),
                         doing="reading a run's config").fetchone()
        if row is None:
            raise CatalogError(f"{self.path}: no run {run_id}")
        return json.loads(row[0])

    # -- field ---------------------------------------------------------------------

    def save_field_state(self, *, path: str, mode: str, pair_keys: Sequence[tuple[str, str]],
                         input_hash: str, params_hash: str, values: dict[str, Any],
                         run_id: int | None = None) -> int:
        cur = self._write(
            "INSERT INTO field_state (created, run_id, path, mode, n_pairs, pair_keys, input_hash, "
            "params_hash, vals) VALUES (?,?,?,?,?,?,?,?,?)",
            (time.time(), run_id, path, mode, len(pair_keys), json.dumps([list(p) for p in pair_keys]),
             input_hash, params_hash, json.dumps(values, sort_keys=True)),
            doing="saving the field state")
        return int(cur.lastrowid)

    def latest_field(self) -> FieldRecord | None:
        row = self._exec("SELECT id, created, path, mode, pair_keys, input_hash, params_hash, vals "
                         "FROM field_state ORDER BY id DESC LIMIT 1",
                         doing="reading the field state").fetchone()
        if row is None:
            return None
        return FieldRecord(id=row[0], created=row[1], path=row[2], mode=row[3],
                           pair_keys=[tuple(p) for p in json.loads(row[4])], input_hash=row[5],
                           params_hash=row[6], values=json.loads(row[7]))


_CAPTURE_COLS = "key, camera, path, content_hash, kind, timestamp_utc, time_source, origin, size"
_STAGE_COLS = ("stage, item, status, reason, input_hash, params_hash, output_path, output_hash, "
               "vals")


def _stage_record(row: tuple) -> StageRecord:
    return StageRecord(*row[:8], values=json.loads(row[8] or "{}"))


def _split_sql(script: str) -> list[str]:
    """Statements of a migration script (no semicolons inside our statements' literals)."""
    lines = [ln.split("--", 1)[0] for ln in script.splitlines()]
    return [s.strip() for s in "\n".join(lines).split(";") if s.strip()]
