"""Regressions found by running relume as a new user on an unseen site (acceptance run)."""

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.catalog import Catalog, CaptureRecord
from pipeline.cli import main
from pipeline.config import load_config
from pipeline.errors import ConfigError, ImageFileError
from pipeline.imageio import read_image, write_image
from pipeline.runners import RunContext
from pipeline.runners import pair as pair_runner
from pipeline.runners.ingest import STUCK_BRACKET_S
from pipeline.workdir import WorkDir

SITE = {
    "site": {"name": "t", "latitude_deg": -33.9, "longitude_deg": 151.2},
    "paths": {"inbox": "inbox", "work": "work"},
    "cameras": {"sky": {}, "city": {}},
    "probe": {"camera": "orthographic"},
    "pairing": {"search_s": [-900, 900], "n_bootstrap": 0},
}
TRUE_OFFSET_S = 47.0
OFFSET_TOLERANCE_S = 2.0  # issue 3: a known offset recovered within 2 s


def _write(tmp_path, site):
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(site))
    return path


@pytest.fixture
def ctx(tmp_path):
    config = load_config(_write(tmp_path, SITE))
    workdir = WorkDir(config.paths.work)
    workdir.ensure()
    with Catalog.open(workdir.catalog) as catalog:
        yield RunContext(config=config, workdir=workdir, catalog=catalog, run_id=None, progress=False)


def _add(catalog, key, camera, t):
    catalog.add_capture(CaptureRecord(key=key, camera=camera, path=f"/in/{key}", content_hash=key,
                                      kind="hdr", timestamp_utc=float(t), time_source="filename",
                                      origin="inbox", size=1))


@pytest.mark.parametrize("city", ["", "exr_"])
def test_night_frames_neither_spoil_nor_are_needed_for_the_offset(ctx, city):
    """Series recorded on an unseen site (3 winter days, 53% night; true offset +47 s), with
    the city as 8-bit JPEG brackets (nights at the noise floor: with the night frames in, the
    correlation peaked at the edge of the search range, -1152 s) and as float EXR (nights
    still correlated: without them, +1248 s)."""
    data = np.load(Path(__file__).parent / "data" / "acceptance_pair_series.npz")
    t0 = 1.78e9
    for i, (t, irr, dark) in enumerate(zip(data["sky_t"], data["sky_irradiance"], data["sky_dark"])):
        _add(ctx.catalog, f"sky-{i:04d}", "sky", t0 + t)
        ctx.catalog.record_stage("classify", f"sky-{i:04d}", "done", input_hash="i", params_hash="p",
                                 reason="recorded", values={"label": "too_dark" if dark else "ok",
                                                            "measures": {"irradiance_up": float(irr)}})
    for i, (t, lum) in enumerate(zip(data[f"{city}city_t"], data[f"{city}city_luminance"])):
        _add(ctx.catalog, f"city-{i:04d}", "city", t0 + t)
        ctx.catalog.record_stage("hdr", f"city-{i:04d}", "done", input_hash="i", params_hash="p",
                                 values={"mean_luminance": float(lum)})
    pair_runner.run(ctx)
    got = ctx.catalog.latest_pairing().offset_s
    assert abs(got - TRUE_OFFSET_S) < OFFSET_TOLERANCE_S, got


def test_a_missing_response_file_stops_at_load_with_the_key(tmp_path):
    site = {**SITE, "cameras": {"sky": {}, "city": {"response": "curves/city.npy"}}}
    with pytest.raises(ConfigError, match=r"cameras\.city\.response: no such file .*curves/city\.npy"):
        load_config(_write(tmp_path, site))


def test_a_missing_rotation_map_stops_at_load_with_the_key(tmp_path):
    site = {**SITE, "render": {"sequences": [{"kind": "rotation", "name": "r", "map": "maps/x.exr"}]}}
    with pytest.raises(ConfigError, match=r"render\.sequences\.0\.map: no such file"):
        load_config(_write(tmp_path, site))


def test_a_probe_without_a_sphere_fails_naming_the_users_file(tmp_path, capsys):
    """The site calibration stops the unwrap naming the captures in the inbox, not relume's
    working copies (issue 11: no unwrap from a guessed circle)."""
    probe = tmp_path / "inbox" / "sky" / "probe-2026-07-02T12-05-00.exr"
    probe.parent.mkdir(parents=True)
    write_image(probe, np.random.default_rng(5).random((60, 80, 3)).astype(np.float32))
    (tmp_path / "inbox" / "city").mkdir()
    site = {**SITE, "cameras": {"sky": {"filename_time_pattern": "probe-%Y-%m-%dT%H-%M-%S"}, "city": {}},
            "probe": {"sphere": "detect", "camera": "orthographic"}, "ingest": {"settle": "0s"}}
    config = _write(tmp_path, site)
    assert main(["run", str(config), "--to", "unwrap", "--no-progress"]) == 0
    assert main(["status", str(config)]) == 0
    failures = capsys.readouterr().out.split("failures")[1]
    assert f"probe calibration from 1 sky frame(s) ({probe})" in failures, failures
    assert "no sphere found" in failures or "confidence" in failures


def test_the_site_template_documents_every_classify_and_fit_key():
    """configs/site-example.yaml is the user's reference: each key of these sections is in it."""
    template = yaml.safe_load((Path(__file__).parents[1] / "configs" / "site-example.yaml").read_text())
    config = load_config(Path(__file__).parents[1] / "configs" / "site-example.yaml")
    for section in ("classify", "fit", "pairing", "ingest"):
        fields = type(getattr(config, section)).model_fields
        assert set(fields) <= set(template[section]), (section, set(fields) - set(template[section]))


def test_a_bracket_missing_an_exposure_fails_once_its_sidecar_is_old(tmp_path, capsys):
    """A sidecar is written last: once it is old, a missing frame will never come. The bracket
    must fail with the missing exposure named and be listed by `relume status`, not wait forever."""
    folder = tmp_path / "inbox" / "city"
    folder.mkdir(parents=True)
    (tmp_path / "inbox" / "sky").mkdir()
    frames = []
    for k, t in enumerate((0.01, 0.1)):
        write_image(folder / f"c_{k}.png", np.full((8, 12, 3), 40 * (k + 1), np.uint8))
        frames.append({"file": f"c_{k}.png", "exposure_time_s": t, "iso": 100})
    sidecar = folder / "c.bracket.json"
    sidecar.write_text(json.dumps({"format": "relume-bracket/1", "camera": "city", "device_id": None,
                                   "time_utc": "2026-07-01T10:00:00+00:00", "device_timestamp_s": None,
                                   "frames": frames}))
    (folder / "c_1.png").unlink()
    old = time.time() - 2 * STUCK_BRACKET_S
    os.utime(sidecar, (old, old))
    os.utime(folder / "c_0.png", (old, old))
    config = _write(tmp_path, {**SITE, "cameras": {"sky": {}, "city": {"patterns": ["*.bracket.json"]}},
                               "ingest": {"settle": "0s"}})
    assert main(["run", str(config), "--to", "hdr", "--no-progress"]) == 0
    assert main(["status", str(config)]) == 0
    failures = capsys.readouterr().out.split("failures")[1]
    assert f"{sidecar}: bracket exposure 1 (c_1.png, 0.1 s) is missing" in failures


def test_an_empty_capture_file_says_so(tmp_path):
    path = tmp_path / "probe-2026-07-02T12-02-00.exr"
    path.touch()
    with pytest.raises(ImageFileError, match=r"probe-2026-07-02T12-02-00\.exr: empty file \(0 bytes\)$"):
        read_image(path)
