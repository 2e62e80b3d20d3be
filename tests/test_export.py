"""Export (pipeline.export, .video, .figures, .kernel_figures): MP4 read back with PyAV, EXR
sequences, sheets, atomic writes."""

import json
import math
from pathlib import Path
from fractions import Fraction

import av
import numpy as np
import pytest

from pipeline import export, figures, imageio, kernel_figures, video
from pipeline.cli import main
from pipeline.errors import ImageFileError
from pipeline.imageio import read_image, write_image, write_latlong_exr
from stages import lights, metrics, tonemap
from stages.errors import InputError
from stages.field import KernelField
from stages.latlong import solid_angles
from stages.relight import render, render_batch

REPO = Path(__file__).resolve().parents[1]

#: Relit sums of float32 renders compared in float64.
LINEARITY_RTOL = 1e-5
#: Metrics recomputed in float64 from the same arrays.
METRIC_RTOL = 1e-12
#: Energy of a resampled light map.
ENERGY_RTOL = 1e-6


def random_field(rng, height=6, width=8, map_height=16, k=5):
    offsets = np.arange(0, height * width * k + 1, k, dtype=np.int64)
    m = int(offsets[-1])
    r0 = rng.integers(0, map_height - 1, m)
    r1 = np.minimum(r0 + 1 + rng.integers(0, map_height, m), map_height)
    c0 = rng.integers(0, 2 * map_height - 1, m)
    c1 = np.minimum(c0 + 1 + rng.integers(0, 2 * map_height, m), 2 * map_height)
    rects = np.stack([r0, r1, c0, c1], 1).astype(np.int32)
    return KernelField(height, width, map_height, 2 * map_height, offsets, rects,
                       rng.random((m, 3)).astype(np.float32))


def power(latlong):
    """Radiant power per channel, sum of radiance x solid angle."""
    return (latlong.astype(np.float64) * solid_angles(latlong.shape[0])[:, None, None]).sum(axis=(0, 1))


def decode(path):
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = dict(codec=stream.codec_context.name, pix_fmt=stream.codec_context.pix_fmt,
                    rate=stream.average_rate, width=stream.width, height=stream.height)
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return info, frames


def test_mp4_decodes_with_expected_count_size_and_rate(tmp_path, rng):
    frames = [np.full((37, 51, 3), 20 * i, dtype=np.uint8) for i in range(9)]
    path = video.write_mp4(tmp_path / "seq.mp4", frames, fps=12.5, crf=10)
    info, decoded = decode(path)
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert (info["width"], info["height"]) == (52, 38)  # odd sides padded to even
    assert info["rate"] == Fraction(25, 2)
    assert len(decoded) == 9
    # flat grey frames survive the encode closely, in order
    assert [int(round(f.mean())) for f in decoded] == pytest.approx([20 * i for i in range(9)], abs=3)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_mp4_size_option_scales_frames(tmp_path, rng):
    frames = ((rng.random((5, 30, 40, 3)) * 255).astype(np.uint8))
    info, decoded = decode(video.write_mp4(tmp_path / "s.mp4", iter(frames), fps=30, size=(64, 48)))
    assert (info["width"], info["height"]) == (64, 48) and len(decoded) == 5
    assert info["rate"] == 30


