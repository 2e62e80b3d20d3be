"""Ctrl-C at the start of a stage, then a rerun: the same results as an uninterrupted run
(issue 18: "SIGINT leaving nothing a rerun sees differently").

Each trial copies the tiny demo inbox into a fresh site and starts ``relume run --to fit``
in a subprocess in its own session with SIGINT at its default, as a terminal starts it;
in the middle of a stage (some of its items recorded in the catalog, or, for a stage of
one item, a line its runner logs while working on it) the whole process group gets SIGINT
(a terminal's Ctrl-C). The run must exit 130 without a traceback before that stage's
summary line, and a rerun to the end must leave the catalog and every output as the
uninterrupted run did: captures, stage outcomes with their input, parameter and output hashes, classes,
pairs, the clock offset, every HDR/unwrap/fill EXR's bytes, and the fitted field's arrays
files and recorded values (only run ids and times differ).
"""

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.catalog import Catalog
from pipeline.cli import EXIT_INTERRUPTED, main
from pipeline.digests import file_digest
from tests.test_kill_resume import _snapshot
from tiny_site import site_config, write_inbox

#: Where the Ctrl-C lands: (stage, items of it recorded first, or the log line after which).
#: hdr and unwrap: between items; fit: in its one item, the training stack written.
POINTS = (("hdr", 3), ("unwrap", 2), ("fit", "fit: training stack"))
#: Field values that are times of the run, not results.
TIMES = {"fit_seconds"}
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    return write_inbox(tmp_path_factory.mktemp("demo") / "inbox")


def _args(config: Path) -> list[str]:
    return ["run", str(config), "--to", "fit", "--no-progress"]


def _results(work: Path) -> dict:
    """What the run decided and wrote, without run ids and times."""
    snap = _snapshot(work)
    snap["stages"] = [row[:6] if row[0] == "fit" else row for row in snap["stages"]]  # the store's
    # digest covers its header's creation time; its arrays and values are compared below
    with Catalog.open(work / "catalog.sqlite") as cat:
        rec = cat.latest_field()
    store = Path(rec.path)
    header = json.loads((store / "header.json").read_text())
    for key in ("created_utc", "run_id"):  # when and by which run
        header["provenance"].pop(key)
    snap["field"] = (store.relative_to(work), rec.mode, rec.pair_keys, header,
                     {k: v for k, v in rec.values.items() if k not in TIMES})
    snap["store"] = {str(p.relative_to(store)): file_digest(p) for p in sorted(store.rglob("*"))
                     if p.is_file() and p.name != "header.json"}
    return snap


def _recorded(catalog: Path, stage: str) -> int:
    """Outcomes of ``stage`` in a running run's catalog (read-only; 0 before its schema)."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{catalog}?mode=ro", uri=True, timeout=1)) as con:
            return con.execute("SELECT COUNT(*) FROM stage_status WHERE stage = ?", (stage,)).fetchone()[0]
    except sqlite3.OperationalError:
        return 0


def _interrupt_at(config: Path, stage: str, when: int | str) -> str:
    """Run relume on ``config`` and press Ctrl-C in ``stage`` once ``when`` (a count of its
    recorded items, or a log line) is reached; its stderr."""
    catalog = config.parent / "work" / "catalog.sqlite"
    with subprocess.Popen([sys.executable, "-m", "pipeline.cli", *_args(config)], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, errors="backslashreplace",
                          start_new_session=True,  # its own group, as a terminal's foreground job
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) as proc:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if isinstance(when, str) and when in line:
                break
            if isinstance(when, int) and f"stage {stage}:" in line:
                while _recorded(catalog, stage) < when and proc.poll() is None:
                    time.sleep(0.002)
                break
        with contextlib.suppress(ProcessLookupError):  # ended first: the exit code says so
            os.killpg(proc.pid, signal.SIGINT)  # the terminal's Ctrl-C: to the whole group
        lines.append(proc.stderr.read())
        proc.wait(timeout=120)
    err = "".join(lines)
    assert proc.returncode == EXIT_INTERRUPTED, f"{stage}: exit {proc.returncode}\n{err[-3000:]}"
    return err


def test_ctrl_c_at_each_stage_then_rerun_matches_uninterrupted(tmp_path, inbox):
    ref = tmp_path / "reference"
    ref.mkdir()
    assert main(["-q", *_args(site_config(ref, inbox))]) == 0
    reference = _results(ref / "work")
    assert reference["pairs"] and reference["classes"]
    for stage, when in POINTS:
        folder = tmp_path / stage
        folder.mkdir()
        config = site_config(folder, inbox)
        err = _interrupt_at(config, stage, when)
        assert "Traceback" not in err, err[-3000:]
        assert f"INFO pipeline.graph: {stage}: " not in err, f"the run finished {stage} before Ctrl-C"
        assert main(["-q", *_args(config)]) == 0
        got = _results(folder / "work")
        assert got == reference, f"Ctrl-C at {stage}: " + ", ".join(
            k for k in reference if got.get(k) != reference[k])
