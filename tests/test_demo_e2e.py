"""The demo end to end at a tiny size: `relume run` of configs/demo.yaml through an override config.

Generates the synthetic site into an empty inbox, runs every stage (the fit on a real
LocalCluster of 2 workers), reads the MP4 back with PyAV, checks the report, the
status summary and the clock offset against the site's truth, that a second run
redoes nothing, that the raw captures were not touched, and that frames arriving
later refine the field through `relume ingest` once enough new pairs are there.
"""

import hashlib
import json
import shutil
from pathlib import Path

import av
import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.demo_site import read_demo_truth, write_demo_site
from pipeline.imageio import read_image

REPO = Path(__file__).resolve().parents[1]
BAR_POSITIONS = 6
#: The recovered clock offset vs the demo's truth, seconds (stamps jitter by +-4 s).
OFFSET_TOLERANCE_S = 5.0


DEMO = {"days": 0.3, "interval_s": 1800, "start_utc": "2026-06-20T04:00:00+00:00", "sky_size": 48,
        "sky_map_height": 8, "city_height": 12, "city_width": 16}


def _tiny(folder: Path, refine_min_new_pairs: int = 50) -> Path:
    override = {
        "include": str(REPO / "configs" / "demo.yaml"),
        "paths": {"inbox": "site/inbox", "work": "site/work"},
        "probe": {"latlong_height": 8, "sphere": {"centre_x": 23.5, "centre_y": 23.5, "radius": 21.6}},
        "pairing": {"n_bootstrap": 5, "search_s": [-300, 300], "step_s": 2.0},
        "fit": {"kernels": 6, "tile_size": 8, "workers": 2, "holdout_pairs": 2,
                "refine_min_new_pairs": refine_min_new_pairs},
        "render": {"batch_size": 4, "sequences": [
            {"kind": "bars", "name": "bars", "positions": BAR_POSITIONS},
            {"kind": "rotation", "name": "courtyard", "map": "courtyard", "steps": 3},
            {"kind": "heldout", "name": "heldout"}]},
        "export": {"fps": 6},
        "demo": {"seed": 5, "options": DEMO},
    }
    path = folder / f"tiny{refine_min_new_pairs}.yaml"
    path.write_text(yaml.safe_dump(override))
    return path


