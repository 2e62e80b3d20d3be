"""Reruns after the facts behind earlier outputs change: a capture re-timed, inputs deleted.

A tiny demo site: a new camera time zone must reach every stage file through the rerun
(hdr, unwrap and fill carry the capture time), and an export whose training pairs'
images are gone must still write its report, saying what is missing.
"""

import datetime as dt
import json
import shutil
from pathlib import Path

import pytest
import yaml

from pipeline.artefacts import read_hdr_frame, read_sky_map
from pipeline.catalog import Catalog
from pipeline.cli import main
from tiny_site import site_config, write_inbox

@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    return write_inbox(tmp_path_factory.mktemp("demo") / "inbox")


def _site(folder: Path, inbox: Path, model: str = "smooth") -> Path:
    return site_config(
        folder, inbox,
        fit={"model": model, "kernels": 6, "tile_size": 8, "workers": 1, "holdout_pairs": 2},
        render={"batch_size": 4, "sequences": [{"kind": "bars", "name": "bars", "positions": 2}]})


def _run(config: Path, *args: str) -> int:
    return main(["-q", "run", str(config), "--no-progress", *args])


def test_a_new_time_zone_reaches_the_hdr_unwrap_and_fill_files(tmp_path, inbox):
    config = _site(tmp_path, inbox)
    assert _run(config, "--to", "fill") == 0
    data = yaml.safe_load(config.read_text())
    data["cameras"] = {"sky": {"timezone": "Europe/Zurich"}}  # CEST: every sky time 2 h earlier
    config.write_text(yaml.safe_dump(data))
    assert _run(config, "--to", "fill") == 0
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        captures = cat.captures("sky")
        records = {stage: cat.stage_records(stage) for stage in ("hdr", "unwrap", "fill")}
    assert captures
    for cap in captures:
        when = dt.datetime.fromtimestamp(cap.timestamp_utc, dt.UTC).replace(microsecond=0)
        assert read_hdr_frame(records["hdr"][cap.key].output_path).time == when
        assert read_sky_map(records["unwrap"][cap.key].output_path).time == when
        assert read_sky_map(records["fill"][cap.key].output_path).time == when


@pytest.mark.parametrize("model, kept, dropped", [("smooth", "light energy", "transport"),
                                                  ("kernels", "kernels per pixel", "Figure 8")])
def test_an_export_whose_training_images_are_gone_still_writes_its_report(tmp_path, inbox, model,
                                                                          kept, dropped):
    config = _site(tmp_path, inbox, model)
    assert _run(config) == 0
    work = tmp_path / "work"
    for path in (work / "fill").glob("*.exr"):  # the records stay: `--only export` may run
        path.unlink()
    shutil.rmtree(work / "export" / "report")
    assert _run(config, "--only", "export") == 0
    assert (work / "export" / "report" / "report.html").is_file()
    sections = json.loads((work / "export" / "report" / "report.json").read_text())["sections"]
    figures = " | ".join(sections["figures"])  # no pictures of single pixels, no study
    assert kept in figures and dropped not in figures
    assert "training_curve" not in sections and sections["held_out"]["frames"]
    with Catalog.open(work / "catalog.sqlite") as cat:
        log = Path(cat.runs(limit=1)[0]["log_path"]).read_text()
    assert "none of the field's" in log and "training pairs" in log and str(work / "fill") in log
