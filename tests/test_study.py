"""The report's validation studies (pipeline.study): subsets, crop, numbers against direct fits."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_config
from pipeline.schema import ExportConfig, StudyConfig
from pipeline.errors import ConfigError
from pipeline.report import build_report
from pipeline.study import (KeptNumbers, centre_crop, crop_study_data, model_comparison,
                            run_study, training_counts, training_subset)
from stages.errors import InputError
from stages.fit import FitParams, fit_field
from stages.relight import render_batch
from stages.smooth import SmoothParams

REPO = Path(__file__).resolve().parents[1]
#: A study row against the same fit and render done directly: the same deterministic
#: computation, so only float summation order may differ.
DIRECT_TOLERANCE = 1e-9
PARAMS = FitParams(kernels=4, correction_iterations=1, refine_passes=1)
SETTINGS = [{"kernels": 2}, {"kernels": 4}, {"kernels": 2, "split": "exhaustive"},
            {"kernels": 4, "tolerance": 0.05}]
N_TRAIN, N_HELD, MAP_H, CITY = 24, 3, 4, (7, 9)


def _scene(rng, n):
    """Sky maps and a city whose pixels each see two fixed rectangles of the map."""
    lights = rng.uniform(0.0, 1.0, (n, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    lights[:, :2, :3] *= rng.uniform(1.0, 20.0, (n, 1, 1, 1)).astype(np.float32)  # a "sun"
    h, w = CITY
    a = np.random.default_rng(7).integers(0, 2 * MAP_H, (h, w, 2))
    images = np.empty((n, h, w, 3), np.float32)
    for y in range(h):
        for x in range(w):
            c0, c1 = sorted(a[y, x])
            images[:, y, x] = (lights[:, :2, c0:c1 + 1].sum(axis=(1, 2)) * 0.3
                               + lights[:, 2:, :].mean(axis=(1, 2)) * (0.1 + 0.05 * x))
    return lights, images


@pytest.fixture
def data(rng):
    lights, images = _scene(rng, N_TRAIN + N_HELD)
    return crop_study_data(lights[:N_TRAIN], images[:N_TRAIN], lights[N_TRAIN:], images[N_TRAIN:],
                           crop_px=5)


def _direct_error(data, params, idx):
    """Fit and relight without pipeline.study; relative RMS per frame computed here."""
    fit = fit_field(data.lights[idx], data.images[idx], params, mask=data.mask)
    pred = render_batch(fit.field, data.held_lights).astype(np.float64)[:, data.mask]
    act = data.held_images.astype(np.float64)[:, data.mask]
    per_frame = np.sqrt(((pred - act) ** 2).sum(axis=(1, 2)) / (act ** 2).sum(axis=(1, 2)))
    return float(np.median(per_frame))


def test_training_subsets_are_evenly_spaced_seeded_and_complete_at_the_top():
    for total, n in ((111, 25), (111, 50), (111, 100), (30, 7)):
        idx = training_subset(total, n, seed=3)
        gaps = np.diff(idx)
        assert len(idx) == n and idx[0] >= 0 and idx[-1] < total
        assert set(gaps.tolist()) <= {total // n, -(-total // n)}, gaps
        np.testing.assert_array_equal(idx, training_subset(total, n, seed=3))
    assert not np.array_equal(training_subset(111, 25, 0), training_subset(111, 25, 1))
    np.testing.assert_array_equal(training_subset(40, 40, seed=9), np.arange(40))
    with pytest.raises(InputError, match="training frames"):
        training_subset(10, 11, seed=0)
    assert training_counts((25, 50, 75, 100, 150), 111) == [25, 50, 75, 100, 111]
    assert training_counts((25, 50), 20) == [20]


def test_the_crop_is_centred_and_clipped():
    assert centre_crop(120, 160, 48) == (36, 84, 56, 104)
    assert centre_crop(12, 16, 48) == (0, 12, 0, 16)
    assert centre_crop(7, 9, 5) == (1, 6, 2, 7)


def test_study_rows_equal_direct_fits_on_the_same_crop_and_frames(data):
    study = run_study(data, PARAMS, training_frames=(8, 16, 40), settings=SETTINGS, seed=2)
    curve, speed = study["training_curve"], study["speed_error"]
    assert curve["frames"] == [8, 16, N_TRAIN]
    everything = np.arange(N_TRAIN)
    assert curve["with_correction"][-1] == pytest.approx(
        _direct_error(data, PARAMS, everything), rel=DIRECT_TOLERANCE)
    unc = FitParams(**{**PARAMS.__dict__, "spatial_correction": False})
    assert curve["without_correction"][0] == pytest.approx(
        _direct_error(data, unc, training_subset(N_TRAIN, 8, seed=2)), rel=DIRECT_TOLERANCE)

    assert [r["label"] for r in speed] == ["K=2 energy", "K=4 energy", "K=2 exhaustive",
                                           "K=4 energy tol=0.05"]
    exhaustive = FitParams(**{**PARAMS.__dict__, "kernels": 2, "split": "exhaustive"})
    assert speed[2]["relative_rms"] == pytest.approx(
        _direct_error(data, exhaustive, everything), rel=DIRECT_TOLERANCE)
    assert speed[1]["relative_rms"] == curve["with_correction"][-1]  # the run's own settings
    assert speed[0]["kernels_per_pixel"] <= 2 and speed[3]["kernels_per_pixel"] <= 4
    assert all(r["fit_s"] > 0 and r["fit_ms_per_pixel"] > 0 for r in speed)
    assert study["facts"]["crop"] == [1, 6, 2, 7] and study["facts"]["held_out_frames"] == N_HELD


def test_the_report_json_holds_both_studies(tmp_path, data):
    study = run_study(data, PARAMS, training_frames=(12,), settings=SETTINGS[:2], seed=0)
    html = build_report(tmp_path, training_curve=study["training_curve"],
                        speed_error=study["speed_error"]).read_text()
    sections = json.loads((tmp_path / "report.json").read_text())["sections"]
    assert sections["training_curve"] == study["training_curve"]
    assert [r["relative_rms"] for r in sections["speed_error"]] == [
        r["relative_rms"] for r in study["speed_error"]]
    for key in ("training_curve", "speed_error"):
        part = html.split(f'<section id="{key}">')[1].split("</section>")[0]
        assert "data:image/png;base64," in part and "not provided" not in part


def test_a_study_without_held_out_frames_is_an_error(data):
    empty = crop_study_data(data.lights, data.images, data.held_lights[:0], data.held_images[:0], 5)
    with pytest.raises(InputError, match="no held-out frames"):
        run_study(empty, PARAMS, training_frames=(8,), settings=[], seed=0)


def test_study_config_keys_are_checked_and_documented(tmp_path):
    assert not ExportConfig().study.enabled  # off for a real site
    demo = load_config(REPO / "configs" / "demo.yaml")
    assert demo.export.study.enabled  # on in the demo
    site = REPO / "configs" / "site-example.yaml"
    template = yaml.safe_load(site.read_text())["export"]["study"]
    assert set(StudyConfig.model_fields) <= set(template), set(StudyConfig.model_fields) - set(template)
    assert set(template["settings"][0]) <= {"kernels", "split", "tolerance"}
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"include": str(site),
                                   "export": {"study": {"crop": 32, "settings": [{"kernels": 0}]}}}))
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    assert "export.study.crop: unknown key" in str(err.value)
    assert "export.study.settings.0.kernels" in str(err.value)


class _CtrlCAfter:
    """A progress bar that raises KeyboardInterrupt (as Ctrl-C does) at its n-th update."""

    def __init__(self, n):
        self.n, self.count = n, 0

    def update(self, k):
        self.count += k
        if self.count == self.n:
            raise KeyboardInterrupt


def test_an_interrupted_study_resumes_from_its_finished_fits(tmp_path, data):
    store = tmp_path / "fits"
    args = dict(training_frames=(8, 16), settings=SETTINGS[:2], seed=1)
    whole = run_study(data, PARAMS, **args)
    assert whole["facts"]["fits_reused"] == 0
    with pytest.raises(KeyboardInterrupt):
        run_study(data, PARAMS, kept=KeptNumbers(store), progress=_CtrlCAfter(3), **args)
    assert len(list(store.glob("*.json"))) == 3
    bar = _CtrlCAfter(-1)
    resumed = run_study(data, PARAMS, kept=KeptNumbers(store), progress=bar, **args)
    assert resumed["facts"]["fits_reused"] == 3
    assert bar.count == resumed["facts"]["fits"] == whole["facts"]["fits"]
    for key in ("with_correction", "without_correction"):
        assert resumed["training_curve"][key] == pytest.approx(whole["training_curve"][key],
                                                               rel=DIRECT_TOLERANCE)
    assert [r["relative_rms"] for r in resumed["speed_error"]] == pytest.approx(
        [r["relative_rms"] for r in whole["speed_error"]], rel=DIRECT_TOLERANCE)
    assert len(list(store.glob("*.json"))) == whole["facts"]["fits"]
    kept = KeptNumbers(store)
    other = run_study(data, PARAMS, kept=kept, training_frames=(8,), settings=[], seed=1)
    kept.forget_others()
    # 8 and all 24 frames, with and without correction: kept; the K=2 setting's fit is not
    assert other["facts"]["fits_reused"] == other["facts"]["fits"] == 4
    assert len(list(store.glob("*.json"))) == 4  # the fit this study did not use is gone


def test_the_models_side_by_side_are_kept_for_a_rerun(tmp_path, data):
    smooth = SmoothParams(cell_rows=2, cell_cols=4, rank=2, lam=1.0, sharp_window=0)
    direct = model_comparison(data, [PARAMS, smooth])
    kept = KeptNumbers(tmp_path / "fits")
    first = model_comparison(data, [PARAMS, smooth], kept=kept)
    assert [r["held_out"] for r in first] == [r["held_out"] for r in direct]  # deterministic fits
    again = KeptNumbers(tmp_path / "fits")
    assert model_comparison(data, [PARAMS, smooth], kept=again) == first and again.reused == 2
    changed = KeptNumbers(tmp_path / "fits")
    model_comparison(data, [dataclasses.replace(PARAMS, kernels=2), smooth], kept=changed)
    assert changed.reused == 1  # the smooth row is kept, the kernels' refitted
