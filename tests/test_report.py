"""The validation report (pipeline.report): JSON numbers recomputed, every HTML section present."""

import base64
import json
import os
import re

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import ImageFileError
from pipeline.imageio import write_image
from pipeline.report import (IMPLAUSIBLE_RMS, LIKELY_CAUSES, SECTIONS, build_report,
                             held_out_numbers)
from stages.fit.transport import KernelTransport
from stages.metrics import pooled_psnr_db, spread
from stages.errors import InputError

#: Metrics recomputed in float64 from the same arrays.
METRIC_RTOL = 1e-12


def frames(rng, n=4):
    a = rng.lognormal(size=(12, 16, 3)).astype(np.float32)
    out = []
    for i in range(n):
        p = (a * (1 + 0.05 * (i + 1) * rng.standard_normal(a.shape))).astype(np.float32)
        out.append({"name": f"held_{i}", "actual": a, "predicted": p,
                    "label": "sun" if i % 2 else "overcast"})
    return out


def all_sections(rng):
    return dict(
        held_out=frames(rng),
        training_curve={"frames": [25, 50, 75, 100], "with_correction": [0.2, 0.1, 0.07, 0.05],
                        "without_correction": [0.3, 0.15, 0.1, None]},
        speed_error=[{"label": "energy K=25", "fit_s": 70.0, "relative_rms": 0.05, "kernels": 25},
                     {"label": "grid 5x5", "fit_s": 9.0, "relative_rms": 0.12, "kernels": 25}],
        kernel_stats={"nonzero": 0.9, "energy_99": 0.8, "energy_95": 0.7, "kernels": 1000},
        stage_timings={"ingest": 1.5, "fit": 70.2, "render": 3.1},
        classification={"ok": 97, "sun_only": 40, "too_dark": 12, "broken": 1},
        pairing={"pairs": 120, "unpaired_sky": 3, "unpaired_city": 1, "tolerance_s": 30.0},
        clock_offset={"offset_s": 12.5, "uncertainty_s": 0.4},
        figures={"kernel pictures": (rng.random((20, 40, 3)) * 255).astype(np.uint8)},
        models=[{"model": m, "held_out": spread([0.1, 0.2, 0.4]), "sun": spread([0.4]),
                 "mixed": spread([0.2]), "overcast": spread([0.1]), "fit_s": 1.0,
                 "bytes_per_pixel": 300.0, "relight_ms_single": 2.0, "relight_ms_batched": 0.5}
                for m in ("kernels", "smooth")],
        demo_truth=[{"sequence": "courtyard", "kind": "rotation", "relative_rms": spread([0.1, 0.2]),
                     "by_kind": {"diffuse_shadow": 0.1, "mirror": 0.4}}],
    )


def test_json_numbers_match_a_direct_recomputation(tmp_path, rng):
    sections = all_sections(rng)
    build_report(tmp_path, **sections)
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["format"] == "relume-report/1"
    got = doc["sections"]
    for row, f in zip(got["held_out"]["frames"], sections["held_out"]):
        a, p = f["actual"].astype(np.float64), f["predicted"].astype(np.float64)
        assert row["name"] == f["name"] and row["label"] == f["label"]
        assert row["relative_rms"] == pytest.approx(np.linalg.norm(p - a) / np.linalg.norm(a),
                                                    rel=METRIC_RTOL)
        assert row["psnr_db"] == pytest.approx(10 * np.log10(a.max() ** 2 / np.mean((p - a) ** 2)),
                                               rel=METRIC_RTOL)
    rms = {lab: [r["relative_rms"] for r in got["held_out"]["frames"] if r["label"] == lab]
           for lab in ("sun", "overcast")}
    summary = got["held_out"]["summary"]
    assert summary["sun"]["relative_rms"]["mean"] == pytest.approx(np.mean(rms["sun"]))
    assert summary["all"]["relative_rms"]["count"] == 4
    assert summary["all"]["relative_rms"]["max"] == max(rms["sun"] + rms["overcast"])
    assert got["training_curve"] == sections["training_curve"]
    assert got["speed_error"] == sections["speed_error"]
    assert got["kernel_stats"] == sections["kernel_stats"]
    assert got["stage_timings"] == sections["stage_timings"]
    assert got["clock_offset"] == sections["clock_offset"]
    assert got["demo_truth"] == sections["demo_truth"]
    assert got["figures"] == {"kernel pictures": None}  # an array: no file to embed again