def test_mp4_missing_codec_and_unwritable_path_leave_nothing(tmp_path):
    frames = [np.zeros((8, 8, 3), np.uint8)] * 2
    with pytest.raises(ImageFileError, match="codec 'nope'"):
        video.write_mp4(tmp_path / "a.mp4", frames, codec="nope")
    (tmp_path / "blocker").write_text("a file, not a folder")
    with pytest.raises(ImageFileError, match="blocker"):
        video.write_mp4(tmp_path / "blocker" / "a.mp4", frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker"]


def test_mp4_failing_midway_leaves_no_file(tmp_path):
    def frames():
        yield np.zeros((8, 8, 3), np.uint8)
        yield np.zeros((8, 8, 3), np.uint8)
        yield np.zeros((8, 8, 3), np.float32)  # not display pixels

    with pytest.raises(InputError, match="frame 2"):
        video.write_mp4(tmp_path / "a.mp4", frames())
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kwargs", [dict(fps=0), dict(crf=60), dict(size=(63, 48))])
def test_mp4_bad_settings(tmp_path, kwargs):
    with pytest.raises(InputError):
        video.write_mp4(tmp_path / "a.mp4", [np.zeros((8, 8, 3), np.uint8)], **kwargs)


def test_exr_frames_read_back_equal_the_render(tmp_path, rng):
    field = random_field(rng)
    bars = lights.sliding_bars(field.map_height, positions=4, width_px=8, value=3.0)
    relit = render_batch(field, bars)
    paths = imageio.write_exr_sequence(tmp_path / "exr", relit, stem="bars")
    assert [p.name for p in paths] == [f"bars_{i:04d}.exr" for i in range(4)]
    for p, frame in zip(paths, relit):
        back, info = read_image(p)
        assert info.pixel_type == "float"
        np.testing.assert_array_equal(back, frame)


def test_bar_sequence_is_linear(rng):
    """The sum of the relit bar frames is the render of the sum of the bars (a uniform map)."""
    field = random_field(rng)
    bars = lights.sliding_bars(field.map_height, positions=8, width_px=4)
    frames = render_batch(field, bars)
    np.testing.assert_allclose(frames.sum(axis=0, dtype=np.float64),
                               render(field, bars.sum(axis=0)), rtol=LINEARITY_RTOL)
    np.testing.assert_allclose(frames[3], render(field, bars[3]), rtol=LINEARITY_RTOL)


def test_frame_metrics_match_their_definitions(rng):
    a = rng.lognormal(size=(10, 12, 3))
    p = a * (1 + 0.1 * rng.standard_normal(a.shape))
    m = metrics.frame_metrics(a, p)
    assert m["relative_rms"] == pytest.approx(np.linalg.norm(p - a) / np.linalg.norm(a), rel=METRIC_RTOL)
    assert m["psnr_db"] == pytest.approx(10 * np.log10(a.max() ** 2 / np.mean((p - a) ** 2)),
                                         rel=METRIC_RTOL)
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    mm = metrics.frame_metrics(a, p, mask=mask)
    sub_a, sub_p = a[2:5, 3:9], p[2:5, 3:9]
    assert mm["relative_rms"] == pytest.approx(np.linalg.norm(sub_p - sub_a) / np.linalg.norm(sub_a),
                                               rel=METRIC_RTOL)
    assert mm["pixels"] == 18
    assert math.isinf(metrics.frame_metrics(a, a)["psnr_db"])
    # the heat-map is the per-pixel RGB error over the frame's RMS; its mean square the relative RMS squared
    np.testing.assert_allclose(metrics.error_map(a, p),
                               np.linalg.norm(p - a, axis=-1) / np.sqrt(np.mean(np.sum(a ** 2, axis=-1))),
                               rtol=METRIC_RTOL)
    assert np.mean(metrics.error_map(a, p) ** 2) == pytest.approx(m["relative_rms"] ** 2, rel=1e-9)


def test_comparison_sheet_is_written_with_its_metrics(tmp_path, rng):
    a = rng.lognormal(size=(24, 32, 3)).astype(np.float32)
    p = a * 1.1
    path, printed = figures.write_comparison_sheet(tmp_path / "cmp.png", a, p, title="frame 7")
    a64, p64 = a.astype(np.float64), p.astype(np.float64)
    assert printed["relative_rms"] == pytest.approx(np.linalg.norm(p64 - a64) / np.linalg.norm(a64),
                                                    rel=METRIC_RTOL)
    assert printed["psnr_db"] == pytest.approx(
        10 * np.log10(a64.max() ** 2 / np.mean((p64 - a64) ** 2)), rel=METRIC_RTOL)
    assert printed["pixels"] == 24 * 32
    sheet, info = read_image(path)
    assert info.format == "png" and sheet.shape[1] > 3 * 32 and sheet.std() > 0


def test_contact_sheet_and_sequence_export(tmp_path, rng):
    frames = (rng.random((5, 20, 30, 3)) * 4).astype(np.float32)
    out = export.export_sequence(frames, tmp_path / "out", name="bars", fps=8, crf=23,
                                 operator="reinhard")
    assert set(out) == {"exposure", "frames", "exr", "mp4", "contact"}
    info, decoded = decode(out["mp4"])
    assert len(decoded) == 5 and (info["width"], info["height"]) == (30, 20)
    assert len(out["exr"]) == 5
    sheet, _ = read_image(out["contact"])
    assert sheet.ndim == 3 and sheet.shape[0] > 20
    assert export.contact_indices(100, 16)[0] == 0 and export.contact_indices(100, 16)[-1] == 99


def test_load_light_resamples_with_energy_and_names_bad_files(tmp_path, rng):
    m = rng.lognormal(size=(32, 64, 3)).astype(np.float32)
    write_latlong_exr(tmp_path / "sky.exr", m)
    light = imageio.load_light(tmp_path / "sky.exr", 16, azimuth_deg=90)
    assert light.shape == (16, 32, 3)
    np.testing.assert_allclose(power(light), power(m), rtol=ENERGY_RTOL)
    write_image(tmp_path / "square.exr", np.ones((8, 8, 3), np.float32))
    with pytest.raises(InputError, match="square.exr.*twice as wide"):
        imageio.load_light(tmp_path / "square.exr", 8)
    bad = m.copy()
    bad[3, 3, 0] = np.nan
    write_latlong_exr(tmp_path / "nan.exr", bad)
    with pytest.raises(InputError, match="nan.exr.*NaN"):
        imageio.load_light(tmp_path / "nan.exr", 8)


def test_sequence_from_a_render_callable_streams_in_batches(tmp_path, rng):
    field = random_field(rng)
    h = field.map_height
    asked = []

    def render(idx):
        asked.append(list(idx))
        return render_batch(field, lights.sliding_bars(h, positions=20, width_px=3, frames=idx))

    out = export.export_sequence(render, tmp_path, name="bars", n_frames=20, batch_size=8,
                                 contact=False, fps=10)
    assert asked[1:] == [list(range(0, 8)), list(range(8, 16)), list(range(16, 20))]
    assert out["exposure"] == pytest.approx(
        tonemap.exposure_from_statistics(render(np.asarray(export.contact_indices(20)))))
    _, decoded = decode(out["mp4"])
    assert len(decoded) == 20 and len(out["exr"]) == 20
    back, _ = read_image(out["exr"][13])
    np.testing.assert_array_equal(back, render(np.array([13]))[0])


def test_cli_exports_a_folder_of_frames(tmp_path, rng):
    frames = rng.random((6, 10, 14, 3)).astype(np.float32)
    imageio.write_exr_sequence(tmp_path / "in", frames, stem="f")
    code = main(["-q", "export", "--frames", str(tmp_path / "in"), "--out", str(tmp_path / "out"),
                 "--name", "seq", "--fps", "6", "--no-exr", "--size", "28x20"])
    assert code == 0
    info, decoded = decode(tmp_path / "out" / "seq.mp4")
    assert len(decoded) == 6 and (info["width"], info["height"]) == (28, 20) and info["rate"] == 6
    assert (tmp_path / "out" / "seq_contact.png").is_file()
    assert not (tmp_path / "out" / "seq_exr").exists()
    assert main(["-q", "export", "--frames", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 1


def test_cli_renders_and_exports_a_bar_sweep_from_a_field(tmp_path, rng):
    from pipeline.fieldstore import new_meta, save_field

    field = random_field(rng)
    save_field(tmp_path / "field", field, new_meta(field.height, field.width, field.map_height,
                                                   field.map_width))
    code = main(["-q", "export", "--field", str(tmp_path / "field"), "--paper-bars", "--positions",
                 "10", "--out", str(tmp_path / "out"), "--batch", "4", "--fps", "5"])
    assert code == 0
    _, decoded = decode(tmp_path / "out" / "bars.mp4")
    assert len(decoded) == 10
    back, _ = read_image(tmp_path / "out" / "bars_exr" / "bars_0007.exr")
    expected = render(field, lights.paper_bar_sweep(field.map_height, positions=10)[7])
    np.testing.assert_array_equal(back, expected)
    code = main(["-q", "export", "--field", str(tmp_path / "field"), "--rotate", "forest", "--steps",
                 "3", "--out", str(tmp_path / "out"), "--no-mp4", "--no-contact"])
    assert code == 0 and len(list((tmp_path / "out" / "forest_rotation_exr").glob("*.exr"))) == 3


def test_kernel_pictures_and_kernel_count_map(tmp_path, rng):
    from stages.fit import FitParams, fit_field

    h = 8
    maps = rng.lognormal(size=(40, h, 2 * h, 3)).astype(np.float32)
    transport = np.zeros((3, 4, h, 2 * h))
    transport[:, :2, 2:4, 3:9] = 1.0
    transport[:, 2:, 5:, :] = 0.1
    images = np.einsum("nrcx,ijrc->nijx", maps.astype(np.float64), transport).astype(np.float32)
    params = FitParams(spatial_correction=False)
    path = kernel_figures.write_kernel_pictures(tmp_path / "k.png", maps, images[:, [0, 2], [0, 3]],
                                                [(0, 0), (2, 3)], params, steps=(1, 2, 4),
                                                city=images[0])
    sheet, info = read_image(path)
    assert info.format == "png" and sheet.shape[1] > sheet.shape[0]
    with pytest.raises(InputError, match="pixels\\[1\\]"):
        kernel_figures.kernel_pictures_figure(maps, images[:, [0, 0], [0, 0]], [(0, 0), (3, 0)],
                                              params, city=images[0])
    with pytest.raises(InputError, match="values: expected \\(40, 2, 3\\)"):
        kernel_figures.kernel_pictures_figure(maps, images[:, 0], [(0, 0), (2, 3)], params)
    field = fit_field(maps, images, FitParams(kernels=4, spatial_correction=False)).field
    count_map, _ = read_image(kernel_figures.write_kernel_count_map(tmp_path / "kc.png", field, images[0]))
    assert count_map.ndim == 3 and count_map.std() > 0


def test_cli_export_takes_the_video_settings_of_the_site_config(tmp_path, rng):
    """Issue 20: relume export wrote 12 fps / crf 20 from its own defaults against the site's
    24 / 18. The rate is read back from the MP4, the crf from x264's settings in its stream."""
    import yaml

    site = yaml.safe_load((REPO / "configs" / "site-example.yaml").read_text())
    site["paths"] = {"inbox": str(tmp_path / "inbox"), "work": str(tmp_path / "work")}
    site["export"].update(fps=7, crf=29)
    (tmp_path / "inbox").mkdir()
    config = tmp_path / "site.yaml"
    config.write_text(yaml.safe_dump(site))
    frames = rng.random((5, 10, 14, 3)).astype(np.float32)
    imageio.write_exr_sequence(tmp_path / "in", frames, stem="f")
    for extra, rate, crf in (([], 7, 29), (["--fps", "9"], 9, 29)):
        out = tmp_path / f"out{rate}"
        assert main(["-q", "export", "--frames", str(tmp_path / "in"), "--out", str(out), "--name",
                     "seq", "--no-exr", "--config", str(config), *extra]) == 0
        info, decoded = decode(out / "seq.mp4")
        assert len(decoded) == 5 and info["rate"] == rate
        assert f"crf={crf}.0".encode() in (out / "seq.mp4").read_bytes()
    assert main(["-q", "export", "--frames", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                 "--config", str(tmp_path / "missing.yaml")]) == 1


def test_the_report_holds_at_most_its_budget_of_sky_maps(tmp_path, monkeypatch, capsys):
    """A campaign's maps do not fit in memory: past the budget the report's pictures and crop
    study read evenly spaced pairs, one pair at a time, and say so."""
    import yaml

    from pipeline.cli import main
    from pipeline.runners import export as export_runner
    from tiny_site import site_config, write_inbox

    config = site_config(tmp_path, write_inbox(tmp_path / "captures"),
                         fit={"model": "smooth", "tile_size": 8, "workers": 1, "holdout_pairs": 2},
                         render={"batch_size": 4, "sequences": [{"kind": "heldout", "name": "heldout"}]},
                         export={"study": {"enabled": True, "crop_px": 6, "training_frames": [2],
                                           "settings": []}})
    assert main(["-q", "run", str(config), "--no-progress", "--to", "render"]) == 0
    map_bytes = 8 * 16 * 3 * 4                                  # the tiny site's 16x8 maps
    monkeypatch.setattr(export_runner, "REPORT_SKY_BYTES", 3 * map_bytes)
    capsys.readouterr()
    assert main(["run", str(config), "--no-progress", "--only", "export"]) == 0
    assert "the report's pictures and study use 3 of the 12 pairs" in capsys.readouterr().err
    report = json.loads((tmp_path / "work" / "export" / "report" / "report.json").read_text())
    assert report["meta"]["study"]["training_frames"] == 3
    assert yaml.safe_load(config.read_text())["export"]["study"]["crop_px"] == 6
    assert report["meta"]["study"]["crop"] == [3, 9, 5, 11]      # the 6 px centre of 12x16
