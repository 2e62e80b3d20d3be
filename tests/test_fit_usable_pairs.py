"""fit.usable_pairs: one city frame of another size is left out, not the whole fit (issue 11)."""

import logging

import yaml

from pipeline.catalog import Catalog, CaptureRecord
from pipeline.config import load_config
from pipeline.runners import RunContext
from pipeline.runners.fit import usable_pairs
from pipeline.workdir import WorkDir


def test_an_odd_size_city_frame_is_left_out_with_a_warning(tmp_path, caplog):
    (tmp_path / "site.yaml").write_text(yaml.safe_dump({
        "site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
        "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
        "probe": {}}))
    config = load_config(tmp_path / "site.yaml")
    with Catalog.open(tmp_path / "catalog.sqlite") as cat:
        pairs = []
        for i in range(4):
            for cam in ("sky", "city"):
                cat.add_capture(CaptureRecord(key=f"{cam}-{i}", camera=cam, path=f"/in/{cam}/{i}.exr",
                                              content_hash=f"{cam}{i}", kind="hdr", timestamp_utc=60.0 * i,
                                              time_source="metadata", origin="inbox", size=1))
            size = {"width": 9, "height": 7} if i == 2 else {"width": 8, "height": 6}
            cat.record_stage("hdr", f"city-{i}", "done", input_hash="i", params_hash="p", values=size)
            cat.record_stage("fill", f"sky-{i}", "done", input_hash="i", params_hash="p")
            cat.set_classification(f"sky-{i}", "ok", "fine", {}, "p")
            pairs.append((f"sky-{i}", f"city-{i}", 0.0))
        cat.save_pairing(offset_s=0.0, uncertainty_s=None, source="override", pairs=pairs, unpaired={},
                         input_hash="i", params_hash="p", details={})
        ctx = RunContext(config=config, workdir=WorkDir(tmp_path / "work"), catalog=cat, run_id=None)
        with caplog.at_level(logging.WARNING):
            used = usable_pairs(ctx)
    assert used == [("sky-0", "city-0"), ("sky-1", "city-1"), ("sky-3", "city-3")]
    assert "/in/city/2.exr" in caplog.text and "8x6" in caplog.text


def test_the_overfit_warning_names_the_ratio_and_what_to_try():
    from pipeline.runners.fit import OVERFIT_RATIO, overfit_warning
    from stages.metrics import spread

    record = {"model": "kernels", "training_pairs": 20, "training_error": spread([0.05, 0.05]),
              "held_out_error": spread([0.05 * OVERFIT_RATIO * 1.1] * 4)}
    text = overfit_warning(record)
    assert f"{OVERFIT_RATIO * 1.1:.1f}x the training error" in text and "fewer kernels" in text
    assert overfit_warning({**record, "held_out_error": spread([0.05 * OVERFIT_RATIO])}) is None
    assert overfit_warning({**record, "held_out_error": spread([])}) is None
    assert "fit.smooth.lambdas" in overfit_warning({**record, "model": "smooth"})