def test_html_holds_every_section_and_embedded_images(tmp_path, rng):
    page = build_report(tmp_path, title="demo site", **all_sections(rng)).read_text()
    for key, heading in SECTIONS.items():
        assert f'id="{key}"' in page and heading in page
    assert "not provided" not in page
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    # held-out bars + 3 comparison sheets + curve + speed + timings + 1 figure
    assert len(images) == 8
    for b64 in images:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0
    assert "src=\"http" not in page and "<link" not in page  # self-contained
    embedded = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', page, re.S)
    assert json.loads(embedded.group(1)) == json.loads((tmp_path / "report.json").read_text())


def test_missing_sections_are_marked_and_json_is_strict(tmp_path):
    build_report(tmp_path, held_out=[{"name": "perfect", "relative_rms": 0.0, "psnr_db": float("inf")}])
    page = (tmp_path / "report.html").read_text()
    assert page.count("not provided") == len(SECTIONS) - 2  # held-out given, checks derived
    doc = json.loads((tmp_path / "report.json").read_text(), parse_constant=pytest.fail)
    assert doc["sections"]["held_out"]["frames"][0]["psnr_db"] is None


def test_bad_sections_and_unwritable_folder(tmp_path):
    with pytest.raises(InputError, match="held_out\\[0\\]"):
        held_out_numbers([{"name": "x"}])
    with pytest.raises(InputError, match="training_curve\\['with_correction'\\]"):
        build_report(tmp_path / "r", training_curve={"frames": [25, 50], "with_correction": [0.1]})
    (tmp_path / "blocker").write_text("file")
    with pytest.raises(ImageFileError, match="blocker"):
        build_report(tmp_path / "blocker" / "r", stage_timings={"fit": 1.0})
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


def test_cli_rebuilds_the_report_from_its_json(tmp_path, rng):
    sections = all_sections(rng)
    build_report(tmp_path / "a", **sections)
    png = tmp_path / "pic.png"
    write_image(png, (rng.random((8, 8, 3)) * 255).astype(np.uint8))
    exr = tmp_path / "relit.exr"
    write_image(exr, rng.lognormal(size=(8, 8, 3)).astype(np.float32))
    assert main(["-q", "report", str(tmp_path / "a" / "report.json"), "--out", str(tmp_path / "b"),
                 "--figure", f"a picture={png}", "--figure", f"relit={exr}"]) == 0
    a = json.loads((tmp_path / "a" / "report.json").read_text())["sections"]
    b = json.loads((tmp_path / "b" / "report.json").read_text())["sections"]
    assert b.pop("figures") == {"a picture": str(png.resolve()), "relit": str(exr.resolve())}
    assert (tmp_path / "b" / "report.html").read_text().count("data:image/png;base64,") == 6  # 4 plots + 2 figures
    a.pop("figures")
    assert a == b
    (tmp_path / "bad.json").write_text('{"no_such_section": 1}')
    assert main(["-q", "report", str(tmp_path / "bad.json"), "--out", str(tmp_path / "c")]) == 1


