"""fit.usable_pairs: one city frame of another size is left out, not the whole fit (issue 11);
a sky whose measured pixels are clipped never enters the fit (issue 13)."""

import logging

import numpy as np
import yaml

from pipeline.artefacts import SkyMap, write_sky_map
from pipeline.catalog import Catalog, CaptureRecord
from pipeline.config import load_config
from pipeline.runners import RunContext
from pipeline.runners import classify as classify_runner
from pipeline.runners.fit import usable_pairs
from pipeline.workdir import WorkDir
from stages.synthetic.sky import sky_sequence

NOON = 1.78e9 + 11.5 * 3600  # the sun ~60 degrees up over the site


def _site(tmp_path, **sections):
    (tmp_path / "site.yaml").write_text(yaml.safe_dump({
        "site": {"name": "t", "latitude_deg": 47.37, "longitude_deg": 8.54},
        "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
        "probe": {}, **sections}))
    return load_config(tmp_path / "site.yaml")


def _frames(cat, n, *, t0=0.0, city_size=lambda i: {"width": 8, "height": 6}):
    """n sky/city captures 60 s apart, paired one to one, the city frames done by hdr."""
    for i in range(n):
        for cam in ("sky", "city"):
            cat.add_capture(CaptureRecord(key=f"{cam}-{i}", camera=cam, path=f"/in/{cam}/{i}.exr",
                                          content_hash=f"{cam}{i}", kind="hdr", timestamp_utc=t0 + 60.0 * i,
                                          time_source="metadata", origin="inbox", size=1))
        cat.record_stage("hdr", f"city-{i}", "done", input_hash="i", params_hash="p", values=city_size(i))
    cat.save_pairing(offset_s=0.0, uncertainty_s=None, source="override",
                     pairs=[(f"sky-{i}", f"city-{i}", 0.0) for i in range(n)], unpaired={},
                     input_hash="i", params_hash="p", details={})


def test_an_odd_size_city_frame_is_left_out_with_a_warning(tmp_path, caplog):
    config = _site(tmp_path)
    with Catalog.open(tmp_path / "catalog.sqlite") as cat:
        _frames(cat, 4, city_size=lambda i: {"width": 9, "height": 7} if i == 2 else {"width": 8, "height": 6})
        for i in range(4):
            cat.record_stage("fill", f"sky-{i}", "done", input_hash="i", params_hash="p")
            cat.record_stage("classify", f"sky-{i}", "done", input_hash="i", params_hash="p", reason="fine",
                             values={"label": "ok", "measures": {"saturated_fraction": 0.0}})
        ctx = RunContext(config=config, workdir=WorkDir(tmp_path / "work"), catalog=cat, run_id=None)
        with caplog.at_level(logging.WARNING):
            used, left_out = usable_pairs(ctx)
    assert used == [("sky-0", "city-0"), ("sky-1", "city-1"), ("sky-3", "city-3")]
    assert left_out == {"clipped_sky": [], "odd_city_size": [["sky-2", "city-2"]]}
    assert "/in/city/2.exr" in caplog.text and "8x6" in caplog.text


def test_a_sky_with_a_clipped_sun_is_left_out_of_the_fit(tmp_path, caplog):
    """The saturation mask of a filled sky map reaches the fit: the classify runner reads it
    from the file (its measured share), and the pair whose sun is clipped is left out, named."""
    config = _site(tmp_path, classify={"check_sun": False})
    skies = sky_sequence(NOON + 60.0 * np.arange(4), 47.37, 8.54, 32, seed=3, cover=0.3)
    workdir = WorkDir(tmp_path / "work")
    with Catalog.open(tmp_path / "catalog.sqlite") as cat:
        _frames(cat, 4, t0=NOON)
        for i, radiance in enumerate(skies.maps):
            saturated = np.zeros(radiance.shape[:2], bool)
            if i == 1:  # the sun's pixels clipped at a tenth of the sky's peak
                lum = radiance.mean(axis=2)
                saturated = lum >= np.partition(lum.ravel(), -3)[-3]
                radiance = np.where(saturated[..., None], 0.1 * radiance.max(), radiance)
            sky = SkyMap(radiance=radiance.astype(np.float32), valid=np.ones(saturated.shape, bool),
                         saturated=saturated, time=None)
            path = write_sky_map(tmp_path / f"fill-{i}.exr", sky)
            cat.record_stage("fill", f"sky-{i}", "done", input_hash="i", params_hash="p",
                             output_path=str(path), output_hash=f"h{i}")
        ctx = RunContext(config=config, workdir=workdir, catalog=cat, run_id=None, progress=False)
        classify_runner.run(ctx)
        assert {k: v[0] for k, v in cat.classifications().items()} == {f"sky-{i}": "ok" for i in range(4)}
        with caplog.at_level(logging.WARNING):
            used, left_out = usable_pairs(ctx)
    assert used == [("sky-0", "city-0"), ("sky-2", "city-2"), ("sky-3", "city-3")]
    assert left_out == {"clipped_sky": [["sky-1", "city-1"]], "odd_city_size": []}
    assert "1 sky frame(s) have clipped pixels" in caplog.text and "/in/sky/1.exr" in caplog.text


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
