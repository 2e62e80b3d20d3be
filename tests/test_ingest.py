"""Ingest: half-written and temporary files, duplicates, out-of-order arrival, overlapping runs."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.commands.run import run_pipeline
from pipeline.config import load_config
from pipeline.graph import select
from pipeline.imageio import write_image

OLD = time.time() - 3600  # an mtime well past any settle time


def _site(tmp_path: Path, sky_patterns=("*.exr", "*.bracket.json"), **ingest) -> Path:
    data = {
        "site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
        "paths": {"inbox": "inbox", "work": "work"},
        "cameras": {"sky": {"patterns": list(sky_patterns)},
                    "city": {"patterns": ["*.exr", "*.bracket.json"],
                             "filename_time_pattern": "city_%Y%m%d_%H%M%S"}},
        "probe": {"camera": "orthographic"},
        "ingest": {"settle": "5s", "lock_timeout": "30s", **ingest},
    }
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _exr(path: Path, value: float, when: str | None, *, mtime: float | None = OLD) -> Path:
    """A tiny float EXR capture; ``when`` is its DateTime ("YYYY:MM:DD HH:MM:SS", UTC)."""
    # An empty DateTime stops OpenImageIO from stamping the time of writing.
    write_image(path, np.full((4, 6, 3), value, np.float32), attributes={"DateTime": when or ""})
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path


def _ingest(config_path: Path):
    config = load_config(config_path)
    outcome = run_pipeline(config, select(only="ingest"), command="test ingest", progress=False)
    return config, outcome.summaries[0]


def _catalog(config) -> Catalog:
    return Catalog.open(config.paths.work / "catalog.sqlite")


def test_new_captures_are_cataloged_once_with_their_times(tmp_path):
    cfg = _site(tmp_path)
    inbox = tmp_path / "inbox"
    _exr(inbox / "sky" / "a.exr", 1.0, "2026:06:01 12:00:00")
    _exr(inbox / "sky" / "day2" / "b.exr", 2.0, "2026:06:01 12:02:00")
    _exr(inbox / "city" / "city_20260601_120010.exr", 3.0, None)  # time from the file name
    config, summary = _ingest(cfg)
    assert (summary.done, summary.failed) == (3, 0)
    with _catalog(config) as cat:
        caps = {Path(c.path).name: c for c in cat.captures()}
        assert caps["a.exr"].timestamp_utc == pytest.approx(1780315200.0)
        assert cat.run_config(cat.runs()[0]["id"]) == config.resolved()  # the run's record
        assert caps["city_20260601_120010.exr"].time_source == "filename"
        assert caps["b.exr"].time_source.startswith("metadata")
    _, again = _ingest(cfg)
    assert (again.done, again.unchanged) == (0, 3) and again.note.startswith("0 new")


def test_unsettled_temporary_and_dot_files_are_ignored(tmp_path):
    cfg = _site(tmp_path, sky_patterns=["*.exr*"])
    sky = tmp_path / "inbox" / "sky"
    fresh = _exr(sky / "fresh.exr", 1.0, "2026:06:01 12:00:00", mtime=None)
    _exr(sky / "upload.exr", 1.0, "2026:06:01 12:04:00").rename(sky / "upload.exr.part")
    _exr(sky / ".hidden.exr", 1.0, "2026:06:01 12:06:00")
    _exr(sky / ".sync" / "x.exr", 1.0, "2026:06:01 12:08:00")
    config, summary = _ingest(cfg)
    assert summary.done == 0 and "1 still being written" in summary.note
    os.utime(fresh, (OLD, OLD))
    _, summary = _ingest(cfg)
    assert summary.done == 1
    with _catalog(config) as cat:
        assert [Path(c.path).name for c in cat.captures()] == ["fresh.exr"]


def test_duplicates_by_content_and_out_of_order_arrival(tmp_path):
    cfg = _site(tmp_path)
    sky = tmp_path / "inbox" / "sky"
    _exr(sky / "late.exr", 2.0, "2026:06:01 12:10:00")
    config, _ = _ingest(cfg)
    _exr(sky / "early.exr", 1.0, "2026:06:01 12:00:00")
    _exr(sky / "copy_of_late.exr", 2.0, "2026:06:01 12:10:00")
    _, summary = _ingest(cfg)
    assert summary.done == 1 and "1 duplicate" in summary.note
    with _catalog(config) as cat:
        assert [Path(c.path).name for c in cat.captures("sky")] == ["early.exr", "late.exr"]
        assert cat.seen_counts() == {"new": 2, "duplicate": 1}


def test_bracket_waits_for_its_frames_and_sidecar(tmp_path):
    cfg = _site(tmp_path)
    city = tmp_path / "inbox" / "city"
    _exr(city / "b_e0.exr", 0.1, "2026:06:01 12:00:00")
    config, summary = _ingest(cfg)  # frames without a sidecar are single EXR captures? no: pattern
    with _catalog(config) as cat:
        n_before = len(cat.captures())
    sidecar = city / "b.bracket.json"
    sidecar.write_text(json.dumps({"format": "relume-bracket/1", "camera": "city", "device_id": None,
                                   "time_utc": "2026-06-01T12:00:00+00:00", "device_timestamp_s": None,
                                   "frames": [{"file": "b_e0.exr", "exposure_time_s": 0.01},
                                              {"file": "b_e1.exr", "exposure_time_s": 0.04}]}))
    settled = time.time() - 60  # past the settle time, not yet STUCK_BRACKET_S (then it is taken)
    os.utime(sidecar, (settled, settled))
    _, summary = _ingest(cfg)
    assert "1 still being written" in summary.note  # b_e1.exr has not arrived
    _exr(city / "b_e1.exr", 0.4, "2026:06:01 12:00:00")
    _, summary = _ingest(cfg)
    with _catalog(config) as cat:
        brackets = [c for c in cat.captures() if c.kind == "bracket"]
        assert len(brackets) == 1 and brackets[0].path.endswith("b.bracket.json")
        assert len(cat.captures()) == n_before + 1


def test_capture_without_timestamp_fails_with_reason_and_others_go_on(tmp_path):
    cfg = _site(tmp_path)
    _exr(tmp_path / "inbox" / "sky" / "untimed.exr", 1.0, None)
    _exr(tmp_path / "inbox" / "sky" / "timed.exr", 2.0, "2026:06:01 12:00:00")
    config, summary = _ingest(cfg)
    assert (summary.done, summary.failed) == (1, 1)
    assert "no timestamp" in summary.failures[0][1] and "untimed.exr" in summary.failures[0][1]


def test_timezone_change_retimes_only_that_camera(tmp_path):
    cfg = _site(tmp_path)
    _exr(tmp_path / "inbox" / "sky" / "s.exr", 1.0, "2026:06:01 12:00:00")
    _exr(tmp_path / "inbox" / "city" / "city_20260601_120000.exr", 2.0, None)
    config, _ = _ingest(cfg)
    data = yaml.safe_load(cfg.read_text())
    data["cameras"]["sky"]["timezone"] = "Europe/Zurich"
    cfg.write_text(yaml.safe_dump(data))
    _, summary = _ingest(cfg)
    assert (summary.done, summary.unchanged) == (1, 1)
    with _catalog(config) as cat:
        assert cat.captures("sky")[0].timestamp_utc == pytest.approx(1780315200.0 - 7200)


def test_two_overlapping_ingest_processes_take_each_file_exactly_once(tmp_path):
    cfg = _site(tmp_path, settle="0s")
    n = 12
    for i in range(n):
        _exr(tmp_path / "inbox" / "sky" / f"s{i:02d}.exr", 1.0 + i, f"2026:06:01 12:{i:02d}:00")
    cmd = [sys.executable, "-m", "pipeline.cli", "ingest", str(cfg), "--no-progress"]  # summary: stdout
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    new = [int(re.search(r"\((\d+) new", out).group(1)) for out, _ in outs]
    assert sorted(new) == [0, n]
    config = load_config(cfg)
    with _catalog(config) as cat:
        caps = cat.captures()
        assert len(caps) == n and len({c.path for c in caps}) == n
        assert cat.stage_counts()["ingest"] == {"done": n}
        assert len({c.content_hash for c in caps}) == n


def test_watch_stops_cleanly_on_sigterm(tmp_path):
    cfg = _site(tmp_path, settle="0s", watch_interval="1h")
    _exr(tmp_path / "inbox" / "sky" / "s.exr", 1.0, "2026:06:01 12:00:00")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "-q", "watch", str(cfg),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    catalog = tmp_path / "work" / "catalog.sqlite"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until the first pass has finished
        if catalog.exists():
            with Catalog.open(catalog) as cat:
                if any(r["status"] == "done" for r in cat.runs()):
                    break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    with Catalog.open(catalog) as cat:
        assert len(cat.captures()) == 1 and cat.runs()[0]["status"] == "done"