def test_cli_adds_the_table_1_statistics_of_a_field(tmp_path):
    from pipeline.fieldstore import new_meta, save_field
    from stages.field import KernelField
    from stages.kernelviz import kernel_statistics

    rects = np.array([[0, 2, 0, 4], [2, 4, 0, 8], [0, 2, 4, 8]], dtype=np.int32)
    field = KernelField(1, 2, 4, 8, np.array([0, 2, 3], np.int64), rects,
                        np.array([[1, 1, 1], [0, 0, 0], [2, 2, 2]], np.float32))
    save_field(tmp_path / "field", field, new_meta(1, 2, 4, 8))
    assert main(["-q", "report", "--field", str(tmp_path / "field"), "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["sections"]["kernel_stats"] == kernel_statistics(field)
    assert list(doc["sections"]["figures"]) == ["kernels per pixel"]


def test_group_psnr_comes_from_the_pooled_squared_error(tmp_path):
    """Mean of per-frame dB values would let one near-perfect frame lift the group."""
    rows = [{"name": "a", "label": "sun", "relative_rms": 0.1, "psnr_db": None, "mse": 1e-6,
             "peak": 2.0},
            {"name": "b", "label": "sun", "relative_rms": 0.5, "psnr_db": None, "mse": 0.25,
             "peak": 1.0}]
    got = held_out_numbers(rows)["summary"]["sun"]
    assert got["pooled_psnr_db"] == pytest.approx(10 * np.log10((2.0 ** 2 + 1.0) / (1e-6 + 0.25)))
    assert got["pooled_psnr_db"] == pytest.approx(pooled_psnr_db([1e-6, 0.25], [2.0, 1.0]))
    assert got["relative_rms"]["median"] == pytest.approx(0.3)


def test_relume_report_embeds_the_stored_figures_again(tmp_path, rng):
    """Figures given as files are named in report.json and come back in a rebuilt page."""
    png = tmp_path / "kernels.png"
    write_image(png, (rng.random((8, 8, 3)) * 255).astype(np.uint8))
    gone = tmp_path / "gone.png"
    write_image(gone, (rng.random((8, 8, 3)) * 255).astype(np.uint8))
    build_report(tmp_path / "a", figures={"kernels": png, "gone": gone})
    gone.unlink()
    assert main(["-q", "report", str(tmp_path / "a" / "report.json"), "--out", str(tmp_path / "b")]) == 0
    b = json.loads((tmp_path / "b" / "report.json").read_text())["sections"]
    assert b["figures"] == {"kernels": str(png.resolve())}
    assert (tmp_path / "b" / "report.html").read_text().count("data:image/png;base64,") == 1


def test_cli_refuses_table_1_for_a_smooth_field(tmp_path, rng, capsys):
    from fitted import tiled_field
    from stages.smooth import SmoothParams

    lights = rng.exponential(1.0, (6, 4, 8, 3)).astype(np.float32)
    images = rng.exponential(1.0, (6, 2, 3, 3)).astype(np.float32)
    tiled_field(lights, images, SmoothParams(cell_rows=2, cell_cols=4, rank=4, lam=0.1),
                tmp_path / "s.relume", progress=False)
    assert main(["report", "--field", str(tmp_path / "s.relume"), "--out", str(tmp_path / "r")]) == 1
    assert "'smooth' field has no kernels" in capsys.readouterr().err


@pytest.mark.parametrize("name, make", [
    ("deep.json", lambda p: p.write_text("[" * 5000 + "]" * 5000)),
    ("long.json", lambda p: p.write_text('{"held_out": ' + "9" * 5001 + "}")),
    ("fifo.json", lambda p: os.mkfifo(p)),
    ("bytes.json", lambda p: p.write_bytes(b'{"held_out": "\xff\xfe"}')),
])
def test_relume_report_refuses_unbounded_json_naming_the_file(tmp_path, capsys, name, make):
    path = tmp_path / name
    make(path)
    assert main(["report", str(path), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert name in err and "Traceback" not in err
def _frame_row(name, label, mse, peak):
    return {"name": name, "label": label, "relative_rms": 0.1, "psnr_db": None, "mse": mse,
            "peak": peak}


def test_table_psnr_is_each_frames_own_and_all_lies_between_its_groups(tmp_path):
    """The issue's report: PSNR "-" in the table beside a sheet that printed it, and "all" at
    55.9 dB above both groups (37.8, 49.9): a bright-peaked group lifted the pooled peak."""
    rows = [_frame_row("a", "sun", 4.0, 400.0), _frame_row("b", "sun", 9.0, 300.0),
            _frame_row("c", "overcast", 1e-4, 1.0), _frame_row("d", "overcast", 4e-4, 2.0)]
    build_report(tmp_path, held_out=rows)
    doc = json.loads((tmp_path / "report.json").read_text())["sections"]["held_out"]
    for row, got in zip(rows, doc["frames"]):  # what the frame's comparison sheet prints
        assert got["psnr_db"] == pytest.approx(10 * np.log10(row["peak"] ** 2 / row["mse"]))
    summary = doc["summary"]
    sun, overcast, pooled = (summary[g]["pooled_psnr_db"] for g in ("sun", "overcast", "all"))
    assert min(sun, overcast) <= pooled <= max(sun, overcast)
    peaks2 = sum(r["peak"] ** 2 for r in rows)
    assert pooled == pytest.approx(10 * np.log10(peaks2 / sum(r["mse"] for r in rows)))
    page = (tmp_path / "report.html").read_text().split('id="held_out"')[1].split("</table>")[0]
    assert f"{doc['frames'][0]['psnr_db']:.4g}" in page


def _models(kernels_median):
    return [{"model": "kernels", "held_out": spread([kernels_median] * 3),
             "sun": spread([kernels_median]), "mixed": spread([0.1]), "overcast": spread([0.1]),
             "fit_s": 1.0, "bytes_per_pixel": 300.0, "relight_ms_single": 2.0,
             "relight_ms_batched": 0.5},
            {"model": "smooth", "held_out": spread([0.05] * 3), "sun": spread([0.3]),
             "mixed": spread([0.04]), "overcast": spread([0.02]), "fit_s": 1.0,
             "bytes_per_pixel": 300.0, "relight_ms_single": 2.0, "relight_ms_batched": 0.5}]


def test_implausible_errors_are_flagged_with_their_likely_cause(tmp_path):
    """The issue's demo: kernels at 7.49 rising with more training frames, mixed frames at 1.0."""
    held = [{"name": f"f{i}", "label": lab, "relative_rms": e, "psnr_db": 20.0}
            for i, (lab, e) in enumerate([("mixed", 1.02), ("mixed", 0.9), ("overcast", 0.05),
                                          ("sun", 0.2)])]
    curve = {"frames": [25, 50, 88], "with_correction": [3.0, 5.0, 7.49],
             "smooth": [0.2, 0.1, 0.05]}
    truth = [{"sequence": s, "kind": "rotation", "relative_rms": spread([e] * 4), "by_kind": {}}
             for s, e in (("courtyard", 0.66), ("city", 0.3))]
    build_report(tmp_path, held_out=held, models=_models(7.49), training_curve=curve,
                 demo_truth=truth)
    doc = json.loads((tmp_path / "report.json").read_text())["sections"]
    checks = doc["checks"]
    whats = [c["what"] for c in checks]
    assert any("group 'mixed'" in w for w in whats)
    assert not any("'overcast'" in w or "'sun'" in w and "held-out frames" in w for w in whats)
    kernels = [c for c in checks if c["what"].startswith("model 'kernels'")]
    assert kernels and kernels[0]["value"] == pytest.approx(7.49)
    assert kernels[0]["likely_cause"] == KernelTransport.held_out_cause
    assert not any(w.startswith("model 'smooth'") for w in whats)
    rising = [c for c in checks if "training curve" in c["what"]]
    assert len(rising) == 1 and "'with_correction'" in rising[0]["what"]
    assert rising[0]["likely_cause"] == LIKELY_CAUSES["rising"]
    relit = [c for c in checks if c["what"].startswith("relit sequence")]
    assert [c["value"] for c in relit] == [pytest.approx(0.66)] and "'courtyard'" in relit[0]["what"]
    assert relit[0]["likely_cause"] == LIKELY_CAUSES["extrapolation"]
    assert list(doc)[0] == "checks"
    page = (tmp_path / "report.html").read_text()
    assert page.index('id="checks"') < page.index('id="held_out"')
    assert f"{len(checks)} implausible number(s)" in page


def test_plausible_errors_raise_no_flag(tmp_path):
    held = [{"name": "f", "label": "mixed", "relative_rms": IMPLAUSIBLE_RMS, "psnr_db": 20.0}]
    build_report(tmp_path, held_out=held, models=_models(0.2),
                 training_curve={"frames": [25, 50], "smooth": [0.1, 0.105]})
    doc = json.loads((tmp_path / "report.json").read_text())["sections"]
    assert doc["checks"] == []
    assert "No held-out error above" in (tmp_path / "report.html").read_text()


def test_confidence_maps_and_numbers_sit_beside_their_held_out_frames(tmp_path, rng):
    from pipeline.figures import write_confidence_sheet

    conf = rng.uniform(0, 1, (12, 16))
    mask = np.ones((12, 16), bool)
    mask[0] = False
    sheet = write_confidence_sheet(tmp_path / "c.png", conf, mask=mask, title="confidence")
    pixels = cv2.imread(str(sheet))
    assert pixels is not None and pixels.shape[1] > 16     # the picture and its colour bar
    rows = [{"name": "a", "label": "sun", "relative_rms": 0.1, "psnr_db": 20.0,
             "confidence": {"median": 0.8, "low_share": 0.1}, "confidence_sheet": str(sheet)},
            {"name": "b", "label": "sun", "relative_rms": 0.2, "psnr_db": 15.0}]
    path = build_report(tmp_path / "r", held_out=rows)
    doc = json.loads((tmp_path / "r" / "report.json").read_text())["sections"]["held_out"]["frames"]
    assert doc[0]["confidence"] == {"median": 0.8, "low_share": 0.1}
    assert doc[0]["confidence_sheet"] == str(sheet.resolve()) and "confidence" not in doc[1]
    page = path.read_text()
    assert "confidence, a" in page and "confidence (median)" in page
    with pytest.raises(InputError, match="confidence"):
        held_out_numbers([{"name": "a", "relative_rms": 0.1, "psnr_db": 1.0, "confidence": 0.5}])
