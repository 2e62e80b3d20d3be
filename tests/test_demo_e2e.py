"""The demo end to end at a tiny size: `relume run` of configs/demo.yaml through an override config.

Generates the synthetic site into an empty inbox, runs every stage (the fit on a real
LocalCluster of 2 workers), reads the MP4 back with PyAV, checks the report, the
status summary and the clock offset against the site's truth, that a second run
redoes nothing, and that the raw captures were not touched.
"""

import hashlib
import json
from pathlib import Path

import av
import pytest
import yaml

from pipeline.cli import main
from pipeline.demo_site import read_demo_truth

REPO = Path(__file__).resolve().parents[1]
BAR_POSITIONS = 6
#: The recovered clock offset vs the demo's truth, seconds (stamps jitter by +-4 s).
OFFSET_TOLERANCE_S = 5.0


def _tiny(folder: Path) -> Path:
    override = {
        "include": str(REPO / "configs" / "demo.yaml"),
        "paths": {"inbox": "site/inbox", "work": "site/work"},
        "probe": {"latlong_height": 8, "sphere": {"centre_x": 23.5, "centre_y": 23.5, "radius": 21.6}},
        "pairing": {"n_bootstrap": 5, "offset_search_s": [-300, 300], "step_s": 2.0},
        "fit": {"kernels": 6, "tile_size": 8, "workers": 2, "holdout_pairs": 2},
        "render": {"batch_size": 4, "sequences": [
            {"kind": "bars", "name": "bars", "positions": BAR_POSITIONS},
            {"kind": "rotation", "name": "courtyard", "map": "courtyard", "steps": 3},
            {"kind": "heldout", "name": "heldout"}]},
        "export": {"fps": 6},
        "demo": {"seed": 5, "options": {"days": 0.5, "interval_s": 1800, "sky_size": 48,
                                        "sky_map_height": 8, "city_height": 12, "city_width": 16}},
    }
    path = folder / "tiny.yaml"
    path.write_text(yaml.safe_dump(override))
    return path


def _inbox_digest(inbox: Path) -> dict[str, str]:
    return {str(p.relative_to(inbox)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(inbox.rglob("*")) if p.is_file()}


@pytest.mark.slow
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
    assert len(frames) == BAR_POSITIONS
    assert float(stream.average_rate) == pytest.approx(6.0)

    report = json.loads((work / "export" / "report" / "report.json").read_text())
    assert report["clock_offset"]["offset_s"] == pytest.approx(
        read_demo_truth(tmp_path / "site" / "inbox").offset_s, abs=OFFSET_TOLERANCE_S)
    assert len(report["held_out"]["frames"]) == 2
    assert (work / "export" / "heldout_compare_00.png").is_file()

    inbox_before = _inbox_digest(tmp_path / "site" / "inbox")
    assert main(["run", str(config), "--no-progress"]) == 0
    again = capsys.readouterr().out
    assert all(" 0 done" in line for line in again.splitlines() if ": " in line and " done," in line)
    assert _inbox_digest(tmp_path / "site" / "inbox") == inbox_before

    assert main(["status", str(config)]) == 0
    status = capsys.readouterr().out
    assert "clock offset: city = sky" in status and "field: " in status and "classes: " in status
