"""``relume fit`` and ``relume render`` on real EXR files, driven through ``pipeline.cli.main``."""

import json
import logging
import re

import numpy as np
import pytest
from distributed import Client

from pipeline.cli import main
from pipeline.distributed import local_cluster
from pipeline.fieldstore import FieldStore, load_field
from pipeline.imageio import read_image, write_image, write_latlong_exr
from stages.fit import FitParams, fit_field
from stages.latlong import resample_latlong
from stages.sat import rect_sums, summed_area_table

#: Relit pixels against the float64 rectangle-sum reference (float32 field and output).
RENDER_RTOL = 1e-5
#: Half-float EXR output against the float64 reference (11-bit mantissa).
HALF_RTOL = 2e-3
#: Relative residual of a pixel whose transport is one kernel the subdivision reaches.
EXACT_FIT = 1e-4
#: Map and image sizes of the test scene.
MAP_H, IMG_H, IMG_W, FRAMES = 8, 6, 7, 10


@pytest.fixture(scope="module")
def scheduler():
    with local_cluster(workers=1) as cluster, Client(cluster):
        yield cluster.scheduler_address


def scene(seed=5):
    """Lights and the images of a scene whose pixels each see one rectangle of the map."""
    rng = np.random.default_rng(seed)
    lights = rng.random((FRAMES, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    lights[:, :2] *= 20
    h, w = MAP_H, 2 * MAP_H  # kernels the even split reaches: halves and quarters of the map
    choices = [(0, h, 0, w // 2), (0, h, w // 2, w), (0, h // 2, 0, w), (h // 2, h, 0, w),
               (0, h // 2, w // 2, w), (h // 2, h, 0, w // 2)]
    rects = np.array([choices[p % len(choices)] for p in range(IMG_H * IMG_W)], dtype=np.int32)
    albedo = rng.random((IMG_H * IMG_W, 3)) * 1e-2
    sums = rect_sums(summed_area_table(lights), rects)  # (N, P, 3)
    images = (sums * albedo).reshape(FRAMES, IMG_H, IMG_W, 3).astype(np.float32)
    return lights, images


@pytest.fixture
def folders(tmp_path):
    lights, images = scene()
    ld, im = tmp_path / "lights", tmp_path / "images"
    for i in range(FRAMES):
        write_latlong_exr(ld / f"f{i:03d}.exr", lights[i])
        write_image(im / f"f{i:03d}.exr", images[i])
    write_latlong_exr(ld / "lonely_light.exr", lights[0])
    write_image(im / "lonely_image.exr", images[0])
    return ld, im


def read_back(folder, n=FRAMES):
    return np.stack([read_image(folder / f"f{i:03d}.exr")[0] for i in range(n)])


def reference_render(field, light):
    """Independent relighting: per pixel, sum of weight x rectangle sum (float64)."""
    sums = rect_sums(summed_area_table(light), field.rects)
    out = np.zeros((field.height * field.width, 3))
    pix = np.repeat(np.arange(field.height * field.width), np.diff(field.offsets))
    np.add.at(out, pix, sums * field.weights)
    return out.reshape(field.height, field.width, 3)


def test_fit_pairs_stems_and_matches_single_process(folders, tmp_path, capsys, caplog):
    ld, im = folders
    out = tmp_path / "scene.relume"
    with caplog.at_level(logging.WARNING):
        code = main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(out),
                     "--model", "kernels", "--holdout", "0", "--kernels", "4",
                     "--no-spatial-correction", "--tile", "4", "--workers", "1"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "kernels:" in printed and "bytes/pixel" in printed and "error (image relative RMS" in printed
    assert "lonely_light" in caplog.text and "lonely_image" in caplog.text
    field, meta = load_field(out)
    expect = fit_field(read_back(ld), read_back(im), FitParams(kernels=4, spatial_correction=False))
    np.testing.assert_array_equal(field.rects, expect.field.rects)
    np.testing.assert_array_equal(field.weights, expect.field.weights)
    assert meta.provenance["files"]["f003"]["light"] and meta.tile_height == 4
    assert f"{FieldStore.open(out).bytes_per_pixel():.1f} bytes/pixel" in printed
    assert FieldStore.open(out).assemble_error().max() < EXACT_FIT  # one-kernel transport is found


def test_fit_resume_and_existing_output(folders, tmp_path, capsys, scheduler):
    ld, im = folders
    out = tmp_path / "scene.relume"
    args = ["-q", "fit", "--lights", str(ld), "--images", str(im), "--out", str(out), "--model",
            "kernels", "--kernels", "3", "--tile", "3", "--scheduler", scheduler,
            "--no-spatial-correction"]
    assert main(args) == 0
    first, _ = load_field(out)
    assert main(args) == 1
    assert "--resume" in capsys.readouterr().err
    store = FieldStore.open(out)
    store.tile_path((1, 1)).unlink()
    assert main(args + ["--resume"]) == 0
    again, _ = load_field(out)
    np.testing.assert_array_equal(again.weights, first.weights)
    assert main(args[:-1] + ["--resume"]) == 1  # other parameters: refused, named
    assert "fit_params" in capsys.readouterr().err


def test_fit_with_mask(folders, tmp_path, scheduler):
    ld, im = folders
    mask = np.zeros((IMG_H, IMG_W), np.float32)
    mask[1:4, 2:6] = 1
    write_image(tmp_path / "mask.exr", mask)
    images = read_back(im)
    images[:, 2, 3] = 0.5  # never varies: --auto-mask leaves it out
    for i in range(FRAMES):
        write_image(im / f"f{i:03d}.exr", images[i])
    out = tmp_path / "m.relume"
    assert main(["-q", "fit", "--lights", str(ld), "--images", str(im), "--out", str(out),
                 "--mask", str(tmp_path / "mask.exr"), "--auto-mask", "--model", "kernels", "--kernels", "2",
                 "--scheduler", scheduler, "--no-spatial-correction"]) == 0
    counts = load_field(out)[0].kernels_per_pixel()
    mask[2, 3] = 0
    assert (counts[mask == 0] == 0).all() and (counts[mask == 1] > 0).all()


@pytest.mark.parametrize("damage, match", [
    (lambda ld, im: write_image(im / "f002.exr", np.full((IMG_H, IMG_W, 3), np.nan, np.float32)),
     r"images: 1 bad file\(s\): .*f002.exr: 42 NaN/inf pixels"),
    (lambda ld, im: write_image(ld / "f004.exr", np.ones((MAP_H, MAP_H, 3), np.float32)),
     r"f004.exr: 8x8 is not a lat-long map"),
    (lambda ld, im: write_image(ld / "sky.png", np.zeros((4, 8, 3), np.uint8)),
     r"LDR files where HDR .* sky.png"),
    (lambda ld, im: write_image(im / "f001.exr", np.ones((IMG_H + 1, IMG_W, 3), np.float32)),
     r"f001.exr: 7x7, but f000.exr is 7x6"),
    (lambda ld, im: (im / "f005.exr").write_bytes(b"not an exr"), r"f005.exr"),
])
def test_fit_reports_bad_files_by_name(folders, tmp_path, capsys, damage, match):
    ld, im = folders
    damage(ld, im)
    code = main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(tmp_path / "x")])
    assert code == 1
    err = capsys.readouterr().err  # warnings about unpaired files, then the one error line
    assert err.splitlines()[-1].startswith("relume: error: ") and "Traceback" not in err
    assert re.search(match, err), err
    assert not (tmp_path / "x").exists()


def test_fit_refuses_bad_arguments(folders, tmp_path, capsys):
    ld, im = folders
    with pytest.raises(SystemExit):
        main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(tmp_path / "o"),
              "--tile", "0"])
    assert "--tile: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(tmp_path / "o"),
                 "--model", "kernels", "--tolerance", "-1"]) == 1
    assert "tolerance: expected >= 0" in capsys.readouterr().err
    assert main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(tmp_path / "o"),
                 "--kernels", "5", "--halo", "1"]) == 1  # kernel options with the smooth model
    assert "--kernels, --halo: not an option of --model smooth" in capsys.readouterr().err
    assert main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(tmp_path / "o"),
                 "--model", "kernels", "--rank", "5"]) == 1
    assert "--rank: not an option of --model kernels" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_fit_without_pairs_is_an_error(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    write_latlong_exr(tmp_path / "a" / "x.exr", np.ones((4, 8, 3), np.float32))
    write_image(tmp_path / "b" / "y.exr", np.ones((2, 2, 3), np.float32))
    assert main(["fit", "--lights", str(tmp_path / "a"), "--images", str(tmp_path / "b"),
                 "--out", str(tmp_path / "o")]) == 1
    assert "share a file stem" in capsys.readouterr().err


def test_fit_json_summary_and_quiet(folders, tmp_path, capsys, scheduler):
    ld, im = folders
    args = ["fit", "--lights", str(ld), "--images", str(im), "--model", "kernels", "--kernels", "3",
            "--tile", "4", "--scheduler", scheduler, "--no-spatial-correction", "--holdout", "0.2"]
    assert main(args + ["--out", str(tmp_path / "a"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    field, _ = load_field(tmp_path / "a")
    assert summary["kernels"] == field.n_kernels and summary["pairs"] == FRAMES
    assert summary["held_out_pairs"] == 2 and summary["training_pairs"] == FRAMES - 2
    assert summary["fitted_pixels"] == summary["pixels"] == IMG_H * IMG_W
    assert summary["training_error"]["median"] < EXACT_FIT  # one-kernel transport is found
    assert summary["held_out_error"]["count"] == 2
    assert main(args + ["--out", str(tmp_path / "b"), "-q"]) == 0
    assert capsys.readouterr().out == ""


@pytest.fixture
def fitted(folders, tmp_path, scheduler):
    ld, im = folders
    out = tmp_path / "scene.relume"
    assert main(["-q", "fit", "--lights", str(ld), "--images", str(im), "--out", str(out),
                 "--model", "kernels", "--kernels", "4", "--scheduler", scheduler]) == 0  # halo 2
    return out


def test_smooth_fit_holds_out_pairs_and_renders_like_the_stage(folders, tmp_path, capsys):
    """The default model: a share of the pairs is held out and scored, the field renders
    through relume render exactly as stages.smooth renders it."""
    from stages.smooth import render_smooth_batch

    ld, im = folders
    out = tmp_path / "smooth.relume"
    assert main(["fit", "--lights", str(ld), "--images", str(im), "--out", str(out),
                 "--holdout", "0.25", "--rank", "8", "--tile", "4"]) == 0
    printed = capsys.readouterr().out
    assert "smooth model" in printed and "lambda" in printed
    held = re.search(r"held-out ([0-9.e-]+) \[.*\] over (\d+) pair", printed)
    assert held and int(held.group(2)) == int(np.ceil(0.25 * FRAMES))
    field, meta = load_field(out)
    assert meta.model == "smooth" and len(meta.provenance["held_out"]) == int(held.group(2))
    new = tmp_path / "new"
    light = np.random.default_rng(3).random((MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    write_latlong_exr(new / "sky.exr", light)
    assert main(["-q", "render", str(out), "--lights", str(new), "--out", str(tmp_path / "r")]) == 0
    got, _ = read_image(tmp_path / "r" / "sky.exr")
    np.testing.assert_allclose(got, render_smooth_batch(field, light[None])[0], rtol=1e-6, atol=1e-9)


def test_render_folder_in_batches(fitted, tmp_path, capsys):
    rng = np.random.default_rng(9)
    new = tmp_path / "new"
    lights = rng.random((3, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    for i, name in enumerate(["dawn", "noon", "dusk"]):
        write_latlong_exr(new / f"{name}.exr", lights[i])
    out = tmp_path / "relit"
    assert main(["render", str(fitted), "--lights", str(new), "--out", str(out),
                 "--batch", "2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["dawn.exr", "dusk.exr", "noon.exr"]
    field, _ = load_field(fitted)
    for i, name in enumerate(["dawn", "noon", "dusk"]):
        got, info = read_image(out / f"{name}.exr")
        assert info.pixel_type == "float"
        np.testing.assert_allclose(got, reference_render(field, lights[i]), rtol=RENDER_RTOL,
                                   atol=1e-9)
    assert "rendered 3 frame(s)" in capsys.readouterr().out


def test_render_one_file_of_another_size_is_resampled(fitted, tmp_path):
    light = np.random.default_rng(4).random((2 * MAP_H, 4 * MAP_H, 3)).astype(np.float32)
    write_latlong_exr(tmp_path / "big.exr", light)
    out = tmp_path / "relit"
    assert main(["-q", "render", str(fitted), "--lights", str(tmp_path / "big.exr"), "--out",
                 str(out), "--half"]) == 0
    got, info = read_image(out / "big.exr")
    assert info.pixel_type == "half"
    field, _ = load_field(fitted)
    expect = reference_render(field, resample_latlong(light, MAP_H))
    np.testing.assert_allclose(got, expect, rtol=HALF_RTOL, atol=1e-6)


def test_render_folder_of_mixed_sizes(fitted, tmp_path):
    rng = np.random.default_rng(6)
    small = rng.random((MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    big = rng.random((2 * MAP_H, 4 * MAP_H, 3)).astype(np.float32)
    write_latlong_exr(tmp_path / "new" / "a.exr", small)
    write_latlong_exr(tmp_path / "new" / "b.exr", big)
    assert main(["-q", "render", str(fitted), "--lights", str(tmp_path / "new"), "--out",
                 str(tmp_path / "relit")]) == 0
    field, _ = load_field(fitted)
    for name, light in (("a", small), ("b", resample_latlong(big, MAP_H))):
        np.testing.assert_allclose(read_image(tmp_path / "relit" / f"{name}.exr")[0],
                                   reference_render(field, light), rtol=RENDER_RTOL, atol=1e-9)


def test_render_errors(fitted, tmp_path, capsys):
    assert main(["render", str(tmp_path / "nothing.relume"), "--lights", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 1
    assert "no field store" in capsys.readouterr().err
    write_image(tmp_path / "square.exr", np.ones((8, 8, 3), np.float32))
    assert main(["render", str(fitted), "--lights", str(tmp_path / "square.exr"),
                 "--out", str(tmp_path / "o")]) == 1
    assert "not a lat-long map" in capsys.readouterr().err


def test_export_relights_a_smooth_field_into_a_bar_sweep(folders, tmp_path):
    ld, im = folders
    out = tmp_path / "smooth.relume"
    assert main(["-q", "fit", "--lights", str(ld), "--images", str(im), "--out", str(out),
                 "--rank", "8"]) == 0
    assert main(["-q", "export", "--field", str(out), "--bars", "--positions", "4", "--out", str(tmp_path / "bars"),
                 "--no-mp4", "--no-contact"]) == 0
    frames = sorted((tmp_path / "bars").rglob("*.exr"))
    assert len(frames) == 4 and all(np.isfinite(read_image(f)[0]).all() for f in frames)
