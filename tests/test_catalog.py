"""The SQLite catalog: schema, dedupe, stage records, transactions, locks, damage."""

import sqlite3
import subprocess
import sys
import textwrap

import pytest

from pipeline.catalog import MIGRATIONS, Catalog, CaptureRecord
from pipeline.errors import CatalogError


def _capture(key="sky-00", h="h0", path="/in/sky/a.exr", t=1.0e9):
    return CaptureRecord(key=key, camera="sky", path=path, content_hash=h, kind="hdr",
                         timestamp_utc=t, time_source="metadata", origin="inbox", size=10)


@pytest.fixture
def catalog(tmp_path):
    with Catalog.open(tmp_path / "catalog.sqlite") as cat:
        yield cat


def test_new_catalog_is_wal_and_at_latest_schema(catalog):
    assert catalog.schema_version == len(MIGRATIONS)
    mode = sqlite3.connect(catalog.path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_reopen_keeps_data_and_version(tmp_path):
    path = tmp_path / "c.sqlite"
    with Catalog.open(path) as cat:
        assert cat.add_capture(_capture())
    with Catalog.open(path) as cat:
        assert cat.schema_version == len(MIGRATIONS)
        assert [c.key for c in cat.captures()] == ["sky-00"]


def test_duplicate_content_hash_is_not_added(catalog):
    assert catalog.add_capture(_capture())
    assert not catalog.add_capture(_capture(key="sky-01", path="/in/sky/copy.exr"))
    assert len(catalog.captures()) == 1
    assert catalog.capture_by_hash("h0").path == "/in/sky/a.exr"


def test_the_same_content_under_the_other_camera_is_its_own_capture(catalog):
    # A stray copy of a city frame in the sky folder must not claim the city frame (issue 11).
    assert catalog.add_capture(_capture())
    city = CaptureRecord(key="city-00", camera="city", path="/in/city/a.exr", content_hash="h0",
                         kind="hdr", timestamp_utc=1.0e9, time_source="metadata", origin="inbox", size=10)
    assert catalog.add_capture(city)
    assert catalog.capture_by_hash("h0", camera="city").key == "city-00"
    assert catalog.capture_by_hash("h0", camera="sky").key == "sky-00"


def test_a_version_1_catalog_migrates_keeping_its_captures(tmp_path):
    path = tmp_path / "v1.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript(MIGRATIONS[0] + "CREATE TABLE schema_version (version INTEGER NOT NULL);"
                       "INSERT INTO schema_version VALUES (1);")
    conn.execute("INSERT INTO captures VALUES ('sky-00','sky','/in/a.exr','h0','hdr',1.0,'m','inbox',"
                 "10,1.0,NULL)")
    conn.commit()
    conn.close()
    with Catalog.open(path) as cat:
        assert cat.schema_version == len(MIGRATIONS) == 3
        assert [c.key for c in cat.captures()] == ["sky-00"]
        assert cat.latest_calibration() is None
        cat.save_calibration(image_size=(256, 128), circle=(1.0, 2.0, 3.0), confidence=0.9,
                             frames=["sky-00"], input_hash="i", params_hash="p", details={"a": 1})
        cal = cat.latest_calibration()
        assert (cal.image_width, cal.image_height, cal.radius, cal.frames) == (256, 128, 3.0, ["sky-00"])


