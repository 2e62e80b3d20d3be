"""Issue 18 items 1, 6 and 7: captures that stopped ingest, took a good frame's place or
passed silently. One real ``relume run --to hdr`` (subprocess, real SQLite catalog) over
good captures and each bad one: every bad file is named with its reason, every good
capture is taken, nothing stops the batch.
"""

from __future__ import annotations

import json
import os

import numpy as np
import OpenImageIO as oiio

from pipeline.catalog import Catalog
from tests.test_bad_inputs import OLD, SIZE, _exr, _frames, _relume, _sidecar, _site, _tif


def _mixed_exr(path):
    spec = oiio.ImageSpec(SIZE[1], SIZE[0], 3, oiio.FLOAT)
    spec.channelformats = (oiio.TypeDesc("half"), oiio.TypeDesc("float"), oiio.TypeDesc("uint"))
    spec.attribute("DateTime", "2026:06:01 11:30:00")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.ones((*SIZE, 3), np.float32))
    out.close()
    return path


def _bracket(folder, stem, *, time_utc="2026-06-01T12:40:00+00:00", **extra):
    for k in range(2):
        _tif(folder / f"{stem}_e{k}.tif")
    return _sidecar(folder / f"{stem}.bracket.json", _frames(stem), time_utc=time_utc, **extra)


def _run_to_hdr(tmp_path, cfg, bad: dict):
    """``relume run --to hdr`` and ``relume status --all-failures`` of the site: both exit 0,
    every bad file's failure names it and says what it must; ``(run, status, the paths of
    the captures hdr did)``."""
    run = _relume("run", str(cfg), "--to", "hdr", "--no-progress")
    status = _relume("status", str(cfg), "--all-failures")
    assert run.returncode == 0 and status.returncode == 0, run.stderr[-3000:]
    lines = status.stdout.splitlines()
    for path, says in bad.items():
        told = [ln for ln in lines if str(path) in ln]
        assert told and any(says in ln for ln in told), (path, says, told)
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        done = {cat.capture(k).path for k, r in cat.stage_records("hdr").items() if r.status == "done"}
    return run, status, done


def test_bad_captures_are_named_and_good_ones_kept(tmp_path):
    sky, city = tmp_path / "inbox" / "sky", tmp_path / "inbox" / "city"
    for d in (sky, city):
        d.mkdir(parents=True)
    good = {"s0": _exr(sky / "s0.exr", when="2026:06:01 12:10:00"),
            "c0": _exr(city / "c0.exr", when="2026:06:01 12:00:00"),
            "c1": _exr(city / "c1.exr", np.random.default_rng(0).uniform(1, 2, (64, 96, 3)).astype(np.float32),
                       when="2026:06:01 12:01:00"),  # large enough that a cut leaves the header whole
            "br": _bracket(sky, "br")}
    whole = good["c1"].read_bytes()
    copy = city / "a_copy_of_c1.exr"  # its key may sort first: arrival or key order must not decide
    copy.write_bytes(whole[: len(whole) * 2 // 3])
    same_second = _bracket(sky, "same_second", time_utc="2026-06-01T12:40:00.400+00:00")
    bad = {  # file -> what its reason must say
        _bracket(sky, "bigint"): "5001 characters",
        _bracket(sky, "iso_nan"): "iso",
        _bracket(sky, "iso_neg"): "iso",
        _bracket(sky, "devts_neg", device_timestamp_s=-5): "device_timestamp_s",
        _bracket(sky, "cam_num", camera=3): "camera",
        _bracket(sky, "cam_other", camera="city"): "city",
        _mixed_exr(city / "mixed.exr"): "mixed",
        copy: str(good["c1"]),
    }
    text = (sky / "bigint.bracket.json").read_text()
    (sky / "bigint.bracket.json").write_text(text.replace('"iso": null', "").replace(
        '"frames": [', '"iso": ' + "9" * 5001 + ', "frames": ['))
    for stem, iso in (("iso_nan", "NaN"), ("iso_neg", "-100")):
        doc = json.loads((sky / f"{stem}.bracket.json").read_text())
        doc["frames"][0]["iso"] = 0
        (sky / f"{stem}.bracket.json").write_text(json.dumps(doc).replace('"iso": 0', f'"iso": {iso}'))
    for p in sky.iterdir():
        os.utime(p, (OLD, OLD))
    for p in city.iterdir():
        os.utime(p, (OLD, OLD))

    cfg = _site(tmp_path)
    run, status, done = _run_to_hdr(tmp_path, cfg, bad)
    assert "Traceback" not in run.stderr + run.stdout + status.stdout
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        ingest = {cat.capture(k).path: r for k, r in cat.stage_records("ingest").items()}
    assert {str(p) for p in good.values()} - {str(good["br"])} <= done
    # one capture per camera and time: of the two brackets in one second, one is kept, the
    # other failed naming both
    pair = [str(good["br"]), str(same_second)]
    kept = [p for p in pair if p in done]
    assert len(kept) == 1
    lost = ingest[next(p for p in pair if p not in kept)]
    assert lost.status == "failed" and all(p in lost.reason for p in pair), lost.reason


def _not_utf8(path, text: str):
    """Put bytes that are not UTF-8 in place of the last two of ``text`` (in the file's header)."""
    data = path.read_bytes()
    assert text.encode() in data
    path.write_bytes(data.replace(text.encode(), text.encode()[:-2] + b"\x80\xfe"))
    return path


def test_text_that_is_not_utf8_is_named_and_stops_nothing(tmp_path):
    """Issue 18 item 7: metadata, channel names and sidecar text that are not UTF-8 (OpenImageIO
    hands them over as lone surrogates, which neither SQLite nor the run's log can store) fail
    their item with its file named and the bytes shown escaped; no raw Unicode error, no
    logging traceback, the good captures are taken."""
    sky, city = tmp_path / "inbox" / "sky", tmp_path / "inbox" / "city"
    for d in (sky, city):
        d.mkdir(parents=True)
    good = [_exr(sky / "s0.exr", when="2026:06:01 12:10:00"), _exr(city / "c0.exr", when="2026:06:01 12:00:00")]
    channels = _exr(city / "channels.exr", np.full((*SIZE, 3), 0.5, np.float32), when="2026:06:01 12:20:00",
                    channels=("R", "G", "QQQQQQQQ"))
    tiff = _bracket(sky, "tiff_time", time_utc="2026-06-01T12:50:00+00:00")
    sidecar = _bracket(sky, "sidecar_bytes", time_utc="2026-06-01T13:00:00+00:00", device_id="demo-sky")
    bad = {  # file -> what its reason must say
        _not_utf8(channels, "QQQQQQQQ"): "QQQQQQ\\x80\\xfe",
        _not_utf8(_exr(city / "when.exr", when="2026:06:01 12:30:00"), "2026:06:01 12:30:00"): "DateTime",
        tiff: "tiff_time_e0.tif",
        _not_utf8(sidecar, "demo-sky"): "not JSON",
    }
    _not_utf8(sky / "tiff_time_e0.tif", "2026:06:01 10:00:00")
    for p in [*sky.iterdir(), *city.iterdir()]:
        os.utime(p, (OLD, OLD))

    cfg = _site(tmp_path)
    run, status, done = _run_to_hdr(tmp_path, cfg, bad)
    for out in (run.stderr, status.stdout, *(p.read_text() for p in (tmp_path / "work" / "logs").iterdir())):
        assert "Traceback" not in out and "Logging error" not in out and "UnicodeDecodeError" not in out
    assert {str(p) for p in good} <= done
