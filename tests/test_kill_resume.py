"""kill -9 at random points of `relume run`, then a rerun: the same results as an uninterrupted run.

Each trial copies the same tiny demo inbox into a fresh site, starts `relume run` in
a subprocess, kills it with SIGKILL once a random number (seeded) of item outcomes
have been committed (so at a random point of a random stage), reruns it to the end
and compares the catalog and every output file with an uninterrupted run:
captures, stage outcomes with their input/parameter/output hashes, classes, pairs
and clock offset. Lost items (in the reference, missing after the rerun) and
duplicated ones (extra rows or a capture cataloged twice) must both be zero.
"""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.digests import file_digest
from tiny_site import site_config, write_inbox

TRIALS = 3
#: Through pair: every per-capture stage plus the whole-set pairing (the fit's own
#: kill/resume is tested with pipeline.fitting in test_distributed.py).
LAST_STAGE = "pair"


@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    return write_inbox(tmp_path_factory.mktemp("demo") / "inbox")


def _site(folder: Path, inbox: Path, **sections) -> Path:
    return site_config(folder, inbox, **sections)


def _args(config: Path) -> list[str]:
    return ["-q", "run", str(config), "--to", LAST_STAGE, "--no-progress"]


def _run_here(config: Path) -> None:
    """An uninterrupted run in this process (saves the interpreter start-up)."""
    assert main(_args(config)) == 0


def _snapshot(work: Path) -> dict:
    """Everything a run decides, without run ids and times."""
    con = sqlite3.connect(work / "catalog.sqlite")
    try:
        captures = [(k, cam, str(Path(p).relative_to(work.parent)), h, t) for k, cam, p, h, t in
                    con.execute("SELECT key, camera, path, content_hash, timestamp_utc FROM captures "
                                "ORDER BY key")]
        stages = con.execute("SELECT stage, item, status, reason, input_hash, params_hash, output_hash "
                             "FROM stage_status ORDER BY stage, item").fetchall()
        classes = [(k, v["label"], json.dumps(v["measures"], sort_keys=True)) for k, v in
                   ((k, json.loads(vals)) for k, vals in con.execute(
                       "SELECT item, vals FROM stage_status WHERE stage = 'classify' AND status = 'done' "
                       "ORDER BY item"))]
        pid, offset = con.execute("SELECT id, offset_s FROM pairings ORDER BY id DESC LIMIT 1").fetchone()
        pairs = con.execute("SELECT sky_key, city_key, dt_s FROM pairs WHERE pairing_id = ? ORDER BY sky_key",
                            (pid,)).fetchall()
    finally:
        con.close()
    files = {str(p.relative_to(work)): file_digest(p) for sub in ("hdr", "unwrap", "fill")
             for p in sorted((work / sub).rglob("*.exr"))}
    return {"captures": captures, "stages": stages, "classes": classes, "offset": offset,
            "pairs": pairs, "files": files}


def _lost_and_duplicated(ref: dict, got: dict) -> tuple[int, int]:
    lost = dup = 0
    for key in ("captures", "stages", "classes", "pairs"):
        lost += len(set(ref[key]) - set(got[key]))
        dup += len(got[key]) - len(set(got[key])) + len(set(got[key]) - set(ref[key]))
    dup += len(got["captures"]) - len({c[2] for c in got["captures"]})  # one path, two captures
    return lost, dup


def test_kill_at_random_points_then_rerun_matches_uninterrupted(tmp_path, inbox):
    ref_dir = tmp_path / "reference"
    ref_dir.mkdir()
    ref_cfg = _site(ref_dir, inbox)
    _run_here(ref_cfg)
    reference = _snapshot(ref_dir / "work")
    assert reference["pairs"] and reference["classes"]

    rng = np.random.default_rng(2004)
    total = len(reference["stages"])
    totals = {"lost": 0, "duplicated": 0}
    for trial in range(TRIALS):
        folder = tmp_path / f"trial{trial}"
        folder.mkdir()
        cfg = _site(folder, inbox)
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *_args(cfg)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        target = int(rng.integers(1, total))  # kill once this many item outcomes are recorded
        done_at_kill = _wait_for_rows(folder / "work" / "catalog.sqlite", target, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert done_at_kill < total, f"trial {trial}: the run finished before the kill"
        _run_here(cfg)
        got = _snapshot(folder / "work")
        lost, dup = _lost_and_duplicated(reference, got)
        totals["lost"] += lost
        totals["duplicated"] += dup
        assert got == reference, f"trial {trial} (killed at {done_at_kill}/{total}): lost {lost}, dup {dup}"
    assert (totals["lost"], totals["duplicated"]) == (0, 0)


def _wait_for_rows(catalog: Path, target: int, proc: subprocess.Popen) -> int:
    """Poll the catalog (read-only, WAL) until ``target`` stage outcomes exist; return the count."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if catalog.exists():
            try:
                con = sqlite3.connect(f"file:{catalog}?mode=ro", uri=True, timeout=1)
                try:
                    n = con.execute("SELECT COUNT(*) FROM stage_status").fetchone()[0]
                finally:
                    con.close()
            except sqlite3.OperationalError:  # schema not created yet
                n = 0
            if n >= target:
                return n
        time.sleep(0.01)
    raise AssertionError(f"run ended (rc {proc.poll()}) before {target} outcomes were recorded")


def _field_arrays(work: Path):
    from pipeline.catalog import Catalog
    from pipeline.fieldstore import load_field

    with Catalog.open(work / "catalog.sqlite") as cat:
        rec = cat.latest_field()
    field, _ = load_field(rec.path)
    return rec, field


def test_kill_during_the_fit_then_rerun_gives_the_same_field(tmp_path, inbox):
    fit = {"model": "kernels", "kernels": 6, "tile_size": 4, "workers": 2, "holdout_pairs": 2}
    ref_dir, trial_dir = tmp_path / "reference", tmp_path / "trial"
    ref_dir.mkdir()
    trial_dir.mkdir()
    ref_cfg, cfg = _site(ref_dir, inbox, fit=fit), _site(trial_dir, inbox, fit=fit)
    assert main(["-q", "run", str(ref_cfg), "--to", "fit", "--no-progress"]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "-q", "run", str(cfg), "--to", "fit",
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tiles = trial_dir / "work" / "field"
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not any(tiles.glob("*/tiles/t*.npz")):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(list(tiles.glob("*/tiles/t*.npz")))
    assert 0 < n_before < 12, f"kill landed outside the fit ({n_before} of 12 tiles done)"
    assert main(["-q", "run", str(cfg), "--to", "fit", "--no-progress"]) == 0
    (ref, a), (got, b) = _field_arrays(ref_dir / "work"), _field_arrays(trial_dir / "work")
    assert got.pair_keys == ref.pair_keys and got.mode == ref.mode == "fit"
    for name in ("offsets", "rects", "weights"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # the recorded errors too, to the last bit (the workers' sums are added in block order);
    # only how the fit ran differs: its time and the tiles it found done
    how = {"fit_seconds", "reused_tiles"}
    assert got.values["reused_tiles"] > 0
    assert ({k: v for k, v in got.values.items() if k not in how}
            == {k: v for k, v in ref.values.items() if k not in how})