def test_a_version_2_catalog_keeps_classes_in_one_place_only(tmp_path):
    """Version 3 drops the classification table; the old classify records (flat values beside
    that table) go with it, so the next run classifies the frames again."""
    path = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript(MIGRATIONS[0] + MIGRATIONS[1] + "CREATE TABLE schema_version (version INTEGER "
                       "NOT NULL); INSERT INTO schema_version VALUES (2);")
    conn.execute("INSERT INTO classification VALUES ('sky-00', 'ok', 'fine', '{}', 'p')")
    for stage in ("classify", "fill"):
        conn.execute("INSERT INTO stage_status VALUES (?, 'sky-00', 'done', 'fine', 'i', 'p', NULL, NULL, "
                     "'{\"label\": \"ok\"}', NULL, 1.0)", (stage,))
    conn.commit()
    conn.close()
    with Catalog.open(path) as cat:
        assert cat.schema_version == len(MIGRATIONS) == 3
        assert cat.classifications() == {} and cat.stage_record("classify", "sky-00") is None
        assert cat.stage_record("fill", "sky-00").status == "done"
        tables = {r[0] for r in cat._conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert "classification" not in tables


def test_classes_are_the_classify_stage_records(catalog):
    """One store: the label, reason and measures are the classify record; a frame whose
    classification failed since has no class (the old table kept the stale label)."""
    for key, label in (("sky-00", "ok"), ("sky-01", "too_dark"), ("sky-02", "ok")):
        catalog.record_stage("classify", key, "done", input_hash="i", params_hash="p", reason=f"{label}: why",
                             values={"label": label, "measures": {"total_energy": 1.5}, "seconds": 0.1})
    assert catalog.classifications()["sky-01"] == ("too_dark", "too_dark: why", {"total_energy": 1.5})
    assert catalog.class_counts() == {"ok": 2, "too_dark": 1}
    catalog.record_stage("classify", "sky-02", "failed", input_hash="j", params_hash="p",
                         reason="ImageFileError: gone")
    assert sorted(catalog.classifications()) == ["sky-00", "sky-01"]
    assert catalog.class_counts() == {"ok": 1, "too_dark": 1}


def test_rejected_files_are_listed_and_forgotten(catalog):
    catalog.mark_seen("/in/sky/x.exr", 0, 0, None, "rejected: a FIFO, not a regular file")
    catalog.mark_seen("/in/sky/y.exr", 0, 0, None, "rejected: dangling symlink")
    assert catalog.rejected_files() == [("/in/sky/x.exr", "a FIFO, not a regular file"),
                                        ("/in/sky/y.exr", "dangling symlink")]
    catalog.forget_rejected(keep={"/in/sky/y.exr"})
    assert [p for p, _ in catalog.rejected_files()] == ["/in/sky/y.exr"]


def test_stage_record_round_trip_and_replace(catalog):
    catalog.record_stage("hdr", "sky-00", "failed", input_hash="i", params_hash="p",
                         reason="truncated file")
    catalog.record_stage("hdr", "sky-00", "done", input_hash="i2", params_hash="p",
                         output_path="/w/x.exr", output_hash="o", values={"n_saturated": 3})
    rec = catalog.stage_record("hdr", "sky-00")
    assert (rec.status, rec.input_hash, rec.output_hash, rec.values) == ("done", "i2", "o",
                                                                         {"n_saturated": 3})
    assert catalog.stage_counts() == {"hdr": {"done": 1}}
    assert catalog.failures() == []


def test_transaction_rolls_back_everything_on_error(catalog):
    with pytest.raises(RuntimeError), catalog.transaction():
        catalog.add_capture(_capture())
        catalog.record_stage("hdr", "sky-00", "done", input_hash="i", params_hash="p")
        raise RuntimeError("boom")
    assert catalog.captures() == []
    assert catalog.stage_record("hdr", "sky-00") is None


def test_pairing_and_field_state_round_trip(catalog):
    pid = catalog.save_pairing(offset_s=12.5, uncertainty_s=0.8, source="estimated",
                               pairs=[("sky-a", "city-a", 1.5), ("sky-b", "city-b", -0.5)],
                               unpaired={"sky": ["sky-c"], "city": []}, input_hash="i",
                               params_hash="p", details={"peak": 0.9})
    rec = catalog.latest_pairing()
    assert rec.id == pid and rec.offset_s == 12.5 and rec.pairs[0] == ("sky-a", "city-a", 1.5)
    assert rec.unpaired == {"sky": ["sky-c"]}
    catalog.save_field_state(path="/w/field", mode="fit", pair_keys=[("sky-a", "city-a")],
                             input_hash="i", params_hash="p", values={"kernels": 100})
    field = catalog.latest_field()
    assert field.pair_keys == [("sky-a", "city-a")] and field.values == {"kernels": 100}


def test_runs_record_config_and_interrupted_runs(catalog):
    rid = catalog.start_run("run x.yaml", {"site": {"name": "x"}})
    assert catalog.run_config(rid) == {"site": {"name": "x"}}
    assert catalog.mark_interrupted_runs() == 1
    assert catalog.runs()[0]["status"] == "interrupted"


def test_locked_catalog_raises_catalog_error(tmp_path):
    path = tmp_path / "c.sqlite"
    Catalog.open(path).close()
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        with pytest.raises(CatalogError, match="locked by another process"), \
                Catalog.open(path, busy_timeout_s=0.2) as cat:
            cat.add_capture(_capture())
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_not_a_database_raises_catalog_error(tmp_path):
    path = tmp_path / "c.sqlite"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(CatalogError, match="c.sqlite"):
        Catalog.open(path)


def test_newer_schema_raises_catalog_error(tmp_path):
    path = tmp_path / "c.sqlite"
    Catalog.open(path).close()
    con = sqlite3.connect(path)
    con.execute("UPDATE schema_version SET version = 99")
    con.commit()
    con.close()
    with pytest.raises(CatalogError, match="newer"):
        Catalog.open(path)


def test_kill_inside_a_transaction_leaves_no_partial_item(tmp_path):
    path = tmp_path / "c.sqlite"
    Catalog.open(path).close()
    script = textwrap.dedent(f"""
        import os, signal
        from pipeline.catalog import Catalog, CaptureRecord
        cat = Catalog.open({str(path)!r})
        with cat.transaction():
            cat.add_capture(CaptureRecord("sky-k", "sky", "/p", "hk", "hdr", 1.0, "metadata",
                                          "inbox", 1))
            cat.record_stage("ingest", "sky-k", "done", input_hash="i", params_hash="p")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9
    with Catalog.open(path) as cat:
        assert cat.captures() == [] and cat.stage_record("ingest", "sky-k") is None
        assert cat.add_capture(_capture(key="sky-k", h="hk"))


def test_text_that_is_not_utf8_is_stored_and_read_escaped(tmp_path):
    """Issue 18 item 7: a failure reason quoting a file's non-UTF-8 bytes (a lone surrogate
    in Python) is stored with them escaped, and a catalog whose text was edited to hold such
    bytes reads them escaped: no raw UnicodeEncodeError or "Could not decode" from SQLite."""
    path = tmp_path / "c.sqlite"
    with Catalog.open(path) as cat:
        cat.record_stage("hdr", "city-00", "failed", input_hash="i", params_hash="p",
                         reason="/in/city/a.exr: channels R, G, Q\udc80\udcfe")
        cat.record_stage("hdr", "city-01", "failed", input_hash="i", params_hash="p", reason="x")
    con = sqlite3.connect(path)
    con.execute("UPDATE stage_status SET reason = CAST(X'41ff42' AS TEXT) WHERE item = 'city-01'")
    con.commit()
    con.close()
    with Catalog.open(path) as cat:
        reasons = {r.item: r.reason for r in cat.failures()}
    assert reasons == {"city-00": "/in/city/a.exr: channels R, G, Q\\x80\\xfe", "city-01": "A\\xffB"}