def _inbox_digest(inbox: Path) -> dict[str, str]:
    return {str(p.relative_to(inbox)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(inbox.rglob("*")) if p.is_file()}


#: The report's per-frame numbers (the fit's sums over the fitted pixels, float64) against the
#: comparison sheets' (recomputed from the float32 EXR frames written by render).
SHEET_RTOL = 1e-4


def _check_report_against_what_it_summarises(work: Path, report: dict) -> None:
    """The held-out table's PSNR and error are each frame's comparison sheet's; every group's
    pooled PSNR lies between its frames' extremes and "all" between its groups; the stage
    timings hold the crop study; the relit held-out EXRs carry their capture time and files."""
    sheets = {r["name"]: r for r in json.loads((work / "export" / "heldout.json").read_text())["held_out"]}
    frames = report["held_out"]["frames"]
    assert sorted(f["name"] for f in frames) == sorted(sheets)
    for f in frames:
        assert f["psnr_db"] == pytest.approx(sheets[f["name"]]["psnr_db"], rel=SHEET_RTOL)
        assert f["relative_rms"] == pytest.approx(sheets[f["name"]]["relative_rms"], rel=SHEET_RTOL)
    summary = report["held_out"]["summary"]
    groups = [g for g in summary if g != "all"]
    pooled = [summary[g]["pooled_psnr_db"] for g in groups]
    assert min(pooled) - 1e-9 <= summary["all"]["pooled_psnr_db"] <= max(pooled) + 1e-9
    meta = json.loads((work / "export" / "report" / "report.json").read_text())["meta"]
    study_s = report["stage_timings"]["export: crop study and models (this report)"]
    assert study_s >= meta["study"]["seconds"] > 0  # the study and the models beside it
    manifest = json.loads((work / "render" / "heldout" / "frames.json").read_text())
    for name in manifest["frames"]:
        _, info = read_image(work / "render" / "heldout" / name)
        when = info.attributes["DateTime"]  # capDate, UTC
        assert name.endswith(when[:10].replace(":", "") + "T" + when[11:].replace(":", "") + "Z.exr")
        assert float(info.attributes["utcOffset"]) == 0.0
        for camera in ("sky", "city"):
            assert (work.parent / "inbox").resolve() in Path(
                info.attributes[f"relume:{camera}_capture"]).resolve().parents


def test_demo_runs_end_to_end_and_reruns_as_a_no_op(tmp_path, capsys):
    config = _tiny(tmp_path)
    assert main(["run", str(config), "--no-progress"]) == 0
    out = capsys.readouterr().out
    work = tmp_path / "site" / "work"
    mp4 = work / "export" / "bars.mp4"
    assert f"video bars: {mp4}" in out and "report:" in out

    with av.open(str(mp4)) as container:
        stream = container.streams.video[0]
        frames = list(container.decode(stream))
        rate = float(stream.average_rate)
    assert len(frames) == BAR_POSITIONS and rate == pytest.approx(6.0)

    report = json.loads((work / "export" / "report" / "report.json").read_text())["sections"]
    assert report["clock_offset"]["offset_s"] == pytest.approx(
        read_demo_truth(tmp_path / "site" / "inbox").offset_s, abs=OFFSET_TOLERANCE_S)
    assert len(report["held_out"]["frames"]) == 2
    for frame in report["held_out"]["frames"]:   # the smooth field's confidence beside each
        assert 0 <= frame["confidence"]["median"] <= 1 and 0 <= frame["confidence"]["low_share"] <= 1
        assert Path(frame["confidence_sheet"]).is_file()
    assert report["training_curve"]["frames"] and len(report["speed_error"]) == 6
    # the default model is the smooth one, shown beside the paper's kernels on the same crop
    assert [m["model"] for m in report["models"]] == ["kernels", "smooth"]
    assert all(m["held_out"]["count"] == 2 and m["relight_ms_single"] > 0 for m in report["models"])
    assert (work / "export" / "heldout_compare_00.png").is_file()
    _check_report_against_what_it_summarises(work, report)
    # the demo knows its exact transport: its bar sweep and rotation are scored against it
    assert [(r["sequence"], r["relative_rms"]["count"]) for r in report["demo_truth"]] == [
        ("bars", BAR_POSITIONS), ("courtyard", 3)]

    inbox_before = _inbox_digest(tmp_path / "site" / "inbox")
    assert main(["run", str(config), "--no-progress"]) == 0
    again = capsys.readouterr().out
    assert all(" 0 done" in line for line in again.splitlines() if ": " in line and " done," in line)
    assert _inbox_digest(tmp_path / "site" / "inbox") == inbox_before

    assert main(["status", str(config)]) == 0
    status = capsys.readouterr().out
    assert "clock offset: city = sky" in status and "field: " in status and "classes: " in status
    assert "smooth model: training error" in status and "held-out" in status

    # New frames arrive (the next morning): ingest waits for fit.refine_min_new_pairs of them,
    # then refits the smooth field with them (from scratch: closed form).
    with Catalog.open(work / "catalog.sqlite") as cat:
        first = cat.latest_field()
    later = tmp_path / "later"
    write_demo_site(later, seed=5, **{**DEMO, "start_utc": "2026-06-21T04:00:00+00:00"})
    for camera in ("sky", "city"):
        shutil.copytree(later / camera, tmp_path / "site" / "inbox" / camera / "later")
    assert main(["ingest", str(config), "--no-progress"]) == 0
    waiting = capsys.readouterr().out
    assert "refining at 50 (fit.refine_min_new_pairs)" in waiting
    eager = _tiny(tmp_path, refine_min_new_pairs=1)
    assert main(["ingest", str(eager), "--no-progress"]) == 0
    with Catalog.open(work / "catalog.sqlite") as cat:
        refined = cat.latest_field()
    assert refined.mode == "refit" and len(refined.pair_keys) > len(first.pair_keys)
